//! Runs of ops that a wgpu executor records as one dispatch. Programs stay as
//! they are: the CPU twins run every op, in order, with the same bits and
//! the same overlap of independent ops, and a fused dispatch computes what
//! its ops compute (tested against them on fresh inputs). On a GPU each
//! dispatch costs a launch and a barrier, so fewer and fuller ones are what
//! a step needs there.
//!
//! Fused today:
//! - a dense layer's backward pass, the run the tape emits for it (any two
//!   or more, in this order, of `ActivationBackward`, the weight gradient
//!   `Matmul` (A transposed), the bias gradient `SumRows` and the input
//!   gradient `Matmul` (B transposed)), as `linear/linear_backward`;
//! - a chain of up to four `Matmul`s over at most 64 rows (a batch), each
//!   reading the one before's output, or its input (a sibling head), with
//!   B as stored or transposed (an input-gradient chain, `dx = dy W^T`),
//!   and the `CopyCols` of the last one's output that may follow (a
//!   policy's forward pass), as `linear/mlp_forward`;
//! - two dense layers with identity activation over the same rows and
//!   columns and the `PairwiseForward` of their outputs (VDFP's
//!   conditioning), as `linear/pairwise_layers`;
//! - two to four independent `CopyCols` in a row, as
//!   `elementwise/copy_cols_many`;
//! - two to four `Adam` steps in a row on disjoint parameter sets, as
//!   `optim/adam_many`;
//! - a `KlNormal` and a `ReparamForward` of the same mu and log-sigma (a
//!   CVAE's encoder output), as `loss/kl_reparam`;
//! - the `CounterIncrement`s of a program whose counter no earlier op of
//!   the program reads or writes, hoisted to its start as one
//!   `optim/counter_increment_many` (an increment moves only past ops that
//!   do not see its counter, so every op reads the value it would have).

use super::graph::{Op, T};
use super::operands::GpuOpContext;
use crate::error::Result;
use crate::gpu::Dispatch;
use crate::kernels::dense::{self, Activation, LinearBackward, MlpCopy, MlpForward, MlpLayer, PairwiseLayers};
use crate::kernels::elementwise::CopyCols;

/// A dense layer's backward pass found in a program (see the module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct LinearBackwardRun {
    pub rows: usize,
    pub inputs: usize,
    pub outputs: usize,
    /// The gradient the layer receives (the activation's `dy`, or the
    /// gradient the matmuls read when there is no activation op).
    pub dy: T,
    /// (y, dz, act) of the `ActivationBackward`.
    pub activation: Option<(T, T, Activation)>,
    /// (x, dw, accumulate) of the weight-gradient matmul.
    pub weight_grad: Option<(T, T, bool)>,
    /// (db, scale, accumulate) of the `SumRows`.
    pub bias_grad: Option<(T, f32, bool)>,
    /// (w, dx, accumulate) of the input-gradient matmul.
    pub input_grad: Option<(T, T, bool)>,
    /// How many ops of the program it covers.
    pub ops: usize,
}

