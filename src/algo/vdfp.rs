//! VDFP's training loop, top to bottom.
//!
//! Each env step: the actor acts on the current state (one small program),
//! the action (plus N(0, 0.1) exploration noise, clipped) goes to the MuJoCo
//! thread, and while it simulates the trainer runs this step's updates:
//! - steps `< collect_steps`: nothing;
//! - until `pretrain_until`: one VAE update; at each episode end
//!   `length / pretrain_return_every` return-model updates;
//! - afterwards: one VAE and one actor update, and a return-model update
//!   every `return_every` steps.
//!
//! Finished episodes go to the replay store as whole episodes. Losses are
//! read back every `log_every` steps (a NaN or infinity stops the run,
//! naming the loss). Evaluation runs the deterministic policy on its own task
//! every `eval_every` steps. Checkpoints are taken at the first episode end
//! after every `checkpoint_every` steps, so a resumed run starts at an
//! episode boundary and, with every random number keyed on (seed, step) or
//! (seed, episode), continues exactly as the uninterrupted run would.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

use super::replay::{EpisodeReplay, WindowBatch};
use super::vdfp_model::{VdfpDims, VdfpModel};
use crate::config::RunConfig;
use crate::env::{EnvRunner, EnvSpec, Task, TaskKind, TaskParams};
use crate::nn::executor::Executor;
use crate::run::checkpoint::{self, Checkpoint, TrainerState};
use crate::run::{CsvLog, EVAL_COLUMNS, METRIC_COLUMNS, RunDir, cell};

/// Why training stopped early, or how it failed.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("loss {loss} became {value} at step {step}; the last good checkpoint (if any) is kept in {run}")]
    NonFinite { loss: String, value: f64, step: u64, run: String },
    #[error(transparent)]
    Core(#[from] crate::Error),
    #[error(transparent)]
    Env(#[from] crate::env::EnvError),
    #[error(transparent)]
    Run(#[from] crate::run::RunError),
    #[error("cannot resume {run}: {message}")]
    Resume { run: String, message: String },
}

/// What a finished (or interrupted) run reports.
#[derive(Clone, Debug)]
pub struct TrainSummary {
    pub steps: u64,
    pub episodes: u64,
    pub interrupted: bool,
    pub last_eval: Option<(f64, f64)>,
    pub steps_per_second: f64,
}

/// Progress shown while training (the CLI draws it).
#[derive(Clone, Debug, Default)]
pub struct Progress {
    pub step: u64,
    pub total: u64,
    pub phase: &'static str,
    pub latest_return: Option<f64>,
    pub mean_return: Option<f64>,
    pub steps_per_second: f64,
}

/// Mixes a seed with a purpose and an index into an independent stream seed.
pub fn stream_seed(seed: u64, purpose: u64, index: u64) -> u64 {
    let mut x = seed ^ purpose.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ index.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x ^= x >> 31;
    x = x.wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 29)
}

const PURPOSE_EXPLORE: u64 = 1;
const PURPOSE_BATCH: u64 = 2;
const PURPOSE_RETURN_BATCH: u64 = 3;
const PURPOSE_EVAL: u64 = 4;
const PURPOSE_EPISODE: u64 = 5;

/// The names of the losses, in metrics-column order.
const LOSS_NAMES: [&str; 5] = ["losses/return", "losses/vae", "losses/reconstruction", "losses/kl", "losses/actor"];
const DIAGNOSTIC_NAMES: [&str; 3] = ["diagnostics/u_predicted_mean", "diagnostics/u_target_mean", "diagnostics/action_saturation"];

/// The config parts a checkpoint belongs to (everything but run-folder settings and the step budget).
pub fn model_config(config: &RunConfig) -> String {
    let mut c = config.clone();
    c.run = Default::default();
    c.total_steps = 0;
    c.to_toml()
}

/// Everything the loop keeps between steps.
pub struct VdfpTrainer<'a> {
    config: RunConfig,
    kind: TaskKind,
    params: TaskParams,
    model: VdfpModel,
    exec: &'a mut dyn Executor,
    replay: EpisodeReplay,
    batch: WindowBatch,
    step: u64,
    episode: u64,
    evaluations: u64,
    losses: [Option<f64>; 5],
    diagnostics: [Option<f64>; 3],
    recent_returns: std::collections::VecDeque<f64>,
    return_updates: u64,
    last_eval: Option<(f64, f64)>,
}

