//! Programs on a wgpu adapter. The graph's f32 arena is one storage buffer
//! per region (a tensor, or tensors bound together; see `Graph::regions`),
//! and so is its u32 arena; the step counters are one buffer. Every tensor
//! is a view into its region's buffer. Each [`Program`] is compiled
//! once, on first use, into the kernels' dispatches with their bind groups
//! (see `gpu::program`), ordered by dependency level, then replayed in one
//! submit per run (or with the next submit: `Executor::run_later`).

use std::collections::HashMap;
use std::sync::Arc;

use super::counts::{ExecutorCounts, Queued};
use super::executor::Executor;
use super::fusion;
use super::graph::{Footprint, Graph, Op, OpGraph, Program, T, U};
use super::operands::{ArenaBuffers, ConvBanks, GpuOpContext};
use crate::error::Result;
use crate::gpu::program::Readback;
use crate::gpu::recorder::Recorder;
use crate::gpu::upload::Uploads;
use crate::gpu::{self, DType, Gpu, GpuContext, GpuTensor, Work};
use crate::kernels::optim;

pub struct GpuExecutor {
    gpu: Gpu,
    arena: ArenaBuffers,
    indices: ArenaBuffers,
    counters: GpuTensor,
    /// Compiled programs by [`Program::id`], with their dependency depth
    /// over the dispatches as recorded and their barrier points.
    compiled: HashMap<u64, Compiled>,
    /// Records each program's next command buffer on a helper thread after
    /// it is submitted (`gpu::recorder`); `None`: recorded at each submit.
    /// On by default: on a GPU it takes the recording off the host's path
    /// between steps, and on lavapipe it measured neither faster nor slower
    /// (BENCHMARKS.md).
    recorder: Option<Recorder>,
    banks: ConvBanks,
    counts: ExecutorCounts,
    /// Command buffers of programs queued by `run_later`, submitted with the
    /// next submit, and what those programs touch.
    queued_buffers: Vec<wgpu::CommandBuffer>,
    queued: Queued,
    /// Uploads since the last program queued or submitted, as copies that
    /// go before the next one (`gpu::upload`).
    uploads: Uploads,
    /// Mappable buffers that `run_and_download` copies a tensor into, one
    /// per tensor (by [`readback_of`](Self::readback_of)'s tag), reused.
    readback_buffers: HashMap<u64, Arc<wgpu::Buffer>>,
    /// Record runs of ops as one dispatch where `nn::fusion` can. On by
    /// default on hardware GPUs, where each dispatch costs a launch and a
    /// barrier; off on CPU adapters (lavapipe), which run dispatches back to
    /// back at little cost per dispatch and ran the fused kernels slower
    /// (BENCHMARKS.md). Off, every op is its own dispatch.
    fuse: bool,
    /// Record each dependency level of a program as a command buffer of its
    /// own (a barrier only between levels; `gpu::program`). On by default on
    /// hardware GPUs; off on CPU adapters, which run dispatches one after
    /// another whatever the barriers (it measured neither faster nor slower
    /// there; BENCHMARKS.md). Off, a program is one command buffer, its
    /// dispatches still in level order.
    level_passes: bool,
}

/// A program as the executor records it.
struct Compiled {
    /// The dispatches, ordered by dependency level (a command buffer per
    /// level where `level_passes` was on when it was compiled).
    list: Arc<gpu::DispatchList>,
    /// The dependency depth over the dispatches.
    depth: usize,
    /// Barrier points per run ([`gpu::DispatchList::barrier_points`]).
    barriers: usize,
}

impl GpuExecutor {
    pub fn new(ctx: Arc<GpuContext>, graph: &Graph) -> Result<Self> {
        // Fusion and a command buffer per level pay on hardware GPUs (see the fields).
        let hardware = !ctx.adapter.is_cpu_adapter();
        let gpu = Gpu::new(ctx);
        let layout = graph.arena_layout();
        let arena = ArenaBuffers::new(&gpu.ctx, "graph arena", &layout.regions, DType::F32)?;
        let indices = ArenaBuffers::new(&gpu.ctx, "graph indices", &layout.u32_regions, DType::U32)?;
        let counters = gpu.ctx.tensor("step counters", layout.counters, DType::U32)?;
        let recorder = Some(Recorder::new(gpu.ctx.device.clone()));
        let uploads = Uploads::new(gpu.ctx.device.clone());
        Ok(GpuExecutor {
            gpu,
            arena,
            indices,
            counters,
            compiled: HashMap::new(),
            recorder,
            banks: ConvBanks::default(),
            counts: ExecutorCounts::default(),
            queued_buffers: Vec::new(),
            queued: Queued::default(),
            uploads,
            readback_buffers: HashMap::new(),
            fuse: hardware,
            level_passes: hardware,
        })
    }

