//! Reductions and fills, all deterministic (fixed summation order, no float
//! atomics): `reduce/fill` (`out = value`, gradient zeroing), `reduce/sum_rows`
//! (column sums over a batch, bias gradients, means with `scale = 1/rows`) and
//! `reduce/sum_all` (one workgroup tree reduction to a scalar).

use crate::error::{Result, shape_error};
use crate::gpu::shader::WORKGROUP_SIZE;
use crate::gpu::{Dispatch, Gpu, GpuTensor};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct FillParams {
    len: u32,
    value: f32,
    _pad: [u32; 2],
}

/// GPU `out[..] = value`.
pub fn fill(gpu: &Gpu, out: &GpuTensor, value: f32) -> Result<Dispatch> {
    let kernel = gpu.kernel("reduce/fill", &[])?;
    let params = FillParams { len: out.len as u32, value, _pad: [0; 2] };
    gpu.dispatch(&kernel, &params, &[out], gpu.grid_1d(out.len, kernel.reflection.workgroup_size[0]))
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct SumRowsParams {
    rows: u32,
    cols: u32,
    scale: f32,
    accumulate: u32,
}

/// GPU `out[n] (+)= scale * sum_r x[r, n]` for `x[rows, cols]`.
pub fn sum_rows(
    gpu: &Gpu,
    x: &GpuTensor,
    out: &GpuTensor,
    rows: usize,
    cols: usize,
    scale: f32,
    accumulate: bool,
) -> Result<Dispatch> {
    if rows == 0 || cols == 0 || x.len != rows * cols || out.len != cols {
        return Err(shape_error(
            "reduce/sum_rows",
            "x must be [rows, cols] and out [cols], non-empty",
            format!("rows {rows}, cols {cols}, x {}, out {}", x.len, out.len),
        ));
    }
    let kernel = gpu.kernel("reduce/sum_rows", &[("WG", "64".into())])?;
    let params = SumRowsParams { rows: rows as u32, cols: cols as u32, scale, accumulate: accumulate as u32 };
    gpu.dispatch(&kernel, &params, &[x, out], [cols.div_ceil(64) as u32, 1, 1])
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct SumAllParams {
    len: u32,
    scale: f32,
    accumulate: u32,
    _pad: u32,
}

/// GPU `out[0] (+)= scale * sum_i x[i]`.
pub fn sum_all(gpu: &Gpu, x: &GpuTensor, out: &GpuTensor, scale: f32, accumulate: bool) -> Result<Dispatch> {
    if out.len != 1 {
        return Err(shape_error("reduce/sum_all", "out must hold one value", format!("x {}, out {}", x.len, out.len)));
    }
    let kernel = gpu.kernel("reduce/sum_all", &[])?;
    let params = SumAllParams { len: x.len as u32, scale, accumulate: accumulate as u32, _pad: 0 };
    gpu.dispatch(&kernel, &params, &[x, out], [1, 1, 1])
}

/// CPU twins.
pub mod cpu {
    use super::WORKGROUP_SIZE;

    pub fn fill(out: &mut [f32], value: f32) {
        out.fill(value);
    }

    pub fn sum_rows(x: &[f32], out: &mut [f32], rows: usize, cols: usize, scale: f32, accumulate: bool) {
        // Row by row, so the adds vectorise across columns; each column is
        // still summed in row order.
        let mut acc = vec![0.0f32; cols];
        for row in x.chunks_exact(cols).take(rows) {
            for (a, &v) in acc.iter_mut().zip(row) {
                *a += v;
            }
        }
        for (o, a) in out.iter_mut().zip(acc) {
            let v = scale * a;
            *o = if accumulate { *o + v } else { v };
        }
    }

    /// Same order as the GPU: strided partial sums, then a pairwise tree, so
    /// the two agree to the last bit on the same inputs.
    pub fn sum_all(x: &[f32], scale: f32) -> f32 {
        scale * tree_sum(x)
    }

    /// Sum in the order of the one-workgroup GPU reductions.
    pub fn tree_sum(x: &[f32]) -> f32 {
        tree_sum_of(x.len(), |i| x[i])
    }

    pub(crate) fn tree_sum_of(len: usize, term: impl Fn(usize) -> f32) -> f32 {
        let wg = WORKGROUP_SIZE as usize;
        let mut partial = vec![0.0f32; wg];
        for (lid, p) in partial.iter_mut().enumerate() {
            let mut i = lid;
            while i < len {
                *p += term(i);
                i += wg;
            }
        }
        let mut stride = wg / 2;
        while stride > 0 {
            for lid in 0..stride {
                partial[lid] += partial[lid + stride];
            }
            stride /= 2;
        }
        partial[0]
    }
}
