//! Several seeds of one config trained with one set of dispatches on a
//! wgpu adapter (`train --seeds` there).
//!
//! Each seed keeps its own training loop, agent and programs, on a thread
//! of its own, and talks to a [`SeedExecutor`]: one seed's view of a shared
//! [`SeedBatch`], which holds a copy of the graph's arenas per seed (each
//! region's buffer holds them one after another, `ArenaBuffers::for_seeds`)
//! and runs the seeds' programs together. When every seed still training
//! waits on the GPU (a run, or a readback), the batch runs what they asked
//! for in one submit: programs that two or more seeds have next and that
//! differ only in their random streams' seeds ([`Op::structure`]) run as
//! one set of dispatches, each kernel's seed-batched variant with the seeds
//! as the grid's z ([`Gpu::merge_seeds`]), and the seeds' readbacks come
//! back together. Each seed computes exactly what it computes alone: the
//! same kernels on its own copy, with its own streams.
//!
//! Seeds whose next programs differ (one seed's episode ended, another's
//! did not) run them side by side in the same submit, each as its own
//! dispatches, so a seed waits for another only as long as the slowest
//! seed's host work between two GPU calls. A seed that finishes or fails
//! leaves the batch, and the others go on.

use std::collections::hash_map::DefaultHasher;
use std::collections::{HashMap, VecDeque};
use std::hash::{Hash, Hasher};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::Instant;

use super::counts::{ExecutorCounts, Queued};
use super::executor::Executor;
use super::gpu_executor::compile_dispatches;
use super::graph::{Graph, OpGraph, Program, T, U};
use super::operands::{ArenaBuffers, ArenaLayout, ConvBanks, GpuOpContext};
use crate::error::{Error, Result};
use crate::gpu::upload::Uploads;
use crate::gpu::{DType, Dispatch, DispatchList, Gpu, GpuContext, GpuTensor, Work};

/// The seeds' arenas on one adapter, and what runs them together.
pub struct SeedBatch {
    gpu: Gpu,
    seeds: usize,
    arena: ArenaBuffers,
    indices: ArenaBuffers,
    counters: ArenaBuffers,
    layout: ArenaLayout,
    state: Mutex<State>,
    /// Wakes the seeds waiting on a round when it has run.
    round_done: Condvar,
}

struct State {
    banks: ConvBanks,
    /// Each seed's compiled programs, by (seed, [`Program::id`]).
    programs: HashMap<(usize, u64), Arc<SeedProgram>>,
    /// Dispatch lists by (structure, the seeds they run for).
    merged: HashMap<(u64, Vec<usize>), Arc<DispatchList>>,
    members: Vec<Member>,
    waiting: usize,
    live: usize,
    round: u64,
    fuse: bool,
    level_passes: bool,
    counts: BatchCounts,
    /// Every seed's uploads since the last submit, as copies that go first
    /// in the next one (`gpu::upload`; each seed uploads into its own copies).
    uploads: Uploads,
}

/// What the batch as a whole has submitted.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BatchCounts {
    /// Rounds run: submits with every waiting seed's work.
    pub rounds: u64,
    /// Every submit, rounds included.
    pub submits: u64,
    /// Dispatches recorded (one per kernel for all the seeds that ran it together).
    pub dispatches: u64,
    /// Dispatches the seeds' programs have, summed over seeds (what they would record alone).
    pub seed_dispatches: u64,
    /// Programs run for more than one seed at once, and for one alone.
    pub merged_programs: u64,
    pub solo_programs: u64,
    /// Seconds the seeds waited for others in rounds, summed over seeds:
    /// from a seed's arrival to the round's start (the host work of the
    /// seeds that came later, an episode end's above all).
    pub seed_wait_seconds: f64,
}

#[derive(Default)]
struct Member {
    live: bool,
    request: Option<Request>,
    arrived: Option<Instant>,
    result: Option<std::result::Result<Vec<Vec<f32>>, String>>,
}

