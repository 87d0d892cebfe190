//! The op table: every kernel invocation a [`Program`](super::graph::Program)
//! can hold, declared once. Each entry names the op's kernel, gives each
//! field a role, and says how the op runs on the CPU twins and which
//! dispatch it records on wgpu. From the roles the table generates:
//! - the [`Op`] enum itself;
//! - [`Op::footprint`]: what the op reads and writes, which the CPU scheduler
//!   orders ops by and the GPU executor binds;
//! - the CPU call's arguments: a twin receives `&mut` slices only for the
//!   fields declared `write` (so it cannot write anything its footprint does
//!   not list) and shared slices for `read`;
//! - the GPU call's arguments: views of the arena at the declared tensors.
//!
//! Roles:
//! - `read x` / `write x`: an f32 tensor [`T`] (a written tensor may also be
//!   read, as an accumulation's or Adam's parameter is);
//! - `read_opt x`: an optional f32 tensor read;
//! - `read_u32 x` / `write_u32 x`: a u32 tensor [`U`];
//! - `counter x`: a step-counter slot read (the CPU call gets its value, the
//!   GPU call the slot);
//! - `key x`: a random stream's [`RngKey`], which reads its counter slot (the
//!   CPU call gets a [`KeyAt`] with the counter's value);
//! - `counter_write x`: a counter slot written (CPU: `&mut u32`);
//! - `param x: Type`: a plain setting, passed as is.

use std::sync::Arc;

use super::operands::{CpuArena, GpuOpContext, KeyAt};
use super::tensor::{T, U};
use crate::error::Result;
use crate::gpu::Dispatch;
use crate::kernels::conv::ConvBank;
use crate::kernels::dense::{Activation, MatmulShape};
use crate::kernels::elementwise::CopyCols;
use crate::kernels::loss::LogSigmaClip;
use crate::kernels::lstm::{LstmLengths, LstmStep};
use crate::kernels::optim::AdamConfig;
use crate::kernels::replay::GatherShape;
use crate::kernels::rng::{Distribution, RngKey};
use crate::kernels::{conv, dense, elementwise, loss, lstm, optim, policy, reduce, replay, rng};

/// The type of a field with this role.
#[rustfmt::skip]
macro_rules! op_field_type {
    (read) => { T };
    (write) => { T };
    (read_opt) => { Option<T> };
    (read_u32) => { U };
    (write_u32) => { U };
    (counter) => { u32 };
    (counter_write) => { u32 };
    (key) => { RngKey };
    (param: $ty:ty) => { $ty };
}

/// Adds a field with this role to a footprint.
#[rustfmt::skip]
macro_rules! op_footprint {
    ($fp:ident, read $f:ident) => { $fp.reads.push($f) };
    ($fp:ident, write $f:ident) => { $fp.writes.push($f) };
    ($fp:ident, read_opt $f:ident) => { $fp.reads.extend($f) };
    ($fp:ident, read_u32 $f:ident) => { $fp.u32_reads.push($f) };
    ($fp:ident, write_u32 $f:ident) => { $fp.u32_writes.push($f) };
    ($fp:ident, counter $f:ident) => { $fp.counter_reads.push($f) };
    ($fp:ident, counter_write $f:ident) => { $fp.counter_writes.push($f) };
    ($fp:ident, key $f:ident) => { $fp.counter_reads.push($f.counter_slot) };
    ($fp:ident, param $f:ident) => { let _ = $f; };
}

/// What the CPU call sees of a field with this role.
// SAFETY (of each use): `Op::run_cpu`'s contract; the footprint lists exactly
// these ranges, and `Program::push` has checked that a written range overlaps
// no other operand of the op, so no `&mut` aliases a `&` or another `&mut`.
#[rustfmt::skip]
macro_rules! op_cpu_arg {
    ($arena:ident, read $f:ident) => { unsafe { $arena.read($f) } };
    ($arena:ident, write $f:ident) => { unsafe { $arena.write($f) } };
    ($arena:ident, read_opt $f:ident) => { $f.map(|t| unsafe { $arena.read(t) }) };
    ($arena:ident, read_u32 $f:ident) => { unsafe { $arena.read_u32($f) } };
    ($arena:ident, write_u32 $f:ident) => { unsafe { $arena.write_u32($f) } };
    ($arena:ident, counter $f:ident) => { unsafe { $arena.counter($f) } };
    ($arena:ident, counter_write $f:ident) => { unsafe { $arena.counter_mut($f) } };
    ($arena:ident, key $f:ident) => { KeyAt { key: $f, counter: unsafe { $arena.counter($f.counter_slot) } } };
    ($arena:ident, param $f:ident) => { $f };
}

