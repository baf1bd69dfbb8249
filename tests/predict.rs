//! `predict` and `rank` end to end with a briefly trained tiny model
//! (trained once, shared by the tests of this module): a generated scene
//! written as a COLMAP text model (and as a transforms.json, a posed video
//! and a COLMAP model of images a few pixels apart in size) is predicted
//! close to its true depth, the fused PLY has the reported vertex count, a
//! blurred source moves its own keyframe score, and bad inputs give errors
//! naming what is wrong. With the shipped model, a heavily blurred source
//! drops in the ranking.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use burn::tensor::Device;
use ramdepth_apps::interchange::load_model;
use ramdepth_apps::predict::{predict_scene, PredictOptions};
use ramdepth_apps::rank::rank_sample;
use ramdepth_data::formats::pfm::read_pfm;
use ramdepth_data::{read_ply_header, ColmapScene, Image};
use ramdepth_model::{RamDepth, RamDepthConfig};
use ramdepth_reconstruction::FusionOptions;
use ramdepth_synth::{write_dataset, Format, SynthConfig};
use ramdepth_tests::{train_quietly, training_config};
use ramdepth_train::data::{open_spec, pipeline, DatasetSpec};
use ramdepth_train::trainer::StartOptions;

/// The shared model: tiny, 300 steps at 128×96 (2 sources, 4 iterations),
/// a few minutes on 2 cores. Its keyframe scores already tell a heavily
/// blurred source apart (at 80×64 they do not yet).
const STEPS: usize = 300;
const SIZE: (usize, usize) = (128, 96);
/// Mean relative depth error |D − D_gt| / D_gt over the COLMAP scene's
/// views that the trained model must stay under; the untrained model
/// scores 1.00 and the trained one 0.57 (measured).
const REL_TOL: f64 = 0.7;

struct Shared {
    _dir: tempfile::TempDir,
    checkpoint: PathBuf,
    data: PathBuf,
}

/// Trains the tiny model once for all tests of this module.
fn shared() -> &'static Shared {
    static SHARED: OnceLock<Shared> = OnceLock::new();
    SHARED.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let data = dir.path().join("data");
        let cfg = config(dir.path(), &data);
        let report = train_quietly(&cfg, StartOptions::default());
        let checkpoint = report.run_dir.join("checkpoints").join(ramdepth_train::checkpoint::step_name(STEPS));
        Shared { _dir: dir, checkpoint, data }
    })
}

fn config(dir: &Path, data: &Path) -> ramdepth_train::config::RunConfig {
    let mut cfg = training_config(dir, data, "predict", STEPS, STEPS);
    (cfg.data.width, cfg.data.height) = SIZE;
    let g = cfg.data.generate.as_mut().unwrap();
    (g.width, g.height) = SIZE;
    cfg
}

fn trained() -> RamDepth {
    load_model(&shared().checkpoint, Some(&RamDepthConfig::tiny()), &Device::flex()).unwrap().0
}

fn colmap_scene(root: &Path, seed: u64, views: usize) -> PathBuf {
    let config = SynthConfig { scenes: 1, views, width: SIZE.0, height: SIZE.1, seed, ..SynthConfig::default() };
    write_dataset(Format::Colmap, &config, root).unwrap();
    root.join("scene000")
}

fn options() -> PredictOptions {
    PredictOptions { sources: 2, candidates: 4, cycles: 2, quiet: true, ..PredictOptions::default() }
}

/// Mean over views of Σ|D − D_gt| / Σ D_gt on valid ground truth.
fn relative_error(out: &Path, scene: &Path, names: &[String]) -> f64 {
    let per_view: Vec<f64> = names
        .iter()
        .map(|n| {
            let stem = Path::new(n).with_extension("");
            let pred = read_pfm(&out.join("depth").join(&stem).with_extension("pfm")).unwrap();
            let gt = read_pfm(&scene.join("depth_gt").join(&stem).with_extension("pfm")).unwrap();
            assert_eq!((pred.width, pred.height), (gt.width, gt.height), "{n}: predicted at another size");
            let (err, sum) =
                pred.data.iter().zip(&gt.data).filter(|(_, g)| **g > 0.0).fold((0.0, 0.0), |(e, s), (p, g)| (e + (p - g).abs() as f64, s + *g as f64));
            err / sum
        })
        .collect();
    per_view.iter().sum::<f64>() / per_view.len() as f64
}

