//! `ramdepth predict`: depth for a user's own posed photos (a COLMAP model,
//! a nerfstudio / instant-ngp `transforms.json` or a posed video folder,
//! see [`ColmapScene::detect`]). For each reference: candidate sources by pose overlap, refined
//! by keyframe score (a first pass over all candidates ranks them, the best
//! N are kept), then the final pass; depth written as PFM, EXR, `.npy` and
//! a colour-mapped PNG, at the photo's own size unless it was scaled down
//! (`max_side`, `size`); at the end a point cloud fused from all depth maps
//! with a geometric-consistency filter. Where the input carries depth, each
//! view is measured against it.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::tensor::Device;
use indicatif::{ProgressBar, ProgressStyle};
use ramdepth_data::formats::{exr, npy, pfm};
use ramdepth_data::transforms::{resize_depth, resize_depth_nearest, window_depth, window_image};
use ramdepth_data::Camera;
use ramdepth_data::{write_depth_png, write_ply, ColmapScene, DepthMap, Fit, Image, Pipeline};
use ramdepth_model::RamDepth;
use ramdepth_reconstruction::fusion::fuse_view;
use ramdepth_reconstruction::{FusionOptions, PointCloud};
use serde::Serialize;

use ramdepth_train::data::prepare_sample;
use ramdepth_train::metrics::{image_metrics, DepthMetrics, MetricsMean};

use crate::error::AppError;
use crate::rank::{infer_ranked, rank_scene_sources, RankedSource};

/// Which depth files to write per view.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Outputs {
    pub pfm: bool,
    pub exr: bool,
    pub npy: bool,
    pub png: bool,
}

impl Default for Outputs {
    fn default() -> Self {
        Self { pfm: true, exr: true, npy: true, png: true }
    }
}

/// The default longest side of [`PredictOptions::max_side`].
pub const DEFAULT_MAX_SIDE: usize = 1600;

/// `width × height` scaled (aspect kept) so that its longest side is at
/// most `max_side`, each side then a multiple of 8; unchanged if it fits.
pub fn fit_longest_side(width: usize, height: usize, max_side: usize) -> (usize, usize) {
    let longest = width.max(height);
    if longest <= max_side {
        return (width, height);
    }
    let scale = max_side as f64 / longest as f64;
    let side = |v: usize| (((v as f64 * scale) as usize) / 8 * 8).max(8);
    (side(width), side(height))
}

/// Above this longest side the candidates are ranked at half the inference
/// size: the ranking pass sees every candidate (8 by default, against the
/// final pass's 4 sources) for `cycles` cycles each, so at full size it
/// costs about twice the prediction (at 512 pixels 1.3–2.3 s against the
/// whole prediction's 1.1–1.8 s: BENCHMARKS.md); at half size about half.
/// The keyframe score weighs a source's whole contribution to the depth,
/// which a quarter of the pixels still shows.
pub const RANK_FULL_SIZE_UP_TO: usize = 384;

/// The size the candidates are ranked at for an inference size (W, H):
/// half of it (multiples of 8) above [`RANK_FULL_SIZE_UP_TO`], else itself.
pub fn ranking_size(width: usize, height: usize) -> (usize, usize) {
    if width.max(height) <= RANK_FULL_SIZE_UP_TO {
        return (width, height);
    }
    ((width / 2 / 8 * 8).max(8), (height / 2 / 8 * 8).max(8))
}

