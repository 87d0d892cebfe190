//! A training step as data: a [`Graph`] lays out every tensor a model needs
//! (parameters, gradients, Adam moments, activations, batch inputs) in one
//! flat f32 arena (plus a small u32 arena for arg-max indices), and a
//! [`Program`] is a fixed list of kernel invocations ([`Op`]) over those
//! tensors. Programs are built once, at start-up, and replayed every step.
//!
//! The same program runs on every executor: [`CpuExecutor`] interprets each
//! op with the kernel's CPU twin; a wgpu executor turns each op into the
//! kernel's dispatch over views of one device buffer (tensor offsets are
//! aligned to 64 floats, which satisfies every adapter's storage offset
//! alignment). Random numbers inside ops come from the counter-based
//! generator keyed on step counters that are themselves bumped by an op, so
//! both executors draw the same numbers.

use std::sync::Arc;

use crate::error::{Result, shape_error};
use crate::kernels::conv::ConvBank;
use crate::kernels::dense::{Activation, MatmulShape};
use crate::kernels::elementwise::CopyCols;
use crate::kernels::loss::LogSigmaClip;
use crate::kernels::lstm::LstmStep;
use crate::kernels::replay::GatherShape;
use crate::kernels::optim::AdamConfig;
use crate::kernels::rng::{Distribution, RngKey};
use crate::kernels::{conv, dense, elementwise, loss, lstm, optim, policy, reduce, replay, rng};

/// Tensor offsets are multiples of this many floats (256 bytes).
pub const ALIGN: usize = 64;

/// An f32 tensor: a range of the graph's arena.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct T {
    pub offset: usize,
    pub len: usize,
}

impl T {
    fn end(&self) -> usize {
        self.offset + self.len
    }

    fn overlaps(&self, other: &T) -> bool {
        self.offset < other.end() && other.offset < self.end()
    }
}

/// A u32 tensor (arg-max indices): a range of the graph's u32 arena.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct U {
    pub offset: usize,
    pub len: usize,
}

/// The layout of every tensor of a model.
#[derive(Clone, Debug, Default)]
pub struct Graph {
    names: Vec<(String, T)>,
    f32_len: usize,
    u32_len: usize,
    counters: u32,
}

impl Graph {
    pub fn new() -> Self {
        Graph::default()
    }

    /// A new zero-initialised f32 tensor.
    pub fn tensor(&mut self, name: impl Into<String>, len: usize) -> T {
        let offset = self.f32_len.next_multiple_of(ALIGN);
        self.f32_len = offset + len;
        let t = T { offset, len };
        self.names.push((name.into(), t));
        t
    }

    /// A new u32 tensor.
    pub fn u32_tensor(&mut self, len: usize) -> U {
        let offset = self.u32_len.next_multiple_of(ALIGN);
        self.u32_len = offset + len;
        U { offset, len }
    }

    /// A new step counter slot (for Adam's step count or a random stream).
    pub fn counter(&mut self) -> u32 {
        self.counters += 1;
        self.counters - 1
    }

    /// The tensor covering `first` through `last` and everything between
    /// (a parameter set allocated in one run, for one Adam op).
    pub fn span(first: T, last: T) -> T {
        T { offset: first.offset, len: last.end() - first.offset }
    }

    pub fn f32_len(&self) -> usize {
        self.f32_len
    }

    pub fn u32_len(&self) -> usize {
        self.u32_len
    }

    pub fn counters(&self) -> u32 {
        self.counters
    }

    /// Named tensors, in allocation order.
    pub fn named(&self) -> &[(String, T)] {
        &self.names
    }
}

