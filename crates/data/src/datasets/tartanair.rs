//! TartanAir v1: `{env}/{Easy|Hard}/P{nnn}/image_left/{i:06d}_left.png`,
//! `depth_left/{i:06d}_left_depth.npy` (metres, (H, W)), `pose_left.txt`
//! (camera-to-world, NED). Fixed pinhole camera: fx = fy = 320, cx = 320,
//! cy = 240 at 640×480.
//!
//! Protocol: every frame with N predecessors, sources t−1 … t−N, depth
//! beyond 100 m invalid (sky is a large finite depth), no pose normalisation.

use std::path::PathBuf;

use super::{
    check_depth_size, check_not_empty, check_num_sources, check_scenes, image_size, impl_burn_dataset, join, list_dirs, same_size, DropReason, DropReport,
    MultiViewDataset, Split,
};
use crate::error::{DataError, Result};
use crate::formats::npy::read_npy;
use crate::formats::raster::read_image_checked;
use crate::formats::tartanair_pose::read_tartanair_poses;
use crate::geometry::{Mat3, Mat4};
use crate::sample::{DatasetKind, DepthMap, Image, MultiViewSample, SampleId, ViewId};

/// RAMDepth's 32 test trajectories (`env-Difficulty-Pnnn`).
pub const TEST_TRAJECTORIES: [&str; 32] = [
    "abandonedfactory-Easy-P011",
    "abandonedfactory-Hard-P011",
    "abandonedfactory_night-Easy-P013",
    "abandonedfactory_night-Hard-P014",
    "amusement-Easy-P008",
    "amusement-Hard-P007",
    "carwelding-Easy-P007",
    "endofworld-Easy-P009",
    "gascola-Easy-P008",
    "gascola-Hard-P009",
    "hospital-Easy-P036",
    "hospital-Hard-P049",
    "japanesealley-Easy-P007",
    "japanesealley-Hard-P005",
    "neighborhood-Easy-P021",
    "neighborhood-Hard-P017",
    "ocean-Easy-P013",
    "ocean-Hard-P009",
    "office-Hard-P007",
    "office2-Easy-P011",
    "office2-Hard-P010",
    "oldtown-Easy-P007",
    "oldtown-Hard-P008",
    "seasidetown-Easy-P009",
    "seasonsforest-Easy-P011",
    "seasonsforest-Hard-P006",
    "seasonsforest_winter-Easy-P009",
    "seasonsforest_winter-Hard-P018",
    "soulcity-Easy-P012",
    "soulcity-Hard-P009",
    "westerndesert-Easy-P013",
    "westerndesert-Hard-P007",
];

/// RAMDepth's depth limit in metres.
pub const MAX_DEPTH: f32 = 100.0;

/// TartanAir's camera for an image of `width × height`: fx = fy = w/2,
/// cx = w/2, cy = h/2 (a 90° horizontal field of view), which is exactly
/// the published 320, 320, 320, 240 at 640×480.
pub fn tartanair_intrinsics(width: usize, height: usize) -> Mat3 {
    let (w, h) = (width as f64, height as f64);
    [[w / 2.0, 0.0, w / 2.0], [0.0, w / 2.0, h / 2.0], [0.0, 0.0, 1.0]]
}

/// `env-Easy-P011` or `env/Easy/P011` → `env/Easy/P011`.
pub fn trajectory_path(name: &str) -> Result<String> {
    if name.split('/').count() == 3 {
        return Ok(name.to_string());
    }
    let parts: Vec<&str> = name.rsplitn(3, '-').collect();
    if parts.len() != 3 {
        return Err(DataError::Invalid(format!("`{name}` is not a TartanAir trajectory (env-Easy-P000 or env/Easy/P000)")));
    }
    Ok(format!("{}/{}/{}", parts[2], parts[1], parts[0]))
}

/// Options of the TartanAir loader.
#[derive(Clone, Debug, PartialEq)]
pub struct TartanAirOptions {
    /// Dataset root (holding the environment folders).
    pub root: PathBuf,
    /// Test = RAMDepth's 32 trajectories; Train = every trajectory found
    /// that is not a test one; All = every one found; Val is not defined.
    pub split: Split,
    /// Previous frames used as sources (4 in RAMDepth).
    pub num_sources: usize,
    /// Depth beyond this is invalid (100 m in RAMDepth); `None` keeps all.
    pub max_depth: Option<f32>,
    /// (fx, fy, cx, cy) overriding [`tartanair_intrinsics`].
    pub intrinsics: Option<[f64; 4]>,
}

