//! Keyframe ranking (`ramdepth rank`): the score of each source is the mean
//! of its last correlation lookup; higher means more useful. And the
//! paper's view-pruning experiment: keep the k best-ranked sources versus k
//! random ones and compare the error as k shrinks.

use burn::module::Module;
use burn::tensor::Device;
use ramdepth_data::rng::SeededRng;
use ramdepth_data::{ColmapScene, MultiViewDataset, MultiViewSample, Pipeline};
use ramdepth_model::RamDepth;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::Serialize;

use ramdepth_train::data::{prepare_sample, Prepared};
use ramdepth_train::metrics::{image_metrics, DepthMetrics, MetricsMean};

use crate::error::AppError;

/// One source of a reference with its keyframe score.
#[derive(Clone, Debug, Serialize)]
pub struct RankedSource {
    /// 1 = most useful.
    pub rank: usize,
    /// Position among the sample's sources.
    pub source: usize,
    /// The view's name in its dataset (frame index, image name).
    pub view: String,
    pub score: f32,
}

/// The sample restricted to the sources `keep` (in that order).
pub fn select_sources(sample: &MultiViewSample, keep: &[usize]) -> MultiViewSample {
    let mut out = sample.clone();
    out.sources = keep.iter().map(|&i| sample.sources[i].clone()).collect();
    out.intrinsics = std::iter::once(sample.intrinsics[0]).chain(keep.iter().map(|&i| sample.intrinsics[i + 1])).collect();
    out.extrinsics = std::iter::once(sample.extrinsics[0]).chain(keep.iter().map(|&i| sample.extrinsics[i + 1])).collect();
    out.id.sources = keep.iter().map(|&i| sample.id.sources[i]).collect();
    out
}

/// A sample's predicted depth (in the dataset's unit), its ground truth,
/// and its sources ranked by score.
pub type RankedSample = (Vec<f32>, Vec<f32>, Vec<RankedSource>);

/// Runs the model on `sample` and returns its depth in the dataset's unit,
/// the ground truth, and the sources ranked by score.
pub fn rank_sample(model: &RamDepth, sample: MultiViewSample, pipeline: &Pipeline, iterations: usize, device: &Device) -> Result<RankedSample, AppError> {
    let p = prepare_sample(sample, pipeline, 0, device)?;
    let (depth, ranked) = infer_ranked(model, &p, iterations);
    Ok((depth, p.gt, ranked))
}

/// Ranks the sources `candidates` (view indices) of view `reference` of a
/// user's `scene` by keyframe score, `cycles` × candidates iterations: the
/// ranking of `ramdepth rank --scene` and `predict`'s first pass. Each
/// source's `source` is its position in `candidates`, its `view` the
/// view's name.
pub fn rank_scene_sources(
    model: &RamDepth,
    scene: &ColmapScene,
    reference: usize,
    candidates: &[usize],
    pipeline: &Pipeline,
    cycles: usize,
    device: &Device,
) -> Result<Vec<RankedSource>, AppError> {
    let sample = scene.sample(reference, candidates)?;
    let (_, _, ranked) = rank_sample(model, sample, pipeline, cycles * candidates.len(), device)?;
    Ok(ranked.into_iter().map(|s| RankedSource { view: scene.views()[candidates[s.source]].name.clone(), ..s }).collect())
}

/// Inference on a prepared sample: depth in the dataset's unit and the
/// sources ranked by keyframe score.
pub fn infer_ranked(model: &RamDepth, p: &Prepared, iterations: usize) -> (Vec<f32>, Vec<RankedSource>) {
    let names: Vec<String> =
        p.sample.id.sources.iter().map(|v| if v.camera == 0 { v.index.to_string() } else { format!("{}c{}", v.index, v.camera) }).collect();
    let prediction = model.valid().infer(&p.views, iterations);
    let scores = prediction.scores.try_to_vec_as::<f32>().expect("f32 scores");
    let ranked =
        prediction.ranking()[0].iter().enumerate().map(|(r, &i)| RankedSource { rank: r + 1, source: i, view: names[i].clone(), score: scores[i] }).collect();
    let depth = prediction.depth().try_to_vec_as::<f32>().expect("f32 depth").iter().map(|d| d * p.scale).collect();
    (depth, ranked)
}

/// Errors with k of the sources kept.
#[derive(Clone, Debug, Serialize)]
pub struct PruningRow {
    pub views: usize,
    /// Keeping the k best-ranked sources.
    pub rmse_ranked: f64,
    pub mae_ranked: f64,
    /// Keeping k random sources (mean over `random_draws` draws).
    pub rmse_random: f64,
    pub mae_random: f64,
    /// References that contributed.
    pub samples: usize,
}

