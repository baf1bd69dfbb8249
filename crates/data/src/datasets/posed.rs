//! The inputs of `ramdepth predict` that carry depth (a nerfstudio
//! `transforms.json` with `depth_file_path`, a posed video with `depth/`)
//! as a dataset with ground truth: every view with a depth file is a
//! reference, its sources chosen by a [`SourceRule`]: the best `num_sources`
//! by pose overlap ([`ColmapScene::select_sources`], the default), or the
//! most recent previous frames that pass DeepVideoMVS's keyframe test
//! ([`keyframe_sources`]). The root is one scene, or a folder of scenes
//! (ScanNet exported for DeepVideoMVS: `<root>/<scene>/images/`, …).

use std::path::Path;

use super::{check_not_empty, check_num_sources, list_dirs, DropReason, DropReport, MultiViewDataset, Split};
use crate::error::{DataError, Result};
use crate::geometry::{invert_rigid, mul4, Mat4};
use crate::sample::{DepthMap, MultiViewSample, SampleId};
use crate::scene::ColmapScene;

/// DeepVideoMVS's test-time keyframe distance (`test_keyframe_pose_distance`
/// in `dvmvs/config.py`), in the combined measure of [`pose_distance`] with
/// translation in metres (ScanNet).
pub const DVMVS_KEYFRAME_DISTANCE: f64 = 0.1;

/// How a reference's sources are chosen.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum SourceRule {
    /// The best views by pose overlap ([`ColmapScene::select_sources`]),
    /// earlier or later frames alike.
    Overlap,
    /// The most recent previous frames that pass the keyframe test at this
    /// combined pose distance ([`keyframe_sources`]).
    Keyframes {
        /// The least combined [`pose_distance`] between consecutive chosen frames.
        distance: f64,
    },
}

impl std::fmt::Display for SourceRule {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SourceRule::Overlap => write!(f, "overlap"),
            SourceRule::Keyframes { distance } => write!(f, "keyframes (previous frames, pose distance >= {distance})"),
        }
    }
}

/// DeepVideoMVS's pose distance between two cameras (`pose_distance` in
/// `dvmvs/utils.py` of ardaduz/deep-video-mvs), from world-to-camera
/// extrinsics: with the relative pose [R|t] between them,
/// R_measure = sqrt(2·(1 − min(3, trace R)/3)), t_measure = |t| (the
/// distance between the camera centres) and the combined measure
/// sqrt(t_measure² + R_measure²). Returns (combined, R_measure, t_measure).
pub fn pose_distance(reference: &Mat4, measurement: &Mat4) -> (f64, f64, f64) {
    // inv(reference camera-to-world) · measurement camera-to-world.
    let rel = mul4(reference, &invert_rigid(measurement));
    let trace = rel[0][0] + rel[1][1] + rel[2][2];
    let r = (2.0 * (1.0 - trace.min(3.0) / 3.0)).max(0.0).sqrt();
    let t = (rel[0][3].powi(2) + rel[1][3].powi(2) + rel[2][3].powi(2)).sqrt();
    ((t * t + r * r).sqrt(), r, t)
}