#[test]
fn colmap_round_trip_predicts_the_scene_depth_and_a_ply() {
    let dir = tempfile::tempdir().unwrap();
    let scene_dir = colmap_scene(&dir.path().join("colmap"), 11, 5);
    let scene = ColmapScene::open(&scene_dir, &scene_dir.join("images")).unwrap();
    let names: Vec<String> = scene.views().iter().map(|v| v.name.clone()).collect();
    let device = Device::flex();

    let untrained_out = dir.path().join("untrained");
    predict_scene(&RamDepthConfig::tiny().init(&device), &scene, &PredictOptions { fusion: None, ..options() }, &untrained_out, &device).unwrap();
    let untrained = relative_error(&untrained_out, &scene_dir, &names);

    let out = dir.path().join("out");
    // The default fusion filter (1 px, 1 %, 2 views) is for converged
    // models; a 300-step tiny one (about 50 % depth error) passes it only by
    // chance. This checks the plumbing (points kept, PLY written and read
    // back); the filter itself is checked on a hand case in ramdepth-data.
    let fusion = FusionOptions { max_reproj_px: 2.0, max_rel_depth: 0.05, min_views: 1, ..FusionOptions::default() };
    let report = predict_scene(&trained(), &scene, &PredictOptions { fusion: Some(fusion), ..options() }, &out, &device).unwrap();
    assert_eq!(report.views.len(), 5);
    for v in &report.views {
        assert_eq!(v.sources.len(), 2, "{}: two sources kept out of the candidates", v.name);
        assert!(v.sources.iter().all(|s| s.view != v.name));
        for ext in ["pfm", "exr", "npy", "png"] {
            assert!(v.files.iter().any(|f| f.extension().unwrap() == ext && f.is_file()), "{}: no .{ext}", v.name);
        }
    }
    let trained = relative_error(&out, &scene_dir, &names);
    eprintln!("relative depth error on the COLMAP scene: untrained {untrained:.3}, trained {trained:.3}");
    assert!(trained < REL_TOL, "trained model's relative error {trained:.3} ≥ {REL_TOL}");
    assert!(trained < 0.8 * untrained, "training did not help: {trained:.3} vs untrained {untrained:.3}");
    // The sparse points (the writer's points3D.txt) check the same depth:
    // their median error is of the dense error's size.
    let sparse = report.sparse.expect("a COLMAP model with points is checked at them");
    assert!(sparse.points >= 5 * 10 && report.views.iter().all(|v| v.sparse.is_some()), "{sparse:?}");
    assert!(sparse.median_rel_error < REL_TOL && sparse.median_rel_error < 2.0 * trained, "{sparse:?} against the dense {trained:.3}");

    let ply = report.point_cloud.as_ref().unwrap();
    let header = read_ply_header(ply).unwrap();
    assert_eq!(header.vertex_count, report.points);
    assert!(report.points > 0, "the consistency filter kept no point");
    let (points, colors) = ramdepth_data::formats::ply::read_ply(ply).unwrap();
    assert_eq!((points.len(), colors.len()), (report.points, report.points));
}

