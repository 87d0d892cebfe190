//! The Q network over `[s, a]` that TD3 and SAC share (two of them each,
//! plus targets): an MLP with ReLU hidden layers and a linear output,
//! PyTorch-default initialised like both algorithms' reference code.

use crate::kernels::dense::Activation;
use crate::nn::autodiff::Tape;
use crate::nn::graph::T;
use crate::nn::layers::{Dense, DenseIndex, InitScheme, ParamSet, ParamSetBuilder, mlp_builder};

/// A Q network over the concatenation `[s, a]`.
pub struct QNet {
    pub layers: Vec<Dense>,
}

impl QNet {
    /// Trains two critics on the same target `y`: each Q_i(s, a) on its MSE (into
    /// `loss_i`), its gradient and its Adam step. Returns the first critic's Q(s, a).
    pub fn fit_pair(
        t: &mut Tape,
        critics: [(&QNet, &ParamSet, T); 2],
        (states, actions): (T, T),
        y: T,
        rows: usize,
    ) -> T {
        let mut first = None;
        for (i, (q, set, loss)) in critics.into_iter().enumerate() {
            let q_sa = q.q_on(t, &format!("online{}", i + 1), states, actions, rows);
            t.mse_loss(q_sa, y, loss, 1.0);
            t.backward(loss, &[set]);
            set.adam_step(t.program());
            first.get_or_insert(q_sa);
        }
        first.expect("two critics")
    }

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