/// The view-pruning experiment over the first `max_samples` samples:
/// rank with all N sources (10 cycles), then for k = N … 1 rerun with the
/// top-k and with random k sources (`cycles` × k iterations each).
#[allow(clippy::too_many_arguments)]
pub fn pruning_experiment(
    model: &RamDepth,
    dataset: &dyn MultiViewDataset,
    pipeline: &Pipeline,
    cycles: usize,
    max_samples: usize,
    random_draws: usize,
    seed: u64,
    device: &Device,
) -> Result<Vec<PruningRow>, AppError> {
    let count = max_samples.min(dataset.len());
    let n = if count > 0 { dataset.sample(0)?.num_sources() } else { 0 };
    if n < 2 {
        return Err(AppError::TooFewSources { found: n });
    }
    let mut ranked = vec![MetricsMean::default(); n + 1];
    let mut random = vec![MetricsMean::default(); n + 1];
    let mut rng = SeededRng::seed_from_u64(seed);
    let model = model.valid();
    let error = |sample: MultiViewSample, k: usize| -> Result<Option<DepthMetrics>, AppError> {
        let (depth, gt, _) = rank_sample(&model, sample, pipeline, cycles * k, device)?;
        Ok(image_metrics(&depth, &gt))
    };
    for i in 0..count {
        let sample = dataset.sample(i)?;
        if sample.num_sources() != n {
            continue;
        }
        let (_, _, order) = rank_sample(&model, sample.clone(), pipeline, cycles * n, device)?;
        let order: Vec<usize> = order.iter().map(|r| r.source).collect();
        for k in 1..=n {
            if let Some(m) = error(select_sources(&sample, &order[..k]), k)? {
                ranked[k].add(&m);
            }
            let mut draws = MetricsMean::default();
            for _ in 0..random_draws.max(1) {
                let mut pick: Vec<usize> = (0..n).collect();
                pick.shuffle(&mut rng);
                if let Some(m) = error(select_sources(&sample, &pick[..k]), k)? {
                    draws.add(&m);
                }
            }
            if let Some(m) = draws.mean() {
                random[k].add(&DepthMetrics { images: 1, ..m });
            }
        }
    }
    Ok((1..=n)
        .rev()
        .filter_map(|k| {
            let (r, q) = (ranked[k].mean()?, random[k].mean()?);
            Some(PruningRow { views: k, rmse_ranked: r.rmse, mae_ranked: r.mae, rmse_random: q.rmse, mae_random: q.mae, samples: r.images })
        })
        .collect())
}

/// CSV of the pruning rows.
pub fn pruning_csv(rows: &[PruningRow]) -> String {
    let mut out = String::from("views,rmse_ranked,rmse_random,mae_ranked,mae_random,samples\n");
    for r in rows {
        out += &format!("{},{},{},{},{},{}\n", r.views, r.rmse_ranked, r.rmse_random, r.mae_ranked, r.mae_random, r.samples);
    }
    out
}

/// Writes `pruning.csv` and `pruning.svg` (RMSE against views kept).
pub fn write_pruning(rows: &[PruningRow], dir: &std::path::Path) -> Result<(), AppError> {
    std::fs::create_dir_all(dir).map_err(AppError::io("creating", dir))?;
    ramdepth_data::error::write_bytes(&dir.join("pruning.csv"), pruning_csv(rows).as_bytes())?;
    let series = |f: fn(&PruningRow) -> f64| rows.iter().map(|r| (r.views as f64, f(r))).collect::<Vec<_>>();
    Ok(ramdepth_train::plot::line_chart(
        "view pruning: RMSE keeping the best-ranked sources (blue) or random ones (orange)",
        "views kept",
        &[("by keyframe score", "#1f77b4", series(|r| r.rmse_ranked)), ("random", "#ff7f0e", series(|r| r.rmse_random))],
        &dir.join("pruning.svg"),
    )?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ramdepth_data::{DepthMap, Image, SampleId, ViewId};

    #[test]
    fn select_sources_keeps_cameras_with_their_images() {
        let image = |v: f32| Image { width: 1, height: 1, data: vec![v; 3] };
        let k = |f: f64| [[f, 0.0, 0.0], [0.0, f, 0.0], [0.0, 0.0, 1.0]];
        let e = |t: f64| {
            let mut m = ramdepth_data::geometry::IDENTITY4;
            m[0][3] = t;
            m
        };
        let sample = MultiViewSample {
            reference: image(0.0),
            sources: vec![image(1.0), image(2.0), image(3.0)],
            intrinsics: vec![k(10.0), k(11.0), k(12.0), k(13.0)],
            extrinsics: vec![e(0.0), e(1.0), e(2.0), e(3.0)],
            depth: DepthMap::empty(1, 1),
            scale: 1.0,
            id: SampleId {
                dataset: ramdepth_data::DatasetKind::BlendedMvs,
                scene: "s".into(),
                reference: ViewId::new(0),
                sources: (1..4).map(ViewId::new).collect(),
                light: None,
            },
        };
        let s = select_sources(&sample, &[2, 0]);
        assert_eq!(s.sources.iter().map(|i| i.data[0]).collect::<Vec<_>>(), vec![3.0, 1.0]);
        assert_eq!(s.intrinsics.iter().map(|k| k[0][0]).collect::<Vec<_>>(), vec![10.0, 13.0, 11.0]);
        assert_eq!(s.extrinsics.iter().map(|e| e[0][3]).collect::<Vec<_>>(), vec![0.0, 3.0, 1.0]);
        assert_eq!(s.id.sources, vec![ViewId::new(3), ViewId::new(1)]);
        assert!(s.check().is_ok());
    }
}
