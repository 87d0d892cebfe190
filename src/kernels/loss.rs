//! Losses and the VAE's sampling step, with their gradients:
//! - `loss/mse_loss`: `weight * mean (p - t)^2` and `dp = weight * 2 (p - t) / N`;
//! - `loss/kl_normal`: `weight / B * sum 0.5 (mu^2 + sigma^2 - 1 - 2 l)`, `l = clip(log_sigma, lo, hi)`;
//! - `loss/reparam_forward` / `loss/reparam_backward`: `z = mu + exp(l) eps`,
//!   `eps = clip(N(0, 1), -c, c)` from the counter-based RNG.
//!
//! Scalar losses are one-workgroup reductions in a fixed order (deterministic).

use crate::error::{Result, shape_error};
use crate::gpu::{Dispatch, Gpu, GpuTensor};
use crate::kernels::rng::{self, RngKey};

/// Clipping range of log-sigma (the authors' [-4, 15]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LogSigmaClip {
    pub lo: f32,
    pub hi: f32,
}

impl LogSigmaClip {
    pub const PAPER: LogSigmaClip = LogSigmaClip { lo: -4.0, hi: 15.0 };

    #[inline(always)]
    fn apply(&self, x: f32) -> f32 {
        x.clamp(self.lo, self.hi)
    }

