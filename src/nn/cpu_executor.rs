//! The native CPU executor: runs [`Program`]s with the kernels' CPU twins on
//! host memory laid out as the [`Graph`] says, each program's independent
//! ops at the same time (see [`OpGraph`]).

use crate::error::{Result, shape_error};
use crate::kernels::denormals;

use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};

use super::counts::{ExecutorCounts, Queued};
use super::graph::{Graph, Op, OpGraph, Program, T};
use super::operands::CpuArena;

/// Runs programs with the kernels' CPU twins, on host memory laid out as the graph says.
#[derive(Clone)]
pub struct CpuExecutor {
    pub data: Vec<f32>,
    pub indices: Vec<u32>,
    pub counters: Vec<u32>,
    /// Wall time per op while profiling is on (`bench train --profile`).
    pub profile: Option<OpProfile>,
    /// Run a program's independent ops at the same time (see [`OpGraph`]);
    /// off, ops run one by one in program order. Either way gives the same
    /// bits.
    pub overlap_ops: bool,
    /// What has run and moved through the [`Executor`](super::executor::Executor) interface.
    pub counts: ExecutorCounts,
    /// What programs queued by `run_later` touch, to count the submits a
    /// wgpu executor would make for the same calls.
    pub(super) queued: Queued,
}

/// Time spent per (program, op, shape), for finding the CPU twins' hot spots.
#[derive(Clone, Debug, Default)]
pub struct OpProfile {
    /// (program, op and shape) -> (seconds, calls)
    pub entries: std::collections::HashMap<(&'static str, String), (f64, u64)>,
}

impl OpProfile {
    /// Rows sorted by total time, largest first: (program, op, seconds, calls).
    pub fn rows(&self) -> Vec<(&'static str, String, f64, u64)> {
        let mut rows: Vec<_> = self.entries.iter().map(|((p, o), &(s, n))| (*p, o.clone(), s, n)).collect();
        rows.sort_by(|a, b| b.2.total_cmp(&a.2));
        rows
    }
}

impl CpuExecutor {
    pub fn new(graph: &Graph) -> Self {
        CpuExecutor {
            data: vec![0.0; graph.f32_len()],
            indices: vec![0; graph.u32_len()],
            counters: vec![0; graph.counters() as usize],
            profile: None,
            overlap_ops: true,
            counts: ExecutorCounts::default(),
            queued: Queued::default(),
        }
    }

    pub fn get(&self, t: T) -> &[f32] {
        &self.data[t.offset..t.offset + t.len]
    }

    pub fn get_mut(&mut self, t: T) -> &mut [f32] {
        &mut self.data[t.offset..t.offset + t.len]
    }

    pub fn set(&mut self, t: T, values: &[f32]) -> Result<()> {
        if values.len() != t.len {
            return Err(shape_error(
                "upload",
                format!("{} values for a tensor of {}", values.len(), t.len),
                format!("{t:?}"),
            ));
        }
        self.get_mut(t).copy_from_slice(values);
        Ok(())
    }

    fn arena(&mut self) -> CpuArena {
        CpuArena {
            data: self.data.as_mut_ptr(),
            data_len: self.data.len(),
            indices: self.indices.as_mut_ptr(),
            indices_len: self.indices.len(),
            counters: self.counters.as_mut_ptr(),
            counters_len: self.counters.len(),
        }
    }

    /// Runs `program`: its ops in order, or independent ops at once where
    /// `overlap_ops` is on (the same bits either way).
    ///
    /// A program that is not small runs on one of rayon's worker threads: the
    /// twins split large ops across the pool, and from a worker a split costs
    /// no cross-thread wake-up, where from the caller's thread every op would
    /// pay one. Subnormals are flushed to zero while a program runs (see
    /// [`crate::kernels::denormals`]).
    pub fn run(&mut self, program: &Program) -> Result<()> {
        if rayon::current_thread_index().is_none() && !program.is_small() {
            denormals::on_rayon_pool();
            return rayon::scope(|_| self.run(program));
        }
        let _flush = denormals::FlushDenormals::on_this_thread();
        if self.profile.is_some() {
            return self.run_profiled(program);
        }
        let arena = self.arena();
        if self.overlap_ops && !program.is_small() {
            return run_overlapped(arena, program);
        }
        // SAFETY: one program on this thread; see `run_op`.
        program.ops.iter().try_for_each(|op| unsafe { run_op(arena, op) })
    }

