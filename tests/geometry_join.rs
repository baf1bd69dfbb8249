//! The join of data and model: a loader's sample, as the trainer hands it
//! to the network, must be geometrically consistent *in the model's own
//! projection*. Projecting the ground-truth depth with
//! `ramdepth_model::geometry` and reading the source image there must
//! reproduce the reference image far better than a wrong depth does. The
//! data crate checks its own geometry; this checks the conventions agree
//! (pose direction, intrinsics scaling, pose normalisation, resize), for
//! the training layouts and for the inputs of `predict` (transforms.json's
//! OpenGL axes, the posed video's camera-to-world poses, sources of
//! another size than their reference).

use burn::tensor::{Device, Tensor, TensorData};
use ramdepth_data::formats::pfm::read_pfm;
use ramdepth_data::{flip_horizontal, ColmapScene, DepthMap, Fit, MultiViewDataset, MultiViewSample, Pipeline, PosedDataset, ViewSelectionOptions};
use ramdepth_model::geometry::{project, source_geometries, SCALE};
use ramdepth_synth::{write_dataset, Format, SynthConfig};
use ramdepth_train::config::DatasetKind;
use ramdepth_train::data::{open_spec, prepare_sample, DatasetSpec};

/// Bilinear read of channel-major `img` (`c × h × w`) at (x, y); None outside.
fn bilinear(img: &[f32], c: usize, h: usize, w: usize, x: f32, y: f32) -> Option<Vec<f32>> {
    if !(x >= 0.0 && y >= 0.0 && x <= (w - 1) as f32 && y <= (h - 1) as f32) {
        return None;
    }
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f32, y - y0 as f32);
    Some(
        (0..c)
            .map(|ch| {
                let at = |yy: usize, xx: usize| img[(ch * h + yy) * w + xx];
                (1.0 - fy) * ((1.0 - fx) * at(y0, x0) + fx * at(y0, x1)) + fy * ((1.0 - fx) * at(y1, x0) + fx * at(y1, x1))
            })
            .collect(),
    )
}

/// Mean |reference − warped source| over the 1/8 grid's pixels, with the
/// reference depth multiplied by `factor`; the depth is read at the grid's
/// pixel (8u, 8v) of the input resolution, as the model's grid sits there.
fn photometric_error(views: &ramdepth_model::Views, depth: &[f32], source: usize, factor: f32) -> (f64, usize) {
    let [_, _, hh, ww] = views.reference.dims();
    let (h, w) = (hh / SCALE, ww / SCALE);
    let device = views.reference.device();
    let d8: Vec<f32> = (0..h * w).map(|p| depth[(p / w) * SCALE * ww + (p % w) * SCALE] * factor).collect();
    let geometry = &source_geometries(&views.intrinsics, &views.poses, h, w)[source];
    let uv = project(Tensor::<4>::from_data(TensorData::new(d8.clone(), [1, 1, h, w]), &device), geometry);
    let uv: Vec<f32> = uv.to_data().try_to_vec::<f32>().unwrap();
    let reference: Vec<f32> = views.reference.to_data().try_to_vec::<f32>().unwrap();
    let src: Vec<f32> = views.sources.clone().slice_dim(1, source..source + 1).to_data().try_to_vec::<f32>().unwrap();
    let (mut sum, mut n) = (0.0, 0);
    for p in 0..h * w {
        if !(d8[p].is_finite() && d8[p] > 0.0) {
            continue;
        }
        let (u, v) = ((p % w * SCALE) as f32, (p / w * SCALE) as f32);
        // 1/8 coordinates → input pixels: K's first two rows were divided by 8.
        let (x, y) = (uv[2 * p] * SCALE as f32, uv[2 * p + 1] * SCALE as f32);
        let (Some(a), Some(b)) = (bilinear(&reference, 3, hh, ww, u, v), bilinear(&src, 3, hh, ww, x, y)) else { continue };
        sum += a.iter().zip(&b).map(|(a, b)| (a - b).abs() as f64).sum::<f64>() / 3.0;
        n += 1;
    }
    (sum / n.max(1) as f64, n)
}