impl<'a> VdfpTrainer<'a> {
    /// Builds the model on `exec` and initialises its parameters from the seed.
    pub fn new(config: &RunConfig, exec: &'a mut dyn Executor) -> Result<Self, TrainError> {
        let (kind, params) = config.task()?;
        let probe = Task::new(kind, params.clone(), 0)?;
        let dims = VdfpDims { obs: probe.obs_dim(), act: probe.action_dim(), window: config.vdfp.window, batch: config.vdfp.batch_size };
        let model = VdfpModel::build(dims, &config.vdfp, (config.seed as u32) ^ 0x7d1f)?;
        for (i, set) in model.param_sets().into_iter().enumerate() {
            for (t, values) in set.initial_values(stream_seed(config.seed, 100 + i as u64, 0)) {
                exec.upload(t, &values)?;
            }
        }
        let replay = EpisodeReplay::new(dims.obs, dims.act, config.vdfp.window, config.vdfp.min_window, config.vdfp.gamma, config.vdfp.replay_windows);
        Ok(VdfpTrainer {
            config: config.clone(),
            kind,
            params,
            model,
            exec,
            replay,
            batch: WindowBatch::default(),
            step: 0,
            episode: 0,
            evaluations: 0,
            losses: [None; 5],
            diagnostics: [None; 3],
            recent_returns: Default::default(),
            return_updates: 0,
            last_eval: None,
        })
    }

    pub fn model(&self) -> &VdfpModel {
        &self.model
    }

    pub fn executor(&mut self) -> &mut dyn Executor {
        self.exec
    }

    pub fn step(&self) -> u64 {
        self.step
    }

    /// Loads a checkpoint taken by a run with the same config.
    pub fn restore(&mut self, ckpt: Checkpoint, run: &str) -> Result<(), TrainError> {
        let resume_err = |message: String| TrainError::Resume { run: run.to_string(), message };
        if ckpt.state.algo != self.config.algo {
            return Err(resume_err(format!("the checkpoint was written by algorithm {:?}, this run is {:?}", ckpt.state.algo, self.config.algo)));
        }
        if ckpt.state.model_config != model_config(&self.config) {
            return Err(resume_err("the run's config.toml differs from the one its checkpoint was trained with".into()));
        }
        let by_name: std::collections::HashMap<_, _> = ckpt.tensors.into_iter().collect();
        for set in self.model.param_sets() {
            for (name, t) in set.named_params() {
                for (suffix, offset_of) in [("", 0usize), (".adam_m", 1), (".adam_v", 2)] {
                    let key = format!("{name}{suffix}");
                    let values = by_name.get(&key).ok_or_else(|| resume_err(format!("the checkpoint lacks tensor {key}")))?;
                    let target = moment_view(set, t, offset_of);
                    if values.len() != target.len {
                        return Err(resume_err(format!("tensor {key} has {} values, the model needs {}", values.len(), target.len)));
                    }
                    self.exec.upload(target, values)?;
                }
            }
        }
        self.exec.set_counters(&ckpt.state.counters)?;
        self.replay.import(ckpt.episodes).map_err(resume_err)?;
        self.step = ckpt.state.step;
        self.episode = ckpt.state.episode;
        self.evaluations = ckpt.state.evaluations;
        let saved = |name: &str| ckpt.state.losses.iter().find(|(n, _)| n == name).and_then(|(_, v)| *v);
        for (slot, name) in self.losses.iter_mut().zip(LOSS_NAMES) {
            *slot = saved(name);
        }
        for (slot, name) in self.diagnostics.iter_mut().zip(DIAGNOSTIC_NAMES) {
            *slot = saved(name);
        }
        self.return_updates = ckpt.state.return_updates;
        Ok(())
    }

