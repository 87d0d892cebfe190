//! What the commands print, as lines that never panic. `println!` panics when
//! its write fails (a closed pipe after `| head`, a log file on a full disk,
//! the usual case under Slurm), and a failed log line must never cost a
//! training run: here a failed write is dropped, with one warning on standard
//! error where that still works, and the command goes on.
//!
//! [`say!`](crate::say) prints to standard output, [`note!`](crate::note) to
//! standard error; both take `format!` arguments and add the newline.

use std::io::Write;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};

/// Whether a failed write has been reported already.
static WARNED: AtomicBool = AtomicBool::new(false);

/// Writes `text` to standard output; a failure is reported once, then ignored.
pub fn out(text: &str) {
    let result = {
        let mut stdout = std::io::stdout().lock();
        stdout.write_all(text.as_bytes()).and_then(|()| stdout.flush())
    };
    if let Err(e) = result {
        warn_once("standard output", &e);
    }
}

/// The progress bar standard error's lines are drawn beside, if one is shown.
static BAR: Mutex<Option<indicatif::ProgressBar>> = Mutex::new(None);

/// Lines written to standard error while `bar` is shown go above it (the bar
/// is cleared, the line written, the bar drawn again), so no stale copy of
/// the bar is left in the terminal; `None` when the bar is gone.
pub fn draw_beside(bar: Option<indicatif::ProgressBar>) {
    *BAR.lock().unwrap_or_else(|e| e.into_inner()) = bar;
}

/// Writes `text` to standard error; a failure is ignored (there is nowhere left to report it).
pub fn err(text: &str) {
    let write = || {
        let mut stderr = std::io::stderr().lock();
        if stderr.write_all(text.as_bytes()).and_then(|()| stderr.flush()).is_err() {
            WARNED.store(true, Ordering::SeqCst);
        }
    };
    let bar = BAR.lock().unwrap_or_else(|e| e.into_inner()).clone();
    match bar {
        Some(bar) => bar.suspend(write),
        None => write(),
    }
}

fn warn_once(stream: &str, e: &std::io::Error) {
    if !WARNED.swap(true, Ordering::SeqCst) {
        let _ = writeln!(
            std::io::stderr(),
            "warning: writing to {stream} failed ({e}); carrying on without it (training, logs and checkpoints are unaffected)"
        );
    }
}

/// `println!` to standard output that never panics ([`console`](crate::console)).
#[macro_export]
macro_rules! say {
    () => {
        $crate::console::out("\n")
    };
    ($($arg:tt)*) => {
        $crate::console::out(&format!("{}\n", format_args!($($arg)*)))
    };
}

/// `eprintln!` to standard error that never panics ([`console`](crate::console)).
#[macro_export]
macro_rules! note {
    () => {
        $crate::console::err("\n")
    };
    ($($arg:tt)*) => {
        $crate::console::err(&format!("{}\n", format_args!($($arg)*)))
    };
}
