//! The synthetic world of ramdepth (`ramdepth synth`): scenes of textured
//! boxes ray-cast on the CPU with exact depth and supersampled colour, seen
//! by the rigs of each dataset ([`rig`]), and written in the four real
//! on-disk layouts with their units and conventions, so every loader of
//! `ramdepth-data` can be exercised (and a model trained) without the real
//! downloads; and as the inputs of `ramdepth predict`: a COLMAP text model
//! ([`colmap`]), one whose images differ in size as `colmap
//! image_undistorter` writes them, a nerfstudio `transforms.json` and a
//! posed video folder ([`posed`]).
//!
//! [`generate`] renders a dataset in memory (tests compare loaders against
//! it), [`write()`] lays it out on disk, [`write_dataset`] does both.
//!
//! A crate of its own because nothing that reads data needs it: it writes
//! through the formats of `ramdepth-data` (and uses its [`Camera`]), and
//! `ramdepth-data` never depends on it.

#![warn(missing_docs)]

pub mod blendedmvs;
pub mod colmap;
pub mod dtu;
pub mod posed;
pub mod render;
pub mod rig;
pub mod scene;
pub mod tartanair;
pub mod texture;
pub mod unreal;

use std::path::{Path, PathBuf};
use std::time::Instant;

use ramdepth_data::rng::SeededRng;
use rand::{Rng, SeedableRng};

pub use rig::Rig;
pub use scene::SceneKind;

use ramdepth_data::camera::Camera;
use ramdepth_data::datasets::{Split, UnrealDisparity};
use ramdepth_data::error::{DataError, Result};
use ramdepth_data::formats::pair::PairEntry;
use ramdepth_data::sample::{Image, ViewId};

/// Which layout to write.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// BlendedMVS low-res layout.
    BlendedMvs,
    /// DTU, MVSNet's training and test layouts (both written).
    Dtu,
    /// TartanAir v1.
    TartanAir,
    /// UnrealStereo4K.
    UnrealStereo4k,
    /// A COLMAP text model with its images (and our `depth_gt/`), as a
    /// user's own reconstruction for `ramdepth predict`.
    Colmap,
    /// The COLMAP layout with each image a few pixels smaller than
    /// rendered and its own PINHOLE camera, as `colmap image_undistorter`
    /// writes them.
    ColmapUndistorted,
    /// A nerfstudio `transforms.json` with images and 16-bit depth PNGs.
    Nerfstudio,
    /// A posed video folder: frames, `K.txt`, `poses.txt`, 16-bit depth PNGs.
    PosedVideo,
}

impl Format {
    /// Name used on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Format::BlendedMvs => "blendedmvs",
            Format::Dtu => "dtu",
            Format::TartanAir => "tartanair",
            Format::UnrealStereo4k => "unreal",
            Format::Colmap => "colmap",
            Format::ColmapUndistorted => "colmap-undistorted",
            Format::Nerfstudio => "nerfstudio",
            Format::PosedVideo => "posed-video",
        }
    }

    /// Global scale range used when the config gives none: BlendedMVS spans
    /// orders of magnitude (its units are arbitrary), TartanAir and
    /// UnrealStereo4K stay in metres well inside TartanAir's 100 m limit,
    /// DTU is in millimetres (one draw for the whole dataset, its cameras
    /// being shared by all scans). The layouts with millimetre PNG depth
    /// (nerfstudio, posed video) stay in metres too.
    pub fn default_scale_range(self) -> (f64, f64) {
        match self {
            Format::BlendedMvs | Format::Colmap | Format::ColmapUndistorted => (0.1, 100.0),
            Format::Dtu => (150.0, 150.0),
            Format::TartanAir | Format::UnrealStereo4k | Format::Nerfstudio | Format::PosedVideo => (0.5, 4.0),
        }
    }
}

impl std::str::FromStr for Format {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "blendedmvs" => Ok(Format::BlendedMvs),
            "dtu" => Ok(Format::Dtu),
            "tartanair" => Ok(Format::TartanAir),
            "unreal" | "unrealstereo4k" => Ok(Format::UnrealStereo4k),
            "colmap" => Ok(Format::Colmap),
            "colmap-undistorted" => Ok(Format::ColmapUndistorted),
            "nerfstudio" | "transforms" => Ok(Format::Nerfstudio),
            "posed-video" => Ok(Format::PosedVideo),
            other => {
                Err(format!("unknown format `{other}`: expected blendedmvs, dtu, tartanair, unreal, colmap, colmap-undistorted, nerfstudio or posed-video"))
            }
        }
    }
}

