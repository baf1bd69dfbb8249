//! A request to stop a run, made from outside the loop: a signal handler
//! (the `ramdepth` command sets one on SIGTERM and SIGINT), a scheduler's
//! hook or another thread. The loop reads it between steps, so a stop
//! always lands on a whole step that it can checkpoint.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// Shared by whoever asks and the loop that obeys; a clone is the same
/// request. A fresh one is never set, so the default is "run to the end".
#[derive(Clone, Debug, Default)]
pub struct StopRequest(Arc<AtomicBool>);

impl StopRequest {
    pub fn new() -> Self {
        Self::default()
    }

    /// Asks the run to stop after the step in progress.
    pub fn request(&self) {
        self.0.store(true, Ordering::SeqCst);
    }

    pub fn is_requested(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }

    /// The flag itself, for a signal handler to set (`signal_hook::flag`
    /// stores `true` into it and nothing else, which is safe in a handler).
    pub fn flag(&self) -> Arc<AtomicBool> {
        Arc::clone(&self.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clones_share_one_request_and_the_flag_sets_it() {
        let stop = StopRequest::new();
        let seen_by_loop = stop.clone();
        assert!(!seen_by_loop.is_requested());
        stop.flag().store(true, Ordering::SeqCst);
        assert!(seen_by_loop.is_requested());
        assert!(!StopRequest::default().is_requested());
    }
}