/// A photo larger than `max_side` is predicted scaled down (here 128×96 at
/// 64×48) and its depth brought back to the photo's own size: every pixel
/// has depth, each value one the scaled prediction made (nearest
/// sampling), the fused points land on the scene as well as at full size.
#[test]
fn a_photo_scaled_down_for_the_model_gets_its_depth_at_its_own_size() {
    let dir = tempfile::tempdir().unwrap();
    let scene_dir = colmap_scene(&dir.path().join("colmap"), 11, 5);
    let scene = ColmapScene::open(&scene_dir, &scene_dir.join("images")).unwrap();
    let names: Vec<String> = scene.views().iter().map(|v| v.name.clone()).collect();
    let device = Device::flex();
    let model = trained();
    let fusion = FusionOptions { max_reproj_px: 2.0, max_rel_depth: 0.05, min_views: 1, ..FusionOptions::default() };
    let scaled_out = dir.path().join("scaled");
    let scaled = predict_scene(&model, &scene, &PredictOptions { max_side: Some(64), fusion: Some(fusion), ..options() }, &scaled_out, &device).unwrap();
    let small_out = dir.path().join("small");
    predict_scene(&model, &scene, &PredictOptions { size: Some((64, 48)), fusion: None, ..options() }, &small_out, &device).unwrap();
    for (v, view) in scaled.views.iter().zip(scene.views()) {
        let stem = Path::new(&v.name).with_extension("");
        let full = read_pfm(&scaled_out.join("depth").join(&stem).with_extension("pfm")).unwrap();
        let small = read_pfm(&small_out.join("depth").join(&stem).with_extension("pfm")).unwrap();
        assert_eq!((full.width, full.height), (view.width, view.height), "{}: not at the photo's size", v.name);
        assert_eq!((small.width, small.height), (view.width, view.height), "{}: --size is brought back too", v.name);
        assert_eq!(full.data, small.data, "{}: max_side 64 is the prediction at 64×48", v.name);
        assert!(full.data.iter().all(|d| *d > 0.0), "{}: every pixel has depth", v.name);
        // Nearest sampling: each 2×2 block holds one value of the 64×48 prediction.
        for y in (0..view.height).step_by(2) {
            for x in (0..view.width).step_by(2) {
                let d = full.data[y * view.width + x];
                assert_eq!((full.data[y * view.width + x + 1], full.data[(y + 1) * view.width + x]), (d, d), "{} ({x}, {y})", v.name);
            }
        }
    }
    let error = relative_error(&scaled_out, &scene_dir, &names);
    eprintln!("relative depth error at half size, brought back: {error:.3}");
    assert!(error < REL_TOL, "relative error {error:.3} ≥ {REL_TOL}");
    assert!(scaled.points > 0, "the photo-size depth maps and cameras fuse");
}

/// The other inputs of `predict`, written from the same rendered scene as
/// the COLMAP test's (seed 11): a nerfstudio `transforms.json` (OpenGL
/// camera-to-world, depth PNGs), a posed video (K.txt, poses.txt) and a
/// COLMAP model whose images differ in size by a few pixels. Each is found
/// by what its folder holds, predicted end to end at each photo's own size
/// (the pixels the crop to a multiple of 8 took have no depth), and as
/// close to its ground truth as the COLMAP scene is.
#[test]
fn transforms_json_posed_video_and_undistorted_colmap_predict_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    let device = Device::flex();
    let model = trained();
    for format in [Format::Nerfstudio, Format::PosedVideo, Format::ColmapUndistorted] {
        let root = dir.path().join(format.name());
        let config = SynthConfig { scenes: 1, views: 5, width: SIZE.0, height: SIZE.1, seed: 11, ..SynthConfig::default() };
        write_dataset(format, &config, &root).unwrap();
        let scene_dir = root.join("scene000");
        let scene = ColmapScene::detect(&scene_dir, None).unwrap();
        let out = dir.path().join(format!("out-{}", format.name()));
        let report = predict_scene(&model, &scene, &PredictOptions { fusion: None, ..options() }, &out, &device).unwrap();
        assert_eq!(report.views.len(), 5, "{}", format.name());
        let mut per_view = Vec::new();
        for (i, (v, view)) in report.views.iter().zip(scene.views()).enumerate() {
            assert_eq!(v.name, view.name);
            let stem = Path::new(&v.name).with_extension("").to_string_lossy().replace('/', "_");
            let pred = read_pfm(&out.join("depth").join(format!("{stem}.pfm"))).unwrap();
            assert_eq!((pred.width, pred.height), (view.width, view.height), "{} {}: not at the photo's size", format.name(), v.name);
            // Depth everywhere but in the rows and columns past the last multiple of 8.
            let (w8, h8) = (view.width / 8 * 8, view.height / 8 * 8);
            for y in 0..view.height {
                for x in 0..view.width {
                    let d = pred.data[y * view.width + x];
                    assert_eq!(d > 0.0, x < w8 && y < h8, "{} {} ({x}, {y}): depth {d}", format.name(), v.name);
                }
            }
            let gt: Vec<f32> = match scene.load_depth(i).unwrap() {
                Some(d) => d.values,
                None => read_pfm(&scene_dir.join("depth_gt").join(format!("{stem}.pfm"))).unwrap().data,
            };
            let (err, sum) =
                pred.data.iter().zip(&gt).filter(|(p, g)| **p > 0.0 && **g > 0.0).fold((0.0, 0.0), |(e, s), (p, g)| (e + (p - g).abs() as f64, s + *g as f64));
            per_view.push(err / sum);
        }
        let error = per_view.iter().sum::<f64>() / per_view.len() as f64;
        eprintln!("relative depth error on the {} scene: {error:.3}", format.name());
        // The inputs with depth files are measured against them by predict itself.
        match (format, &report.metrics) {
            (Format::ColmapUndistorted, m) => assert!(m.is_none()),
            (_, Some(m)) => assert!(m.images == 5 && (m.rel_mae - error).abs() < 1e-6, "{}: {m:?} vs {error}", format.name()),
            (_, None) => panic!("{}: no metrics against the depth files", format.name()),
        }
        assert!(error < REL_TOL, "{}: relative error {error:.3} ≥ {REL_TOL}", format.name());
    }
}

