//! Tests whose runs must reduce in one fixed order: rayon pinned to one
//! thread for the whole process ([`ramdepth_tests::one_rayon_thread`]) and
//! one test at a time, so that a resumed run, or a run on two replicas, can
//! be compared with an uninterrupted one on one device to the bit or to
//! rounding.

mod devices;
mod resume;
