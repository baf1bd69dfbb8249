//! glibc's allocator for a process that allocates and frees tens of MB per
//! sample and per step.
//!
//! By default glibc maps an allocation above its mmap threshold afresh and
//! unmaps it when freed, and it gives the top of a heap back to the system
//! once more than its trim threshold is free there; the thresholds start at
//! 128 KiB and grow only up to the size of the largest block freed. A
//! loader worker's images (5 MB each at 768×576) and batches are then
//! faulted in page by page for every sample: at 768×576 with 4 sources
//! that is as much time as decoding the JPEGs (BENCHMARKS.md, "Data
//! loading"). [`keep_freed_memory`] fixes both thresholds where such blocks
//! are reused instead: maps only above [`MMAP_THRESHOLD`], trims only above
//! [`TRIM_THRESHOLD`]. Larger tensors (the network's biggest) are still
//! mapped and unmapped as before.

/// Allocations above this are mapped afresh each time (32 MiB, glibc's
/// largest dynamic threshold on 64-bit systems).
pub const MMAP_THRESHOLD: usize = 32 << 20;
/// Free memory at a heap's top is given back above this (1 GiB).
pub const TRIM_THRESHOLD: usize = 1 << 30;

/// Sets glibc's mmap and trim thresholds to [`MMAP_THRESHOLD`] and
/// [`TRIM_THRESHOLD`]; true where that took. Elsewhere than glibc there is
/// nothing to set and it returns false. Call it first thing in `main`,
/// unless the user set `GLIBC_TUNABLES` or `MALLOC_*` (the `ramdepth`
/// binary checks).
pub fn keep_freed_memory() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt only changes glibc's allocation parameters; it
        // is called with constants within their documented ranges.
        unsafe { libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD as i32) == 1 && libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD as i32) == 1 }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

#[cfg(test)]
mod tests {
    #[test]
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    fn the_thresholds_take() {
        assert!(super::keep_freed_memory(), "mallopt refused the thresholds");
    }
}
