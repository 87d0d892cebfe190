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

use crate::kernels::conv::ConvBank;
use crate::kernels::dense::{Activation, MatmulShape};
use crate::kernels::elementwise::CopyCols;
use crate::kernels::loss::LogSigmaClip;
use crate::kernels::lstm::{LstmLengths, LstmStep};
use crate::kernels::optim::AdamConfig;
use crate::kernels::replay::GatherShape;
use crate::kernels::rng::{Distribution, RngKey};

/// Tensor offsets are multiples of this many floats (256 bytes).
pub const ALIGN: usize = 64;

/// An f32 tensor: a range of the graph's arena.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct T {
    pub offset: usize,
    pub len: usize,
}

impl T {
    /// One past the tensor's last value.
    pub fn end(&self) -> usize {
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

impl U {
    fn overlaps(&self, other: &U) -> bool {
        self.offset < other.offset + other.len && other.offset < self.offset + self.len
    }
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
    Matmul {
        a: T,
        b: T,
        bias: Option<T>,
        c: T,
        shape: MatmulShape,
        act: Activation,
        accumulate: bool,
    },
    ActivationBackward {
        y: T,
        dy: T,
        dz: T,
        act: Activation,
    },
    SumRows {
        x: T,
        out: T,
        rows: usize,
        cols: usize,
        scale: f32,
        accumulate: bool,
    },
    SumAll {
        x: T,
        out: T,
        scale: f32,
    },
    Fill {
        out: T,
        value: f32,
    },
    ConvForward {
        bank: Arc<ConvBank>,
        x: T,
        w: T,
        bias: T,
        y: T,
        argmax: U,
        batch: usize,
    },
    ConvBackwardFilter {
        bank: Arc<ConvBank>,
        x: T,
        y: T,
        dy: T,
        argmax: U,
        dw: T,
        dbias: T,
        batch: usize,
    },
    ConvBackwardInput {
        bank: Arc<ConvBank>,
        w: T,
        y: T,
        dy: T,
        argmax: U,
        dx: T,
        batch: usize,
    },
    HighwayForward {
        h: T,
        x: T,
        y: T,
    },
    HighwayBackward {
        h: T,
        x: T,
        dy: T,
        dh: T,
        dx: T,
    },
    PairwiseForward {
        a: T,
        b: T,
        out: T,
    },
    PairwiseBackward {
        a: T,
        b: T,
        dout: T,
        da: T,
        db: T,
    },
    CopyCols {
        src: T,
        dst: T,
        shape: CopyCols,
    },
    Dropout {
        x: T,
        out: T,
        rate: f32,
        key: RngKey,
    },
    MseLoss {
        pred: T,
        target: T,
        grad: T,
        loss: T,
        weight: f32,
    },
    KlNormal {
        mu: T,
        log_sigma: T,
        dmu: T,
        dlog_sigma: T,
        loss: T,
        rows: usize,
        clip: LogSigmaClip,
        weight: f32,
    },
    ReparamForward {
        mu: T,
        log_sigma: T,
        z: T,
        eps: T,
        noise_clip: f32,
        clip: LogSigmaClip,
        key: RngKey,
    },
    ReparamBackward {
        log_sigma: T,
        eps: T,
        dz: T,
        dmu: T,
        dlog_sigma: T,
        clip: LogSigmaClip,
        accumulate: bool,
    },
    RngFill {
        out: T,
        key: RngKey,
        dist: Distribution,
    },
    Adam {
        counter_slot: u32,
        grad: T,
        param: T,
        m: T,
        v: T,
        cfg: AdamConfig,
    },
    CounterIncrement {
        slot: u32,
    },
    Polyak {
        source: T,
        target: T,
        tau: f32,
    },
    TdTarget {
        reward: T,
        done: T,
        q_next: T,
        y: T,
        gamma: f32,
    },
    Minimum {
        a: T,
        b: T,
        out: T,
    },
    AddClamp {
        a: T,
        b: T,
        out: T,
        lo: f32,
        hi: f32,
    },
    MinimumBackward {
        a: T,
        b: T,
        dout: T,
        da: T,
        db: T,
    },
    GatherWindows {
        steps: T,
        starts: U,
        lengths: U,
        windows: T,
        conditions: T,
        states: T,
        shape: GatherShape,
    },
    LstmCellForward {
        pre_x: T,
        hw: T,
        c_prev: T,
        gates: T,
        c: T,
        h: T,
        step: LstmStep,
        forget_bias: f32,
    },
    LstmCellBackward {
        gates: T,
        c_prev: T,
        c: T,
        dh: T,
        dc_next: T,
        dgates: T,
        dgates_all: T,
        dc_prev: T,
        step: LstmStep,
    },
    /// `out` = each row's hidden state at its true last step (`h_all` is [steps, batch, hidden]).
    LstmSelectLast {
        h_all: T,
        lengths: U,
        out: T,
        shape: LstmLengths,
    },
    /// `dh` = (or += with `accumulate`) `d_out` in the rows whose last step is `t`.
    LstmInjectGrad {
        d_out: T,
        lengths: U,
        dh: T,
        shape: LstmLengths,
        t: usize,
        accumulate: bool,
    },
    AddExpScaled {
        a: T,
        b: T,
        log_s: T,
        out: T,
        k: f32,
    },
    SquashedGaussianForward {
        head: T,
        action: T,
        eps: T,
        logp: T,
        rows: usize,
        clip: LogSigmaClip,
        sample: bool,
        key: RngKey,
    },
    SquashedGaussianBackward {
        head: T,
        eps: T,
        action: T,
        daction: T,
        dlogp: T,
        dhead: T,
        rows: usize,
        clip: LogSigmaClip,
    },
    GaussianLogProb {
        mu: T,
        log_std: T,
        action: T,
        logp: T,
        rows: usize,
    },
    GaussianLogProbBackward {
        mu: T,
        log_std: T,
        action: T,
        dlogp: T,
        dmu: T,
        dlog_std_rows: T,
        rows: usize,
    },
    ClippedSurrogate {
        logp: T,
        logp_old: T,
        advantage: T,
        dlogp: T,
        loss: T,
        clipped: T,
        clip: f32,
    },
    EntropyTemperature {
        log_alpha: T,
        logp: T,
        dlog_alpha: T,
        loss: T,
        target_entropy: f32,
    },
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
            Op::LstmSelectLast { .. } => "lstm/select_last",
            Op::LstmInjectGrad { .. } => "lstm/inject_grad",
            Op::AddExpScaled { .. } => "elementwise/add_exp_scaled",
            Op::SquashedGaussianForward { .. } => "policy/squashed_gaussian_forward",
            Op::SquashedGaussianBackward { .. } => "policy/squashed_gaussian_backward",
            Op::GaussianLogProb { .. } => "policy/gaussian_log_prob",
            Op::GaussianLogProbBackward { .. } => "policy/gaussian_log_prob_backward",
            Op::ClippedSurrogate { .. } => "policy/clipped_surrogate",
            Op::EntropyTemperature { .. } => "policy/entropy_temperature",
        }
    }

