//! Data layer of ramdepth: the on-disk formats and layouts of BlendedMVS,
//! DTU, TartanAir and UnrealStereo4K (`shared/DATASETS.md`), a common
//! multi-view sample, transforms, batching into burn tensors, seeded
//! multi-threaded loading, and a synthetic writer of all four layouts.
//!
//! Conventions: images RGB in [0, 1] until batching normalises them;
//! intrinsics in pixels of the sample's resolution (u = column, v = row,
//! pixel centres at integers); extrinsics world-to-camera; poses
//! T_src_from_ref = E_src · E_ref⁻¹; invalid depth is 0 with `valid = false`.

#![warn(missing_docs)]

pub mod batch;
pub mod datasets;
pub mod error;
pub mod formats;
pub mod geometry;
pub mod loader;
pub mod sample;
pub mod synth;
pub mod transforms;

pub use batch::{normalise_imagenet, HostBatch, MultiViewBatch, MultiViewBatcher, IMAGENET_MEAN, IMAGENET_STD};
pub use datasets::{
    BlendedMvs, BlendedMvsOptions, Dtu, DtuDepthSource, DtuLayout, DtuLight, DtuOptions, MultiViewDataset, QuarterDepth, Split,
    TartanAir, TartanAirOptions, UnrealDisparity, UnrealIntrinsics, UnrealOptions, UnrealProtocol, UnrealStereo4k,
};
pub use error::{DataError, Result};
pub use loader::{samples_in_order, EpochIter, LoaderConfig, SampleLoader};
pub use sample::{DatasetKind, DepthMap, Image, MultiViewSample, SampleId, ViewId};
pub use synth::{generate, write_dataset, Format, SceneKind, SynthConfig, SynthSummary};
pub use transforms::{fit_to_multiple, normalise_poses, random_crop, resize, Fit, Pipeline};
