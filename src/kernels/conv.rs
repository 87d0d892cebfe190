//! Multi-width 1-D convolution bank over a trajectory window, with ReLU and a
//! global max-pool over time (VDFP's trajectory representation).
//!
//! Input `x[B, T, F]`. Filter `f` has height `h_f` and spans all `F` features;
//! its weights are `h_f * F` contiguous values (PyTorch's `Conv2d(1, n, (h, F))`
//! weight, flattened), all filters concatenated in one buffer.
//!   `y[b, f] = max_t relu(bias[f] + sum_j w_f[j] x[b, t*F + j])`, `t in [0, T - h_f]`
//! and `argmax[b, f]` is kept for the backward pass.
//!
//! Windows longer than 64 first go through the aggregation layer: reshaping
//! `[B, L, F]` to `[B*64, (L/64)*F]` is a no-op on row-major memory (row
//! `b*64 + r` is time steps `r*L/64 .. (r+1)*L/64` of window `b`), so the
//! aggregation is just a dense layer over that view; see [`aggregation_view`].

use crate::error::{Result, shape_error};
use crate::gpu::{Dispatch, Gpu, GpuTensor};

/// Filter heights and counts of a bank over windows of `time` steps and `features` values.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConvBank {
    pub heights: Vec<usize>,
    pub counts: Vec<usize>,
    pub time: usize,
    pub features: usize,
}

impl ConvBank {
    /// The paper's bank: heights {1,2,4,8,16,32,64} with {20,20,10,10,5,5,5} filters.
    pub fn paper(features: usize) -> Self {
        ConvBank { heights: vec![1, 2, 4, 8, 16, 32, 64], counts: vec![20, 20, 10, 10, 5, 5, 5], time: 64, features }
    }

    /// Checks the bank is usable: every height fits in the window, nothing is empty.
    pub fn validate(&self) -> Result<()> {
        let shapes = || format!("{self:?}");
        if self.heights.len() != self.counts.len() || self.heights.is_empty() {
            return Err(shape_error("conv/conv_bank", "heights and counts must be non-empty and of equal length", shapes()));
        }
        if self.time == 0 || self.features == 0 || self.heights.contains(&0) || self.counts.contains(&0) {
            return Err(shape_error("conv/conv_bank", "zero-sized dimension", shapes()));
        }
        if let Some(h) = self.heights.iter().find(|&&h| h > self.time) {
            return Err(shape_error("conv/conv_bank", format!("filter height {h} is longer than the window"), shapes()));
        }
        Ok(())
    }

    /// Total number of filters (output width).
    pub fn filters(&self) -> usize {
        self.counts.iter().sum()
    }

    /// (height, weight offset) of every filter, in output order.
    pub fn table(&self) -> Vec<(usize, usize)> {
        let mut out = Vec::with_capacity(self.filters());
        let mut offset = 0;
        for (&h, &n) in self.heights.iter().zip(&self.counts) {
            for _ in 0..n {
                out.push((h, offset));
                offset += h * self.features;
            }
        }
        out
    }

    /// Total number of weights.
    pub fn weights(&self) -> usize {
        self.heights.iter().zip(&self.counts).map(|(h, n)| h * n).sum::<usize>() * self.features
    }

    /// Multiply-adds of one forward pass over `batch` windows, times two.
    pub fn flops(&self, batch: usize) -> f64 {
        let per: usize = self.heights.iter().zip(&self.counts).map(|(&h, &n)| n * (self.time - h + 1) * h * self.features).sum();
        2.0 * (batch * per) as f64
    }

    /// Checks buffer lengths for `batch` windows: x `[B, T, F]`, all weights,
    /// one bias per filter, y and argmax `[B, filters]`.
    pub fn check_lengths(&self, batch: usize, x: usize, w: usize, bias: usize, y: usize, argmax: usize) -> Result<()> {
        let nf = self.filters();
        if batch == 0 || x != batch * self.time * self.features || w != self.weights() || bias != nf || y != batch * nf || argmax != batch * nf {
            return Err(shape_error(
                "conv/conv_bank",
                "buffer lengths do not match the bank",
                format!("batch {batch}, time {}, features {}, filters {nf}, weights {}; x {x}, w {w}, bias {bias}, y {y}, argmax {argmax}", self.time, self.features, self.weights()),
            ));
        }
        Ok(())
    }

    fn table_u32(&self) -> Vec<u32> {
        self.table().into_iter().flat_map(|(h, o)| [h as u32, o as u32]).collect()
    }
}

/// Rows and width of the aggregation view of windows of length `window` (a
/// multiple of 64 above 64): `[B, L, F]` seen as `[B*64, (L/64)*F]`.
pub fn aggregation_view(batch: usize, window: usize, features: usize) -> Result<(usize, usize)> {
    if window <= 64 || !window.is_multiple_of(64) {
        return Err(shape_error("conv/aggregation", "the aggregation layer needs a window that is a multiple of 64 above 64", format!("window {window}")));
    }
    Ok((batch * 64, (window / 64) * features))
}

