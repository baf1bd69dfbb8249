//! Where the messages of a running command go: `tracing` events from the
//! library crates, written as lines to standard error (with a progress bar,
//! if one is drawn, lifted around each) and, once a run folder is taken,
//! appended to that run's `train.log` as well, so that a run started under
//! `nohup`, with `2> file` or by a batch scheduler keeps every validation.

use std::fs::File;
use std::io::Write;
use std::path::Path;
use std::sync::Mutex;

use tracing_subscriber::fmt::MakeWriter;

static RUN_LOG: Mutex<Option<File>> = Mutex::new(None);

/// Installs the subscriber: `info` and above, or what `RAMDEPTH_LOG`
/// (`error`, `warn`, `info`, `debug`, `trace`) asks for.
pub fn init() {
    let level = std::env::var("RAMDEPTH_LOG").ok().and_then(|l| l.parse().ok()).unwrap_or(tracing::Level::INFO);
    let _ = tracing_subscriber::fmt().with_max_level(level).with_target(false).with_ansi(false).with_writer(Lines).try_init();
}

/// Appends every later message to `path` too.
pub fn also_to(path: &Path) -> std::io::Result<()> {
    let file = std::fs::OpenOptions::new().create(true).append(true).open(path)?;
    *RUN_LOG.lock().unwrap_or_else(|e| e.into_inner()) = Some(file);
    Ok(())
}

struct Lines;

impl<'a> MakeWriter<'a> for Lines {
    type Writer = Line;
    fn make_writer(&'a self) -> Line {
        Line(Vec::new())
    }
}

/// One formatted event, written out whole when dropped.
struct Line(Vec<u8>);

impl Write for Line {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.extend_from_slice(buf);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Drop for Line {
    fn drop(&mut self) {
        let line = std::mem::take(&mut self.0);
        ramdepth_train::progress::suspend(|| {
            let _ = std::io::stderr().write_all(&line);
        });
        if let Some(file) = RUN_LOG.lock().unwrap_or_else(|e| e.into_inner()).as_mut() {
            let _ = file.write_all(&line);
        }
    }
}