    fn checkpoint(&mut self) -> Result<Checkpoint, TrainError> {
        let mut tensors = Vec::new();
        for set in self.model.param_sets() {
            for (name, t) in set.named_params() {
                for (suffix, which) in [("", 0usize), (".adam_m", 1), (".adam_v", 2)] {
                    tensors.push((format!("{name}{suffix}"), self.exec.download(moment_view(set, t, which))?));
                }
            }
        }
        Ok(Checkpoint {
            state: TrainerState {
                algo: self.config.algo.clone(),
                step: self.step,
                episode: self.episode,
                counters: self.exec.counters()?,
                losses: LOSS_NAMES.iter().zip(self.losses).chain(DIAGNOSTIC_NAMES.iter().zip(self.diagnostics)).map(|(n, v)| (n.to_string(), v)).collect(),
                return_updates: self.return_updates,
                evaluations: self.evaluations,
                model_config: model_config(&self.config),
            },
            tensors,
            episodes: self.replay.export(),
        })
    }

    /// The deterministic policy's action for one observation.
    pub fn policy(&mut self, obs: &[f32]) -> Result<Vec<f32>, TrainError> {
        self.exec.upload(self.model.io.act_state, obs)?;
        self.exec.run(&self.model.act)?;
        Ok(self.exec.download(self.model.io.act_action)?)
    }