    #[inline(always)]
    fn inside(&self, x: f32) -> bool {
        x >= self.lo && x <= self.hi
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct MseParams {
    len: u32,
    weight: f32,
    _pad: [u32; 2],
}

/// GPU MSE: writes `grad` and `loss[0]`.
pub fn mse_loss(
    gpu: &Gpu,
    pred: &GpuTensor,
    target: &GpuTensor,
    grad: &GpuTensor,
    loss: &GpuTensor,
    weight: f32,
) -> Result<Dispatch> {
    if pred.len != target.len || pred.len != grad.len || loss.len != 1 {
        return Err(shape_error(
            "loss/mse_loss",
            "pred, target, grad must match and loss hold one value",
            format!("{} {} {} {}", pred.len, target.len, grad.len, loss.len),
        ));
    }
    let kernel = gpu.kernel("loss/mse_loss", &[])?;
    gpu.dispatch(
        &kernel,
        &MseParams { len: pred.len as u32, weight, _pad: [0; 2] },
        &[pred, target, grad, loss],
        [1, 1, 1],
    )
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct KlParams {
    rows: u32,
    cols: u32,
    lo: f32,
    hi: f32,
    weight: f32,
    _pad: [u32; 3],
}

/// GPU KL to the standard normal over `[rows, cols]` mu and log-sigma.
#[allow(clippy::too_many_arguments)]
pub fn kl_normal(
    gpu: &Gpu,
    mu: &GpuTensor,
    log_sigma: &GpuTensor,
    dmu: &GpuTensor,
    dlog_sigma: &GpuTensor,
    loss: &GpuTensor,
    rows: usize,
    clip: LogSigmaClip,
    weight: f32,
) -> Result<Dispatch> {
    let n = mu.len;
    if rows == 0
        || n == 0
        || !n.is_multiple_of(rows)
        || log_sigma.len != n
        || dmu.len != n
        || dlog_sigma.len != n
        || loss.len != 1
    {
        return Err(shape_error(
            "loss/kl_normal",
            "mu, log_sigma and grads must be [rows, cols]; loss one value",
            format!("rows {rows}, mu {n}, log_sigma {}, loss {}", log_sigma.len, loss.len),
        ));
    }
    let kernel = gpu.kernel("loss/kl_normal", &[])?;
    let params =
        KlParams { rows: rows as u32, cols: (n / rows) as u32, lo: clip.lo, hi: clip.hi, weight, _pad: [0; 3] };
    gpu.dispatch(&kernel, &params, &[mu, log_sigma, dmu, dlog_sigma, loss], [1, 1, 1])
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ReparamParams {
    len: u32,
    clip: f32,
    lo: f32,
    hi: f32,
    seed: u32,
    stream: u32,
    counter_slot: u32,
    _pad: u32,
}

/// Noise clip value as the kernels take it: `f32::INFINITY` becomes `f32::MAX`
/// (WGSL has no infinity literal and clamp with MAX is the identity on finite noise).
#[inline(always)]
pub fn noise_clip(c: f32) -> f32 {
    if c.is_infinite() { f32::MAX } else { c }
}

/// GPU reparameterised sample; stores the noise in `eps`.
#[allow(clippy::too_many_arguments)]
pub fn reparam_forward(
    gpu: &Gpu,
    counters: &GpuTensor,
    mu: &GpuTensor,
    log_sigma: &GpuTensor,
    z: &GpuTensor,
    eps: &GpuTensor,
    noise_clip_value: f32,
    clip: LogSigmaClip,
    key: RngKey,
) -> Result<Dispatch> {
    let n = mu.len;
    if log_sigma.len != n || z.len != n || eps.len != n {
        return Err(shape_error(
            "loss/reparam_forward",
            "mu, log_sigma, z and eps must match",
            format!("{n} {} {} {}", log_sigma.len, z.len, eps.len),
        ));
    }
    if noise_clip_value.is_nan() || noise_clip_value < 0.0 {
        return Err(shape_error(
            "loss/reparam_forward",
            format!("noise clip {noise_clip_value} must be >= 0"),
            format!("len {n}"),
        ));
    }
    crate::kernels::check_counter_slot("loss/reparam_forward", counters, key.counter_slot)?;
    let kernel = gpu.kernel("loss/reparam_forward", &[])?;
    let params = ReparamParams {
        len: n as u32,
        clip: noise_clip(noise_clip_value),
        lo: clip.lo,
        hi: clip.hi,
        seed: key.seed,
        stream: key.stream,
        counter_slot: key.counter_slot,
        _pad: 0,
    };
    gpu.dispatch(
        &kernel,
        &params,
        &[counters, mu, log_sigma, z, eps],
        gpu.grid_1d(n, kernel.reflection.workgroup_size[0]),
    )
}

/// `loss/kl_normal` and `loss/reparam_forward` over the same mu and
/// log-sigma as one dispatch (`loss/kl_reparam`): every tensor `[rows, cols]`
/// but `loss` (one value), each bound on its own.
#[derive(Clone, Copy, Debug)]
pub struct KlReparam<'a> {
    pub rows: usize,
    pub cols: usize,
    pub mu: &'a GpuTensor,
    pub log_sigma: &'a GpuTensor,
    pub dmu: &'a GpuTensor,
    pub dlog_sigma: &'a GpuTensor,
    pub loss: &'a GpuTensor,
    pub z: &'a GpuTensor,
    pub eps: &'a GpuTensor,
    pub clip: LogSigmaClip,
    pub weight: f32,
    pub noise_clip: f32,
    pub key: RngKey,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct KlReparamParams {
    rows: u32,
    cols: u32,
    lo: f32,
    hi: f32,
    weight: f32,
    noise_clip: f32,
    seed: u32,
    stream: u32,
    counter_slot: u32,
    _pad: [u32; 3],
}

/// GPU [`KlReparam`]: one workgroup, as `loss/kl_normal` is.
pub fn kl_reparam(gpu: &Gpu, counters: &GpuTensor, f: &KlReparam) -> Result<Dispatch> {
    let n = f.rows * f.cols;
    let shaped = [f.mu, f.log_sigma, f.dmu, f.dlog_sigma, f.z, f.eps].iter().all(|t| t.len == n);
    if n == 0 || !shaped || f.loss.len != 1 || f.noise_clip.is_nan() || f.noise_clip < 0.0 {
        return Err(shape_error(
            "loss/kl_reparam",
            "non-empty [rows, cols] tensors, a one-value loss and a noise clip >= 0",
            format!("{f:?}"),
        ));
    }
    crate::kernels::check_counter_slot("loss/kl_reparam", counters, f.key.counter_slot)?;
    let kernel = gpu.kernel("loss/kl_reparam", &[])?;
    let params = KlReparamParams {
        rows: f.rows as u32,
        cols: f.cols as u32,
        lo: f.clip.lo,
        hi: f.clip.hi,
        weight: f.weight,
        noise_clip: noise_clip(f.noise_clip),
        seed: f.key.seed,
        stream: f.key.stream,
        counter_slot: f.key.counter_slot,
        _pad: [0; 3],
    };
    gpu.dispatch(&kernel, &params, &[counters, f.mu, f.log_sigma, f.dmu, f.dlog_sigma, f.loss, f.z, f.eps], [1, 1, 1])
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ReparamBackParams {
    len: u32,
    lo: f32,
    hi: f32,
    accumulate: u32,
}

/// GPU gradients of the sample w.r.t. mu and log-sigma.
#[allow(clippy::too_many_arguments)]
pub fn reparam_backward(
    gpu: &Gpu,
    log_sigma: &GpuTensor,
    eps: &GpuTensor,
    dz: &GpuTensor,
    dmu: &GpuTensor,
    dlog_sigma: &GpuTensor,
    clip: LogSigmaClip,
    accumulate: bool,
) -> Result<Dispatch> {
    let n = log_sigma.len;
    if eps.len != n || dz.len != n || dmu.len != n || dlog_sigma.len != n {
        return Err(shape_error(
            "loss/reparam_backward",
            "all buffers must match",
            format!("{n} {} {} {} {}", eps.len, dz.len, dmu.len, dlog_sigma.len),
        ));
    }
    let kernel = gpu.kernel("loss/reparam_backward", &[])?;
    let params = ReparamBackParams { len: n as u32, lo: clip.lo, hi: clip.hi, accumulate: accumulate as u32 };
    gpu.dispatch(
        &kernel,
        &params,
        &[log_sigma, eps, dz, dmu, dlog_sigma],
        gpu.grid_1d(n, kernel.reflection.workgroup_size[0]),
    )
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct TdParams {
    len: u32,
    gamma: f32,
    _pad: [u32; 2],
}

/// GPU one-step TD target `y = r + gamma (1 - done) q_next` over a batch.
pub fn td_target(
    gpu: &Gpu,
    reward: &GpuTensor,
    done: &GpuTensor,
    q_next: &GpuTensor,
    y: &GpuTensor,
    gamma: f32,
) -> Result<Dispatch> {
    let n = y.len;
    if reward.len != n || done.len != n || q_next.len != n {
        return Err(shape_error(
            "loss/td_target",
            "reward, done, q_next and y must match",
            format!("{} {} {} {n}", reward.len, done.len, q_next.len),
        ));
    }
    let kernel = gpu.kernel("loss/td_target", &[])?;
    gpu.dispatch(
        &kernel,
        &TdParams { len: n as u32, gamma, _pad: [0; 2] },
        &[reward, done, q_next, y],
        gpu.grid_1d(n, kernel.reflection.workgroup_size[0]),
    )
}

/// CPU twins.
pub mod cpu {
    use super::*;
    use crate::kernels::math::exp;
    use crate::kernels::reduce::cpu::tree_sum_of;
    use crate::kernels::simd::simd_twin;

    /// Twin of `loss/td_target`.
    pub fn td_target(reward: &[f32], done: &[f32], q_next: &[f32], y: &mut [f32], gamma: f32) {
        for (((y, &r), &d), &q) in y.iter_mut().zip(reward).zip(done).zip(q_next) {
            *y = r + gamma * (1.0 - d) * q;
        }
    }

    /// Returns the loss; writes the gradient.
    pub fn mse_loss(pred: &[f32], target: &[f32], grad: &mut [f32], weight: f32) -> f32 {
        let inv = 1.0 / pred.len() as f32;
        for ((g, &p), &t) in grad.iter_mut().zip(pred).zip(target) {
            *g = weight * 2.0 * (p - t) * inv;
        }
        weight * tree_sum_of(pred.len(), |i| (pred[i] - target[i]) * (pred[i] - target[i])) * inv
    }

    /// Returns the loss; writes both gradients.
    pub fn kl_normal(
        mu: &[f32],
        log_sigma: &[f32],
        dmu: &mut [f32],
        dlog_sigma: &mut [f32],
        rows: usize,
        clip: LogSigmaClip,
        weight: f32,
    ) -> f32 {
        let scale = weight / rows as f32;
        for i in 0..mu.len() {
            let var = exp(2.0 * clip.apply(log_sigma[i]));
            dmu[i] = scale * mu[i];
            dlog_sigma[i] = if clip.inside(log_sigma[i]) { scale * (var - 1.0) } else { 0.0 };
        }
        scale
            * tree_sum_of(mu.len(), |i| {
                let l = clip.apply(log_sigma[i]);
                0.5 * (mu[i] * mu[i] + exp(2.0 * l) - 1.0 - 2.0 * l)
            })
    }

    simd_twin! {
        /// Twin of `loss/reparam_forward` (vectorised: the draws are a hash and polynomials).
        #[allow(clippy::too_many_arguments)]
        pub fn reparam_forward(mu: &[f32], log_sigma: &[f32], z: &mut [f32], eps: &mut [f32], noise_clip_value: f32, clip: LogSigmaClip, key: RngKey, counter: u32) {
            let c = noise_clip(noise_clip_value);
            let n = mu.len().min(log_sigma.len()).min(z.len()).min(eps.len());
            for i in 0..n {
                let e = rng::normal(key.seed, key.stream, counter, i as u32).clamp(-c, c);
                eps[i] = e;
                z[i] = mu[i] + exp(clip.apply(log_sigma[i])) * e;
            }
        }
    }

    pub fn reparam_backward(
        log_sigma: &[f32],
        eps: &[f32],
        dz: &[f32],
        dmu: &mut [f32],
        dlog_sigma: &mut [f32],
        clip: LogSigmaClip,
        accumulate: bool,
    ) {
        for i in 0..log_sigma.len() {
            let gm = dz[i];
            let gl = if clip.inside(log_sigma[i]) { dz[i] * exp(clip.apply(log_sigma[i])) * eps[i] } else { 0.0 };
            dmu[i] = if accumulate { dmu[i] + gm } else { gm };
            dlog_sigma[i] = if accumulate { dlog_sigma[i] + gl } else { gl };
        }
    }
}
