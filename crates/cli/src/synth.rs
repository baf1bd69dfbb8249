use std::path::PathBuf;

use anyhow::{Context, Result};
use ramdepth_synth::{Format, Rig, SceneKind, SynthConfig};

#[derive(clap::Args)]
pub struct Args {
    /// Layout: blendedmvs, dtu, tartanair, unreal; or an input of `predict`:
    /// colmap (a COLMAP text model with ground-truth depth), colmap-undistorted
    /// (its images a few pixels apart in size, as `colmap image_undistorter`
    /// writes them), nerfstudio (transforms.json with depth PNGs) or
    /// posed-video (frames, K.txt, poses.txt, depth/).
    #[arg(long)]
    format: Format,
    /// Output folder (the dataset root).
    #[arg(long)]
    out: PathBuf,
    #[arg(value_parser = crate::weights::at_least_one, long, default_value_t = 8)]
    scenes: usize,
    #[arg(value_parser = crate::weights::at_least_one, long, default_value_t = 6)]
    views: usize,
    #[arg(value_parser = crate::weights::at_least_one, long, default_value_t = 160)]
    width: usize,
    #[arg(value_parser = crate::weights::at_least_one, long, default_value_t = 128)]
    height: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// room (floating objects in textured walls) or ground-boxes.
    #[arg(long, default_value = "room")]
    scene: SceneKind,
    /// BlendedMVS and the predict inputs: half-angle (radians) of the cone the
    /// views sit in, i.e. the baseline relative to depth.
    #[arg(long, default_value_t = 0.55)]
    spread: f64,
    /// BlendedMVS and the predict inputs: orbit (views in the cone),
    /// ground-ring (a camera on a mast, views on a small ring) or
    /// ground-track (the mast moved sideways, sources to each view's right);
    /// the last two need --scene ground-boxes.
    #[arg(long, default_value = "orbit")]
    rig: Rig,
    /// UnrealStereo4K: stereo baseline range per scene, MIN,MAX (scene units).
    #[arg(long, value_parser = parse_range, default_value = "0.3,0.3")]
    stereo_baseline: (f64, f64),
    /// A folder of photographs (JPEG or PNG) mapped onto most surfaces
    /// instead of procedural patterns; the repository ships
    /// datasets/textures.
    #[arg(long)]
    textures: Option<PathBuf>,
}

fn parse_range(s: &str) -> Result<(f64, f64)> {
    let (a, b) = s.split_once(',').with_context(|| format!("`{s}`: expected MIN,MAX"))?;
    let num = |v: &str| v.trim().parse::<f64>().with_context(|| format!("`{v}`"));
    Ok((num(a)?, num(b)?))
}

pub fn run(args: Args) -> Result<()> {
    let config = SynthConfig {
        scenes: args.scenes,
        views: args.views,
        width: args.width,
        height: args.height,
        seed: args.seed,
        kind: args.scene,
        spread: args.spread,
        rig: args.rig,
        stereo_baseline: args.stereo_baseline,
        textures: args.textures,
        ..SynthConfig::default()
    };
    let s = ramdepth_synth::write_dataset(args.format, &config, &args.out).with_context(|| format!("writing a synthetic dataset to {}", args.out.display()))?;
    println!(
        "wrote {} views ({} files) of {} scenes to {} in {:.1} s: train {:?}, val {:?}, test {:?}",
        s.views,
        s.files,
        s.train.len() + s.val.len() + s.test.len(),
        s.root.display(),
        s.seconds,
        s.train,
        s.val,
        s.test
    );
    Ok(())
}
