//! What an op's calls see of the executor that runs it (see [`super::ops`]):
//! on the CPU twins, the three arenas as raw parts, from which each call
//! takes exactly its declared operands as slices; on wgpu, the device, the
//! step counters, views of the arena buffers and the conv banks' kernels.

use std::sync::Arc;

use super::tensor::{T, U};
use crate::error::Result;
use crate::gpu::{DType, Gpu, GpuTensor};
use crate::kernels::conv::{ConvBank, ConvBankGpu};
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
    pub(super) arena: &'a GpuTensor,
    pub(super) indices: &'a GpuTensor,
}

impl GpuOpContext<'_> {
    /// The f32 tensor `t` as a view of the arena buffer.
    pub fn view(&self, t: T) -> GpuTensor {
        f32_view(self.arena, t)
    }

    /// The u32 tensor `u` as a view of the index buffer.
    pub fn view_u32(&self, u: U) -> GpuTensor {
        u32_view(self.indices, u)
    }
}

pub(super) fn f32_view(arena: &GpuTensor, t: T) -> GpuTensor {
    GpuTensor {
        buffer: arena.buffer.clone(),
        offset: arena.offset + t.offset as u64 * 4,
        len: t.len,
        dtype: DType::F32,
    }
}

pub(super) fn u32_view(indices: &GpuTensor, u: U) -> GpuTensor {
    GpuTensor {
        buffer: indices.buffer.clone(),
        offset: indices.offset + u.offset as u64 * 4,
        len: u.len,
        dtype: DType::U32,
    }
}

/// Each conv bank's kernels, built once per distinct bank.
#[derive(Default)]
pub struct ConvBanks(Vec<(Arc<ConvBank>, ConvBankGpu)>);

impl ConvBanks {
    pub fn get(&mut self, gpu: &Gpu, bank: &Arc<ConvBank>) -> Result<&ConvBankGpu> {
        let i = match self.0.iter().position(|(b, _)| Arc::ptr_eq(b, bank) || **b == **bank) {
            Some(i) => i,
            None => {
                self.0.push((bank.clone(), ConvBankGpu::new(gpu, (**bank).clone())?));
                self.0.len() - 1
            }
        };
        Ok(&self.0[i].1)
    }
}