    /// Runs one op alone (for tests of what each op touches).
    pub fn run_op(&mut self, op: &Op) -> Result<()> {
        let _flush = denormals::FlushDenormals::on_this_thread();
        let arena = self.arena();
        // SAFETY: one op on this thread, the arenas borrowed mutably for it.
        unsafe { run_op(arena, op) }
    }

    fn run_profiled(&mut self, program: &Program) -> Result<()> {
        let arena = self.arena();
        for op in &program.ops {
            let start = std::time::Instant::now();
            // SAFETY: one program on one thread; see `run_op`.
            unsafe { run_op(arena, op)? };
            let seconds = start.elapsed().as_secs_f64();
            let entry = self.profile.get_or_insert_default().entries.entry((program.name, op.label())).or_default();
            entry.0 += seconds;
            entry.1 += 1;
        }
        Ok(())
    }
}

/// A program in flight on the pool: how many unfinished ops each op still
/// waits for, and the first error.
struct Schedule<'a> {
    arena: CpuArena,
    ops: &'a [Op],
    graph: &'a OpGraph,
    waiting: Vec<AtomicU32>,
    failed: AtomicBool,
    error: Mutex<Option<crate::error::Error>>,
}

/// Runs a program's ops as their dependencies allow: each op starts once
/// every earlier op it conflicts with has finished, on whichever worker is
/// free. In a backward pass, for example, a layer's weight gradient runs
/// beside the next layer's input gradient.
fn run_overlapped(arena: CpuArena, program: &Program) -> Result<()> {
    let graph = program.op_graph();
    let schedule = Schedule {
        arena,
        ops: &program.ops,
        graph,
        waiting: graph.waits_for.iter().map(|&n| AtomicU32::new(n)).collect(),
        failed: AtomicBool::new(false),
        error: Mutex::new(None),
    };
    let schedule = &schedule;
    rayon::scope(|s| {
        for (i, _) in graph.waits_for.iter().enumerate().filter(|(_, n)| **n == 0) {
            s.spawn(move |s| run_from(s, schedule, i));
        }
    });
    match schedule.error.lock().expect("no op panicked while holding the error").take() {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

/// Runs op `i`, then whatever it was the last wait of: the first such op on
/// this thread (the chain goes on without a hand-off), the others spawned.
fn run_from<'s>(s: &rayon::Scope<'s>, schedule: &'s Schedule<'s>, first: usize) {
    let mut i = first;
    loop {
        if schedule.failed.load(Ordering::Acquire) {
            return;
        }
        // SAFETY: every op that conflicts with op i has finished (its
        // decrement of `waiting` happened before this op was released), and
        // ops that run meanwhile touch memory disjoint from op i's.
        if let Err(e) = unsafe { run_op(schedule.arena, &schedule.ops[i]) } {
            schedule.error.lock().expect("no op panicked while holding the error").get_or_insert(e);
            schedule.failed.store(true, Ordering::Release);
            return;
        }
        let mut next = None;
        for &d in &schedule.graph.dependents[i] {
            let d = d as usize;
            if schedule.waiting[d].fetch_sub(1, Ordering::AcqRel) == 1 {
                match next {
                    None => next = Some(d),
                    Some(_) => s.spawn(move |s| run_from(s, schedule, d)),
                }
            }
        }
        match next {
            Some(n) => i = n,
            None => return,
        }
    }
}

/// Runs one op with its CPU twin (see [`Op::run_cpu`]).
///
/// # Safety
/// As [`Op::run_cpu`]: the arenas are live, and no other thread touches what
/// this op writes, nor writes what it reads, while it runs.
unsafe fn run_op(arena: CpuArena, op: &Op) -> Result<()> {
    unsafe { op.run_cpu(&arena) }
}