/// The layer backward run that starts at `ops[0]`, if one does.
pub fn linear_backward_run(ops: &[Op]) -> Option<LinearBackwardRun> {
    let mut i = 0;
    let mut activation = None;
    // The gradient the layer's products read (dz), once known.
    let mut grad: Option<T> = None;
    let mut dy = None;
    if let Some(Op::ActivationBackward { y, dy: incoming, dz, act }) = ops.first() {
        activation = Some((*y, *dz, *act));
        grad = Some(*dz);
        dy = Some(*incoming);
        i += 1;
    }
    let reads_grad = |t: &T, grad: &mut Option<T>| match grad {
        Some(g) => g == t,
        None => {
            *grad = Some(*t);
            true
        }
    };
    let mut weight_grad = None;
    let (mut rows, mut inputs, mut outputs) = (None, None, None);
    if let Some(Op::Matmul { a, b, bias: None, c, shape, act: Activation::Identity, accumulate }) = ops.get(i)
        && shape.trans_a
        && !shape.trans_b
        && reads_grad(b, &mut grad)
    {
        weight_grad = Some((*a, *c, *accumulate));
        (rows, inputs, outputs) = (Some(shape.k), Some(shape.m), Some(shape.n));
        i += 1;
    }
    let mut bias_grad = None;
    if let Some(Op::SumRows { x, out, rows: r, cols, scale, accumulate }) = ops.get(i)
        && rows.is_none_or(|n| n == *r)
        && outputs.is_none_or(|n| n == *cols)
        && reads_grad(x, &mut grad)
    {
        bias_grad = Some((*out, *scale, *accumulate));
        (rows, outputs) = (Some(*r), Some(*cols));
        i += 1;
    }
    let mut input_grad = None;
    if let Some(Op::Matmul { a, b, bias: None, c, shape, act: Activation::Identity, accumulate }) = ops.get(i)
        && !shape.trans_a
        && shape.trans_b
        && rows.is_none_or(|n| n == shape.m)
        && inputs.is_none_or(|n| n == shape.n)
        && outputs.is_none_or(|n| n == shape.k)
        && reads_grad(a, &mut grad)
    {
        input_grad = Some((*b, *c, *accumulate));
        (rows, inputs, outputs) = (Some(shape.m), Some(shape.n), Some(shape.k));
        i += 1;
    }
    let (rows, outputs) = (rows?, outputs?);
    // Without a product the inputs width is never used; any value keeps the shapes consistent.
    let inputs = inputs.unwrap_or(1);
    let grad = grad?;
    if i < 2 || grad.len != rows * outputs {
        return None;
    }
    let run = LinearBackwardRun {
        rows,
        inputs,
        outputs,
        dy: dy.unwrap_or(grad),
        activation,
        weight_grad,
        bias_grad,
        input_grad,
        ops: i,
    };
    run.is_safe().then_some(run)
}

impl LinearBackwardRun {
    /// Whether one dispatch may compute the ops at once: the dispatch reads
    /// dy, y, x and w (dz it derives from dy and y wherever it needs it) while
    /// it writes dz, dw, db and dx, so no written tensor may overlap a read
    /// one or another written one.
    fn is_safe(&self) -> bool {
        let reads: Vec<T> =
            [Some(self.dy), self.activation.map(|a| a.0), self.weight_grad.map(|w| w.0), self.input_grad.map(|d| d.0)]
                .into_iter()
                .flatten()
                .collect();
        let writes: Vec<T> = [
            self.activation.map(|a| a.1),
            self.weight_grad.map(|w| w.1),
            self.bias_grad.map(|b| b.0),
            self.input_grad.map(|d| d.1),
        ]
        .into_iter()
        .flatten()
        .collect();
        writes_disjoint(&reads, &writes)
    }

    /// The run's one dispatch.
    pub fn dispatch(&self, ctx: &GpuOpContext) -> Result<Dispatch> {
        let view = |t: T| ctx.view(t);
        let dy = view(self.dy)?;
        let activation = self.activation.map(|(y, dz, act)| Result::Ok((view(y)?, view(dz)?, act))).transpose()?;
        let weight_grad = self.weight_grad.map(|(x, dw, acc)| Result::Ok((view(x)?, view(dw)?, acc))).transpose()?;
        let bias_grad = self.bias_grad.map(|(db, scale, acc)| Result::Ok((view(db)?, scale, acc))).transpose()?;
        let input_grad = self.input_grad.map(|(w, dx, acc)| Result::Ok((view(w)?, view(dx)?, acc))).transpose()?;
        dense::linear_backward(
            ctx.gpu,
            &LinearBackward {
                rows: self.rows,
                inputs: self.inputs,
                outputs: self.outputs,
                dy: &dy,
                activation: activation.as_ref().map(|(y, dz, act)| (y, dz, *act)),
                weight_grad: weight_grad.as_ref().map(|(x, dw, acc)| (x, dw, *acc)),
                bias_grad: bias_grad.as_ref().map(|(db, scale, acc)| (db, *scale, *acc)),
                input_grad: input_grad.as_ref().map(|(w, dx, acc)| (w, dx, *acc)),
            },
        )
    }
}

/// A chain of dense forward layers over a few rows (see the module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct MlpForwardRun {
    pub rows: usize,
    pub x: T,
    pub layers: Vec<MlpRunLayer>,
    /// The `CopyCols` of the last layer's output that follows, and where to.
    pub copy: Option<(T, CopyCols)>,
    pub ops: usize,
}

