//! Joins the data layer to the trainer: opens the configured dataset
//! (generating a synthetic one first if asked), and serves batches that
//! depend only on (seed, step), so that a resumed run sees what an
//! uninterrupted one would have.

use std::path::Path;
use std::sync::Arc;

use burn::tensor::Device;
use ramdepth_data::datasets::UnrealDisparity;
use ramdepth_data::loader::sample_rng;
use ramdepth_data::{error::DataError, ColmapScene, PosedDataset, SourceRule};
use ramdepth_data::{
    BlendedMvs, BlendedMvsOptions, ColorJitter, Dtu, DtuDepthSource, DtuOptions, EpochIter, Fit, HostBatch, LoaderConfig, MultiViewBatcher, MultiViewDataset,
    MultiViewSample, Pipeline, SampleLoader, Split, TartanAir, TartanAirOptions, UnrealOptions, UnrealProtocol, UnrealStereo4k,
};
use ramdepth_model::{Cameras, Views};
use ramdepth_synth::{Format, SynthConfig};

use crate::config::{DataSection, DatasetKind, GenerateSection};
use crate::error::{ConfigError, TrainError};
use crate::trainer::{Batch, BatchSource, ValSample};

fn split(name: &str) -> Split {
    match name {
        "train" => Split::Train,
        "val" => Split::Val,
        "test" => Split::Test,
        "all" => Split::All,
        other => Split::Scenes(other.split(',').map(str::to_string).collect()),
    }
}

/// Writes the synthetic dataset of `data.generate` at `data.root` unless
/// something is there already. Returns whether it generated.
pub fn ensure_generated(data: &DataSection) -> Result<bool, TrainError> {
    ensure_generated_at(data.kind, &data.root, data.generate.as_ref(), data.quarter_png)
}

/// As [`ensure_generated`], for any config that names a kind, a root and
/// an optional `generate` section (`quarter_png`: an UnrealStereo4K
/// dataset as RAMDepth's quarter-resolution copy).
pub fn ensure_generated_at(kind: DatasetKind, root: &Path, generate: Option<&GenerateSection>, quarter_png: bool) -> Result<bool, TrainError> {
    let Some(g) = generate else { return Ok(false) };
    if root.exists() {
        return Ok(false);
    }
    let format = match kind {
        DatasetKind::Blendedmvs => Format::BlendedMvs,
        DatasetKind::Dtu => Format::Dtu,
        DatasetKind::Tartanair => Format::TartanAir,
        DatasetKind::Unreal => Format::UnrealStereo4k,
        // Generated as the posed inputs people bring most: a video with depth.
        DatasetKind::Posed => Format::PosedVideo,
    };
    let (kind, rig) = g.kind_and_rig().map_err(ConfigError::invalid(root))?;
    let config = SynthConfig {
        scenes: g.scenes,
        views: g.views,
        width: g.width,
        height: g.height,
        seed: g.seed,
        spread: g.spread,
        stereo_baseline: g.stereo_baseline.map_or(SynthConfig::default().stereo_baseline, |[a, b]| (a, b)),
        scale_range: g.scale.map(|[a, b]| (a, b)),
        textures: g.textures.clone(),
        unreal_disparity: if quarter_png { UnrealDisparity::QuarterPng } else { UnrealDisparity::FullResNpy },
        kind,
        rig,
        ..SynthConfig::default()
    };
    // Written beside the root and renamed into place when whole: a run
    // stopped while generating would otherwise leave a partial dataset
    // that every later run takes as it is (the check above is existence).
    let name = root.file_name().map_or_else(|| "dataset".into(), |n| n.to_string_lossy().into_owned());
    let partial = root.with_file_name(format!(".{name}.partial"));
    if partial.exists() {
        std::fs::remove_dir_all(&partial).map_err(TrainError::io("removing", &partial))?;
    }
    ramdepth_synth::write_dataset(format, &config, &partial)?;
    std::fs::rename(&partial, root).map_err(TrainError::io("renaming into place", root))?;
    Ok(true)
}

