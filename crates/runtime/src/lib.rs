//! Where the network runs, as opposed to what it computes
//! (`ramdepth-model`): choosing a device by name and setting its precision
//! ([`device`]), the BatchNorm statistics that join data-parallel replicas
//! ([`batch_sync`]), and estimates from the sizes alone of the memory a
//! forward needs ([`memory`]) and the operations it does ([`flops`]), and
//! glibc's allocator settings for the loader's buffers ([`allocator`]).
//!
//! Nothing here reads the environment: the `ramdepth` binary does, once,
//! and passes what it read down as configuration.

pub mod allocator;
pub mod batch_sync;
pub mod device;
pub mod error;
pub mod flops;
pub mod memory;

pub use device::{device_by_name, device_with_precision, join_cpu_pool};
pub use error::RuntimeError;
