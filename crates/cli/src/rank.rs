use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use ramdepth_apps::eval::EvalConfig;
use ramdepth_apps::rank::{pruning_experiment, rank_sample, rank_scene_sources, write_pruning, RankedSource};
use ramdepth_apps::AppError;
use ramdepth_data::ColmapScene;

use crate::weights::Weights;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    weights: Weights,
    /// A dataset: an eval config (configs/eval/); --sources overrides its count.
    #[arg(long, conflicts_with = "scene")]
    config: Option<PathBuf>,
    /// Sample index in the eval config's split.
    #[arg(long, default_value_t = 0)]
    sample: usize,
    /// Or posed photos with --reference: a COLMAP model, a transforms.json
    /// or a posed video folder (as `predict --scene`).
    #[arg(long, visible_alias = "colmap")]
    scene: Option<PathBuf>,
    /// Images folder of a COLMAP model (default: `images` beside it).
    #[arg(long)]
    images: Option<PathBuf>,
    /// Reference image name (as the scene names its views).
    #[arg(long)]
    reference: Option<String>,
    /// Sources to rank (posed photos: the best by pose overlap; dataset: overrides the config).
    #[arg(long)]
    sources: Option<usize>,
    /// Iterations = cycles × sources.
    #[arg(value_parser = crate::weights::at_least_one, long, default_value_t = 10)]
    cycles: usize,
    /// Also run the view-pruning experiment (dataset only): RMSE keeping
    /// the top-k ranked sources versus k random ones.
    #[arg(long)]
    prune: bool,
    /// Samples of the pruning experiment.
    #[arg(long, default_value_t = 8)]
    prune_samples: usize,
    /// Random draws per k in the pruning experiment.
    #[arg(value_parser = crate::weights::at_least_one, long, default_value_t = 3)]
    draws: usize,
    /// Output folder for rank.json, pruning.csv and pruning.svg.
    #[arg(long, default_value = "runs/rank")]
    out: PathBuf,
}

fn print_ranking(reference: &str, ranked: &[RankedSource]) {
    println!("keyframe ranking of the sources of {reference}:\n\n| rank | source | score |\n|---|---|---|");
    for r in ranked {
        println!("| {} | {} | {:.4} |", r.rank, r.view, r.score);
    }
}

pub fn run(args: Args) -> Result<()> {
    let (model, _, device) = args.weights.load()?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let (reference, ranked) = if let Some(config) = &args.config {
        let mut eval = EvalConfig::from_file(config)?;
        if let Some(n) = args.sources {
            eval.data.sources = n;
        }
        let dataset = eval.open().with_context(|| format!("opening the dataset of {}", config.display()))?;
        if args.sample >= dataset.len() {
            bail!("--sample {}: the split has {} samples", args.sample, dataset.len());
        }
        let sample = dataset.sample(args.sample).with_context(|| format!("--sample {}", args.sample))?;
        let id = sample.id.to_string();
        let n = sample.num_sources();
        let (_, _, ranked) = rank_sample(&model, sample, &eval.pipeline(), args.cycles * n, &device).with_context(|| format!("ranking {id}"))?;
        if args.prune {
            let rows = pruning_experiment(&model, &*dataset, &eval.pipeline(), args.cycles, args.prune_samples, args.draws, 0, &device)
                .context("the view-pruning experiment")?;
            println!(
                "view pruning over {} samples ({}):\n\n| views | RMSE by rank | RMSE random |\n|---|---|---|",
                rows.first().map_or(0, |r| r.samples),
                eval.unit()
            );
            for r in &rows {
                println!("| {} | {:.4} | {:.4} |", r.views, r.rmse_ranked, r.rmse_random);
            }
            write_pruning(&rows, &args.out)?;
            println!("written {0}/pruning.csv and {0}/pruning.svg\n", args.out.display());
        }
        (id, ranked)
    } else {
        let path = args.scene.as_ref().context("give --config EVAL.toml [--sample I] or --scene DIR --reference NAME")?;
        if args.prune {
            bail!("--prune needs a dataset with ground truth (--config)");
        }
        let name = args.reference.as_ref().context("--scene needs --reference NAME")?;
        let scene = ColmapScene::detect(path, args.images.as_deref()).context("reading the posed photos")?;
        let r = scene.index_of(name).with_context(|| format!("{}: no view named `{name}`", path.display()))?;
        let candidates: Vec<usize> = scene.best_sources(r, args.sources.unwrap_or(8)).into_iter().map(|c| c.index).collect();
        if candidates.is_empty() {
            return Err(AppError::NoUsableSource { name: name.clone() }.into());
        }
        let pipeline = ramdepth_data::Pipeline { fit_multiple: Some((8, ramdepth_data::Fit::Crop)), normalise_poses: true, ..Default::default() };
        let ranked = rank_scene_sources(&model, &scene, r, &candidates, &pipeline, args.cycles, &device).with_context(|| format!("ranking {name}"))?;
        (name.clone(), ranked)
    };
    print_ranking(&reference, &ranked);
    let json = args.out.join("rank.json");
    let value = serde_json::json!({ "reference": reference, "sources": ranked });
    ramdepth_data::error::write_bytes(&json, serde_json::to_string_pretty(&value).expect("json").as_bytes())?;
    println!("\nwritten {}", json.display());
    Ok(())
}