/// A heavy box blur: what a motion-blurred keyframe looks like to matching.
fn blurred(img: &Image, radius: usize) -> Image {
    let (w, h) = (img.width, img.height);
    let mut out = img.clone();
    for c in 0..3 {
        for y in 0..h {
            for x in 0..w {
                let (mut s, mut n) = (0.0, 0.0);
                for yy in y.saturating_sub(radius)..(y + radius + 1).min(h) {
                    for xx in x.saturating_sub(radius)..(x + radius + 1).min(w) {
                        s += img.at(c, xx, yy);
                        n += 1.0;
                    }
                }
                *out.at_mut(c, x, y) = s / n;
            }
        }
    }
    out
}

/// Each source's keyframe score and rank position, by source index.
fn scores(model: &RamDepth, sample: ramdepth_data::MultiViewSample, pipeline: &ramdepth_data::Pipeline, device: &Device) -> Vec<(f32, usize)> {
    let (_, _, ranked) = rank_sample(model, sample, pipeline, 4 * 3, device).unwrap();
    let mut out = vec![(0.0, 0); ranked.len()];
    for (position, r) in ranked.iter().enumerate() {
        out[r.source] = (r.score, position);
    }
    out
}

/// One trial per (reference, source) of the validation split: the scores
/// of the clean sample and of the sample with that source blurred.
struct Trial {
    reference: usize,
    blurred: usize,
    clean: Vec<(f32, usize)>,
    moved: Vec<(f32, usize)>,
}

fn blurred_trials() -> Vec<Trial> {
    let shared = shared();
    let cfg = config(Path::new("unused"), &shared.data);
    let dataset = open_spec(&DatasetSpec::new(cfg.data.kind, &shared.data, "val", 3)).unwrap();
    let trials = trials(&trained(), dataset.as_ref(), &pipeline(&cfg.data, false), 6, 8);
    assert!(trials.len() >= 12);
    trials
}

/// For the first `references` samples, each source blurred in turn with a
/// box of `radius`: the scores before and after.
fn trials(model: &RamDepth, dataset: &dyn ramdepth_data::MultiViewDataset, pipeline: &ramdepth_data::Pipeline, references: usize, radius: usize) -> Vec<Trial> {
    let device = Device::flex();
    let mut trials = Vec::new();
    for reference in 0..dataset.len().min(references) {
        let sample = dataset.sample(reference).unwrap();
        let clean = scores(model, sample.clone(), pipeline, &device);
        for blurred_source in 0..sample.num_sources() {
            let mut corrupted = sample.clone();
            corrupted.sources[blurred_source] = blurred(&sample.sources[blurred_source], radius);
            let moved = scores(model, corrupted, pipeline, &device);
            trials.push(Trial { reference, blurred: blurred_source, clean: clean.clone(), moved });
        }
    }
    trials
}

