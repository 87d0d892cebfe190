//! VDFP as an [`Agent`] of the shared training loop ([`super::trainer`]):
//! - steps `< collect_steps`: collection only;
//! - until `pretrain_until`: one VAE update per env step; at each episode end
//!   `length / pretrain_return_every` return-model updates; the actor is frozen;
//! - afterwards: one VAE and one actor update per env step, and one
//!   return-model update per `return_every` steps, run when the episode is
//!   stored (`return_schedule`, the paper's Algorithm 1) or each on its
//!   step. The actor trains on the VAE batch's states (the paper) or on a
//!   batch of its own (`actor_batch`, the authors' code), through the
//!   decoder the step's VAE update left (the paper), or, with
//!   `overlap_actor_update`, both backward passes run at once and the actor
//!   sees the decoder from before that update.
//!
//! Finished episodes go to the replay store whole, and their steps to the
//! executor's copy of it (on a GPU, device memory); a batch is sampled as
//! window indices and gathered there; after pre-training the next step's
//! batch is gathered and encoded during the current step (exactly, see
//! `VdfpConfig::prefetch_batch`). Exploration is the actor's action plus
//! N(0, 0.1) from the first step.

use std::sync::Arc;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::config::vdfp::{ActorBatch, ReturnSchedule};
use super::replay::{EpisodeReplay, StoredEpisode, WindowIndices, ring_steps};
use super::trainer::{
    Agent, AgentState, EpisodeData, Exploration, LoadError, MetricSpec, MetricsRecord, PURPOSE_BATCH, TrainError,
    init_param_sets, load_param_sets, policy_row_by_row, save_param_sets, saved_counter,
};
use super::vdfp_model::{BatchSource, RETURN_UPDATES_PER_SUBMIT, StepPlan, VdfpDims, VdfpModel};
use crate::config::RunConfig;
use crate::env::{Task, TaskKind, TaskParams};
use crate::nn::executor::Executor;
use crate::nn::graph::Graph;

/// VDFP's own random-stream purposes (beside the loop's in `algo::trainer`).
const PURPOSE_RETURN_BATCH: u64 = 3;
const PURPOSE_ACTOR_BATCH: u64 = 6;

/// Metric columns: losses, then diagnostics (predicted vs actual returns of U, action saturation).
pub const METRICS: [MetricSpec; 8] = [
    MetricSpec::loss("losses/return"),
    MetricSpec::loss("losses/vae"),
    MetricSpec::loss("losses/reconstruction"),
    MetricSpec::loss("losses/kl"),
    MetricSpec::loss("losses/actor"),
    MetricSpec::diagnostic("diagnostics/u_predicted_mean"),
    MetricSpec::diagnostic("diagnostics/u_target_mean"),
    MetricSpec::diagnostic("diagnostics/action_saturation"),
];

/// VDFP's networks on an executor, its replay store and schedule.
pub struct VdfpAgent {
    /// Shared so a step can hold the settings while it updates the agent (no per-step copy).
    pub(crate) config: Arc<RunConfig>,
    pub(crate) kind: TaskKind,
    pub(crate) params: TaskParams,
    pub(crate) model: VdfpModel,
    pub(crate) exec: Box<dyn Executor>,
    replay: EpisodeReplay,
    batch: WindowIndices,
    /// The actor's own batch (`vdfp.actor_batch = "separate"`).
    actor_batch: WindowIndices,
    return_updates: u64,
    /// Mean target of the last return-model batch (the diagnostic beside U's mean prediction on it).
    return_targets_mean: f64,
    /// The step whose batch `prefetch_batch` last gathered and encoded, while still valid.
    prefetched: Option<u64>,
    /// Steps that trained on a batch prefetched during the step before.
    prefetch_hits: u64,
}