    fn phase(&self) -> &'static str {
        let v = &self.config.vdfp;
        if self.step < v.collect_steps {
            "collect"
        } else if self.step < v.pretrain_until {
            "pre-train"
        } else {
            "train"
        }
    }

    fn upload_batch(&mut self, purpose: u64, index: u64) -> Result<(), TrainError> {
        let mut rng = StdRng::seed_from_u64(stream_seed(self.config.seed, purpose, index));
        self.replay.sample(&mut rng, self.config.vdfp.batch_size, &mut self.batch);
        let io = self.model.io;
        self.exec.upload(io.windows, &self.batch.windows)?;
        self.exec.upload(io.conditions, &self.batch.conditions)?;
        self.exec.upload(io.states, &self.batch.states)?;
        self.exec.upload(io.returns, &self.batch.returns)?;
        Ok(())
    }

    fn train_return_model(&mut self, index: u64) -> Result<(), TrainError> {
        self.upload_batch(PURPOSE_RETURN_BATCH, index)?;
        self.exec.run(&self.model.train_return)?;
        self.return_updates += 1;
        Ok(())
    }

    /// This step's updates, run while MuJoCo simulates.
    fn updates(&mut self) -> Result<(), TrainError> {
        let v = self.config.vdfp.clone();
        if self.step < v.collect_steps || self.replay.windows() == 0 {
            return Ok(());
        }
        self.upload_batch(PURPOSE_BATCH, self.step)?;
        self.exec.run(&self.model.train_vae)?;
        if self.step >= v.pretrain_until {
            self.exec.run(&self.model.train_actor)?;
            if self.step % v.return_every == 0 {
                self.train_return_model(self.step)?;
            }
        }
        Ok(())
    }

    /// Reads the losses and diagnostics back; a non-finite loss stops the run.
    fn read_losses(&mut self, run: &str) -> Result<(), TrainError> {
        let io = self.model.io;
        let read1 = |exec: &mut dyn Executor, t| -> Result<f64, TrainError> { Ok(exec.download(t)?[0] as f64) };
        let v = &self.config.vdfp;
        let vae_trained = self.step > v.collect_steps && self.replay.windows() > 0;
        let actor_trained = self.step > v.pretrain_until;
        if self.return_updates > 0 {
            self.losses[0] = Some(read1(self.exec, io.loss_return)?);
            let pred = self.exec.download(io.predicted_returns)?;
            self.diagnostics[0] = Some(pred.iter().map(|&x| x as f64).sum::<f64>() / pred.len() as f64);
            self.diagnostics[1] = Some(self.batch.returns.iter().map(|&x| x as f64).sum::<f64>() / self.batch.returns.len().max(1) as f64);
        }
        if vae_trained {
            let rec = read1(self.exec, io.loss_reconstruction)?;
            let kl = read1(self.exec, io.loss_kl)?;
            self.losses[1] = Some(rec + kl);
            self.losses[2] = Some(rec);
            self.losses[3] = Some(kl);
        }
        if actor_trained {
            self.losses[4] = Some(read1(self.exec, io.loss_actor)?);
            let a = self.exec.download(io.actor_actions)?;
            self.diagnostics[2] = Some(a.iter().filter(|x| x.abs() > 0.99).count() as f64 / a.len() as f64);
        }
        for (name, value) in LOSS_NAMES.iter().zip(self.losses) {
            if let Some(x) = value
                && !x.is_finite()
            {
                return Err(TrainError::NonFinite { loss: name.to_string(), value: x, step: self.step, run: run.to_string() });
            }
        }
        Ok(())
    }

    /// Runs `episodes` deterministic-policy episodes; returns (mean, std) of their returns.
    pub fn evaluate(&mut self, episodes: u32) -> Result<(f64, f64), TrainError> {
        let mut task = Task::new(self.kind, self.params.clone(), 0)?;
        let mut returns = Vec::new();
        for e in 0..episodes {
            task.seed(stream_seed(self.config.seed, PURPOSE_EVAL, self.evaluations * 1000 + e as u64));
            let mut obs = task.reset();
            let mut total = 0.0;
            loop {
                let obs32: Vec<f32> = obs.iter().map(|&x| x as f32).collect();
                let action: Vec<f64> = self.policy(&obs32)?.iter().map(|&a| a as f64).collect();
                let step = task.step(&action)?;
                total += step.reward;
                if step.done() {
                    break;
                }
                obs = step.obs;
            }
            returns.push(total);
        }
        self.evaluations += 1;
        let n = returns.len() as f64;
        let mean = returns.iter().sum::<f64>() / n;
        let std = (returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt();
        Ok((mean, std))
    }

    /// Trains until `total_steps` (or until `stop` is raised, then up to the
    /// end of the current episode, checkpointing there).
    pub fn train(&mut self, run: &RunDir, stop: &AtomicBool, mut on_progress: impl FnMut(&Progress)) -> Result<TrainSummary, TrainError> {
        let run_name = run.path.display().to_string();
        let resumed_at = (self.step > 0).then_some(self.step);
        let mut metrics = CsvLog::open(&run.metrics_path(), &METRIC_COLUMNS, resumed_at)?;
        let mut evals = CsvLog::open(&run.eval_path(), &EVAL_COLUMNS, resumed_at)?;
        let total = self.config.total_steps;
        let spec = EnvSpec { kind: self.kind, params: self.params.clone(), delay: self.config.env.delay };
        let mut runner = EnvRunner::spawn_from(spec, 1, stream_seed(self.config.seed, PURPOSE_EPISODE, 0), self.episode)?;
        let bounds: Vec<[f64; 2]> = Task::new(self.kind, self.params.clone(), 0)?.action_bounds().to_vec();
        let mut obs: Vec<f32> = runner.initial_observations()[0].iter().map(|&x| x as f32).collect();
        let (obs_dim, act_dim) = (self.model.dims.obs, self.model.dims.act);
        let mut ep_states: Vec<f32> = Vec::with_capacity(1000 * obs_dim);
        let mut ep_actions: Vec<f32> = Vec::with_capacity(1000 * act_dim);
        let mut ep_rewards: Vec<f64> = Vec::with_capacity(1000);
        let start = Instant::now();
        let start_step = self.step;
        let mut last_checkpoint = self.step;
        let mut interrupted = false;
        let wall = |s: &Instant| s.elapsed().as_secs_f64();
        let sps = |s: &Instant, steps: u64| steps as f64 / s.elapsed().as_secs_f64().max(1e-9);

        while self.step < total {
            // Act: the actor's action plus clipped Gaussian exploration noise.
            let mean_action = self.policy(&obs)?;
            let mut noise = StdRng::seed_from_u64(stream_seed(self.config.seed, PURPOSE_EXPLORE, self.step));
            let action: Vec<f64> = mean_action
                .iter()
                .zip(&bounds)
                .map(|(&a, [lo, hi])| (a as f64 + self.config.vdfp.exploration_noise * noise.sample::<f64, _>(StandardNormal)).clamp(*lo, *hi))
                .collect();
            runner.send(vec![action.clone()])?;
            self.updates()?;
            let outcome = runner.receive()?.remove(0);
            ep_states.extend_from_slice(&obs);
            ep_actions.extend(action.iter().map(|&a| a as f32));
            ep_rewards.push(outcome.reward);
            self.step += 1;

            if self.step % self.config.run.log_every == 0 || self.step == total {
                self.read_losses(&run_name)?;
            }
            if self.config.run.eval_every > 0 && self.step % self.config.run.eval_every == 0 {
                let (mean, std) = self.evaluate(self.config.run.eval_episodes)?;
                self.last_eval = Some((mean, std));
                evals.row(&[self.step.to_string(), cell(Some(mean)), cell(Some(std)), self.config.run.eval_episodes.to_string()])?;
                evals.flush()?;
            }

            match outcome.finished {
                None => obs = outcome.obs.iter().map(|&x| x as f32).collect(),
                Some(done) => {
                    let length = ep_rewards.len() as u64;
                    self.replay.push(std::mem::take(&mut ep_states), std::mem::take(&mut ep_actions), &ep_rewards);
                    ep_rewards.clear();
                    let v = &self.config.vdfp;
                    if self.step > v.collect_steps && self.step <= v.pretrain_until {
                        for k in 0..length / v.pretrain_return_every {
                            self.train_return_model(self.step * 1000 + k)?;
                        }
                    }
                    self.episode += 1;
                    self.recent_returns.push_back(done.episodic_return);
                    if self.recent_returns.len() > 100 {
                        self.recent_returns.pop_front();
                    }
                    let mut row = vec![self.step.to_string(), self.episode.to_string(), cell(Some(done.episodic_return)), done.length.to_string()];
                    row.extend(self.losses.iter().map(|&l| cell(l)));
                    row.extend(self.diagnostics.iter().map(|&d| cell(d)));
                    row.push(format!("{:.1}", sps(&start, self.step - start_step)));
                    row.push(format!("{:.3}", wall(&start)));
                    metrics.row(&row)?;
                    obs = done.next_obs.iter().map(|&x| x as f32).collect();
                    let every = self.config.run.checkpoint_every;
                    let due = every > 0 && self.step - last_checkpoint >= every;
                    let stopping = stop.load(Ordering::Relaxed);
                    if due || stopping {
                        metrics.flush()?;
                        let ckpt = self.checkpoint()?;
                        checkpoint::save(&run.path, &ckpt)?;
                        last_checkpoint = self.step;
                    }
                    if stopping {
                        interrupted = true;
                        break;
                    }
                }
            }
            if self.step % 100 == 0 || self.step == total {
                let mean = (!self.recent_returns.is_empty()).then(|| self.recent_returns.iter().sum::<f64>() / self.recent_returns.len() as f64);
                on_progress(&Progress {
                    step: self.step,
                    total,
                    phase: self.phase(),
                    latest_return: self.recent_returns.back().copied(),
                    mean_return: mean,
                    steps_per_second: sps(&start, self.step - start_step),
                });
            }
        }
        metrics.flush()?;
        evals.flush()?;
        if !interrupted && last_checkpoint != self.step {
            // The end of the run: checkpoint the final state (mid-episode data is dropped).
            let ckpt = self.checkpoint()?;
            checkpoint::save(&run.path, &ckpt)?;
        }
        runner.stop()?;
        Ok(TrainSummary { steps: self.step, episodes: self.episode, interrupted, last_eval: self.last_eval, steps_per_second: sps(&start, self.step - start_step) })
    }
}

