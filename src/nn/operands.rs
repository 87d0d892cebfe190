//! What an op's calls see of the executor that runs it (see [`super::ops`]):
//! on the CPU twins, the three arenas as raw parts, from which each call
//! takes exactly its declared operands as slices; on wgpu, the device, the
//! step counters, views of the arena buffers and the conv banks' kernels.

use std::sync::Arc;

use super::tensor::{T, U};
use crate::error::{Result, shape_error};
use crate::gpu::{DType, Gpu, GpuContext, GpuTensor};
use crate::kernels::conv::{ConvBank, ConvBankGpu, ConvForwardKernel};
use crate::kernels::rng::RngKey;

/// A random stream's key with its counter's current value: what a CPU twin draws from.
#[derive(Clone, Copy, Debug)]
pub struct KeyAt {
    pub key: RngKey,
    pub counter: u32,
}

/// The executor's three arenas as raw parts, so that independent ops of a
/// program can run on two threads at once. An op's CPU call gets its
/// operands from here as slices (see [`Op::run_cpu`]).
#[derive(Clone, Copy)]
pub(super) struct CpuArena {
    pub(super) data: *mut f32,
    pub(super) data_len: usize,
    pub(super) indices: *mut u32,
    pub(super) indices_len: usize,
    pub(super) counters: *mut u32,
    pub(super) counters_len: usize,
}

// SAFETY: an Arena is only shared between threads by `run_overlapped`, which
// runs at the same time only ops that the program's OpGraph shows to touch
// disjoint memory.
unsafe impl Send for CpuArena {}
unsafe impl Sync for CpuArena {}

impl CpuArena {
    fn check(&self, t: T) {
        assert!(t.offset + t.len <= self.data_len, "tensor {t:?} outside the arena of {}", self.data_len);
    }

    fn check_u32(&self, u: U) {
        assert!(u.offset + u.len <= self.indices_len, "u32 tensor {u:?} outside the arena of {}", self.indices_len);
    }

    fn check_slot(&self, slot: u32) {
        assert!((slot as usize) < self.counters_len, "counter slot {slot} outside the {} counters", self.counters_len);
    }

    /// # Safety
    /// No one writes `t` while the slice lives.
    pub(super) unsafe fn read<'a>(&self, t: T) -> &'a [f32] {
        self.check(t);
        unsafe { std::slice::from_raw_parts(self.data.add(t.offset), t.len) }
    }

    /// # Safety
    /// No one else reads or writes `t` while the slice lives.
    pub(super) unsafe fn write<'a>(&self, t: T) -> &'a mut [f32] {
        self.check(t);
        unsafe { std::slice::from_raw_parts_mut(self.data.add(t.offset), t.len) }
    }

    /// # Safety
    /// No one writes `u` while the slice lives.
    pub(super) unsafe fn read_u32<'a>(&self, u: U) -> &'a [u32] {
        self.check_u32(u);
        unsafe { std::slice::from_raw_parts(self.indices.add(u.offset), u.len) }
    }

    /// # Safety
    /// No one else reads or writes `u` while the slice lives.
    pub(super) unsafe fn write_u32<'a>(&self, u: U) -> &'a mut [u32] {
        self.check_u32(u);
        unsafe { std::slice::from_raw_parts_mut(self.indices.add(u.offset), u.len) }
    }

    /// # Safety
    /// No one writes the slot meanwhile.
    pub(super) unsafe fn counter(&self, slot: u32) -> u32 {
        self.check_slot(slot);
        unsafe { *self.counters.add(slot as usize) }
    }

    /// # Safety
    /// No one else reads or writes the slot while the reference lives.
    pub(super) unsafe fn counter_mut<'a>(&self, slot: u32) -> &'a mut u32 {
        self.check_slot(slot);
        unsafe { &mut *self.counters.add(slot as usize) }
    }
}

/// What an op's GPU call sees (see the op table, [`super::ops`]):
/// the device, the step counters, views of the arenas, and the conv banks'
/// compiled kernels.
pub struct GpuOpContext<'a> {
    pub gpu: &'a Gpu,
    pub counters: &'a GpuTensor,
    pub banks: &'a mut ConvBanks,
    pub(super) arena: &'a ArenaBuffers,
    pub(super) indices: &'a ArenaBuffers,
    /// Which seed's copy of the arenas the views are of (0 when there is one).
    pub(super) seed: usize,
}

impl GpuOpContext<'_> {
    /// The f32 tensor `t` as a view of its region's buffer.
    pub fn view(&self, t: T) -> Result<GpuTensor> {
        self.arena.view_of_seed(t.offset, t.len, self.seed)
    }

    /// The u32 tensor `u` as a view of its region's buffer.
    pub fn view_u32(&self, u: U) -> Result<GpuTensor> {
        self.indices.view_of_seed(u.offset, u.len, self.seed)
    }
}