/// What a waiting seed asks a round for: its programs, in order, then its readbacks.
struct Request {
    programs: Vec<Arc<SeedProgram>>,
    reads: Vec<GpuTensor>,
}

/// One seed's program, compiled over its copy of the arenas.
struct SeedProgram {
    /// Hash of the program's [`Op::structure`]: seeds with the same one run it together.
    structure: u64,
    dispatches: Vec<Dispatch>,
    /// Each dispatch's dependency level, and the depth.
    levels: Vec<usize>,
    depth: usize,
    /// What one run records alone (for the seed's counts, as a lone executor's).
    command_buffers: usize,
    barriers: usize,
    footprint: super::graph::Footprint,
}

impl SeedBatch {
    /// A batch for `seeds` seeds of `graph`'s layout; each seed then joins
    /// with [`member`](Self::member).
    pub fn new(ctx: Arc<GpuContext>, graph: &Graph, seeds: usize) -> Result<Arc<Self>> {
        // Fusion and a command buffer per level pay on hardware GPUs (as for `GpuExecutor`).
        let hardware = !ctx.adapter.is_cpu_adapter();
        let gpu = Gpu::new(ctx);
        let layout = graph.arena_layout();
        // Each region's buffer holds every seed's copy, and a merged dispatch binds them all.
        let needed = layout.largest_seed_buffer(seeds);
        let limit = gpu.ctx.limits.max_storage_buffer_binding_size.min(gpu.ctx.limits.max_buffer_size);
        if needed > limit {
            return Err(Error::TooLarge(format!(
                "{seeds} seeds in one set of dispatches need a {needed}-byte buffer for the largest tensor's \
                 copies, more than the adapter binds ({limit} bytes); train fewer seeds at once"
            )));
        }
        let arena = ArenaBuffers::for_seeds(&gpu.ctx, "seed arenas", &layout.regions, DType::F32, seeds)?;
        let indices = ArenaBuffers::for_seeds(&gpu.ctx, "seed indices", &layout.u32_regions, DType::U32, seeds)?;
        let counters = ArenaBuffers::for_seeds(&gpu.ctx, "seed counters", &[(0, layout.counters)], DType::U32, seeds)?;
        let members = (0..seeds).map(|_| Member { live: true, ..Default::default() }).collect();
        let state = State {
            banks: ConvBanks::default(),
            programs: HashMap::new(),
            merged: HashMap::new(),
            members,
            waiting: 0,
            live: seeds,
            round: 0,
            fuse: hardware,
            level_passes: hardware,
            counts: BatchCounts::default(),
            uploads: Uploads::new(gpu.ctx.device.clone()),
        };
        Ok(Arc::new(SeedBatch {
            gpu,
            seeds,
            arena,
            indices,
            counters,
            layout,
            state: Mutex::new(state),
            round_done: Condvar::new(),
        }))
    }

    /// Seed `seed`'s executor (0-based, below the batch's seed count), for a graph laid out as the batch's.
    pub fn member(self: &Arc<Self>, seed: usize, graph: &Graph) -> Result<SeedExecutor> {
        if seed >= self.seeds {
            return Err(Error::Gpu {
                context: "a batch of seeds".into(),
                message: format!("seed index {seed} in a batch of {}", self.seeds),
            });
        }
        if graph.arena_layout() != self.layout {
            return Err(Error::Gpu {
                context: "a batch of seeds".into(),
                message: "a seed's graph is laid out differently from the others' (the seeds' configs differ)".into(),
            });
        }
        let counters = self.counters.view_of_seed(0, self.layout.counters, seed)?;
        Ok(SeedExecutor {
            batch: Arc::clone(self),
            seed,
            counters,
            pending: Vec::new(),
            queued: Queued::default(),
            counts: ExecutorCounts::default(),
            uploaded: false,
        })
    }

