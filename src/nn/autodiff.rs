//! Derived backward passes: a [`Tape`] records a program's forward ops as a
//! model states them, and [`Tape::backward`] appends their gradients, one
//! rule per op, written as ops:
//!
//! ```text
//! let mut t = Tape::new(&mut graph, "train_critic");
//! let h = t.dense("h1", &layer1, states, batch, Activation::Relu);
//! let x = t.concat("x2", &[(h, w1), (actions, act)], batch);
//! let q = t.dense("q", &out, x, batch, Activation::Identity);
//! t.mse_loss(q, target, io.loss, 1.0);
//! t.backward(io.loss, &[&critic]);     // gradients of `critic`'s parameters
//! ```
//!
//! Gradients flow only where they are needed: into the parameters of the
//! sets named in `wrt`, and through the tensors between them and the loss.
//! Ops pushed with [`Tape::constant`] (targets, copies out to the host) stop
//! the gradient, as do tensors marked with [`Tape::stop_gradient`]. A
//! tensor that feeds several ops sums its gradients (the first writes, the
//! rest accumulate). The rules emit the ops a hand-written backward pass
//! would, in the same order: for a dense layer the activation's backward,
//! then `dW`, `db` and `dx`.

use std::collections::HashMap;
use std::sync::Arc;

use super::graph::{Graph, Op, Program, T, U};
use super::layers::{Dense, ParamSet};
use super::lstm::{Lstm, LstmActs};
use crate::kernels::conv::ConvBank;
use crate::kernels::dense::{Activation, MatmulShape};
use crate::kernels::elementwise::CopyCols;
use crate::kernels::loss::LogSigmaClip;
use crate::kernels::rng::RngKey;

/// A recorded forward op with a gradient rule.
#[derive(Clone, Debug)]
enum Record {
    /// `y = act(x W + b)`.
    Dense { layer: Dense, x: T, y: T, rows: usize, act: Activation },
    /// `y = x W`, `W` a `[inputs, outputs]` parameter without a bias.
    Linear { w: T, dw: T, x: T, y: T, rows: usize, inputs: usize, outputs: usize },
    /// Columns of `src` copied into columns of `dst`.
    CopyCols { src: T, dst: T, shape: CopyCols },
    /// `loss = weight * mean((pred - target)^2)`; the op itself writes `grad` = d loss / d pred.
    MseLoss { pred: T, grad: T, loss: T },
    /// `out = scale * sum(x)`.
    SumAll { x: T, out: T, scale: f32 },
    /// The KL divergence of N(mu, exp(log_sigma)^2) from N(0, 1); the op writes both gradients.
    KlNormal { mu: T, log_sigma: T, dmu: T, dlog_sigma: T, loss: T },
    /// `out = a * b`, elementwise.
    Pairwise { a: T, b: T, out: T },
    /// `out = relu(a + b)`.
    AddRelu { a: T, b: T, out: T },
    /// `y = sigmoid(h) * x + (1 - sigmoid(h)) * ...`: the highway gate over `x` (see `Op::HighwayForward`).
    Highway { h: T, x: T, y: T },
    /// `out = dropout(x)` with a counter-keyed mask (its backward is the same mask).
    Dropout { x: T, out: T, rate: f32, key: RngKey },
    /// `z = mu + exp(log_sigma) * eps`.
    Reparam { mu: T, log_sigma: T, z: T, eps: T, clip: LogSigmaClip },
    /// The conv bank and its max-pool over time.
    Conv { bank: Arc<ConvBank>, x: T, w: T, dw: T, db: T, y: T, argmax: U, batch: usize },
    /// An LSTM layer through time (one rule for the whole layer).
    Lstm { layer: Lstm, acts: Box<LstmActs>, x: T, out: T },
    /// The log-density of `action` under N(mu, exp(log_std)^2) with a state-independent
    /// `log_std` parameter (`[act]`, its gradient `dlog_std`).
    GaussianLogProb { mu: T, log_std: T, dlog_std: T, action: T, logp: T, rows: usize },
    /// PPO's clipped surrogate loss of `logp` against constants; the op writes `d loss / d logp`.
    ClippedSurrogate { logp: T, dlogp: T, loss: T },
    /// SAC's tanh-squashed Gaussian sample of a `[mu | log_std]` head: the
    /// action and its log-probability (two outputs).
    SquashedGaussian { head: T, action: T, eps: T, logp: T, rows: usize, clip: LogSigmaClip },
    /// `out = min(a, b)`, elementwise.
    Minimum { a: T, b: T, out: T },
    /// `out = a + k exp(log_s) b`, `log_s` one value (SAC's temperature).
    AddExpScaled { a: T, b: T, log_s: T, out: T, k: f32 },
}

