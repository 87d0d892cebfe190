//! An LSTM layer over a sequence as graph ops: the input projection of every
//! step in one matmul, then per step the recurrent matmul and
//! `lstm/cell_forward`; backward through time per step (`lstm/cell_backward`
//! and two matmuls), then the input weights' gradient over all steps in one
//! matmul. The layer's output is the last step's hidden state, or with true
//! lengths each row's hidden state at its own last valid step (the padding
//! after it then changes nothing, as with TensorFlow's `dynamic_rnn` and
//! `sequence_length`).

use super::graph::{Graph, Op, Program, T, U};
use super::layers::{Init, ParamSet, ParamSetBuilder};
use crate::kernels::dense::{Activation, MatmulShape};
use crate::kernels::lstm::{LstmLengths, LstmStep};

/// TensorFlow's default `forget_bias` of its LSTM cells.
pub const FORGET_BIAS: f32 = 1.0;

/// Where an LSTM's parameters sit in a [`ParamSetBuilder`].
#[derive(Clone, Copy, Debug)]
pub struct LstmIndex {
    w_x: super::layers::ParamIndex,
    w_h: super::layers::ParamIndex,
    bias: super::layers::ParamIndex,
    inputs: usize,
    hidden: usize,
}

/// Adds an LSTM `inputs -> hidden` (`W_x [inputs, 4 hidden]`, `W_h [hidden, 4
/// hidden]`, bias `[4 hidden]`; PyTorch's uniform initialisation).
pub fn lstm_params(bld: &mut ParamSetBuilder, name: &str, inputs: usize, hidden: usize) -> LstmIndex {
    let init = Init::TorchUniform { fan_in: hidden };
    LstmIndex {
        w_x: bld.param_shaped(&format!("{name}.weight_input"), &[inputs, 4 * hidden], init.clone()),
        w_h: bld.param_shaped(&format!("{name}.weight_hidden"), &[hidden, 4 * hidden], init),
        bias: bld.param(&format!("{name}.bias"), 4 * hidden, Init::Zeros),
        inputs,
        hidden,
    }
}

/// An allocated LSTM layer's tensors.
#[derive(Clone, Copy, Debug)]
pub struct Lstm {
    pub w_x: T,
    pub w_h: T,
    pub bias: T,
    pub dw_x: T,
    pub dw_h: T,
    pub dbias: T,
    pub inputs: usize,
    pub hidden: usize,
}

impl Lstm {
    pub fn from_set(set: &ParamSet, index: LstmIndex) -> Self {
        let ((w_x, dw_x), (w_h, dw_h), (bias, dbias)) =
            (set.param(index.w_x), set.param(index.w_h), set.param(index.bias));
        Lstm { w_x, w_h, bias, dw_x, dw_h, dbias, inputs: index.inputs, hidden: index.hidden }
    }
}

/// The activations of one pass over `[batch, steps, inputs]` and the scratch of its backward pass.
#[derive(Clone, Debug)]
pub struct LstmActs {
    batch: usize,
    steps: usize,
    pre_x: T,
    hw: T,
    zeros_gates: T,
    zeros_state: T,
    gates: Vec<T>,
    c: Vec<T>,
    /// Hidden states of steps 0..steps-1: without lengths the last is the
    /// layer's output (given by the caller); with lengths they are views of one
    /// `[steps, batch, hidden]` tensor.
    h: Vec<T>,
    /// True lengths: the rows' valid window steps, the shape, and the output and all-steps states.
    lengths: Option<(U, LstmLengths, T, T)>,
    dgates: T,
    dgates_all: T,
    dh: T,
    dc: [T; 2],
}

impl LstmActs {
    /// `out` (`[batch, hidden]`) receives the last hidden state.
    pub fn new(g: &mut Graph, prefix: &str, l: &Lstm, batch: usize, steps: usize, out: T) -> Self {
        Self::build(g, prefix, l, batch, steps, out, None)
    }

    /// `out` receives each row's hidden state at its last valid step: row b's
    /// window holds `lengths[b]` valid steps of `window`, which the `steps`
    /// cover in equal parts.
    #[allow(clippy::too_many_arguments)]
    pub fn with_lengths(
        g: &mut Graph,
        prefix: &str,
        l: &Lstm,
        batch: usize,
        steps: usize,
        window: usize,
        lengths: U,
        out: T,
    ) -> Self {
        Self::build(g, prefix, l, batch, steps, out, Some((lengths, window)))
    }

    fn build(
        g: &mut Graph,
        prefix: &str,
        l: &Lstm,
        batch: usize,
        steps: usize,
        out: T,
        lengths: Option<(U, usize)>,
    ) -> Self {
        let (gate_len, state_len) = (batch * 4 * l.hidden, batch * l.hidden);
        let mut per_step = |what: &str, len: usize| -> Vec<T> {
            (0..steps).map(|t| g.tensor(format!("{prefix}.{what}{t}"), len)).collect()
        };
        let gates = per_step("gates", gate_len);
        let c = per_step("c", state_len);
        let (h, lengths) = match lengths {
            None => {
                let mut h = per_step("h", state_len);
                *h.last_mut().expect("at least one step") = out;
                (h, None)
            }
            Some((lengths, window)) => {
                // Each step's view aligned as every tensor is.
                let stride = state_len.next_multiple_of(super::graph::ALIGN);
                let h_all = g.tensor(format!("{prefix}.h_all"), (steps - 1) * stride + state_len);
                let h = (0..steps).map(|t| T { offset: h_all.offset + t * stride, len: state_len }).collect();
                let shape = LstmLengths { batch, hidden: l.hidden, steps, window, stride };
                (h, Some((lengths, shape, out, h_all)))
            }
        };
        LstmActs {
            batch,
            steps,
            pre_x: g.tensor(format!("{prefix}.pre_x"), batch * steps * 4 * l.hidden),
            hw: g.tensor(format!("{prefix}.hw"), gate_len),
            zeros_gates: g.tensor(format!("{prefix}.zeros_gates"), gate_len),
            zeros_state: g.tensor(format!("{prefix}.zeros_state"), state_len),
            gates,
            c,
            h,
            lengths,
            dgates: g.tensor(format!("{prefix}.dgates"), gate_len),
            dgates_all: g.tensor(format!("{prefix}.dgates_all"), batch * steps * 4 * l.hidden),
            dh: g.tensor(format!("{prefix}.dh"), state_len),
            dc: [g.tensor(format!("{prefix}.dc_a"), state_len), g.tensor(format!("{prefix}.dc_b"), state_len)],
        }
    }