impl VdfpAgent {
    /// Builds the model, its executor (`make_exec` gets the graph to lay out)
    /// and initialises the parameters from the seed.
    pub fn new(
        config: &RunConfig,
        make_exec: &dyn Fn(&Graph) -> crate::Result<Box<dyn Executor>>,
    ) -> Result<Self, TrainError> {
        let (kind, params) = config.task()?;
        let probe = Task::new(kind, params.clone(), 0)?;
        let ring = ring_steps(config.vdfp.replay_windows, params.max_episode_steps as usize);
        let dims = VdfpDims {
            obs: probe.obs_dim(),
            act: probe.action_dim(),
            window: config.vdfp.window,
            batch: config.vdfp.batch_size,
            replay_ring: ring,
            eval_rows: config.run.eval_episodes as usize,
        };
        let model = VdfpModel::build(dims, &config.vdfp, (config.seed as u32) ^ 0x7d1f)?;
        let mut exec = make_exec(&model.graph)?;
        init_param_sets(exec.as_mut(), &model.param_sets(), config.seed)?;
        let replay = EpisodeReplay::new(
            dims.obs,
            dims.act,
            config.vdfp.window,
            config.vdfp.min_window,
            config.vdfp.gamma,
            config.vdfp.replay_windows,
            ring,
        );
        Ok(VdfpAgent {
            config: Arc::new(config.clone()),
            kind,
            params,
            model,
            exec,
            replay,
            batch: WindowIndices::default(),
            actor_batch: WindowIndices::default(),
            return_updates: 0,
            return_targets_mean: 0.0,
            prefetched: None,
            prefetch_hits: 0,
        })
    }

    pub fn model(&self) -> &VdfpModel {
        &self.model
    }

    /// Draws batch `index` of `purpose` and gathers it on the executor.
    pub(crate) fn upload_batch(&mut self, purpose: u64, index: u64) -> Result<(), TrainError> {
        self.upload_batch_positions(purpose, index)?;
        self.exec.run(&self.model.gather)?;
        Ok(())
    }

    /// Draws batch `index` of `purpose` and uploads where its windows lie
    /// and their returns, for `gather` (run by itself or inside a program).
    fn upload_batch_positions(&mut self, purpose: u64, index: u64) -> Result<(), TrainError> {
        self.sample_batch(purpose, index);
        let io = self.model.io;
        self.exec.upload_u32(io.window_starts, &self.batch.starts)?;
        self.exec.upload_u32(io.window_lengths, &self.batch.lengths)?;
        self.exec.upload(io.returns, &self.batch.returns)?;
        Ok(())
    }

    /// Batch `index` of `purpose`: a pure function of the seed, the index and
    /// the replay's contents, so it can be drawn ahead of its step.
    fn sample_batch(&mut self, purpose: u64, index: u64) {
        let mut rng = self.batch_rng(purpose, index);
        self.replay.sample(&mut rng, self.config.vdfp.batch_size, &mut self.batch);
    }

    /// The random stream batch `index` of `purpose` is drawn from.
    fn batch_rng(&self, purpose: u64, index: u64) -> StdRng {
        StdRng::seed_from_u64(super::trainer::stream_seed(self.config.seed, purpose, index))
    }

    /// Uploads batch `step`'s window positions for `prefetch_batch` to gather.
    fn upload_next_batch(&mut self, step: u64) -> Result<(), TrainError> {
        self.sample_batch(PURPOSE_BATCH, step);
        let io = self.model.io;
        self.exec.upload_u32(io.next_window_starts, &self.batch.starts)?;
        self.exec.upload_u32(io.next_window_lengths, &self.batch.lengths)?;
        Ok(())
    }

    /// Uploads where the actor's own batch for `step` lies, when
    /// `vdfp.actor_batch = "separate"` (`train_actor` gathers its states).
    pub(crate) fn upload_actor_batch(&mut self, step: u64) -> Result<(), TrainError> {
        if self.config.vdfp.actor_batch == ActorBatch::Shared {
            return Ok(());
        }
        let mut rng = self.batch_rng(PURPOSE_ACTOR_BATCH, step);
        self.replay.sample(&mut rng, self.config.vdfp.batch_size, &mut self.actor_batch);
        let io = self.model.io;
        self.exec.upload_u32(io.actor_starts, &self.actor_batch.starts)?;
        self.exec.upload_u32(io.actor_lengths, &self.actor_batch.lengths)?;
        Ok(())
    }