    fn view(&self, t: T) -> Result<GpuTensor> {
        self.arena.view(t.offset, t.len)
    }

    fn view_u32(&self, u: U) -> Result<GpuTensor> {
        self.indices.view(u.offset, u.len)
    }

    /// The program as recorded, compiled on first use: its dispatches in
    /// dependency levels, independent ones together.
    fn compiled(&mut self, program: &Program) -> Result<&Compiled> {
        if !self.compiled.contains_key(&program.id()) {
            let (dispatches, footprints) = self.compile(program)?;
            let order = OpGraph::of_footprints(&footprints);
            let list = gpu::DispatchList::by_level(dispatches, &order.levels, self.level_passes);
            let barriers = list.barrier_points();
            self.compiled.insert(program.id(), Compiled { list: Arc::new(list), depth: order.depth, barriers });
        }
        Ok(&self.compiled[&program.id()])
    }

    /// The program's command buffers, counted (as a submit of its own
    /// unless `queued`): recorded ahead where they were, else now.
    fn prepare_run(
        &mut self,
        program: &Program,
        queued: bool,
    ) -> Result<(Arc<gpu::DispatchList>, Vec<wgpu::CommandBuffer>)> {
        self.prepare_run_with(program, queued, None)
    }

    /// [`prepare_run`](Self::prepare_run), with `readback`'s copy recorded after the program.
    fn prepare_run_with(
        &mut self,
        program: &Program,
        queued: bool,
        readback: Option<&(u64, Readback)>,
    ) -> Result<(Arc<gpu::DispatchList>, Vec<wgpu::CommandBuffer>)> {
        let compiled = self.compiled(program)?;
        let (list, depth, barriers) = (Arc::clone(&compiled.list), compiled.depth, compiled.barriers);
        if queued {
            self.counts.queued_program(list.dispatches.len(), depth);
        } else {
            self.counts.program(list.dispatches.len(), depth);
        }
        self.counts.recorded(list.command_buffer_count(), barriers);
        // Taking what the helper recorded ahead may wait for it: not the stepping thread's recording.
        let key = (program.id(), readback.map_or(0, |(tag, _)| *tag));
        let recorded = match &mut self.recorder {
            Some(recorder) => recorder.take(key)?,
            None => None,
        };
        self.counts.recorded_ahead += recorded.is_some() as u64;
        let ctx = &self.gpu.ctx;
        let readback = readback.map(|(_, r)| r);
        let buffers = match recorded {
            Some(buffers) => buffers,
            None => ctx.recording(|| ctx.scoped("recording a program", || list.record_with(&ctx.device, readback)))?,
        };
        Ok((list, buffers))
    }

    /// The uploads so far, in order after the programs queued before them.
    fn queue_uploads(&mut self) {
        let uploads = &mut self.uploads;
        if let Some(copies) = self.gpu.ctx.recording(|| uploads.take()) {
            self.counts.copy_barriers(1);
            self.queued_buffers.push(copies);
        }
    }

    /// The queued programs' and uploads' command buffers, to go first in the next submit.
    fn take_queued(&mut self) -> Vec<wgpu::CommandBuffer> {
        self.queue_uploads();
        self.queued.submitted();
        std::mem::take(&mut self.queued_buffers)
    }

    /// Submits the queued programs on their own (an upload needs them done first).
    fn submit_queued(&mut self) -> Result<()> {
        // Uploads alone wait for the next submit (as `write_buffer`'s would).
        if self.queued_buffers.is_empty() {
            return Ok(());
        }
        let buffers = self.take_queued();
        self.counts.queue_submitted();
        let ctx = &self.gpu.ctx;
        ctx.scoped("submitting queued programs", || ctx.queue.submit(buffers))?;
        Ok(())
    }

