//! The native CPU executor: runs [`Program`]s with the kernels' CPU twins on
//! host memory laid out as the [`Graph`] says, each program's independent
//! ops at the same time (see [`OpGraph`]).

use crate::error::{Result, shape_error};
use crate::kernels::{conv, denormals, dense, elementwise, loss, lstm, optim, policy, reduce, replay, rng};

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
/// program can run on two threads at once.
#[derive(Clone, Copy)]
struct Arena {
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

/// Runs one op with its CPU twin.
///
/// # Safety
/// `arena` must point at live arenas of the stated lengths, and no other
/// thread may touch what this op writes, nor write what it reads, while it
/// runs (one op at a time, or ops the program's [`OpGraph`] leaves free to
/// overlap).
unsafe fn run_op(arena: Arena, op: &Op) -> Result<()> {
    let Arena { data, data_len, indices, indices_len, counters, counters_len } = arena;
    let check = |t: &T| assert!(t.offset + t.len <= data_len, "tensor {t:?} outside the arena of {data_len}");
    let check_u =
        |u: &U| assert!(u.offset + u.len <= indices_len, "u32 tensor {u:?} outside the arena of {indices_len}");
    let check_slot =
        |slot: u32| assert!((slot as usize) < counters_len, "counter slot {slot} outside the {counters_len} counters");
    // SAFETY: every range is inside its arena (checked at each use), and
    // Program::push has checked that written ranges overlap no other operand
    // of the same op, so no &mut aliases a & or another &mut.
    let r = |t: T| -> &[f32] {
        check(&t);
        unsafe { std::slice::from_raw_parts(data.add(t.offset), t.len) }
    };
    let w = |t: T| -> &mut [f32] {
        check(&t);
        unsafe { std::slice::from_raw_parts_mut(data.add(t.offset), t.len) }
    };
    let ur = |u: U| -> &[u32] {
        check_u(&u);
        unsafe { std::slice::from_raw_parts(indices.add(u.offset), u.len) }
    };
    let uw = |u: U| -> &mut [u32] {
        check_u(&u);
        unsafe { std::slice::from_raw_parts_mut(indices.add(u.offset), u.len) }
    };
    let counter = |slot: u32| -> u32 {
        check_slot(slot);
        unsafe { *counters.add(slot as usize) }
    };
    let increment = |slot: u32| {
        check_slot(slot);
        unsafe {
            let c = counters.add(slot as usize);
            *c = (*c).wrapping_add(1);
        }
    };
    match op.clone() {
        Op::Matmul { a, b, bias, c, shape, act, accumulate } => {
            dense::cpu::matmul(r(a), r(b), bias.map(r), w(c), shape, act, accumulate)?
        }
        Op::ActivationBackward { y, dy, dz, act } => dense::cpu::activation_backward(r(y), r(dy), w(dz), act),
        Op::SumRows { x, out, rows, cols, scale, accumulate } => {
            reduce::cpu::sum_rows(r(x), w(out), rows, cols, scale, accumulate)
        }
        Op::SumAll { x, out, scale } => w(out)[0] = reduce::cpu::sum_all(r(x), scale),
        Op::Fill { out, value } => reduce::cpu::fill(w(out), value),
        Op::ConvForward { bank, x, w: wt, bias, y, argmax, batch } => {
            conv::cpu::conv_bank_forward(&bank, r(x), r(wt), r(bias), w(y), uw(argmax), batch)?
        }
        Op::ConvBackwardFilter { bank, x, y, dy, argmax, dw, dbias, batch } => {
            conv::cpu::conv_bank_backward_filter(&bank, r(x), r(y), r(dy), ur(argmax), w(dw), w(dbias), batch)?
        }
        Op::ConvBackwardInput { bank, w: wt, y, dy, argmax, dx, batch } => {
            conv::cpu::conv_bank_backward_input(&bank, r(wt), r(y), r(dy), ur(argmax), w(dx), batch)?
        }
        Op::HighwayForward { h, x, y } => elementwise::cpu::highway_forward(r(h), r(x), w(y)),
        Op::HighwayBackward { h, x, dy, dh, dx } => elementwise::cpu::highway_backward(r(h), r(x), r(dy), w(dh), w(dx)),
        Op::PairwiseForward { a, b, out } => elementwise::cpu::pairwise_forward(r(a), r(b), w(out)),
        Op::PairwiseBackward { a, b, dout, da, db } => {
            elementwise::cpu::pairwise_backward(r(a), r(b), r(dout), w(da), w(db))
        }
        Op::CopyCols { src, dst, shape } => elementwise::cpu::copy_cols(r(src), w(dst), shape)?,
        Op::Dropout { x, out, rate, key } => {
            elementwise::cpu::dropout(r(x), w(out), rate, key, counter(key.counter_slot))
        }
        Op::MseLoss { pred, target, grad, loss, weight } => {
            w(loss)[0] = loss::cpu::mse_loss(r(pred), r(target), w(grad), weight)
        }
        Op::KlNormal { mu, log_sigma, dmu, dlog_sigma, loss, rows, clip, weight } => {
            w(loss)[0] = loss::cpu::kl_normal(r(mu), r(log_sigma), w(dmu), w(dlog_sigma), rows, clip, weight)
        }
        Op::ReparamForward { mu, log_sigma, z, eps, noise_clip, clip, key } => loss::cpu::reparam_forward(
            r(mu),
            r(log_sigma),
            w(z),
            w(eps),
            noise_clip,
            clip,
            key,
            counter(key.counter_slot),
        ),
        Op::ReparamBackward { log_sigma, eps, dz, dmu, dlog_sigma, clip, accumulate } => {
            loss::cpu::reparam_backward(r(log_sigma), r(eps), r(dz), w(dmu), w(dlog_sigma), clip, accumulate)
        }
        Op::RngFill { out, key, dist } => rng::cpu::rng_fill(w(out), key, counter(key.counter_slot), dist),
        Op::Adam { counter_slot, grad, param, m, v, cfg } => {
            optim::cpu::adam(counter(counter_slot), r(grad), w(param), w(m), w(v), cfg)
        }
        Op::CounterIncrement { slot } => increment(slot),
        Op::Polyak { source, target, tau } => optim::cpu::polyak(r(source), w(target), tau),
        Op::TdTarget { reward, done, q_next, y, gamma } => {
            loss::cpu::td_target(r(reward), r(done), r(q_next), w(y), gamma)
        }
        Op::Minimum { a, b, out } => elementwise::cpu::minimum(r(a), r(b), w(out)),
        Op::AddClamp { a, b, out, lo, hi } => elementwise::cpu::add_clamp(r(a), r(b), w(out), lo, hi),
        Op::MinimumBackward { a, b, dout, da, db } => {
            elementwise::cpu::minimum_backward(r(a), r(b), r(dout), w(da), w(db))
        }
        Op::GatherWindows { steps, starts, lengths, windows, conditions, states, shape } => {
            replay::cpu::gather_windows(r(steps), ur(starts), ur(lengths), w(windows), w(conditions), w(states), shape)
        }
        Op::LstmCellForward { pre_x, hw, c_prev, gates, c, h, step, forget_bias } => {
            lstm::cpu::cell_forward(r(pre_x), r(hw), r(c_prev), w(gates), w(c), w(h), step, forget_bias)
        }
        Op::LstmCellBackward { gates, c_prev, c, dh, dc_next, dgates, dgates_all, dc_prev, step } => {
            lstm::cpu::cell_backward(
                r(gates),
                r(c_prev),
                r(c),
                r(dh),
                r(dc_next),
                w(dgates),
                w(dgates_all),
                w(dc_prev),
                step,
            )
        }
        Op::LstmSelectLast { h_all, lengths, out, shape } => {
            lstm::cpu::select_last(r(h_all), ur(lengths), w(out), shape)
        }
        Op::LstmInjectGrad { d_out, lengths, dh, shape, t, accumulate } => {
            lstm::cpu::inject_grad(r(d_out), ur(lengths), w(dh), shape, t, accumulate)
        }
        Op::AddExpScaled { a, b, log_s, out, k } => {
            elementwise::cpu::add_exp_scaled(r(a), r(b), r(log_s)[0], w(out), k)
        }
        Op::SquashedGaussianForward { head, action, eps, logp, rows, clip, sample, key } => {
            policy::cpu::squashed_gaussian_forward(
                r(head),
                w(action),
                w(eps),
                w(logp),
                rows,
                clip,
                sample,
                key,
                counter(key.counter_slot),
            )
        }
        Op::SquashedGaussianBackward { head, eps, action, daction, dlogp, dhead, rows, clip } => {
            policy::cpu::squashed_gaussian_backward(
                r(head),
                r(eps),
                r(action),
                r(daction),
                r(dlogp),
                w(dhead),
                rows,
                clip,
            )
        }
        Op::GaussianLogProb { mu, log_std, action, logp, rows } => {
            policy::cpu::gaussian_log_prob(r(mu), r(log_std), r(action), w(logp), rows)
        }
        Op::GaussianLogProbBackward { mu, log_std, action, dlogp, dmu, dlog_std_rows, rows } => {
            policy::cpu::gaussian_log_prob_backward(
                r(mu),
                r(log_std),
                r(action),
                r(dlogp),
                w(dmu),
                w(dlog_std_rows),
                rows,
            )
        }
        Op::ClippedSurrogate { logp, logp_old, advantage, dlogp, loss, clipped, clip } => {
            let (l, c) = policy::cpu::clipped_surrogate(r(logp), r(logp_old), r(advantage), w(dlogp), clip);
            w(loss)[0] = l;
            w(clipped)[0] = c;
        }
        Op::EntropyTemperature { log_alpha, logp, dlog_alpha, loss, target_entropy } => {
            let (l, g) = policy::cpu::entropy_temperature(r(log_alpha)[0], r(logp), target_entropy);
            w(loss)[0] = l;
            w(dlog_alpha)[0] = g;
        }
    }
    Ok(())
}