/// One `Matmul` of an [`MlpForwardRun`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MlpRunLayer {
    pub input: T,
    pub w: T,
    pub bias: Option<T>,
    pub c: T,
    pub k: usize,
    pub n: usize,
    pub act: Activation,
    /// `w` read transposed (`[n, k]`): an input-gradient chain.
    pub transposed: bool,
    /// Reads the previous layer's input rather than its output.
    pub sibling: bool,
}

/// The forward chain that starts at `ops[0]`, if one does: each `Matmul`
/// reads the one before's output, or the one before's input (a sibling head).
pub fn mlp_forward_run(ops: &[Op]) -> Option<MlpForwardRun> {
    let mut layers: Vec<MlpRunLayer> = Vec::new();
    let mut rows = None;
    for op in ops.iter().take(dense::MLP_FORWARD_MAX_LAYERS) {
        let Op::Matmul { a, b, bias, c, shape, act, accumulate: false } = op else { break };
        let sibling = match layers.last() {
            None => false,
            Some(prev) if *a == prev.c && shape.k == prev.n => false,
            Some(prev) if *a == prev.input && shape.k == prev.k => true,
            Some(_) => break,
        };
        if shape.trans_a || rows.is_some_and(|r| r != shape.m) {
            break;
        }
        if shape.m > dense::MLP_FORWARD_MAX_ROWS
            || shape.k > dense::MLP_FORWARD_MAX_WIDTH
            || shape.n > dense::MLP_FORWARD_MAX_WIDTH
        {
            break;
        }
        rows = Some(shape.m);
        layers.push(MlpRunLayer {
            input: *a,
            w: *b,
            bias: *bias,
            c: *c,
            k: shape.k,
            n: shape.n,
            act: *act,
            transposed: shape.trans_b,
            sibling,
        });
    }
    let (rows, x) = (rows?, layers.first()?.input);
    let mut used = layers.len();
    let (last_c, last_n) = layers.last().map(|l| (l.c, l.n)).expect("not empty");
    let mut copy = None;
    if let Some(Op::CopyCols { src, dst, shape }) = ops.get(used)
        && *src == last_c
        && shape.rows == rows
        && shape.src.stride == last_n
    {
        copy = Some((*dst, *shape));
        used += 1;
    }
    let run = MlpForwardRun { rows, x, layers, copy, ops: used };
    (used >= 2 && run.is_safe()).then_some(run)
}

impl MlpForwardRun {
    fn reads(&self) -> Vec<T> {
        let params = self.layers.iter().flat_map(|l| std::iter::once(l.w).chain(l.bias));
        std::iter::once(self.x).chain(params).collect()
    }

    fn writes(&self) -> Vec<T> {
        self.layers.iter().map(|l| l.c).chain(self.copy.map(|c| c.0)).collect()
    }

    /// Whether no written tensor overlaps a read one (x, weights, biases) or
    /// another written one: the dispatch reads each layer's input from its
    /// own workgroup memory, so the chain's order needs no more.
    fn is_safe(&self) -> bool {
        writes_disjoint(&self.reads(), &self.writes())
    }

    /// The run's one dispatch.
    pub fn dispatch(&self, ctx: &GpuOpContext) -> Result<Dispatch> {
        let x = ctx.view(self.x)?;
        let views = self
            .layers
            .iter()
            .map(|l| Ok((ctx.view(l.w)?, l.bias.map(|b| ctx.view(b)).transpose()?, ctx.view(l.c)?)))
            .collect::<Result<Vec<_>>>()?;
        let copy_dst = self.copy.map(|(dst, _)| ctx.view(dst)).transpose()?;
        let mlp = MlpForward {
            rows: self.rows,
            x: &x,
            layers: self
                .layers
                .iter()
                .zip(&views)
                .map(|(l, (w, bias, c))| MlpLayer {
                    w,
                    bias: bias.as_ref(),
                    c,
                    k: l.k,
                    n: l.n,
                    act: l.act,
                    transposed: l.transposed,
                    sibling: l.sibling,
                })
                .collect(),
            copy: self.copy.zip(copy_dst.as_ref()).map(|((_, shape), dst)| MlpCopy {
                cols: shape.cols,
                src_col: shape.src.offset,
                dst,
                dst_col: shape.dst.offset,
                dst_stride: shape.dst.stride,
                accumulate: shape.accumulate,
            }),
        };
        dense::mlp_forward(ctx.gpu, &mlp)
    }
}

