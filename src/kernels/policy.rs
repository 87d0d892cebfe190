//! Stochastic-policy kernels:
//! - `policy/squashed_gaussian_forward` / `_backward`: SAC's tanh-squashed
//!   Gaussian head `[mu | log_std]` (sample or mean action, its log-prob with
//!   the tanh correction in its stable form, and the gradient of any loss of both);
//! - `policy/gaussian_log_prob` / `_backward`: log-density of stored actions
//!   under a Gaussian with a state-independent log-std (PPO, A2C);
//! - `policy/clipped_surrogate`: PPO's clipped objective (no clip: A2C's);
//! - `policy/entropy_temperature`: SAC's automatic entropy tuning.
//!
//! Each has its CPU twin in [`cpu`]. Per-row sums run over the columns in
//! order; batch means are the fixed-order tree of the reductions.

use crate::error::{Result, shape_error};
use crate::gpu::{Dispatch, Gpu, GpuTensor};
use crate::kernels::loss::LogSigmaClip;
use crate::kernels::rng::{self, RngKey};

/// 0.5 ln(2 pi).
const HALF_LN_2PI: f32 = 0.918_938_5;
const LN_2: f32 = std::f32::consts::LN_2;
/// The pre-tanh value is clamped to this magnitude (tanh is 1 in f32 past it).
const U_LIMIT: f32 = 20.0;