    /// What the batch has submitted so far.
    pub fn counts(&self) -> BatchCounts {
        self.lock().counts
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Seed `seed`'s compiled `program`, compiled on first use.
    fn program(&self, st: &mut State, seed: usize, program: &Program) -> Result<Arc<SeedProgram>> {
        if let Some(p) = st.programs.get(&(seed, program.id())) {
            return Ok(Arc::clone(p));
        }
        let counters = self.counters.view_of_seed(0, self.layout.counters, seed)?;
        let mut ctx = GpuOpContext {
            gpu: &self.gpu,
            counters: &counters,
            arena: &self.arena,
            indices: &self.indices,
            banks: &mut st.banks,
            seed,
        };
        let (dispatches, footprints) = compile_dispatches(&mut ctx, program, st.fuse)?;
        let order = OpGraph::of_footprints(&footprints);
        let mut hasher = DefaultHasher::new();
        for op in &program.ops {
            format!("{:?}", op.structure()).hash(&mut hasher);
        }
        st.fuse.hash(&mut hasher);
        let mut compiled = SeedProgram {
            structure: hasher.finish(),
            dispatches,
            levels: order.levels,
            depth: order.depth,
            command_buffers: 0,
            barriers: 0,
            footprint: program.footprint().clone(),
        };
        let alone = self.merged_list(st, &[(seed, &compiled)])?;
        compiled.command_buffers = alone.command_buffer_count();
        compiled.barriers = alone.barrier_points();
        let compiled = Arc::new(compiled);
        st.programs.insert((seed, program.id()), Arc::clone(&compiled));
        Ok(compiled)
    }

    /// The dispatch list that runs one program of the same structure for each of `group`'s seeds.
    fn merged_list(&self, st: &mut State, group: &[(usize, &SeedProgram)]) -> Result<Arc<DispatchList>> {
        let key = (group[0].1.structure, group.iter().map(|(s, _)| *s).collect::<Vec<_>>());
        if let Some(list) = st.merged.get(&key) {
            return Ok(Arc::clone(list));
        }
        let first = group[0].1;
        let dispatches = (0..first.dispatches.len())
            .map(|i| {
                let per_seed: Vec<&Dispatch> = group.iter().map(|(_, p)| &p.dispatches[i]).collect();
                self.gpu.merge_seeds(&per_seed)
            })
            .collect::<Result<Vec<_>>>()?;
        let list = Arc::new(DispatchList::by_level(dispatches, &first.levels, st.level_passes));
        st.merged.insert(key, Arc::clone(&list));
        Ok(list)
    }

    /// Waits until every live seed waits, then runs the round (the last to arrive runs it).
    fn wait_for_round(&self, seed: usize, request: Request) -> Result<Vec<Vec<f32>>> {
        let mut st = self.lock();
        let round = st.round;
        st.members[seed].request = Some(request);
        st.members[seed].arrived = Some(Instant::now());
        st.waiting += 1;
        if st.waiting == st.live {
            self.run_round(&mut st);
        }
        while st.round == round {
            st = self.round_done.wait(st).unwrap_or_else(|poisoned| poisoned.into_inner());
        }
        let result = st.members[seed].result.take().expect("a round answers every seed that waited");
        result.map_err(|message| Error::Gpu { context: "a batch of seeds".into(), message })
    }

    /// Runs every waiting seed's programs and readbacks in one submit and wakes them.
    fn run_round(&self, st: &mut State) {
        let start = Instant::now();
        for m in &mut st.members {
            if let Some(arrived) = m.arrived.take() {
                st.counts.seed_wait_seconds += (start - arrived).as_secs_f64();
            }
        }
        let requests: Vec<(usize, Request)> =
            st.members.iter_mut().enumerate().filter_map(|(s, m)| m.request.take().map(|r| (s, r))).collect();
        let outcome = self.submit_round(st, &requests);
        for (i, (s, _)) in requests.iter().enumerate() {
            st.members[*s].result = Some(match &outcome {
                Ok(reads) => Ok(reads[i].clone()),
                Err(e) => Err(e.to_string()),
            });
        }
        st.waiting = 0;
        st.round += 1;
        st.counts.rounds += 1;
        self.round_done.notify_all();
    }

    /// Records the requests' programs, the same program of several seeds as one
    /// set of dispatches, submits them with the readbacks, and returns each
    /// request's readbacks.
    fn submit_round(&self, st: &mut State, requests: &[(usize, Request)]) -> Result<Vec<Vec<Vec<f32>>>> {
        let mut queues: Vec<(usize, VecDeque<Arc<SeedProgram>>)> =
            requests.iter().map(|(s, r)| (*s, r.programs.iter().cloned().collect())).collect();
        let mut buffers = Vec::new();
        // Each time, the program the most seeds have next (each seed's programs stay in order).
        loop {
            let mut by_structure: HashMap<u64, usize> = HashMap::new();
            for (_, q) in &queues {
                if let Some(p) = q.front() {
                    *by_structure.entry(p.structure).or_default() += 1;
                }
            }
            let Some((&structure, &count)) = by_structure.iter().max_by_key(|(s, n)| (**n, std::cmp::Reverse(**s)))
            else {
                break;
            };
            let heads: Vec<(usize, Arc<SeedProgram>)> = queues
                .iter_mut()
                .filter(|(_, q)| q.front().is_some_and(|p| p.structure == structure))
                .map(|(s, q)| (*s, q.pop_front().expect("front")))
                .collect();
            let group: Vec<(usize, &SeedProgram)> = heads.iter().map(|(s, p)| (*s, p.as_ref())).collect();
            let list = self.merged_list(st, &group)?;
            if count > 1 {
                st.counts.merged_programs += 1;
            } else {
                st.counts.solo_programs += 1;
            }
            st.counts.dispatches += list.dispatches.len() as u64;
            st.counts.seed_dispatches += (list.dispatches.len() * heads.len()) as u64;
            let ctx = &self.gpu.ctx;
            buffers.extend(ctx.recording(|| ctx.scoped("recording a batch of seeds", || list.record(&ctx.device)))?);
        }
        let views: Vec<GpuTensor> = requests.iter().flat_map(|(_, r)| r.reads.iter().cloned()).collect();
        if buffers.is_empty() && views.is_empty() {
            return Ok(requests.iter().map(|_| Vec::new()).collect());
        }
        let buffers: Vec<_> = self.gpu.ctx.recording(|| st.uploads.take()).into_iter().chain(buffers).collect();
        st.counts.submits += 1;
        let mut reads = if views.is_empty() {
            let ctx = &self.gpu.ctx;
            ctx.scoped("submitting a batch of seeds", || ctx.queue.submit(buffers))?;
            Vec::new()
        } else {
            self.gpu.ctx.submit_and_read_many(Work::Recorded(buffers), &views)?
        }
        .into_iter();
        Ok(requests.iter().map(|(_, r)| reads.by_ref().take(r.reads.len()).collect()).collect())
    }

    /// Submits one seed's queued programs on their own (an upload needs them done first).
    fn submit_alone(&self, seed: usize, programs: &[Arc<SeedProgram>]) -> Result<()> {
        if programs.is_empty() {
            return Ok(());
        }
        let mut st = self.lock();
        let ctx = &self.gpu.ctx;
        let mut buffers: Vec<_> = ctx.recording(|| st.uploads.take()).into_iter().collect();
        for p in programs {
            let list = self.merged_list(&mut st, &[(seed, p.as_ref())])?;
            st.counts.solo_programs += 1;
            st.counts.dispatches += list.dispatches.len() as u64;
            st.counts.seed_dispatches += list.dispatches.len() as u64;
            buffers.extend(ctx.recording(|| list.record(&ctx.device)));
        }
        st.counts.submits += 1;
        ctx.scoped("submitting a seed's queued programs", || ctx.queue.submit(buffers))?;
        Ok(())
    }

    /// Seed `seed` trains no more: the others stop waiting for it. Idempotent.
    pub fn leave(&self, seed: usize) {
        let mut st = self.lock();
        if !st.members[seed].live {
            return;
        }
        st.members[seed].live = false;
        st.live -= 1;
        if st.waiting > 0 && st.waiting == st.live {
            self.run_round(&mut st);
        }
    }
}

/// One seed's executor in a [`SeedBatch`]: what the seed's agent runs its
/// programs on. Its counts are what a lone `GpuExecutor` would count for
/// the same calls; the batch's own are [`SeedBatch::counts`].
pub struct SeedExecutor {
    batch: Arc<SeedBatch>,
    seed: usize,
    counters: GpuTensor,
    /// Programs queued by `run_later`, for the next round.
    pending: Vec<Arc<SeedProgram>>,
    queued: Queued,
    counts: ExecutorCounts,
    /// Uploaded since its last round: the next upload shares their command buffer (and its barrier).
    uploaded: bool,
}

impl SeedExecutor {
    /// The batch it belongs to.
    pub fn batch(&self) -> &Arc<SeedBatch> {
        &self.batch
    }