    /// One post-pre-training VAE and actor update on batch `step`, through
    /// the prefetch when `vdfp.prefetch_batch` is on: batch `step` was
    /// gathered and encoded during the previous step unless an episode was
    /// stored or the return model trained since (then this step gathers and
    /// encodes it itself, a "cold" step), and batch `step + 1` is prefetched
    /// during this one. Either way the step is one program.
    pub(crate) fn train_step(&mut self, step: u64) -> Result<(), TrainError> {
        self.upload_actor_batch(step)?;
        if !self.config.vdfp.prefetch_batch {
            self.upload_batch(PURPOSE_BATCH, step)?;
            return self.train_vae_and_actor();
        }
        let warm = self.prefetched == Some(step);
        if warm {
            self.prefetch_hits += 1;
        } else {
            self.upload_batch_positions(PURPOSE_BATCH, step)?;
        }
        self.upload_next_batch(step + 1)?;
        let batch = if warm { BatchSource::Prefetched } else { BatchSource::Cold };
        let plan = StepPlan { batch, overlap: self.config.vdfp.overlap_actor_update };
        self.exec.run(self.model.step(plan))?;
        self.prefetched = Some(step + 1);
        Ok(())
    }

    /// Stores a finished episode, and its steps in the executor's ring.
    fn store_episode(&mut self, states: Vec<f32>, actions: Vec<f32>, rewards: &[f64]) -> Result<(), TrainError> {
        self.prefetched = None; // the replay changes: batches drawn from it before are stale
        let (model, exec) = (&self.model, self.exec.as_mut());
        if let Some(episode) = self.replay.push(states, actions, rewards) {
            upload_episode(exec, model, episode)?;
        }
        Ok(())
    }

    /// One VAE and one actor update on the uploaded batch: in the paper's
    /// order, or overlapped (see `VdfpConfig::overlap_actor_update`).
    fn train_vae_and_actor(&mut self) -> Result<(), TrainError> {
        let plan = StepPlan { batch: BatchSource::Gathered, overlap: self.config.vdfp.overlap_actor_update };
        Ok(self.exec.run(self.model.step(plan))?)
    }

    pub(crate) fn train_return_model(&mut self, index: u64) -> Result<(), TrainError> {
        self.train_return_models(&[index])
    }

    /// Return-model updates on batches `indices`, in order, up to
    /// `RETURN_UPDATES_PER_SUBMIT` in one program: each batch uploaded to a
    /// slot of its own (see `VdfpModel::return_updates`). Nothing waits for
    /// them, so on a GPU they ride with the next submit (`run_later`):
    /// the next step's action, usually.
    pub fn train_return_models(&mut self, indices: &[u64]) -> Result<(), TrainError> {
        if self.replay.windows() == 0 || indices.is_empty() {
            // No episode has outlasted vdfp.min_window yet: wait for data.
            return Ok(());
        }
        for chunk in indices.chunks(RETURN_UPDATES_PER_SUBMIT) {
            for (i, &index) in chunk.iter().enumerate() {
                let slot = self.model.return_slots[i];
                self.sample_batch(PURPOSE_RETURN_BATCH, index);
                self.exec.upload_u32(slot.starts, &self.batch.starts)?;
                self.exec.upload_u32(slot.lengths, &self.batch.lengths)?;
                self.exec.upload(slot.returns, &self.batch.returns)?;
            }
            self.exec.run_later(&self.model.return_updates[chunk.len() - 1])?;
            self.prefetched = None; // f changed: a prefetched code is stale
            self.return_updates += chunk.len() as u64;
        }
        // The metric reports the last update's targets (the batch sampled last).
        self.return_targets_mean =
            self.batch.returns.iter().map(|&x| x as f64).sum::<f64>() / self.batch.returns.len().max(1) as f64;
        Ok(())
    }
}