/// What to generate.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthConfig {
    /// Number of scenes (scans, trajectories).
    pub scenes: usize,
    /// Views per scene (frames per trajectory; UnrealStereo4K writes two
    /// cameras per frame).
    pub views: usize,
    /// Image width (DTU: of the rectified images; must be divisible by 4).
    pub width: usize,
    /// Image height.
    pub height: usize,
    /// Seed of everything random.
    pub seed: u64,
    /// Scene kind.
    pub kind: SceneKind,
    /// Global scale range (log-uniform); `None` = [`Format::default_scale_range`].
    pub scale_range: Option<(f64, f64)>,
    /// Sub-pixel samples per axis for anti-aliasing (3 → 9 per pixel).
    pub supersample: usize,
    /// Half-angle (radians) of the cone around the scene's target that
    /// BlendedMVS-like and COLMAP views are placed in: the baseline relative
    /// to depth. 0.55 by default; small values give short baselines.
    pub spread: f64,
    /// How BlendedMVS-like and COLMAP views are placed (`ground-ring` and
    /// `ground-track` need the ground-boxes scene kind).
    pub rig: Rig,
    /// UnrealStereo4K: range of the stereo baseline in scene units before
    /// the global scale, drawn log-uniformly per scene. A fixed baseline
    /// (the default, 0.3) lets a network read the pose-normalised depth off
    /// texture scale alone; a range makes it a matching problem.
    pub stereo_baseline: (f64, f64),
    /// UnrealStereo4K disparity files: full-resolution `.npy` (K in the
    /// files at the image size) or RAMDepth's quarter-resolution PNG copy
    /// (K in the files at 4× the image size, as the real 4K files).
    pub unreal_disparity: UnrealDisparity,
    /// A folder of photographs (JPEG or PNG) mapped onto most surfaces
    /// instead of procedural patterns (`datasets/textures` ships some);
    /// `None` keeps every surface procedural.
    pub textures: Option<PathBuf>,
}

impl Default for SynthConfig {
    /// 8 scenes × 6 views of 160×128 rooms: seconds to generate.
    fn default() -> Self {
        Self {
            scenes: 8,
            views: 6,
            width: 160,
            height: 128,
            seed: 0,
            kind: SceneKind::Room,
            scale_range: None,
            supersample: 3,
            spread: 0.55,
            rig: Rig::Orbit,
            stereo_baseline: (unreal::BASELINE, unreal::BASELINE),
            unreal_disparity: UnrealDisparity::FullResNpy,
            textures: None,
        }
    }
}

/// One rendered view, in the dataset's units.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthView {
    /// View id / frame index and camera.
    pub id: ViewId,
    /// The camera, world scaled to the dataset's unit.
    pub camera: Camera,
    /// Colour in [0, 1].
    pub image: Image,
    /// Depth (camera z) in the dataset's unit; 0 where the ray hit nothing.
    pub depth: Vec<f32>,
}

/// A depth map rendered at a resolution other than the images' (DTU's
/// quarter-size training depth).
#[derive(Clone, Debug, PartialEq)]
pub struct SynthDepth {
    /// View id.
    pub id: ViewId,
    /// The camera of the depth map.
    pub camera: Camera,
    /// Depth in the dataset's unit; 0 where nothing.
    pub depth: Vec<f32>,
}

/// One scene (scan, trajectory).
#[derive(Clone, Debug, PartialEq)]
pub struct SynthScene {
    /// Name as the layout spells it (`5b7a…`, `scan2`, `synthroom/Easy/P000`, `00000`).
    pub name: String,
    /// Train, Val or Test.
    pub split: Split,
    /// The global scale it was drawn with.
    pub scale: f64,
    /// The views.
    pub views: Vec<SynthView>,
    /// View ranking (BlendedMVS, DTU); empty otherwise.
    pub pairs: Vec<PairEntry>,
    /// Extra depth maps (DTU's quarter-size ones); empty otherwise.
    pub low_res_depth: Vec<SynthDepth>,
}

/// A generated dataset, in memory.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthDataset {
    /// Layout it is meant for.
    pub format: Format,
    /// How it was generated.
    pub config: SynthConfig,
    /// The scenes.
    pub scenes: Vec<SynthScene>,
}

/// What [`write()`] produced.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthSummary {
    /// Layout.
    pub format: Format,
    /// Root folder.
    pub root: PathBuf,
    /// Scene names per split.
    pub train: Vec<String>,
    /// Validation scenes.
    pub val: Vec<String>,
    /// Test scenes.
    pub test: Vec<String>,
    /// Views written (images of distinct cameras/frames).
    pub views: usize,
    /// Files written.
    pub files: usize,
    /// Wall-clock seconds of generation and writing.
    pub seconds: f64,
}