impl Record {
    fn output(&self) -> T {
        match *self {
            Record::Dense { y, .. } | Record::Linear { y, .. } | Record::Highway { y, .. } | Record::Conv { y, .. } => {
                y
            }
            Record::CopyCols { dst, .. } => dst,
            Record::MseLoss { loss, .. } | Record::KlNormal { loss, .. } => loss,
            Record::SumAll { out, .. }
            | Record::Pairwise { out, .. }
            | Record::AddRelu { out, .. }
            | Record::Dropout { out, .. }
            | Record::Lstm { out, .. } => out,
            Record::Reparam { z, .. } => z,
            Record::GaussianLogProb { logp, .. } => logp,
            Record::ClippedSurrogate { loss, .. } => loss,
            Record::SquashedGaussian { action, .. } => action,
            Record::Minimum { out, .. } | Record::AddExpScaled { out, .. } => out,
        }
    }

    /// Every tensor the op writes that a gradient can flow back from.
    fn outputs(&self) -> Vec<T> {
        match *self {
            Record::SquashedGaussian { action, logp, .. } => vec![action, logp],
            _ => vec![self.output()],
        }
    }

    /// The tensors the op reads that a gradient can flow into.
    fn inputs(&self) -> Vec<T> {
        match *self {
            Record::Dense { x, .. } | Record::Linear { x, .. } | Record::Conv { x, .. } | Record::Lstm { x, .. } => {
                vec![x]
            }
            Record::CopyCols { src, .. } => vec![src],
            Record::MseLoss { pred, .. } => vec![pred],
            Record::SumAll { x, .. } | Record::Dropout { x, .. } => vec![x],
            Record::KlNormal { mu, log_sigma, .. } | Record::Reparam { mu, log_sigma, .. } => vec![mu, log_sigma],
            Record::Pairwise { a, b, .. } | Record::AddRelu { a, b, .. } => vec![a, b],
            Record::Highway { h, x, .. } => vec![h, x],
            Record::GaussianLogProb { mu, .. } => vec![mu],
            Record::ClippedSurrogate { logp, .. } => vec![logp],
            Record::SquashedGaussian { head, .. } => vec![head],
            Record::Minimum { a, b, .. } | Record::AddExpScaled { a, b, .. } => vec![a, b],
        }
    }

    /// The parameter tensor that decides whether the op's own parameters are trained.
    fn weight(&self) -> Option<T> {
        match *self {
            Record::Dense { layer, .. } => Some(layer.w),
            Record::Linear { w, .. } => Some(w),
            Record::Conv { w, .. } => Some(w),
            Record::Lstm { layer, .. } => Some(layer.w_x),
            Record::GaussianLogProb { log_std, .. } => Some(log_std),
            _ => None,
        }
    }
}

/// A program under construction whose forward ops are recorded for [`Tape::backward`].
pub struct Tape<'g> {
    graph: &'g mut Graph,
    program: Program,
    records: Vec<Record>,
    stopped: Vec<T>,
}

impl<'g> Tape<'g> {
    pub fn new(graph: &'g mut Graph, name: &'static str) -> Self {
        Tape { graph, program: Program::new(name), records: Vec::new(), stopped: Vec::new() }
    }

    fn tensor(&mut self, name: &str, len: usize) -> T {
        let full = format!("{}.{name}", self.program.name);
        self.graph.tensor(full, len)
    }

    /// A new tensor of the program (for a constant op's output).
    pub fn new_tensor(&mut self, name: &str, len: usize) -> T {
        self.tensor(name, len)
    }

