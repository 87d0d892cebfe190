//! Elementwise kernels of VDFP's layers:
//! - highway gate `y = s relu(h) + (1 - s) x`, `s = sigmoid(h)` (`h` from a dense layer);
//! - pairwise-product conditioning `out = sigmoid(a) relu(b)` (`a`, `b` from dense layers);
//! - column copies (concatenation and its backward, splitting);
//! - inverted dropout with the counter-based RNG (its own backward).

use crate::error::{Result, shape_error};
use crate::gpu::{Dispatch, Gpu, GpuTensor};
use crate::kernels::rng::{self, RngKey};
use bytemuck::Zeroable;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct LenParams {
    len: u32,
    _pad: [u32; 3],
}

/// A dispatch of an elementwise kernel whose buffers all have the same length.
fn same_len(gpu: &Gpu, name: &'static str, buffers: &[&GpuTensor]) -> Result<Dispatch> {
    let len = buffers[0].len;
    if buffers.iter().any(|t| t.len != len) {
        let lens: Vec<_> = buffers.iter().map(|t| t.len).collect();
        return Err(shape_error(name, "all buffers must have the same length", format!("{lens:?}")));
    }
    let kernel = gpu.kernel(name, &[])?;
    gpu.dispatch(
        &kernel,
        &LenParams { len: len as u32, _pad: [0; 3] },
        buffers,
        gpu.grid_1d(len, kernel.reflection.workgroup_size[0]),
    )
}

/// GPU highway forward.
pub fn highway_forward(gpu: &Gpu, h: &GpuTensor, x: &GpuTensor, y: &GpuTensor) -> Result<Dispatch> {
    same_len(gpu, "elementwise/highway_forward", &[h, x, y])
}

/// GPU highway backward: `dh`, and the direct part of `dx` (overwritten).
pub fn highway_backward(
    gpu: &Gpu,
    h: &GpuTensor,
    x: &GpuTensor,
    dy: &GpuTensor,
    dh: &GpuTensor,
    dx: &GpuTensor,
) -> Result<Dispatch> {
    same_len(gpu, "elementwise/highway_backward", &[h, x, dy, dh, dx])
}

/// GPU pairwise product forward.
pub fn pairwise_forward(gpu: &Gpu, a: &GpuTensor, b: &GpuTensor, out: &GpuTensor) -> Result<Dispatch> {
    same_len(gpu, "elementwise/pairwise_forward", &[a, b, out])
}

/// GPU pairwise product backward.
pub fn pairwise_backward(
    gpu: &Gpu,
    a: &GpuTensor,
    b: &GpuTensor,
    dout: &GpuTensor,
    da: &GpuTensor,
    db: &GpuTensor,
) -> Result<Dispatch> {
    same_len(gpu, "elementwise/pairwise_backward", &[a, b, dout, da, db])
}

/// A block of columns of a row-major matrix: `rows` rows of `stride` values,
/// columns `offset .. offset + cols`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Cols {
    pub stride: usize,
    pub offset: usize,
}

/// Shape of a column copy.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CopyCols {
    pub rows: usize,
    pub cols: usize,
    pub src: Cols,
    pub dst: Cols,
    pub accumulate: bool,
}

impl CopyCols {
    /// `cols` columns of `rows` rows, from the source's column `src.1` (rows
    /// `src.0` wide) to the destination's column `dst.1` (rows `dst.0` wide).
    pub fn block(rows: usize, cols: usize, src: (usize, usize), dst: (usize, usize)) -> Self {
        CopyCols {
            rows,
            cols,
            src: Cols { stride: src.0, offset: src.1 },
            dst: Cols { stride: dst.0, offset: dst.1 },
            accumulate: false,
        }
    }

    /// A plain copy of all `len` values.
    pub fn all(len: usize) -> Self {
        CopyCols {
            rows: 1,
            cols: len,
            src: Cols { stride: len, offset: 0 },
            dst: Cols { stride: len, offset: 0 },
            accumulate: false,
        }
    }

