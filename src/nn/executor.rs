//! Executors run [`Program`]s over a [`Graph`](super::graph::Graph)'s tensors: the native CPU
//! twins ([`CpuExecutor`]) or a wgpu adapter (`GpuExecutor`).
//! Training code talks to this trait only, so one training loop serves every
//! executor.

use super::counts::ExecutorCounts;
use super::cpu_executor::{CpuExecutor, OpProfile};
use super::graph::{Program, T, U};
use crate::error::{Result, shape_error};

pub trait Executor {
    /// What runs the kernels (for logs and the progress bar).
    fn describe(&self) -> String;
    /// The wgpu adapter the executor runs on (none for the CPU twins).
    fn adapter(&self) -> Option<String> {
        None
    }
    /// Writes host values into a tensor (ordered before the next program).
    fn upload(&mut self, t: T, values: &[f32]) -> Result<()>;
    /// Reads a tensor back, waiting for the programs before it.
    fn download(&mut self, t: T) -> Result<Vec<f32>>;
    /// Reads several tensors back in one submit and one wait (a run's
    /// metrics), each as [`download`](Self::download) would.
    fn download_many(&mut self, ts: &[T]) -> Result<Vec<Vec<f32>>>;
    /// Writes host values into a u32 tensor (indices), ordered before the next program.
    fn upload_u32(&mut self, u: U, values: &[u32]) -> Result<()>;
    /// Runs a program (on a GPU: records and submits it, with any queued
    /// by [`run_later`](Self::run_later) before it; does not wait).
    fn run(&mut self, program: &Program) -> Result<()>;
    /// Runs a program that need not start at once (an episode end's
    /// return-model updates): on a GPU it is queued to ride with the next
    /// submit, a program's or a readback's, so it costs no submit of its
    /// own; an upload into anything it touches submits it first. Results
    /// are the same as [`run`](Self::run)'s. The CPU twins run it at once
    /// and count what a wgpu executor would submit.
    fn run_later(&mut self, program: &Program) -> Result<()>;
    /// Until the next readback, every [`run`](Self::run) is a
    /// [`run_later`](Self::run_later): a step whose results are read back
    /// at its end (a log row's metrics) costs one submit, the programs and
    /// the readback together, where a GPU would otherwise start the programs
    /// at once and submit the readback on its own.
    fn defer_until_readback(&mut self);
    /// Runs a program and reads `t` back after it (on a GPU: in one submit,
    /// the program and the copy to a staging buffer together), as a policy's
    /// action is read.
    fn run_and_download(&mut self, program: &Program, t: T) -> Result<Vec<f32>> {
        self.run(program)?;
        self.download(t)
    }
    /// The step counters (RNG streams, Adam step counts).
    fn counters(&mut self) -> Result<Vec<u32>>;
    fn set_counters(&mut self, counters: &[u32]) -> Result<()>;
    /// Starts timing every op (only the CPU twins can: a wgpu executor's ops
    /// run inside one submit). Returns whether profiling is on.
    fn start_profile(&mut self) -> bool {
        false
    }
    /// The op times gathered since `start_profile`.
    fn profile(&self) -> Option<&OpProfile> {
        None
    }
    /// What the executor has run and moved so far.
    fn counts(&self) -> ExecutorCounts;
    /// Nanoseconds the host has spent recording and submitting GPU work so
    /// far (`GpuContext::recording`); `None` on the CPU twins.
    fn host_recording_ns(&self) -> Option<u64> {
        None
    }
    /// Whether programs compiled from now on record runs of ops as one
    /// dispatch (`nn::fusion`; wgpu executors, by default on hardware GPUs
    /// and off on CPU adapters). The CPU twins always run every op.
    fn set_fusion(&mut self, _on: bool) {}
    /// Whether it fuses (see [`set_fusion`](Self::set_fusion)).
    fn fusion(&self) -> bool {
        false
    }
    /// Whether each program's next command buffer is recorded on a helper
    /// thread after it is submitted (`gpu::recorder`; wgpu executors). The
    /// CPU twins record nothing.
    fn set_record_ahead(&mut self, _on: bool) {}
    /// Whether it records ahead (see [`set_record_ahead`](Self::set_record_ahead)).
    fn record_ahead(&self) -> bool {
        false
    }
    /// Whether programs compiled from now on record each dependency level
    /// as a command buffer of its own, so that wgpu puts a barrier only
    /// between levels (`gpu::program`; wgpu executors, by default on
    /// hardware GPUs and off on CPU adapters), or a whole program as one.
    fn set_level_passes(&mut self, _on: bool) {}
    /// Whether it does (see [`set_level_passes`](Self::set_level_passes)).
    fn level_passes(&self) -> bool {
        false
    }
    /// The conv forward kernel of programs compiled from now on (wgpu
    /// executors; `None`: the adapter's default, `ConvForwardKernel::for_adapter`).
    fn set_conv_forward(&mut self, _kernel: Option<crate::kernels::conv::ConvForwardKernel>) {}
    /// The kernel chosen (see [`set_conv_forward`](Self::set_conv_forward)); `None` for the adapter's default.
    fn conv_forward(&self) -> Option<crate::kernels::conv::ConvForwardKernel> {
        None
    }
}

