//! The host side of every run: MuJoCo tasks as Gymnasium v5 defines them
//! ([`task`]), the paper's delayed-reward settings ([`delay`]), the JSON
//! replay format used to prove equality with Gymnasium ([`replay`]) and the
//! thread that steps the simulators while the trainer computes ([`runner`]).

pub mod delay;
pub mod replay;
pub mod rollout;
pub mod runner;
pub mod task;

use std::path::PathBuf;

pub use delay::{DelayedRewards, RewardDelay};
pub use runner::{EnvRunner, EnvSpec, FinishedEpisode, Outcome};
pub use task::{Step, Task, TaskKind, TaskOverrides, TaskParams};

/// Warnings that Gymnasium's own task files raise on every load and that say
/// nothing about a run (MuJoCo 3.17 deprecates `settotalmass`, which
/// half_cheetah.xml sets; the model is kept exactly as Gymnasium has it).
const EXPECTED_WARNINGS: [&str; 1] = ["compiler attribute 'settotalmass' is deprecated"];

/// Routes MuJoCo's warnings to standard error once per distinct message,
/// except the [`EXPECTED_WARNINGS`] of Gymnasium's task files. Instabilities
/// are also reported per step by [`Step::unstable`]. Installed once per
/// process by [`Task::new`].
pub(crate) fn install_warning_handler() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        unsafe extern "C" fn on_warning(message: *const std::os::raw::c_char) {
            static SEEN: std::sync::Mutex<Vec<String>> = std::sync::Mutex::new(Vec::new());
            // SAFETY: MuJoCo passes a NUL-terminated message.
            let text = unsafe { std::ffi::CStr::from_ptr(message) }.to_string_lossy().trim().to_string();
            // Time stamps make instability messages unique; key on the text before them.
            if EXPECTED_WARNINGS.iter().any(|w| text.contains(w)) {
                return;
            }
            let key = text.split(" Time =").next().unwrap_or(&text).to_string();
            let mut seen = SEEN.lock().unwrap_or_else(|e| e.into_inner());
            if !seen.contains(&key) {
                crate::note!("MuJoCo warning: {text}");
                seen.push(key);
            }
        }
        // SAFETY: set once, before any model is loaded by this crate.
        unsafe { mujoco_rs::mujoco_c::mju_user_warning = Some(on_warning) };
    });
}

/// Errors from the tasks, their wrappers and the runner.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("unknown task {name:?}; known tasks: {known}")]
    UnknownTask { name: String, known: String },

    #[error("{task}: setting {key}: {why}")]
    BadParam { task: &'static str, key: String, why: String },

    #[error("could not load model {path}: {message}")]
    Model { path: PathBuf, message: String },

    #[error("{task}: action rejected: {message}")]
    BadAction { task: &'static str, message: String },

    #[error("start state rejected: {field} {message}")]
    BadState { field: &'static str, message: String },

    #[error("replay file {path}: {message}")]
    Replay { path: String, message: String },

    #[error("environment thread failed: {0}")]
    Runner(String),

    /// The simulation's state left the numbers it can hold.
    #[error("{0}")]
    Unstable(String),
}
