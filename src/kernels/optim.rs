//! Adam over a whole parameter set in one dispatch, and the GPU-resident step
//! counters it (and the RNG kernels) read, so a recorded training step needs
//! no host write between replays.

use crate::error::{Result, shape_error};
use crate::gpu::{Dispatch, Gpu, GpuTensor};

/// Adam's hyperparameters (PyTorch defaults apart from the learning rate).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamConfig {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
}

impl AdamConfig {
    pub fn with_lr(lr: f32) -> Self {
        AdamConfig { lr, beta1: 0.9, beta2: 0.999, eps: 1e-8 }
    }

    pub fn validate(&self) -> Result<()> {
        let ok = self.lr.is_finite()
            && self.lr > 0.0
            && (0.0..1.0).contains(&self.beta1)
            && (0.0..1.0).contains(&self.beta2)
            && self.eps > 0.0;
        if !ok {
            return Err(shape_error("optim/adam", "need lr > 0, betas in [0, 1), eps > 0", format!("{self:?}")));
        }
        Ok(())
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct AdamParams {
    len: u32,
    counter_slot: u32,
    lr: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    log_beta1: f32,
    log_beta2: f32,
}

/// `1 - beta^t` from `ln(beta)` (computed in f64), by the series of
/// `-expm1(t ln beta)` where `1 - exp` would cancel; the same formula as
/// `optim/adam.wgsl`.
pub fn one_minus_pow(log_beta: f32, t: f32) -> f32 {
    let x = t * log_beta;
    if x > -0.5 {
        -x * (1.0
            + x / 2.0
                * (1.0
                    + x / 3.0
                        * (1.0 + x / 4.0 * (1.0 + x / 5.0 * (1.0 + x / 6.0 * (1.0 + x / 7.0 * (1.0 + x / 8.0)))))))
    } else {
        1.0 - libm::expf(x)
    }
}

fn ln(beta: f32) -> f32 {
    libm::log(beta as f64) as f32
}

/// GPU Adam step with `t = counters[counter_slot]` (increment it first).
#[allow(clippy::too_many_arguments)]
pub fn adam(
    gpu: &Gpu,
    counters: &GpuTensor,
    counter_slot: u32,
    grad: &GpuTensor,
    param: &GpuTensor,
    m: &GpuTensor,
    v: &GpuTensor,
    cfg: AdamConfig,
) -> Result<Dispatch> {
    cfg.validate()?;
    let n = param.len;
    if grad.len != n || m.len != n || v.len != n {
        return Err(shape_error(
            "optim/adam",
            "param, grad, m and v must match",
            format!("{n} {} {} {}", grad.len, m.len, v.len),
        ));
    }
    crate::kernels::check_counter_slot("optim/adam", counters, counter_slot)?;
    let kernel = gpu.kernel("optim/adam", &[])?;
    let params = AdamParams {
        len: n as u32,
        counter_slot,
        lr: cfg.lr,
        beta1: cfg.beta1,
        beta2: cfg.beta2,
        eps: cfg.eps,
        log_beta1: ln(cfg.beta1),
        log_beta2: ln(cfg.beta2),
    };
    gpu.dispatch(&kernel, &params, &[counters, grad, param, m, v], gpu.grid_1d(n, kernel.reflection.workgroup_size[0]))
}

/// Most parameter sets one `optim/adam_many` dispatch updates.
pub const ADAM_MAX_SETS: usize = 4;

/// One parameter set of [`adam_many`]: its tensors (each bound on its own),
/// step counter and settings.
#[derive(Clone, Copy, Debug)]
pub struct AdamSet<'a> {
    pub param: &'a GpuTensor,
    pub grad: &'a GpuTensor,
    pub m: &'a GpuTensor,
    pub v: &'a GpuTensor,
    pub counter_slot: u32,
    pub cfg: AdamConfig,
}

#[repr(C)]
#[derive(Clone, Copy, Default, bytemuck::Pod, bytemuck::Zeroable)]
struct AdamSetParams {
    len: u32,
    counter_slot: u32,
    first: u32,
    _pad0: u32,
    lr: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    log_beta1: f32,
    log_beta2: f32,
    _pad1: [f32; 2],
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct AdamManyParams {
    count: u32,
    total: u32,
    _pad: [u32; 2],
    sets: [AdamSetParams; ADAM_MAX_SETS],
}

/// GPU Adam over several parameter sets in one dispatch.
pub fn adam_many(gpu: &Gpu, counters: &GpuTensor, sets: &[AdamSet]) -> Result<Dispatch> {
    if sets.is_empty() || sets.len() > ADAM_MAX_SETS {
        return Err(shape_error("optim/adam_many", format!("1 to {ADAM_MAX_SETS} sets"), sets.len().to_string()));
    }
    let mut entries = [AdamSetParams::default(); ADAM_MAX_SETS];
    let mut total = 0usize;
    for (entry, s) in entries.iter_mut().zip(sets) {
        s.cfg.validate()?;
        crate::kernels::check_counter_slot("optim/adam_many", counters, s.counter_slot)?;
        let len = s.param.len;
        if [s.grad, s.m, s.v].iter().any(|t| t.len != len) {
            return Err(shape_error(
                "optim/adam_many",
                "parameters, gradient and moments of one length",
                format!("{s:?}"),
            ));
        }
        *entry = AdamSetParams {
            len: len as u32,
            counter_slot: s.counter_slot,
            first: total as u32,
            _pad0: 0,
            lr: s.cfg.lr,
            beta1: s.cfg.beta1,
            beta2: s.cfg.beta2,
            eps: s.cfg.eps,
            log_beta1: ln(s.cfg.beta1),
            log_beta2: ln(s.cfg.beta2),
            _pad1: [0.0; 2],
        };
        total += len;
    }
    let params = AdamManyParams { count: sets.len() as u32, total: total as u32, _pad: [0; 2], sets: entries };
    let kernel = gpu.kernel("optim/adam_many", &[])?;
    // Unused slots bind the first set again; no invocation reaches them.
    let mut buffers = vec![counters];
    for i in 0..ADAM_MAX_SETS {
        let s = sets.get(i).unwrap_or(&sets[0]);
        buffers.extend([s.param, s.grad, s.m, s.v]);
    }
    gpu.dispatch(&kernel, &params, &buffers, gpu.grid_1d(total, kernel.reflection.workgroup_size[0]))
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct CounterParams {
    slot: u32,
    _pad: [u32; 3],
}

/// GPU `counters[slot] += 1`.
pub fn counter_increment(gpu: &Gpu, counters: &GpuTensor, slot: u32) -> Result<Dispatch> {
    crate::kernels::check_counter_slot("optim/counter_increment", counters, slot)?;
    let kernel = gpu.kernel("optim/counter_increment", &[])?;
    gpu.dispatch(&kernel, &CounterParams { slot, _pad: [0; 3] }, &[counters], [1, 1, 1])
}

/// Most counters one `optim/counter_increment_many` dispatch bumps.
pub const COUNTER_INCREMENT_MAX: usize = 16;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct CounterManyParams {
    count: u32,
    _pad: [u32; 3],
    slots: [u32; COUNTER_INCREMENT_MAX],
}

/// Adds one to each counter in `slots` (up to [`COUNTER_INCREMENT_MAX`]) in one dispatch.
pub fn counter_increment_many(gpu: &Gpu, counters: &GpuTensor, slots: &[u32]) -> Result<Dispatch> {
    if slots.is_empty() || slots.len() > COUNTER_INCREMENT_MAX {
        return Err(shape_error(
            "optim/counter_increment_many",
            format!("1 to {COUNTER_INCREMENT_MAX} slots"),
            format!("{slots:?}"),
        ));
    }
    for &slot in slots {
        crate::kernels::check_counter_slot("optim/counter_increment_many", counters, slot)?;
    }
    let mut params = CounterManyParams { count: slots.len() as u32, _pad: [0; 3], slots: [0; COUNTER_INCREMENT_MAX] };
    params.slots[..slots.len()].copy_from_slice(slots);
    let kernel = gpu.kernel("optim/counter_increment_many", &[])?;
    gpu.dispatch(&kernel, &params, &[counters], [1, 1, 1])
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct PolyakParams {
    len: u32,
    tau: f32,
    _pad: [u32; 2],
}

/// GPU soft target update `target = (1 - tau) target + tau source`.
pub fn polyak(gpu: &Gpu, source: &GpuTensor, target: &GpuTensor, tau: f32) -> Result<Dispatch> {
    if source.len != target.len || !(0.0..=1.0).contains(&tau) {
        return Err(shape_error(
            "optim/polyak",
            "source and target must match and tau be in [0, 1]",
            format!("{} {} tau {tau}", source.len, target.len),
        ));
    }
    let kernel = gpu.kernel("optim/polyak", &[])?;
    gpu.dispatch(
        &kernel,
        &PolyakParams { len: target.len as u32, tau, _pad: [0; 2] },
        &[source, target],
        gpu.grid_1d(target.len, kernel.reflection.workgroup_size[0]),
    )
}

/// CPU twins.
pub mod cpu {
    use super::*;

    /// Twin of `optim/polyak`.
    pub fn polyak(source: &[f32], target: &mut [f32], tau: f32) {
        for (t, &s) in target.iter_mut().zip(source) {
            *t = (1.0 - tau) * *t + tau * s;
        }
    }

    /// One Adam step at time `t` (1-based).
    pub fn adam(t: u32, grad: &[f32], param: &mut [f32], m: &mut [f32], v: &mut [f32], cfg: AdamConfig) {
        use rayon::prelude::*;
        let t = t.max(1) as f32;
        let bc1 = one_minus_pow(ln(cfg.beta1), t);
        let bc2 = one_minus_pow(ln(cfg.beta2), t);
        // Zipped slices (no bounds checks) so the loop vectorises; large sets split across threads.
        let update = |(((p, m), v), &g): (((&mut f32, &mut f32), &mut f32), &f32)| {
            *m = cfg.beta1 * *m + (1.0 - cfg.beta1) * g;
            *v = cfg.beta2 * *v + (1.0 - cfg.beta2) * g * g;
            *p -= cfg.lr * (*m / bc1) / ((*v / bc2).sqrt() + cfg.eps);
        };
        const CHUNK: usize = 1 << 15;
        if param.len() <= CHUNK {
            param.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(grad).for_each(update);
            return;
        }
        param
            .par_chunks_mut(CHUNK)
            .zip(m.par_chunks_mut(CHUNK))
            .zip(v.par_chunks_mut(CHUNK))
            .zip(grad.par_chunks(CHUNK))
            .for_each(|(((p, m), v), g)| {
                p.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(g).for_each(update);
            });
    }
}