/// One kernel invocation. Each variant is one WGSL kernel (or the fused pair
/// of a layer) and its CPU twin, with the same arguments.
#[derive(Clone, Debug)]
pub enum Op {
    Matmul { a: T, b: T, bias: Option<T>, c: T, shape: MatmulShape, act: Activation, accumulate: bool },
    ActivationBackward { y: T, dy: T, dz: T, act: Activation },
    SumRows { x: T, out: T, rows: usize, cols: usize, scale: f32, accumulate: bool },
    SumAll { x: T, out: T, scale: f32 },
    Fill { out: T, value: f32 },
    ConvForward { bank: Arc<ConvBank>, x: T, w: T, bias: T, y: T, argmax: U, batch: usize },
    ConvBackwardFilter { bank: Arc<ConvBank>, x: T, y: T, dy: T, argmax: U, dw: T, dbias: T, batch: usize },
    ConvBackwardInput { bank: Arc<ConvBank>, w: T, y: T, dy: T, argmax: U, dx: T, batch: usize },
    HighwayForward { h: T, x: T, y: T },
    HighwayBackward { h: T, x: T, dy: T, dh: T, dx: T },
    PairwiseForward { a: T, b: T, out: T },
    PairwiseBackward { a: T, b: T, dout: T, da: T, db: T },
    CopyCols { src: T, dst: T, shape: CopyCols },
    Dropout { x: T, out: T, rate: f32, key: RngKey },
    MseLoss { pred: T, target: T, grad: T, loss: T, weight: f32 },
    KlNormal { mu: T, log_sigma: T, dmu: T, dlog_sigma: T, loss: T, rows: usize, clip: LogSigmaClip, weight: f32 },
    ReparamForward { mu: T, log_sigma: T, z: T, eps: T, noise_clip: f32, clip: LogSigmaClip, key: RngKey },
    ReparamBackward { log_sigma: T, eps: T, dz: T, dmu: T, dlog_sigma: T, clip: LogSigmaClip, accumulate: bool },
    RngFill { out: T, key: RngKey, dist: Distribution },
    Adam { counter_slot: u32, grad: T, param: T, m: T, v: T, cfg: AdamConfig },
    CounterIncrement { slot: u32 },
    Polyak { source: T, target: T, tau: f32 },
    TdTarget { reward: T, done: T, q_next: T, y: T, gamma: f32 },
    Minimum { a: T, b: T, out: T },
    AddClamp { a: T, b: T, out: T, lo: f32, hi: f32 },
    MinimumBackward { a: T, b: T, dout: T, da: T, db: T },
    GatherWindows { steps: T, starts: U, lengths: U, windows: T, conditions: T, states: T, shape: GatherShape },
    LstmCellForward { pre_x: T, hw: T, c_prev: T, gates: T, c: T, h: T, step: LstmStep, forget_bias: f32 },
    LstmCellBackward { gates: T, c_prev: T, c: T, dh: T, dc_next: T, dgates: T, dgates_all: T, dc_prev: T, step: LstmStep },
    AddExpScaled { a: T, b: T, log_s: T, out: T, k: f32 },
    SquashedGaussianForward { head: T, action: T, eps: T, logp: T, rows: usize, clip: LogSigmaClip, sample: bool, key: RngKey },
    SquashedGaussianBackward { head: T, eps: T, action: T, daction: T, dlogp: T, dhead: T, rows: usize, clip: LogSigmaClip },
    GaussianLogProb { mu: T, log_std: T, action: T, logp: T, rows: usize },
    GaussianLogProbBackward { mu: T, log_std: T, action: T, dlogp: T, dmu: T, dlog_std_rows: T, rows: usize },
    ClippedSurrogate { logp: T, logp_old: T, advantage: T, dlogp: T, loss: T, clipped: T, clip: f32 },
    EntropyTemperature { log_alpha: T, logp: T, dlog_alpha: T, loss: T, target_entropy: f32 },
}