#[derive(Clone, Debug)]
pub struct PredictOptions {
    /// Sources per reference in the final pass.
    pub sources: usize,
    /// Candidates by pose overlap ranked by keyframe score before keeping
    /// `sources` of them (≤ `sources` skips the ranking pass).
    pub candidates: usize,
    /// Iterations = cycles × sources (the paper's default: 10).
    pub cycles: usize,
    /// Inference size (W, H), multiples of 8; `None`: each reference's own
    /// size (scaled down to `max_side`) cropped to a multiple of 8. Depth
    /// is written at each photo's own size either way.
    pub size: Option<(usize, usize)>,
    /// Without `size`: scale images whose longest side is longer down to
    /// this (a phone photo's 4000 px would need tens of GB).
    pub max_side: Option<usize>,
    /// Refuse beyond this many bytes (estimated); `None`: the memory free
    /// on this machine, for a CPU device.
    pub max_memory: Option<u128>,
    /// The weights' config, for the memory estimate; `None` estimates with
    /// the paper's network, the larger preset.
    pub model_config: Option<ramdepth_model::RamDepthConfig>,
    /// Must match the training setting of the weights.
    pub normalize_poses: bool,
    /// Only these references (image names); all views when empty.
    pub references: Vec<String>,
    pub outputs: Outputs,
    /// Point cloud fusion; `None` writes no PLY.
    pub fusion: Option<FusionOptions>,
    /// Rank the candidates at the inference size even above
    /// [`RANK_FULL_SIZE_UP_TO`] (about four times the ranking's cost).
    pub rank_full_size: bool,
    pub quiet: bool,
}

impl Default for PredictOptions {
    fn default() -> Self {
        Self {
            sources: 4,
            candidates: 8,
            cycles: 10,
            size: None,
            max_side: Some(DEFAULT_MAX_SIDE),
            max_memory: None,
            model_config: None,
            normalize_poses: true,
            references: Vec::new(),
            outputs: Outputs::default(),
            fusion: Some(FusionOptions::default()),
            rank_full_size: false,
            quiet: false,
        }
    }
}

/// What was predicted for one reference.
#[derive(Clone, Debug, Serialize)]
pub struct ViewReport {
    pub name: String,
    /// Pose-overlap candidates (name, overlap score), best first.
    pub candidates: Vec<(String, f64)>,
    /// The sources of the final pass ranked by keyframe score.
    pub sources: Vec<RankedSource>,
    pub files: Vec<PathBuf>,
    /// Median predicted depth, in the model's units.
    pub median_depth: f32,
    /// Against the input's own depth file (a transforms.json's
    /// `depth_file_path`, a posed video's `depth/`), over the predicted
    /// pixels; `None` without one.
    pub metrics: Option<DepthMetrics>,
    /// Against the sparse points the view observes (a COLMAP model's
    /// `points3D`); `None` without any.
    pub sparse: Option<SparseCheck>,
}

/// Predicted depth against a view's sparse points, the only depth most
/// reconstructions carry: at each point's pixel, |d − z| / z with z the
/// point's depth in the view.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct SparseCheck {
    /// Points in the image with a predicted depth there.
    pub points: usize,
    /// Median relative error.
    pub median_rel_error: f64,
    /// The same for a constant at the points' own median depth: the oracle
    /// constant of the sparse points (a model near it knows the scale only).
    pub constant_median_rel_error: f64,
}

fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

/// Checks `depth` (seen by `camera`, at its size) against world `points`
/// at their nearest pixels; `None` where no point lands on a predicted one.
pub fn sparse_check(camera: &Camera, depth: &DepthMap, points: &[[f64; 3]]) -> Option<SparseCheck> {
    let (mut truth, mut errors) = (Vec::new(), Vec::new());
    for &x in points {
        let p = ramdepth_data::geometry::transform_point(&camera.e, x);
        let Some((u, v)) = ramdepth_data::geometry::project(&camera.k, p) else { continue };
        let (u, v) = (u.round(), v.round());
        if p[2] <= 0.0 || u < 0.0 || v < 0.0 || u >= depth.width as f64 || v >= depth.height as f64 {
            continue;
        }
        let i = v as usize * depth.width + u as usize;
        if !depth.valid[i] || depth.values[i] <= 0.0 {
            continue;
        }
        truth.push(p[2]);
        errors.push((f64::from(depth.values[i]) - p[2]).abs() / p[2]);
    }
    if truth.is_empty() {
        return None;
    }
    let constant = median(&mut truth.clone());
    let mut constant_errors: Vec<f64> = truth.iter().map(|z| (constant - z).abs() / z).collect();
    Some(SparseCheck { points: truth.len(), median_rel_error: median(&mut errors), constant_median_rel_error: median(&mut constant_errors) })
}