/// Seconds per call of each part of the post-pre-train loop, measured by
/// [`VdfpTrainer::bench_components`].
#[derive(Clone, Debug)]
pub struct ComponentTimes {
    pub act: f64,
    pub batch: f64,
    pub vae: f64,
    pub actor: f64,
    pub return_model: f64,
    pub env_step: f64,
    pub return_every: u64,
}

impl ComponentTimes {
    /// Env steps per second of the whole loop: device work per step plus
    /// the part of the env step it does not hide (physics overlaps the updates).
    pub fn loop_steps_per_second(&self) -> f64 {
        let device = self.batch + self.vae + self.actor + self.return_model / self.return_every as f64;
        1.0 / (self.act + device.max(self.env_step))
    }
}

impl VdfpTrainer<'_> {
    /// Times each program on this executor over `seconds` each, with the
    /// replay store filled with synthetic episodes (values do not change the cost).
    pub fn bench_components(&mut self, seconds: f64) -> Result<ComponentTimes, TrainError> {
        let (s, a) = (self.model.dims.obs, self.model.dims.act);
        self.fill_replay_synthetic(9);
        let sync = |t: &mut Self| -> Result<(), TrainError> {
            t.exec.download(t.model.io.loss_actor)?;
            Ok(())
        };
        let time = |t: &mut Self, f: &mut dyn FnMut(&mut Self, u64) -> Result<(), TrainError>| -> Result<f64, TrainError> {
            f(t, 0)?; // warm-up (compiles GPU programs)
            sync(t)?;
            let start = Instant::now();
            let mut n = 0u64;
            while start.elapsed().as_secs_f64() < seconds || n < 3 {
                f(t, n)?;
                n += 1;
                if n % 10 == 0 {
                    sync(t)?;
                }
            }
            sync(t)?;
            Ok(start.elapsed().as_secs_f64() / n as f64)
        };
        let obs = vec![0.1f32; s];
        let act = time(self, &mut |t, _| t.policy(&obs).map(|_| ()))?;
        let batch = time(self, &mut |t, i| t.upload_batch(PURPOSE_BATCH, i))?;
        let vae = time(self, &mut |t, _| Ok(t.exec.run(&t.model.train_vae)?))?;
        let actor = time(self, &mut |t, _| Ok(t.exec.run(&t.model.train_actor)?))?;
        let return_model = time(self, &mut |t, _| Ok(t.exec.run(&t.model.train_return)?))?;
        let mut task = Task::new(self.kind, self.params.clone(), 0)?;
        task.reset();
        let zero = vec![0.0; a];
        let start = Instant::now();
        let mut n = 0u64;
        while start.elapsed().as_secs_f64() < seconds {
            if task.step(&zero)?.done() {
                task.reset();
            }
            n += 1;
        }
        let env_step = start.elapsed().as_secs_f64() / n as f64;
        Ok(ComponentTimes { act, batch, vae, actor, return_model, env_step, return_every: self.config.vdfp.return_every })
    }
}