    /// `act(x W + b)` of a `[rows, inputs]` input, into a new tensor.
    pub fn dense(&mut self, name: &str, layer: &Dense, x: T, rows: usize, act: Activation) -> T {
        let y = self.tensor(name, rows * layer.outputs);
        self.dense_into(layer, x, y, rows, act);
        y
    }

    /// [`dense`](Self::dense) into a given tensor.
    pub fn dense_into(&mut self, layer: &Dense, x: T, y: T, rows: usize, act: Activation) {
        layer.forward(&mut self.program, x, y, rows, act);
        self.records.push(Record::Dense { layer: *layer, x, y, rows, act });
    }

    /// `x W` of a `[rows, inputs]` input, `W` (`[inputs, outputs]`, gradient `dw`) a parameter without a bias.
    pub fn linear(&mut self, name: &str, (w, dw): (T, T), x: T, rows: usize, outputs: usize) -> T {
        let inputs = w.len / outputs;
        let y = self.tensor(name, rows * outputs);
        self.program.push(Op::Matmul {
            a: x,
            b: w,
            bias: None,
            c: y,
            shape: MatmulShape::new(rows, outputs, inputs),
            act: Activation::Identity,
            accumulate: false,
        });
        self.records.push(Record::Linear { w, dw, x, y, rows, inputs, outputs });
        y
    }

    /// A multilayer perceptron: ReLU hidden layers, `out` on the last one. Returns its output.
    pub fn mlp(&mut self, name: &str, layers: &[Dense], x: T, rows: usize, out: Activation) -> T {
        let mut h = x;
        for (i, layer) in layers.iter().enumerate() {
            let act = if i + 1 == layers.len() { out } else { Activation::Relu };
            h = self.dense(&format!("{name}.h{i}"), layer, h, rows, act);
        }
        h
    }

    /// The columns of `[rows, width]` parts side by side, into a new `[rows, sum of widths]` tensor.
    pub fn concat(&mut self, name: &str, parts: &[(T, usize)], rows: usize) -> T {
        let width: usize = parts.iter().map(|p| p.1).sum();
        let out = self.tensor(name, rows * width);
        let mut at = 0;
        for &(src, cols) in parts {
            self.copy_cols(src, out, CopyCols::block(rows, cols, (cols, 0), (width, at)));
            at += cols;
        }
        out
    }

    /// Copies columns (differentiable).
    pub fn copy_cols(&mut self, src: T, dst: T, shape: CopyCols) {
        self.program.push(Op::CopyCols { src, dst, shape });
        self.records.push(Record::CopyCols { src, dst, shape });
    }

    /// Pushes an op the gradient does not flow through (a target, a copy out for the host).
    pub fn constant(&mut self, op: Op) {
        self.program.push(op);
    }

    /// No gradient flows into `t` or through it.
    pub fn stop_gradient(&mut self, t: T) {
        self.stopped.push(t);
    }

    /// `loss = weight * mean((pred - target)^2)`; `target` is a constant.
    pub fn mse_loss(&mut self, pred: T, target: T, loss: T, weight: f32) {
        let grad = self.tensor("d_pred", pred.len);
        self.program.push(Op::MseLoss { pred, target, grad, loss, weight });
        self.records.push(Record::MseLoss { pred, grad, loss });
    }

    /// `out = scale * sum(x)`.
    pub fn sum_all(&mut self, x: T, out: T, scale: f32) {
        self.program.push(Op::SumAll { x, out, scale });
        self.records.push(Record::SumAll { x, out, scale });
    }

    /// `KL(N(mu, sigma^2) || N(0, 1))` into `loss`, weighted, with `log_sigma` clipped.
    pub fn kl_normal(&mut self, mu: T, log_sigma: T, loss: T, rows: usize, clip: LogSigmaClip, weight: f32) {
        let (dmu, dlog_sigma) = (self.tensor("d_mu", mu.len), self.tensor("d_log_sigma", log_sigma.len));
        self.program.push(Op::KlNormal { mu, log_sigma, dmu, dlog_sigma, loss, rows, clip, weight });
        self.records.push(Record::KlNormal { mu, log_sigma, dmu, dlog_sigma, loss });
    }