/// Which dataset to open and how: the keys of a `[data]` section that
/// select samples (shared by training and evaluation configs).
#[derive(Clone, Debug)]
pub struct DatasetSpec {
    pub kind: DatasetKind,
    pub root: std::path::PathBuf,
    pub split: String,
    pub sources: usize,
    /// UnrealStereo4K: stereo (one source, the other camera) instead of video.
    pub stereo: bool,
    /// UnrealStereo4K video: target the successor of each listed frame.
    pub successor: bool,
    /// UnrealStereo4K: RAMDepth's quarter-resolution PNG copy instead of npy.
    pub quarter_png: bool,
    /// DTU: depth from `Depths_raw` instead of `Depths`.
    pub dtu_raw_depth: bool,
    /// Posed photos: how each reference's sources are chosen.
    pub source_rule: SourceRule,
}

impl DatasetSpec {
    pub fn new(kind: DatasetKind, root: impl Into<std::path::PathBuf>, split: &str, sources: usize) -> Self {
        Self {
            kind,
            root: root.into(),
            split: split.into(),
            sources,
            stereo: false,
            successor: false,
            quarter_png: false,
            dtu_raw_depth: false,
            source_rule: SourceRule::Overlap,
        }
    }
}

/// Opens the dataset of `data` for a split.
pub fn open_dataset(data: &DataSection, split_name: &str) -> Result<Arc<dyn MultiViewDataset>, TrainError> {
    let stereo = data.protocol == crate::config::Protocol::Stereo;
    open_spec(&DatasetSpec { stereo, quarter_png: data.quarter_png, ..DatasetSpec::new(data.kind, data.root.clone(), split_name, data.sources) })
}

/// Opens a dataset as `spec` describes.
pub fn open_spec(spec: &DatasetSpec) -> Result<Arc<dyn MultiViewDataset>, TrainError> {
    let (root, s, n) = (spec.root.clone(), split(&spec.split), spec.sources);
    Ok(match spec.kind {
        DatasetKind::Blendedmvs => Arc::new(BlendedMvs::open(BlendedMvsOptions { num_sources: n, ..BlendedMvsOptions::new(root, s) })?),
        DatasetKind::Dtu => {
            let depth = if spec.dtu_raw_depth { DtuDepthSource::DepthsRaw } else { DtuDepthSource::Depths };
            Arc::new(Dtu::open(DtuOptions { num_sources: n, depth, ..DtuOptions::new(root, s) })?)
        }
        DatasetKind::Tartanair => Arc::new(TartanAir::open(TartanAirOptions { num_sources: n, ..TartanAirOptions::new(root, s) })?),
        DatasetKind::Unreal => {
            let protocol = if spec.stereo { UnrealProtocol::Stereo } else { UnrealProtocol::Video { successor: spec.successor } };
            let options = if spec.quarter_png { UnrealOptions::ramdepth_quarter(root, s, protocol) } else { UnrealOptions::new(root, s, protocol) };
            Arc::new(UnrealStereo4k::open(UnrealOptions { num_sources: n, ..options })?)
        }
        DatasetKind::Posed => Arc::new(open_posed(&root, s, n, spec.source_rule)?),
    })
}

/// A posed dataset's split: every scene under the root (`all`) or the
/// scene folders named. It has no lists of its own, so `train`, `val` and
/// `test` are refused rather than read as scene names.
fn open_posed(root: &Path, split: Split, sources: usize, rule: SourceRule) -> Result<PosedDataset, TrainError> {
    Ok(match split {
        Split::All => PosedDataset::open_with(root, sources, rule)?,
        Split::Scenes(names) => {
            let scenes = names.iter().map(|n| ColmapScene::detect(&root.join(n), None)).collect::<Result<Vec<_>, _>>()?;
            PosedDataset::from_scenes_with(scenes, sources, rule)?
        }
        other => {
            let why = format!("{}: a posed dataset has no `{}` list: name its scene folders (comma-separated) or use `all`", root.display(), other.name());
            return Err(DataError::Invalid(why).into());
        }
    })
}

/// Resize (to the training size times `crop_scale`), random crop, mirror
/// and colour jitter (training only), fit to a multiple of 8, pose
/// normalisation.
pub fn pipeline(data: &DataSection, train: bool) -> Pipeline {
    let scale = if train { data.crop_scale } else { 1.0 };
    let big = |v: usize| ((v as f64 * scale).round() as usize).max(v);
    Pipeline {
        resize: Some((big(data.width), big(data.height))),
        random_crop: (train && scale > 1.0).then_some((data.width, data.height)),
        flip: train && data.flip,
        color_jitter: (train && data.color_jitter > 0.0).then(|| ColorJitter::new(data.color_jitter as f32)),
        fit_multiple: Some((8, Fit::Crop)),
        normalise_poses: data.normalize_poses,
    }
}