fn squash_check(
    kernel: &'static str,
    rows: usize,
    cols: usize,
    head: &GpuTensor,
    per_elem: &[&GpuTensor],
    per_row: &[&GpuTensor],
) -> Result<()> {
    let ok = rows > 0
        && cols > 0
        && head.len == 2 * rows * cols
        && per_elem.iter().all(|t| t.len == rows * cols)
        && per_row.iter().all(|t| t.len == rows);
    if !ok {
        return Err(shape_error(
            kernel,
            "head must be [rows, 2 cols], actions [rows, cols], log-probs [rows]",
            format!("rows {rows}, cols {cols}, head {}", head.len),
        ));
    }
    Ok(())
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct SquashParams {
    rows: u32,
    cols: u32,
    lo: f32,
    hi: f32,
    seed: u32,
    stream: u32,
    counter_slot: u32,
    sample: u32,
}

/// GPU squashed Gaussian: `action = tanh(mu + sigma eps)` (eps = 0 unless
/// `sample`), its log-prob per row, and eps for the backward pass.
#[allow(clippy::too_many_arguments)]
pub fn squashed_gaussian_forward(
    gpu: &Gpu,
    counters: &GpuTensor,
    head: &GpuTensor,
    action: &GpuTensor,
    eps: &GpuTensor,
    logp: &GpuTensor,
    rows: usize,
    clip: LogSigmaClip,
    sample: bool,
    key: RngKey,
) -> Result<Dispatch> {
    let name = "policy/squashed_gaussian_forward";
    let cols = action.len / rows.max(1);
    squash_check(name, rows, cols, head, &[action, eps], &[logp])?;
    crate::kernels::check_counter_slot(name, counters, key.counter_slot)?;
    let kernel = gpu.kernel(name, &[])?;
    let params = SquashParams {
        rows: rows as u32,
        cols: cols as u32,
        lo: clip.lo,
        hi: clip.hi,
        seed: key.seed,
        stream: key.stream,
        counter_slot: key.counter_slot,
        sample: sample as u32,
    };
    gpu.dispatch(
        &kernel,
        &params,
        &[counters, head, action, eps, logp],
        gpu.grid_1d(rows, kernel.reflection.workgroup_size[0]),
    )
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ShapeParams {
    rows: u32,
    cols: u32,
    lo: f32,
    hi: f32,
}

/// GPU gradient w.r.t. the head of a loss with gradients `daction` and `dlogp`.
#[allow(clippy::too_many_arguments)]
pub fn squashed_gaussian_backward(
    gpu: &Gpu,
    head: &GpuTensor,
    eps: &GpuTensor,
    action: &GpuTensor,
    daction: &GpuTensor,
    dlogp: &GpuTensor,
    dhead: &GpuTensor,
    rows: usize,
    clip: LogSigmaClip,
) -> Result<Dispatch> {
    let name = "policy/squashed_gaussian_backward";
    let cols = action.len / rows.max(1);
    squash_check(name, rows, cols, head, &[eps, action, daction], &[dlogp])?;
    if dhead.len != head.len {
        return Err(shape_error(name, "dhead must match head", format!("{} vs {}", dhead.len, head.len)));
    }
    let kernel = gpu.kernel(name, &[])?;
    let params = ShapeParams { rows: rows as u32, cols: cols as u32, lo: clip.lo, hi: clip.hi };
    gpu.dispatch(
        &kernel,
        &params,
        &[head, eps, action, daction, dlogp, dhead],
        gpu.grid_1d(rows * cols, kernel.reflection.workgroup_size[0]),
    )
}

fn gaussian_check(
    kernel: &'static str,
    rows: usize,
    mu: &GpuTensor,
    log_std: &GpuTensor,
    per_elem: &[&GpuTensor],
    per_row: &[&GpuTensor],
) -> Result<usize> {
    let cols = log_std.len;
    let ok = rows > 0
        && cols > 0
        && mu.len == rows * cols
        && per_elem.iter().all(|t| t.len == rows * cols)
        && per_row.iter().all(|t| t.len == rows);
    if !ok {
        return Err(shape_error(
            kernel,
            "mu and actions must be [rows, cols], log_std [cols], log-probs [rows]",
            format!("rows {rows}, mu {}, log_std {cols}", mu.len),
        ));
    }
    Ok(cols)
}

/// GPU log-density of `action` under N(mu, diag(exp(log_std))^2), per row.
pub fn gaussian_log_prob(
    gpu: &Gpu,
    mu: &GpuTensor,
    log_std: &GpuTensor,
    action: &GpuTensor,
    logp: &GpuTensor,
    rows: usize,
) -> Result<Dispatch> {
    let name = "policy/gaussian_log_prob";
    let cols = gaussian_check(name, rows, mu, log_std, &[action], &[logp])?;
    let kernel = gpu.kernel(name, &[])?;
    let params = ShapeParams { rows: rows as u32, cols: cols as u32, lo: 0.0, hi: 0.0 };
    gpu.dispatch(&kernel, &params, &[mu, log_std, action, logp], gpu.grid_1d(rows, kernel.reflection.workgroup_size[0]))
}

/// GPU gradients of the log-density: `dmu`, and the log-std gradient per row.
#[allow(clippy::too_many_arguments)]
pub fn gaussian_log_prob_backward(
    gpu: &Gpu,
    mu: &GpuTensor,
    log_std: &GpuTensor,
    action: &GpuTensor,
    dlogp: &GpuTensor,
    dmu: &GpuTensor,
    dlog_std_rows: &GpuTensor,
    rows: usize,
) -> Result<Dispatch> {
    let name = "policy/gaussian_log_prob_backward";
    let cols = gaussian_check(name, rows, mu, log_std, &[action, dmu, dlog_std_rows], &[dlogp])?;
    let kernel = gpu.kernel(name, &[])?;
    let params = ShapeParams { rows: rows as u32, cols: cols as u32, lo: 0.0, hi: 0.0 };
    gpu.dispatch(
        &kernel,
        &params,
        &[mu, log_std, action, dlogp, dmu, dlog_std_rows],
        gpu.grid_1d(rows * cols, kernel.reflection.workgroup_size[0]),
    )
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ScalarParams {
    len: u32,
    value: f32,
    _pad: [u32; 2],
}

/// Clip value as the kernel takes it (infinity: never clip).
fn surrogate_clip(clip: f32) -> f32 {
    if clip.is_infinite() { f32::MAX } else { clip }
}

/// GPU clipped surrogate: writes `dlogp`, `loss[0]` and the clipped fraction `clipped[0]`.
#[allow(clippy::too_many_arguments)]
pub fn clipped_surrogate(
    gpu: &Gpu,
    logp: &GpuTensor,
    logp_old: &GpuTensor,
    advantage: &GpuTensor,
    dlogp: &GpuTensor,
    loss: &GpuTensor,
    clipped: &GpuTensor,
    clip: f32,
) -> Result<Dispatch> {
    let name = "policy/clipped_surrogate";
    let n = logp.len;
    if n == 0 || logp_old.len != n || advantage.len != n || dlogp.len != n || loss.len != 1 || clipped.len != 1 {
        return Err(shape_error(
            name,
            "logp, logp_old, advantage and dlogp must match; loss and clipped hold one value",
            format!("{n} {} {} {}", logp_old.len, advantage.len, dlogp.len),
        ));
    }
    if clip.is_nan() || clip <= 0.0 {
        return Err(shape_error(name, format!("clip {clip} must be positive"), format!("len {n}")));
    }
    let kernel = gpu.kernel(name, &[])?;
    gpu.dispatch(
        &kernel,
        &ScalarParams { len: n as u32, value: surrogate_clip(clip), _pad: [0; 2] },
        &[logp, logp_old, advantage, dlogp, loss, clipped],
        [1, 1, 1],
    )
}

/// GPU entropy temperature: writes `dlog_alpha` and `loss`.
pub fn entropy_temperature(
    gpu: &Gpu,
    log_alpha: &GpuTensor,
    logp: &GpuTensor,
    dlog_alpha: &GpuTensor,
    loss: &GpuTensor,
    target_entropy: f32,
) -> Result<Dispatch> {
    let name = "policy/entropy_temperature";
    if logp.len == 0 || log_alpha.len != 1 || dlog_alpha.len != 1 || loss.len != 1 {
        return Err(shape_error(
            name,
            "log_alpha, its gradient and loss hold one value each; logp at least one",
            format!("logp {}", logp.len),
        ));
    }
    let kernel = gpu.kernel(name, &[])?;
    gpu.dispatch(
        &kernel,
        &ScalarParams { len: logp.len as u32, value: target_entropy, _pad: [0; 2] },
        &[log_alpha, logp, dlog_alpha, loss],
        [1, 1, 1],
    )
}

/// CPU twins (index loops written as the kernels index).
#[allow(clippy::needless_range_loop)]
pub mod cpu {
    use super::*;
    use crate::kernels::reduce::cpu::tree_sum_of;

    /// ln(1 - tanh(u)^2), exact where 1 - tanh(u)^2 rounds to 0 in f32.
    fn log_one_minus_tanh2(u: f32) -> f32 {
        let au = u.abs();
        2.0 * (LN_2 - au - libm::logf(1.0 + libm::expf(-2.0 * au)))
    }

    #[allow(clippy::too_many_arguments)]
    pub fn squashed_gaussian_forward(
        head: &[f32],
        action: &mut [f32],
        eps: &mut [f32],
        logp: &mut [f32],
        rows: usize,
        clip: LogSigmaClip,
        sample: bool,
        key: RngKey,
        counter: u32,
    ) {
        let cols = action.len() / rows;
        for row in 0..rows {
            let mut total = 0.0f32;
            for j in 0..cols {
                let i = row * cols + j;
                let mu = head[row * 2 * cols + j];
                let l = head[row * 2 * cols + cols + j].clamp(clip.lo, clip.hi);
                let e = if sample { rng::normal(key.seed, key.stream, counter, i as u32) } else { 0.0 };
                let u = mu + libm::expf(l) * e;
                let a = libm::tanhf(u.clamp(-U_LIMIT, U_LIMIT));
                eps[i] = e;
                action[i] = a;
                total += -0.5 * e * e - l - HALF_LN_2PI - log_one_minus_tanh2(u);
            }
            logp[row] = total;
        }
    }

    #[allow(clippy::too_many_arguments)]
    pub fn squashed_gaussian_backward(
        head: &[f32],
        eps: &[f32],
        action: &[f32],
        daction: &[f32],
        dlogp: &[f32],
        dhead: &mut [f32],
        rows: usize,
        clip: LogSigmaClip,
    ) {
        let cols = action.len() / rows;
        for row in 0..rows {
            for j in 0..cols {
                let i = row * cols + j;
                let a = action[i];
                let one_minus = 1.0 - a * a;
                let gl = dlogp[row];
                let gu = daction[i] * one_minus + gl * 2.0 * a;
                let raw_l = head[row * 2 * cols + cols + j];
                let inside = raw_l >= clip.lo && raw_l <= clip.hi;
                dhead[row * 2 * cols + j] = gu;
                dhead[row * 2 * cols + cols + j] = if inside { gu * libm::expf(raw_l) * eps[i] - gl } else { 0.0 };
            }
        }
    }

    pub fn gaussian_log_prob(mu: &[f32], log_std: &[f32], action: &[f32], logp: &mut [f32], rows: usize) {
        let cols = log_std.len();
        for row in 0..rows {
            let mut total = 0.0f32;
            for j in 0..cols {
                let i = row * cols + j;
                let z = (action[i] - mu[i]) * libm::expf(-log_std[j]);
                total += -0.5 * z * z - log_std[j] - HALF_LN_2PI;
            }
            logp[row] = total;
        }
    }

    #[allow(clippy::too_many_arguments)]
    pub fn gaussian_log_prob_backward(
        mu: &[f32],
        log_std: &[f32],
        action: &[f32],
        dlogp: &[f32],
        dmu: &mut [f32],
        dlog_std_rows: &mut [f32],
        rows: usize,
    ) {
        let cols = log_std.len();
        for row in 0..rows {
            for j in 0..cols {
                let i = row * cols + j;
                let inv_sigma = libm::expf(-log_std[j]);
                let z = (action[i] - mu[i]) * inv_sigma;
                dmu[i] = dlogp[row] * z * inv_sigma;
                dlog_std_rows[i] = dlogp[row] * (z * z - 1.0);
            }
        }
    }

    /// Returns (loss, clipped fraction); writes `dlogp`.
    pub fn clipped_surrogate(
        logp: &[f32],
        logp_old: &[f32],
        advantage: &[f32],
        dlogp: &mut [f32],
        clip: f32,
    ) -> (f32, f32) {
        let c = surrogate_clip(clip);
        let n = logp.len();
        let inv = 1.0 / n as f32;
        let term = |i: usize| -> (f32, bool) {
            let r = libm::expf(logp[i] - logp_old[i]);
            let plain = r * advantage[i];
            let clipped = r.clamp(1.0 - c, 1.0 + c) * advantage[i];
            if plain <= clipped { (plain, false) } else { (clipped, true) }
        };
        for (i, d) in dlogp.iter_mut().enumerate() {
            let (v, was_clipped) = term(i);
            *d = if was_clipped { 0.0 } else { -v * inv };
        }
        let loss = -tree_sum_of(n, |i| term(i).0) * inv;
        let clipped = tree_sum_of(n, |i| term(i).1 as u32 as f32) * inv;
        (loss, clipped)
    }

    /// Returns (loss, dlog_alpha).
    pub fn entropy_temperature(log_alpha: f32, logp: &[f32], target_entropy: f32) -> (f32, f32) {
        let m = tree_sum_of(logp.len(), |i| logp[i] + target_entropy) / logp.len() as f32;
        (-log_alpha * m, -m)
    }
}