impl std::fmt::Display for SynthSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} synthetic {} scenes ({} train, {} val, {} test), {} views, {} files in {} ({:.1} s)",
            self.train.len() + self.val.len() + self.test.len(),
            self.format.name(),
            self.train.len(),
            self.val.len(),
            self.test.len(),
            self.views,
            self.files,
            self.root.display(),
            self.seconds
        )
    }
}

/// Split of scene `i` of `n`: the last is Test and the one before Val once
/// there are enough scenes; the rest Train.
fn split_of(i: usize, n: usize) -> Split {
    match (n, n - 1 - i) {
        (1, _) => Split::Train,
        (2, 0) => Split::Val,
        (_, 0) if n >= 3 => Split::Test,
        (_, 1) if n >= 3 => Split::Val,
        _ => Split::Train,
    }
}

fn draw_scale(range: (f64, f64), rng: &mut impl Rng) -> f64 {
    let (a, b) = range;
    if a == b {
        a
    } else {
        (rng.random_range(a.ln()..b.ln())).exp()
    }
}

/// Renders a view and scales it to the dataset's unit.
fn render_view(scene: &scene::Scene, cam: &Camera, scale: f64, ss: usize, id: ViewId) -> SynthView {
    let (image, depth) = render::render(scene, cam, ss);
    SynthView { id, camera: cam.scaled(scale), image, depth: depth.into_iter().map(|d| (f64::from(d) * scale) as f32).collect() }
}

fn check(config: &SynthConfig) -> Result<()> {
    let bad = |m: &str| Err(DataError::Invalid(format!("synthetic config: {m}")));
    if config.scenes == 0 || config.views == 0 {
        return bad("needs at least one scene and one view");
    }
    if config.width < 8 || config.height < 8 {
        return bad("images must be at least 8×8");
    }
    let (a, b) = config.scale_range.unwrap_or((1.0, 1.0));
    if !(a > 0.0 && b >= a && b.is_finite()) {
        return bad("scale range must be 0 < min ≤ max");
    }
    let (a, b) = config.stereo_baseline;
    if !(a > 0.0 && b >= a && b.is_finite()) {
        return bad("stereo baseline range must be 0 < min ≤ max");
    }
    if config.rig.needs_ground() && config.kind != SceneKind::GroundBoxes {
        return bad("the ground-ring and ground-track rigs need the ground-boxes scene kind");
    }
    Ok(())
}

/// Renders a dataset in memory.
pub fn generate(format: Format, config: &SynthConfig) -> Result<SynthDataset> {
    check(config)?;
    let mut rng = SeededRng::seed_from_u64(config.seed ^ 0x5E_ED0F_DA7A);
    let range = config.scale_range.unwrap_or(format.default_scale_range());
    let photos = config.textures.as_deref().map(texture::read_photos).transpose()?.unwrap_or_default();
    let p = &photos;
    let scenes = match format {
        Format::BlendedMvs => blendedmvs::generate(config, p, range, &mut rng),
        Format::Dtu => dtu::generate(config, p, range, &mut rng)?,
        Format::TartanAir => tartanair::generate(config, p, range, &mut rng),
        Format::UnrealStereo4k => unreal::generate(config, p, range, &mut rng),
        Format::Colmap | Format::Nerfstudio | Format::PosedVideo => colmap::generate(config, p, range, &mut rng),
        Format::ColmapUndistorted => posed::generate_undistorted(config, p, range, &mut rng),
    };
    Ok(SynthDataset { format, config: config.clone(), scenes })
}

/// Counts files as they are written.
#[derive(Default)]
struct Files(usize);

impl Files {
    fn add(&mut self, r: Result<()>) -> Result<()> {
        r?;
        self.0 += 1;
        Ok(())
    }
}