/// The ranking reads each source's own content: blurring one source moves
/// its score far more than the others' (which change only through the
/// shared depth state). Which way it moves is not asserted: for a model
/// trained 300 steps on one scene that depends on the training run
/// (BENCHMARKS.md, "Keyframe scores of a briefly trained model"); the
/// shipped model's test below asserts it. Nor is the 3× margin asserted
/// for every trial: a source whose lookups read little texture hardly
/// changes when blurred, and how many trials clear it depends on how
/// training rounds (all 18 with one build, 17 with another, the last by
/// 1.5×). So: in every trial more than any other's, and in at least 5
/// trials in 6 by more than 3×.
#[test]
fn a_blurred_source_moves_its_own_score() {
    let trials = blurred_trials();
    // (clear by 3×, what moved) per trial.
    let report: Vec<(bool, String)> = trials
        .iter()
        .map(|t| {
            let change = |k: usize| (t.moved[k].0 - t.clean[k].0).abs();
            let others = (0..t.clean.len()).filter(|&k| k != t.blurred).map(change).fold(0.0, f32::max);
            // In every trial the blurred source's own score moves most.
            assert!(
                change(t.blurred) > others,
                "reference {}, blurred source {}: its score moved by {:.2e}, another's by {others:.2e}",
                t.reference,
                t.blurred,
                change(t.blurred)
            );
            let clear = change(t.blurred) > 3.0 * others && change(t.blurred) > 1e-3 * t.clean[t.blurred].0.abs();
            let line =
                format!("reference {}, blurred source {}: its score moved by {:.2e}, another's by {others:.2e}", t.reference, t.blurred, change(t.blurred));
            (clear, line)
        })
        .collect();
    let clear = report.iter().filter(|r| r.0).count();
    let lines: Vec<String> = report.iter().map(|(c, l)| format!("{l}{}", if *c { "" } else { " (not 3×)" })).collect();
    assert!(6 * clear >= 5 * trials.len(), "{clear} of {} trials clear:\n{}", trials.len(), lines.join("\n"));
}

#[test]
fn bad_inputs_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let device = Device::flex();
    let model = RamDepthConfig::tiny().init(&device);

    // A malformed line in images.txt: file and line named.
    let scene_dir = colmap_scene(&dir.path().join("bad"), 3, 3);
    let images_txt = scene_dir.join("sparse/images.txt");
    let text = std::fs::read_to_string(&images_txt).unwrap();
    let first_image_line = text.lines().position(|l| !l.starts_with('#')).unwrap() + 1;
    let broken: Vec<String> = text.lines().enumerate().map(|(i, l)| if i + 1 == first_image_line { l.replacen(' ', " x", 2) } else { l.to_string() }).collect();
    std::fs::write(&images_txt, broken.join("\n") + "\n").unwrap();
    let e = ColmapScene::open(&scene_dir, &scene_dir.join("images")).unwrap_err().to_string();
    assert!(e.contains("images.txt") && e.contains(&format!(":{first_image_line}")), "{e}");
    std::fs::write(&images_txt, &text).unwrap();

    // An image listed but missing.
    let scene = ColmapScene::open(&scene_dir, &scene_dir.join("images")).unwrap();
    let missing = scene_dir.join("images").join(&scene.views()[1].name);
    std::fs::remove_file(&missing).unwrap();
    let e = predict_scene(&model, &scene, &options(), &dir.path().join("o1"), &device).unwrap_err().to_string();
    assert!(e.contains(&missing.display().to_string()), "{e}");

    // A reference whose only other view looks the other way: no usable source.
    let lone = colmap_scene(&dir.path().join("lone"), 4, 2);
    let images_txt = lone.join("sparse/images.txt");
    let text = std::fs::read_to_string(&images_txt).unwrap();
    let mut poses = 0;
    let turned: Vec<String> = text
        .lines()
        .map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            // Pose lines have 10 fields (POINTS2D lines a multiple of 3).
            if l.starts_with('#') || f.len() != 10 {
                return l.to_string();
            }
            poses += 1;
            if poses != 2 {
                return l.to_string();
            }
            // Turn the second camera 180° about its own y axis, keeping its
            // centre: q' = q_turn · q, t' = R_turn · t, q_turn = (0, 0, 1, 0).
            let v: Vec<f64> = f[1..8].iter().map(|x| x.parse().unwrap()).collect();
            let (w, x, y, z) = (v[0], v[1], v[2], v[3]);
            format!("{} {} {} {} {} {} {} {} {} {}", f[0], -y, z, w, -x, -v[4], v[5], -v[6], f[8], f[9])
        })
        .collect();
    assert_eq!(poses, 2);
    std::fs::write(&images_txt, turned.join("\n") + "\n").unwrap();
    let scene = ColmapScene::open(&lone, &lone.join("images")).unwrap();
    let first = scene.views()[0].name.clone();
    let e = predict_scene(&model, &scene, &PredictOptions { references: vec![first.clone()], ..options() }, &dir.path().join("o2"), &device)
        .unwrap_err()
        .to_string();
    assert!(e.contains(&first) && e.contains("no usable source"), "{e}");
}

