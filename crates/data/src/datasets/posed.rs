//! The inputs of `ramdepth predict` that carry depth (a nerfstudio
//! `transforms.json` with `depth_file_path`, a posed video with `depth/`)
//! as a dataset with ground truth: every view with a depth file is a
//! reference, its sources the best `num_sources` by pose overlap
//! ([`ColmapScene::select_sources`]). The root is one scene, or a folder of
//! scenes (ScanNet exported for DeepVideoMVS: `<root>/<scene>/images/`, …).

use std::path::Path;

use super::{check_not_empty, check_num_sources, list_dirs, DropReason, DropReport, MultiViewDataset, Split};
use crate::colmap_scene::ColmapScene;
use crate::error::{DataError, Result};
use crate::sample::{DepthMap, MultiViewSample, SampleId};
use crate::view_selection::ViewSelectionOptions;

/// Posed scenes with depth as a dataset.
#[derive(Clone, Debug)]
pub struct PosedDataset {
    scenes: Vec<ColmapScene>,
    /// (scene, reference, sources) as indices.
    entries: Vec<(usize, usize, Vec<usize>)>,
    dropped: DropReport,
}

impl PosedDataset {
    /// Opens `root`: a scene itself ([`ColmapScene::detect`]), else every
    /// sub-folder that holds one ([`ColmapScene::holds_input`]), in name order.
    pub fn open(root: &Path, num_sources: usize) -> Result<Self> {
        if ColmapScene::holds_input(root) || !root.is_dir() {
            return Self::from_scenes(vec![ColmapScene::detect(root, None)?], num_sources);
        }
        let names = list_dirs(root, |_| true)?;
        let scenes =
            names.iter().map(|n| root.join(n)).filter(|p| ColmapScene::holds_input(p)).map(|p| ColmapScene::detect(&p, None)).collect::<Result<Vec<_>>>()?;
        if scenes.is_empty() {
            // The error of the root itself lists what was looked for.
            return Err(ColmapScene::detect(root, None).err().unwrap_or_else(|| DataError::Invalid(format!("{}: no scene", root.display()))));
        }
        Self::from_scenes(scenes, num_sources)
    }

    /// The samples of `scene` ([`Self::from_scenes`] of one).
    pub fn from_scene(scene: ColmapScene, num_sources: usize) -> Result<Self> {
        Self::from_scenes(vec![scene], num_sources)
    }

    /// The samples of `scenes`: each view with a depth file and at least
    /// `num_sources` overlapping views.
    pub fn from_scenes(scenes: Vec<ColmapScene>, num_sources: usize) -> Result<Self> {
        check_num_sources(num_sources)?;
        let mut dropped = DropReport::default();
        let mut entries = Vec::new();
        for (s, scene) in scenes.iter().enumerate() {
            for r in 0..scene.len() {
                if scene.depth_file(r).is_none() {
                    dropped.add(DropReason::NoDepthFile, 1);
                    continue;
                }
                let sources: Vec<usize> = scene
                    .select_sources(r, &ViewSelectionOptions::default())
                    .into_iter()
                    .filter(|c| c.score > 0.0)
                    .take(num_sources)
                    .map(|c| c.index)
                    .collect();
                if sources.len() < num_sources {
                    dropped.add(DropReason::FewOverlappingViews { wanted: num_sources }, 1);
                    continue;
                }
                entries.push((s, r, sources));
            }
            dropped.add(DropReason::NonFinitePose, scene.unposed());
        }
        let first = scenes.first().ok_or_else(|| DataError::Invalid("a posed dataset needs at least one scene".into()))?;
        check_not_empty(entries.len(), first.input().dataset().name(), first.model_dir(), &Split::All, &dropped)?;
        Ok(Self { scenes, entries, dropped })
    }

    /// The scenes.
    pub fn scenes(&self) -> &[ColmapScene] {
        &self.scenes
    }

    /// What was left out, and why.
    pub fn dropped(&self) -> &DropReport {
        &self.dropped
    }

    fn depth_of(&self, scene: &ColmapScene, view: usize) -> Result<DepthMap> {
        scene.load_depth(view)?.ok_or_else(|| DataError::Invalid(format!("view {} of {} has no depth file", scene.views()[view].name, scene.name())))
    }
}

impl MultiViewDataset for PosedDataset {
    fn len(&self) -> usize {
        self.entries.len()
    }

    fn sample_id(&self, index: usize) -> SampleId {
        let (s, r, sources) = &self.entries[index];
        self.scenes[*s].sample_id(*r, sources)
    }

    fn sample(&self, index: usize) -> Result<MultiViewSample> {
        let (s, r, sources) = &self.entries[index];
        let scene = &self.scenes[*s];
        let mut sample = scene.sample(*r, sources)?;
        sample.depth = self.depth_of(scene, *r)?;
        Ok(sample)
    }

    fn view_depth(&self, index: usize, view: usize) -> Result<DepthMap> {
        let (s, r, sources) = &self.entries[index];
        let scene = &self.scenes[*s];
        let v = if view == 0 { *r } else { sources[view - 1] };
        let reference = &scene.views()[*r];
        Ok(scene.size_fit(v, *r).depth(&self.depth_of(scene, v)?, (reference.width, reference.height)))
    }

    fn drop_report(&self) -> DropReport {
        self.dropped.clone()
    }
}

super::impl_burn_dataset!(PosedDataset);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::{write_dataset, Format, SynthConfig};

    #[test]
    fn a_folder_of_scenes_is_one_dataset_and_view_depth_is_the_sources() {
        let dir = tempfile::tempdir().unwrap();
        let config = SynthConfig { scenes: 2, views: 4, width: 32, height: 24, supersample: 1, ..SynthConfig::default() };
        write_dataset(Format::PosedVideo, &config, dir.path()).unwrap();
        std::fs::create_dir(dir.path().join("notes")).unwrap();
        let ds = PosedDataset::open(dir.path(), 2).unwrap();
        assert_eq!((ds.scenes().len(), ds.len()), (2, 8), "{}", ds.dropped());
        assert_eq!(ds.sample_id(5).scene, "scene001");
        let sample = ds.sample(5).unwrap();
        assert!(sample.depth.valid_count() > 0);
        let (s, _, sources) = &ds.entries[5];
        assert_eq!(ds.view_depth(5, 1).unwrap(), ds.scenes[*s].load_depth(sources[0]).unwrap().unwrap());
        // One scene alone, and a root holding none.
        assert_eq!(PosedDataset::open(&dir.path().join("scene000"), 2).unwrap().len(), 4);
        let msg = PosedDataset::open(&dir.path().join("notes"), 2).unwrap_err().to_string();
        assert!(msg.contains("no posed photos found"), "{msg}");
        assert!(PosedDataset::open(&dir.path().join("scene000"), 4).unwrap_err().to_string().contains("fewer than 4 overlapping views"));
    }
}
