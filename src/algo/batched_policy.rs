//! The deterministic policy over a batch of states in one program: what
//! evaluation's episodes run when they step in lockstep (one forward for
//! all of them per step, instead of one round trip per episode). Each
//! algorithm builds one beside its one-state `act` program, over the same
//! parameters, for the run's `eval_episodes` rows.

use crate::error::Result;
use crate::kernels::dense::Activation;
use crate::nn::autodiff::Tape;
use crate::nn::executor::Executor;
use crate::nn::graph::{Graph, Program, T};
use crate::nn::layers::Dense;

/// A policy program over `rows` states: `states` `[rows, obs]` in,
/// `actions` `[rows, act]` out.
pub struct BatchedPolicy {
    pub program: Program,
    pub states: T,
    pub actions: T,
    pub rows: usize,
}

impl BatchedPolicy {
    /// The tanh-squashed MLP policy `pi(s)` most algorithms act with, for
    /// `rows` states; `None` for one row (the `act` program serves that).
    pub fn mlp(g: &mut Graph, layers: &[Dense], obs: usize, rows: usize) -> Option<Self> {
        if rows < 2 {
            return None;
        }
        let states = g.tensor("in.eval_states", rows * obs);
        let mut t = Tape::new(g, "eval_act");
        let actions = t.mlp("eval_pi", layers, states, rows, Activation::Tanh);
        Some(BatchedPolicy { program: t.finish(), states, actions, rows })
    }

    /// The actions for `obs` (`rows` states, row-major) in one program and
    /// readback; `None` if this program takes another number of rows.
    pub fn run(&self, exec: &mut dyn Executor, obs: &[f32], rows: usize) -> Option<Result<Vec<f32>>> {
        (rows == self.rows && obs.len() == self.states.len).then(|| {
            exec.upload(self.states, obs)?;
            exec.run_and_download(&self.program, self.actions)
        })
    }
}
