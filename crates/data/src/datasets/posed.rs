//! The inputs of `ramdepth predict` that carry depth (a nerfstudio
//! `transforms.json` with `depth_file_path`, a posed video with `depth/`)
//! as a dataset with ground truth: every view with a depth file is a
//! reference, its sources the best `num_sources` by pose overlap
//! ([`ColmapScene::select_sources`]).

use std::path::Path;

use super::{check_not_empty, check_num_sources, DropReason, DropReport, MultiViewDataset, Split};
use crate::colmap_scene::ColmapScene;
use crate::error::{DataError, Result};
use crate::sample::{DepthMap, MultiViewSample, SampleId};
use crate::view_selection::ViewSelectionOptions;

/// A posed scene with depth as a dataset.
#[derive(Clone, Debug)]
pub struct PosedDataset {
    scene: ColmapScene,
    /// (reference, sources) as view indices.
    entries: Vec<(usize, Vec<usize>)>,
    dropped: DropReport,
}

impl PosedDataset {
    /// Opens what `path` holds ([`ColmapScene::detect`]).
    pub fn open(path: &Path, num_sources: usize) -> Result<Self> {
        Self::from_scene(ColmapScene::detect(path, None)?, num_sources)
    }

    /// The samples of `scene`: each view with a depth file and at least
    /// `num_sources` overlapping views.
    pub fn from_scene(scene: ColmapScene, num_sources: usize) -> Result<Self> {
        check_num_sources(num_sources)?;
        let mut dropped = DropReport::default();
        let mut entries = Vec::new();
        for r in 0..scene.len() {
            if scene.depth_file(r).is_none() {
                dropped.add(DropReason::NoDepthFile, 1);
                continue;
            }
            let sources: Vec<usize> =
                scene.select_sources(r, &ViewSelectionOptions::default()).into_iter().filter(|c| c.score > 0.0).take(num_sources).map(|c| c.index).collect();
            if sources.len() < num_sources {
                dropped.add(DropReason::FewOverlappingViews { wanted: num_sources }, 1);
                continue;
            }
            entries.push((r, sources));
        }
        dropped.add(DropReason::NonFinitePose, scene.unposed());
        check_not_empty(entries.len(), scene.input().dataset().name(), scene.model_dir(), &Split::All, &dropped)?;
        Ok(Self { scene, entries, dropped })
    }

    /// The scene.
    pub fn scene(&self) -> &ColmapScene {
        &self.scene
    }

    /// What was left out, and why.
    pub fn dropped(&self) -> &DropReport {
        &self.dropped
    }

    fn depth_of(&self, view: usize) -> Result<DepthMap> {
        self.scene
            .load_depth(view)?
            .ok_or_else(|| DataError::Invalid(format!("view {} of {} has no depth file", self.scene.views()[view].name, self.scene.name())))
    }
}

impl MultiViewDataset for PosedDataset {
    fn len(&self) -> usize {
        self.entries.len()
    }

    fn sample_id(&self, index: usize) -> SampleId {
        let (r, sources) = &self.entries[index];
        self.scene.sample_id(*r, sources)
    }

    fn sample(&self, index: usize) -> Result<MultiViewSample> {
        let (r, sources) = &self.entries[index];
        let mut sample = self.scene.sample(*r, sources)?;
        sample.depth = self.depth_of(*r)?;
        Ok(sample)
    }

    fn view_depth(&self, index: usize, view: usize) -> Result<DepthMap> {
        let (r, sources) = &self.entries[index];
        let v = if view == 0 { *r } else { sources[view - 1] };
        let reference = &self.scene.views()[*r];
        Ok(self.scene.size_fit(v, *r).depth(&self.depth_of(v)?, (reference.width, reference.height)))
    }

    fn drop_report(&self) -> DropReport {
        self.dropped.clone()
    }
}

super::impl_burn_dataset!(PosedDataset);