/// The positions of the `CounterIncrement`s of `ops` that can move to the
/// program's start (no earlier op reads or writes their counter, nor does an
/// earlier increment of the same counter stay), at most
/// [`COUNTER_INCREMENT_MAX`](crate::kernels::optim::COUNTER_INCREMENT_MAX).
pub fn hoistable_increments(ops: &[Op]) -> Vec<usize> {
    let mut touched = std::collections::HashSet::new();
    let mut hoisted = Vec::new();
    for (i, op) in ops.iter().enumerate() {
        if let Op::CounterIncrement { slot } = op
            && !touched.contains(slot)
            && hoisted.len() < crate::kernels::optim::COUNTER_INCREMENT_MAX
        {
            hoisted.push(i);
            // A second increment of the slot would now follow the first's
            // readers: it must stay where it is.
            touched.insert(*slot);
            continue;
        }
        let fp = op.footprint();
        touched.extend(fp.counter_reads.iter().chain(&fp.counter_writes).copied());
    }
    if hoisted.len() < 2 { Vec::new() } else { hoisted }
}

/// Two dense layers and their pairwise product (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PairwiseLayersRun {
    pub rows: usize,
    pub n: usize,
    /// (x, w, bias, c, k) of the layer whose output goes through the sigmoid.
    pub a: (T, T, Option<T>, T, usize),
    /// The same of the layer whose output goes through the ReLU.
    pub b: (T, T, Option<T>, T, usize),
    pub out: T,
}

impl PairwiseLayersRun {
    pub const OPS: usize = 3;

    fn reads(&self) -> Vec<T> {
        let (a, b) = (self.a, self.b);
        [Some(a.0), Some(a.1), a.2, Some(b.0), Some(b.1), b.2].into_iter().flatten().collect()
    }

    fn writes(&self) -> [T; 3] {
        [self.a.3, self.b.3, self.out]
    }

    pub fn dispatch(&self, ctx: &GpuOpContext) -> Result<Dispatch> {
        let (a, b) = (self.a, self.b);
        let [xa, wa, ca, xb, wb, cb, out] = [a.0, a.1, a.3, b.0, b.1, b.3, self.out].map(|t| ctx.view(t));
        let (bias_a, bias_b) = (a.2.map(|t| ctx.view(t)).transpose()?, b.2.map(|t| ctx.view(t)).transpose()?);
        let (xa, wa, ca, xb, wb, cb, out) = (xa?, wa?, ca?, xb?, wb?, cb?, out?);
        let p = PairwiseLayers {
            rows: self.rows,
            n: self.n,
            a: (&xa, &wa, bias_a.as_ref(), &ca, a.4),
            b: (&xb, &wb, bias_b.as_ref(), &cb, b.4),
            out: &out,
        };
        dense::pairwise_layers(ctx.gpu, &p)
    }
}

/// The two layers and pairwise product that start at `ops[0]`, if they do.
pub fn pairwise_layers_run(ops: &[Op]) -> Option<PairwiseLayersRun> {
    let layer = |op: &Op| match op {
        Op::Matmul { a, b, bias, c, shape, act: Activation::Identity, accumulate: false }
            if !shape.trans_a && !shape.trans_b =>
        {
            Some((*a, *b, *bias, *c, shape.k, shape.m, shape.n))
        }
        _ => None,
    };
    let first = layer(ops.first()?)?;
    let second = layer(ops.get(1)?)?;
    let Some(Op::PairwiseForward { a, b, out }) = ops.get(2) else { return None };
    if (first.5, first.6) != (second.5, second.6) {
        return None;
    }
    let (sig, relu) = if (*a, *b) == (first.3, second.3) {
        (first, second)
    } else if (*a, *b) == (second.3, first.3) {
        (second, first)
    } else {
        return None;
    };
    let run = PairwiseLayersRun {
        rows: first.5,
        n: first.6,
        a: (sig.0, sig.1, sig.2, sig.3, sig.4),
        b: (relu.0, relu.1, relu.2, relu.3, relu.4),
        out: *out,
    };
    // The second layer may not read what the first writes, and nothing written may overlap what is read.
    writes_disjoint(&run.reads(), &run.writes()).then_some(run)
}

/// Independent column copies in a row (see the module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct CopyColsRun {
    /// (src, dst, shape) of each copy.
    pub copies: Vec<(T, T, CopyCols)>,
}

