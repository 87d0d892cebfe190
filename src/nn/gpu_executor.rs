//! Programs on a wgpu adapter. The graph's f32 arena is one storage buffer
//! (and its u32 arena, and the step counters, one each); every tensor is a
//! view into it at its 256-byte-aligned offset. Each [`Program`] is compiled
//! once, on first use, into the kernels' dispatches with their bind groups
//! (see `gpu::program`), then replayed: one encoder, one compute pass, one
//! submit per run.

use std::collections::HashMap;
use std::sync::Arc;

use super::executor::Executor;
use super::graph::{Graph, Program, T, U};
use crate::error::Result;
use crate::gpu::{self, DType, Gpu, GpuContext, GpuTensor};
use crate::kernels::conv::{ConvBank, ConvBankGpu};

pub struct GpuExecutor {
    gpu: Gpu,
    arena: GpuTensor,
    indices: GpuTensor,
    counters: GpuTensor,
    /// Compiled programs by [`Program::id`].
    compiled: HashMap<u64, gpu::DispatchList>,
    banks: ConvBanks,
}

impl GpuExecutor {
    pub fn new(ctx: Arc<GpuContext>, graph: &Graph) -> Result<Self> {
        let gpu = Gpu::for_arena(ctx);
        let arena = gpu.ctx.tensor("graph arena", graph.f32_len().max(1), DType::F32)?;
        let indices = gpu.ctx.tensor("graph indices", graph.u32_len().max(1), DType::U32)?;
        let counters = gpu.ctx.tensor("step counters", (graph.counters() as usize).max(1), DType::U32)?;
        Ok(GpuExecutor { gpu, arena, indices, counters, compiled: HashMap::new(), banks: ConvBanks::default() })
    }

    fn view(&self, t: T) -> GpuTensor {
        f32_view(&self.arena, t)
    }

    fn view_u32(&self, u: U) -> GpuTensor {
        u32_view(&self.indices, u)
    }

    fn compile(&mut self, program: &Program) -> Result<gpu::DispatchList> {
        let mut ctx = GpuOpContext {
            gpu: &self.gpu,
            counters: &self.counters,
            arena: &self.arena,
            indices: &self.indices,
            banks: &mut self.banks,
        };
        let mut out = gpu::DispatchList::new();
        for op in &program.ops {
            out.push(op.gpu_dispatch(&mut ctx)?);
        }
        Ok(out)
    }
}

/// What an op's GPU call sees (see [`Op::gpu_dispatch`](super::ops::Op)):
/// the device, the step counters, views of the arenas, and the conv banks'
/// compiled kernels.
pub struct GpuOpContext<'a> {
    pub gpu: &'a Gpu,
    pub counters: &'a GpuTensor,
    pub banks: &'a mut ConvBanks,
    arena: &'a GpuTensor,
    indices: &'a GpuTensor,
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

fn f32_view(arena: &GpuTensor, t: T) -> GpuTensor {
    GpuTensor {
        buffer: arena.buffer.clone(),
        offset: arena.offset + t.offset as u64 * 4,
        len: t.len,
        dtype: DType::F32,
    }
}

fn u32_view(indices: &GpuTensor, u: U) -> GpuTensor {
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

impl Executor for GpuExecutor {
    fn describe(&self) -> String {
        format!("wgpu adapter {}", self.gpu.ctx.adapter.label())
    }

    fn adapter(&self) -> Option<String> {
        Some(self.gpu.ctx.adapter.label())
    }

    fn upload(&mut self, t: T, values: &[f32]) -> Result<()> {
        self.gpu.ctx.write(&self.view(t), values)
    }

    fn download(&mut self, t: T) -> Result<Vec<f32>> {
        self.gpu.ctx.read(&self.view(t))
    }

    fn upload_u32(&mut self, u: U, values: &[u32]) -> Result<()> {
        self.gpu.ctx.write_u32(&self.view_u32(u), values)
    }

    fn run(&mut self, program: &Program) -> Result<()> {
        if !self.compiled.contains_key(&program.id()) {
            let compiled = self.compile(program)?;
            self.compiled.insert(program.id(), compiled);
        }
        self.gpu.submit(&self.compiled[&program.id()])
    }

    fn counters(&mut self) -> Result<Vec<u32>> {
        self.gpu.ctx.read_u32(&self.counters)
    }

    fn set_counters(&mut self, counters: &[u32]) -> Result<()> {
        if counters.is_empty() {
            return Ok(());
        }
        self.gpu.ctx.write_u32(&self.counters, counters)
    }
}