    /// A rough size of the op: multiply-adds for products, otherwise the
    /// floats it writes.
    fn work(&self) -> usize {
        match self {
            Op::Matmul { shape, .. } => shape.m * shape.n * shape.k,
            Op::ConvForward { bank, batch, .. }
            | Op::ConvBackwardFilter { bank, batch, .. }
            | Op::ConvBackwardInput { bank, batch, .. } => (bank.flops(*batch) / 2.0) as usize,
            _ => self.access().1.iter().map(|t| t.len).sum(),
        }
    }

    /// The kernel with its shape, for profiles.
    pub fn label(&self) -> String {
        match self {
            Op::Matmul { shape, act, accumulate, bias, .. } => format!(
                "{} {}x{}x{}{}{} {:?}{}{}",
                self.name(),
                shape.m,
                shape.n,
                shape.k,
                if shape.trans_a { " At" } else { "" },
                if shape.trans_b { " Bt" } else { "" },
                act,
                if bias.is_some() { " +bias" } else { "" },
                if *accumulate { " +=" } else { "" }
            ),
            Op::ConvForward { batch, .. }
            | Op::ConvBackwardFilter { batch, .. }
            | Op::ConvBackwardInput { batch, .. } => format!("{} batch {batch}", self.name()),
            Op::Adam { grad, .. } => format!("{} {} params", self.name(), grad.len),
            _ => self.name().to_string(),
        }
    }

    /// (u32 tensors read, u32 tensors written)
    fn u32_access(&self) -> (Vec<U>, Vec<U>) {
        match *self {
            Op::ConvForward { argmax, .. } => (vec![], vec![argmax]),
            Op::ConvBackwardFilter { argmax, .. } | Op::ConvBackwardInput { argmax, .. } => (vec![argmax], vec![]),
            Op::GatherWindows { starts, lengths, .. } => (vec![starts, lengths], vec![]),
            Op::LstmSelectLast { lengths, .. } | Op::LstmInjectGrad { lengths, .. } => (vec![lengths], vec![]),
            _ => (vec![], vec![]),
        }
    }