    /// The work a readback submits before its copies: the queued programs.
    /// Runs stop being deferred.
    fn queued_work(&mut self) -> Work {
        self.queued.read_back();
        match self.take_queued() {
            buffers if buffers.is_empty() => Work::Nothing,
            buffers => Work::Recorded(buffers),
        }
    }

    /// After a submit: the program's next command buffer, recorded ahead.
    fn record_next(&mut self, program: &Program, list: &Arc<gpu::DispatchList>) {
        if let Some(recorder) = &mut self.recorder {
            recorder.prepare((program.id(), 0), list, None);
        }
    }

    /// The readback of `t` after a program: a mappable buffer kept for that
    /// tensor, so the copy is recorded ahead with the program. Its tag
    /// names the tensor (never 0, which is no readback).
    fn readback_of(&mut self, t: T) -> Result<(u64, Readback)> {
        let src = self.view(t)?;
        let tag = ((t.offset as u64) << 32 | t.len as u64) + 1;
        let staging = match self.readback_buffers.get(&tag) {
            Some(b) => Arc::clone(b),
            None => {
                let buffer = self.gpu.ctx.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("readback after a program"),
                    size: src.bytes().max(4),
                    usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                });
                let buffer = Arc::new(buffer);
                self.readback_buffers.insert(tag, Arc::clone(&buffer));
                buffer
            }
        };
        Ok((tag, Readback { src, staging }))
    }

    /// The program's dispatches in program order, each with the merged footprint of the ops it runs.
    fn compile(&mut self, program: &Program) -> Result<(Vec<gpu::Dispatch>, Vec<Footprint>)> {
        let mut ctx = GpuOpContext {
            gpu: &self.gpu,
            counters: &self.counters,
            arena: &self.arena,
            indices: &self.indices,
            banks: &mut self.banks,
            seed: 0,
        };
        compile_dispatches(&mut ctx, program, self.fuse)
    }
}

/// `program`'s dispatches over `ctx`'s views, in program order (fused where
/// `fuse`), each with the merged footprint of the ops it runs.
pub(super) fn compile_dispatches(
    ctx: &mut GpuOpContext,
    program: &Program,
    fuse: bool,
) -> Result<(Vec<gpu::Dispatch>, Vec<Footprint>)> {
    let mut out = Vec::new();
    let mut footprints = Vec::new();
    let hoisted = if fuse { fusion::hoistable_increments(&program.ops) } else { Vec::new() };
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
        footprints.push(Footprint::of(hoisted.iter().map(|&i| &program.ops[i])));
        program.ops.iter().enumerate().filter(|(i, _)| !hoisted.contains(i)).map(|(_, op)| op.clone()).collect()
    };
    let mut i = 0;
    while i < ops.len() {
        let fused = if fuse { fusion::fused_dispatch(&ops[i..], ctx)? } else { None };
        let (dispatch, covered) = match fused {
            Some(fused) => fused,
            None => (ops[i].gpu_dispatch(ctx)?, 1),
        };
        out.push(dispatch);
        footprints.push(Footprint::of(&ops[i..i + covered]));
        i += covered;
    }
    Ok((out, footprints))
}

impl Executor for GpuExecutor {
    fn describe(&self) -> String {
        format!("wgpu adapter {}", self.gpu.ctx.adapter.label())
    }

    fn adapter(&self) -> Option<String> {
        Some(self.gpu.ctx.adapter.label())
    }

    fn upload(&mut self, t: T, values: &[f32]) -> Result<()> {
        if self.queued.blocks(t) {
            self.submit_queued()?;
        }
        self.counts.upload(values.len());
        let view = self.view(t)?;
        let uploads = &mut self.uploads;
        self.gpu.ctx.recording(|| uploads.write(&view, values))
    }

    fn download(&mut self, t: T) -> Result<Vec<f32>> {
        self.counts.readback(t.len);
        self.counts.copy_barriers(1);
        let (work, view) = (self.queued_work(), self.view(t)?);
        Ok(bytemuck::cast_slice(&self.gpu.ctx.submit_and_read(work, &view)?).to_vec())
    }

