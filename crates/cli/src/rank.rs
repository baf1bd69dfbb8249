use std::path::PathBuf;

use ramdepth_apps::eval::EvalConfig;
use ramdepth_apps::rank::{pruning_experiment, rank_sample, write_pruning, RankedSource};
use ramdepth_data::{ColmapScene, ViewSelectionOptions};

use crate::weights::{images_dir, Weights};

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    weights: Weights,
    /// A dataset: an eval config (configs/eval/); --sources overrides its count.
    #[arg(long, conflicts_with = "colmap")]
    config: Option<PathBuf>,
    /// Sample index in the eval config's split.
    #[arg(long, default_value_t = 0)]
    sample: usize,
    /// Or a COLMAP text model with --reference.
    #[arg(long)]
    colmap: Option<PathBuf>,
    #[arg(long)]
    images: Option<PathBuf>,
    /// Reference image name (COLMAP).
    #[arg(long)]
    reference: Option<String>,
    /// Sources to rank (COLMAP: the best by pose overlap; dataset: overrides the config).
    #[arg(long)]
    sources: Option<usize>,
    /// Iterations = cycles × sources.
    #[arg(long, default_value_t = 10)]
    cycles: usize,
    /// Also run the view-pruning experiment (dataset only): RMSE keeping
    /// the top-k ranked sources versus k random ones.
    #[arg(long)]
    prune: bool,
    /// Samples of the pruning experiment.
    #[arg(long, default_value_t = 8)]
    prune_samples: usize,
    /// Random draws per k in the pruning experiment.
    #[arg(long, default_value_t = 3)]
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

pub fn run(args: Args) -> Result<(), String> {
    let (model, _, device) = args.weights.load()?;
    std::fs::create_dir_all(&args.out).map_err(|e| format!("{}: {e}", args.out.display()))?;
    let (reference, ranked) = if let Some(config) = &args.config {
        let mut eval = EvalConfig::from_file(config).map_err(|e| e.to_string())?;
        if let Some(n) = args.sources {
            eval.data.sources = n;
        }
        let dataset = eval.open().map_err(|e| e.to_string())?;
        if args.sample >= dataset.len() {
            return Err(format!("--sample {}: the split has {} samples", args.sample, dataset.len()));
        }
        let sample = dataset.sample(args.sample).map_err(|e| e.to_string())?;
        let id = sample.id.to_string();
        let n = sample.num_sources();
        let (_, _, ranked) = rank_sample(&model, sample, &eval.pipeline(), args.cycles * n, &device).map_err(|e| e.to_string())?;
        if args.prune {
            let rows = pruning_experiment(&model, &*dataset, &eval.pipeline(), args.cycles, args.prune_samples, args.draws, 0, &device)
                .map_err(|e| e.to_string())?;
            println!("view pruning over {} samples ({}):\n\n| views | RMSE by rank | RMSE random |\n|---|---|---|", rows.first().map_or(0, |r| r.samples), eval.unit());
            for r in &rows {
                println!("| {} | {:.4} | {:.4} |", r.views, r.rmse_ranked, r.rmse_random);
            }
            write_pruning(&rows, &args.out).map_err(|e| e.to_string())?;
            println!("written {0}/pruning.csv and {0}/pruning.svg\n", args.out.display());
        }
        (id, ranked)
    } else {
        let colmap = args.colmap.as_ref().ok_or("give --config EVAL.toml [--sample I] or --colmap DIR --reference NAME")?;
        if args.prune {
            return Err("--prune needs a dataset with ground truth (--config)".into());
        }
        let name = args.reference.as_ref().ok_or("--colmap needs --reference NAME")?;
        let scene = ColmapScene::open(colmap, &images_dir(colmap, args.images.as_deref())?).map_err(|e| e.to_string())?;
        let r = scene.index_of(name).ok_or(format!("{}: no image named `{name}` in images.txt", colmap.display()))?;
        let candidates: Vec<usize> =
            scene.select_sources(r, &ViewSelectionOptions::default()).into_iter().filter(|c| c.score > 0.0).take(args.sources.unwrap_or(8)).map(|c| c.index).collect();
        if candidates.is_empty() {
            return Err(format!("{name}: no usable source (no other view overlaps it)"));
        }
        let sample = scene.sample(r, &candidates).map_err(|e| e.to_string())?;
        let pipeline = ramdepth_data::Pipeline { fit_multiple: Some((8, ramdepth_data::Fit::Crop)), normalise_poses: true, ..Default::default() };
        let (_, _, ranked) = rank_sample(&model, sample, &pipeline, args.cycles * candidates.len(), &device).map_err(|e| e.to_string())?;
        let ranked = ranked.into_iter().map(|s| RankedSource { view: scene.views()[candidates[s.source]].name.clone(), ..s }).collect();
        (name.clone(), ranked)
    };
    print_ranking(&reference, &ranked);
    let json = args.out.join("rank.json");
    let value = serde_json::json!({ "reference": reference, "sources": ranked });
    std::fs::write(&json, serde_json::to_string_pretty(&value).expect("json")).map_err(|e| format!("{}: {e}", json.display()))?;
    println!("\nwritten {}", json.display());
    Ok(())
}