    /// (counter slots read, counter slots written)
    fn counter_access(&self) -> (Vec<u32>, Vec<u32>) {
        match *self {
            Op::CounterIncrement { slot } => (vec![], vec![slot]),
            Op::Adam { counter_slot, .. } => (vec![counter_slot], vec![]),
            Op::Dropout { key, .. }
            | Op::ReparamForward { key, .. }
            | Op::RngFill { key, .. }
            | Op::SquashedGaussianForward { key, .. } => (vec![key.counter_slot], vec![]),
            _ => (vec![], vec![]),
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
            Op::KlNormal { mu, log_sigma, dmu, dlog_sigma, loss, .. } => {
                (vec![mu, log_sigma], vec![dmu, dlog_sigma, loss])
            }
            Op::ReparamForward { mu, log_sigma, z, eps, .. } => (vec![mu, log_sigma], vec![z, eps]),
            Op::ReparamBackward { log_sigma, eps, dz, dmu, dlog_sigma, .. } => {
                (vec![log_sigma, eps, dz], vec![dmu, dlog_sigma])
            }
            Op::Adam { grad, param, m, v, .. } => (vec![grad], vec![param, m, v]),
            Op::CounterIncrement { .. } => (vec![], vec![]),
            Op::Polyak { source, target, .. } => (vec![source], vec![target]),
            Op::TdTarget { reward, done, q_next, y, .. } => (vec![reward, done, q_next], vec![y]),
            Op::Minimum { a, b, out } | Op::AddClamp { a, b, out, .. } => (vec![a, b], vec![out]),
            Op::MinimumBackward { a, b, dout, da, db } => (vec![a, b, dout], vec![da, db]),
            Op::GatherWindows { steps, windows, conditions, states, .. } => {
                (vec![steps], vec![windows, conditions, states])
            }
            Op::LstmCellForward { pre_x, hw, c_prev, gates, c, h, .. } => (vec![pre_x, hw, c_prev], vec![gates, c, h]),
            Op::LstmCellBackward { gates, c_prev, c, dh, dc_next, dgates, dgates_all, dc_prev, .. } => {
                (vec![gates, c_prev, c, dh, dc_next], vec![dgates, dgates_all, dc_prev])
            }
            Op::LstmSelectLast { h_all, out, .. } => (vec![h_all], vec![out]),
            // As a matmul's `accumulate`: the written tensor's own earlier value is read in place.
            Op::LstmInjectGrad { d_out, dh, .. } => (vec![d_out], vec![dh]),
            Op::AddExpScaled { a, b, log_s, out, .. } => (vec![a, b, log_s], vec![out]),
            Op::SquashedGaussianForward { head, action, eps, logp, .. } => (vec![head], vec![action, eps, logp]),
            Op::SquashedGaussianBackward { head, eps, action, daction, dlogp, dhead, .. } => {
                (vec![head, eps, action, daction, dlogp], vec![dhead])
            }
            Op::GaussianLogProb { mu, log_std, action, logp, .. } => (vec![mu, log_std, action], vec![logp]),
            Op::GaussianLogProbBackward { mu, log_std, action, dlogp, dmu, dlog_std_rows, .. } => {
                (vec![mu, log_std, action, dlogp], vec![dmu, dlog_std_rows])
            }
            Op::ClippedSurrogate { logp, logp_old, advantage, dlogp, loss, clipped, .. } => {
                (vec![logp, logp_old, advantage], vec![dlogp, loss, clipped])
            }
            Op::EntropyTemperature { log_alpha, logp, dlog_alpha, loss, .. } => {
                (vec![log_alpha, logp], vec![dlog_alpha, loss])
            }
        }
    }
}

/// A fixed list of ops, replayed as a whole.
#[derive(Clone, Debug, Default)]
pub struct Program {
    pub name: &'static str,
    pub ops: Vec<Op>,
    /// A rough count of the floats the ops touch or multiply (see [`Op::work`]).
    work: usize,
    /// Which ops must wait for which, built on first use (see [`OpGraph`]).
    graph: std::sync::OnceLock<OpGraph>,
    /// Names this list of ops: a new one for every push, kept by clones (the
    /// GPU executor's compiled programs are keyed by it).
    id: u64,
}

/// A fresh program identity.
fn next_program_id() -> u64 {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
    NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
}

