//! Every parser against hostile bytes (the data layer's formats, among them
//! transforms.json, K.txt and poses.txt; run configs and checkpoints): random lengths and
//! contents, and mutations (single bytes, runs of digits, 8-byte integers)
//! and truncations of valid files, from a seeded xorshift generator. No input
//! may panic (checked with `catch_unwind`), and none may allocate more than
//! its size justifies.
//!
//! The allocation bound is on the rise of the peak of live heap bytes while
//! one input of n bytes is parsed, measured by the tracking global allocator
//! below (this file is its own test binary so that the allocator counts only
//! these tests):
//!
//! * formats stored uncompressed (text files, PFM, `.npy`, PLY, COLMAP
//!   binary): at most `64·n + 1 MiB`. The parsers' largest legitimate
//!   expansion is about 32 bytes per input byte (images.txt keeps a 16-byte
//!   slice per line, and a line may be a single byte; a growing `Vec` may
//!   hold twice its length), so 64 leaves a factor 2; the MiB covers fixed
//!   costs (hash maps, messages, the image decoders' tables).
//! * compressed images (PNG, JPEG, EXR): at most
//!   `64·n + 1 MiB + 32·MAX_EXPANSION·n`. A file may legitimately decode to
//!   [`MAX_EXPANSION`] bytes per file byte (DEFLATE alone reaches 1032:1),
//!   and the decoded pixels, their RGB conversion and the f32 image together
//!   take at most 32 bytes per decoded byte (1 byte per grey pixel becomes 3
//!   bytes of RGB and 12 of f32, plus the decoders' working buffers).
//! * checkpoint files: at most `64·n + 64 MiB`, the MiB for the model and
//!   optimizer state a load builds whatever the file holds.
//!
//! Without the header checks a few hundred bytes claiming 2³¹×2³¹ pixels, a
//! shape of (2⁶², 4) or 10¹² views overflow, abort, or allocate gigabytes.

use std::alloc::{GlobalAlloc, Layout, System};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};
use std::sync::Mutex;

use ramdepth_data::datasets::unreal::parse_frame_list;
use ramdepth_data::formats::cam::{format_cam, parse_cam, DepthLine, TwoValueDepth};
use ramdepth_data::formats::colmap::{
    format_cameras_txt, format_images_txt, format_points3d_txt, parse_cameras_txt, parse_images_txt, parse_points3d_txt, ColmapCamera, ColmapImage, ColmapPoint,
};
use ramdepth_data::formats::colmap_binary::{
    decode_cameras_bin, decode_images_bin, decode_points3d_bin, encode_cameras_bin, encode_images_bin, encode_points3d_bin,
};
use ramdepth_data::formats::exr::{decode_exr_depth, write_exr_depth};
use ramdepth_data::formats::npy::{decode_npy, encode_npy_f32};
use ramdepth_data::formats::pair::{format_pair, parse_pair, PairEntry};
use ramdepth_data::formats::pfm::{decode_pfm, encode_pfm, Pfm};
use ramdepth_data::formats::ply::{decode_ply, decode_ply_header, encode_ply};
use ramdepth_data::formats::posed_video::{format_k_txt, format_poses_txt, parse_k_txt, parse_poses_txt};
use ramdepth_data::formats::raster::{decode_image, decode_png_u16, encode_png, write_jpeg, write_png_u16, MAX_EXPANSION};
use ramdepth_data::formats::tartanair_pose::parse_tartanair_poses;
use ramdepth_data::formats::transforms_json::{format_transforms, parse_transforms, FrameToWrite};
use ramdepth_data::formats::unreal::parse_unreal_camera;
use ramdepth_data::{CameraModel, Image};

/// Live and peak heap bytes of the whole process.
static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

struct Tracking;

impl Tracking {
    fn grow(n: usize) {
        let now = LIVE.fetch_add(n, Relaxed) + n;
        PEAK.fetch_max(now, Relaxed);
    }
}

