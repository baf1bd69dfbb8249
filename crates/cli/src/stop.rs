//! How `ramdepth train` stops on SIGTERM (a scheduler's preemption,
//! `docker stop`) and SIGINT (Ctrl-C): the first signal asks the run to
//! stop after the step in progress and its checkpoint; a second one ends
//! the process at once, as the signal would by default.

use std::ffi::OsString;
use std::sync::atomic::{AtomicI32, Ordering};
use std::sync::Arc;

use anyhow::{Context, Result};
use ramdepth_train::stop::StopRequest;
use signal_hook::consts::{SIGINT, SIGTERM};

/// The exit status of a run stopped by a signal, unless `--stop-exit-code`
/// says otherwise: sysexits' EX_TEMPFAIL ("try again later"), which no
/// other failure of `ramdepth` uses, so a scheduler's script can requeue on
/// it alone.
pub const STOPPED_EXIT_CODE: i32 = 75;

/// A run that stopped as asked: not a failure, but not the end either.
/// `main` prints it as it is and exits with `exit_code`.
#[derive(Debug)]
pub struct Stopped {
    pub message: String,
    pub exit_code: i32,
}

impl std::fmt::Display for Stopped {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for Stopped {}

/// The signal that asked for the stop, once one has (0 before).
#[derive(Clone, Default)]
pub struct Received(Arc<AtomicI32>);

impl Received {
    pub fn name(&self) -> Option<&'static str> {
        match self.0.load(Ordering::SeqCst) {
            SIGTERM => Some("SIGTERM"),
            SIGINT => Some("SIGINT"),
            _ => None,
        }
    }
}

/// Installs the handlers and returns the request they set.
pub fn stop_on_signals() -> Result<(StopRequest, Received)> {
    let stop = StopRequest::new();
    for signal in [SIGTERM, SIGINT] {
        // Registered first, so it runs first and sees the flag as earlier
        // signals left it: set means this is the second one. It exits as
        // the signal's default action would report it (128 + number).
        signal_hook::flag::register_conditional_shutdown(signal, 128 + signal, stop.flag()).context("installing the signal handlers")?;
        signal_hook::flag::register(signal, stop.flag()).context("installing the signal handlers")?;
    }
    // The handlers only set a flag; this thread says what happens next.
    let received = Received::default();
    let mut signals = signal_hook::iterator::Signals::new([SIGTERM, SIGINT]).context("installing the signal handlers")?;
    let seen = received.clone();
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            for signal in signals.forever() {
                if seen.0.compare_exchange(0, signal, Ordering::SeqCst, Ordering::SeqCst).is_ok() {
                    let name = seen.name().unwrap_or("a signal");
                    tracing::warn!("received {name}: finishing the step in progress, then a checkpoint (a second SIGTERM or Ctrl-C ends at once)");
                }
            }
        })
        .context("starting the signal thread")?;
    Ok((stop, received))
}

/// This command line quoted for a POSIX shell; with `add_resume`, with
/// `--resume` added unless it already resumes (`--resume`, `--auto-resume`).
pub fn resume_command(args: impl IntoIterator<Item = OsString>, add_resume: bool) -> String {
    let mut words: Vec<String> = args.into_iter().map(|a| a.to_string_lossy().into_owned()).collect();
    if add_resume && !words.iter().any(|w| w == "--resume" || w == "--auto-resume") {
        words.push("--resume".into());
    }
    words.iter().map(|w| shell_quote(w)).collect::<Vec<_>>().join(" ")
}

/// `word` as a POSIX shell reads it back: bare where that is safe, else in
/// single quotes (a quote inside becomes `'\''`).
fn shell_quote(word: &str) -> String {
    let safe = |c: char| c.is_ascii_alphanumeric() || "-_./:=@%+,".contains(c);
    if !word.is_empty() && word.chars().all(safe) {
        word.to_string()
    } else {
        format!("'{}'", word.replace('\'', r"'\''"))
    }
}