impl CpuExecutor {
    /// Counts the submit of queued programs that an upload into `blocked` needs.
    fn before_upload(&mut self, blocked: bool) {
        if blocked {
            self.counts.queue_submitted();
            self.queued.submitted();
        }
    }
}

impl Executor for CpuExecutor {
    fn describe(&self) -> String {
        format!("native CPU twins ({} threads, {})", rayon::current_num_threads(), crate::kernels::simd::level().name())
    }

    fn upload(&mut self, t: T, values: &[f32]) -> Result<()> {
        self.before_upload(self.queued.blocks(t));
        self.counts.upload(values.len());
        self.set(t, values)
    }

    fn download(&mut self, t: T) -> Result<Vec<f32>> {
        self.queued.read_back();
        self.counts.readback(t.len);
        Ok(self.get(t).to_vec())
    }

    fn download_many(&mut self, ts: &[T]) -> Result<Vec<Vec<f32>>> {
        self.queued.read_back();
        self.counts.readbacks_in_one_submit(ts.iter().map(|t| t.len));
        Ok(ts.iter().map(|&t| self.get(t).to_vec()).collect())
    }

    fn run_and_download(&mut self, program: &Program, t: T) -> Result<Vec<f32>> {
        self.queued.read_back();
        self.counts.program(program.ops.len(), program.op_graph().depth);
        CpuExecutor::run(self, program)?;
        self.counts.readback_after_program(t.len);
        Ok(self.get(t).to_vec())
    }

    fn upload_u32(&mut self, u: U, values: &[u32]) -> Result<()> {
        if values.len() != u.len {
            return Err(shape_error(
                "upload",
                format!("{} values for a u32 tensor of {}", values.len(), u.len),
                format!("{u:?}"),
            ));
        }
        self.before_upload(self.queued.blocks_u32(u));
        self.counts.upload(values.len());
        self.indices[u.offset..u.offset + u.len].copy_from_slice(values);
        Ok(())
    }

    fn run(&mut self, program: &Program) -> Result<()> {
        if self.queued.deferring() {
            return self.run_later(program);
        }
        self.queued.submitted();
        self.counts.program(program.ops.len(), program.op_graph().depth);
        CpuExecutor::run(self, program)
    }

    fn run_later(&mut self, program: &Program) -> Result<()> {
        self.counts.queued_program(program.ops.len(), program.op_graph().depth);
        self.queued.push(program.footprint());
        CpuExecutor::run(self, program)
    }

    fn defer_until_readback(&mut self) {
        self.queued.defer_until_readback();
    }

    fn counters(&mut self) -> Result<Vec<u32>> {
        self.queued.read_back();
        self.counts.readback(self.counters.len());
        Ok(self.counters.clone())
    }

    fn set_counters(&mut self, counters: &[u32]) -> Result<()> {
        self.before_upload(self.queued.blocks_counters());
        self.counts.upload(counters.len());
        self.counters.copy_from_slice(counters);
        Ok(())
    }

    fn start_profile(&mut self) -> bool {
        self.profile = Some(OpProfile::default());
        true
    }

    fn profile(&self) -> Option<&OpProfile> {
        self.profile.as_ref()
    }

    fn counts(&self) -> ExecutorCounts {
        self.counts
    }
}
