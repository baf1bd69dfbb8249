use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use ramdepth_apps::eval::EvalConfig;
use ramdepth_apps::predict::{predict_scene, write_depth, Outputs, PredictOptions};
use ramdepth_apps::rank::infer_ranked;
use ramdepth_data::{ColmapScene, DepthMap};
use ramdepth_reconstruction::FusionOptions;
use ramdepth_train::data::prepare_sample;
use ramdepth_train::metrics::{image_metrics, table};

use crate::weights::{size, Weights};

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    weights: Weights,
    /// Posed photos: a COLMAP model (the folder with cameras.txt/images.txt
    /// or .bin, or its sparse/ or sparse/0/), a nerfstudio / instant-ngp
    /// transforms.json (the file or its folder), or a posed video folder
    /// (frames, K.txt, poses.txt); told apart by what the folder holds.
    #[arg(long, visible_alias = "colmap", conflicts_with = "config")]
    scene: Option<PathBuf>,
    /// Images folder of a COLMAP model (default: `images` beside it).
    #[arg(long)]
    images: Option<PathBuf>,
    /// Or a dataset sample: an eval config (configs/eval/) and --sample.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Sample index in the eval config's split.
    #[arg(long, default_value_t = 0)]
    sample: usize,
    /// Output folder (default runs/predict).
    #[arg(long, default_value = "runs/predict")]
    out: PathBuf,
    /// Only these references (image names; repeatable). Default: every view.
    #[arg(long)]
    reference: Vec<String>,
    /// Sources per reference.
    #[arg(value_parser = crate::weights::at_least_one, long, default_value_t = 4)]
    sources: usize,
    /// Candidates by pose overlap, ranked by keyframe score before keeping --sources.
    #[arg(value_parser = crate::weights::at_least_one, long, default_value_t = 8)]
    candidates: usize,
    /// Iterations = cycles × sources.
    #[arg(value_parser = crate::weights::at_least_one, long, default_value_t = 10)]
    cycles: usize,
    /// Inference size WxH (multiples of 8); default: the images' size,
    /// scaled down to --max-side, cropped to a multiple of 8.
    #[arg(long)]
    size: Option<String>,
    /// Without --size: the longest side images are scaled down to (default
    /// 512 for the shipped model, chosen on synthetic scenes; 1600 for
    /// weights given with --checkpoint).
    #[arg(long)]
    max_side: Option<usize>,
    /// Refuse a prediction estimated to need more than this many GiB
    /// (default: the memory free on this machine).
    #[arg(long)]
    max_memory: Option<f64>,
    /// Turn pose normalisation off (only for weights trained without it).
    #[arg(long)]
    no_normalize_poses: bool,
    /// Depth files to write.
    #[arg(long, value_delimiter = ',', default_value = "pfm,exr,npy,png")]
    formats: Vec<String>,
    /// Write no fused point cloud.
    #[arg(long)]
    no_ply: bool,
    /// Fusion: other views a point must be consistent in.
    #[arg(long, default_value_t = 2)]
    min_views: usize,
    /// Fusion: largest reprojection error in pixels.
    #[arg(long, default_value_t = 1.0)]
    max_reproj: f64,
    /// Fusion: largest relative depth difference.
    #[arg(long, default_value_t = 0.01)]
    max_rel_depth: f64,
    /// Rank the candidates at the inference size, not at half of it above
    /// 384 pixels (about four times the ranking's time there).
    #[arg(long)]
    rank_full_size: bool,
    #[arg(long)]
    quiet: bool,
}

fn outputs(formats: &[String]) -> Result<Outputs> {
    let mut o = Outputs { pfm: false, exr: false, npy: false, png: false };
    for f in formats {
        match f.as_str() {
            "pfm" => o.pfm = true,
            "exr" => o.exr = true,
            "npy" => o.npy = true,
            "png" => o.png = true,
            other => bail!("--formats: unknown format `{other}` (expected pfm, exr, npy, png)"),
        }
    }
    Ok(o)
}

