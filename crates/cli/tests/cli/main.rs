//! The `ramdepth` binary as users and schedulers run it, one test binary
//! for the crate: each module is one concern.

mod devices;
mod kill_resume;
mod shipped;