/// Large photos are scaled down to the default longest side, and a
/// prediction estimated beyond the memory allowed is refused before any
/// file is written.
#[test]
fn large_photos_are_scaled_down_and_oversized_work_refused() {
    use ramdepth_apps::predict::{fit_longest_side, DEFAULT_MAX_SIDE};
    assert_eq!(fit_longest_side(4000, 3000, DEFAULT_MAX_SIDE), (1600, 1200));
    assert_eq!(fit_longest_side(3000, 4000, 1600), (1200, 1600));
    assert_eq!(fit_longest_side(1001, 333, 500), (496, 160));
    assert_eq!(fit_longest_side(640, 480, 1600), (640, 480));

    let dir = tempfile::tempdir().unwrap();
    let scene_dir = colmap_scene(&dir.path().join("colmap"), 12, 3);
    let scene = ColmapScene::open(&scene_dir, &scene_dir.join("images")).unwrap();
    let device = Device::flex();
    let model = RamDepthConfig::tiny().init(&device);
    let out = dir.path().join("out");
    let options = PredictOptions { max_memory: Some(1 << 20), model_config: Some(RamDepthConfig::tiny()), fusion: None, ..options() };
    let e = predict_scene(&model, &scene, &options, &out, &device).unwrap_err().to_string();
    assert!(e.contains("GiB (estimate)") && e.contains("predicting at"), "{e}");
    assert!(!out.exists(), "a refused prediction wrote {}", out.display());
}

/// Trials of the blurred-source check with the shipped model on
/// photo-textured scenes of its generator (seed 42), at 384×288 with 3
/// sources: 8 references, each source blurred in turn by a box of radius 16.
fn shipped_blurred_trials() -> Vec<Trial> {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("photo");
    let textures = Path::new(env!("CARGO_MANIFEST_DIR")).join("../datasets/textures");
    let synth = SynthConfig {
        scenes: 4,
        views: 5,
        width: 384,
        height: 288,
        seed: 42,
        kind: ramdepth_synth::scene::SceneKind::GroundBoxes,
        rig: ramdepth_synth::rig::Rig::GroundCloud,
        textures: Some(textures),
        ..SynthConfig::default()
    };
    write_dataset(Format::BlendedMvs, &synth, &root).unwrap();
    let mut cfg = config(dir.path(), &root);
    (cfg.data.width, cfg.data.height, cfg.data.normalize_poses) = (384, 288, true);
    let (model, _) = ramdepth_apps::interchange::load_shipped(None, &Device::flex()).unwrap();
    let dataset = open_spec(&DatasetSpec::new(cfg.data.kind, &root, "train", 3)).unwrap();
    trials(&model, dataset.as_ref(), &pipeline(&cfg.data, false), 8, 16)
}

/// The paper's claim, with a model that matches views: a heavily blurred
/// source (a 33-pixel box at 384×288) scores lower than it did sharp, by
/// at least a tenth, in every trial, and drops to the bottom of the
/// ranking far more often than chance (1 in 3). Measured at the shipped
/// weights on three seeds of 24 trials: its score fell in all 72, to
/// 0.25–0.78 of the sharp one on this seed and the next; it ranked last in
/// 24, 19 (this seed) and 23 (BENCHMARKS.md, "Keyframe scores of the
/// shipped model"). The bound, 2 in 3, leaves room for the trials where
/// the blurred source stays just above one that already scored low.
#[test]
fn a_heavily_blurred_source_drops_in_the_shipped_models_ranking() {
    let trials = shipped_blurred_trials();
    assert_eq!(trials.len(), 24);
    for t in &trials {
        let (sharp, blurred) = (t.clean[t.blurred].0, t.moved[t.blurred].0);
        assert!(blurred < 0.9 * sharp, "reference {}, source {}: score {sharp:.4} sharp, {blurred:.4} blurred", t.reference, t.blurred);
    }
    let last = trials.iter().filter(|t| t.moved[t.blurred].1 == t.moved.len() - 1).count();
    eprintln!("blurred source ranked last in {last} of {} trials (chance: 1 in 3)", trials.len());
    assert!(3 * last >= 2 * trials.len(), "a blurred source should rank last: only {last} of {} times", trials.len());
}