impl Op {
    /// The kernel this op runs (for errors and profiles).
    pub fn name(&self) -> &'static str {
        match self {
            Op::Matmul { .. } => "linear/matmul",
            Op::ActivationBackward { .. } => "linear/activation_backward",
            Op::SumRows { .. } => "reduce/sum_rows",
            Op::SumAll { .. } => "reduce/sum_all",
            Op::Fill { .. } => "reduce/fill",
            Op::ConvForward { .. } => "conv/conv_bank_forward",
            Op::ConvBackwardFilter { .. } => "conv/conv_bank_backward_filter",
            Op::ConvBackwardInput { .. } => "conv/conv_bank_backward_input",
            Op::HighwayForward { .. } => "elementwise/highway_forward",
            Op::HighwayBackward { .. } => "elementwise/highway_backward",
            Op::PairwiseForward { .. } => "elementwise/pairwise_forward",
            Op::PairwiseBackward { .. } => "elementwise/pairwise_backward",
            Op::CopyCols { .. } => "elementwise/copy_cols",
            Op::Dropout { .. } => "elementwise/dropout",
            Op::MseLoss { .. } => "loss/mse_loss",
            Op::KlNormal { .. } => "loss/kl_normal",
            Op::ReparamForward { .. } => "loss/reparam_forward",
            Op::ReparamBackward { .. } => "loss/reparam_backward",
            Op::RngFill { .. } => "random/rng_fill",
            Op::Adam { .. } => "optim/adam",
            Op::CounterIncrement { .. } => "optim/counter_increment",
            Op::Polyak { .. } => "optim/polyak",
            Op::TdTarget { .. } => "loss/td_target",
            Op::Minimum { .. } => "elementwise/minimum",
            Op::AddClamp { .. } => "elementwise/add_clamp",
            Op::MinimumBackward { .. } => "elementwise/minimum_backward",
            Op::GatherWindows { .. } => "replay/gather_windows",
            Op::LstmCellForward { .. } => "lstm/cell_forward",
            Op::LstmCellBackward { .. } => "lstm/cell_backward",
            Op::AddExpScaled { .. } => "elementwise/add_exp_scaled",
            Op::SquashedGaussianForward { .. } => "policy/squashed_gaussian_forward",
            Op::SquashedGaussianBackward { .. } => "policy/squashed_gaussian_backward",
            Op::GaussianLogProb { .. } => "policy/gaussian_log_prob",
            Op::GaussianLogProbBackward { .. } => "policy/gaussian_log_prob_backward",
            Op::ClippedSurrogate { .. } => "policy/clipped_surrogate",
            Op::EntropyTemperature { .. } => "policy/entropy_temperature",
        }
    }

    /// (tensors read only, tensors written) — a tensor both read and written
    /// (accumulation, Adam's parameter) is listed as written.
    fn access(&self) -> (Vec<T>, Vec<T>) {
        match *self {
            Op::Matmul { a, b, bias, c, .. } => (vec![a, b].into_iter().chain(bias).collect(), vec![c]),
            Op::ActivationBackward { y, dy, dz, .. } => (vec![y, dy], vec![dz]),
            Op::SumRows { x, out, .. } | Op::SumAll { x, out, .. } => (vec![x], vec![out]),
            Op::Fill { out, .. } | Op::RngFill { out, .. } => (vec![], vec![out]),
            Op::ConvForward { x, w, bias, y, .. } => (vec![x, w, bias], vec![y]),
            Op::ConvBackwardFilter { x, y, dy, dw, dbias, .. } => (vec![x, y, dy], vec![dw, dbias]),
            Op::ConvBackwardInput { w, y, dy, dx, .. } => (vec![w, y, dy], vec![dx]),
            Op::HighwayForward { h, x, y } => (vec![h, x], vec![y]),
            Op::HighwayBackward { h, x, dy, dh, dx } => (vec![h, x, dy], vec![dh, dx]),
            Op::PairwiseForward { a, b, out } => (vec![a, b], vec![out]),
            Op::PairwiseBackward { a, b, dout, da, db } => (vec![a, b, dout], vec![da, db]),
            Op::CopyCols { src, dst, .. } => (vec![src], vec![dst]),
            Op::Dropout { x, out, .. } => (vec![x], vec![out]),
            Op::MseLoss { pred, target, grad, loss, .. } => (vec![pred, target], vec![grad, loss]),
            Op::KlNormal { mu, log_sigma, dmu, dlog_sigma, loss, .. } => (vec![mu, log_sigma], vec![dmu, dlog_sigma, loss]),
            Op::ReparamForward { mu, log_sigma, z, eps, .. } => (vec![mu, log_sigma], vec![z, eps]),
            Op::ReparamBackward { log_sigma, eps, dz, dmu, dlog_sigma, .. } => (vec![log_sigma, eps, dz], vec![dmu, dlog_sigma]),
            Op::Adam { grad, param, m, v, .. } => (vec![grad], vec![param, m, v]),
            Op::CounterIncrement { .. } => (vec![], vec![]),
            Op::Polyak { source, target, .. } => (vec![source], vec![target]),
            Op::TdTarget { reward, done, q_next, y, .. } => (vec![reward, done, q_next], vec![y]),
            Op::Minimum { a, b, out } | Op::AddClamp { a, b, out, .. } => (vec![a, b], vec![out]),
            Op::MinimumBackward { a, b, dout, da, db } => (vec![a, b, dout], vec![da, db]),
            Op::GatherWindows { steps, windows, conditions, states, .. } => (vec![steps], vec![windows, conditions, states]),
            Op::LstmCellForward { pre_x, hw, c_prev, gates, c, h, .. } => (vec![pre_x, hw, c_prev], vec![gates, c, h]),
            Op::LstmCellBackward { gates, c_prev, c, dh, dc_next, dgates, dgates_all, dc_prev, .. } => (vec![gates, c_prev, c, dh, dc_next], vec![dgates, dgates_all, dc_prev]),
            Op::AddExpScaled { a, b, log_s, out, .. } => (vec![a, b, log_s], vec![out]),
            Op::SquashedGaussianForward { head, action, eps, logp, .. } => (vec![head], vec![action, eps, logp]),
            Op::SquashedGaussianBackward { head, eps, action, daction, dlogp, dhead, .. } => (vec![head, eps, action, daction, dlogp], vec![dhead]),
            Op::GaussianLogProb { mu, log_std, action, logp, .. } => (vec![mu, log_std, action], vec![logp]),
            Op::GaussianLogProbBackward { mu, log_std, action, dlogp, dmu, dlog_std_rows, .. } => (vec![mu, log_std, action, dlogp], vec![dmu, dlog_std_rows]),
            Op::ClippedSurrogate { logp, logp_old, advantage, dlogp, loss, clipped, .. } => (vec![logp, logp_old, advantage], vec![dlogp, loss, clipped]),
            Op::EntropyTemperature { log_alpha, logp, dlog_alpha, loss, .. } => (vec![log_alpha, logp], vec![dlog_alpha, loss]),
        }
    }
}