    fn download_many(&mut self, ts: &[T]) -> Result<Vec<Vec<f32>>> {
        self.counts.readbacks_in_one_submit(ts.iter().map(|t| t.len));
        self.counts.copy_barriers(ts.len());
        let views = ts.iter().map(|&t| self.view(t)).collect::<Result<Vec<GpuTensor>>>()?;
        let work = self.queued_work();
        self.gpu.ctx.submit_and_read_many(work, &views)
    }

    fn upload_u32(&mut self, u: U, values: &[u32]) -> Result<()> {
        if self.queued.blocks_u32(u) {
            self.submit_queued()?;
        }
        self.counts.upload(values.len());
        let view = self.view_u32(u)?;
        let uploads = &mut self.uploads;
        self.gpu.ctx.recording(|| uploads.write(&view, values))
    }

    fn run(&mut self, program: &Program) -> Result<()> {
        if self.queued.deferring() {
            return self.run_later(program);
        }
        let (list, buffers) = self.prepare_run(program, false)?;
        let buffers: Vec<_> = self.take_queued().into_iter().chain(buffers).collect();
        let ctx = &self.gpu.ctx;
        ctx.scoped("submitting a program", || ctx.queue.submit(buffers))?;
        self.record_next(program, &list);
        Ok(())
    }

    fn run_later(&mut self, program: &Program) -> Result<()> {
        let (list, buffers) = self.prepare_run(program, true)?;
        self.queue_uploads();
        self.queued_buffers.extend(buffers);
        self.queued.push(program.footprint());
        self.record_next(program, &list);
        Ok(())
    }

    fn defer_until_readback(&mut self) {
        self.queued.defer_until_readback();
    }

    fn run_and_download(&mut self, program: &Program, t: T) -> Result<Vec<f32>> {
        self.queued.read_back();
        let readback = self.readback_of(t)?;
        let (list, buffers) = self.prepare_run_with(program, false, Some(&readback))?;
        self.counts.readback_after_program(t.len);
        self.counts.copy_barriers(1);
        let buffers: Vec<_> = self.take_queued().into_iter().chain(buffers).collect();
        // Submitted: the helper records the next run, readback included, while this one computes.
        let ctx = Arc::clone(&self.gpu.ctx);
        let bytes = ctx.submit_and_map(buffers, &readback.1, || {
            if let Some(recorder) = &mut self.recorder {
                recorder.prepare((program.id(), readback.0), &list, Some(&readback.1));
            }
        })?;
        Ok(bytemuck::cast_slice(&bytes).to_vec())
    }

    fn counters(&mut self) -> Result<Vec<u32>> {
        self.counts.readback(self.counters.len);
        self.counts.copy_barriers(1);
        let work = self.queued_work();
        Ok(bytemuck::cast_slice(&self.gpu.ctx.submit_and_read(work, &self.counters)?).to_vec())
    }

    fn set_counters(&mut self, counters: &[u32]) -> Result<()> {
        if counters.is_empty() {
            return Ok(());
        }
        if self.queued.blocks_counters() {
            self.submit_queued()?;
        }
        self.counts.upload(counters.len());
        self.gpu.ctx.write_u32(&self.counters, counters)
    }

    fn counts(&self) -> ExecutorCounts {
        self.counts
    }

    fn host_recording_ns(&self) -> Option<u64> {
        Some(self.gpu.ctx.host_recording_ns())
    }

    fn set_fusion(&mut self, on: bool) {
        self.fuse = on;
    }

    fn fusion(&self) -> bool {
        self.fuse
    }

    fn set_record_ahead(&mut self, on: bool) {
        if on != self.recorder.is_some() {
            self.recorder = on.then(|| Recorder::new(self.gpu.ctx.device.clone()));
        }
    }

    fn record_ahead(&self) -> bool {
        self.recorder.is_some()
    }

    fn set_level_passes(&mut self, on: bool) {
        self.level_passes = on;
    }

    fn level_passes(&self) -> bool {
        self.level_passes
    }

    fn set_conv_forward(&mut self, kernel: Option<crate::kernels::conv::ConvForwardKernel>) {
        self.banks.set_forward_kernel(kernel);
    }

    fn conv_forward(&self) -> Option<crate::kernels::conv::ConvForwardKernel> {
        self.banks.forward_kernel()
    }
}

impl Drop for GpuExecutor {
    /// Queued programs still run: nothing the caller asked for is dropped.
    fn drop(&mut self) {
        let _ = self.submit_queued();
    }
}
