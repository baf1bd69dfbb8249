//! Bad input gives typed errors naming the file (and line), never NaN.

use crate::common::*;
use burn::tensor::Device;
use ramdepth_data::formats::pfm::write_pfm;
use ramdepth_data::{BlendedMvs, BlendedMvsOptions, DataError, Dtu, DtuOptions, MultiViewBatcher, MultiViewDataset, Split, TartanAir, TartanAirOptions};
use ramdepth_synth::Format;

fn blendedmvs(dir: &std::path::Path) -> (String, BlendedMvs) {
    let data = write(Format::BlendedMvs, &small(1, 5, 32, 24), dir);
    let ds = BlendedMvs::open(BlendedMvsOptions::new(dir, Split::All)).unwrap();
    (data.scenes[0].name.clone(), ds)
}

#[test]
fn missing_file_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let (scan, ds) = blendedmvs(dir.path());
    let id = ds.sample_id(0);
    let image = dir.path().join(&scan).join("blended_images").join(format!("{:08}.jpg", id.sources[1].index));
    std::fs::remove_file(&image).unwrap();
    match ds.sample(0) {
        Err(DataError::MissingFile { path }) => assert_eq!(path, image),
        other => panic!("{other:?}"),
    }
    let msg = ds.sample(0).unwrap_err().to_string();
    assert!(msg.contains(&image.display().to_string()), "{msg}");
    // A missing pair.txt fails at open.
    std::fs::remove_file(dir.path().join(&scan).join("cams/pair.txt")).unwrap();
    assert!(matches!(BlendedMvs::open(BlendedMvsOptions::new(dir.path(), Split::All)), Err(DataError::MissingFile { .. })));
}

#[test]
fn missing_scans_of_a_split_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let (scan, _) = blendedmvs(dir.path());
    std::fs::write(dir.path().join("BlendedMVS_training.txt"), format!("{scan}\n5b7a3890fc8fcf6781e2593a\n000000000000000000000000\n")).unwrap();
    let err = BlendedMvs::open(BlendedMvsOptions::new(dir.path(), Split::Train)).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(&err, DataError::MissingScenes { missing, .. } if missing.len() == 2), "{err:?}");
    assert!(msg.contains("5b7a3890fc8fcf6781e2593a, 000000000000000000000000") && !msg.contains(&scan), "{msg}");
    // DTU's training split against a synthetic root with one train scan.
    let dtu_dir = tempfile::tempdir().unwrap();
    write(Format::Dtu, &small(1, 5, 32, 24), dtu_dir.path());
    match Dtu::open(DtuOptions::new(dtu_dir.path(), Split::Train)) {
        Err(DataError::MissingScenes { missing, .. }) => assert_eq!(missing.len(), 78),
        other => panic!("{other:?}"),
    }
}

#[test]
fn cam_file_with_a_short_row_names_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let (scan, ds) = blendedmvs(dir.path());
    let id = ds.sample_id(0).reference.index;
    let cam = dir.path().join(&scan).join("cams").join(format!("{id:08}_cam.txt"));
    let text = std::fs::read_to_string(&cam).unwrap();
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    let cut: Vec<&str> = lines[2].split_whitespace().take(3).collect();
    lines[2] = cut.join(" ");
    std::fs::write(&cam, lines.join("\n")).unwrap();
    match ds.sample(0) {
        Err(e @ DataError::Parse { .. }) => {
            let msg = e.to_string();
            assert!(msg.starts_with(&format!("{}:3:", cam.display())) && msg.contains("3 values, expected 4"), "{msg}");
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn truncated_pfm_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let (scan, ds) = blendedmvs(dir.path());
    let id = ds.sample_id(0).reference.index;
    let pfm = dir.path().join(&scan).join("rendered_depth_maps").join(format!("{id:08}.pfm"));
    let bytes = std::fs::read(&pfm).unwrap();
    std::fs::write(&pfm, &bytes[..bytes.len() / 2]).unwrap();
    match ds.sample(0) {
        Err(e @ DataError::Format { .. }) => assert!(e.to_string().contains(&pfm.display().to_string()) && e.to_string().contains("truncated")),
        other => panic!("{other:?}"),
    }
}

#[test]
fn truncated_npy_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let data = write(Format::TartanAir, &small(1, 5, 32, 24), dir.path());
    let npy = dir.path().join(&data.scenes[0].name).join("depth_left/000004_left_depth.npy");
    let bytes = std::fs::read(&npy).unwrap();
    std::fs::write(&npy, &bytes[..bytes.len() - 7]).unwrap();
    let ds = TartanAir::open(TartanAirOptions::new(dir.path(), Split::All)).unwrap();
    match ds.sample(0) {
        Err(e @ DataError::Format { .. }) => assert!(e.to_string().contains(&npy.display().to_string()) && e.to_string().contains("truncated")),
        other => panic!("{other:?}"),
    }
}