impl VdfpTrainer<'_> {
    /// Fills the replay store with random episodes (benchmarks and executor-agreement tests).
    pub fn fill_replay_synthetic(&mut self, seed: u64) {
        let (s, a) = (self.model.dims.obs, self.model.dims.act);
        let mut rng = StdRng::seed_from_u64(seed);
        while self.replay.windows() < self.config.vdfp.batch_size * 4 || self.replay.episodes() < 4 {
            let len = rng.random_range(50..300);
            let states: Vec<f32> = (0..len * s).map(|_| rng.random_range(-1.0..1.0)).collect();
            let actions: Vec<f32> = (0..len * a).map(|_| rng.random_range(-1.0..1.0)).collect();
            let rewards: Vec<f64> = (0..len).map(|_| rng.random_range(-1.0..1.0)).collect();
            self.replay.push(states, actions, &rewards);
        }
    }

    /// One update of every model on batch `index` (the same batch on any
    /// executor for the same seed): return model, VAE, actor.
    pub fn update_all(&mut self, index: u64) -> Result<(), TrainError> {
        self.train_return_model(index)?;
        self.upload_batch(PURPOSE_BATCH, index)?;
        self.exec.run(&self.model.train_vae)?;
        self.exec.run(&self.model.train_actor)?;
        Ok(())
    }

    /// Every parameter by name.
    pub fn parameters(&mut self) -> Result<Vec<(String, Vec<f32>)>, TrainError> {
        let mut out = Vec::new();
        for set in self.model.param_sets() {
            for (name, t) in set.named_params() {
                out.push((name.to_string(), self.exec.download(t)?));
            }
        }
        Ok(out)
    }

    /// The last losses read back, by name.
    pub fn losses(&mut self) -> Result<Vec<(&'static str, f64)>, TrainError> {
        let io = self.model.io;
        let mut out = Vec::new();
        for (name, t) in [("return", io.loss_return), ("reconstruction", io.loss_reconstruction), ("kl", io.loss_kl), ("actor", io.loss_actor)] {
            out.push((name, self.exec.download(t)?[0] as f64));
        }
        Ok(out)
    }
}

/// The parameter tensor `t` of `set` (which = 0), or its Adam first (1) or second (2) moment.
fn moment_view(set: &crate::nn::layers::ParamSet, t: crate::nn::graph::T, which: usize) -> crate::nn::graph::T {
    let base = [set.span_param, set.span_m, set.span_v][which];
    crate::nn::graph::T { offset: base.offset + (t.offset - set.span_param.offset), len: t.len }
}

/// A shared flag raised by Ctrl-C.
pub fn interrupt_flag() -> Arc<AtomicBool> {
    Arc::new(AtomicBool::new(false))
}