#[derive(Clone, Debug, Serialize)]
pub struct PredictReport {
    pub views: Vec<ViewReport>,
    /// References skipped for having no usable source.
    pub skipped: Vec<String>,
    pub point_cloud: Option<PathBuf>,
    pub points: usize,
    /// Mean over the views of [`ViewReport::sparse`]'s medians (points
    /// summed); `None` without sparse points.
    pub sparse: Option<SparseCheck>,
    /// Mean of the views' [`ViewReport::metrics`]; `None` without depth files.
    pub metrics: Option<DepthMetrics>,
    pub seconds: f64,
}

/// One predicted view at the inference resolution, for fusion.
struct Predicted {
    camera: Camera,
    depth: DepthMap,
    image: Image,
}

fn stem(name: &str) -> String {
    Path::new(name).with_extension("").to_string_lossy().replace(['/', '\\'], "_")
}

/// Predicts depth for the references of `scene` and writes it under `out`
/// (`depth/<stem>.{pfm,exr,npy,png}`, `points.ply`, `predict.json`).
pub fn predict_scene(model: &RamDepth, scene: &ColmapScene, options: &PredictOptions, out: &Path, device: &Device) -> Result<PredictReport, AppError> {
    if options.sources == 0 {
        return Err(AppError::NoSources);
    }
    let references: Vec<usize> = if options.references.is_empty() {
        (0..scene.len()).collect()
    } else {
        options
            .references
            .iter()
            .map(|n| scene.index_of(n).ok_or_else(|| AppError::UnknownImage { model: scene.model_dir().to_path_buf(), name: n.clone() }))
            .collect::<Result<_, _>>()?
    };
    // Each reference is predicted at its own size (its sources brought to
    // it, see `ColmapScene::sample`), fitted to `max_side`; the memory
    // estimate is the largest camera's.
    let inference_size =
        |width: usize, height: usize| options.size.or_else(|| options.max_side.map(|m| fit_longest_side(width, height, m)).filter(|&s| s != (width, height)));
    let (width, height) = (0..scene.len()).map(|i| scene.colmap_camera(i)).fold((0, 0), |(w, h), c| (w.max(c.width), h.max(c.height)));
    let (w, h) = inference_size(width, height).unwrap_or((width, height));
    let sources = options.sources.max(options.candidates);
    let config = options.model_config.clone().unwrap_or_else(ramdepth_model::RamDepthConfig::paper);
    let need = ramdepth_runtime::memory::estimate_bytes(
        &config,
        h / 8 * 8,
        w / 8 * 8,
        sources,
        options.cycles * sources,
        1,
        ramdepth_runtime::memory::Work::Inference,
    );
    // The host's free memory bounds a CPU prediction only.
    if options.max_memory.is_some() || ramdepth_runtime::device::is_cpu(device) {
        ramdepth_runtime::memory::check(format!("predicting at {w}×{h} with {sources} sources"), need, options.max_memory)?;
    }
    let depth_dir = out.join("depth");
    std::fs::create_dir_all(&depth_dir).map_err(AppError::io("creating", &depth_dir))?;
    let base = Pipeline { fit_multiple: Some((8, Fit::Crop)), normalise_poses: options.normalize_poses, ..Pipeline::default() };
    let model = model.valid();
    let bar = if options.quiet { ProgressBar::hidden() } else { ProgressBar::new(references.len() as u64) };
    let _shown = ramdepth_train::progress::show(&bar);
    bar.set_style(ProgressStyle::with_template("{bar:30} {pos}/{len} {msg} [{elapsed_precise}<{eta_precise}]").expect("template"));
    let start = std::time::Instant::now();
    let (mut views, mut skipped, mut predicted) = (Vec::new(), Vec::new(), Vec::new());
    let mut mean = MetricsMean::default();

    for &r in &references {
        let view = &scene.views()[r];
        let name = view.name.clone();
        let size = inference_size(view.width, view.height);
        let pipeline = Pipeline { resize: size, ..base.clone() };
        bar.set_message(name.clone());
        let candidates = scene.best_sources(r, options.candidates.max(options.sources));
        if candidates.is_empty() {
            let error = AppError::NoUsableSource { name: name.clone() };
            if !options.references.is_empty() {
                return Err(error);
            }
            tracing::warn!("{error}; skipped");
            skipped.push(name);
            bar.inc(1);
            continue;
        }
        let indices: Vec<usize> = candidates.iter().map(|c| c.index).collect();
        // Refine by keyframe score: rank every candidate, keep the best N.
        let chosen: Vec<usize> = if indices.len() > options.sources {
            let (w, h) = size.unwrap_or((view.width / 8 * 8, view.height / 8 * 8));
            let ranking = Pipeline { resize: Some(if options.rank_full_size { (w, h) } else { ranking_size(w, h) }), ..base.clone() };
            let ranked = rank_scene_sources(&model, scene, r, &indices, &ranking, options.cycles, device)?;
            ranked.iter().take(options.sources).map(|s| indices[s.source]).collect()
        } else {
            indices.clone()
        };
        let p = prepare_sample(scene.sample(r, &chosen)?, &pipeline, 0, device)?;
        let (depth, ranked) = infer_ranked(&model, &p, options.cycles * chosen.len());
        let (mut depth, mut image) = (DepthMap::from_raw(p.sample.width(), p.sample.height(), depth), p.sample.reference);
        if size.is_none() {
            // Back at the photo's own size: the rows and columns that the
            // crop to a multiple of 8 took (bottom, right; K unchanged) have no depth.
            depth = window_depth(&depth, 0, 0, view.width, view.height);
            image = window_image(&image, 0, 0, view.width, view.height);
        } else {
            // Predicted smaller (`max_side`, `size`: the model's memory and
            // time grow with the pixels), brought back to the photo's size
            // by nearest sampling, which invents no depth between a
            // foreground and a background; its camera is then the photo's.
            depth = resize_depth_nearest(&depth, view.width, view.height);
            image = scene.load_image(r)?;
        }
        let k = if size.is_none() { p.sample.intrinsics[0] } else { view.k };
        let camera = Camera { k, e: view.extrinsic, width: depth.width, height: depth.height };
        let files = write_depth(&depth_dir, &stem(&name), &depth, options.outputs)?;
        let mut sorted: Vec<f32> = depth.values.iter().copied().filter(|d| *d > 0.0).collect();
        sorted.sort_by(f32::total_cmp);
        let median_depth = sorted.get(sorted.len() / 2).copied().unwrap_or(0.0);
        let sources = ranked.into_iter().map(|s| RankedSource { view: scene.views()[chosen[s.source]].name.clone(), ..s }).collect();
        let candidates = candidates.iter().map(|c| (scene.views()[c.index].name.clone(), c.score)).collect();
        let metrics = match scene.load_depth(r)? {
            Some(gt) => {
                let gt = resize_depth(&gt, depth.width, depth.height);
                let gt: Vec<f32> = gt.values.iter().zip(&depth.valid).map(|(&g, &predicted)| if predicted { g } else { 0.0 }).collect();
                image_metrics(&depth.values, &gt)
            }
            None => None,
        };
        if let Some(m) = &metrics {
            mean.add(m);
        }
        let sparse = sparse_check(&camera, &depth, &scene.points_seen_by(r));
        views.push(ViewReport { name, candidates, sources, files, median_depth, metrics, sparse });
        predicted.push(Predicted { camera, depth, image });
        bar.inc(1);
    }
    bar.finish_and_clear();
    if views.is_empty() {
        return Err(AppError::NoReference { model: scene.model_dir().to_path_buf() });
    }

    let (mut point_cloud, mut points) = (None, 0);
    if let Some(fusion) = &options.fusion {
        let cameras: Vec<Camera> = predicted.iter().map(|p| p.camera.clone()).collect();
        let depths: Vec<DepthMap> = predicted.iter().map(|p| p.depth.clone()).collect();
        let images: Vec<Image> = predicted.iter().map(|p| p.image.clone()).collect();
        let mut cloud = PointCloud::default();
        for i in 0..predicted.len() {
            fuse_view(&cameras, &depths, &images, i, fusion, &mut cloud)?;
        }
        let path = out.join("points.ply");
        write_ply(&path, &cloud.points, &cloud.colors)?;
        points = cloud.len();
        point_cloud = Some(path);
    }
    let checked: Vec<SparseCheck> = views.iter().filter_map(|v| v.sparse).collect();
    let sparse = (!checked.is_empty()).then(|| {
        let n = checked.len() as f64;
        SparseCheck {
            points: checked.iter().map(|c| c.points).sum(),
            median_rel_error: checked.iter().map(|c| c.median_rel_error).sum::<f64>() / n,
            constant_median_rel_error: checked.iter().map(|c| c.constant_median_rel_error).sum::<f64>() / n,
        }
    });
    let report = PredictReport { views, skipped, point_cloud, points, sparse, metrics: mean.mean(), seconds: start.elapsed().as_secs_f64() };
    ramdepth_data::error::write_bytes(&out.join("predict.json"), serde_json::to_string_pretty(&report).expect("report serialises").as_bytes())?;
    Ok(report)
}