unsafe impl GlobalAlloc for Tracking {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            Self::grow(layout.size());
        }
        p
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc_zeroed(layout) };
        if !p.is_null() {
            Self::grow(layout.size());
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) };
        LIVE.fetch_sub(layout.size(), Relaxed);
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        if !p.is_null() {
            if new_size >= layout.size() {
                Self::grow(new_size - layout.size());
            } else {
                LIVE.fetch_sub(layout.size() - new_size, Relaxed);
            }
        }
        p
    }
}

#[global_allocator]
static ALLOCATOR: Tracking = Tracking;

/// One measured test at a time: the counters are process-wide.
static SERIAL: Mutex<()> = Mutex::new(());

const MIB: usize = 1 << 20;

/// The bound of uncompressed formats (see the module doc).
fn plain_bound(n: usize) -> usize {
    64 * n + MIB
}

/// The bound of compressed images (see the module doc).
fn image_bound(n: usize) -> usize {
    plain_bound(n) + 32 * MAX_EXPANSION as usize * n
}

/// xorshift64*: small, portable, and the same sequence everywhere.
struct Rng(u64);

impl Rng {
    fn new(seed: u64) -> Self {
        Self(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }

    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// Bytes that make interesting single-byte mutations.
const SPECIAL: [u8; 12] = [0, 0xFF, 0x7F, 0x80, b'9', b'0', b'-', b'\n', b' ', b'.', b'e', b'#'];

/// The `case`-th input: random bytes, or a mutated or truncated seed.
fn input(rng: &mut Rng, seeds: &[Vec<u8>]) -> (String, Vec<u8>) {
    let seed = &seeds[rng.below(seeds.len())];
    match rng.below(6) {
        0 => {
            let most = if rng.below(4) == 0 { 4096 } else { 64 };
            let n = rng.below(most);
            ("random".into(), (0..n).map(|_| rng.next() as u8).collect())
        }
        1 => {
            let n = rng.below(seed.len() + 1);
            (format!("truncated to {n}"), seed[..n].to_vec())
        }
        2 | 3 => {
            let mut b = seed.clone();
            if !b.is_empty() {
                let i = rng.below(b.len());
                b[i] = if rng.below(2) == 0 { SPECIAL[rng.below(SPECIAL.len())] } else { rng.next() as u8 };
                return (format!("byte {i} set to {:#04x}", b[i]), b);
            }
            ("empty".into(), b)
        }
        4 => {
            // A long run of digits: huge numbers in text formats.
            let mut b = seed.clone();
            let i = rng.below(b.len() + 1);
            let run = 1 + rng.below(24);
            b.splice(i..i, std::iter::repeat_n(b'9', run));
            (format!("{run} nines at {i}"), b)
        }
        _ => {
            // An 8-byte little-endian integer over a field: huge counts and sizes.
            let mut b = seed.clone();
            if b.len() >= 8 {
                let i = rng.below(b.len() - 7);
                let v = [u64::MAX, 1 << 62, 1 << 40, 1 << 31, u32::MAX as u64, rng.next()][rng.below(6)];
                b[i..i + 8].copy_from_slice(&v.to_le_bytes());
                return (format!("u64 {v:#x} at {i}"), b);
            }
            ("short".into(), b)
        }
    }
}

/// What a parser is given: bytes, or text (converted from the bytes before
/// the measurement starts).
trait Input {
    fn from_bytes(bytes: Vec<u8>) -> Self;
    fn size(&self) -> usize;
    fn head(&self) -> String;
}

impl Input for Vec<u8> {
    fn from_bytes(bytes: Vec<u8>) -> Self {
        bytes
    }
    fn size(&self) -> usize {
        self.len()
    }
    fn head(&self) -> String {
        self.iter().take(48).map(|b| format!("{b:02x}")).collect()
    }
}

impl Input for String {
    fn from_bytes(bytes: Vec<u8>) -> Self {
        String::from_utf8_lossy(&bytes).into_owned()
    }
    fn size(&self) -> usize {
        self.len()
    }
    fn head(&self) -> String {
        format!("{:?}", self.chars().take(48).collect::<String>())
    }
}

/// Runs `parse` on `cases` inputs (the seeds first); fails with the first
/// offending inputs if one panics or raises the peak beyond `bound(n)`.
fn fuzz<I: Input>(name: &str, seeds: &[Vec<u8>], cases: usize, bound: fn(usize) -> usize, parse: impl Fn(&I)) {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let mut rng = Rng::new(name.bytes().fold(0xCBF2_9CE4_8422_2325u64, |h, b| (h ^ u64::from(b)).wrapping_mul(0x100_0000_01B3)));
    let mut failures = Vec::new();
    let mut worst = (0.0f64, String::new());
    for case in 0..cases {
        let (what, bytes) = if case < seeds.len() { ("seed".to_string(), seeds[case].clone()) } else { input(&mut rng, seeds) };
        let input = I::from_bytes(bytes);
        let base = LIVE.load(Relaxed);
        PEAK.store(base, Relaxed);
        let outcome = catch_unwind(AssertUnwindSafe(|| parse(&input)));
        let rise = PEAK.load(Relaxed).saturating_sub(base);
        let (n, limit) = (input.size(), bound(input.size()));
        let ratio = rise as f64 / limit as f64;
        if ratio > worst.0 {
            worst = (ratio, format!("case {case} ({what}, {n} bytes): {rise} bytes"));
        }
        if outcome.is_err() {
            failures.push(format!("case {case} ({what}, {n} bytes) panicked; starts {}", input.head()));
        } else if rise > limit {
            failures.push(format!("case {case} ({what}, {n} bytes) raised the peak by {rise} bytes, bound {limit}; starts {}", input.head()));
        }
        if failures.len() >= 5 {
            break;
        }
    }
    assert!(failures.is_empty(), "{name}:\n{}", failures.join("\n"));
    eprintln!("{name}: {cases} cases, worst {:.3} of the bound: {}", worst.0, worst.1);
}

fn fuzz_bytes(name: &str, seeds: &[Vec<u8>], bound: fn(usize) -> usize, parse: impl Fn(&[u8])) {
    fuzz::<Vec<u8>>(name, seeds, CASES, bound, |b| parse(b));
}

fn fuzz_text(name: &str, seeds: &[String], parse: impl Fn(&str)) {
    let seeds: Vec<Vec<u8>> = seeds.iter().map(|s| s.as_bytes().to_vec()).collect();
    fuzz::<String>(name, &seeds, CASES, plain_bound, |t| parse(t));
}

const CASES: usize = 3000;

fn p() -> &'static Path {
    Path::new("/fuzz/input")
}

fn gradient(w: usize, h: usize) -> Image {
    let mut img = Image::zeros(w, h);
    for (i, v) in img.data.iter_mut().enumerate() {
        *v = ((i * 37) % 101) as f32 / 100.0;
    }
    img
}

fn model() -> (Vec<ColmapCamera>, Vec<ColmapImage>, Vec<ColmapPoint>) {
    let cameras = vec![
        ColmapCamera { id: 1, model: CameraModel::Pinhole, width: 64, height: 48, params: vec![50.0, 52.0, 32.0, 24.0] },
        ColmapCamera { id: 2, model: CameraModel::OpenCv, width: 64, height: 48, params: vec![50.0, 52.0, 32.0, 24.0, 0.1, -0.01, 0.001, 0.002] },
    ];
    let e = [[1.0, 0.0, 0.0, 0.5], [0.0, 1.0, 0.0, -1.0], [0.0, 0.0, 1.0, 2.0], [0.0, 0.0, 0.0, 1.0]];
    let mut a = ColmapImage::from_extrinsic(1, 1, "a.png", &e);
    a.points2d = vec![
        ramdepth_data::formats::colmap::Point2D { xy: [10.5, 3.25], point3d_id: None },
        ramdepth_data::formats::colmap::Point2D { xy: [11.0, 12.0], point3d_id: Some(7) },
    ];
    let b = ColmapImage::from_extrinsic(2, 2, "sub dir/b.png", &e);
    let points = vec![
        ColmapPoint { id: 7, xyz: [0.1, -2.0, 3.0], rgb: [1, 2, 255], error: 0.25, track: vec![(1, 1), (2, 0)] },
        ColmapPoint { id: 9, xyz: [1.0, 0.0, 1.0], rgb: [0, 0, 0], error: -1.0, track: vec![] },
    ];
    (cameras, vec![a, b], points)
}

#[test]
fn binary_depth_and_point_formats() {
    let pfm1 = Pfm { width: 3, height: 2, channels: 1, data: (0..6).map(|i| i as f32).collect() };
    let pfm3 = Pfm { width: 2, height: 2, channels: 3, data: (0..12).map(|i| i as f32 * 0.5).collect() };
    let pfm_seeds =
        vec![encode_pfm(&pfm1, true), encode_pfm(&pfm3, false), b"Pf\n2147483648 2147483648\n-1\n\0\0\0\0".to_vec(), b"Pf\n1 1\nnan\n\0\0\0\0".to_vec()];
    fuzz_bytes("pfm", &pfm_seeds, plain_bound, |b| drop(decode_pfm(b, p())));

    let npy_seeds = vec![encode_npy_f32(&[3, 4], &[0.5; 12]), encode_npy_f32(&[2, 2, 1], &[1.0; 4]), encode_npy_f32(&[1], &[2.0])];
    fuzz_bytes("npy", &npy_seeds, plain_bound, |b| drop(decode_npy(b, p())));

    let ply_seeds = vec![encode_ply(&[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], &[[1, 2, 3], [4, 5, 6]]), encode_ply(&[], &[])];
    fuzz_bytes("ply header", &ply_seeds, plain_bound, |b| drop(decode_ply_header(b, p())));
    fuzz_bytes("ply", &ply_seeds, plain_bound, |b| drop(decode_ply(b, p())));
}

#[test]
fn colmap_binary_formats() {
    let (cameras, images, points) = model();
    let cams = encode_cameras_bin(&cameras);
    fuzz_bytes("cameras.bin", &[cams], plain_bound, |b| drop(decode_cameras_bin(b, p())));
    fuzz_bytes("images.bin", &[encode_images_bin(&images)], plain_bound, |b| drop(decode_images_bin(b, p(), &cameras)));
    fuzz_bytes("points3D.bin", &[encode_points3d_bin(&points)], plain_bound, |b| drop(decode_points3d_bin(b, p())));
}

#[test]
fn text_formats() {
    let pairs = vec![
        PairEntry { reference: 5, sources: vec![(3, 10.5), (1, 2.0), (0, 1.0)] },
        PairEntry { reference: 3, sources: vec![(5, 9.25)] },
        PairEntry { reference: 0, sources: vec![] },
    ];
    fuzz_text("pair.txt", &[format_pair(&pairs), "1000000000000\n0\n1 1 2.0\n".into()], |t| drop(parse_pair(t, p())));

    let e = [[0.5, -0.25, 0.1, 12.5], [0.0, 1.0, 0.0, -3.0], [0.125, 0.0, 0.75, 600.0], [0.0, 0.0, 0.0, 1.0]];
    let k = [[361.54, 0.0, 82.9], [0.0, 360.39, 66.38], [0.0, 0.0, 1.0]];
    let cams =
        [format_cam(&e, &k, DepthLine::Full { min: 1.5, interval: 0.25, planes: 128.0, max: 33.5 }), format_cam(&e, &k, DepthLine::MinInterval(425.0, 2.5))];
    fuzz_text("cam.txt", &cams, |t| {
        drop(parse_cam(t, p(), TwoValueDepth::MVSNET));
        drop(parse_cam(t, p(), TwoValueDepth::MinMax));
    });

    let poses = "0 0 0 0 0 0 1\n1.5 -2 0.25 0.1 -0.3 0.2 0.9\n\n-4e3 2 1 0 0.7071 0 0.7071\n".to_string();
    fuzz_text("pose_left.txt", &[poses], |t| drop(parse_tartanair_poses(t, p())));

    let unreal = "1920 0 960 0 1920 540 0 0 1\n1 0 0 0.1 0 1 0 0 0 0 1 0\n".to_string();
    fuzz_text("unreal camera", &[unreal], |t| drop(parse_unreal_camera(t, p())));
    fuzz_text("unreal frame list", &["00000/Image0/00990.png\r\n3 17\n\n00008\\Disp0\\00005.npy\n".into()], |t| drop(parse_frame_list(t, p())));

    let (cameras, images, points) = model();
    fuzz_text("cameras.txt", &[format_cameras_txt(&cameras)], |t| drop(parse_cameras_txt(t, p())));
    fuzz_text("images.txt", &[format_images_txt(&images)], |t| drop(parse_images_txt(t, p(), &cameras)));
    fuzz_text("points3D.txt", &[format_points3d_txt(&points)], |t| drop(parse_points3d_txt(t, p())));

    // nerfstudio's own writing (per-frame intrinsics, distortion, depth) and
    // an instant-ngp / Blender file (shared field of view, no size, no extension).
    let e = [[0.0, -1.0, 0.0, 1.5], [1.0, 0.0, 0.0, -2.0], [0.0, 0.0, 1.0, 0.25], [0.0, 0.0, 0.0, 1.0]];
    let written = format_transforms(&[
        FrameToWrite { file_path: "images/frame_00001.png", depth_file_path: Some("depth/frame_00001.png"), camera: &cameras[1], extrinsic: e },
        FrameToWrite { file_path: "images/frame_00002.png", depth_file_path: None, camera: &cameras[0], extrinsic: e },
    ]);
    let blender = "{\"camera_angle_x\": 0.6911, \"frames\": [{\"file_path\": \"./train/r_0\", \"rotation\": 0.0126, \"transform_matrix\": \
                   [[-0.9999, 0.0042, -0.0137, -0.0553], [-0.0143, -0.2963, 0.9550, 3.8496], [0.0, 0.9551, 0.2963, 1.1942], [0.0, 0.0, 0.0, 1.0]]}]}";
    fuzz_text("transforms.json", &[written, blender.into()], |t| {
        if let Ok(parsed) = parse_transforms(t, p()) {
            for f in &parsed.frames {
                drop(f.camera(1, Some((64, 48)), p()).map(|c| c.pinhole_k()));
                let _ = f.extrinsic();
            }
        }
    });
    let k = [[495.56, 0.0, 269.5], [0.0, 495.48, 169.19], [0.0, 0.0, 1.0]];
    fuzz_text("K.txt", &[format_k_txt(&k)], |t| drop(parse_k_txt(t, p())));
    let lost = "-inf ".repeat(16) + "\n";
    fuzz_text("poses.txt", &[format_poses_txt(&[e, ramdepth_data::geometry::IDENTITY4]) + &lost], |t| drop(parse_poses_txt(t, p())));
}

#[test]
fn images_and_exr() {
    let dir = tempfile::tempdir().unwrap();
    let jpeg = dir.path().join("a.jpg");
    write_jpeg(&jpeg, &gradient(32, 24), 90).unwrap();
    let jpeg = std::fs::read(&jpeg).unwrap();
    // The same JPEG claiming 12000×9000 pixels in its frame header.
    let mut claiming = jpeg.clone();
    let sof = claiming.windows(2).position(|m| m == [0xFF, 0xC0]).unwrap();
    claiming[sof + 5..sof + 9].copy_from_slice(&[0x23, 0x28, 0x2E, 0xE0]);
    let png16 = dir.path().join("d.png");
    write_png_u16(&png16, 6, 4, &(0..24).map(|i| i * 1000).collect::<Vec<u16>>()).unwrap();
    let png16 = std::fs::read(&png16).unwrap();
    let seeds = vec![encode_png(&gradient(16, 12), false), encode_png(&gradient(9, 7), true), jpeg, claiming, png16.clone()];
    fuzz_bytes("png/jpeg", &seeds, image_bound, |b| drop(decode_image(b, p())));
    fuzz_bytes("16-bit png", &[png16], image_bound, |b| drop(decode_png_u16(b, p())));

    let exr = dir.path().join("d.exr");
    write_exr_depth(&exr, 7, 5, &(0..35).map(|i| i as f32 * 0.5).collect::<Vec<f32>>()).unwrap();
    fuzz_bytes("exr", &[std::fs::read(&exr).unwrap()], image_bound, |b| drop(decode_exr_depth(b, p())));
}

/// Run configs: the shipped ones mutated. None panics, and whatever parses
/// passes the range checks.
#[test]
fn run_configs() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
    let mut seeds: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .map(|p| std::fs::read_to_string(p).unwrap())
        .collect();
    seeds.sort();
    fuzz_text("run config", &seeds, |t| {
        if let Ok(c) = ramdepth_train::config::RunConfig::from_toml(t, p()) {
            c.check_values().expect("a config that parses passes its range checks");
        }
    });
}

