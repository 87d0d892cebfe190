//! Programs on a wgpu adapter. The graph's f32 arena is one storage buffer
//! (and its u32 arena, and the step counters, one each); every tensor is a
//! view into it at its 256-byte-aligned offset. Each [`Program`] is compiled
//! once, on first use, into the kernels' dispatches with their bind groups
//! (see `gpu::program`), then replayed: one encoder, one compute pass, one
//! submit per run.

use std::collections::HashMap;
use std::sync::Arc;

use super::counts::ExecutorCounts;
use super::executor::Executor;
use super::fusion;
use super::graph::{Graph, Op, Program, T, U};
use super::operands::{ConvBanks, GpuOpContext, f32_view, u32_view};
use crate::error::Result;
use crate::gpu::{self, DType, Gpu, GpuContext, GpuTensor};
use crate::kernels::optim;

pub struct GpuExecutor {
    gpu: Gpu,
    arena: GpuTensor,
    indices: GpuTensor,
    counters: GpuTensor,
    /// Compiled programs by [`Program::id`].
    compiled: HashMap<u64, gpu::DispatchList>,
    banks: ConvBanks,
    counts: ExecutorCounts,
    /// Record runs of ops as one dispatch where `nn::fusion` can. On by
    /// default on hardware GPUs, where each dispatch costs a launch and a
    /// barrier; off on CPU adapters (lavapipe), which run dispatches back to
    /// back at little cost per dispatch and ran the fused kernels slower
    /// (BENCHMARKS.md). Off, every op is its own dispatch.
    fuse: bool,
}

impl GpuExecutor {
    pub fn new(ctx: Arc<GpuContext>, graph: &Graph) -> Result<Self> {
        let fuse = !ctx.adapter.is_cpu_adapter();
        let gpu = Gpu::for_arena(ctx);
        let arena = gpu.ctx.tensor("graph arena", graph.f32_len().max(1), DType::F32)?;
        let indices = gpu.ctx.tensor("graph indices", graph.u32_len().max(1), DType::U32)?;
        let counters = gpu.ctx.tensor("step counters", (graph.counters() as usize).max(1), DType::U32)?;
        Ok(GpuExecutor {
            gpu,
            arena,
            indices,
            counters,
            compiled: HashMap::new(),
            banks: ConvBanks::default(),
            counts: ExecutorCounts::default(),
            fuse,
        })
    }

    fn view(&self, t: T) -> GpuTensor {
        f32_view(&self.arena, t)
    }

    fn view_u32(&self, u: U) -> GpuTensor {
        u32_view(&self.indices, u)
    }

    /// The program's dispatches, compiled on first use.
    fn compiled(&mut self, program: &Program) -> Result<&gpu::DispatchList> {
        if !self.compiled.contains_key(&program.id()) {
            let compiled = self.compile(program)?;
            self.compiled.insert(program.id(), compiled);
        }
        Ok(&self.compiled[&program.id()])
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
        let hoisted = if self.fuse { fusion::hoistable_increments(&program.ops) } else { Vec::new() };
        let ops: Vec<Op> = if hoisted.is_empty() {
            program.ops.clone()
        } else {
            let slots: Vec<u32> = hoisted
                .iter()
                .map(|&i| match program.ops[i] {
                    Op::CounterIncrement { slot } => slot,
                    _ => unreachable!("hoistable_increments returns increments"),
                })
                .collect();
            out.push(optim::counter_increment_many(ctx.gpu, ctx.counters, &slots)?);
            program.ops.iter().enumerate().filter(|(i, _)| !hoisted.contains(i)).map(|(_, op)| op.clone()).collect()
        };
        let mut i = 0;
        while i < ops.len() {
            let rest = &ops[i..];
            if self.fuse
                && let Some(run) = fusion::linear_backward_run(rest)
            {
                out.push(run.dispatch(&ctx)?);
                i += run.ops;
            } else if self.fuse
                && let Some(run) = fusion::pairwise_layers_run(rest)
                && run.fits(&ctx)
            {
                out.push(run.dispatch(&ctx)?);
                i += fusion::PairwiseLayersRun::OPS;
            } else if self.fuse
                && let Some(run) = fusion::copy_cols_run(rest)
                && run.fits(&ctx)
            {
                out.push(run.dispatch(&ctx)?);
                i += run.copies.len();
            } else if self.fuse
                && let Some(run) = fusion::adam_run(rest)
                && run.fits(&ctx)
            {
                out.push(run.dispatch(&ctx)?);
                i += run.steps.len();
            } else if self.fuse
                && let Some(run) = fusion::mlp_forward_run(rest)
                && run.fits(&ctx)
            {
                out.push(run.dispatch(&ctx)?);
                i += run.ops;
            } else {
                out.push(ops[i].gpu_dispatch(&mut ctx)?);
                i += 1;
            }
        }
        Ok(out)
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
        self.counts.upload(values.len());
        self.gpu.ctx.write(&self.view(t), values)
    }

    fn download(&mut self, t: T) -> Result<Vec<f32>> {
        self.counts.readback(t.len);
        self.gpu.ctx.read(&self.view(t))
    }

    fn upload_u32(&mut self, u: U, values: &[u32]) -> Result<()> {
        self.counts.upload(values.len());
        self.gpu.ctx.write_u32(&self.view_u32(u), values)
    }

    fn run(&mut self, program: &Program) -> Result<()> {
        let dispatches = self.compiled(program)?.dispatches.len();
        self.counts.program(dispatches);
        self.gpu.submit(&self.compiled[&program.id()])
    }

    fn run_and_download(&mut self, program: &Program, t: T) -> Result<Vec<f32>> {
        let dispatches = self.compiled(program)?.dispatches.len();
        self.counts.program(dispatches);
        self.counts.readback_after_program(t.len);
        let view = self.view(t);
        let bytes = self.gpu.ctx.submit_and_read(Some(&self.compiled[&program.id()]), &view)?;
        Ok(bytemuck::cast_slice(&bytes).to_vec())
    }

    fn counters(&mut self) -> Result<Vec<u32>> {
        self.counts.readback(self.counters.len);
        self.gpu.ctx.read_u32(&self.counters)
    }

    fn set_counters(&mut self, counters: &[u32]) -> Result<()> {
        if counters.is_empty() {
            return Ok(());
        }
        self.counts.upload(counters.len());
        self.gpu.ctx.write_u32(&self.counters, counters)
    }

    fn counts(&self) -> ExecutorCounts {
        self.counts
    }

    fn set_fusion(&mut self, on: bool) {
        self.fuse = on;
    }

    fn fusion(&self) -> bool {
        self.fuse
    }
}