/// GPU buffers of one bank: its filter table lives on the device.
pub struct ConvBankGpu {
    pub bank: ConvBank,
    pub table: GpuTensor,
}

impl ConvBankGpu {
    pub fn new(gpu: &Gpu, bank: ConvBank) -> Result<Self> {
        bank.validate()?;
        let table = gpu.ctx.tensor_from_u32("conv bank table", &bank.table_u32())?;
        Ok(ConvBankGpu { bank, table })
    }

    fn params(&self, batch: usize) -> ConvParams {
        ConvParams { batch: batch as u32, time: self.bank.time as u32, features: self.bank.features as u32, filters: self.bank.filters() as u32 }
    }

    /// GPU forward: `y`, `argmax` from `x`.
    pub fn forward(&self, gpu: &Gpu, x: &GpuTensor, w: &GpuTensor, bias: &GpuTensor, y: &GpuTensor, argmax: &GpuTensor, batch: usize) -> Result<Dispatch> {
        self.bank.check_lengths(batch, x.len, w.len, bias.len, y.len, argmax.len)?;
        let kernel = gpu.kernel("conv/conv_bank_forward", &[("WG", "64".into())])?;
        let n = batch * self.bank.filters();
        gpu.dispatch(&kernel, &self.params(batch), &[x, w, bias, &self.table, y, argmax], gpu.grid_1d(n, 64))
    }

    /// GPU weight and bias gradients.
    #[allow(clippy::too_many_arguments)]
    pub fn backward_filter(
        &self,
        gpu: &Gpu,
        x: &GpuTensor,
        y: &GpuTensor,
        dy: &GpuTensor,
        argmax: &GpuTensor,
        dw: &GpuTensor,
        dbias: &GpuTensor,
        batch: usize,
    ) -> Result<Dispatch> {
        self.bank.check_lengths(batch, x.len, dw.len, dbias.len, y.len, argmax.len)?;
        if dy.len != y.len {
            return Err(shape_error("conv/conv_bank_backward_filter", "dy must match y", format!("dy {}, y {}", dy.len, y.len)));
        }
        let kernel = gpu.kernel("conv/conv_bank_backward_filter", &[])?;
        let p = self.params(batch);
        let weights = self.bank.weights();
        let params = FilterParams { batch: p.batch, time: p.time, features: p.features, filters: p.filters, weights: weights as u32, _pad: [0; 3] };
        let n = weights + self.bank.filters();
        gpu.dispatch(&kernel, &params, &[x, y, dy, argmax, &self.table, dw, dbias], gpu.grid_1d(n, kernel.reflection.workgroup_size[0]))
    }

