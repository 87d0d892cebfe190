//! One LSTM layer, a time step at a time (VDFP's `vdfp.representation =
//! "lstm"` ablation: one layer of 100 units in place of the convolutions
//! and max-pool):
//! - `lstm/cell_forward`: the gates, cell and hidden state of step t from the
//!   input projection of every step (`x W_x + b`, one dense matmul over all
//!   steps) and this step's recurrent projection (`h_{t-1} W_h`);
//! - `lstm/cell_backward`: back through step t to the gates' pre-activations
//!   (per step, and into the all-steps gradient the input weights need) and
//!   to the previous cell state;
//! - `lstm/select_last` and `lstm/inject_grad`: the layer's output at each
//!   row's true last step (windows end early at an episode's end, zero
//!   padded after; the authors' `dynamic_rnn` stops at each sequence's
//!   length), and its gradient entering there. An LSTM is causal, so the
//!   padding after a row's last step changes neither its output nor its
//!   gradients.
//!
//! The matmuls around them are `linear/matmul`; the forward and backward
//! through time are lists of these ops (see `algo::vdfp_model`). Gates are
//! ordered i, f, g, o; the forget gate gets a constant bias (TensorFlow's
//! `forget_bias`, 1.0).

use crate::error::{Result, shape_error};
use crate::gpu::{Dispatch, Gpu, GpuTensor};

/// Which step of which layer shape an op is about.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LstmStep {
    pub batch: usize,
    pub hidden: usize,
    /// Steps of the sequence (the stride of the all-steps tensors).
    pub steps: usize,
    pub t: usize,
}

impl LstmStep {
    fn check(
        &self,
        kernel: &'static str,
        all_steps: &[&GpuTensor],
        per_step: &[&GpuTensor],
        per_unit: &[&GpuTensor],
    ) -> Result<()> {
        let (b, h, n) = (self.batch, self.hidden, self.steps);
        let ok = b > 0
            && h > 0
            && self.t < n
            && all_steps.iter().all(|x| x.len == b * n * 4 * h)
            && per_step.iter().all(|x| x.len == b * 4 * h)
            && per_unit.iter().all(|x| x.len == b * h);
        if !ok {
            return Err(shape_error(
                kernel,
                "all-steps tensors are [batch * steps, 4 hidden], gate tensors [batch, 4 hidden], states [batch, hidden], and t < steps",
                format!("{self:?}"),
            ));
        }
        Ok(())
    }
}

/// A layer's sequences with true lengths: each row's window has `lengths[b]`
/// valid steps of `window`, and the layer's `steps` cover the window in equal
/// parts. Step t's states start at `t * stride` of the all-steps tensor
/// (`stride` >= batch * hidden, so that each step's view stays aligned).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LstmLengths {
    pub batch: usize,
    pub hidden: usize,
    pub steps: usize,
    pub window: usize,
    pub stride: usize,
}

impl LstmLengths {
    /// The step holding the last of `len` valid window steps (step 0 for an empty window).
    pub fn last_step(&self, len: u32) -> usize {
        (len as usize * self.steps).div_ceil(self.window).clamp(1, self.steps) - 1
    }