pub fn run(args: Args) -> Result<()> {
    let (model, model_config, device) = args.weights.load()?;
    let max_side = args.max_side.unwrap_or(if args.weights.checkpoint.is_none() {
        ramdepth_apps::interchange::SHIPPED_MAX_SIDE
    } else {
        ramdepth_apps::predict::DEFAULT_MAX_SIDE
    });
    if max_side < 8 {
        bail!("--max-side {max_side}: expected at least 8 pixels");
    }
    let max_memory = args
        .max_memory
        .map(|g| ramdepth_runtime::memory::gib_to_bytes(g).with_context(|| format!("--max-memory {g}: expected a positive number of GiB")))
        .transpose()?;
    let outputs = outputs(&args.formats)?;
    let size = args.size.as_deref().map(size).transpose().context("--size")?;
    if let Some(config) = &args.config {
        return predict_sample(&args, config, &model, &device, outputs);
    }
    let path = args.scene.as_ref().context("give --scene DIR (a COLMAP model, a transforms.json or a posed video folder) or --config EVAL.toml --sample I")?;
    let scene = ColmapScene::detect(path, args.images.as_deref()).context("reading the posed photos")?;
    if scene.unposed() > 0 {
        println!("left out {} frame(s) whose pose in poses.txt is not finite (lost tracking)", scene.unposed());
    }
    let options = PredictOptions {
        sources: args.sources,
        candidates: args.candidates,
        cycles: args.cycles,
        size,
        max_side: Some(max_side),
        max_memory,
        model_config: Some(model_config),
        normalize_poses: !args.no_normalize_poses,
        references: args.reference.clone(),
        outputs,
        fusion: (!args.no_ply).then_some(FusionOptions {
            min_views: args.min_views,
            max_reproj_px: args.max_reproj,
            max_rel_depth: args.max_rel_depth,
            ..FusionOptions::default()
        }),
        rank_full_size: args.rank_full_size,
        quiet: args.quiet,
    };
    // Say the size: the shipped model's default scales most photos down.
    let at = match size {
        Some((w, h)) => format!("at {w}×{h}"),
        None => format!("at most {max_side} px on the longer side (--max-side; the depth comes back at each photo's size)"),
    };
    println!(
        "predicting {} view(s) of {} ({}) with {} sources each, {at}",
        if args.reference.is_empty() { scene.len() } else { args.reference.len() },
        scene.name(),
        scene.input().describe(),
        args.sources
    );
    let report = predict_scene(&model, &scene, &options, &args.out, &device).with_context(|| format!("predicting {}", scene.name()))?;
    println!("| view | sources (by keyframe score) | median depth |\n|---|---|---|");
    for v in &report.views {
        let sources: Vec<String> = v.sources.iter().map(|s| format!("{} ({:.3})", s.view, s.score)).collect();
        println!("| {} | {} | {:.4} |", v.name, sources.join(", "), v.median_depth);
    }
    if let Some(m) = &report.metrics {
        println!("against the input's depth files ({} view(s)): MAE {:.4}, RMSE {:.4}, relative MAE {:.3}", m.images, m.mae, m.rmse, m.rel_mae);
    }
    if let Some(c) = &report.sparse {
        println!(
            "against the sparse points ({} points): median relative error {:.3} (a constant at each view's median point depth: {:.3}), mean over views",
            c.points, c.median_rel_error, c.constant_median_rel_error
        );
    }
    if !report.skipped.is_empty() {
        println!("skipped (no usable source): {}", report.skipped.join(", "));
    }
    if let Some(ply) = &report.point_cloud {
        println!("point cloud: {} points in {}", report.points, ply.display());
    }
    println!("depth maps in {}/depth, report {}/predict.json ({:.1} s)", args.out.display(), args.out.display(), report.seconds);
    Ok(())
}

/// A dataset sample: depth files and, where the sample has ground truth, its metrics.
fn predict_sample(args: &Args, config: &std::path::Path, model: &ramdepth_model::RamDepth, device: &burn::tensor::Device, outputs: Outputs) -> Result<()> {
    let eval = EvalConfig::from_file(config)?;
    let dataset = eval.open().with_context(|| format!("opening the dataset of {}", config.display()))?;
    if args.sample >= dataset.len() {
        bail!("--sample {}: the split has {} samples", args.sample, dataset.len());
    }
    let sample = dataset.sample(args.sample).with_context(|| format!("--sample {}", args.sample))?;
    let id = sample.id.to_string();
    let p = prepare_sample(sample, &eval.pipeline(), args.sample, device).with_context(|| format!("preparing {id}"))?;
    let (depth, ranked) = infer_ranked(model, &p, eval.iterations());
    let (w, h, gt) = (p.sample.width(), p.sample.height(), p.gt);
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let stem = format!("sample{:05}", args.sample);
    let files = write_depth(&args.out, &stem, &DepthMap::from_raw(w, h, depth.clone()), outputs).context("writing the depth maps")?;
    println!("{id}: sources by keyframe score: {}", ranked.iter().map(|s| format!("{} ({:.3})", s.view, s.score)).collect::<Vec<_>>().join(", "));
    print!("{}", table(&[(id, image_metrics(&depth, &gt))]));
    for f in files {
        println!("written {}", f.display());
    }
    Ok(())
}
