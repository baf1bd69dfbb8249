//! Data layer of ramdepth: the on-disk formats and layouts of BlendedMVS,
//! DTU, TartanAir and UnrealStereo4K (`docs/datasets.md`), a common
//! multi-view sample, transforms, batching into burn tensors, and seeded
//! multi-threaded loading; and for depth of a user's own photos, COLMAP
//! models (text or binary), nerfstudio / instant-ngp `transforms.json` and
//! posed video folders (`K.txt`, `poses.txt`) read as one scene
//! ([`scene`]), sources chosen by pose overlap ([`view_selection`]), PLY
//! point clouds and depth previews. The pinhole [`Camera`] that all of them
//! speak lives here ([`camera`]).
//!
//! What the crates around it hold, and why:
//! - this crate reads: every format and loader, the scene folder a user
//!   gives `ramdepth predict`, and the choice of a reference's sources by pose
//!   overlap, which the posed-photo loader ([`PosedDataset`]) needs for
//!   training and evaluation as much as prediction does;
//! - `ramdepth-synth` renders synthetic scenes and writes them in these
//!   layouts (through this crate's writers);
//! - `ramdepth-reconstruction` fuses predicted depth maps into point clouds.
//!
//! Both depend on this crate, never the other way (this crate's integration
//! tests use `ramdepth-synth` as a dev-dependency to lay out each format).
//!
//! Conventions: images RGB in [0, 1] until batching normalises them;
//! intrinsics in pixels of the sample's resolution (u = column, v = row,
//! pixel centres at integers); extrinsics world-to-camera; poses
//! T_src_from_ref = E_src · E_ref⁻¹; invalid depth is 0 with `valid = false`.

#![warn(missing_docs)]

pub mod augment;
pub mod batch;
pub mod camera;
pub mod datasets;
pub mod error;
pub mod formats;
pub mod geometry;
pub mod loader;
pub mod rng;
pub mod sample;
pub mod scene;
pub mod transforms;
pub mod view_selection;

pub use augment::{flip_horizontal, flip_horizontal_in_place, ColorJitter};
pub use batch::{normalise_imagenet, HostBatch, ImageTransfer, MultiViewBatch, MultiViewBatcher, Pixels, IMAGENET_MEAN, IMAGENET_STD};
pub use camera::Camera;
pub use datasets::{
    BlendedMvs, BlendedMvsOptions, DropReason, DropReport, Dtu, DtuDepthSource, DtuLayout, DtuLight, DtuOptions, MultiViewDataset, PosedDataset, QuarterDepth,
    SourceRule, Split, TartanAir, TartanAirOptions, UnrealDisparity, UnrealIntrinsics, UnrealOptions, UnrealProtocol, UnrealStereo4k,
};
pub use error::{DataError, Result};
pub use formats::colmap::{
    find_model, read_colmap, read_colmap_text, undistort_image, write_colmap_text, CameraModel, ColmapCamera, ColmapImage, ColmapModel, ColmapPoint,
    ModelFormat,
};
pub use formats::colmap_binary::{read_colmap_binary, write_colmap_binary};
pub use formats::colormap::{colorize_depth, write_depth_png};
pub use formats::ply::{read_ply_header, write_ply, PlyHeader};
pub use loader::{samples_in_order, EpochIter, LoaderConfig, SampleLoader};
pub use sample::{DatasetKind, DepthMap, Image, MultiViewSample, SampleId, ViewId};
pub use scene::{ColmapScene, ColmapView, DepthFile, SceneInput, SizeFit};
pub use transforms::{fit_to_multiple, normalise_poses, random_crop, resize, Fit, Pipeline};
pub use view_selection::{select_sources, SourceCandidate, ViewSelectionOptions};