impl TartanAirOptions {
    /// RAMDepth's settings for a split.
    pub fn new(root: impl Into<PathBuf>, split: Split) -> Self {
        Self { root: root.into(), split, num_sources: 4, max_depth: Some(MAX_DEPTH), intrinsics: None }
    }
}

#[derive(Clone, Debug)]
struct Trajectory {
    name: String,
    poses: Vec<Mat4>,
}

/// The TartanAir loader.
#[derive(Clone, Debug)]
pub struct TartanAir {
    options: TartanAirOptions,
    trajectories: Vec<Trajectory>,
    /// (trajectory, reference frame).
    entries: Vec<(usize, usize)>,
    dropped: DropReport,
}

/// Frame indices of the `{i:06}_left.png` files of an `image_left` folder
/// (none if the folder is missing: then samples fail on their images).
fn image_frames(dir: &std::path::Path) -> Result<Vec<usize>> {
    let Ok(read) = std::fs::read_dir(dir) else { return Ok(Vec::new()) };
    let mut frames = Vec::new();
    for entry in read {
        let name = entry.map_err(|e| DataError::io(dir, e))?.file_name();
        if let Some(i) = name.to_str().and_then(|n| n.strip_suffix("_left.png")).and_then(|n| n.parse().ok()) {
            frames.push(i);
        }
    }
    Ok(frames)
}

/// Every `env/Difficulty/Pnnn` under the root that has a pose file.
fn find_trajectories(root: &std::path::Path) -> Result<Vec<String>> {
    let mut out = Vec::new();
    for env in list_dirs(root, |_| true)? {
        for level in list_dirs(&root.join(&env), |n| n == "Easy" || n == "Hard")? {
            for p in list_dirs(&join(root, &[&env, &level]), |n| n.starts_with('P'))? {
                if join(root, &[&env, &level, &p, "pose_left.txt"]).is_file() {
                    out.push(format!("{env}/{level}/{p}"));
                }
            }
        }
    }
    Ok(out)
}

impl TartanAir {
    /// Finds the split's trajectories and reads their pose files. Frames
    /// with fewer than `num_sources` predecessors are left out and counted
    /// in [`Self::dropped`]; a split left with no sample is
    /// [`DataError::EmptySplit`]. A pose file shorter than its image folder
    /// is refused, naming the first frame without a pose: its images would
    /// otherwise be evaluated against the wrong cameras, or silently not at
    /// all.
    pub fn open(options: TartanAirOptions) -> Result<Self> {
        check_num_sources(options.num_sources)?;
        let root = &options.root;
        let test: Vec<String> = TEST_TRAJECTORIES.iter().map(|t| trajectory_path(t)).collect::<Result<_>>()?;
        let names: Vec<String> = match &options.split {
            Split::Test => test,
            Split::Train => find_trajectories(root)?.into_iter().filter(|t| !test.contains(t)).collect(),
            Split::All => find_trajectories(root)?,
            Split::Val => return Err(DataError::Invalid("TartanAir has no validation split: name trajectories with Split::Scenes".into())),
            Split::Scenes(s) => s.iter().map(|t| trajectory_path(t)).collect::<Result<_>>()?,
        };
        check_scenes(root, &options.split, &names, |t| root.join(t).is_dir())?;
        let mut trajectories = Vec::new();
        let mut entries = Vec::new();
        let mut dropped = DropReport::default();
        for name in names {
            let pose_file = root.join(&name).join("pose_left.txt");
            let poses = read_tartanair_poses(&pose_file)?;
            let unposed: Vec<usize> = image_frames(&root.join(&name).join("image_left"))?.into_iter().filter(|&f| f >= poses.len()).collect();
            if let Some(first) = unposed.iter().min() {
                return Err(DataError::format(
                    &pose_file,
                    format!(
                        "{} pose line(s), but image_left/{first:06}_left.png has no pose (line {} is missing; {} image(s) without one)",
                        poses.len(),
                        first + 1,
                        unposed.len()
                    ),
                ));
            }
            for t in options.num_sources..poses.len() {
                entries.push((trajectories.len(), t));
            }
            dropped.add(DropReason::FewPreviousFrames { wanted: options.num_sources }, options.num_sources.min(poses.len()));
            trajectories.push(Trajectory { name, poses });
        }
        check_not_empty(entries.len(), "TartanAir", root, &options.split, &dropped)?;
        Ok(Self { options, trajectories, entries, dropped })
    }