/// What the GPU call sees of a field with this role.
#[rustfmt::skip]
macro_rules! op_gpu_arg {
    ($ctx:ident, read $f:ident) => { $ctx.view($f)? };
    ($ctx:ident, write $f:ident) => { $ctx.view($f)? };
    ($ctx:ident, read_opt $f:ident) => { $f.map(|t| $ctx.view(t)).transpose()? };
    ($ctx:ident, read_u32 $f:ident) => { $ctx.view_u32($f)? };
    ($ctx:ident, write_u32 $f:ident) => { $ctx.view_u32($f)? };
    ($ctx:ident, counter $f:ident) => { $f };
    ($ctx:ident, counter_write $f:ident) => { $f };
    ($ctx:ident, key $f:ident) => { $f };
    ($ctx:ident, param $f:ident) => { $f };
}

/// A field with this role as [`Op::structure`] keeps it: a random stream's
/// key without the run's seed, everything else as it is.
#[rustfmt::skip]
macro_rules! op_structure {
    (key $f:ident) => { RngKey { seed: 0, ..$f } };
    ($role:ident $f:ident) => { $f };
}

/// Generates [`Op`] and its footprint, CPU and GPU methods from the table below.
macro_rules! op_table {
    ($(
        $(#[$meta:meta])*
        $name:ident = $kernel:literal {
            $( $role:ident $field:ident $(: $ty:ty)? ),* $(,)?
        }
        cpu => $cpu:block
        gpu($gx:ident) => $gpu:block
    )*) => {
        /// One kernel invocation: a WGSL kernel (or the fused pair of a
        /// layer) and its CPU twin, with the same arguments.
        #[derive(Clone, Debug)]
        pub enum Op {
            $( $(#[$meta])* $name { $( $field: op_field_type!($role $(: $ty)?), )* }, )*
        }

        impl Op {
            /// The kernel this op runs (for errors and profiles).
            pub fn name(&self) -> &'static str {
                match self { $( Op::$name { .. } => $kernel, )* }
            }

            /// The op with every random stream's seed set to 0: two seeds'
            /// programs with the same structure differ only in their streams'
            /// seeds (what `nn::seed_batch` runs as one).
            pub fn structure(&self) -> Op {
                match self.clone() {
                    $( Op::$name { $( $field, )* } => Op::$name { $( $field: op_structure!($role $field), )* }, )*
                }
            }

            /// Everything the op reads and writes, in the three arenas.
            pub fn footprint(&self) -> Footprint {
                let mut fp = Footprint::default();
                match self.clone() {
                    $( Op::$name { $( $field, )* } => { $( op_footprint!(fp, $role $field); )* } )*
                }
                fp
            }

            /// Runs the op with its CPU twin.
            ///
            /// # Safety
            /// `arena` must point at live arenas, and no other thread may
            /// touch what this op writes, nor write what it reads, while it
            /// runs (one op at a time, or ops the program's
            /// [`OpGraph`](super::graph::OpGraph) leaves free to overlap).
            pub(super) unsafe fn run_cpu(&self, arena: &CpuArena) -> Result<()> {
                match self.clone() {
                    $( Op::$name { $( $field, )* } => {
                        $( let $field = op_cpu_arg!(arena, $role $field); )*
                        $cpu
                    } )*
                }
                Ok(())
            }

            /// The op's dispatch on a wgpu adapter, over views of the arena.
            pub(super) fn gpu_dispatch(&self, ctx: &mut GpuOpContext) -> Result<Dispatch> {
                match self.clone() {
                    $( Op::$name { $( $field, )* } => {
                        $( let $field = op_gpu_arg!(ctx, $role $field); )*
                        let $gx = &mut *ctx;
                        Ok($gpu)
                    } )*
                }
            }
        }
    };
}

op_table! {
    Matmul = "linear/matmul" {
        read a, read b, read_opt bias, write c,
        param shape: MatmulShape, param act: Activation, param accumulate: bool,
    }
    cpu => { dense::cpu::matmul(a, b, bias, c, shape, act, accumulate)? }
    gpu(k) => { dense::matmul(k.gpu, &a, &b, bias.as_ref(), &c, shape, act, accumulate)? }

    ActivationBackward = "linear/activation_backward" {
        read y, read dy, write dz, param act: Activation,
    }
    cpu => { dense::cpu::activation_backward(y, dy, dz, act) }
    gpu(k) => { dense::activation_backward(k.gpu, &y, &dy, &dz, act)? }

    SumRows = "reduce/sum_rows" {
        read x, write out, param rows: usize, param cols: usize, param scale: f32, param accumulate: bool,
    }
    cpu => { reduce::cpu::sum_rows(x, out, rows, cols, scale, accumulate) }
    gpu(k) => { reduce::sum_rows(k.gpu, &x, &out, rows, cols, scale, accumulate)? }

    SumAll = "reduce/sum_all" { read x, write out, param scale: f32 }
    cpu => { out[0] = reduce::cpu::sum_all(x, scale) }
    gpu(k) => { reduce::sum_all(k.gpu, &x, &out, scale, false)? }

    Fill = "reduce/fill" { write out, param value: f32 }
    cpu => { reduce::cpu::fill(out, value) }
    gpu(k) => { reduce::fill(k.gpu, &out, value)? }

    ConvForward = "conv/conv_bank_forward" {
        read x, read w, read bias, write y, write_u32 argmax, param bank: Arc<ConvBank>, param batch: usize,
    }
    cpu => { conv::cpu::conv_bank_forward(&bank, x, w, bias, y, argmax, batch)? }
    gpu(k) => { k.banks.get(k.gpu, &bank)?.forward(k.gpu, &x, &w, &bias, &y, &argmax, batch)? }

    ConvBackwardFilter = "conv/conv_bank_backward_filter" {
        read x, read y, read dy, read_u32 argmax, write dw, write dbias,
        param bank: Arc<ConvBank>, param batch: usize,
    }
    cpu => { conv::cpu::conv_bank_backward_filter(&bank, x, y, dy, argmax, dw, dbias, batch)? }
    gpu(k) => { k.banks.get(k.gpu, &bank)?.backward_filter(k.gpu, &x, &y, &dy, &argmax, &dw, &dbias, batch)? }

    ConvBackwardInput = "conv/conv_bank_backward_input" {
        read w, read y, read dy, read_u32 argmax, write dx, param bank: Arc<ConvBank>, param batch: usize,
    }
    cpu => { conv::cpu::conv_bank_backward_input(&bank, w, y, dy, argmax, dx, batch)? }
    gpu(k) => { k.banks.get(k.gpu, &bank)?.backward_input(k.gpu, &w, &y, &dy, &argmax, &dx, batch)? }

    HighwayForward = "elementwise/highway_forward" { read h, read x, write y }
    cpu => { elementwise::cpu::highway_forward(h, x, y) }
    gpu(k) => { elementwise::highway_forward(k.gpu, &h, &x, &y)? }

    HighwayBackward = "elementwise/highway_backward" { read h, read x, read dy, write dh, write dx }
    cpu => { elementwise::cpu::highway_backward(h, x, dy, dh, dx) }
    gpu(k) => { elementwise::highway_backward(k.gpu, &h, &x, &dy, &dh, &dx)? }

    PairwiseForward = "elementwise/pairwise_forward" { read a, read b, write out }
    cpu => { elementwise::cpu::pairwise_forward(a, b, out) }
    gpu(k) => { elementwise::pairwise_forward(k.gpu, &a, &b, &out)? }

    PairwiseBackward = "elementwise/pairwise_backward" { read a, read b, read dout, write da, write db }
    cpu => { elementwise::cpu::pairwise_backward(a, b, dout, da, db) }
    gpu(k) => { elementwise::pairwise_backward(k.gpu, &a, &b, &dout, &da, &db)? }

    CopyCols = "elementwise/copy_cols" { read src, write dst, param shape: CopyCols }
    cpu => { elementwise::cpu::copy_cols(src, dst, shape)? }
    gpu(k) => { elementwise::copy_cols(k.gpu, &src, &dst, shape)? }

    CopyU32 = "elementwise/copy_u32" { read_u32 src, write_u32 dst }
    cpu => { elementwise::cpu::copy_u32(src, dst)? }
    gpu(k) => { elementwise::copy_u32(k.gpu, &src, &dst)? }

    Dropout = "elementwise/dropout" { read x, write out, param rate: f32, key key }
    cpu => { elementwise::cpu::dropout(x, out, rate, key.key, key.counter) }
    gpu(k) => { elementwise::dropout(k.gpu, k.counters, &x, &out, rate, key)? }

    MseLoss = "loss/mse_loss" { read pred, read target, write grad, write loss, param weight: f32 }
    cpu => { loss[0] = loss::cpu::mse_loss(pred, target, grad, weight) }
    gpu(k) => { loss::mse_loss(k.gpu, &pred, &target, &grad, &loss, weight)? }

    KlNormal = "loss/kl_normal" {
        read mu, read log_sigma, write dmu, write dlog_sigma, write loss,
        param rows: usize, param clip: LogSigmaClip, param weight: f32,
    }
    cpu => { loss[0] = loss::cpu::kl_normal(mu, log_sigma, dmu, dlog_sigma, rows, clip, weight) }
    gpu(k) => { loss::kl_normal(k.gpu, &mu, &log_sigma, &dmu, &dlog_sigma, &loss, rows, clip, weight)? }

    ReparamForward = "loss/reparam_forward" {
        read mu, read log_sigma, write z, write eps, param noise_clip: f32, param clip: LogSigmaClip, key key,
    }
    cpu => { loss::cpu::reparam_forward(mu, log_sigma, z, eps, noise_clip, clip, key.key, key.counter) }
    gpu(k) => { loss::reparam_forward(k.gpu, k.counters, &mu, &log_sigma, &z, &eps, noise_clip, clip, key)? }

    ReparamBackward = "loss/reparam_backward" {
        read log_sigma, read eps, read dz, write dmu, write dlog_sigma,
        param clip: LogSigmaClip, param accumulate: bool,
    }
    cpu => { loss::cpu::reparam_backward(log_sigma, eps, dz, dmu, dlog_sigma, clip, accumulate) }
    gpu(k) => { loss::reparam_backward(k.gpu, &log_sigma, &eps, &dz, &dmu, &dlog_sigma, clip, accumulate)? }

    RngFill = "random/rng_fill" { write out, key key, param dist: Distribution }
    cpu => { rng::cpu::rng_fill(out, key.key, key.counter, dist) }
    gpu(k) => { rng::rng_fill(k.gpu, k.counters, &out, key, dist)? }

    Adam = "optim/adam" { counter counter_slot, read grad, write param, write m, write v, param cfg: AdamConfig }
    // On the CPU, `counter_slot` is the counter's value (the step count Adam corrects its bias by).
    cpu => { optim::cpu::adam(counter_slot, grad, param, m, v, cfg) }
    gpu(k) => { optim::adam(k.gpu, k.counters, counter_slot, &grad, &param, &m, &v, cfg)? }

    CounterIncrement = "optim/counter_increment" { counter_write slot }
    cpu => { *slot = slot.wrapping_add(1) }
    gpu(k) => { optim::counter_increment(k.gpu, k.counters, slot)? }

    Polyak = "optim/polyak" { read source, write target, param tau: f32 }
    cpu => { optim::cpu::polyak(source, target, tau) }
    gpu(k) => { optim::polyak(k.gpu, &source, &target, tau)? }

    TdTarget = "loss/td_target" { read reward, read done, read q_next, write y, param gamma: f32 }
    cpu => { loss::cpu::td_target(reward, done, q_next, y, gamma) }
    gpu(k) => { loss::td_target(k.gpu, &reward, &done, &q_next, &y, gamma)? }

    Minimum = "elementwise/minimum" { read a, read b, write out }
    cpu => { elementwise::cpu::minimum(a, b, out) }
    gpu(k) => { elementwise::minimum(k.gpu, &a, &b, &out)? }

    AddClamp = "elementwise/add_clamp" { read a, read b, write out, param lo: f32, param hi: f32 }
    cpu => { elementwise::cpu::add_clamp(a, b, out, lo, hi) }
    gpu(k) => { elementwise::add_clamp(k.gpu, &a, &b, &out, lo, hi)? }

    MinimumBackward = "elementwise/minimum_backward" { read a, read b, read dout, write da, write db }
    cpu => { elementwise::cpu::minimum_backward(a, b, dout, da, db) }
    gpu(k) => { elementwise::minimum_backward(k.gpu, &a, &b, &dout, &da, &db)? }

    GatherWindows = "replay/gather_windows" {
        read steps, read_u32 starts, read_u32 lengths, write windows, write conditions, write states,
        param shape: GatherShape,
    }
    cpu => { replay::cpu::gather_windows(steps, starts, lengths, windows, conditions, states, shape) }
    gpu(k) => { replay::gather_windows(k.gpu, &steps, &starts, &lengths, &windows, &conditions, &states, shape)? }

    LstmCellForward = "lstm/cell_forward" {
        read pre_x, read hw, read c_prev, write gates, write c, write h,
        param step: LstmStep, param forget_bias: f32,
    }
    cpu => { lstm::cpu::cell_forward(pre_x, hw, c_prev, gates, c, h, step, forget_bias) }
    gpu(k) => { lstm::cell_forward(k.gpu, &pre_x, &hw, &c_prev, &gates, &c, &h, step, forget_bias)? }

    LstmCellBackward = "lstm/cell_backward" {
        read gates, read c_prev, read c, read dh, read dc_next, write dgates, write dgates_all, write dc_prev,
        param step: LstmStep,
    }
    cpu => { lstm::cpu::cell_backward(gates, c_prev, c, dh, dc_next, dgates, dgates_all, dc_prev, step) }
    gpu(k) => {
        lstm::cell_backward(k.gpu, &gates, &c_prev, &c, &dh, &dc_next, &dgates, &dgates_all, &dc_prev, step)?
    }

    /// `out` = each row's hidden state at its true last step (`h_all` is [steps, batch, hidden]).
    LstmSelectLast = "lstm/select_last" { read h_all, read_u32 lengths, write out, param shape: LstmLengths }
    cpu => { lstm::cpu::select_last(h_all, lengths, out, shape) }
    gpu(k) => { lstm::select_last(k.gpu, &h_all, &lengths, &out, shape)? }

    /// `dh` = (or += with `accumulate`) `d_out` in the rows whose last step is `t`.
    LstmInjectGrad = "lstm/inject_grad" {
        read d_out, read_u32 lengths, write dh, param shape: LstmLengths, param t: usize, param accumulate: bool,
    }
    cpu => { lstm::cpu::inject_grad(d_out, lengths, dh, shape, t, accumulate) }
    gpu(k) => { lstm::inject_grad(k.gpu, &d_out, &lengths, &dh, shape, t, accumulate)? }

    AddExpScaled = "elementwise/add_exp_scaled" { read a, read b, read log_s, write out, param k: f32 }
    cpu => { elementwise::cpu::add_exp_scaled(a, b, log_s[0], out, k) }
    gpu(g) => { elementwise::add_exp_scaled(g.gpu, &a, &b, &log_s, &out, k)? }

    SquashedGaussianForward = "policy/squashed_gaussian_forward" {
        read head, write action, write eps, write logp,
        param rows: usize, param clip: LogSigmaClip, param sample: bool, key key,
    }
    cpu => { policy::cpu::squashed_gaussian_forward(head, action, eps, logp, rows, clip, sample, key.key, key.counter) }
    gpu(k) => {
        policy::squashed_gaussian_forward(k.gpu, k.counters, &head, &action, &eps, &logp, rows, clip, sample, key)?
    }

    SquashedGaussianBackward = "policy/squashed_gaussian_backward" {
        read head, read eps, read action, read daction, read dlogp, write dhead,
        param rows: usize, param clip: LogSigmaClip,
    }
    cpu => { policy::cpu::squashed_gaussian_backward(head, eps, action, daction, dlogp, dhead, rows, clip) }
    gpu(k) => { policy::squashed_gaussian_backward(k.gpu, &head, &eps, &action, &daction, &dlogp, &dhead, rows, clip)? }

    GaussianLogProb = "policy/gaussian_log_prob" { read mu, read log_std, read action, write logp, param rows: usize }
    cpu => { policy::cpu::gaussian_log_prob(mu, log_std, action, logp, rows) }
    gpu(k) => { policy::gaussian_log_prob(k.gpu, &mu, &log_std, &action, &logp, rows)? }

    GaussianLogProbBackward = "policy/gaussian_log_prob_backward" {
        read mu, read log_std, read action, read dlogp, write dmu, write dlog_std_rows, param rows: usize,
    }
    cpu => { policy::cpu::gaussian_log_prob_backward(mu, log_std, action, dlogp, dmu, dlog_std_rows, rows) }
    gpu(k) => { policy::gaussian_log_prob_backward(k.gpu, &mu, &log_std, &action, &dlogp, &dmu, &dlog_std_rows, rows)? }

    ClippedSurrogate = "policy/clipped_surrogate" {
        read logp, read logp_old, read advantage, write dlogp, write loss, write clipped, param clip: f32,
    }
    cpu => {
        let (l, c) = policy::cpu::clipped_surrogate(logp, logp_old, advantage, dlogp, clip);
        loss[0] = l;
        clipped[0] = c;
    }
    gpu(k) => { policy::clipped_surrogate(k.gpu, &logp, &logp_old, &advantage, &dlogp, &loss, &clipped, clip)? }

    EntropyTemperature = "policy/entropy_temperature" {
        read log_alpha, read logp, write dlog_alpha, write loss, param target_entropy: f32,
    }
    cpu => {
        let (l, g) = policy::cpu::entropy_temperature(log_alpha[0], logp, target_entropy);
        loss[0] = l;
        dlog_alpha[0] = g;
    }
    gpu(k) => { policy::entropy_temperature(k.gpu, &log_alpha, &logp, &dlog_alpha, &loss, target_entropy)? }
}

/// Everything an op reads and writes, in the three arenas: what the CPU
/// scheduler orders ops by and the GPU executor binds. [`Op::footprint`]
/// derives it from the op table's field roles (`tests/op_footprints.rs`
/// checks that every op touches no more).
#[derive(Clone, Debug, Default)]
pub struct Footprint {
    pub reads: Vec<T>,
    pub writes: Vec<T>,
    pub u32_reads: Vec<U>,
    pub u32_writes: Vec<U>,
    pub counter_reads: Vec<u32>,
    pub counter_writes: Vec<u32>,
}

impl Footprint {
    /// Everything `ops` touch together (a fused dispatch's, or a program's).
    pub fn of<'a>(ops: impl IntoIterator<Item = &'a Op>) -> Footprint {
        let mut fp = Footprint::default();
        for op in ops {
            fp.merge(op.footprint());
        }
        fp
    }

    /// Everything `self` and `other` touch.
    pub fn merge(&mut self, other: Footprint) {
        self.reads.extend(other.reads);
        self.writes.extend(other.writes);
        self.u32_reads.extend(other.u32_reads);
        self.u32_writes.extend(other.u32_writes);
        self.counter_reads.extend(other.counter_reads);
        self.counter_writes.extend(other.counter_writes);
    }

    /// Whether either writes something the other reads or writes.
    pub fn conflicts(&self, other: &Footprint) -> bool {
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