impl Agent for VdfpAgent {
    fn algo(&self) -> &'static str {
        "vdfp"
    }

    fn metrics(&self) -> &'static [MetricSpec] {
        &METRICS
    }

    fn policy(&mut self, obs: &[f32]) -> Result<Vec<f32>, TrainError> {
        self.exec.upload(self.model.io.act_state, obs)?;
        Ok(self.exec.run_and_download(&self.model.act, self.model.io.act_action)?)
    }

    fn policy_rows(&mut self, obs: &[f32], rows: usize) -> Result<Vec<f32>, TrainError> {
        match self.model.eval_act.as_ref().and_then(|b| b.run(self.exec.as_mut(), obs, rows)) {
            Some(actions) => Ok(actions?),
            None => policy_row_by_row(self, obs, rows),
        }
    }

    fn exploration(&self, _step: u64) -> Exploration {
        Exploration::Gaussian(self.config.vdfp.exploration_noise)
    }

    fn phase(&self, step: u64) -> &'static str {
        let v = &self.config.vdfp;
        if step < v.collect_steps {
            "collect"
        } else if step < v.pretrain_until {
            "pre-train"
        } else {
            "train"
        }
    }

    fn updates(&mut self, step: u64) -> Result<(), TrainError> {
        let config = Arc::clone(&self.config);
        let v = &config.vdfp;
        if step < v.collect_steps || self.replay.windows() == 0 {
            return Ok(());
        }
        if step >= v.pretrain_until {
            self.train_step(step)?;
            if v.return_schedule == ReturnSchedule::Interleaved && step.is_multiple_of(v.return_every) {
                self.train_return_model(step)?;
            }
        } else {
            self.upload_batch(PURPOSE_BATCH, step)?;
            self.exec.run(&self.model.vae_step)?;
        }
        Ok(())
    }

    fn episode_end(&mut self, step: u64, episode: EpisodeData<'_>) -> Result<(), TrainError> {
        self.store_episode(episode.states.to_vec(), episode.actions.to_vec(), episode.rewards)?;
        let config = Arc::clone(&self.config);
        let v = &config.vdfp;
        if step > v.collect_steps && step <= v.pretrain_until {
            // One update per multiple of pretrain_return_every among the
            // episode's steps, as the authors count them (not len / every).
            let first = step - episode.rewards.len() as u64;
            let updates = (first + 1..=step).filter(|s| s.is_multiple_of(v.pretrain_return_every)).count() as u64;
            let indices: Vec<u64> = (0..updates).map(|k| step * 1000 + k).collect();
            self.train_return_models(&indices)?;
        } else if v.return_schedule == ReturnSchedule::EpisodeEnd {
            // The updates the interleaved schedule would run on this
            // episode's steps (the same batch indices), now that it is stored.
            let first = step - episode.rewards.len() as u64;
            let indices: Vec<u64> =
                (first.max(v.pretrain_until)..step).filter(|s| s.is_multiple_of(v.return_every)).collect();
            self.train_return_models(&indices)?;
        }
        Ok(())
    }

    fn read_metrics(&mut self, step: u64) -> Result<MetricsRecord, TrainError> {
        let io = self.model.io;
        let mut out = MetricsRecord::empty(&METRICS);
        let v = &self.config.vdfp;
        let (returns, vae, actor) =
            (self.return_updates > 0, step > v.collect_steps && self.replay.windows() > 0, step > v.pretrain_until);
        // Every tensor this step reports, read back in one submit.
        let mut wanted = Vec::new();
        if returns {
            wanted.extend([io.loss_return, io.predicted_returns]);
        }
        if vae {
            wanted.extend([io.loss_reconstruction, io.loss_kl]);
        }
        if actor {
            wanted.extend([io.loss_actor, io.actor_actions]);
        }
        let mut values = self.exec.download_many(&wanted)?.into_iter();
        let mut next = || values.next().expect("one readback per wanted tensor");
        let mean = |x: &[f32]| x.iter().map(|&x| x as f64).sum::<f64>() / x.len().max(1) as f64;
        if returns {
            out.set("losses/return", next()[0] as f64);
            out.set("diagnostics/u_predicted_mean", mean(&next()));
            out.set("diagnostics/u_target_mean", self.return_targets_mean);
        }
        if vae {
            let (rec, kl) = (next()[0] as f64, next()[0] as f64);
            out.set("losses/vae", rec + kl);
            out.set("losses/reconstruction", rec);
            out.set("losses/kl", kl);
        }
        if actor {
            out.set("losses/actor", next()[0] as f64);
            let a = next();
            out.set(
                "diagnostics/action_saturation",
                a.iter().filter(|x| x.abs() > 0.99).count() as f64 / a.len() as f64,
            );
        }
        Ok(out)
    }

    fn executor(&mut self) -> &mut dyn Executor {
        self.exec.as_mut()
    }

    fn graph(&self) -> &Graph {
        &self.model.graph
    }

    fn save(&mut self) -> Result<AgentState, TrainError> {
        let tensors = save_param_sets(self.exec.as_mut(), &self.model.param_sets())?;
        let (offsets, next_offset) = self.replay.layout();
        Ok(AgentState {
            tensors,
            replay: self.replay.export(),
            counters: serde_json::json!({
                "return_updates": self.return_updates,
                "replay_offsets": offsets,
                "replay_next_offset": next_offset,
                // What the return-target metric reports until the next update.
                "return_targets_mean": self.return_targets_mean,
            }),
        })
    }

    fn load(&mut self, state: AgentState) -> Result<(), LoadError> {
        let AgentState { tensors, replay, counters } = state;
        load_param_sets(self.exec.as_mut(), &self.model.param_sets(), &tensors)?;
        let offsets: Vec<usize> = serde_json::from_value(counters["replay_offsets"].clone())
            .map_err(|_| LoadError::MissingCounter("replay_offsets".into()))?;
        let next_offset = saved_counter(&counters, "replay_next_offset")? as usize;
        self.replay.import(replay, (offsets, next_offset)).map_err(LoadError::Replay)?;
        for episode in self.replay.stored() {
            upload_episode(self.exec.as_mut(), &self.model, episode)?;
        }
        self.return_updates = saved_counter(&counters, "return_updates")?;
        // Absent from checkpoints written before it was kept.
        self.return_targets_mean = counters.get("return_targets_mean").and_then(|v| v.as_f64()).unwrap_or(0.0);
        Ok(())
    }

    /// Synthetic episodes (see [`VdfpAgent::fill_replay_synthetic`]); the steady loop starts after pre-training.
    fn prefill_for_benchmark(&mut self) -> Result<u64, TrainError> {
        self.fill_replay_synthetic(9);
        Ok(self.config.vdfp.pretrain_until)
    }
}