    /// GPU input gradient.
    #[allow(clippy::too_many_arguments)]
    pub fn backward_input(
        &self,
        gpu: &Gpu,
        w: &GpuTensor,
        y: &GpuTensor,
        dy: &GpuTensor,
        argmax: &GpuTensor,
        dx: &GpuTensor,
        batch: usize,
    ) -> Result<Dispatch> {
        self.bank.check_lengths(batch, dx.len, w.len, self.bank.filters(), y.len, argmax.len)?;
        if dy.len != y.len {
            return Err(shape_error("conv/conv_bank_backward_input", "dy must match y", format!("dy {}, y {}", dy.len, y.len)));
        }
        let kernel = gpu.kernel("conv/conv_bank_backward_input", &[])?;
        gpu.dispatch(&kernel, &self.params(batch), &[w, y, dy, argmax, &self.table, dx], gpu.grid_1d(dx.len, kernel.reflection.workgroup_size[0]))
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ConvParams {
    batch: u32,
    time: u32,
    features: u32,
    filters: u32,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct FilterParams {
    batch: u32,
    time: u32,
    features: u32,
    filters: u32,
    weights: u32,
    _pad: [u32; 3],
}

/// CPU twins.
pub mod cpu {
    use super::*;
    use rayon::prelude::*;

    fn check(bank: &ConvBank, batch: usize, x: usize, w: usize, bias: usize, y: usize, argmax: usize) -> Result<()> {
        bank.validate()?;
        bank.check_lengths(batch, x, w, bias, y, argmax)
    }

    /// Twin of `conv/conv_bank_forward`. For each window and filter group the
    /// pre-activations are one GEMM: the window slices of height h form a
    /// `[T-h+1, h*F]` matrix with row stride F (overlapping rows, no copy), and
    /// the group's filters a `[h*F, n]` matrix.
    #[allow(clippy::too_many_arguments)]
    pub fn conv_bank_forward(bank: &ConvBank, x: &[f32], w: &[f32], bias: &[f32], y: &mut [f32], argmax: &mut [u32], batch: usize) -> Result<()> {
        check(bank, batch, x.len(), w.len(), bias.len(), y.len(), argmax.len())?;
        let (t_len, f_len, nf) = (bank.time, bank.features, bank.filters());
        // Windows are split into one chunk per thread. Within a chunk, a filter
        // group of small height h is one GEMM over all its windows at once: row
        // r of the product starts at time step r of the chunk (row stride F),
        // so rows b*T + t with t <= T - h are window b's positions and the
        // h - 1 rows per window that straddle two windows are computed and
        // ignored (at most 15/64 wasted for h <= 16). Taller filters have few
        // positions per window and run window by window.
        const FOLD_MAX_HEIGHT: usize = 16;
        let threads = rayon::current_num_threads().max(1);
        let per_chunk = batch.div_ceil(threads);
        let window = t_len * f_len;
        y.par_chunks_mut(per_chunk * nf).zip(argmax.par_chunks_mut(per_chunk * nf)).enumerate().for_each(|(c, (y_chunk, a_chunk))| {
            let first_window = c * per_chunk;
            let windows = y_chunk.len() / nf;
            let xc = &x[first_window * window..(first_window + windows) * window];
            let mut first_filter = 0;
            let mut w_off = 0;
            let mut z = Vec::new();
            for (&h, &n) in bank.heights.iter().zip(&bank.counts) {
                let positions = t_len - h + 1;
                let span = h * f_len;
                let fold = h <= FOLD_MAX_HEIGHT;
                // (first row of the product, rows) for each GEMM, and where window b's positions start in z.
                let gemms: Vec<(usize, usize)> = if fold { vec![(0, windows * t_len - (h - 1))] } else { (0..windows).map(|b| (b * t_len, positions)).collect() };
                let rows_total: usize = gemms.iter().map(|g| g.1).sum();
                z.clear();
                z.resize(rows_total * n, 0.0f32);
                let mut z_off = 0;
                for &(first_row, rows) in &gemms {
                    // SAFETY: row r reads r*F .. r*F + span; the last row read is
                    // first_row + rows - 1 <= windows*T - h, so it stays inside xc.
                    // Column j of the rhs is filter j's contiguous block inside w.
                    unsafe {
                        gemm::gemm(
                            rows, n, span,
                            z[z_off..].as_mut_ptr(), 1, n as isize, false,
                            xc[first_row * f_len..].as_ptr(), 1, f_len as isize,
                            w[w_off..].as_ptr(), span as isize, 1,
                            1.0, 1.0, false, false, false, gemm::Parallelism::None,
                        );
                    }
                    z_off += rows * n;
                }
                for b in 0..windows {
                    let z_row0 = if fold { b * t_len } else { b * positions };
                    for j in 0..n {
                        let mut best = f32::NEG_INFINITY;
                        let mut best_t = 0u32;
                        for t in 0..positions {
                            let v = z[(z_row0 + t) * n + j];
                            if v > best {
                                best = v;
                                best_t = t as u32;
                            }
                        }
                        let f = first_filter + j;
                        y_chunk[b * nf + f] = (best + bias[f]).max(0.0);
                        a_chunk[b * nf + f] = best_t;
                    }
                }
                first_filter += n;
                w_off += n * span;
            }
        });
        Ok(())
    }

    /// Twin of `conv/conv_bank_backward_filter`.
    #[allow(clippy::too_many_arguments)]
    pub fn conv_bank_backward_filter(
        bank: &ConvBank,
        x: &[f32],
        y: &[f32],
        dy: &[f32],
        argmax: &[u32],
        dw: &mut [f32],
        dbias: &mut [f32],
        batch: usize,
    ) -> Result<()> {
        check(bank, batch, x.len(), dw.len(), dbias.len(), y.len(), argmax.len())?;
        let (t_len, f_len, nf) = (bank.time, bank.features, bank.filters());
        let table = bank.table();
        dw.fill(0.0);
        dbias.fill(0.0);
        for (f, &(h, off)) in table.iter().enumerate() {
            let span = h * f_len;
            let dwf = &mut dw[off..off + span];
            for b in 0..batch {
                let o = b * nf + f;
                let g = if y[o] > 0.0 { dy[o] } else { 0.0 };
                dbias[f] += g;
                if g == 0.0 {
                    continue;
                }
                let start = (b * t_len + argmax[o] as usize) * f_len;
                for (d, &xv) in dwf.iter_mut().zip(&x[start..start + span]) {
                    *d += g * xv;
                }
            }
        }
        Ok(())
    }

    /// Twin of `conv/conv_bank_backward_input`.
    #[allow(clippy::too_many_arguments)]
    pub fn conv_bank_backward_input(bank: &ConvBank, w: &[f32], y: &[f32], dy: &[f32], argmax: &[u32], dx: &mut [f32], batch: usize) -> Result<()> {
        check(bank, batch, dx.len(), w.len(), bank.filters(), y.len(), argmax.len())?;
        let (t_len, f_len, nf) = (bank.time, bank.features, bank.filters());
        let table = bank.table();
        dx.fill(0.0);
        for b in 0..batch {
            for (f, &(h, off)) in table.iter().enumerate() {
                let o = b * nf + f;
                if y[o] <= 0.0 {
                    continue;
                }
                let g = dy[o];
                let start = (b * t_len + argmax[o] as usize) * f_len;
                for (d, &wv) in dx[start..start + h * f_len].iter_mut().zip(&w[off..off + h * f_len]) {
                    *d += g * wv;
                }
            }
        }
        Ok(())
    }
}