/// An arena on a wgpu adapter: one storage buffer per region of the graph
/// (see [`Graph::regions`](super::graph::Graph::regions)). wgpu tracks
/// hazards per buffer, so dispatches on tensors of different regions need
/// no barrier between them, where one buffer for the whole arena put one
/// between every two dispatches.
///
/// For a batch of seeds (`nn::seed_batch`) each region's buffer holds one
/// copy per seed, one after another, each padded to 64 elements so that
/// every seed's view of a tensor starts on a 256-byte boundary as one
/// seed's does.
pub struct ArenaBuffers {
    /// (start offset in the arena, the region's length, its buffer), in offset order.
    regions: Vec<(usize, usize, GpuTensor)>,
    dtype: DType,
    seeds: usize,
}

/// How a graph's arenas are cut into buffers ([`Graph::arena_layout`](super::graph::Graph::arena_layout)): its f32 and u32 regions as
/// (offset, len) in elements (one empty region where there are none) and
/// its step counters. Two graphs with the same layout can share arenas.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ArenaLayout {
    pub regions: Vec<(usize, usize)>,
    pub u32_regions: Vec<(usize, usize)>,
    pub counters: usize,
}

impl ArenaLayout {
    /// Bytes of the largest buffer that `seeds` seeds' copies take
    /// ([`ArenaBuffers::for_seeds`]), which a seed-batched dispatch binds whole.
    pub fn largest_seed_buffer(&self, seeds: usize) -> u64 {
        let regions = self.regions.iter().chain(&self.u32_regions).map(|r| r.1).chain([self.counters]);
        (regions.map(seed_stride).max().unwrap_or(0) * seeds) as u64 * 4
    }
}

/// Elements between two seeds' copies of a region of `len` elements.
fn seed_stride(len: usize) -> usize {
    len.max(1).next_multiple_of(64)
}

impl ArenaBuffers {
    /// One zero-filled buffer per region, each given as (offset, len) in elements.
    pub fn new(ctx: &GpuContext, label: &str, regions: &[(usize, usize)], dtype: DType) -> Result<Self> {
        Self::for_seeds(ctx, label, regions, dtype, 1)
    }

    /// [`new`](Self::new) with a copy of every region for each of `seeds` seeds.
    pub fn for_seeds(
        ctx: &GpuContext,
        label: &str,
        regions: &[(usize, usize)],
        dtype: DType,
        seeds: usize,
    ) -> Result<Self> {
        let regions = regions
            .iter()
            .map(|&(offset, len)| {
                let total = if seeds == 1 { len.max(1) } else { seed_stride(len) * seeds };
                Ok((offset, len.max(1), ctx.tensor(label, total, dtype)?))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(ArenaBuffers { regions, dtype, seeds })
    }

    /// The `len` elements from arena offset `offset` as a view of the one
    /// region that holds them all; an error names a range that no region holds.
    pub fn view(&self, offset: usize, len: usize) -> Result<GpuTensor> {
        self.view_of_seed(offset, len, 0)
    }

    /// [`view`](Self::view) of seed `seed`'s copy.
    pub fn view_of_seed(&self, offset: usize, len: usize, seed: usize) -> Result<GpuTensor> {
        assert!(seed < self.seeds, "seed {seed} of an arena of {} seeds", self.seeds);
        let i = self.regions.partition_point(|(start, _, _)| *start <= offset);
        let held = i.checked_sub(1).map(|i| &self.regions[i]).filter(|(start, len_r, _)| offset + len <= start + len_r);
        match held {
            Some((start, len_r, region)) => Ok(GpuTensor {
                buffer: region.buffer.clone(),
                offset: region.offset + (seed * seed_stride(*len_r) + offset - start) as u64 * 4,
                len,
                dtype: self.dtype,
            }),
            None => Err(shape_error(
                "arena view",
                format!("elements {offset}..{} lie in no single region of the arena", offset + len),
                "a tensor crossing two tensors' regions (ops may address several tensors as one only where the graph binds them together)",
            )),
        }
    }
}

/// Each conv bank's kernels, built once per distinct bank, with the
/// adapter's forward kernel unless one is chosen.
#[derive(Default)]
pub struct ConvBanks {
    banks: Vec<(Arc<ConvBank>, ConvBankGpu)>,
    forward: Option<ConvForwardKernel>,
}

impl ConvBanks {
    pub fn get(&mut self, gpu: &Gpu, bank: &Arc<ConvBank>) -> Result<&ConvBankGpu> {
        let i = match self.banks.iter().position(|(b, _)| Arc::ptr_eq(b, bank) || **b == **bank) {
            Some(i) => i,
            None => {
                let mut kernels = ConvBankGpu::new(gpu, (**bank).clone())?;
                if let Some(forward) = self.forward {
                    kernels.set_forward_kernel(forward);
                }
                self.banks.push((bank.clone(), kernels));
                self.banks.len() - 1
            }
        };
        Ok(&self.banks[i].1)
    }

    /// The forward kernel of every bank from now on (`None`: the adapter's default).
    pub fn set_forward_kernel(&mut self, kernel: Option<ConvForwardKernel>) {
        self.forward = kernel;
        // Built again on their next use, with that kernel.
        self.banks.clear();
    }

    pub fn forward_kernel(&self) -> Option<ConvForwardKernel> {
        self.forward
    }
}