fn to_batch(host: HostBatch, device: &Device) -> Batch {
    // The cameras stay on the host too: the forward's geometry reads them there.
    let cameras = Cameras { intrinsics: host.intrinsics.clone(), poses: host.poses.clone() };
    let b = host.to_tensors(device);
    Batch { views: Views { reference: b.reference, sources: b.sources, intrinsics: b.intrinsics, poses: b.poses, cameras: Some(cameras) }, gt: b.depth }
}

/// Training batches: epoch e, batch i for step = e·(batches per epoch) + i.
pub struct LoaderSource {
    loader: SampleLoader<Arc<dyn MultiViewDataset>>,
    batcher: MultiViewBatcher,
    current: Option<(u64, usize, EpochIter<HostBatch>)>,
}

impl LoaderSource {
    /// The loader of `dataset` for training on `device` (whose kind says how
    /// the images travel: [`MultiViewBatcher::training`]).
    pub fn new(dataset: Arc<dyn MultiViewDataset>, data: &DataSection, batch_size: usize, seed: u64, device: &Device) -> Result<Self, TrainError> {
        if dataset.is_empty() {
            return Err(TrainError::EmptySplit { root: data.root.clone() });
        }
        let pipeline = pipeline(data, true);
        let config = LoaderConfig { batch_size, workers: data.workers, shuffle: true, seed, drop_last: true, prefetch: 4 };
        let loader = SampleLoader::new(dataset, pipeline, config);
        if loader.num_batches() == 0 {
            return Err(TrainError::SmallerThanBatch { root: data.root.clone(), batch_size });
        }
        Ok(Self { loader, batcher: MultiViewBatcher::training(ramdepth_runtime::device::is_cpu(device)), current: None })
    }

    /// The host buffers of `step`'s batch.
    fn host_batch(&mut self, step: usize) -> Result<HostBatch, TrainError> {
        let per_epoch = self.loader.num_batches();
        let (epoch, index) = ((step / per_epoch) as u64, step % per_epoch);
        // The workers serve an epoch from the batch asked for on: its start,
        // or where a resumed run picks it up.
        if self.current.as_ref().is_none_or(|(e, next, _)| (*e, *next) != (epoch, index)) {
            self.current = Some((epoch, index, self.loader.epoch_host_from(epoch, index, &self.batcher)));
        }
        let (_, next, iter) = self.current.as_mut().expect("an epoch in progress");
        *next += 1;
        Ok(iter.next().ok_or(TrainError::LoaderEnded { step })??)
    }
}

impl BatchSource for LoaderSource {
    fn batch(&mut self, step: usize, device: &Device) -> Result<Batch, TrainError> {
        Ok(to_batch(self.host_batch(step)?, device))
    }

    fn shares(&mut self, step: usize, devices: &[Device]) -> Result<Vec<Batch>, TrainError> {
        if devices.len() <= 1 {
            return Ok(vec![self.batch(step, &devices[0])?]);
        }
        let host = self.host_batch(step)?;
        let items = host.len();
        let shares = host.split(devices.len()).map_err(|_| TrainError::UnevenShares { items, devices: devices.len() })?;
        Ok(shares.into_iter().zip(devices).map(|(share, device)| to_batch(share, device)).collect())
    }

    fn len(&self) -> usize {
        self.loader.num_batches()
    }
}

/// One sample ready for the network: views on a device, and the ground
/// truth and scale that turn a prediction back into the dataset's units.
pub struct Prepared {
    pub views: Views,
    /// Reference ground truth in the dataset's unit, 0 where invalid.
    pub gt: Vec<f32>,
    /// Multiply a prediction by this to get the dataset's unit.
    pub scale: f32,
    /// The sample after the pipeline (resized, cropped, normalised).
    pub sample: MultiViewSample,
}

/// Runs `sample` through `pipeline` (deterministically: crops, if any,
/// use the rng of index `i`) and the batcher.
pub fn prepare_sample(sample: MultiViewSample, pipeline: &Pipeline, i: usize, device: &Device) -> Result<Prepared, TrainError> {
    let sample = pipeline.apply(sample, &mut sample_rng(0, 0, i))?;
    let host = MultiViewBatcher::default().prepare(std::slice::from_ref(&sample))?;
    let scale = host.scales[0] as f32;
    let gt: Vec<f32> = host.depth.iter().map(|d| d * scale).collect();
    Ok(Prepared { views: to_batch(host, device).views, gt, scale, sample })
}

