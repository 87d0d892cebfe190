//! `replay/gather_windows`: a batch of VDFP's trajectory windows gathered on
//! the device from the replay's ring of steps, so a training step uploads
//! two indices and a return per window instead of the windows themselves.

use crate::error::{Result, shape_error};
use crate::gpu::{Dispatch, Gpu, GpuTensor};

/// The shapes of a gather.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct GatherShape {
    pub batch: usize,
    pub window: usize,
    /// Values per step: `obs + act`.
    pub features: usize,
    pub obs: usize,
    /// Steps in the ring.
    pub ring: usize,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    batch: u32,
    window: u32,
    features: u32,
    obs: u32,
    ring: u32,
    _pad: [u32; 3],
}

/// GPU gather of `shape.batch` windows.
#[allow(clippy::too_many_arguments)]
pub fn gather_windows(
    gpu: &Gpu,
    steps: &GpuTensor,
    starts: &GpuTensor,
    lengths: &GpuTensor,
    windows: &GpuTensor,
    conditions: &GpuTensor,
    states: &GpuTensor,
    shape: GatherShape,
) -> Result<Dispatch> {
    let GatherShape { batch, window, features, obs, ring } = shape;
    let ok = batch > 0
        && ring > 0
        && obs <= features
        && steps.len == ring * features
        && starts.len == batch
        && lengths.len == batch
        && windows.len == batch * window * features
        && conditions.len == batch * features
        && states.len == batch * obs;
    if !ok {
        return Err(shape_error(
            "replay/gather_windows",
            "steps [ring, features], starts and lengths [batch], windows [batch, window, features], conditions [batch, features], states [batch, obs]",
            format!("{shape:?}, steps {}", steps.len),
        ));
    }
    let kernel = gpu.kernel("replay/gather_windows", &[])?;
    let params = Params {
        batch: batch as u32,
        window: window as u32,
        features: features as u32,
        obs: obs as u32,
        ring: ring as u32,
        _pad: [0; 3],
    };
    gpu.dispatch(
        &kernel,
        &params,
        &[steps, starts, lengths, windows, conditions, states],
        gpu.grid_1d(batch * window * features, kernel.reflection.workgroup_size[0]),
    )
}

/// CPU twin.
pub mod cpu {
    use super::GatherShape;

    pub fn gather_windows(
        steps: &[f32],
        starts: &[u32],
        lengths: &[u32],
        windows: &mut [f32],
        conditions: &mut [f32],
        states: &mut [f32],
        shape: GatherShape,
    ) {
        let GatherShape { batch, window, features, obs, ring } = shape;
        for b in 0..batch {
            for j in 0..window {
                let dst = &mut windows[(b * window + j) * features..(b * window + j + 1) * features];
                if j < lengths[b] as usize {
                    let t = (starts[b] as usize + j) % ring;
                    dst.copy_from_slice(&steps[t * features..(t + 1) * features]);
                } else {
                    dst.fill(0.0);
                }
            }
            let first = &windows[b * window * features..b * window * features + features];
            conditions[b * features..(b + 1) * features].copy_from_slice(first);
            states[b * obs..(b + 1) * obs].copy_from_slice(&first[..obs]);
        }
    }
}
