//! Readers and writers of the on-disk formats, one file per format.

pub mod cam;
pub mod colmap;
pub mod colmap_binary;
pub mod colormap;
pub mod exr;
pub mod npy;
pub mod pair;
pub mod pfm;
pub mod ply;
pub mod posed_video;
pub mod raster;
pub mod tartanair_pose;
pub mod transforms_json;
pub mod unreal;