    fn view(&self, t: T) -> Result<GpuTensor> {
        self.batch.arena.view_of_seed(t.offset, t.len, self.seed)
    }

    fn view_u32(&self, u: U) -> Result<GpuTensor> {
        self.batch.indices.view_of_seed(u.offset, u.len, self.seed)
    }

    fn compiled(&mut self, program: &Program) -> Result<Arc<SeedProgram>> {
        let mut st = self.batch.lock();
        self.batch.program(&mut st, self.seed, program)
    }

    /// A round with the queued programs, `program` if any, and `reads`.
    fn round(&mut self, program: Option<Arc<SeedProgram>>, reads: Vec<GpuTensor>) -> Result<Vec<Vec<f32>>> {
        self.uploaded = false;
        let mut programs = std::mem::take(&mut self.pending);
        programs.extend(program);
        self.batch.wait_for_round(self.seed, Request { programs, reads })
    }

    /// Before an upload that a queued program touches: the queue goes first,
    /// in a round (where the other seeds' queues, the same programs as a
    /// rule, go with it).
    fn before_upload(&mut self, blocked: bool) -> Result<()> {
        if blocked && !self.pending.is_empty() {
            self.counts.queue_submitted();
            self.queued.submitted();
            self.round(None, Vec::new())?;
        }
        Ok(())
    }

