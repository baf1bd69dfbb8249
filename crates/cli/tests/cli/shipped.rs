//! The shipped model (models/photo.safetensors, built into the binary):
//! what `predict`, `eval` and `rank` use when given no `--checkpoint`.

use std::path::Path;
use std::process::{Command, Output, Stdio};

fn ramdepth() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_ramdepth"));
    c.env("RAYON_NUM_THREADS", "1").stdout(Stdio::piped()).stderr(Stdio::piped());
    c
}

fn ok(out: Output, what: &str) -> String {
    assert!(out.status.success(), "{what}: {}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr)
}

fn shipped_file() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/photo.safetensors")
}

#[test]
fn predict_without_a_checkpoint_is_the_shipped_model() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = tmp.path().join("scene");
    let args = ["synth", "--format", "posed-video", "--scenes", "1", "--views", "3", "--width", "64", "--height", "48", "--out"];
    ok(ramdepth().args(args).arg(&scene).output().unwrap(), "synth");
    let video = std::fs::read_dir(&scene).unwrap().flatten().map(|e| e.path()).find(|p| p.join("poses.txt").is_file()).expect("a posed video folder");
    let predict = |out: &Path, checkpoint: Option<&Path>| {
        let mut c = ramdepth();
        c.args(["predict", "--quiet", "--no-ply", "--sources", "1", "--candidates", "1", "--cycles", "2", "--formats", "npy", "--scene"])
            .arg(&video)
            .arg("--out")
            .arg(out);
        if let Some(p) = checkpoint {
            c.arg("--checkpoint").arg(p);
        }
        ok(c.output().unwrap(), "predict")
    };
    let (default, named) = (tmp.path().join("default"), tmp.path().join("named"));
    let log = predict(&default, None);
    assert!(log.contains("the shipped model (models/photo.safetensors)"), "says which weights: {log}");
    let at = format!("at most {} px on the longer side", ramdepth_apps::interchange::SHIPPED_MAX_SIDE);
    assert!(log.contains(&at), "says the size it predicts at: {log}");
    predict(&named, Some(&shipped_file()));
    let mut maps: Vec<_> = std::fs::read_dir(default.join("depth")).unwrap().flatten().map(|e| e.file_name()).collect();
    maps.sort();
    assert!(!maps.is_empty(), "depth maps written");
    for m in maps {
        let (a, b) = (std::fs::read(default.join("depth").join(&m)).unwrap(), std::fs::read(named.join("depth").join(&m)).unwrap());
        assert!(a == b, "{m:?}: the built-in model and the repository's file predict the same bytes");
    }
}

#[test]
fn eval_without_a_checkpoint_names_the_shipped_model_and_a_preset_mismatch_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let config = tmp.path().join("posed.toml");
    let root = tmp.path().join("data");
    std::fs::write(
        &config,
        format!(
            "name = \"shipped\"\noutput_dir = {:?}\n[data]\nkind = \"posed\"\nroot = {:?}\nsplit = \"all\"\nsources = 1\niterations = 2\nheight = 48\nwidth = 64\n[data.generate]\nscenes = 1\nviews = 3\nheight = 48\nwidth = 64\n",
            tmp.path().join("runs"),
            root
        ),
    )
    .unwrap();
    let log = ok(ramdepth().args(["eval", "--quiet", "--config"]).arg(&config).output().unwrap(), "eval");
    assert!(log.contains("evaluating the shipped model"), "{log}");
    let report = std::fs::read_to_string(tmp.path().join("runs/shipped/metrics.json")).unwrap();
    assert!(report.contains("models/photo.safetensors"), "the report names the weights: {report}");
    // The shipped model is the tiny network: asking for the paper's is refused, naming it.
    let out = ramdepth().args(["rank", "--model", "paper", "--config"]).arg(&config).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("models/photo.safetensors"), "{err}");
}

/// The shipped model matches views: on photo-textured scenes it never saw
/// (another seed of its training generator, at its last training size,
/// 384×288), its error with the true sources is well below the oracle
/// constant's and its error with another scene's sources. At the shipped
/// weights it measures 0.045 against 0.326 and 0.598 (models/README.md);
/// the bounds leave room for other hosts' rounding, and the first stage's
/// weights (0.056) fail the first.
#[test]
fn the_shipped_model_matches_views_on_unseen_photo_scenes() {
    let tmp = tempfile::tempdir().unwrap();
    let textures = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../datasets/textures");
    let config = tmp.path().join("photo.toml");
    std::fs::write(
        &config,
        format!(
            "name = \"unseen\"\noutput_dir = {:?}\n[data]\nkind = \"blendedmvs\"\nroot = {:?}\nsplit = \"train\"\nsources = 2\niterations = 8\nheight = 288\nwidth = 384\n\
             normalize_poses = true\n[data.generate]\nscenes = 4\nviews = 5\nheight = 288\nwidth = 384\nseed = 31\nscene = \"ground-boxes\"\nrig = \"ground-cloud\"\ntextures = {:?}\n",
            tmp.path().join("runs"),
            tmp.path().join("data"),
            textures
        ),
    )
    .unwrap();
    let rel = |foreign: bool| {
        let mut c = ramdepth();
        c.args(["eval", "--quiet", "--config"]).arg(&config);
        if foreign {
            c.arg("--foreign-sources");
        }
        ok(c.output().unwrap(), "eval");
        let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(tmp.path().join("runs/unseen/metrics.json")).unwrap()).unwrap();
        (report["overall"]["rel_mae"].as_f64().unwrap(), report["oracle_constant"]["rel_mae"].as_f64().unwrap(), report["overall"]["images"].as_u64().unwrap())
    };
    let (true_sources, oracle, images) = rel(false);
    let (foreign, _, _) = rel(true);
    eprintln!("unseen photo scenes, {images} images: relative MAE {true_sources:.3} with the true sources, {foreign:.3} foreign, oracle constant {oracle:.3}");
    assert!(images >= 8, "{images} images");
    assert!(
        true_sources < 0.05 && true_sources < 0.3 * oracle && true_sources < 0.2 * foreign,
        "relative MAE {true_sources:.3} with the true sources, {foreign:.3} foreign, oracle constant {oracle:.3}"
    );
}