    fn check(&self, kernel: &'static str, h_all: usize, lengths: usize, per_row: &[&GpuTensor]) -> Result<()> {
        let (b, h, n) = (self.batch, self.hidden, self.steps);
        let ok = b > 0
            && h > 0
            && n > 0
            && self.window > 0
            && self.stride >= b * h
            && h_all == (n - 1) * self.stride + b * h
            && lengths == b
            && per_row.iter().all(|x| x.len == b * h);
        if !ok {
            return Err(shape_error(
                kernel,
                "h_all holds steps of [batch, hidden] every `stride`, lengths is [batch] (u32), the rest [batch, hidden]",
                format!("{self:?}"),
            ));
        }
        Ok(())
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct LengthParams {
    batch: u32,
    hidden: u32,
    steps: u32,
    window: u32,
    t: u32,
    accumulate: u32,
    stride: u32,
    _pad: u32,
}

impl LengthParams {
    fn new(shape: LstmLengths, t: usize, accumulate: bool) -> Self {
        LengthParams {
            batch: shape.batch as u32,
            hidden: shape.hidden as u32,
            steps: shape.steps as u32,
            window: shape.window as u32,
            t: t as u32,
            accumulate: accumulate as u32,
            stride: shape.stride as u32,
            _pad: 0,
        }
    }
}

/// GPU: `out` = every row's hidden state at its true last step.
pub fn select_last(
    gpu: &Gpu,
    h_all: &GpuTensor,
    lengths: &GpuTensor,
    out: &GpuTensor,
    shape: LstmLengths,
) -> Result<Dispatch> {
    shape.check("lstm/select_last", h_all.len, lengths.len, &[out])?;
    let kernel = gpu.kernel("lstm/select_last", &[])?;
    let params = LengthParams::new(shape, 0, false);
    let grid = gpu.grid_1d(shape.batch * shape.hidden, kernel.reflection.workgroup_size[0]);
    gpu.dispatch(&kernel, &params, &[h_all, lengths, out], grid)
}

/// GPU: `dh` = (or += with `accumulate`) `d_out` in the rows whose last step is `t`, 0 elsewhere.
pub fn inject_grad(
    gpu: &Gpu,
    d_out: &GpuTensor,
    lengths: &GpuTensor,
    dh: &GpuTensor,
    shape: LstmLengths,
    t: usize,
    accumulate: bool,
) -> Result<Dispatch> {
    let all_steps = (shape.steps - 1) * shape.stride + shape.batch * shape.hidden;
    shape.check("lstm/inject_grad", all_steps, lengths.len, &[d_out, dh])?;
    if t >= shape.steps {
        return Err(shape_error("lstm/inject_grad", "t < steps", format!("t {t}, {shape:?}")));
    }
    let kernel = gpu.kernel("lstm/inject_grad", &[])?;
    let params = LengthParams::new(shape, t, accumulate);
    let grid = gpu.grid_1d(shape.batch * shape.hidden, kernel.reflection.workgroup_size[0]);
    gpu.dispatch(&kernel, &params, &[d_out, lengths, dh], grid)
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ForwardParams {
    batch: u32,
    hidden: u32,
    steps: u32,
    t: u32,
    forget_bias: f32,
    _pad: [u32; 3],
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct BackwardParams {
    batch: u32,
    hidden: u32,
    steps: u32,
    t: u32,
}

/// GPU forward of step `step.t`: writes the gate activations, `c` and `h`.
#[allow(clippy::too_many_arguments)]
pub fn cell_forward(
    gpu: &Gpu,
    pre_x: &GpuTensor,
    hw: &GpuTensor,
    c_prev: &GpuTensor,
    gates: &GpuTensor,
    c: &GpuTensor,
    h: &GpuTensor,
    step: LstmStep,
    forget_bias: f32,
) -> Result<Dispatch> {
    step.check("lstm/cell_forward", &[pre_x], &[hw, gates], &[c_prev, c, h])?;
    let kernel = gpu.kernel("lstm/cell_forward", &[])?;
    let params = ForwardParams {
        batch: step.batch as u32,
        hidden: step.hidden as u32,
        steps: step.steps as u32,
        t: step.t as u32,
        forget_bias,
        _pad: [0; 3],
    };
    gpu.dispatch(
        &kernel,
        &params,
        &[pre_x, hw, c_prev, gates, c, h],
        gpu.grid_1d(step.batch * step.hidden, kernel.reflection.workgroup_size[0]),
    )
}

/// GPU backward of step `step.t`: writes `dgates`, row block t of `dgates_all`, and `dc_prev`.
#[allow(clippy::too_many_arguments)]
pub fn cell_backward(
    gpu: &Gpu,
    gates: &GpuTensor,
    c_prev: &GpuTensor,
    c: &GpuTensor,
    dh: &GpuTensor,
    dc_next: &GpuTensor,
    dgates: &GpuTensor,
    dgates_all: &GpuTensor,
    dc_prev: &GpuTensor,
    step: LstmStep,
) -> Result<Dispatch> {
    step.check("lstm/cell_backward", &[dgates_all], &[gates, dgates], &[c_prev, c, dh, dc_next, dc_prev])?;
    let kernel = gpu.kernel("lstm/cell_backward", &[])?;
    let params = BackwardParams {
        batch: step.batch as u32,
        hidden: step.hidden as u32,
        steps: step.steps as u32,
        t: step.t as u32,
    };
    gpu.dispatch(
        &kernel,
        &params,
        &[gates, c_prev, c, dh, dc_next, dgates, dgates_all, dc_prev],
        gpu.grid_1d(step.batch * step.hidden, kernel.reflection.workgroup_size[0]),
    )
}

/// CPU twins.
pub mod cpu {
    use super::{LstmLengths, LstmStep};

    pub fn select_last(h_all: &[f32], lengths: &[u32], out: &mut [f32], shape: LstmLengths) {
        let hid = shape.hidden;
        for (b, &len) in lengths.iter().enumerate().take(shape.batch) {
            let from = shape.last_step(len) * shape.stride + b * hid;
            out[b * hid..(b + 1) * hid].copy_from_slice(&h_all[from..from + hid]);
        }
    }

    pub fn inject_grad(d_out: &[f32], lengths: &[u32], dh: &mut [f32], shape: LstmLengths, t: usize, accumulate: bool) {
        let hid = shape.hidden;
        for (b, &len) in lengths.iter().enumerate().take(shape.batch) {
            let here = shape.last_step(len) == t;
            for k in b * hid..(b + 1) * hid {
                let v = if here { d_out[k] } else { 0.0 };
                dh[k] = if accumulate { dh[k] + v } else { v };
            }
        }
    }

    use crate::kernels::math::{sigmoid, tanh};
    use crate::kernels::simd::simd_twin;

    /// One row of a gate tensor (`4 hidden` values) as its i, f, g and o parts.
    #[inline(always)]
    fn by_gate(row: &mut [f32], hid: usize) -> [&mut [f32]; 4] {
        let (i, rest) = row.split_at_mut(hid);
        let (f, rest) = rest.split_at_mut(hid);
        let (g, o) = rest.split_at_mut(hid);
        [i, f, g, &mut o[..hid]]
    }

    simd_twin! {
        /// Forward of step `step.t`; each row is sliced by gate (i, f, g, o)
        /// so that the loop over the units vectorises.
        #[allow(clippy::too_many_arguments)]
        pub fn cell_forward(
            pre_x: &[f32],
            hw: &[f32],
            c_prev: &[f32],
            gates: &mut [f32],
            c: &mut [f32],
            h: &mut [f32],
            step: LstmStep,
            forget_bias: f32,
        ) {
            let hid = step.hidden;
            for b in 0..step.batch {
                let (xb, hb, sb) = ((b * step.steps + step.t) * 4 * hid, b * 4 * hid, b * hid);
                let zx = &pre_x[xb..xb + 4 * hid];
                let zh = &hw[hb..hb + 4 * hid];
                let [gi, gf, gg, go] = by_gate(&mut gates[hb..hb + 4 * hid], hid);
                let (c_prev, c, h) = (&c_prev[sb..sb + hid], &mut c[sb..sb + hid], &mut h[sb..sb + hid]);
                for k in 0..hid {
                    let i = sigmoid(zx[k] + zh[k]);
                    let f = sigmoid(zx[hid + k] + zh[hid + k] + forget_bias);
                    let g = tanh((zx[2 * hid + k] + zh[2 * hid + k]).clamp(-20.0, 20.0));
                    let o = sigmoid(zx[3 * hid + k] + zh[3 * hid + k]);
                    let cell = f * c_prev[k] + i * g;
                    (gi[k], gf[k], gg[k], go[k]) = (i, f, g, o);
                    c[k] = cell;
                    h[k] = o * tanh(cell.clamp(-20.0, 20.0));
                }
            }
        }
    }

    simd_twin! {
        /// Backward of step `step.t`, sliced as [`cell_forward`] is.
        #[allow(clippy::too_many_arguments)]
        pub fn cell_backward(
            gates: &[f32],
            c_prev: &[f32],
            c: &[f32],
            dh: &[f32],
            dc_next: &[f32],
            dgates: &mut [f32],
            dgates_all: &mut [f32],
            dc_prev: &mut [f32],
            step: LstmStep,
        ) {
            let hid = step.hidden;
            for b in 0..step.batch {
                let (hb, ab, sb) = (b * 4 * hid, (b * step.steps + step.t) * 4 * hid, b * hid);
                let g4 = &gates[hb..hb + 4 * hid];
                let (c_prev, c, dh, dc_next) =
                    (&c_prev[sb..sb + hid], &c[sb..sb + hid], &dh[sb..sb + hid], &dc_next[sb..sb + hid]);
                let dc_prev = &mut dc_prev[sb..sb + hid];
                let [di, df, dg, d_o] = by_gate(&mut dgates[hb..hb + 4 * hid], hid);
                for k in 0..hid {
                    let (i, f, g, o) = (g4[k], g4[hid + k], g4[2 * hid + k], g4[3 * hid + k]);
                    let tc = tanh(c[k].clamp(-20.0, 20.0));
                    let dc = dc_next[k] + dh[k] * o * (1.0 - tc * tc);
                    dc_prev[k] = dc * f;
                    di[k] = dc * g * i * (1.0 - i);
                    df[k] = dc * c_prev[k] * f * (1.0 - f);
                    dg[k] = dc * i * (1.0 - g * g);
                    d_o[k] = dh[k] * tc * o * (1.0 - o);
                }
                // The same gradients into step t's rows of the all-steps tensor.
                dgates_all[ab..ab + 4 * hid].copy_from_slice(&dgates[hb..hb + 4 * hid]);
            }
        }
    }
}