    /// The barrier before the command buffer of uploads this one joins, once per round.
    fn count_upload_buffer(&mut self) {
        if !self.uploaded {
            self.counts.copy_barriers(1);
            self.uploaded = true;
        }
    }

    fn count_program(&mut self, p: &SeedProgram, queued: bool) {
        if queued {
            self.counts.queued_program(p.dispatches.len(), p.depth);
        } else {
            self.counts.program(p.dispatches.len(), p.depth);
        }
        self.counts.recorded(p.command_buffers, p.barriers);
    }
}

impl Executor for SeedExecutor {
    fn describe(&self) -> String {
        format!(
            "wgpu adapter {} (one of {} seeds in one set of dispatches)",
            self.batch.gpu.ctx.adapter.label(),
            self.batch.seeds
        )
    }

    fn adapter(&self) -> Option<String> {
        Some(self.batch.gpu.ctx.adapter.label())
    }

    fn upload(&mut self, t: T, values: &[f32]) -> Result<()> {
        self.before_upload(self.queued.blocks(t))?;
        self.counts.upload(values.len());
        let view = self.view(t)?;
        self.count_upload_buffer();
        let mut st = self.batch.lock();
        self.batch.gpu.ctx.recording(|| st.uploads.write(&view, values))
    }

    fn download(&mut self, t: T) -> Result<Vec<f32>> {
        self.counts.readback(t.len);
        self.counts.copy_barriers(1);
        self.queued.read_back();
        let view = self.view(t)?;
        Ok(self.round(None, vec![view])?.remove(0))
    }