/// The order a program's ops must keep: op `j` waits for an earlier op `i`
/// when one writes memory the other reads or writes. Ops with no path
/// between them touch disjoint memory, so running them at the same time
/// gives bit for bit what running them in program order gives.
#[derive(Clone, Debug, Default)]
pub struct OpGraph {
    /// How many earlier ops each op waits for.
    pub waits_for: Vec<u32>,
    /// The later ops that wait for each op.
    pub dependents: Vec<Vec<u32>>,
}

impl OpGraph {
    fn of(ops: &[Op]) -> Self {
        let footprints: Vec<Footprint> = ops.iter().map(Footprint::of).collect();
        let mut graph = OpGraph { waits_for: vec![0; ops.len()], dependents: vec![Vec::new(); ops.len()] };
        for j in 0..ops.len() {
            for i in 0..j {
                if footprints[i].conflicts(&footprints[j]) {
                    graph.waits_for[j] += 1;
                    graph.dependents[i].push(j as u32);
                }
            }
        }
        graph
    }
}

/// Below this much [`Op::work`] a program runs on the caller's thread: handing
/// it to a rayon worker costs more than a policy's forward pass.
const SMALL_PROGRAM_WORK: usize = 100_000;

impl Program {
    pub fn new(name: &'static str) -> Self {
        Program { name, ops: Vec::new(), work: 0, graph: std::sync::OnceLock::new(), id: next_program_id() }
    }

    /// One program running `parts` in order: an executor that overlaps
    /// independent ops can then overlap ops across the parts' boundaries.
    pub fn concat(name: &'static str, parts: &[&Program]) -> Program {
        let mut out = Program::new(name);
        for op in parts.iter().flat_map(|p| &p.ops) {
            out.push(op.clone());
        }
        out
    }

    /// This list of ops' identity: equal only for the same program or its clones.
    pub fn id(&self) -> u64 {
        self.id
    }

    /// The ops' dependencies (computed once per program).
    pub fn op_graph(&self) -> &OpGraph {
        self.graph.get_or_init(|| OpGraph::of(&self.ops))
    }

    /// Whether the program is too small to be worth a thread hand-off.
    pub fn is_small(&self) -> bool {
        self.work < SMALL_PROGRAM_WORK
    }

    /// Appends an op. A written tensor may not overlap any other operand: the
    /// kernels (and the CPU twins' slices) assume no aliasing.
    pub fn push(&mut self, op: Op) {
        let (reads, writes) = op.access();
        for (i, w) in writes.iter().enumerate() {
            let clash = reads.iter().any(|r| r.overlaps(w)) || writes[i + 1..].iter().any(|o| o.overlaps(w));
            assert!(!clash, "{} in program {}: an output overlaps another operand ({op:?})", op.name(), self.name);
        }
        self.work += op.work();
        self.ops.push(op);
        self.graph = std::sync::OnceLock::new();
        self.id = next_program_id();
    }
}

/// Everything an op reads and writes, in the three arenas: what the CPU
/// scheduler orders ops by and the GPU executor binds (`tests/op_footprints.rs`
/// checks that every op touches no more).
#[derive(Clone, Debug)]
pub struct Footprint {
    pub reads: Vec<T>,
    pub writes: Vec<T>,
    pub u32_reads: Vec<U>,
    pub u32_writes: Vec<U>,
    pub counter_reads: Vec<u32>,
    pub counter_writes: Vec<u32>,
}

impl Footprint {
    pub fn of(op: &Op) -> Self {
        let (reads, writes) = op.access();
        let (u32_reads, u32_writes) = op.u32_access();
        let (counter_reads, counter_writes) = op.counter_access();
        Footprint { reads, writes, u32_reads, u32_writes, counter_reads, counter_writes }
    }

    /// Whether either writes something the other reads or writes.
    fn conflicts(&self, other: &Footprint) -> bool {
        self.writes_into(other) || other.writes_into(self)
    }

    /// Whether `self` writes something `other` reads or writes.
    fn writes_into(&self, other: &Footprint) -> bool {
        let f32_touched = || other.reads.iter().chain(&other.writes);
        let u32_touched = || other.u32_reads.iter().chain(&other.u32_writes);
        let counters_touched = || other.counter_reads.iter().chain(&other.counter_writes);
        self.writes.iter().any(|w| f32_touched().any(|t| w.overlaps(t)))
            || self.u32_writes.iter().any(|w| u32_touched().any(|t| w.overlaps(t)))
            || self.counter_writes.iter().any(|w| counters_touched().any(|t| t == w))
    }
}
