//! The one progress bar of a running job, known to whoever writes lines
//! to the terminal, so that a line is written with the bar lifted (and
//! redrawn after it) instead of through the bar, which indicatif drops
//! when standard error is not a terminal.

use std::sync::Mutex;

use indicatif::ProgressBar;

static BAR: Mutex<Option<ProgressBar>> = Mutex::new(None);

/// Registers `bar` as the one shown, until the guard is dropped.
pub fn show(bar: &ProgressBar) -> Shown {
    *BAR.lock().unwrap_or_else(|e| e.into_inner()) = Some(bar.clone());
    Shown(())
}

/// Unregisters the bar when dropped.
pub struct Shown(());

impl Drop for Shown {
    fn drop(&mut self) {
        *BAR.lock().unwrap_or_else(|e| e.into_inner()) = None;
    }
}

/// Runs `f` (a write to the terminal) with the bar, if any, lifted.
pub fn suspend<R>(f: impl FnOnce() -> R) -> R {
    let bar = BAR.lock().unwrap_or_else(|e| e.into_inner()).clone();
    match bar {
        Some(bar) => bar.suspend(f),
        None => f(),
    }
}
