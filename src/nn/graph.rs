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
//! both executors draw the same numbers. Ops are declared once, in the op
//! table of [`super::ops`].

pub use super::ops::{Footprint, Op};
pub use super::tensor::{T, U};

/// Tensor offsets are multiples of this many floats (256 bytes).
pub const ALIGN: usize = 64;

/// The layout of every tensor of a model.
#[derive(Clone, Debug, Default)]
pub struct Graph {
    names: Vec<(String, T)>,
    /// Ranges of several tensors that ops address as one (a parameter set's
    /// parameters, gradients or moments, for one Adam op).
    bound_together: Vec<T>,
    u32_tensors: Vec<U>,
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
        let u = U { offset, len };
        self.u32_tensors.push(u);
        u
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

    /// `span` (of tensors allocated in one run), recorded as one range that
    /// ops may address as one tensor: it stays in one region (see [`regions`](Self::regions)).
    pub fn bind_together(&mut self, span: T) -> T {
        self.bound_together.push(span);
        span
    }

    /// The f32 arena cut into the finest ranges that every op operand lies
    /// inside one of: each tensor alone, except tensors bound together,
    /// which share the range of their span. In offset order, disjoint. A
    /// wgpu executor gives each region its own buffer, so that dispatches on
    /// different tensors need no barrier between them.
    pub fn regions(&self) -> Vec<T> {
        merged_ranges(self.names.iter().map(|(_, t)| *t).chain(self.bound_together.iter().copied()))
    }

    /// How the executors cut the arenas into buffers: the regions (one
    /// empty region where there are none) and the step counters.
    pub fn arena_layout(&self) -> super::operands::ArenaLayout {
        let ranges = |rs: Vec<(usize, usize)>| if rs.is_empty() { vec![(0, 1)] } else { rs };
        super::operands::ArenaLayout {
            regions: ranges(self.regions().iter().map(|t| (t.offset, t.len)).collect()),
            u32_regions: ranges(self.u32_regions().iter().map(|u| (u.offset, u.len)).collect()),
            counters: (self.counters() as usize).max(1),
        }
    }

    /// The u32 arena's regions: each u32 tensor alone.
    pub fn u32_regions(&self) -> Vec<U> {
        self.u32_tensors.clone()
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

/// The union of `ranges` as disjoint ranges in offset order: ranges that
/// overlap become one (ranges that only touch stay apart).
fn merged_ranges(ranges: impl IntoIterator<Item = T>) -> Vec<T> {
    let mut sorted: Vec<T> = ranges.into_iter().collect();
    sorted.sort_by_key(|t| (t.offset, std::cmp::Reverse(t.len)));
    let mut out: Vec<T> = Vec::new();
    for t in sorted {
        match out.last_mut() {
            Some(last) if t.offset < last.end() => last.len = last.len.max(t.end() - last.offset),
            _ => out.push(t),
        }
    }
    out
}

impl Op {
    /// A rough size of the op: multiply-adds for products, otherwise the
    /// floats it writes.
    fn work(&self) -> usize {
        match self {
            Op::Matmul { shape, .. } => shape.m * shape.n * shape.k,
            Op::ConvForward { bank, batch, .. }
            | Op::ConvBackwardFilter { bank, batch, .. }
            | Op::ConvBackwardInput { bank, batch, .. } => (bank.flops(*batch) / 2.0) as usize,
            _ => self.footprint().writes.iter().map(|t| t.len).sum(),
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
    /// Everything the ops touch, merged on first use.
    footprint: std::sync::OnceLock<Footprint>,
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
    /// The dependency depth: how many levels the steps fall into when each
    /// runs one level after the latest step it waits for. Steps of one level
    /// are independent, so a GPU needs a barrier only between levels
    /// (`depth - 1` of them within a program).
    pub depth: usize,
    /// Each step's level, from 1: one above the highest level it waits for.
    pub levels: Vec<usize>,
}

impl OpGraph {
    fn of(ops: &[Op]) -> Self {
        Self::of_footprints(&ops.iter().map(Op::footprint).collect::<Vec<_>>())
    }

    /// The order of any list of steps, each with everything it touches (a
    /// GPU dispatch that runs several ops has their footprints merged).
    pub fn of_footprints(footprints: &[Footprint]) -> Self {
        let n = footprints.len();
        let mut graph =
            OpGraph { waits_for: vec![0; n], dependents: vec![Vec::new(); n], depth: 0, levels: Vec::new() };
        for j in 0..n {
            for i in 0..j {
                if footprints[i].conflicts(&footprints[j]) {
                    graph.waits_for[j] += 1;
                    graph.dependents[i].push(j as u32);
                }
            }
        }
        // Dependencies only point forward, so one pass in order levels them.
        let mut level = vec![0usize; n];
        for i in 0..n {
            level[i] += 1;
            for &d in &graph.dependents[i] {
                level[d as usize] = level[d as usize].max(level[i]);
            }
        }
        graph.depth = level.iter().copied().max().unwrap_or(0);
        graph.levels = level;
        graph
    }
}

/// Below this much [`Op::work`] a program runs on the caller's thread: handing
/// it to a rayon worker costs more than a policy's forward pass.
const SMALL_PROGRAM_WORK: usize = 100_000;

impl Program {
    pub fn new(name: &'static str) -> Self {
        Program {
            name,
            ops: Vec::new(),
            work: 0,
            graph: std::sync::OnceLock::new(),
            footprint: std::sync::OnceLock::new(),
            id: next_program_id(),
        }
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

    /// Everything the program's ops read and write (computed once per program).
    pub fn footprint(&self) -> &Footprint {
        self.footprint.get_or_init(|| Footprint::of(&self.ops))
    }

    /// Whether the program is too small to be worth a thread hand-off.
    pub fn is_small(&self) -> bool {
        self.work < SMALL_PROGRAM_WORK
    }

    /// Appends an op. A written tensor may not overlap any other operand: the
    /// kernels (and the CPU twins' slices) assume no aliasing.
    pub fn push(&mut self, op: Op) {
        let Footprint { reads, writes, .. } = op.footprint();
        for (i, w) in writes.iter().enumerate() {
            let clash = reads.iter().any(|r| r.overlaps(w)) || writes[i + 1..].iter().any(|o| o.overlaps(w));
            assert!(!clash, "{} in program {}: an output overlaps another operand ({op:?})", op.name(), self.name);
        }
        self.work += op.work();
        self.ops.push(op);
        self.graph = std::sync::OnceLock::new();
        self.footprint = std::sync::OnceLock::new();
        self.id = next_program_id();
    }
}
