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
            return Err(shape_error(
                "conv/conv_bank",
                "heights and counts must be non-empty and of equal length",
                shapes(),
            ));
        }
        if self.time == 0 || self.features == 0 || self.heights.contains(&0) || self.counts.contains(&0) {
            return Err(shape_error("conv/conv_bank", "zero-sized dimension", shapes()));
        }
        if let Some(h) = self.heights.iter().find(|&&h| h > self.time) {
            return Err(shape_error(
                "conv/conv_bank",
                format!("filter height {h} is longer than the window"),
                shapes(),
            ));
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
        let per: usize =
            self.heights.iter().zip(&self.counts).map(|(&h, &n)| n * (self.time - h + 1) * h * self.features).sum();
        2.0 * (batch * per) as f64
    }

    /// Checks buffer lengths for `batch` windows: x `[B, T, F]`, all weights,
    /// one bias per filter, y and argmax `[B, filters]`.
    pub fn check_lengths(&self, batch: usize, x: usize, w: usize, bias: usize, y: usize, argmax: usize) -> Result<()> {
        let nf = self.filters();
        if batch == 0
            || x != batch * self.time * self.features
            || w != self.weights()
            || bias != nf
            || y != batch * nf
            || argmax != batch * nf
        {
            return Err(shape_error(
                "conv/conv_bank",
                "buffer lengths do not match the bank",
                format!(
                    "batch {batch}, time {}, features {}, filters {nf}, weights {}; x {x}, w {w}, bias {bias}, y {y}, argmax {argmax}",
                    self.time,
                    self.features,
                    self.weights()
                ),
            ));
        }
        Ok(())
    }

    fn table_u32(&self) -> Vec<u32> {
        self.table().into_iter().flat_map(|(h, o)| [h as u32, o as u32]).collect()
    }

    /// The forward kernel's filter groups: runs of up to
    /// [`FORWARD_GROUP`] filters of one height, each as (height, weight
    /// offset of its first filter, index of its first filter, filters in it).
    fn forward_groups(&self) -> Vec<[u32; 4]> {
        let table = self.table();
        let mut out = Vec::new();
        let mut first = 0;
        for &n in &self.counts {
            for start in (0..n).step_by(FORWARD_GROUP) {
                let f = first + start;
                let (h, offset) = table[f];
                out.push([h as u32, offset as u32, f as u32, FORWARD_GROUP.min(n - start) as u32]);
            }
            first += n;
        }
        out
    }
}

/// Rows and width of the aggregation view of windows of length `window` (a
/// multiple of 64 above 64): `[B, L, F]` seen as `[B*64, (L/64)*F]`.
pub fn aggregation_view(batch: usize, window: usize, features: usize) -> Result<(usize, usize)> {
    if window <= 64 || !window.is_multiple_of(64) {
        return Err(shape_error(
            "conv/aggregation",
            "the aggregation layer needs a window that is a multiple of 64 above 64",
            format!("window {window}"),
        ));
    }
    Ok((batch * 64, (window / 64) * features))
}

/// Filters of one height that one invocation of either forward kernel computes together.
const FORWARD_GROUP: usize = 5;

/// The two shapes of the forward pass, same inputs and result.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConvForwardKernel {
    /// `conv/conv_bank_forward`: one invocation per (window, filter group)
    /// loops over every time step, 4 at a time. Few, long invocations: what
    /// a CPU adapter's SIMD lanes run best.
    PerWindow,
    /// `conv/conv_bank_forward_parallel`: one workgroup per (window, filter
    /// group), one invocation per (time step, part of at most
    /// [`PARALLEL_CHUNK`](Self::PARALLEL_CHUNK) weights of its dot products),
    /// the window staged in workgroup memory and the max-pool a workgroup
    /// reduction. What a GPU runs best: on the paper's bank no invocation
    /// does more than 960 multiply-adds.
    Parallel,
}

impl ConvForwardKernel {
    /// Time steps one `PerWindow` invocation computes together.
    const PER_WINDOW_STEPS: usize = 4;
    /// Invocations per `Parallel` workgroup (the shader's `WG`).
    const PARALLEL_WG: usize = 256;
    /// Weights per filter in one `Parallel` invocation's part of a position's dot products (the shader's `CHUNK`).
    pub const PARALLEL_CHUNK: usize = 192;

