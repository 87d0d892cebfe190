//! The Q network over `[s, a]` that TD3 and SAC share (two of them each,
//! plus targets): an MLP with ReLU hidden layers and a linear output,
//! PyTorch-default initialised like both algorithms' reference code.

use crate::kernels::dense::Activation;
use crate::kernels::elementwise::CopyCols;
use crate::nn::autodiff::Tape;
use crate::nn::graph::{Graph, Op, Program, T};
use crate::nn::layers::{Dense, DenseIndex, InitScheme, ParamSetBuilder, mlp_backward, mlp_builder, mlp_forward};

/// A Q network over the concatenation `[s, a]`.
pub struct QNet {
    pub layers: Vec<Dense>,
}

/// Activations of one Q pass.
pub struct QActs {
    pub x: T,
    pub h: Vec<T>,
    pub dz: Vec<T>,
    pub d: Vec<T>,
    /// Gradient of the input `[s, a]` (written when asked for).
    pub dx: T,
}

impl QNet {
    pub fn acts(&self, g: &mut Graph, prefix: &str, b: usize) -> QActs {
        QActs {
            x: g.tensor(format!("{prefix}.x"), b * self.layers[0].inputs),
            h: self.layers.iter().enumerate().map(|(i, l)| g.tensor(format!("{prefix}.h{i}"), b * l.outputs)).collect(),
            dz: self
                .layers
                .iter()
                .enumerate()
                .map(|(i, l)| g.tensor(format!("{prefix}.dz{i}"), b * l.outputs))
                .collect(),
            d: self.layers.iter().enumerate().map(|(i, l)| g.tensor(format!("{prefix}.d{i}"), b * l.outputs)).collect(),
            dx: g.tensor(format!("{prefix}.dx"), b * self.layers[0].inputs),
        }
    }

    /// The Q values `[B]` of a pass.
    pub fn q(acts: &QActs) -> T {
        *acts.h.last().expect("layers")
    }

    /// Where the gradient of the Q values goes before [`backward`](Self::backward).
    pub fn dq(acts: &QActs) -> T {
        *acts.d.last().expect("layers")
    }

    /// Q(s, a) of a batch of `rows`, recorded on a tape (its backward pass is derived).
    pub fn q_on(&self, t: &mut Tape, name: &str, s: T, a: T, rows: usize) -> T {
        let act = self.layers[0].inputs - s.len / rows;
        let x = t.concat(&format!("{name}.x"), &[(s, s.len / rows), (a, act)], rows);
        t.mlp(name, &self.layers, x, rows, Activation::Identity)
    }

    /// Concatenates `s` and `a` into the input, then runs the layers.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(&self, p: &mut Program, acts: &QActs, s: T, a: T, b: usize, obs: usize, act: usize) {
        p.push(Op::CopyCols { src: s, dst: acts.x, shape: CopyCols::block(b, obs, (obs, 0), (obs + act, 0)) });
        p.push(Op::CopyCols { src: a, dst: acts.x, shape: CopyCols::block(b, act, (act, 0), (obs + act, obs)) });
        mlp_forward(p, &self.layers, acts.x, &acts.h, b, Activation::Identity);
    }

    /// Backward from `dq` (in `acts.d.last()`); `input_grad` also writes `acts.dx`.
    pub fn backward(&self, p: &mut Program, acts: &QActs, b: usize, param_grads: bool, input_grad: bool) {
        mlp_backward(
            p,
            &self.layers,
            acts.x,
            &acts.h,
            &acts.d,
            &acts.dz,
            b,
            Activation::Identity,
            param_grads,
            input_grad.then_some(acts.dx),
        );
    }
}

/// A Q network's parameters, `[s, a] -> hidden... -> 1`.
pub fn q_builder(name: &'static str, inputs: usize, hidden: &[usize]) -> (ParamSetBuilder, Vec<DenseIndex>) {
    mlp_builder(name, inputs, 1, hidden, InitScheme::Torch)
}