    fn validate(&self, src_len: usize, dst_len: usize) -> Result<()> {
        let ok = self.rows > 0
            && self.cols > 0
            && self.src.offset + self.cols <= self.src.stride
            && self.dst.offset + self.cols <= self.dst.stride
            && src_len == self.rows * self.src.stride
            && dst_len == self.rows * self.dst.stride;
        if !ok {
            return Err(shape_error(
                "elementwise/copy_cols",
                "column block does not fit the matrices",
                format!("{self:?}, src {src_len}, dst {dst_len}"),
            ));
        }
        Ok(())
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct CopyParams {
    rows: u32,
    cols: u32,
    src_stride: u32,
    src_offset: u32,
    dst_stride: u32,
    dst_offset: u32,
    accumulate: u32,
    _pad: u32,
}

impl CopyParams {
    fn of(shape: &CopyCols) -> Self {
        CopyParams {
            rows: shape.rows as u32,
            cols: shape.cols as u32,
            src_stride: shape.src.stride as u32,
            src_offset: shape.src.offset as u32,
            dst_stride: shape.dst.stride as u32,
            dst_offset: shape.dst.offset as u32,
            accumulate: shape.accumulate as u32,
            _pad: 0,
        }
    }
}

/// GPU column copy.
pub fn copy_cols(gpu: &Gpu, src: &GpuTensor, dst: &GpuTensor, shape: CopyCols) -> Result<Dispatch> {
    shape.validate(src.len, dst.len)?;
    let kernel = gpu.kernel("elementwise/copy_cols", &[])?;
    let params = CopyParams::of(&shape);
    gpu.dispatch(
        &kernel,
        &params,
        &[src, dst],
        gpu.grid_1d(shape.rows * shape.cols, kernel.reflection.workgroup_size[0]),
    )
}

/// GPU `dst = src` over u32 tensors of one length.
pub fn copy_u32(gpu: &Gpu, src: &GpuTensor, dst: &GpuTensor) -> Result<Dispatch> {
    same_len(gpu, "elementwise/copy_u32", &[src, dst])
}

/// Most copies one `elementwise/copy_cols_many` dispatch makes.
pub const COPY_COLS_MAX: usize = 4;

/// One copy of `copy_cols_many`: its shape as `copy_cols` takes it (first:
/// a uniform's nested struct starts on 16 bytes) and its first flattened index.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct CopyEntry {
    shape: CopyParams,
    first: u32,
    _pad: [u32; 3],
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct CopyManyParams {
    count: u32,
    total: u32,
    _pad: [u32; 2],
    copies: [CopyEntry; COPY_COLS_MAX],
}

/// Independent column copies in one dispatch: each is (source, destination, shape).
pub fn copy_cols_many(gpu: &Gpu, copies: &[(&GpuTensor, &GpuTensor, CopyCols)]) -> Result<Dispatch> {
    if copies.is_empty() || copies.len() > COPY_COLS_MAX {
        return Err(shape_error(
            "elementwise/copy_cols_many",
            format!("1 to {COPY_COLS_MAX} copies"),
            copies.len().to_string(),
        ));
    }
    let mut entries = [CopyEntry::zeroed(); COPY_COLS_MAX];
    let mut total = 0usize;
    for (entry, &(src, dst, shape)) in entries.iter_mut().zip(copies) {
        shape.validate(src.len, dst.len)?;
        *entry = CopyEntry { shape: CopyParams::of(&shape), first: total as u32, _pad: [0; 3] };
        total += shape.rows * shape.cols;
    }
    let params = CopyManyParams { count: copies.len() as u32, total: total as u32, _pad: [0; 2], copies: entries };
    let kernel = gpu.kernel("elementwise/copy_cols_many", &[])?;
    // Unused slots bind the first copy's tensors again; no invocation reaches them.
    let buffers: Vec<&GpuTensor> =
        (0..COPY_COLS_MAX).map(|i| copies.get(i).unwrap_or(&copies[0])).flat_map(|c| [c.0, c.1]).collect();
    gpu.dispatch(&kernel, &params, &buffers, gpu.grid_1d(total, kernel.reflection.workgroup_size[0]))
}

/// Dispatches that concatenate `parts` (each `[rows, width_i]`) into `dst[rows, sum width_i]`.
pub fn concat(gpu: &Gpu, parts: &[&GpuTensor], dst: &GpuTensor, rows: usize) -> Result<Vec<Dispatch>> {
    let widths: Vec<usize> = parts.iter().map(|p| p.len.checked_div(rows).unwrap_or(0)).collect();
    let total: usize = widths.iter().sum();
    let mut offset = 0;
    let mut out = Vec::with_capacity(parts.len());
    for (part, &w) in parts.iter().zip(&widths) {
        let shape = CopyCols {
            rows,
            cols: w,
            src: Cols { stride: w, offset: 0 },
            dst: Cols { stride: total, offset },
            accumulate: false,
        };
        out.push(copy_cols(gpu, part, dst, shape)?);
        offset += w;
    }
    Ok(out)
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct DropoutParams {
    len: u32,
    rate: f32,
    seed: u32,
    stream: u32,
    counter_slot: u32,
    _pad: [u32; 3],
}

/// GPU dropout (forward on activations, backward on their gradients: same key, same mask).
pub fn dropout(
    gpu: &Gpu,
    counters: &GpuTensor,
    x: &GpuTensor,
    out: &GpuTensor,
    rate: f32,
    key: RngKey,
) -> Result<Dispatch> {
    if x.len != out.len {
        return Err(shape_error("elementwise/dropout", "x and out differ in length", format!("{} {}", x.len, out.len)));
    }
    if !(0.0..1.0).contains(&rate) {
        return Err(shape_error(
            "elementwise/dropout",
            format!("rate {rate} is outside [0, 1)"),
            format!("len {}", x.len),
        ));
    }
    crate::kernels::check_counter_slot("elementwise/dropout", counters, key.counter_slot)?;
    let kernel = gpu.kernel("elementwise/dropout", &[])?;
    let params = DropoutParams {
        len: x.len as u32,
        rate,
        seed: key.seed,
        stream: key.stream,
        counter_slot: key.counter_slot,
        _pad: [0; 3],
    };
    gpu.dispatch(&kernel, &params, &[counters, x, out], gpu.grid_1d(x.len, kernel.reflection.workgroup_size[0]))
}

use super::math::sigmoid;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct BinaryParams {
    len: u32,
    lo: f32,
    hi: f32,
    _pad: u32,
}

fn check_binary(kernel: &'static str, a: &GpuTensor, b: &GpuTensor, out: &GpuTensor) -> Result<()> {
    if a.len != b.len || a.len != out.len {
        return Err(shape_error(kernel, "a, b and out differ in length", format!("{} {} {}", a.len, b.len, out.len)));
    }
    Ok(())
}

/// GPU `out = min(a, b)`.
pub fn minimum(gpu: &Gpu, a: &GpuTensor, b: &GpuTensor, out: &GpuTensor) -> Result<Dispatch> {
    check_binary("elementwise/minimum", a, b, out)?;
    let kernel = gpu.kernel("elementwise/minimum", &[])?;
    gpu.dispatch(
        &kernel,
        &BinaryParams { len: a.len as u32, lo: 0.0, hi: 0.0, _pad: 0 },
        &[a, b, out],
        gpu.grid_1d(a.len, kernel.reflection.workgroup_size[0]),
    )
}

/// GPU `out = clamp(a + b, lo, hi)`.
pub fn add_clamp(gpu: &Gpu, a: &GpuTensor, b: &GpuTensor, out: &GpuTensor, lo: f32, hi: f32) -> Result<Dispatch> {
    check_binary("elementwise/add_clamp", a, b, out)?;
    if !(lo <= hi) {
        return Err(shape_error(
            "elementwise/add_clamp",
            format!("needs lo <= hi, got {lo} > {hi}"),
            format!("len {}", a.len),
        ));
    }
    let kernel = gpu.kernel("elementwise/add_clamp", &[])?;
    gpu.dispatch(
        &kernel,
        &BinaryParams { len: a.len as u32, lo, hi, _pad: 0 },
        &[a, b, out],
        gpu.grid_1d(a.len, kernel.reflection.workgroup_size[0]),
    )
}

/// GPU gradient of `min(a, b)`: `dout` goes to the smaller input (`a` on ties).
pub fn minimum_backward(
    gpu: &Gpu,
    a: &GpuTensor,
    b: &GpuTensor,
    dout: &GpuTensor,
    da: &GpuTensor,
    db: &GpuTensor,
) -> Result<Dispatch> {
    check_binary("elementwise/minimum_backward", a, b, dout)?;
    check_binary("elementwise/minimum_backward", a, da, db)?;
    let kernel = gpu.kernel("elementwise/minimum_backward", &[])?;
    gpu.dispatch(
        &kernel,
        &BinaryParams { len: a.len as u32, lo: 0.0, hi: 0.0, _pad: 0 },
        &[a, b, dout, da, db],
        gpu.grid_1d(a.len, kernel.reflection.workgroup_size[0]),
    )
}

/// GPU `out = a + k * exp(log_s[0]) * b`, `log_s` a one-value device tensor.
pub fn add_exp_scaled(
    gpu: &Gpu,
    a: &GpuTensor,
    b: &GpuTensor,
    log_s: &GpuTensor,
    out: &GpuTensor,
    k: f32,
) -> Result<Dispatch> {
    check_binary("elementwise/add_exp_scaled", a, b, out)?;
    if log_s.len != 1 {
        return Err(shape_error(
            "elementwise/add_exp_scaled",
            "the log-scale tensor holds one value",
            format!("{}", log_s.len),
        ));
    }
    let kernel = gpu.kernel("elementwise/add_exp_scaled", &[])?;
    gpu.dispatch(
        &kernel,
        &BinaryParams { len: a.len as u32, lo: k /* the shader's k */, hi: 0.0, _pad: 0 },
        &[a, b, log_s, out],
        gpu.grid_1d(a.len, kernel.reflection.workgroup_size[0]),
    )
}

/// CPU twins.
pub mod cpu {
    use super::*;
    use crate::kernels::simd::simd_twin;

    simd_twin! {
        pub fn minimum(a: &[f32], b: &[f32], out: &mut [f32]) {
            for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
                *o = x.min(y);
            }
        }
    }

    simd_twin! {
        pub fn minimum_backward(a: &[f32], b: &[f32], dout: &[f32], da: &mut [f32], db: &mut [f32]) {
            for i in 0..a.len() {
                let a_wins = a[i] <= b[i];
                da[i] = if a_wins { dout[i] } else { 0.0 };
                db[i] = if a_wins { 0.0 } else { dout[i] };
            }
        }
    }

    simd_twin! {
        pub fn add_exp_scaled(a: &[f32], b: &[f32], log_s: f32, out: &mut [f32], k: f32) {
            let s = libm::expf(log_s);
            for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
                *o = x + k * s * y;
            }
        }
    }

    simd_twin! {
        pub fn add_clamp(a: &[f32], b: &[f32], out: &mut [f32], lo: f32, hi: f32) {
            for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
                *o = (x + y).clamp(lo, hi);
            }
        }
    }