/// The sample with its source images taken from `donor` (another scene),
/// its cameras kept: what matching sees when the sources show something else.
pub fn with_foreign_sources(sample: &MultiViewSample, donor: &MultiViewSample) -> Result<MultiViewSample, TrainError> {
    if (donor.width(), donor.height()) != (sample.width(), sample.height()) || donor.sources.is_empty() {
        return Err(TrainError::ForeignSize {
            sample: sample.id.to_string(),
            donor: donor.id.to_string(),
            donor_size: (donor.width(), donor.height()),
            sample_size: (sample.width(), sample.height()),
        });
    }
    let mut out = sample.clone();
    for (k, s) in out.sources.iter_mut().enumerate() {
        *s = donor.sources[k % donor.sources.len()].clone();
    }
    Ok(out)
}

/// The first sample after `i` (cyclically) from another scene.
pub fn donor_index(dataset: &dyn MultiViewDataset, i: usize) -> Option<usize> {
    let scene = dataset.sample_id(i).scene;
    (1..dataset.len()).map(|k| (i + k) % dataset.len()).find(|&j| dataset.sample_id(j).scene != scene)
}

/// Validation samples, in order, on `device` (the trainer's inner device);
/// with `data.val_foreign`, each also with another scene's source images.
pub fn validation_samples(dataset: &dyn MultiViewDataset, data: &DataSection, device: &Device) -> Result<Vec<ValSample>, TrainError> {
    let pipeline = pipeline(data, false);
    let count = data.val_samples.map_or(dataset.len(), |n| n.min(dataset.len()));
    (0..count)
        .map(|i| {
            let sample = dataset.sample(i)?;
            let foreign = match data.val_foreign {
                false => None,
                true => {
                    let j = donor_index(dataset, i).ok_or(TrainError::OneScene { setting: "data.val_foreign" })?;
                    let donor = dataset.sample(j)?;
                    Some(prepare_sample(with_foreign_sources(&sample, &donor)?, &pipeline, i, device)?.views)
                }
            };
            let p = prepare_sample(sample, &pipeline, i, device)?;
            Ok(ValSample { views: p.views, foreign, gt: p.gt, scale: p.scale, scene: p.sample.id.scene })
        })
        .collect()
}

/// An opened dataset split.
pub type Dataset = Arc<dyn MultiViewDataset>;

/// The `val_split` that validates on scenes held out of the training split.
pub const HOLDOUT: &str = "holdout";

/// The split a dataset's evaluation protocol reports (configs/eval/);
/// posed photos have none: which of a user's own scenes are held out for
/// evaluation is theirs to say (scene names in the splits).
pub fn protocol_split(kind: DatasetKind) -> Option<&'static str> {
    match kind {
        DatasetKind::Blendedmvs => Some("val"),
        DatasetKind::Dtu | DatasetKind::Tartanair | DatasetKind::Unreal => Some("test"),
        DatasetKind::Posed => None,
    }
}

/// The scenes a dataset's samples show, sorted, each once.
pub fn scene_names(dataset: &dyn MultiViewDataset) -> Vec<String> {
    let mut scenes: Vec<String> = (0..dataset.len()).map(|i| dataset.sample_id(i).scene).collect();
    scenes.sort();
    scenes.dedup();
    scenes
}

/// The training and validation datasets of `data`. With `val_split =
/// "holdout"`, every `holdout_every`-th scene of the training split (in
/// name order) is held out for validation and the rest trained on. On a
/// real dataset (no `generate`), a validation split that shares a scene
/// with the evaluation protocol's split is refused unless
/// `validate_on_eval_scenes`: the `best` checkpoint is chosen on it.
pub fn open_splits(data: &DataSection) -> Result<(Dataset, Dataset), TrainError> {
    let (train, val) = if data.val_split == HOLDOUT {
        let all = open_dataset(data, &data.train_split)?;
        let scenes = scene_names(&*all);
        let every = data.holdout_every;
        let (held, kept): (Vec<_>, Vec<_>) = scenes.iter().enumerate().partition(|(i, _)| i % every == every - 1);
        let names = |part: Vec<(usize, &String)>| part.into_iter().map(|(_, s)| s.as_str()).collect::<Vec<_>>().join(",");
        if held.is_empty() || kept.is_empty() {
            return Err(TrainError::Holdout { split: data.train_split.clone(), scenes: scenes.len(), every });
        }
        (open_dataset(data, &names(kept))?, open_dataset(data, &names(held))?)
    } else {
        (open_dataset(data, &data.train_split)?, open_dataset(data, &data.val_split)?)
    };
    if let (None, false, Some(protocol)) = (&data.generate, data.validate_on_eval_scenes, protocol_split(data.kind)) {
        // A dataset without the protocol's split has nothing to leak into.
        if let Ok(eval) = open_dataset(data, protocol) {
            let eval = scene_names(&*eval);
            let shared: Vec<String> = scene_names(&*val).into_iter().filter(|s| eval.binary_search(s).is_ok()).collect();
            if !shared.is_empty() {
                return Err(TrainError::ValidationOnEvalScenes { split: data.val_split.clone(), protocol, shared });
            }
        }
    }
    Ok((train, val))
}