/// Writes an episode's steps into the executor's ring at its offset.
fn upload_episode(exec: &mut dyn Executor, model: &VdfpModel, episode: &StoredEpisode) -> crate::Result<()> {
    let (s, a) = (model.dims.obs, model.dims.act);
    let f = s + a;
    let ring = model.io.replay_steps;
    let span = crate::nn::graph::T { offset: ring.offset + episode.ring_offset * f, len: episode.len * f };
    exec.upload(span, &episode.interleaved(s, a))?;
    Ok(())
}

impl VdfpAgent {
    /// Fills the replay store with random episodes (benchmarks and executor-agreement tests).
    pub fn fill_replay_synthetic(&mut self, seed: u64) {
        let (s, a) = (self.model.dims.obs, self.model.dims.act);
        let mut rng = StdRng::seed_from_u64(seed);
        while self.replay.windows() < self.config.vdfp.batch_size * 4 || self.replay.episodes() < 4 {
            let len = rng.random_range(50..300);
            let states: Vec<f32> = (0..len * s).map(|_| rng.random_range(-1.0..1.0)).collect();
            let actions: Vec<f32> = (0..len * a).map(|_| rng.random_range(-1.0..1.0)).collect();
            let rewards: Vec<f64> = (0..len).map(|_| rng.random_range(-1.0..1.0)).collect();
            self.store_episode(states, actions, &rewards).expect("uploading a synthetic episode");
        }
    }

    /// One update of every model on batch `index` (the same batch on any
    /// executor for the same seed): return model, VAE, actor.
    pub fn update_all(&mut self, index: u64) -> Result<(), TrainError> {
        self.train_return_model(index)?;
        self.train_step(index)
    }

    /// Steps so far that trained on a batch prefetched during the step before.
    pub fn prefetch_hits(&self) -> u64 {
        self.prefetch_hits
    }

    /// Return-model updates run so far (pre-training included).
    pub fn return_updates(&self) -> u64 {
        self.return_updates
    }

    /// Every parameter by name.
    pub fn parameters(&mut self) -> Result<Vec<(String, Vec<f32>)>, TrainError> {
        let mut out = Vec::new();
        for set in self.model.param_sets() {
            for (name, _, t) in set.named_params() {
                out.push((name.to_string(), self.exec.download(t)?));
            }
        }
        Ok(out)
    }

    /// The last losses read back, by name.
    pub fn losses(&mut self) -> Result<Vec<(&'static str, f64)>, TrainError> {
        let io = self.model.io;
        let mut out = Vec::new();
        for (name, t) in [
            ("return", io.loss_return),
            ("reconstruction", io.loss_reconstruction),
            ("kl", io.loss_kl),
            ("actor", io.loss_actor),
        ] {
            out.push((name, self.exec.download(t)?[0] as f64));
        }
        Ok(out)
    }
}