    /// What [`Self::open`] left out of the split, and why.
    pub fn dropped(&self) -> &DropReport {
        &self.dropped
    }

    /// The options it was opened with.
    pub fn options(&self) -> &TartanAirOptions {
        &self.options
    }

    fn frames(&self, index: usize) -> (&Trajectory, Vec<usize>) {
        let (t, r) = self.entries[index];
        (&self.trajectories[t], (0..=self.options.num_sources).map(|k| r - k).collect())
    }

    fn image_path(&self, traj: &Trajectory, frame: usize) -> PathBuf {
        self.options.root.join(&traj.name).join("image_left").join(format!("{frame:06}_left.png"))
    }

    fn depth(&self, traj: &Trajectory, frame: usize, image_wh: (usize, usize)) -> Result<DepthMap> {
        let path = self.options.root.join(&traj.name).join("depth_left").join(format!("{frame:06}_left_depth.npy"));
        let array = read_npy(&path)?;
        let (w, h) = array.image_size(&path)?;
        check_depth_size(&path, (w, h), &self.image_path(traj, frame), image_wh)?;
        let mut depth = DepthMap::from_raw(w, h, array.to_f32());
        if let Some(max) = self.options.max_depth {
            depth.mask_where(|d| d > max);
        }
        Ok(depth)
    }

    fn intrinsics(&self, width: usize, height: usize) -> Mat3 {
        match self.options.intrinsics {
            Some([fx, fy, cx, cy]) => [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]],
            None => tartanair_intrinsics(width, height),
        }
    }
}

impl MultiViewDataset for TartanAir {
    fn len(&self) -> usize {
        self.entries.len()
    }

    fn sample_id(&self, index: usize) -> SampleId {
        let (traj, frames) = self.frames(index);
        SampleId {
            dataset: DatasetKind::TartanAir,
            scene: traj.name.clone(),
            reference: ViewId::new(frames[0]),
            sources: frames[1..].iter().map(|&f| ViewId::new(f)).collect(),
            light: None,
        }
    }

    fn sample(&self, index: usize) -> Result<MultiViewSample> {
        let (traj, frames) = self.frames(index);
        // Sizes from the headers first: the depth map is checked against the
        // reference's, every source's against it, and only then is any
        // image decoded.
        let (w, h) = image_size(&self.image_path(traj, frames[0]))?;
        let depth = self.depth(traj, frames[0], (w, h))?;
        let mut images: Vec<Image> = Vec::with_capacity(frames.len());
        for &f in &frames {
            let path = self.image_path(traj, f);
            images.push(read_image_checked(&path, |iw, ih| same_size(&path, (iw, ih), (w, h)))?);
        }
        let reference = images.remove(0);
        Ok(MultiViewSample {
            reference,
            sources: images,
            intrinsics: vec![self.intrinsics(w, h); frames.len()],
            extrinsics: frames.iter().map(|&f| traj.poses[f]).collect(),
            depth,
            scale: 1.0,
            id: self.sample_id(index),
        })
    }

    fn view_depth(&self, index: usize, view: usize) -> Result<DepthMap> {
        let (traj, frames) = self.frames(index);
        let wh = image_size(&self.image_path(traj, frames[view]))?;
        self.depth(traj, frames[view], wh)
    }

    fn drop_report(&self) -> DropReport {
        self.dropped.clone()
    }
}

impl_burn_dataset!(TartanAir);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intrinsics_match_the_published_camera() {
        assert_eq!(tartanair_intrinsics(640, 480), [[320.0, 0.0, 320.0], [0.0, 320.0, 240.0], [0.0, 0.0, 1.0]]);
    }

    #[test]
    fn trajectory_names() {
        assert_eq!(trajectory_path("abandonedfactory_night-Hard-P014").unwrap(), "abandonedfactory_night/Hard/P014");
        assert_eq!(trajectory_path("office/Easy/P000").unwrap(), "office/Easy/P000");
        assert!(trajectory_path("office").is_err());
        assert_eq!(TEST_TRAJECTORIES.len(), 32);
    }
}
