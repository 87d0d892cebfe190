//! vdfp-gpu: VDFP (Value Decomposition with Future Prediction) and its
//! baselines on hand-written WGSL compute kernels through wgpu, with MuJoCo
//! physics on the host.
//!
//! - [`gpu`]: adapter choice, device buffers, shader composition and
//!   reflection, pipeline cache, recorded programs.
//! - [`kernels`]: every kernel, its GPU dispatch and its CPU twin.
//! - [`nn`]: a training step as a graph of kernel ops, layers and parameter
//!   sets, and the executors that run it (CPU twins, wgpu).
//! - [`env`](mod@env): the MuJoCo tasks (Gymnasium v5), delayed rewards, the host-thread runner.
//! - [`algo`]: the training loop and the algorithms (VDFP and its ablations,
//!   DDPG, DDSR, PPO, A2C, TD3, SAC).
//! - [`config`], [`run`]: run configuration, run folders, metrics, checkpoints.
//! - [`sweep`], [`report`]: the paper's experiments as suites, run here or on
//!   Slurm, and their curves and tables.
//! - [`bench`](mod@bench): kernel microbenchmarks shared by `vdfp-gpu bench` and criterion.

// `!(x > 0.0)` is how our range checks reject NaN along with the out-of-range values.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod agents;
pub mod algo;
pub mod bench;
pub mod cli;
pub mod config;
pub mod console;
pub mod env;
pub mod error;
pub mod export;
pub mod gpu;
pub mod kernels;
pub mod nn;
pub mod report;
pub mod run;
pub mod stats;
pub mod sweep;
pub mod train_cmd;
pub mod video;

pub use error::{Error, Result};

/// The linked MuJoCo library's version (e.g. 3017000 for 3.17.0).
pub fn mujoco_version() -> i32 {
    // SAFETY: mj_version takes no arguments and reads a constant.
    unsafe { mujoco_rs::mujoco_c::mj_version() }
}
