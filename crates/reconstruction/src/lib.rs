//! Multi-view reconstruction around prediction: the depth maps `ramdepth
//! predict` infers for a user's posed photos, fused into one coloured point
//! cloud with MVSNet's geometric-consistency filter ([`fusion`]; written as
//! PLY by `ramdepth_data::write_ply`).
//!
//! What the crates hold, and why:
//! - `ramdepth-data` reads (formats, dataset loaders, the user's scene
//!   folder as a `ColmapScene`) and chooses a reference's sources by pose
//!   overlap (`view_selection`): the posed-photo loader that training and
//!   evaluation use picks its sources that way, so the selection is a
//!   loader's concern and stays below this crate.
//! - `ramdepth-synth` renders and writes synthetic datasets.
//! - This crate works on what a model predicted (depth maps with their
//!   cameras), after prediction; it depends on `ramdepth-data`, never the
//!   other way.

#![warn(missing_docs)]

pub mod fusion;

pub use fusion::{fuse, fuse_view, ConsistencyMap, FusionOptions, PointCloud};