    /// `a * b`, elementwise.
    pub fn pairwise(&mut self, name: &str, a: T, b: T) -> T {
        let out = self.tensor(name, a.len);
        self.program.push(Op::PairwiseForward { a, b, out });
        self.records.push(Record::Pairwise { a, b, out });
        out
    }

    /// `relu(a + b)`.
    pub fn add_relu(&mut self, name: &str, a: T, b: T) -> T {
        let out = self.tensor(name, a.len);
        self.program.push(Op::AddClamp { a, b, out, lo: 0.0, hi: f32::MAX });
        self.records.push(Record::AddRelu { a, b, out });
        out
    }

    /// The highway layer's gate over `x`, with `h` its dense layer's output.
    pub fn highway(&mut self, name: &str, h: T, x: T) -> T {
        let y = self.tensor(name, x.len);
        self.program.push(Op::HighwayForward { h, x, y });
        self.records.push(Record::Highway { h, x, y });
        y
    }

    /// Dropout at `rate`, its mask from `key`'s stream.
    pub fn dropout(&mut self, name: &str, x: T, rate: f32, key: RngKey) -> T {
        let out = self.tensor(name, x.len);
        self.program.push(Op::Dropout { x, out, rate, key });
        self.records.push(Record::Dropout { x, out, rate, key });
        out
    }

    /// `z = mu + exp(log_sigma) * eps`, `eps` drawn from `key`'s stream and clipped to +-`noise_clip`.
    pub fn reparam(&mut self, name: &str, mu: T, log_sigma: T, noise_clip: f32, clip: LogSigmaClip, key: RngKey) -> T {
        let (z, eps) = (self.tensor(name, mu.len), self.tensor(&format!("{name}.eps"), mu.len));
        self.program.push(Op::ReparamForward { mu, log_sigma, z, eps, noise_clip, clip, key });
        self.records.push(Record::Reparam { mu, log_sigma, z, eps, clip });
        z
    }

    /// The conv bank (weights `w`, biases `bias`, their gradients) over `batch` windows, max-pooled, into `y`.
    #[allow(clippy::too_many_arguments)]
    pub fn conv(&mut self, bank: &Arc<ConvBank>, (w, bias): (T, T), (dw, db): (T, T), x: T, y: T, batch: usize) {
        let argmax = self.graph.u32_tensor(y.len);
        self.program.push(Op::ConvForward { bank: bank.clone(), x, w, bias, y, argmax, batch });
        self.records.push(Record::Conv { bank: bank.clone(), x, w, dw, db, y, argmax, batch });
    }

    /// An LSTM layer through time over `x`, its output in the activations' output tensor.
    pub fn lstm(&mut self, layer: &Lstm, acts: &LstmActs, x: T, out: T) {
        acts.forward(&mut self.program, layer, x);
        self.records.push(Record::Lstm { layer: *layer, acts: Box::new(acts.clone()), x, out });
    }

    /// `logp` = the log-density of `action` under N(mu, exp(log_std)^2) per row;
    /// `log_std` is a parameter (`[act]`) whose gradient is `dlog_std`.
    pub fn gaussian_log_prob(&mut self, mu: T, (log_std, dlog_std): (T, T), action: T, logp: T, rows: usize) {
        self.program.push(Op::GaussianLogProb { mu, log_std, action, logp, rows });
        self.records.push(Record::GaussianLogProb { mu, log_std, dlog_std, action, logp, rows });
    }

    /// PPO's clipped surrogate objective of `logp` (the ratio to `logp_old`,
    /// times `advantage`, clipped at 1 +- `clip`) into `loss`, the share of
    /// clipped rows into `clipped`.
    pub fn clipped_surrogate(&mut self, logp: T, logp_old: T, advantage: T, loss: T, clipped: T, clip: f32) {
        let dlogp = self.tensor("d_logp", logp.len);
        self.program.push(Op::ClippedSurrogate { logp, logp_old, advantage, dlogp, loss, clipped, clip });
        self.records.push(Record::ClippedSurrogate { logp, dlogp, loss });
    }

