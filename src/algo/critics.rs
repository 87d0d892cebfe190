//! The Q network over `[s, a]` that TD3 and SAC share (two of them each,
//! plus targets): an MLP with ReLU hidden layers and a linear output,
//! PyTorch-default initialised like both algorithms' reference code.

use crate::kernels::dense::Activation;
use crate::nn::autodiff::Tape;
use crate::nn::graph::T;
use crate::nn::layers::{Dense, DenseIndex, InitScheme, ParamSetBuilder, mlp_builder};

/// A Q network over the concatenation `[s, a]`.
pub struct QNet {
    pub layers: Vec<Dense>,
}

impl QNet {
    /// Q(s, a) of a batch of `rows`, recorded on a tape (its backward pass is derived).
    pub fn q_on(&self, t: &mut Tape, name: &str, s: T, a: T, rows: usize) -> T {
        let act = self.layers[0].inputs - s.len / rows;
        let x = t.concat(&format!("{name}.x"), &[(s, s.len / rows), (a, act)], rows);
        t.mlp(name, &self.layers, x, rows, Activation::Identity)
    }
}

/// A Q network's parameters, `[s, a] -> hidden... -> 1`.
pub fn q_builder(name: &'static str, inputs: usize, hidden: &[usize]) -> (ParamSetBuilder, Vec<DenseIndex>) {
    mlp_builder(name, inputs, 1, hidden, InitScheme::Torch)
}
