//! What an executor has done since it was made: programs submitted, kernel
//! dispatches and compute passes recorded, host uploads and readbacks with
//! their bytes. `bench train` divides the counts over the env steps it
//! timed, so a change to a step's shape shows up as a number.

use serde::Serialize;

use super::graph::{Footprint, T, U};

/// Running totals of an executor's work (see the module docs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct ExecutorCounts {
    /// Queue submits on a wgpu adapter: one per program run, and one per
    /// readback but the one that follows its program in the same submit
    /// (`run_and_download`). The CPU twins count what a wgpu executor would
    /// submit for the same calls.
    pub submits: u64,
    /// Of the program submits, those whose command buffer a helper thread
    /// recorded ahead (`gpu::recorder`); the rest were recorded at the submit.
    pub recorded_ahead: u64,
    /// Programs run.
    pub programs: u64,
    /// Compute passes recorded: on wgpu one per dependency level of each
    /// program (a command buffer each; see `gpu::program`); the CPU twins
    /// count one per program.
    pub compute_passes: u64,
    /// Kernel dispatches (ops, on the CPU twins).
    pub dispatches: u64,
    /// The programs' dependency depths summed (`OpGraph::depth`, over the
    /// dispatches as recorded): the barriers the dependencies need, one
    /// before each level of a program but the first.
    pub dependency_levels: u64,
    /// Barrier points of the programs as a wgpu executor records them, by
    /// wgpu's rules from each dispatch's bindings
    /// (`DispatchList::barrier_points`); the CPU twins have none.
    pub barriers: u64,
    pub uploads: u64,
    pub upload_bytes: u64,
    /// Reads back to the host (each one waits for the work before it on a GPU).
    pub readbacks: u64,
    pub readback_bytes: u64,
}

impl ExecutorCounts {
    /// A program of `dispatches` dispatches in `depth` dependency levels,
    /// submitted, in one compute pass unless [`recorded`](Self::recorded) says otherwise.
    pub fn program(&mut self, dispatches: usize, depth: usize) {
        self.submits += 1;
        self.programs += 1;
        self.compute_passes += 1;
        self.dispatches += dispatches as u64;
        self.dependency_levels += depth as u64;
    }

    /// A program queued to ride with the next submit (`Executor::run_later`).
    pub fn queued_program(&mut self, dispatches: usize, depth: usize) {
        self.program(dispatches, depth);
        self.submits -= 1;
    }

    /// Queued programs submitted on their own (an upload needed them done first).
    pub fn queue_submitted(&mut self) {
        self.submits += 1;
    }

    /// The program just counted was recorded as `passes` compute passes with
    /// `barriers` barrier points (wgpu executors).
    pub fn recorded(&mut self, passes: usize, barriers: usize) {
        self.compute_passes += passes as u64 - 1;
        self.barriers += barriers as u64;
    }

    pub fn upload(&mut self, values: usize) {
        self.uploads += 1;
        self.upload_bytes += 4 * values as u64;
    }

    /// Barriers wgpu puts before copies, which only the wgpu executors
    /// count: one before each readback's copy and one before each command
    /// buffer of uploads (`gpu::upload`).
    pub fn copy_barriers(&mut self, copies: usize) {
        self.barriers += copies as u64;
    }

    /// A readback in a submit of its own.
    pub fn readback(&mut self, values: usize) {
        self.submits += 1;
        self.readback_after_program(values);
    }

    /// Several readbacks in one submit of their own.
    pub fn readbacks_in_one_submit(&mut self, values: impl IntoIterator<Item = usize>) {
        self.submits += 1;
        for n in values {
            self.readback_after_program(n);
        }
    }

    /// A readback in the submit of the program before it.
    pub fn readback_after_program(&mut self, values: usize) {
        self.readbacks += 1;
        self.readback_bytes += 4 * values as u64;
    }

    /// What happened between `earlier` and `self`.
    pub fn since(&self, earlier: &ExecutorCounts) -> ExecutorCounts {
        ExecutorCounts {
            submits: self.submits - earlier.submits,
            recorded_ahead: self.recorded_ahead - earlier.recorded_ahead,
            programs: self.programs - earlier.programs,
            compute_passes: self.compute_passes - earlier.compute_passes,
            dispatches: self.dispatches - earlier.dispatches,
            dependency_levels: self.dependency_levels - earlier.dependency_levels,
            barriers: self.barriers - earlier.barriers,
            uploads: self.uploads - earlier.uploads,
            upload_bytes: self.upload_bytes - earlier.upload_bytes,
            readbacks: self.readbacks - earlier.readbacks,
            readback_bytes: self.readback_bytes - earlier.readback_bytes,
        }
    }
}

/// What the programs queued for the next submit touch
/// (`Executor::run_later`): an upload into any of it must first submit
/// them, since wgpu writes every upload before the next submit's work.
/// And whether runs queue too until the next readback
/// (`Executor::defer_until_readback`).
#[derive(Clone, Debug, Default)]
pub struct Queued {
    footprint: Option<Footprint>,
    deferring: bool,
}

impl Queued {
    pub fn push(&mut self, footprint: &Footprint) {
        self.footprint.get_or_insert_with(Footprint::default).merge(footprint.clone());
    }

    /// Forgets the queue (it was submitted).
    pub fn submitted(&mut self) {
        self.footprint = None;
    }

    /// A readback submitted the queue, and runs stop queuing.
    pub fn read_back(&mut self) {
        self.submitted();
        self.deferring = false;
    }

    /// Runs queue until the next readback.
    pub fn defer_until_readback(&mut self) {
        self.deferring = true;
    }

    /// Whether a run now is to be queued.
    pub fn deferring(&self) -> bool {
        self.deferring
    }

    /// Whether an upload into `t` must wait for the queue.
    pub fn blocks(&self, t: T) -> bool {
        self.footprint.as_ref().is_some_and(|q| Footprint { writes: vec![t], ..Default::default() }.conflicts(q))
    }

    /// Whether an upload into `u` must wait for the queue.
    pub fn blocks_u32(&self, u: U) -> bool {
        self.footprint.as_ref().is_some_and(|q| Footprint { u32_writes: vec![u], ..Default::default() }.conflicts(q))
    }

    /// Whether setting the step counters must wait for the queue.
    pub fn blocks_counters(&self) -> bool {
        self.footprint.as_ref().is_some_and(|q| !q.counter_reads.is_empty() || !q.counter_writes.is_empty())
    }
}