    /// SAC's policy sample: the tanh-squashed Gaussian of a `[mu | log_std]`
    /// head (`sample` false: the mean action), returning (action, log-probability).
    #[allow(clippy::too_many_arguments)]
    pub fn squashed_gaussian(
        &mut self,
        name: &str,
        head: T,
        rows: usize,
        clip: LogSigmaClip,
        sample: bool,
        key: RngKey,
    ) -> (T, T) {
        let act = head.len / rows / 2;
        let (action, eps, logp) = (
            self.tensor(&format!("{name}.action"), rows * act),
            self.tensor(&format!("{name}.eps"), rows * act),
            self.tensor(&format!("{name}.logp"), rows),
        );
        self.program.push(Op::SquashedGaussianForward { head, action, eps, logp, rows, clip, sample, key });
        self.records.push(Record::SquashedGaussian { head, action, eps, logp, rows, clip });
        (action, logp)
    }

    /// `min(a, b)`, elementwise.
    pub fn minimum(&mut self, name: &str, a: T, b: T) -> T {
        let out = self.tensor(name, a.len);
        self.program.push(Op::Minimum { a, b, out });
        self.records.push(Record::Minimum { a, b, out });
        out
    }

    /// `a + k exp(log_s) b` (`log_s` one value, a constant here).
    pub fn add_exp_scaled(&mut self, name: &str, a: T, b: T, log_s: T, k: f32) -> T {
        let out = self.tensor(name, a.len);
        self.program.push(Op::AddExpScaled { a, b, log_s, out, k });
        self.records.push(Record::AddExpScaled { a, b, log_s, out, k });
        out
    }

    /// The graph the tape allocates in (for activations a model lays out itself).
    pub fn graph(&mut self) -> &mut Graph {
        self.graph
    }

    /// The program so far, for ops outside the tape's view (Adam, target updates).
    pub fn program(&mut self) -> &mut Program {
        &mut self.program
    }

    /// The finished program.
    pub fn finish(self) -> Program {
        self.program
    }

    /// Appends the gradient of `loss` (the output of [`mse_loss`](Self::mse_loss)
    /// or [`sum_all`](Self::sum_all)) with respect to every parameter of `wrt`,
    /// into the sets' gradient tensors (written, not accumulated).
    pub fn backward(&mut self, loss: T, wrt: &[&ParamSet]) {
        self.backward_sum(&[loss], wrt);
    }