#[test]
fn ground_truth_depth_warps_the_sources_onto_the_reference_in_the_models_projection() {
    let dir = tempfile::tempdir().unwrap();
    let device = Device::flex();
    let synth = SynthConfig { scenes: 2, views: 5, width: 160, height: 120, ..SynthConfig::default() };
    let cases = [
        (Format::BlendedMvs, DatasetKind::Blendedmvs, true),
        (Format::Dtu, DatasetKind::Dtu, true),
        (Format::TartanAir, DatasetKind::Tartanair, false),
        (Format::UnrealStereo4k, DatasetKind::Unreal, true),
    ];
    for (format, kind, normalise) in cases {
        let root = dir.path().join(format.name());
        write_dataset(format, &synth, &root).unwrap();
        let dataset = open_spec(&DatasetSpec::new(kind, &root, "all", 2)).unwrap();
        // A resize to another size than the files' checks the intrinsics scaling too.
        let pipeline = Pipeline { resize: Some((128, 96)), fit_multiple: Some((8, Fit::Crop)), normalise_poses: normalise, ..Pipeline::default() };
        // The mirror augmentation must keep every sample consistent too.
        for (i, flipped) in (0..dataset.len().min(3)).flat_map(|i| [(i, false), (i, true)]) {
            let sample = dataset.sample(i).unwrap();
            let sample = if flipped { flip_horizontal(&sample) } else { sample };
            let p = prepare_sample(sample, &pipeline, i, &device).unwrap();
            let what = format!("{} sample {i}{}", format.name(), if flipped { " mirrored" } else { "" });
            assert_truth_warps_best(&what, &p);
        }
    }
}

/// The checks of one prepared sample: for each of its first two sources,
/// the truth's photometric error is below that of depths 10 % off, and
/// clearly below that of depths 0.6× and 1.6× the truth.
fn assert_truth_warps_best(what: &str, p: &ramdepth_train::data::Prepared) {
    // The depth the network is trained to predict (normalised units).
    let depth: Vec<f32> = p.gt.iter().map(|d| d / p.scale).collect();
    for s in 0..2 {
        let (right, n) = photometric_error(&p.views, &depth, s, 1.0);
        // TartanAir's forward motion has little parallax: the wrong
        // depths are far enough off (0.6×, 1.6×) to show in every layout.
        let (near, _) = photometric_error(&p.views, &depth, s, 0.6);
        let (far, _) = photometric_error(&p.views, &depth, s, 1.6);
        let (near_ish, _) = photometric_error(&p.views, &depth, s, 0.9);
        let (far_ish, _) = photometric_error(&p.views, &depth, s, 1.1);
        let what = format!("{what} source {s}");
        eprintln!("{what}: error {right:.3} at the truth ({n} px); {near:.3}, {near_ish:.3}, {far_ish:.3}, {far:.3} at 0.6, 0.9, 1.1, 1.6×");
        assert!(n > 40, "{what}: only {n} pixels project into the source");
        assert!(right < near_ish.min(far_ish), "{what}: truth {right:.3} is not below 0.9× {near_ish:.3} / 1.1× {far_ish:.3}");
        assert!(right < 0.75 * near.min(far), "{what}: truth {right:.3} is not clearly better than 0.6× {near:.3} / 1.6× {far:.3}");
    }
}

/// The inputs of `predict` read as the loaders are: a transforms.json and
/// a posed video through [`PosedDataset`] (their depth PNGs as ground
/// truth), and a COLMAP model whose images differ in size by a few pixels
/// (each source cropped or padded to its reference) with the rendered
/// `depth_gt/` of the reference.
#[test]
fn ground_truth_depth_of_the_predict_inputs_warps_the_sources_onto_the_reference() {
    let dir = tempfile::tempdir().unwrap();
    let device = Device::flex();
    let synth = SynthConfig { scenes: 1, views: 5, width: 160, height: 120, ..SynthConfig::default() };
    for format in [Format::Nerfstudio, Format::PosedVideo, Format::ColmapUndistorted] {
        let root = dir.path().join(format.name());
        write_dataset(format, &synth, &root).unwrap();
        let scene_dir = root.join("scene000");
        let samples: Vec<MultiViewSample> = if format == Format::ColmapUndistorted {
            let scene = ColmapScene::detect(&scene_dir, None).unwrap();
            (0..3)
                .map(|r| {
                    let sources: Vec<usize> = scene.select_sources(r, &ViewSelectionOptions::default()).iter().take(2).map(|c| c.index).collect();
                    let mut sample = scene.sample(r, &sources).unwrap();
                    let stem = std::path::Path::new(&scene.views()[r].name).with_extension("pfm");
                    let pfm = read_pfm(&scene_dir.join("depth_gt").join(stem)).unwrap();
                    sample.depth = DepthMap::from_raw(pfm.width, pfm.height, pfm.data);
                    sample
                })
                .collect()
        } else {
            let dataset = PosedDataset::open(&scene_dir, 2).unwrap();
            assert_eq!(dataset.len(), 5, "{}: {}", format.name(), dataset.dropped());
            (0..3).map(|i| dataset.sample(i).unwrap()).collect()
        };
        let pipeline = Pipeline { resize: Some((128, 96)), fit_multiple: Some((8, Fit::Crop)), normalise_poses: true, ..Pipeline::default() };
        for (i, sample) in samples.into_iter().enumerate() {
            sample.check().unwrap();
            let p = prepare_sample(sample, &pipeline, i, &device).unwrap();
            assert_truth_warps_best(&format!("{} sample {i}", format.name()), &p);
        }
    }
}