    simd_twin! {
        pub fn highway_forward(h: &[f32], x: &[f32], y: &mut [f32]) {
            for ((o, &hv), &xv) in y.iter_mut().zip(h).zip(x) {
                let s = sigmoid(hv);
                *o = s * hv.max(0.0) + (1.0 - s) * xv;
            }
        }
    }

    simd_twin! {
        pub fn highway_backward(h: &[f32], x: &[f32], dy: &[f32], dh: &mut [f32], dx: &mut [f32]) {
            for ((((&hv, &xv), &g), dh), dx) in h.iter().zip(x).zip(dy).zip(dh.iter_mut()).zip(dx.iter_mut()) {
                let s = sigmoid(hv);
                let relu_d = if hv > 0.0 { s } else { 0.0 };
                *dh = g * (s * (1.0 - s) * (hv.max(0.0) - xv) + relu_d);
                *dx = g * (1.0 - s);
            }
        }
    }

    simd_twin! {
        pub fn pairwise_forward(a: &[f32], b: &[f32], out: &mut [f32]) {
            for ((o, &av), &bv) in out.iter_mut().zip(a).zip(b) {
                *o = bv.max(0.0) * sigmoid(av);
            }
        }
    }

    simd_twin! {
        pub fn pairwise_backward(a: &[f32], b: &[f32], dout: &[f32], da: &mut [f32], db: &mut [f32]) {
            for ((((&av, &bv), &g), da), db) in a.iter().zip(b).zip(dout).zip(da.iter_mut()).zip(db.iter_mut()) {
                let s = sigmoid(av);
                *da = g * bv.max(0.0) * s * (1.0 - s);
                *db = if bv > 0.0 { g * s } else { 0.0 };
            }
        }
    }

    pub fn copy_u32(src: &[u32], dst: &mut [u32]) -> Result<()> {
        if src.len() != dst.len() {
            return Err(shape_error(
                "elementwise/copy_u32",
                "tensors of one length",
                format!("{} -> {}", src.len(), dst.len()),
            ));
        }
        dst.copy_from_slice(src);
        Ok(())
    }

    pub fn copy_cols(src: &[f32], dst: &mut [f32], shape: CopyCols) -> Result<()> {
        shape.validate(src.len(), dst.len())?;
        for r in 0..shape.rows {
            for c in 0..shape.cols {
                let d = r * shape.dst.stride + shape.dst.offset + c;
                let v = src[r * shape.src.stride + shape.src.offset + c];
                dst[d] = if shape.accumulate { dst[d] + v } else { v };
            }
        }
        Ok(())
    }

    pub fn dropout(x: &[f32], out: &mut [f32], rate: f32, key: RngKey, counter: u32) {
        for (i, (o, &xv)) in out.iter_mut().zip(x).enumerate() {
            let u = rng::uniform(key.seed, key.stream, counter, i as u32);
            *o = if u >= rate { xv / (1.0 - rate) } else { 0.0 };
        }
    }
}