#[test]
fn depth_of_another_size_names_both_files() {
    let dir = tempfile::tempdir().unwrap();
    let (scan, ds) = blendedmvs(dir.path());
    let id = ds.sample_id(0).reference.index;
    let pfm = dir.path().join(&scan).join("rendered_depth_maps").join(format!("{id:08}.pfm"));
    write_pfm(&pfm, 31, 24, &vec![1.0; 31 * 24]).unwrap();
    match ds.sample(0) {
        Err(e @ DataError::SizeMismatch { .. }) => {
            let msg = e.to_string();
            assert!(
                msg.contains(&pfm.display().to_string()) && msg.contains("31×24") && msg.contains(&format!("{id:08}.jpg")) && msg.contains("32×24"),
                "{msg}"
            );
        }
        other => panic!("{other:?}"),
    }
    // DTU accepts quarter-size maps, not other sizes.
    let dtu = tempfile::tempdir().unwrap();
    write(Format::Dtu, &small(1, 5, 32, 24), dtu.path());
    write_pfm(&dtu.path().join("Depths/scan2_train/depth_map_0000.pfm"), 10, 8, &vec![1.0; 80]).unwrap();
    let ds = Dtu::open(DtuOptions::new(dtu.path(), Split::All)).unwrap();
    let i = (0..ds.len()).find(|&i| ds.sample_id(i).reference.index == 0).unwrap();
    assert!(matches!(ds.sample(i), Err(DataError::SizeMismatch { depth_size: (10, 8), image_size: (32, 24), .. })));
}

#[test]
fn nan_and_infinite_depth_is_invalid_not_propagated() {
    let dir = tempfile::tempdir().unwrap();
    let (scan, ds) = blendedmvs(dir.path());
    let id = ds.sample_id(0).reference.index;
    let pfm = dir.path().join(&scan).join("rendered_depth_maps").join(format!("{id:08}.pfm"));
    let mut raw = vec![2.5f32; 32 * 24];
    raw[0] = f32::NAN;
    raw[1] = f32::INFINITY;
    raw[2] = f32::NEG_INFINITY;
    raw[3] = -1.0;
    write_pfm(&pfm, 32, 24, &raw).unwrap();
    let s = ds.sample(0).unwrap();
    assert_eq!(&s.depth.valid[..5], &[false, false, false, false, true]);
    assert_eq!(&s.depth.values[..5], &[0.0, 0.0, 0.0, 0.0, 2.5]);
    let batch = MultiViewBatcher::default().try_batch(&[s], &Device::flex()).unwrap();
    let depth = batch.depth.to_data().convert::<f32>().try_to_vec::<f32>().unwrap();
    assert!(depth.iter().all(|d| d.is_finite()));
    assert_eq!(batch.valid.to_data().convert::<f32>().try_to_vec::<f32>().unwrap()[..5], [0.0, 0.0, 0.0, 0.0, 1.0]);
}

/// Rewrites the frame size in a baseline JPEG's SOF0 header.
fn patch_jpeg_size(path: &std::path::Path, w: u16, h: u16) {
    let mut bytes = std::fs::read(path).unwrap();
    let sof = bytes.windows(2).position(|m| m == [0xFF, 0xC0]).expect("baseline JPEG");
    bytes[sof + 5..sof + 7].copy_from_slice(&h.to_be_bytes());
    bytes[sof + 7..sof + 9].copy_from_slice(&w.to_be_bytes());
    std::fs::write(path, &bytes).unwrap();
}

#[test]
fn image_claiming_another_size_is_refused_before_decoding() {
    let dir = tempfile::tempdir().unwrap();
    let (scan, ds) = blendedmvs(dir.path());
    let id = ds.sample_id(0);
    let jpg = |v: usize| dir.path().join(&scan).join("blended_images").join(format!("{v:08}.jpg"));
    // The reference against its depth map, from the header.
    let image = jpg(id.reference.index);
    patch_jpeg_size(&image, 33, 24);
    match ds.sample(0) {
        Err(DataError::SizeMismatch { depth_size, image_size, image: path, .. }) => {
            assert_eq!((depth_size, image_size, path), ((32, 24), (33, 24), image.clone()));
        }
        other => panic!("{other:?}"),
    }
    assert!(matches!(ds.view_depth(0, 0), Err(DataError::SizeMismatch { image_size: (33, 24), .. })));
    // A header claiming more pixels than the limit, or than the file can
    // hold, names the image and the claim.
    patch_jpeg_size(&image, 12000, 9000);
    match ds.sample(0) {
        Err(DataError::ImageTooLarge { path, width: 12000, height: 9000, .. }) => assert_eq!(path, image),
        other => panic!("{other:?}"),
    }
    patch_jpeg_size(&image, 3000, 2000);
    let msg = ds.sample(0).unwrap_err().to_string();
    assert!(msg.contains(&image.display().to_string()) && msg.contains("3000×2000") && msg.contains("truncated or corrupt"), "{msg}");
    // A source against the reference.
    patch_jpeg_size(&image, 32, 24);
    ds.sample(0).unwrap();
    let source = jpg(id.sources[0].index);
    patch_jpeg_size(&source, 32, 25);
    let msg = ds.sample(0).unwrap_err().to_string();
    assert!(msg.contains(&source.display().to_string()) && msg.contains("image is 32×25, reference 32×24"), "{msg}");
}