    /// The kernel an adapter gets by default: `PerWindow` on CPU adapters
    /// (lavapipe ran it faster, BENCHMARKS.md), `Parallel` on GPUs.
    pub fn for_adapter(cpu_adapter: bool) -> Self {
        if cpu_adapter { ConvForwardKernel::PerWindow } else { ConvForwardKernel::Parallel }
    }

    /// `per-window` or `parallel` (a command line's spelling); anything else is none.
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "per-window" => Some(ConvForwardKernel::PerWindow),
            "parallel" => Some(ConvForwardKernel::Parallel),
            _ => None,
        }
    }

    /// The command line's spelling (see [`from_name`](Self::from_name)).
    pub fn label(self) -> &'static str {
        match self {
            ConvForwardKernel::PerWindow => "per-window",
            ConvForwardKernel::Parallel => "parallel",
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            ConvForwardKernel::PerWindow => "conv/conv_bank_forward",
            ConvForwardKernel::Parallel => "conv/conv_bank_forward_parallel",
        }
    }

    /// The most multiply-adds one invocation does over `bank` (counting
    /// the filters and time steps it computes and then drops past a group's
    /// or the window's end): the longest serial chain of work on a GPU.
    pub fn max_invocation_fmas(self, bank: &ConvBank) -> usize {
        let per_group = |h: usize| {
            let positions = bank.time - h + 1;
            let steps = match self {
                ConvForwardKernel::PerWindow => positions.div_ceil(Self::PER_WINDOW_STEPS) * Self::PER_WINDOW_STEPS,
                ConvForwardKernel::Parallel => {
                    // As the shader splits it: parts of a span, positions in rounds.
                    let span = h * bank.features;
                    let parts = span.div_ceil(Self::PARALLEL_CHUNK).clamp(1, Self::PARALLEL_WG);
                    let rounds = positions.div_ceil(Self::PARALLEL_WG / parts);
                    return FORWARD_GROUP * span.div_ceil(parts) * rounds;
                }
            };
            FORWARD_GROUP * steps * h * bank.features
        };
        bank.heights.iter().map(|&h| per_group(h)).max().unwrap_or(0)
    }
}

/// GPU buffers of one bank: its filter tables live on the device.
pub struct ConvBankGpu {
    pub bank: ConvBank,
    pub table: GpuTensor,
    /// [`ConvBank::forward_groups`], for the forward kernels.
    forward_groups: GpuTensor,
    groups: usize,
    forward_kernel: ConvForwardKernel,
}

impl ConvBankGpu {
    /// The bank's tables on `gpu`, with the adapter's default forward kernel.
    pub fn new(gpu: &Gpu, bank: ConvBank) -> Result<Self> {
        bank.validate()?;
        let table = gpu.ctx.tensor_from_u32("conv bank table", &bank.table_u32())?;
        let groups = bank.forward_groups();
        let forward_groups = gpu.ctx.tensor_from_u32("conv bank forward groups", &groups.concat())?;
        let forward_kernel = ConvForwardKernel::for_adapter(gpu.ctx.adapter.is_cpu_adapter());
        Ok(ConvBankGpu { bank, table, forward_groups, groups: groups.len(), forward_kernel })
    }

    /// The same bank with the given forward kernel (tests and benchmarks run both).
    pub fn with_forward_kernel(mut self, kernel: ConvForwardKernel) -> Self {
        self.forward_kernel = kernel;
        self
    }

    pub fn set_forward_kernel(&mut self, kernel: ConvForwardKernel) {
        self.forward_kernel = kernel;
    }

    pub fn forward_kernel(&self) -> ConvForwardKernel {
        self.forward_kernel
    }

    fn params(&self, batch: usize) -> ConvParams {
        ConvParams {
            batch: batch as u32,
            time: self.bank.time as u32,
            features: self.bank.features as u32,
            filters: self.bank.filters() as u32,
        }
    }