impl CopyColsRun {
    pub fn dispatch(&self, ctx: &GpuOpContext) -> Result<Dispatch> {
        let views = self
            .copies
            .iter()
            .map(|&(s, d, shape)| Ok((ctx.view(s)?, ctx.view(d)?, shape)))
            .collect::<Result<Vec<_>>>()?;
        let copies: Vec<_> = views.iter().map(|(s, d, shape)| (s, d, *shape)).collect();
        crate::kernels::elementwise::copy_cols_many(ctx.gpu, &copies)
    }
}

/// The independent copies that start at `ops[0]`, if at least two do: no
/// copy's destination overlaps another's source or destination, so they may
/// run at once.
pub fn copy_cols_run(ops: &[Op]) -> Option<CopyColsRun> {
    let mut copies: Vec<(T, T, CopyCols)> = Vec::new();
    for op in ops.iter().take(crate::kernels::elementwise::COPY_COLS_MAX) {
        let Op::CopyCols { src, dst, shape } = op else { break };
        let reads: Vec<T> = copies.iter().map(|c| c.0).chain([*src]).collect();
        let writes: Vec<T> = copies.iter().map(|c| c.1).chain([*dst]).collect();
        if !writes_disjoint(&reads, &writes) {
            break;
        }
        copies.push((*src, *dst, *shape));
    }
    (copies.len() >= 2).then_some(CopyColsRun { copies })
}

/// Adam steps in a row on disjoint parameter sets (see the module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct AdamRun {
    /// (counter slot, grad, param, m, v, settings) of each step.
    pub steps: Vec<(u32, T, T, T, T, crate::kernels::optim::AdamConfig)>,
}

impl AdamRun {
    pub fn dispatch(&self, ctx: &GpuOpContext) -> Result<Dispatch> {
        use crate::kernels::optim::{AdamSet, adam_many};
        let views = self
            .steps
            .iter()
            .map(|&(slot, grad, param, m, v, cfg)| {
                Ok(([ctx.view(param)?, ctx.view(grad)?, ctx.view(m)?, ctx.view(v)?], slot, cfg))
            })
            .collect::<Result<Vec<_>>>()?;
        let sets: Vec<AdamSet> = views
            .iter()
            .map(|([param, grad, m, v], counter_slot, cfg)| AdamSet {
                param,
                grad,
                m,
                v,
                counter_slot: *counter_slot,
                cfg: *cfg,
            })
            .collect();
        adam_many(ctx.gpu, ctx.counters, &sets)
    }
}

/// The Adam steps that start at `ops[0]`, if at least two do: no step
/// writes what another reads or writes.
pub fn adam_run(ops: &[Op]) -> Option<AdamRun> {
    let mut steps: Vec<(u32, T, T, T, T, crate::kernels::optim::AdamConfig)> = Vec::new();
    for op in ops.iter().take(crate::kernels::optim::ADAM_MAX_SETS) {
        let Op::Adam { counter_slot, grad, param, m, v, cfg } = op else { break };
        let reads: Vec<T> = steps.iter().map(|s| s.1).chain([*grad]).collect();
        let writes: Vec<T> = steps.iter().flat_map(|s| [s.2, s.3, s.4]).chain([*param, *m, *v]).collect();
        if !writes_disjoint(&reads, &writes) || param.len != grad.len {
            break;
        }
        steps.push((*counter_slot, *grad, *param, *m, *v, *cfg));
    }
    (steps.len() >= 2).then_some(AdamRun { steps })
}

/// A `KlNormal` and a `ReparamForward` in a row, in either order, over
/// the same mu and log-sigma (a CVAE's encoder output), as one
/// `loss/kl_reparam` dispatch.
#[derive(Clone, Debug, PartialEq)]
pub struct KlReparamRun {
    pub mu: T,
    pub log_sigma: T,
    pub rows: usize,
    /// (dmu, dlog_sigma, loss, weight) of the KL.
    pub kl: (T, T, T, f32),
    /// (z, eps, noise clip, key) of the sample.
    pub sample: (T, T, f32, crate::kernels::rng::RngKey),
    pub clip: crate::kernels::loss::LogSigmaClip,
}

impl KlReparamRun {
    /// The ops `KlReparamRun` covers.
    pub const OPS: usize = 2;