/// Writes a generated dataset under `out` (created if needed).
pub fn write(dataset: &SynthDataset, out: &Path) -> Result<SynthSummary> {
    let start = Instant::now();
    std::fs::create_dir_all(out).map_err(|e| DataError::io(out, e))?;
    let mut files = Files::default();
    match dataset.format {
        Format::BlendedMvs => blendedmvs::write(dataset, out, &mut files)?,
        Format::Dtu => dtu::write(dataset, out, &mut files)?,
        Format::TartanAir => tartanair::write(dataset, out, &mut files)?,
        Format::UnrealStereo4k => unreal::write(dataset, out, &mut files)?,
        Format::Colmap | Format::ColmapUndistorted => colmap::write(dataset, out, &mut files)?,
        Format::Nerfstudio => posed::write_transforms(dataset, out, &mut files)?,
        Format::PosedVideo => posed::write_posed_video(dataset, out, &mut files)?,
    }
    let names = |s: Split| dataset.scenes.iter().filter(|sc| sc.split == s).map(|sc| sc.name.clone()).collect();
    Ok(SynthSummary {
        format: dataset.format,
        root: out.to_path_buf(),
        train: names(Split::Train),
        val: names(Split::Val),
        test: names(Split::Test),
        views: dataset.scenes.iter().map(|s| s.views.len()).sum(),
        files: files.0,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// Generates and writes a dataset: the entry point of `ramdepth synth`.
pub fn write_dataset(format: Format, config: &SynthConfig, out: &Path) -> Result<SynthSummary> {
    let start = Instant::now();
    let dataset = generate(format, config)?;
    let mut summary = write(&dataset, out)?;
    summary.seconds = start.elapsed().as_secs_f64();
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_of_scenes() {
        assert_eq!(split_of(0, 1), Split::Train);
        assert_eq!((split_of(0, 2), split_of(1, 2)), (Split::Train, Split::Val));
        let eight: Vec<Split> = (0..8).map(|i| split_of(i, 8)).collect();
        assert_eq!(eight.iter().filter(|s| **s == Split::Train).count(), 6);
        assert_eq!((eight[6].clone(), eight[7].clone()), (Split::Val, Split::Test));
    }

    #[test]
    fn format_and_kind_names_parse() {
        for f in [
            Format::BlendedMvs,
            Format::Dtu,
            Format::TartanAir,
            Format::UnrealStereo4k,
            Format::Colmap,
            Format::ColmapUndistorted,
            Format::Nerfstudio,
            Format::PosedVideo,
        ] {
            assert_eq!(f.name().parse::<Format>().unwrap(), f);
        }
        assert!("eth3d".parse::<Format>().unwrap_err().contains("colmap"));
        assert_eq!("ground-boxes".parse::<SceneKind>().unwrap(), SceneKind::GroundBoxes);
        assert_eq!(SceneKind::Room.name().parse::<SceneKind>().unwrap(), SceneKind::Room);
    }

    #[test]
    fn bad_configs_are_refused() {
        let c = SynthConfig { scenes: 0, ..SynthConfig::default() };
        assert!(generate(Format::BlendedMvs, &c).is_err());
        let c = SynthConfig { scale_range: Some((2.0, 1.0)), ..SynthConfig::default() };
        assert!(generate(Format::TartanAir, &c).is_err());
        let c = SynthConfig { width: 162, ..SynthConfig::default() };
        assert!(generate(Format::Dtu, &c).unwrap_err().to_string().contains("divisible by 4"));
    }

    #[test]
    fn scale_changes_depth_not_images() {
        let base = SynthConfig { scenes: 1, views: 2, width: 32, height: 24, supersample: 1, ..SynthConfig::default() };
        let a = generate(Format::BlendedMvs, &SynthConfig { scale_range: Some((1.0, 1.0)), ..base.clone() }).unwrap();
        let b = generate(Format::BlendedMvs, &SynthConfig { scale_range: Some((10.0, 10.0)), ..base }).unwrap();
        let (va, vb) = (&a.scenes[0].views[1], &b.scenes[0].views[1]);
        assert_eq!(va.image, vb.image);
        for (x, y) in va.depth.iter().zip(&vb.depth) {
            assert!((x * 10.0 - y).abs() <= 1e-5 * y.abs());
        }
        assert!((va.camera.e[0][3] * 10.0 - vb.camera.e[0][3]).abs() < 1e-9);
    }

    #[test]
    fn photographs_texture_the_scenes_deterministically() {
        let textures = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../datasets/textures");
        let base = SynthConfig { scenes: 1, views: 2, width: 48, height: 36, supersample: 1, kind: SceneKind::GroundBoxes, ..SynthConfig::default() };
        let photo = SynthConfig { textures: Some(textures), ..base.clone() };
        let (a, b) = (generate(Format::BlendedMvs, &photo).unwrap(), generate(Format::BlendedMvs, &photo).unwrap());
        assert_eq!(a, b, "same seed, same photographs, same dataset");
        let plain = generate(Format::BlendedMvs, &base).unwrap();
        assert_ne!(a.scenes[0].views[0].image, plain.scenes[0].views[0].image, "the photographs show");
        let missing = SynthConfig { textures: Some(PathBuf::from("no/such/folder")), ..base };
        assert!(generate(Format::BlendedMvs, &missing).unwrap_err().to_string().contains("no/such/folder"));
    }

    /// The default configuration makes scenes of 6 views (how long that
    /// takes is a benchmark's business: `cargo bench --bench loading`).
    #[test]
    fn default_generation_makes_six_views_a_scene() {
        let config = SynthConfig { scenes: 1, ..SynthConfig::default() };
        let d = generate(Format::BlendedMvs, &config).unwrap();
        assert_eq!(d.scenes[0].views.len(), 6);
    }
}