    /// [`backward`](Self::backward) of the sum of several losses (e.g. a
    /// reconstruction loss and a KL term, each written by its own op).
    pub fn backward_sum(&mut self, losses: &[T], wrt: &[&ParamSet]) {
        let in_wrt = |t: T| wrt.iter().any(|set| set.span_param.offset <= t.offset && t.end() <= set.span_param.end());
        let stop_list = self.stopped.clone();
        let stopped = |t: T| stop_list.iter().any(|s| s.offset == t.offset && s.len == t.len);
        // Which tensors depend on the parameters, in recording order.
        let mut depends: Vec<T> = Vec::new();
        let on_path =
            |depends: &Vec<T>, t: T| !stopped(t) && depends.iter().any(|d| d.offset == t.offset && d.len == t.len);
        for r in &self.records {
            let hit = r.weight().is_some_and(in_wrt) || r.inputs().iter().any(|&x| on_path(&depends, x));
            if hit && !stopped(r.output()) {
                depends.extend(r.outputs());
            }
        }
        // Gradient tensors, keyed by (offset, len): (the gradient, whether some op wrote it yet).
        let mut grads: HashMap<(usize, usize), (T, bool)> = HashMap::new();
        let key = |t: T| (t.offset, t.len);
        let mut last_seed = 0;
        for &loss in losses {
            let seed =
                self.records.iter().rposition(|r| r.output() == loss).expect("each loss is a recorded op's output");
            last_seed = last_seed.max(seed + 1);
            match self.records[seed] {
                Record::MseLoss { pred, grad, .. } => {
                    grads.insert(key(pred), (grad, true));
                }
                Record::KlNormal { mu, log_sigma, dmu, dlog_sigma, .. } => {
                    grads.insert(key(mu), (dmu, true));
                    grads.insert(key(log_sigma), (dlog_sigma, true));
                }
                Record::ClippedSurrogate { logp, dlogp, .. } => {
                    grads.insert(key(logp), (dlogp, true));
                }
                Record::SumAll { x, scale, .. } => {
                    let dx = self.tensor("d_sum", x.len);
                    self.program.push(Op::Fill { out: dx, value: scale });
                    grads.insert(key(x), (dx, true));
                }
                _ => panic!("backward starts at a loss: mse_loss, kl_normal, clipped_surrogate or sum_all"),
            }
        }
        let records: Vec<Record> = self.records[..last_seed].to_vec();
        for (n, r) in records.iter().enumerate().rev() {
            if let &Record::SquashedGaussian { head, action, eps, logp, rows, clip } = r {
                let grad = |t: T| grads.get(&key(t)).filter(|g| g.1).map(|g| g.0);
                if let (Some(_), _) | (_, Some(_)) = (grad(action), grad(logp)) {
                    // The op takes both gradients: a missing one is zero.
                    let or_zero = |tape: &mut Self, g: Option<T>, t: T, what: &str| {
                        g.unwrap_or_else(|| {
                            let z = tape.tensor(&format!("zero{n}.{what}"), t.len);
                            tape.program.push(Op::Fill { out: z, value: 0.0 });
                            z
                        })
                    };
                    let daction = or_zero(self, grad(action), action, "action");
                    let dlogp = or_zero(self, grad(logp), logp, "logp");
                    let dhead = self.fresh_grad(&mut grads, head, on_path(&depends, head), n, "head");
                    self.program.push(Op::SquashedGaussianBackward {
                        head,
                        eps,
                        action,
                        daction,
                        dlogp,
                        dhead,
                        rows,
                        clip,
                    });
                }
                continue;
            }
            let Some(&(dy, true)) = grads.get(&key(r.output())) else { continue };
            let needs = |t: T| on_path(&depends, t);
            match r {
                &Record::Dense { layer, x, y, rows, act } => {
                    let dz = if act == Activation::Identity {
                        dy
                    } else {
                        let dz = self.tensor(&format!("dz{n}"), y.len);
                        self.program.push(Op::ActivationBackward { y, dy, dz, act });
                        dz
                    };
                    let (w, dw, inputs, outputs) = (layer.w, layer.dw, layer.inputs, layer.outputs);
                    if in_wrt(w) {
                        let accumulate = self.weight_grad(&mut grads, x, dz, dw, (rows, inputs, outputs));
                        self.program.push(Op::SumRows {
                            x: dz,
                            out: layer.db,
                            rows,
                            cols: outputs,
                            scale: 1.0,
                            accumulate,
                        });
                    }
                    if needs(x) {
                        self.input_grad(&mut grads, dz, w, x, (rows, inputs, outputs), n);
                    }
                }
                &Record::Linear { w, dw, x, rows, inputs, outputs, .. } => {
                    if in_wrt(w) {
                        self.weight_grad(&mut grads, x, dy, dw, (rows, inputs, outputs));
                    }
                    if needs(x) {
                        self.input_grad(&mut grads, dy, w, x, (rows, inputs, outputs), n);
                    }
                }
                &Record::CopyCols { src, shape, .. } => {
                    if needs(src) {
                        let (d_src, accumulate) = self.grad_of(&mut grads, src, n);
                        let covers_src = shape.cols == shape.src.stride && shape.rows * shape.cols == src.len;
                        if !accumulate && !covers_src {
                            self.program.push(Op::Fill { out: d_src, value: 0.0 });
                        }
                        let back = CopyCols {
                            rows: shape.rows,
                            cols: shape.cols,
                            src: shape.dst,
                            dst: shape.src,
                            accumulate: accumulate || !covers_src,
                        };
                        self.program.push(Op::CopyCols { src: dy, dst: d_src, shape: back });
                    }
                }
                &Record::Pairwise { a, b, .. } => {
                    // The op writes both gradients; an input that needs none gets scratch.
                    let (da, db) = (
                        self.fresh_grad(&mut grads, a, needs(a), n, "a"),
                        self.fresh_grad(&mut grads, b, needs(b), n, "b"),
                    );
                    self.program.push(Op::PairwiseBackward { a, b, dout: dy, da, db });
                }
                &Record::AddRelu { a, b, out } => {
                    // Both branches get dy where the ReLU is on.
                    let first = if needs(a) { a } else { b };
                    let da = self.fresh_grad(&mut grads, first, true, n, "a");
                    self.program.push(Op::ActivationBackward { y: out, dy, dz: da, act: Activation::Relu });
                    if needs(a) && needs(b) {
                        let db = self.fresh_grad(&mut grads, b, true, n, "b");
                        self.program.push(Op::CopyCols { src: da, dst: db, shape: CopyCols::all(b.len) });
                    }
                }
                &Record::Highway { h, x, .. } => {
                    let (dh, dx) = (
                        self.fresh_grad(&mut grads, h, needs(h), n, "h"),
                        self.fresh_grad(&mut grads, x, needs(x), n, "x"),
                    );
                    self.program.push(Op::HighwayBackward { h, x, dy, dh, dx });
                }
                &Record::Dropout { x, rate, key: mask, .. } => {
                    if needs(x) {
                        let dx = self.fresh_grad(&mut grads, x, true, n, "x");
                        // The same mask (the same key and counter) on the gradient.
                        self.program.push(Op::Dropout { x: dy, out: dx, rate, key: mask });
                    }
                }
                &Record::Reparam { mu, log_sigma, eps, clip, .. } => {
                    // dmu += dz, dlog_sigma += dz * exp(log_sigma) * eps: both accumulate (or both write).
                    let written = |t: T| grads.get(&key(t)).is_some_and(|g| g.1);
                    let accumulate = written(mu) || written(log_sigma);
                    let target = |tape: &mut Self, t: T, grads: &mut HashMap<(usize, usize), (T, bool)>| {
                        let fresh = !grads.get(&key(t)).is_some_and(|g| g.1);
                        let (g, _) = tape.grad_of(grads, t, n);
                        if accumulate && fresh {
                            tape.program.push(Op::Fill { out: g, value: 0.0 });
                        }
                        g
                    };
                    let dmu = target(self, mu, &mut grads);
                    let dlog_sigma = target(self, log_sigma, &mut grads);
                    self.program.push(Op::ReparamBackward {
                        log_sigma,
                        eps,
                        dz: dy,
                        dmu,
                        dlog_sigma,
                        clip,
                        accumulate,
                    });
                }
                Record::Conv { bank, x, w, dw, db, y, argmax, batch } => {
                    let (x, w, dw, db, y, argmax, batch) = (*x, *w, *dw, *db, *y, *argmax, *batch);
                    if in_wrt(w) {
                        self.program.push(Op::ConvBackwardFilter {
                            bank: bank.clone(),
                            x,
                            y,
                            dy,
                            argmax,
                            dw,
                            dbias: db,
                            batch,
                        });
                    }
                    if needs(x) {
                        let dx = self.fresh_grad(&mut grads, x, true, n, "x");
                        self.program.push(Op::ConvBackwardInput { bank: bank.clone(), w, y, dy, argmax, dx, batch });
                    }
                }
                Record::Lstm { layer, acts, x, .. } => {
                    let dx = needs(*x).then(|| self.fresh_grad(&mut grads, *x, true, n, "x"));
                    acts.backward(&mut self.program, layer, *x, dy, dx);
                }
                &Record::GaussianLogProb { mu, log_std, dlog_std, action, rows, .. } => {
                    // The op writes d/d mu per row and d/d log_std per row; the parameter's gradient sums the rows.
                    let dmu = self.fresh_grad(&mut grads, mu, needs(mu), n, "mu");
                    let dlog_std_rows = self.tensor(&format!("dlog_std_rows{n}"), rows * log_std.len);
                    self.program.push(Op::GaussianLogProbBackward {
                        mu,
                        log_std,
                        action,
                        dlogp: dy,
                        dmu,
                        dlog_std_rows,
                        rows,
                    });
                    if in_wrt(log_std) {
                        self.program.push(Op::SumRows {
                            x: dlog_std_rows,
                            out: dlog_std,
                            rows,
                            cols: log_std.len,
                            scale: 1.0,
                            accumulate: false,
                        });
                    }
                }
                &Record::Minimum { a, b, .. } => {
                    let (da, db) = (
                        self.fresh_grad(&mut grads, a, needs(a), n, "a"),
                        self.fresh_grad(&mut grads, b, needs(b), n, "b"),
                    );
                    self.program.push(Op::MinimumBackward { a, b, dout: dy, da, db });
                }
                &Record::AddExpScaled { a, b, log_s, k, .. } => {
                    // d/da = dy (the same tensor, where a has no gradient yet); d/db = k exp(log_s) dy.
                    if needs(a) {
                        match grads.get(&key(a)) {
                            Some(&(ga, true)) => {
                                let shape = CopyCols { accumulate: true, ..CopyCols::all(a.len) };
                                self.program.push(Op::CopyCols { src: dy, dst: ga, shape });
                            }
                            _ => {
                                grads.insert(key(a), (dy, true));
                            }
                        }
                    }
                    if needs(b) {
                        let zeros = self.tensor(&format!("zeros{n}"), b.len);
                        self.program.push(Op::Fill { out: zeros, value: 0.0 });
                        let db = self.fresh_grad(&mut grads, b, true, n, "b");
                        self.program.push(Op::AddExpScaled { a: zeros, b: dy, log_s, out: db, k });
                    }
                }
                Record::SquashedGaussian { .. } => unreachable!("handled above"),
                Record::MseLoss { .. }
                | Record::SumAll { .. }
                | Record::KlNormal { .. }
                | Record::ClippedSurrogate { .. } => {
                    // A loss: its gradient is a seed (or it is not part of this backward pass).
                }
            }
        }
    }