/// The bound of a checkpoint file: loading builds the model (and its
/// optimizer state), whatever the file holds, so a fixed 64 MiB covers that
/// besides the plain formats' 64 bytes per byte.
fn checkpoint_bound(n: usize) -> usize {
    64 * n + 64 * MIB
}

/// A tiny model's checkpoint after one AdamW step, each of its files
/// mutated in turn with its manifest removed (so that the bytes reach the
/// parsers, as in a checkpoint written before manifests): no load panics
/// or allocates beyond the bound; with the manifest kept, every mutation is
/// refused before parsing.
#[test]
fn checkpoints() {
    use burn::module::Module;
    use burn::optim::{AdamWConfig, GradientsParams};
    use burn::tensor::Device;
    use ramdepth_model::{RamDepthConfig, Upsampling};
    use ramdepth_train::checkpoint::{checkpoint_model_config, damage, load_checkpoint_model, load_checkpoint_state, save_checkpoint, TrainState};

    // Outside the measured calls too, nothing may allocate while another
    // test measures: the counters are process-wide.
    let serial = || SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let setup = serial();
    let dir = tempfile::tempdir().unwrap();
    let device = Device::flex().autodiff();
    let config = RamDepthConfig::tiny();
    let model = config.init(&device);
    let views = ramdepth_model::Views::random(2, 32, 40, &device);
    let loss = model.forward(&views, 2, Upsampling::LastOnly).depths.pop().unwrap().mean();
    let grads = GradientsParams::from_grads(loss.backward(), &model);
    let mut optim = AdamWConfig::new().init();
    let model = optim.step(1e-3, model, grads);
    let state = TrainState { step: 1, seed: 0, best_mae: None, skipped_steps: 0 };
    let original = save_checkpoint(dir.path(), "original", &model, None, &config, &optim, &state, "name = \"x\"\n").unwrap();
    let inner = Device::flex();
    let load_all = |ckpt: &Path| {
        let _ = damage(ckpt);
        let _ = checkpoint_model_config(ckpt);
        let _ = load_checkpoint_model(ckpt, &config, &inner).map(|m| m.num_params());
        let _ = load_checkpoint_state(ckpt, AdamWConfig::new().init()).map(|(_, s)| s.step);
    };
    drop(setup);
    for file in ["model.bpk", "optimizer.bpk", "state.json", "model_config.json"] {
        let guard = serial();
        let seeds = vec![std::fs::read(original.join(file)).unwrap()];
        let bare = dir.path().join(format!("bare-{file}"));
        copy_dir(&original, &bare);
        std::fs::remove_file(bare.join("manifest.json")).unwrap();
        drop(guard);
        fuzz::<Vec<u8>>(&format!("checkpoint {file}"), &seeds, 150, checkpoint_bound, |bytes| {
            std::fs::write(bare.join(file), bytes).unwrap();
            load_all(&bare);
        });
        // With the manifest: refused, named, before any parser sees it.
        let _guard = serial();
        let kept = dir.path().join(format!("kept-{file}"));
        copy_dir(&original, &kept);
        let mut bytes = seeds[0].clone();
        bytes[seeds[0].len() / 2] ^= 0x55;
        std::fs::write(kept.join(file), &bytes).unwrap();
        let why = damage(&kept).unwrap_or_else(|| panic!("a flipped byte in {file} went unnoticed"));
        assert!(why.contains(file), "{why}");
        let e = load_checkpoint_model(&kept, &config, &inner).unwrap_err().to_string();
        assert!(e.contains("damaged checkpoint"), "{e}");
    }
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let path = entry.unwrap().path();
        std::fs::copy(&path, to.join(path.file_name().unwrap())).unwrap();
    }
}