    /// GPU forward: `y`, `argmax` from `x`.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        gpu: &Gpu,
        x: &GpuTensor,
        w: &GpuTensor,
        bias: &GpuTensor,
        y: &GpuTensor,
        argmax: &GpuTensor,
        batch: usize,
    ) -> Result<Dispatch> {
        self.bank.check_lengths(batch, x.len, w.len, bias.len, y.len, argmax.len)?;
        let kernel = gpu.kernel(self.forward_kernel.name(), &[("WG", "64".into())])?;
        let p = self.params(batch);
        let params = ForwardParams {
            batch: p.batch,
            time: p.time,
            features: p.features,
            filters: p.filters,
            groups: self.groups as u32,
            _pad: [0; 3],
        };
        // PerWindow: one invocation per (window, group); Parallel: one workgroup.
        let items = batch * self.groups;
        let invocations = match self.forward_kernel {
            ConvForwardKernel::PerWindow => items,
            ConvForwardKernel::Parallel => items * ConvForwardKernel::PARALLEL_WG,
        };
        let workgroup = match self.forward_kernel {
            ConvForwardKernel::PerWindow => 64,
            ConvForwardKernel::Parallel => ConvForwardKernel::PARALLEL_WG,
        };
        let grid = gpu.grid_1d(invocations, workgroup as u32);
        gpu.dispatch(&kernel, &params, &[x, w, bias, &self.forward_groups, y, argmax], grid)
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
            return Err(shape_error(
                "conv/conv_bank_backward_filter",
                "dy must match y",
                format!("dy {}, y {}", dy.len, y.len),
            ));
        }
        let kernel = gpu.kernel("conv/conv_bank_backward_filter", &[])?;
        let p = self.params(batch);
        let weights = self.bank.weights();
        let params = FilterParams {
            batch: p.batch,
            time: p.time,
            features: p.features,
            filters: p.filters,
            weights: weights as u32,
            _pad: [0; 3],
        };
        let n = weights + self.bank.filters();
        gpu.dispatch(
            &kernel,
            &params,
            &[x, y, dy, argmax, &self.table, dw, dbias],
            gpu.grid_1d(n, kernel.reflection.workgroup_size[0]),
        )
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
            return Err(shape_error(
                "conv/conv_bank_backward_input",
                "dy must match y",
                format!("dy {}, y {}", dy.len, y.len),
            ));
        }
        let kernel = gpu.kernel("conv/conv_bank_backward_input", &[])?;
        gpu.dispatch(
            &kernel,
            &self.params(batch),
            &[w, y, dy, argmax, &self.table, dx],
            gpu.grid_1d(dx.len, kernel.reflection.workgroup_size[0]),
        )
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ForwardParams {
    batch: u32,
    time: u32,
    features: u32,
    filters: u32,
    groups: u32,
    _pad: [u32; 3],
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

    /// Twin of `conv/conv_bank_forward`, window by window on the rayon pool
    /// (see [`forward_kernel`] for how one window is computed).
    #[allow(clippy::too_many_arguments)]
    pub fn conv_bank_forward(
        bank: &ConvBank,
        x: &[f32],
        w: &[f32],
        bias: &[f32],
        y: &mut [f32],
        argmax: &mut [u32],
        batch: usize,
    ) -> Result<()> {
        check(bank, batch, x.len(), w.len(), bias.len(), y.len(), argmax.len())?;
        let (window, nf) = (bank.time * bank.features, bank.filters());
        // Small tasks, so a thread that finishes other work (a concurrent
        // program) can steal the rest of the batch.
        const WINDOWS_PER_TASK: usize = 4;
        y.par_chunks_mut(WINDOWS_PER_TASK * nf).zip(argmax.par_chunks_mut(WINDOWS_PER_TASK * nf)).enumerate().for_each(
            |(task, (y_task, a_task))| {
                let first = task * WINDOWS_PER_TASK;
                let windows = y_task.len() / nf;
                forward_kernel::windows(bank, &x[first * window..(first + windows) * window], w, bias, y_task, a_task);
            },
        );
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
    pub fn conv_bank_backward_input(
        bank: &ConvBank,
        w: &[f32],
        y: &[f32],
        dy: &[f32],
        argmax: &[u32],
        dx: &mut [f32],
        batch: usize,
    ) -> Result<()> {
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

/// The CPU forward of the conv bank for a run of windows.
///
/// A filter of height h over a window of T steps and F features has
/// `T - h + 1` positions, each an `h*F`-long dot product over overlapping
/// slices of the window. A GEMM over those slices packs every slice (h
/// copies of each input) to feed only the few filters of its group (5 to
/// 20), so it was bound by the copying. Instead the window is transposed
/// once to `xt[f][t]`, so that 16 consecutive positions of one feature are
/// 16 contiguous floats: one vector register (two on AVX2) holds the
/// partial sums of 16 positions, and each (tap, feature) step is one load
/// of `xt`, one broadcast weight and one fused multiply-add per block of 16
/// positions and filter, for a register tile of up to 5 filters x 4 blocks.
/// Where fewer than `DOT_MAX_POSITIONS` positions are left after the whole
/// blocks (all of a full-height filter's one position; the 33rd of a
/// height-32 filter over 64 steps), they are plain dot products instead,
/// which waste no lanes.
///
/// The body is compiled three times, for AVX-512, AVX2 and plain x86-64 or
/// other targets, and picked by [`level`](crate::kernels::simd::level). Each
/// sum runs in the same order in every variant, one fused multiply-add per
/// term (software where the CPU has no FMA), so every variant gives the same bits.
mod forward_kernel {
    use super::ConvBank;

    /// Positions per block: one AVX-512 register of f32.
    const LANES: usize = 16;
    /// Filters per register tile (the paper's counts are multiples of 5).
    const TILE_FILTERS: usize = 5;
    const DOT_MAX_POSITIONS: usize = 4;

    /// A fused multiply-add: the CPU's instruction (in functions compiled
    /// with FMA), or the exact software one where the CPU has none. Both
    /// round once, so they give the same bits.
    trait MulAdd {
        fn mul_add(a: f32, b: f32, c: f32) -> f32;
    }
    struct Fused;
    struct Emulated;
    impl MulAdd for Fused {
        #[inline(always)]
        fn mul_add(a: f32, b: f32, c: f32) -> f32 {
            a.mul_add(b, c)
        }
    }
    impl MulAdd for Emulated {
        #[inline(always)]
        fn mul_add(a: f32, b: f32, c: f32) -> f32 {
            crate::kernels::math::fma_exact(a, b, c)
        }
    }

    pub fn windows(bank: &ConvBank, x: &[f32], w: &[f32], bias: &[f32], y: &mut [f32], argmax: &mut [u32]) {
        use crate::kernels::simd::{Level, level};
        match level() {
            // SAFETY: `level` reports only extensions the CPU has.
            #[cfg(target_arch = "x86_64")]
            Level::Avx512 => unsafe { windows_avx512(bank, x, w, bias, y, argmax) },
            // SAFETY: as above.
            #[cfg(target_arch = "x86_64")]
            Level::Avx2 => unsafe { windows_avx2(bank, x, w, bias, y, argmax) },
            // aarch64 always has FMA.
            #[cfg(target_arch = "aarch64")]
            _ => windows_generic::<Fused, 1>(bank, x, w, bias, y, argmax),
            #[cfg(not(target_arch = "aarch64"))]
            _ => windows_generic::<Emulated, 1>(bank, x, w, bias, y, argmax),
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,fma")]
    unsafe fn windows_avx512(bank: &ConvBank, x: &[f32], w: &[f32], bias: &[f32], y: &mut [f32], argmax: &mut [u32]) {
        windows_generic::<Fused, 4>(bank, x, w, bias, y, argmax)
    }

    // Two ymm registers per block: one block per tile keeps the 5 x 2
    // accumulators inside AVX2's 16 registers.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn windows_avx2(bank: &ConvBank, x: &[f32], w: &[f32], bias: &[f32], y: &mut [f32], argmax: &mut [u32]) {
        windows_generic::<Fused, 1>(bank, x, w, bias, y, argmax)
    }

    /// A forward over every window of a batch: `(bank, x, w, bias, y, argmax)`.
    #[cfg(test)]
    pub type WindowsFn = fn(&ConvBank, &[f32], &[f32], &[f32], &mut [f32], &mut [u32]);

    /// Every compiled variant this CPU can run, for tests: (name, function).
    #[cfg(test)]
    pub fn variants() -> Vec<(&'static str, WindowsFn)> {
        let mut out: Vec<(&'static str, WindowsFn)> = vec![
            ("emulated fma", windows_generic::<Emulated, 1>),
            ("emulated fma, 4 blocks", windows_generic::<Emulated, 4>),
        ];
        #[cfg(target_arch = "x86_64")]
        {
            if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("fma") {
                // SAFETY: the CPU has the features (checked just above).
                out.push(("avx512", |b, x, w, bias, y, a| unsafe { windows_avx512(b, x, w, bias, y, a) }));
            }
            if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                // SAFETY: as above.
                out.push(("avx2", |b, x, w, bias, y, a| unsafe { windows_avx2(b, x, w, bias, y, a) }));
            }
        }
        out
    }

    /// `MAX_BLOCKS`: blocks of positions per register tile.
    #[inline(always)]
    fn windows_generic<M: MulAdd, const MAX_BLOCKS: usize>(
        bank: &ConvBank,
        x: &[f32],
        w: &[f32],
        bias: &[f32],
        y: &mut [f32],
        argmax: &mut [u32],
    ) {
        let (t_len, f_len, nf) = (bank.time, bank.features, bank.filters());
        // Row f of xt: feature f at times 0..T, then zeros, so that a block
        // reading past the last position stays inside the row.
        let row = t_len + LANES;
        let mut xt = vec![0.0f32; f_len * row];
        let max_n = bank.counts.iter().copied().max().unwrap_or(0);
        let z_stride = t_len.next_multiple_of(LANES);
        let mut z = vec![0.0f32; max_n * z_stride];
        for (b, xw) in x.chunks_exact(t_len * f_len).enumerate() {
            for (t, step) in xw.chunks_exact(f_len).enumerate() {
                for (f, &v) in step.iter().enumerate() {
                    xt[f * row + t] = v;
                }
            }
            let (mut first_filter, mut w_off) = (0, 0);
            for (&h, &n) in bank.heights.iter().zip(&bank.counts) {
                let positions = t_len - h + 1;
                let span = h * f_len;
                let wg = &w[w_off..w_off + n * span];
                // Positions past the last whole block: a block of their own
                // unless there are so few that dot products waste less.
                let tail = positions % LANES;
                let dot_from = if tail < DOT_MAX_POSITIONS { positions - tail } else { positions };
                for j in 0..n {
                    for t in dot_from..positions {
                        z[j * z_stride + t] = dot::<M>(&xw[t * f_len..t * f_len + span], &wg[j * span..(j + 1) * span]);
                    }
                }
                if dot_from > 0 {
                    let blocks = dot_from.div_ceil(LANES);
                    let mut j0 = 0;
                    while j0 < n {
                        let tile = TILE_FILTERS.min(n - j0);
                        let mut b0 = 0;
                        while b0 < blocks {
                            let nb = MAX_BLOCKS.min(blocks - b0);
                            tile_dispatch::<M, MAX_BLOCKS>(
                                tile,
                                nb,
                                &xt,
                                row,
                                f_len,
                                h,
                                &wg[j0 * span..],
                                span,
                                b0 * LANES,
                                &mut z[j0 * z_stride..],
                                z_stride,
                            );
                            b0 += nb;
                        }
                        j0 += tile;
                    }
                }
                for j in 0..n {
                    let (best, best_t) = first_max(&z[j * z_stride..j * z_stride + positions]);
                    let f = first_filter + j;
                    y[b * nf + f] = (best + bias[f]).max(0.0);
                    argmax[b * nf + f] = best_t as u32;
                }
                first_filter += n;
                w_off += n * span;
            }
        }
    }

    /// The maximum of `z` and the first position that attains it (NaN never
    /// wins; all-NaN gives -inf at 0, as a strict `>` scan would). The
    /// maximum is taken 16 lanes at a time, then the position found by a scan
    /// that stops at the first match.
    #[inline(always)]
    fn first_max(z: &[f32]) -> (f32, usize) {
        let mut lanes = [f32::NEG_INFINITY; LANES];
        let chunks = z.chunks_exact(LANES);
        let mut best = chunks.remainder().iter().fold(f32::NEG_INFINITY, |m, &v| if v > m { v } else { m });
        for c in chunks {
            for l in 0..LANES {
                lanes[l] = if c[l] > lanes[l] { c[l] } else { lanes[l] };
            }
        }
        for &v in &lanes {
            best = if v > best { v } else { best };
        }
        (best, z.iter().position(|&v| v == best).unwrap_or(0))
    }

    /// A dot product with 16 partial sums, so that it vectorises.
    #[inline(always)]
    fn dot<M: MulAdd>(a: &[f32], b: &[f32]) -> f32 {
        let mut acc = [0.0f32; LANES];
        let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
        let (ra, rb) = (ca.remainder(), cb.remainder());
        for (xa, xb) in ca.zip(cb) {
            for l in 0..LANES {
                acc[l] = M::mul_add(xa[l], xb[l], acc[l]);
            }
        }
        let tail: f32 = ra.iter().zip(rb).map(|(p, q)| p * q).sum();
        acc.iter().sum::<f32>() + tail
    }

    /// Picks the register tile with `tile` filters and `nb` blocks.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn tile_dispatch<M: MulAdd, const MAX_BLOCKS: usize>(
        tile: usize,
        nb: usize,
        xt: &[f32],
        row: usize,
        f_len: usize,
        h: usize,
        w: &[f32],
        span: usize,
        t0: usize,
        z: &mut [f32],
        z_stride: usize,
    ) {
        macro_rules! blocks {
            ($nj:literal) => {
                match nb.min(MAX_BLOCKS) {
                    1 => tile_kernel::<M, $nj, 1>(xt, row, f_len, h, w, span, t0, z, z_stride),
                    2 => tile_kernel::<M, $nj, 2>(xt, row, f_len, h, w, span, t0, z, z_stride),
                    3 => tile_kernel::<M, $nj, 3>(xt, row, f_len, h, w, span, t0, z, z_stride),
                    _ => tile_kernel::<M, $nj, 4>(xt, row, f_len, h, w, span, t0, z, z_stride),
                }
            };
        }
        match tile {
            1 => blocks!(1),
            2 => blocks!(2),
            3 => blocks!(3),
            4 => blocks!(4),
            _ => blocks!(5),
        }
    }

    /// `NJ` filters x `NB` blocks of 16 positions starting at `t0`: z[j][t0 + i] for i < 16 * NB.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn tile_kernel<M: MulAdd, const NJ: usize, const NB: usize>(
        xt: &[f32],
        row: usize,
        f_len: usize,
        h: usize,
        w: &[f32],
        span: usize,
        t0: usize,
        z: &mut [f32],
        z_stride: usize,
    ) {
        let mut acc = [[[0.0f32; LANES]; NB]; NJ];
        // The checks below bound every index the loop takes: the last read of
        // xt is t0 + 16 NB - 1 + h - 1 <= T + 15 within a row of T + 16 (the
        // caller's blocks end at most 15 past the last position T - h), and the
        // last weight is (NJ - 1) span + span - 1.
        assert!(
            t0 + LANES * NB + h - 1 <= row
                && xt.len() >= f_len * row
                && w.len() >= NJ * span
                && z.len() >= (NJ - 1) * z_stride + t0 + LANES * NB
        );
        for kr in 0..h {
            for f in 0..f_len {
                let base = f * row + t0 + kr;
                let mut xv = [[0.0f32; LANES]; NB];
                for (bk, v) in xv.iter_mut().enumerate() {
                    // SAFETY: base + 16 NB <= f row + row (asserted above).
                    *v = unsafe { std::ptr::read_unaligned(xt.as_ptr().add(base + bk * LANES) as *const [f32; LANES]) };
                }
                for (j, acc_j) in acc.iter_mut().enumerate() {
                    // SAFETY: j span + kr F + f < NJ span <= w.len().
                    let wv = unsafe { *w.get_unchecked(j * span + kr * f_len + f) };
                    for (acc_jb, v) in acc_j.iter_mut().zip(&xv) {
                        for l in 0..LANES {
                            acc_jb[l] = M::mul_add(wv, v[l], acc_jb[l]);
                        }
                    }
                }
            }
        }
        for (j, acc_j) in acc.iter().enumerate() {
            for (bk, acc_jb) in acc_j.iter().enumerate() {
                let at = j * z_stride + t0 + bk * LANES;
                z[at..at + LANES].copy_from_slice(acc_jb);
            }
        }
    }

    #[cfg(test)]
    mod tests {
        use super::*;

        #[test]
        fn every_compiled_variant_agrees() {
            use rand::{Rng, SeedableRng};
            let mut rng = rand::rngs::StdRng::seed_from_u64(5);
            let bank =
                ConvBank { heights: vec![1, 2, 3, 17, 35, 37], counts: vec![7, 3, 11, 6, 2, 1], time: 37, features: 5 };
            let batch = 3;
            let mut random = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0..1.0)).collect() };
            let (x, w, bias) =
                (random(batch * bank.time * bank.features), random(bank.weights()), random(bank.filters()));
            let n = batch * bank.filters();
            let mut reference: Option<(Vec<f32>, Vec<u32>)> = None;
            for (name, variant) in variants() {
                let (mut y, mut a) = (vec![f32::NAN; n], vec![u32::MAX; n]);
                variant(&bank, &x, &w, &bias, &mut y, &mut a);
                assert!(
                    a.iter().zip(bank.table().iter().cycle()).all(|(&t, &(h, _))| (t as usize) <= bank.time - h),
                    "{name}: an arg-max out of range"
                );
                match &reference {
                    None => reference = Some((y, a)),
                    Some((ry, _)) => {
                        for i in 0..n {
                            assert_eq!(
                                y[i].to_bits(),
                                ry[i].to_bits(),
                                "{name}: output {i} is {} against {}",
                                y[i],
                                ry[i]
                            );
                        }
                    }
                }
            }
            assert!(variants().len() >= 2);
        }
    }
}