    /// `dW (+)= x^T dz` for a `[rows, inputs] x [inputs, outputs]` product; a
    /// layer used twice adds its second gradient to the first. Returns whether it added.
    fn weight_grad(
        &mut self,
        grads: &mut HashMap<(usize, usize), (T, bool)>,
        x: T,
        dz: T,
        dw: T,
        (rows, inputs, outputs): (usize, usize, usize),
    ) -> bool {
        let accumulate = grads.get(&(dw.offset, dw.len)).is_some_and(|g| g.1);
        self.program.push(Op::Matmul {
            a: x,
            b: dz,
            bias: None,
            c: dw,
            shape: MatmulShape { m: inputs, n: outputs, k: rows, trans_a: true, trans_b: false },
            act: Activation::Identity,
            accumulate,
        });
        grads.insert((dw.offset, dw.len), (dw, true));
        accumulate
    }

    /// `dx (+)= dz W^T` into `x`'s gradient (written first, added after).
    fn input_grad(
        &mut self,
        grads: &mut HashMap<(usize, usize), (T, bool)>,
        dz: T,
        w: T,
        x: T,
        (rows, inputs, outputs): (usize, usize, usize),
        n: usize,
    ) {
        let (dx, accumulate) = self.grad_of(grads, x, n);
        self.program.push(Op::Matmul {
            a: dz,
            b: w,
            bias: None,
            c: dx,
            shape: MatmulShape { m: rows, n: inputs, k: outputs, trans_a: false, trans_b: true },
            act: Activation::Identity,
            accumulate,
        });
    }

    /// A gradient tensor for an op that writes (never adds) its input gradient:
    /// the input's own where it needs one and has none yet, scratch otherwise.
    fn fresh_grad(
        &mut self,
        grads: &mut HashMap<(usize, usize), (T, bool)>,
        t: T,
        needed: bool,
        n: usize,
        what: &str,
    ) -> T {
        if !needed {
            return self.tensor(&format!("scratch{n}.{what}"), t.len);
        }
        let (g, written) = self.grad_of(grads, t, n);
        assert!(!written, "an op that writes its input gradient found it already written: feed that input once");
        g
    }

    /// The gradient tensor of `t` (allocated on first use) and whether an op already wrote it.
    fn grad_of(&mut self, grads: &mut HashMap<(usize, usize), (T, bool)>, t: T, n: usize) -> (T, bool) {
        let entry = match grads.get(&(t.offset, t.len)) {
            Some(&g) => g,
            None => (self.tensor(&format!("d{n}"), t.len), false),
        };
        grads.insert((t.offset, t.len), (entry.0, true));
        entry
    }
}