/// A fixed list of ops, replayed as a whole.
#[derive(Clone, Debug, Default)]
pub struct Program {
    pub name: &'static str,
    pub ops: Vec<Op>,
}

impl Program {
    pub fn new(name: &'static str) -> Self {
        Program { name, ops: Vec::new() }
    }

    /// Appends an op. A written tensor may not overlap any other operand: the
    /// kernels (and the CPU twins' slices) assume no aliasing.
    pub fn push(&mut self, op: Op) {
        let (reads, writes) = op.access();
        for (i, w) in writes.iter().enumerate() {
            let clash = reads.iter().any(|r| r.overlaps(w)) || writes[i + 1..].iter().any(|o| o.overlaps(w));
            assert!(!clash, "{} in program {}: an output overlaps another operand ({op:?})", op.name(), self.name);
        }
        self.ops.push(op);
    }
}

/// Runs programs with the kernels' CPU twins, on host memory laid out as the graph says.
pub struct CpuExecutor {
    pub data: Vec<f32>,
    pub indices: Vec<u32>,
    pub counters: Vec<u32>,
}

impl CpuExecutor {
    pub fn new(graph: &Graph) -> Self {
        CpuExecutor { data: vec![0.0; graph.f32_len()], indices: vec![0; graph.u32_len()], counters: vec![0; graph.counters() as usize] }
    }

    pub fn get(&self, t: T) -> &[f32] {
        &self.data[t.offset..t.end()]
    }

    pub fn get_mut(&mut self, t: T) -> &mut [f32] {
        &mut self.data[t.offset..t.end()]
    }

    pub fn set(&mut self, t: T, values: &[f32]) -> Result<()> {
        if values.len() != t.len {
            return Err(shape_error("upload", format!("{} values for a tensor of {}", values.len(), t.len), format!("{t:?}")));
        }
        self.get_mut(t).copy_from_slice(values);
        Ok(())
    }