    pub fn dispatch(&self, ctx: &GpuOpContext) -> Result<Dispatch> {
        use crate::kernels::loss::{KlReparam, kl_reparam};
        let (dmu, dlog_sigma, loss, weight) = self.kl;
        let (z, eps, noise_clip, key) = self.sample;
        let [mu, log_sigma, dmu, dlog_sigma, loss, z, eps] =
            [self.mu, self.log_sigma, dmu, dlog_sigma, loss, z, eps].map(|t| ctx.view(t));
        let fused = KlReparam {
            rows: self.rows,
            cols: self.mu.len / self.rows,
            mu: &mu?,
            log_sigma: &log_sigma?,
            dmu: &dmu?,
            dlog_sigma: &dlog_sigma?,
            loss: &loss?,
            z: &z?,
            eps: &eps?,
            clip: self.clip,
            weight,
            noise_clip,
            key,
        };
        kl_reparam(ctx.gpu, ctx.counters, &fused)
    }
}

/// The KL and the sample that start at `ops[0]`, if they do: same mu,
/// log-sigma and clip, and no written tensor overlapping another or an input.
pub fn kl_reparam_run(ops: &[Op]) -> Option<KlReparamRun> {
    let (kl, sample) = match ops {
        [kl @ Op::KlNormal { .. }, sample @ Op::ReparamForward { .. }, ..]
        | [sample @ Op::ReparamForward { .. }, kl @ Op::KlNormal { .. }, ..] => (kl, sample),
        _ => return None,
    };
    let (
        Op::KlNormal { mu, log_sigma, dmu, dlog_sigma, loss, rows, clip, weight },
        Op::ReparamForward { mu: sample_mu, log_sigma: sample_log_sigma, z, eps, noise_clip, clip: sample_clip, key },
    ) = (kl, sample)
    else {
        unreachable!("matched above")
    };
    let same_inputs = mu == sample_mu && log_sigma == sample_log_sigma && clip == sample_clip;
    let shaped = *rows > 0
        && mu.len.is_multiple_of(*rows)
        && [*log_sigma, *dmu, *dlog_sigma, *z, *eps].iter().all(|t| t.len == mu.len);
    let safe = writes_disjoint(&[*mu, *log_sigma], &[*dmu, *dlog_sigma, *loss, *z, *eps]);
    (same_inputs && shaped && safe && loss.len == 1).then_some(KlReparamRun {
        mu: *mu,
        log_sigma: *log_sigma,
        rows: *rows,
        kl: (*dmu, *dlog_sigma, *loss, *weight),
        sample: (*z, *eps, *noise_clip, *key),
        clip: *clip,
    })
}

/// The one dispatch a wgpu executor records for the run of ops that starts
/// at `ops[0]`, and how many ops it covers; `None` where no fusion applies.
pub fn fused_dispatch(ops: &[Op], ctx: &GpuOpContext) -> Result<Option<(Dispatch, usize)>> {
    let fused = if let Some(run) = linear_backward_run(ops) {
        run.dispatch(ctx).map(|d| (d, run.ops))
    } else if let Some(run) = pairwise_layers_run(ops) {
        run.dispatch(ctx).map(|d| (d, PairwiseLayersRun::OPS))
    } else if let Some(run) = copy_cols_run(ops) {
        run.dispatch(ctx).map(|d| (d, run.copies.len()))
    } else if let Some(run) = adam_run(ops) {
        run.dispatch(ctx).map(|d| (d, run.steps.len()))
    } else if let Some(run) = mlp_forward_run(ops) {
        run.dispatch(ctx).map(|d| (d, run.ops))
    } else if let Some(run) = kl_reparam_run(ops) {
        run.dispatch(ctx).map(|d| (d, KlReparamRun::OPS))
    } else {
        return Ok(None);
    };
    match fused {
        Ok(fused) => Ok(Some(fused)),
        // A fused kernel over this adapter's limits (bindings per stage, say): the ops run one by one.
        Err(crate::error::Error::Limit { .. }) => Ok(None),
        Err(e) => Err(e),
    }
}

/// Whether one dispatch may read `reads` while it writes `writes`: no
/// written tensor overlaps a read one or another written one.
fn writes_disjoint(reads: &[T], writes: &[T]) -> bool {
    writes
        .iter()
        .enumerate()
        .all(|(i, w)| !reads.iter().any(|r| r.overlaps(w)) && !writes[i + 1..].iter().any(|o| o.overlaps(w)))
}
