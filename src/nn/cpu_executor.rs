//! The native CPU executor: runs [`Program`]s with the kernels' CPU twins on
//! host memory laid out as the [`Graph`] says, each program's independent
//! ops at the same time (see [`OpGraph`]).

use crate::error::{Result, shape_error};
use crate::kernels::denormals;

use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};

use super::graph::{Graph, Op, OpGraph, Program, T, U};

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

/// The executor's three arenas as raw parts, so that independent ops of a
/// program can run on two threads at once. An op's CPU call gets its
/// operands from here as slices (see [`Op::run_cpu`]).
#[derive(Clone, Copy)]
pub(super) struct Arena {
    data: *mut f32,
    data_len: usize,
    indices: *mut u32,
    indices_len: usize,
    counters: *mut u32,
    counters_len: usize,
}

// SAFETY: an Arena is only shared between threads by `run_overlapped`, which
// runs at the same time only ops that the program's OpGraph shows to touch
// disjoint memory.
unsafe impl Send for Arena {}
unsafe impl Sync for Arena {}

impl Arena {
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

impl CpuExecutor {
    pub fn new(graph: &Graph) -> Self {
        CpuExecutor {
            data: vec![0.0; graph.f32_len()],
            indices: vec![0; graph.u32_len()],
            counters: vec![0; graph.counters() as usize],
            profile: None,
            overlap_ops: true,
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

    fn arena(&mut self) -> Arena {
        Arena {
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
    arena: Arena,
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
fn run_overlapped(arena: Arena, program: &Program) -> Result<()> {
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
unsafe fn run_op(arena: Arena, op: &Op) -> Result<()> {
    unsafe { op.run_cpu(&arena) }
}