/// Writes one depth map in the chosen formats; returns the files.
pub fn write_depth(dir: &Path, stem: &str, depth: &DepthMap, outputs: Outputs) -> Result<Vec<PathBuf>, AppError> {
    let (w, h) = (depth.width, depth.height);
    let mut files = Vec::new();
    let mut file = |ext: &str| {
        let p = dir.join(format!("{stem}.{ext}"));
        files.push(p.clone());
        p
    };
    if outputs.pfm {
        pfm::write_pfm(&file("pfm"), w, h, &depth.values)?;
    }
    if outputs.exr {
        exr::write_exr_depth(&file("exr"), w, h, &depth.values)?;
    }
    if outputs.npy {
        npy::write_npy_f32(&file("npy"), &[h, w], &depth.values)?;
    }
    if outputs.png {
        write_depth_png(&file("png"), depth)?;
    }
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sparse_points_check_depth_at_their_pixels() {
        // A camera at the origin looking down +z, f = 10, centre (4, 3), 8×6.
        let k = [[10.0, 0.0, 4.0], [0.0, 10.0, 3.0], [0.0, 0.0, 1.0]];
        let e = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]];
        let camera = Camera { k, e, width: 8, height: 6 };
        let depth = DepthMap::from_raw(8, 6, vec![2.0; 48]);
        // Points at depth 2 (error 0), 4 (0.5) and 2.5 (0.2) inside; one behind, one outside.
        let points = [[0.0, 0.0, 2.0], [0.4, 0.0, 4.0], [0.0, 0.25, 2.5], [0.0, 0.0, -1.0], [10.0, 0.0, 2.0]];
        let c = sparse_check(&camera, &depth, &points).unwrap();
        assert_eq!(c.points, 3);
        assert!((c.median_rel_error - 0.2).abs() < 1e-12, "{c:?}");
        // The constant is the points' median depth, 2.5: errors 0.25, 0.375, 0.
        assert!((c.constant_median_rel_error - 0.25).abs() < 1e-12, "{c:?}");
        assert_eq!(sparse_check(&camera, &depth, &points[3..]), None);
    }

    #[test]
    fn candidates_are_ranked_at_half_size_above_384_pixels() {
        assert_eq!(ranking_size(384, 288), (384, 288));
        assert_eq!(ranking_size(512, 336), (256, 168));
        assert_eq!(ranking_size(1000, 656), (496, 328));
        assert_eq!(ranking_size(1600, 1200), (800, 600));
        assert_eq!(ranking_size(392, 8), (192, 8));
    }
}