    fn step(&self, l: &Lstm, t: usize) -> LstmStep {
        LstmStep { batch: self.batch, hidden: l.hidden, steps: self.steps, t }
    }

    /// Forward over `x` (`[batch * steps, inputs]`, rows b * steps + t).
    pub fn forward(&self, p: &mut Program, l: &Lstm, x: T) {
        let (b, n, hid) = (self.batch, self.steps, l.hidden);
        p.push(Op::Fill { out: self.zeros_gates, value: 0.0 });
        p.push(Op::Fill { out: self.zeros_state, value: 0.0 });
        p.push(Op::Matmul {
            a: x,
            b: l.w_x,
            bias: Some(l.bias),
            c: self.pre_x,
            shape: MatmulShape::new(b * n, 4 * hid, l.inputs),
            act: Activation::Identity,
            accumulate: false,
        });
        for t in 0..n {
            let (hw, c_prev) = if t == 0 {
                (self.zeros_gates, self.zeros_state)
            } else {
                p.push(Op::Matmul {
                    a: self.h[t - 1],
                    b: l.w_h,
                    bias: None,
                    c: self.hw,
                    shape: MatmulShape::new(b, 4 * hid, hid),
                    act: Activation::Identity,
                    accumulate: false,
                });
                (self.hw, self.c[t - 1])
            };
            p.push(Op::LstmCellForward {
                pre_x: self.pre_x,
                hw,
                c_prev,
                gates: self.gates[t],
                c: self.c[t],
                h: self.h[t],
                step: self.step(l, t),
                forget_bias: FORGET_BIAS,
            });
        }
        if let Some((lengths, shape, out, h_all)) = self.lengths {
            p.push(Op::LstmSelectLast { h_all, lengths, out, shape });
        }
    }

    /// Backward from `d_out` (the gradient of the last hidden state): writes
    /// the layer's parameter gradients and, if given, `dx` (`[batch * steps, inputs]`).
    pub fn backward(&self, p: &mut Program, l: &Lstm, x: T, d_out: T, dx: Option<T>) {
        let (b, n, hid) = (self.batch, self.steps, l.hidden);
        if n == 1 {
            p.push(Op::Fill { out: l.dw_h, value: 0.0 });
        }
        for t in (0..n).rev() {
            // With true lengths the output's gradient enters each row at its own last step.
            if let Some((lengths, shape, _, _)) = self.lengths {
                p.push(Op::LstmInjectGrad { d_out, lengths, dh: self.dh, shape, t, accumulate: t < n - 1 });
            }
            let dh = if t == n - 1 && self.lengths.is_none() { d_out } else { self.dh };
            let (dc_next, dc_prev) = if t == n - 1 {
                (self.zeros_state, self.dc[0])
            } else {
                (self.dc[(n - 1 - t + 1) % 2], self.dc[(n - 1 - t) % 2])
            };
            let c_prev = if t == 0 { self.zeros_state } else { self.c[t - 1] };
            p.push(Op::LstmCellBackward {
                gates: self.gates[t],
                c_prev,
                c: self.c[t],
                dh,
                dc_next,
                dgates: self.dgates,
                dgates_all: self.dgates_all,
                dc_prev,
                step: self.step(l, t),
            });
            if t > 0 {
                // dW_h += h_{t-1}^T dgates_t;  dh_{t-1} = dgates_t W_h^T
                p.push(Op::Matmul {
                    a: self.h[t - 1],
                    b: self.dgates,
                    bias: None,
                    c: l.dw_h,
                    shape: MatmulShape { m: hid, n: 4 * hid, k: b, trans_a: true, trans_b: false },
                    act: Activation::Identity,
                    accumulate: t < n - 1,
                });
                p.push(Op::Matmul {
                    a: self.dgates,
                    b: l.w_h,
                    bias: None,
                    c: self.dh,
                    shape: MatmulShape { m: b, n: hid, k: 4 * hid, trans_a: false, trans_b: true },
                    act: Activation::Identity,
                    accumulate: false,
                });
            }
        }
        p.push(Op::Matmul {
            a: x,
            b: self.dgates_all,
            bias: None,
            c: l.dw_x,
            shape: MatmulShape { m: l.inputs, n: 4 * hid, k: b * n, trans_a: true, trans_b: false },
            act: Activation::Identity,
            accumulate: false,
        });
        p.push(Op::SumRows {
            x: self.dgates_all,
            out: l.dbias,
            rows: b * n,
            cols: 4 * hid,
            scale: 1.0,
            accumulate: false,
        });
        if let Some(dx) = dx {
            p.push(Op::Matmul {
                a: self.dgates_all,
                b: l.w_x,
                bias: None,
                c: dx,
                shape: MatmulShape { m: b * n, n: l.inputs, k: 4 * hid, trans_a: false, trans_b: true },
                act: Activation::Identity,
                accumulate: false,
            });
        }
    }
}
