//! The cross-crate tests that can share a process: each module is one
//! concern, named as its file.

mod eval;
mod geometry_join;
mod interchange;
mod model;
mod plane_stereo;
mod predict;
mod run_folder;
mod training;