/// The keyframe rule for posed video, frames in capture order: the sources
/// of frame `reference` are the most recent previous frames each at least
/// `distance` ([`pose_distance`], combined) from the next newer one chosen,
/// the reference first; at most `count`, newest first. Walking back from
/// the reference, a frame is taken when it is far enough from the last one
/// taken, which is DeepVideoMVS's test-time keyframe test
/// (`KeyframeBuffer.try_new_keyframe` in `dvmvs/keyframe_buffer.py`: a frame
/// joins the buffer when `pose_distance` to the last keyframe is at least
/// `test_keyframe_pose_distance` = 0.1) with the reference as the newest
/// keyframe, so that every frame is a reference. DeepVideoMVS then picks
/// measurement frames from its 30-frame buffer by a penalty around an
/// optimal translation of 0.15 (`get_best_measurement_frames`); this rule
/// takes the most recent keyframes instead. Frames with a non-finite pose
/// are skipped.
pub fn keyframe_sources(extrinsics: &[Mat4], reference: usize, count: usize, distance: f64) -> Vec<usize> {
    let finite = |m: &Mat4| m.iter().flatten().all(|v| v.is_finite());
    let mut sources = Vec::with_capacity(count);
    let mut last = reference;
    for j in (0..reference).rev() {
        if sources.len() == count {
            break;
        }
        if finite(&extrinsics[j]) && pose_distance(&extrinsics[last], &extrinsics[j]).0 >= distance {
            sources.push(j);
            last = j;
        }
    }
    sources
}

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
        Self::open_with(root, num_sources, SourceRule::Overlap)
    }

    /// [`Self::open`] with sources by `rule`.
    pub fn open_with(root: &Path, num_sources: usize, rule: SourceRule) -> Result<Self> {
        if ColmapScene::holds_input(root) || !root.is_dir() {
            return Self::from_scenes_with(vec![ColmapScene::detect(root, None)?], num_sources, rule);
        }
        let names = list_dirs(root, |_| true)?;
        let scenes =
            names.iter().map(|n| root.join(n)).filter(|p| ColmapScene::holds_input(p)).map(|p| ColmapScene::detect(&p, None)).collect::<Result<Vec<_>>>()?;
        if scenes.is_empty() {
            // The error of the root itself lists what was looked for.
            return Err(ColmapScene::detect(root, None).err().unwrap_or_else(|| DataError::Invalid(format!("{}: no scene", root.display()))));
        }
        Self::from_scenes_with(scenes, num_sources, rule)
    }

    /// The samples of `scene` ([`Self::from_scenes`] of one).
    pub fn from_scene(scene: ColmapScene, num_sources: usize) -> Result<Self> {
        Self::from_scenes(vec![scene], num_sources)
    }

    /// The samples of `scenes`: each view with a depth file and at least
    /// `num_sources` overlapping views.
    pub fn from_scenes(scenes: Vec<ColmapScene>, num_sources: usize) -> Result<Self> {
        Self::from_scenes_with(scenes, num_sources, SourceRule::Overlap)
    }

    /// The samples of `scenes`: each view with a depth file and at least
    /// `num_sources` sources by `rule` (views in the scene's order, which
    /// for a posed video is the frame order of `poses.txt`).
    pub fn from_scenes_with(scenes: Vec<ColmapScene>, num_sources: usize, rule: SourceRule) -> Result<Self> {
        check_num_sources(num_sources)?;
        let mut dropped = DropReport::default();
        let mut entries = Vec::new();
        for (s, scene) in scenes.iter().enumerate() {
            let extrinsics: Vec<Mat4> = scene.views().iter().map(|v| v.extrinsic).collect();
            for r in 0..scene.len() {
                if scene.depth_file(r).is_none() {
                    dropped.add(DropReason::NoDepthFile, 1);
                    continue;
                }
                if let SourceRule::Keyframes { distance } = rule {
                    let sources = keyframe_sources(&extrinsics, r, num_sources, distance);
                    if sources.len() < num_sources {
                        dropped.add(DropReason::FewKeyframes { wanted: num_sources }, 1);
                    } else {
                        entries.push((s, r, sources));
                    }
                    continue;
                }
                let sources: Vec<usize> = scene.best_sources(r, num_sources).into_iter().map(|c| c.index).collect();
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

    /// The (reference, sources) view indices of sample `index` in its scene.
    pub fn views_of(&self, index: usize) -> (&ColmapScene, usize, &[usize]) {
        let (s, r, sources) = &self.entries[index];
        (&self.scenes[*s], *r, sources)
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

    /// A camera at `x` on the x axis, turned `yaw` radians about y.
    fn camera_at(x: f64, yaw: f64) -> Mat4 {
        let (s, c) = yaw.sin_cos();
        let r = [[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]];
        // Extrinsic [R | −R·centre] for a centre at (x, 0, 0).
        let mut e = crate::geometry::IDENTITY4;
        for i in 0..3 {
            for j in 0..3 {
                e[i][j] = r[i][j];
            }
            e[i][3] = -r[i][0] * x;
        }
        e
    }

    #[test]
    fn pose_distance_is_dvmvs_measure() {
        let (combined, r, t) = pose_distance(&camera_at(0.0, 0.0), &camera_at(0.3, 0.0));
        assert!((t - 0.3).abs() < 1e-12 && r.abs() < 1e-7 && (combined - 0.3).abs() < 1e-7, "{combined} {r} {t}");
        // A turn by θ in place: trace R = 1 + 2cos θ, R_measure = sqrt(2(1 − (1 + 2cos θ)/3)).
        let theta: f64 = 0.5;
        let (combined, r, t) = pose_distance(&camera_at(1.0, 0.0), &camera_at(1.0, theta));
        let expected = (2.0 * (1.0 - (1.0 + 2.0 * theta.cos()) / 3.0)).sqrt();
        assert!(t < 1e-12 && (r - expected).abs() < 1e-12 && (combined - expected).abs() < 1e-12, "{r} vs {expected}");
    }

    #[test]
    fn keyframe_sources_are_previous_frames_far_enough_from_the_next_chosen() {
        // Centres at x = 0, 0.05, 0.1, 0.3, 0.32, 0.5: frame 5's sources walk
        // back: 4 is 0.18 from 5 (taken), 3 only 0.02 from 4 (skipped), 2 is
        // 0.22 from 4 (taken), 1 only 0.05 from 2, 0 is 0.1 from 2 (taken).
        let poses: Vec<Mat4> = [0.0, 0.05, 0.1, 0.3, 0.32, 0.5].iter().map(|&x| camera_at(x, 0.0)).collect();
        assert_eq!(keyframe_sources(&poses, 5, 3, 0.1), vec![4, 2, 0]);
        assert_eq!(keyframe_sources(&poses, 5, 2, 0.1), vec![4, 2], "the most recent ones");
        assert_eq!(keyframe_sources(&poses, 2, 2, 0.1), vec![0], "too few before frame 2");
        assert!(keyframe_sources(&poses, 0, 1, 0.1).is_empty(), "no frame before the first");
        // A turn counts as well as a move: frame 1 in place of frame 0, turned.
        let turned = vec![camera_at(0.0, 0.0), camera_at(0.0, 0.3)];
        assert_eq!(keyframe_sources(&turned, 1, 1, 0.1), vec![0]);
        // Lost tracking is skipped.
        let mut lost = poses.clone();
        lost[4][0][3] = f64::NAN;
        assert_eq!(keyframe_sources(&lost, 5, 2, 0.1), vec![3, 2]);
    }
}