    fn download_many(&mut self, ts: &[T]) -> Result<Vec<Vec<f32>>> {
        self.counts.readbacks_in_one_submit(ts.iter().map(|t| t.len));
        self.counts.copy_barriers(ts.len());
        self.queued.read_back();
        let views = ts.iter().map(|&t| self.view(t)).collect::<Result<Vec<_>>>()?;
        self.round(None, views)
    }

    fn upload_u32(&mut self, u: U, values: &[u32]) -> Result<()> {
        self.before_upload(self.queued.blocks_u32(u))?;
        self.counts.upload(values.len());
        let view = self.view_u32(u)?;
        self.count_upload_buffer();
        let mut st = self.batch.lock();
        self.batch.gpu.ctx.recording(|| st.uploads.write(&view, values))
    }

    fn run(&mut self, program: &Program) -> Result<()> {
        if self.queued.deferring() {
            return self.run_later(program);
        }
        let p = self.compiled(program)?;
        self.count_program(&p, false);
        self.queued.submitted();
        self.round(Some(p), Vec::new()).map(|_| ())
    }

    fn run_later(&mut self, program: &Program) -> Result<()> {
        let p = self.compiled(program)?;
        self.count_program(&p, true);
        self.queued.push(&p.footprint);
        self.pending.push(p);
        Ok(())
    }

    fn defer_until_readback(&mut self) {
        self.queued.defer_until_readback();
    }

    fn run_and_download(&mut self, program: &Program, t: T) -> Result<Vec<f32>> {
        self.queued.read_back();
        let p = self.compiled(program)?;
        self.count_program(&p, false);
        self.counts.readback_after_program(t.len);
        self.counts.copy_barriers(1);
        let view = self.view(t)?;
        Ok(self.round(Some(p), vec![view])?.remove(0))
    }

    fn counters(&mut self) -> Result<Vec<u32>> {
        self.counts.readback(self.counters.len);
        self.counts.copy_barriers(1);
        self.queued.read_back();
        let values = self.round(None, vec![self.counters.clone()])?.remove(0);
        Ok(values.into_iter().map(f32::to_bits).collect())
    }

    fn set_counters(&mut self, counters: &[u32]) -> Result<()> {
        if counters.is_empty() {
            return Ok(());
        }
        self.before_upload(self.queued.blocks_counters())?;
        self.counts.upload(counters.len());
        self.batch.gpu.ctx.write_u32(&self.counters, counters)
    }

    fn counts(&self) -> ExecutorCounts {
        self.counts
    }

    fn host_recording_ns(&self) -> Option<u64> {
        Some(self.batch.gpu.ctx.host_recording_ns())
    }

    fn set_fusion(&mut self, on: bool) {
        self.batch.lock().fuse = on;
    }

    fn fusion(&self) -> bool {
        self.batch.lock().fuse
    }

    fn set_level_passes(&mut self, on: bool) {
        self.batch.lock().level_passes = on;
    }

    fn level_passes(&self) -> bool {
        self.batch.lock().level_passes
    }

    fn set_conv_forward(&mut self, kernel: Option<crate::kernels::conv::ConvForwardKernel>) {
        self.batch.lock().banks.set_forward_kernel(kernel);
    }

    fn conv_forward(&self) -> Option<crate::kernels::conv::ConvForwardKernel> {
        self.batch.lock().banks.forward_kernel()
    }
}

impl Drop for SeedExecutor {
    /// Queued programs still run, and the other seeds stop waiting for this one.
    fn drop(&mut self) {
        let pending = std::mem::take(&mut self.pending);
        let _ = self.batch.submit_alone(self.seed, &pending);
        self.batch.leave(self.seed);
    }
}