    /// Runs every op of `program` in order.
    pub fn run(&mut self, program: &Program) -> Result<()> {
        for op in &program.ops {
            self.run_op(op)?;
        }
        Ok(())
    }

    fn run_op(&mut self, op: &Op) -> Result<()> {
        let len = self.data.len();
        let base = self.data.as_mut_ptr();
        let check = |t: &T| assert!(t.end() <= len, "tensor {t:?} outside the arena of {len}");
        // SAFETY: every range is inside the arena (checked above each use),
        // and Program::push has checked that written ranges overlap no other
        // operand of the same op, so no &mut aliases a & or another &mut.
        let r = |t: T| -> &[f32] {
            check(&t);
            unsafe { std::slice::from_raw_parts(base.add(t.offset), t.len) }
        };
        let w = |t: T| -> &mut [f32] {
            check(&t);
            unsafe { std::slice::from_raw_parts_mut(base.add(t.offset), t.len) }
        };
        match op.clone() {
            Op::Matmul { a, b, bias, c, shape, act, accumulate } => dense::cpu::matmul(r(a), r(b), bias.map(r), w(c), shape, act, accumulate)?,
            Op::ActivationBackward { y, dy, dz, act } => dense::cpu::activation_backward(r(y), r(dy), w(dz), act),
            Op::SumRows { x, out, rows, cols, scale, accumulate } => reduce::cpu::sum_rows(r(x), w(out), rows, cols, scale, accumulate),
            Op::SumAll { x, out, scale } => w(out)[0] = reduce::cpu::sum_all(r(x), scale),
            Op::Fill { out, value } => reduce::cpu::fill(w(out), value),
            Op::ConvForward { bank, x, w: wt, bias, y, argmax, batch } => {
                let idx = &mut self.indices[argmax.offset..argmax.offset + argmax.len];
                conv::cpu::conv_bank_forward(&bank, r(x), r(wt), r(bias), w(y), idx, batch)?
            }
            Op::ConvBackwardFilter { bank, x, y, dy, argmax, dw, dbias, batch } => {
                let idx = &self.indices[argmax.offset..argmax.offset + argmax.len];
                conv::cpu::conv_bank_backward_filter(&bank, r(x), r(y), r(dy), idx, w(dw), w(dbias), batch)?
            }
            Op::ConvBackwardInput { bank, w: wt, y, dy, argmax, dx, batch } => {
                let idx = &self.indices[argmax.offset..argmax.offset + argmax.len];
                conv::cpu::conv_bank_backward_input(&bank, r(wt), r(y), r(dy), idx, w(dx), batch)?
            }
            Op::HighwayForward { h, x, y } => elementwise::cpu::highway_forward(r(h), r(x), w(y)),
            Op::HighwayBackward { h, x, dy, dh, dx } => elementwise::cpu::highway_backward(r(h), r(x), r(dy), w(dh), w(dx)),
            Op::PairwiseForward { a, b, out } => elementwise::cpu::pairwise_forward(r(a), r(b), w(out)),
            Op::PairwiseBackward { a, b, dout, da, db } => elementwise::cpu::pairwise_backward(r(a), r(b), r(dout), w(da), w(db)),
            Op::CopyCols { src, dst, shape } => elementwise::cpu::copy_cols(r(src), w(dst), shape)?,
            Op::Dropout { x, out, rate, key } => elementwise::cpu::dropout(r(x), w(out), rate, key, self.counters[key.counter_slot as usize]),
            Op::MseLoss { pred, target, grad, loss, weight } => w(loss)[0] = loss::cpu::mse_loss(r(pred), r(target), w(grad), weight),
            Op::KlNormal { mu, log_sigma, dmu, dlog_sigma, loss, rows, clip, weight } => {
                w(loss)[0] = loss::cpu::kl_normal(r(mu), r(log_sigma), w(dmu), w(dlog_sigma), rows, clip, weight)
            }
            Op::ReparamForward { mu, log_sigma, z, eps, noise_clip, clip, key } => {
                loss::cpu::reparam_forward(r(mu), r(log_sigma), w(z), w(eps), noise_clip, clip, key, self.counters[key.counter_slot as usize])
            }
            Op::ReparamBackward { log_sigma, eps, dz, dmu, dlog_sigma, clip, accumulate } => {
                loss::cpu::reparam_backward(r(log_sigma), r(eps), r(dz), w(dmu), w(dlog_sigma), clip, accumulate)
            }
            Op::RngFill { out, key, dist } => rng::cpu::rng_fill(w(out), key, self.counters[key.counter_slot as usize], dist),
            Op::Adam { counter_slot, grad, param, m, v, cfg } => optim::cpu::adam(self.counters[counter_slot as usize], r(grad), w(param), w(m), w(v), cfg),
            Op::CounterIncrement { slot } => self.counters[slot as usize] = self.counters[slot as usize].wrapping_add(1),
            Op::Polyak { source, target, tau } => optim::cpu::polyak(r(source), w(target), tau),
            Op::TdTarget { reward, done, q_next, y, gamma } => loss::cpu::td_target(r(reward), r(done), r(q_next), w(y), gamma),
            Op::Minimum { a, b, out } => elementwise::cpu::minimum(r(a), r(b), w(out)),
            Op::AddClamp { a, b, out, lo, hi } => elementwise::cpu::add_clamp(r(a), r(b), w(out), lo, hi),
            Op::MinimumBackward { a, b, dout, da, db } => elementwise::cpu::minimum_backward(r(a), r(b), r(dout), w(da), w(db)),
            Op::GatherWindows { steps, starts, lengths, windows, conditions, states, shape } => {
                let idx = &self.indices;
                let (st, ln) = (&idx[starts.offset..starts.offset + starts.len], &idx[lengths.offset..lengths.offset + lengths.len]);
                replay::cpu::gather_windows(r(steps), st, ln, w(windows), w(conditions), w(states), shape)
            }
            Op::LstmCellForward { pre_x, hw, c_prev, gates, c, h, step, forget_bias } => lstm::cpu::cell_forward(r(pre_x), r(hw), r(c_prev), w(gates), w(c), w(h), step, forget_bias),
            Op::LstmCellBackward { gates, c_prev, c, dh, dc_next, dgates, dgates_all, dc_prev, step } => {
                lstm::cpu::cell_backward(r(gates), r(c_prev), r(c), r(dh), r(dc_next), w(dgates), w(dgates_all), w(dc_prev), step)
            }
            Op::AddExpScaled { a, b, log_s, out, k } => elementwise::cpu::add_exp_scaled(r(a), r(b), r(log_s)[0], w(out), k),
            Op::SquashedGaussianForward { head, action, eps, logp, rows, clip, sample, key } => {
                policy::cpu::squashed_gaussian_forward(r(head), w(action), w(eps), w(logp), rows, clip, sample, key, self.counters[key.counter_slot as usize])
            }
            Op::SquashedGaussianBackward { head, eps, action, daction, dlogp, dhead, rows, clip } => {
                policy::cpu::squashed_gaussian_backward(r(head), r(eps), r(action), r(daction), r(dlogp), w(dhead), rows, clip)
            }
            Op::GaussianLogProb { mu, log_std, action, logp, rows } => policy::cpu::gaussian_log_prob(r(mu), r(log_std), r(action), w(logp), rows),
            Op::GaussianLogProbBackward { mu, log_std, action, dlogp, dmu, dlog_std_rows, rows } => {
                policy::cpu::gaussian_log_prob_backward(r(mu), r(log_std), r(action), r(dlogp), w(dmu), w(dlog_std_rows), rows)
            }
            Op::ClippedSurrogate { logp, logp_old, advantage, dlogp, loss, clipped, clip } => {
                let (l, c) = policy::cpu::clipped_surrogate(r(logp), r(logp_old), r(advantage), w(dlogp), clip);
                w(loss)[0] = l;
                w(clipped)[0] = c;
            }
            Op::EntropyTemperature { log_alpha, logp, dlog_alpha, loss, target_entropy } => {
                let (l, g) = policy::cpu::entropy_temperature(r(log_alpha)[0], r(logp), target_entropy);
                w(loss)[0] = l;
                w(dlog_alpha)[0] = g;
            }
        }
        Ok(())
    }
}