/// Everything `ramdepth train` does before the loop: generate if asked,
/// open the splits, check the ground-truth units agree.
pub fn prepare(data: &DataSection, batch_size: usize, seed: u64, device: &Device) -> Result<(LoaderSource, Vec<ValSample>), TrainError> {
    ensure_generated(data)?;
    if !Path::new(&data.root).exists() {
        return Err(TrainError::NoDatasetRoot { root: data.root.clone() });
    }
    let (train, val) = open_splits(data)?;
    for (split, set) in [(&data.train_split, &train), (&data.val_split, &val)] {
        let dropped = set.drop_report();
        if !dropped.is_empty() {
            tracing::warn!("{}, split `{split}`: {} sample(s) left out: {dropped}", data.root.display(), dropped.total());
        }
    }
    let source = LoaderSource::new(train, data, batch_size, seed, device)?;
    let val = validation_samples(&*val, data, device)?;
    Ok((source, val))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_generated_dataset_appears_whole_and_replaces_an_interrupted_one() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("synthetic/tiny");
        // What a run stopped while generating leaves: a partial copy beside
        // the root, never the root itself.
        let partial = dir.path().join("synthetic/.tiny.partial");
        std::fs::create_dir_all(partial.join("half-written-scene")).unwrap();
        let generate: GenerateSection = toml::from_str("scenes = 2\nviews = 3\nheight = 16\nwidth = 24\n").unwrap();
        assert!(ensure_generated_at(DatasetKind::Blendedmvs, &root, Some(&generate), false).unwrap());
        assert!(!partial.exists(), "the partial copy is gone");
        assert!(!root.join("half-written-scene").exists(), "nothing of it was kept");
        let opened = open_spec(&DatasetSpec::new(DatasetKind::Blendedmvs, root.clone(), "all", 2)).unwrap();
        assert!(!opened.is_empty(), "the generated scenes open");
        assert!(!ensure_generated_at(DatasetKind::Blendedmvs, &root, Some(&generate), false).unwrap(), "generated once");
    }

    #[test]
    fn unreal_trains_from_its_quarter_size_copy() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("unreal");
        let toml = format!(
            "kind = \"unreal\"\nroot = {root:?}\ntrain_split = \"all\"\nval_split = \"all\"\nheight = 16\nwidth = 24\nsources = 1\niterations = 1\nquarter_png = true\n\
             [generate]\nscenes = 1\nviews = 3\nheight = 16\nwidth = 24\n"
        );
        let data: DataSection = toml::from_str(&toml).unwrap();
        assert!(ensure_generated(&data).unwrap());
        let pngs = walk(&root).into_iter().filter(|p| p.extension().is_some_and(|e| e == "png") && p.to_string_lossy().contains("Disp")).count();
        let npys = walk(&root).into_iter().filter(|p| p.extension().is_some_and(|e| e == "npy")).count();
        assert!(pngs > 0 && npys == 0, "the quarter copy: {pngs} disparity PNGs, {npys} npy files");
        let opened = open_dataset(&data, "all").unwrap();
        let sample = opened.sample(0).unwrap();
        assert!(sample.depth.values.iter().any(|d| *d > 0.0), "depth from the quarter PNGs");
        // The same folder read as the full-resolution layout has no disparity to read.
        let full = DataSection { quarter_png: false, ..data };
        assert!(open_dataset(&full, "all").and_then(|d| Ok(d.sample(0)?)).is_err());
    }

    fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
        let mut out = Vec::new();
        for e in std::fs::read_dir(dir).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                out.extend(walk(&p));
            } else {
                out.push(p);
            }
        }
        out
    }
}
