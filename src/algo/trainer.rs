//! The training loop every off-policy algorithm shares, and the [`Agent`]
//! trait an algorithm implements to plug into it.
//!
//! Agents act in `[-1, 1]` per action dimension (their tanh outputs); the
//! loop maps that box onto the task's control range (InvertedPendulum's is
//! `[-3, 3]`; the locomotion tasks' is `[-1, 1]`, where the map is the
//! identity), and agents store and learn from the `[-1, 1]` actions.
//!
//! Each env step: the agent's deterministic action plus Gaussian exploration
//! noise (clipped to `[-1, 1]`; or uniform random actions while the agent
//! asks for them) goes to the MuJoCo thread; while it simulates, the
//! agent runs this step's updates ([`Agent::updates`]); then the transition
//! is handed over ([`Agent::observe`]) and, at episode ends, the whole
//! episode ([`Agent::episode_end`]). Losses are read back every `log_every`
//! steps (a NaN or infinity stops the run naming the loss). The
//! deterministic policy is evaluated on its own task every `eval_every`
//! steps (and training ends at the first evaluation that reaches
//! `stop_at_return`, where one is set). Checkpoints are taken at the first
//! episode end after every `checkpoint_every` steps, so a resumed run starts
//! at an episode boundary and, with every random number keyed on (seed,
//! step) or (seed, episode), continues exactly as the uninterrupted run
//! would.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use crate::config::RunConfig;
use crate::env::{EnvRunner, EnvSpec, Task, TaskKind, TaskParams};
use crate::nn::executor::Executor;
use crate::run::checkpoint::{self, Checkpoint, NamedTensor, TrainerState};
use crate::run::tensorboard::EventWriter;
use crate::run::{CsvLog, EVAL_COLUMNS, RunDir, cell};

/// Why training stopped early, or how it failed.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("loss {loss} became {value} at step {step}; the last good checkpoint (if any) is kept in {run}")]
    NonFinite { loss: String, value: f64, step: u64, run: String },
    #[error(
        "the policy's action became {value} at step {step} (training diverged); the last good checkpoint (if any) is kept in {run}"
    )]
    NonFiniteAction { value: f64, step: u64, run: String },
    #[error(transparent)]
    Core(#[from] crate::Error),
    #[error(transparent)]
    Env(#[from] crate::env::EnvError),
    #[error(transparent)]
    Run(#[from] crate::run::RunError),
    #[error("cannot resume {run}: {message}")]
    Resume { run: String, message: String },
    /// What watched an evaluation failed (a video's renderer or encoder).
    #[error("{0}")]
    Watch(String),
    /// A request out of range (e.g. too many evaluation episodes).
    #[error("{0}")]
    Config(String),
    /// The deadline set by [`Trainer::quit_at`] passed (a benchmark's time limit).
    #[error("the training loop's deadline passed")]
    Deadline,
}

/// What a finished (or interrupted) run reports.
#[derive(Clone, Debug)]
pub struct TrainSummary {
    pub steps: u64,
    pub episodes: u64,
    pub interrupted: bool,
    /// Training ended early because an evaluation reached `run.stop_at_return`.
    pub reached_stop_return: bool,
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
    /// The latest evaluation: (step, mean, std).
    pub last_eval: Option<(u64, f64, f64)>,
    /// The executor's running totals (for `bench train`'s counts per step).
    pub counts: crate::nn::counts::ExecutorCounts,
    /// The host's recording time so far on a wgpu executor (`Executor::host_recording_ns`).
    pub host_recording_ns: Option<u64>,
}

/// Mixes a seed with a purpose and an index into an independent stream seed.
pub fn stream_seed(seed: u64, purpose: u64, index: u64) -> u64 {
    let mut x = seed ^ purpose.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ index.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x ^= x >> 31;
    x = x.wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 29)
}

// Random-stream purposes (see `stream_seed`); VDFP's own are in `algo::vdfp`.
pub const PURPOSE_EXPLORE: u64 = 1;
pub const PURPOSE_BATCH: u64 = 2;
pub const PURPOSE_EVAL: u64 = 4;

/// The most evaluation episodes whose simulators run at once (in lockstep).
const EVAL_AT_ONCE: usize = 64;
pub const PURPOSE_EPISODE: u64 = 5;
pub const PURPOSE_INIT: u64 = 100;

/// The config parts a checkpoint belongs to (everything but run-folder settings and the step budget).
pub fn model_config(config: &RunConfig) -> String {
    let mut c = config.clone();
    c.run = Default::default();
    c.total_steps = 0;
    c.to_toml()
}

/// A checkpoint's model config with the keys its binary did not have yet
/// filled in at their defaults (each new setting defaults to the behaviour
/// before it, so that is what it trained with).
pub fn checkpoint_model_config(recorded: &str) -> String {
    crate::config::with_missing_keys_from(recorded, &model_config(&RunConfig::default()))
}

/// Whether `config` is the model config a checkpoint recorded (`recorded`).
pub fn config_matches_checkpoint(recorded: &str, config: &RunConfig) -> bool {
    crate::config::toml_differences(&checkpoint_model_config(recorded), &model_config(config)).is_empty()
}

/// How the loop explores at a step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Exploration {
    /// Policy action plus N(0, std), clipped to the bounds.
    Gaussian(f64),
    /// Uniform over the action bounds (e.g. DDPG's first steps).
    Uniform,
    /// The agent's own stochastic policy ([`Agent::sample_action`]).
    Sampled,
}

/// One finished training episode as the loop saw it.
pub struct EpisodeData<'a> {
    pub states: &'a [f32],
    pub actions: &'a [f32],
    /// Rewards as delivered (after the reward delay).
    pub rewards: &'a [f64],
}

/// Whether a metric is a loss (a non-finite one stops the run) or a diagnostic.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MetricKind {
    Loss,
    Diagnostic,
}

/// A metric an agent reports: its `metrics.csv` column and TensorBoard tag.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MetricSpec {
    pub name: &'static str,
    pub kind: MetricKind,
}

impl MetricSpec {
    pub const fn loss(name: &'static str) -> Self {
        MetricSpec { name, kind: MetricKind::Loss }
    }

    pub const fn diagnostic(name: &'static str) -> Self {
        MetricSpec { name, kind: MetricKind::Diagnostic }
    }
}

/// One reading of an agent's metrics, each value under its name (`None`: not known yet).
#[derive(Clone, Debug)]
pub struct MetricsRecord {
    specs: &'static [MetricSpec],
    values: Vec<Option<f64>>,
}

impl MetricsRecord {
    /// A record of `specs` with no values yet.
    pub fn empty(specs: &'static [MetricSpec]) -> Self {
        MetricsRecord { specs, values: vec![None; specs.len()] }
    }

    /// Sets metric `name` (a name the agent does not report is a bug: it panics).
    pub fn set(&mut self, name: &str, value: f64) {
        let i = self.specs.iter().position(|s| s.name == name).unwrap_or_else(|| panic!("no metric named {name}"));
        self.values[i] = Some(value);
    }

    pub fn get(&self, name: &str) -> Option<f64> {
        self.specs.iter().position(|s| s.name == name).and_then(|i| self.values[i])
    }

    /// Every metric with its value, in the agent's order.
    pub fn iter(&self) -> impl Iterator<Item = (&MetricSpec, Option<f64>)> {
        self.specs.iter().zip(self.values.iter().copied())
    }
}

/// What an agent saves, and loads back from a checkpoint.
pub struct AgentState {
    /// Parameters and optimiser state by name and shape.
    pub tensors: Vec<NamedTensor>,
    /// The replay store as named flat tensors (each algorithm's own layout).
    pub replay: Vec<(String, Vec<f32>)>,
    /// The agent's own counters and layout, in `state.json`.
    pub counters: serde_json::Value,
}

/// Why a checkpoint's agent state does not load into an agent.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    #[error("the checkpoint lacks tensor {0}")]
    MissingTensor(String),
    #[error("tensor {name} has {found} values, the model needs {needed}")]
    WrongSize { name: String, found: usize, needed: usize },
    #[error("state.json lacks agent.{0}")]
    MissingCounter(String),
    /// The replay store's tensors or layout do not fit this agent.
    #[error("{0}")]
    Replay(String),
    #[error(transparent)]
    Executor(#[from] crate::Error),
}

/// A whole-number counter of an agent's saved `state.json` entry.
pub fn saved_counter(counters: &serde_json::Value, key: &str) -> Result<u64, LoadError> {
    counters[key].as_u64().ok_or_else(|| LoadError::MissingCounter(key.to_string()))
}

/// The name prefix of a graph's output tensors (what the host reads back).
pub const OUTPUT_PREFIX: &str = "out.";

/// What an algorithm provides to the shared loop.
pub trait Agent {
    /// The config's `algo` name.
    fn algo(&self) -> &'static str;
    /// The losses and diagnostics it reports, in `metrics.csv`'s column order.
    fn metrics(&self) -> &'static [MetricSpec];
    /// The deterministic policy.
    fn policy(&mut self, obs: &[f32]) -> Result<Vec<f32>, TrainError>;
    /// The deterministic policy for `rows` states at once (`obs` row-major),
    /// as evaluation's episodes step in lockstep: one batched forward where
    /// the agent has a program for that many rows
    /// ([`BatchedPolicy`](super::batched_policy::BatchedPolicy)), else one
    /// state at a time. Either way each row's action is what `policy` gives.
    fn policy_rows(&mut self, obs: &[f32], rows: usize) -> Result<Vec<f32>, TrainError> {
        policy_row_by_row(self, obs, rows)
    }
    fn exploration(&self, step: u64) -> Exploration;
    /// An action drawn from the agent's stochastic policy at `step` (for
    /// [`Exploration::Sampled`]); the loop clamps it into the action box when
    /// it steps the task, and hands the agent the action as drawn.
    fn sample_action(&mut self, obs: &[f32], _step: u64) -> Result<Vec<f32>, TrainError> {
        self.policy(obs)
    }
    /// This step's updates, run while MuJoCo simulates the step.
    fn updates(&mut self, step: u64) -> Result<(), TrainError>;
    /// The step's transition, once MuJoCo has returned it. `terminated`
    /// marks a termination (not a time-out): the value after it is zero.
    /// Agents that learn from whole episodes ignore it.
    fn observe(
        &mut self,
        _obs: &[f32],
        _action: &[f32],
        _reward: f64,
        _next_obs: &[f32],
        _terminated: bool,
    ) -> Result<(), TrainError> {
        Ok(())
    }
    /// A finished episode (`step` is the env steps done so far). Agents that
    /// learn from transitions ignore it.
    fn episode_end(&mut self, _step: u64, _episode: EpisodeData<'_>) -> Result<(), TrainError> {
        Ok(())
    }
    /// Reads the metrics back.
    fn read_metrics(&mut self, step: u64) -> Result<MetricsRecord, TrainError>;
    fn phase(&self, step: u64) -> &'static str;
    fn executor(&mut self) -> &mut dyn Executor;
    /// The tensor layout its executor holds (its `out.*` tensors are what
    /// the metrics read back, checkpointed by the loop).
    fn graph(&self) -> &crate::nn::graph::Graph;
    /// Parameters and optimiser state by name, the replay store as named
    /// tensors, and the agent's own counters.
    fn save(&mut self) -> Result<AgentState, TrainError>;
    fn load(&mut self, state: AgentState) -> Result<(), LoadError>;
    /// For benchmarks of the steady loop: fills the replay store with
    /// synthetic data and returns the first step of the agent's steady
    /// phase (past any random collection and pre-training), where the loop
    /// can start.
    fn prefill_for_benchmark(&mut self) -> Result<u64, TrainError> {
        Ok(0)
    }
}

/// The mean and (population) standard deviation of evaluation returns.
fn mean_and_std(returns: &[f64]) -> (f64, f64) {
    let n = returns.len() as f64;
    let mean = returns.iter().sum::<f64>() / n;
    let std = (returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt();
    (mean, std)
}

/// [`Agent::policy_rows`] one state at a time.
pub fn policy_row_by_row<A: Agent + ?Sized>(agent: &mut A, obs: &[f32], rows: usize) -> Result<Vec<f32>, TrainError> {
    let width = obs.len() / rows.max(1);
    let mut actions = Vec::new();
    for state in obs.chunks(width.max(1)) {
        actions.extend(agent.policy(state)?);
    }
    Ok(actions)
}

/// The loop's own state, around an agent.
pub struct Trainer<'a> {
    pub config: RunConfig,
    kind: TaskKind,
    params: TaskParams,
    pub agent: Box<dyn Agent + 'a>,
    step: u64,
    episode: u64,
    evaluations: u64,
    metrics: Vec<Option<f64>>,
    recent_returns: std::collections::VecDeque<f64>,
    last_eval: Option<(f64, f64)>,
    last_eval_step: Option<u64>,
    /// An evaluation reached `run.stop_at_return`: no more training.
    reached_stop_return: bool,
    /// Seconds trained before this process took over (from the checkpoint).
    wall_time_before: f64,
    /// The task's control range per action dimension.
    action_bounds: Vec<[f64; 2]>,
    /// One task per evaluation episode, made on first use.
    eval_tasks: Vec<Task>,
    /// Where `train` ends at once, without a checkpoint ([`Trainer::quit_at`]).
    deadline: Option<Instant>,
    /// Env steps between two progress reports.
    progress_every: u64,
}

impl<'a> Trainer<'a> {
    pub fn new(config: &RunConfig, agent: Box<dyn Agent + 'a>) -> Result<Self, TrainError> {
        let (kind, params) = config.task()?;
        let n = agent.metrics().len();
        let action_bounds = Task::new(kind, params.clone(), 0)?.action_bounds().to_vec();
        Ok(Trainer {
            action_bounds,
            config: config.clone(),
            kind,
            params,
            agent,
            step: 0,
            episode: 0,
            evaluations: 0,
            metrics: vec![None; n],
            recent_returns: Default::default(),
            last_eval: None,
            last_eval_step: None,
            reached_stop_return: false,
            wall_time_before: 0.0,
            eval_tasks: Vec::new(),
            deadline: None,
            progress_every: 100,
        })
    }

    pub fn step(&self) -> u64 {
        self.step
    }

    /// Starts a fresh trainer at `step` instead of 0 (benchmarks of the
    /// steady loop, after [`Agent::prefill_for_benchmark`]).
    pub fn start_at(&mut self, step: u64) {
        self.step = step;
    }

    /// Ends [`train`](Self::train) at `deadline` wherever it is, mid-episode
    /// or mid-evaluation, without a checkpoint: a benchmark's time limit,
    /// which must not wait for an episode's end.
    pub fn quit_at(&mut self, deadline: Instant) {
        self.deadline = Some(deadline);
    }

    /// Reports progress every `steps` env steps instead of every 100 (a
    /// benchmark's finer clock).
    pub fn report_progress_every(&mut self, steps: u64) {
        self.progress_every = steps.max(1);
    }

    fn past_deadline(&self) -> bool {
        self.deadline.is_some_and(|at| Instant::now() >= at)
    }

    /// Loads a checkpoint taken by a run with the same config.
    /// Loads a policy file (`checkpoint::load_policy`) into the agent's
    /// tensors of the same names: enough to evaluate and act, not to train.
    pub fn load_policy(&mut self, policy: &crate::run::checkpoint::Policy, run: &str) -> Result<(), TrainError> {
        let resume_err = |message: String| TrainError::Resume { run: run.to_string(), message };
        self.evaluations = policy.evaluations;
        for t in &policy.tensors {
            let target = self.agent.graph().named().iter().find(|(name, _)| *name == t.name).map(|(_, target)| *target);
            let target = target.ok_or_else(|| {
                resume_err(format!("its policy has {}, which this run's {} model lacks", t.name, self.config.algo))
            })?;
            if target.len != t.data.len() {
                return Err(resume_err(format!(
                    "its policy's {} has {} values, this run's model {}",
                    t.name,
                    t.data.len(),
                    target.len
                )));
            }
            self.agent.executor().upload(target, &t.data)?;
        }
        Ok(())
    }

    pub fn restore(&mut self, ckpt: Checkpoint, run: &str) -> Result<(), TrainError> {
        let resume_err = |message: String| TrainError::Resume { run: run.to_string(), message };
        if ckpt.state.algo != self.config.algo {
            return Err(resume_err(format!(
                "the checkpoint was written by algorithm {:?}, this run is {:?}",
                ckpt.state.algo, self.config.algo
            )));
        }
        if !config_matches_checkpoint(&ckpt.state.model_config, &self.config) {
            return Err(resume_err(
                "the run's config.toml differs from the one its checkpoint was trained with".into(),
            ));
        }
        let state = &ckpt.state;
        let counters = self.agent.executor().counters()?.len();
        if state.counters.len() != counters {
            return Err(resume_err(format!(
                "its state.json has {} RNG and step counters, the model has {counters}",
                state.counters.len()
            )));
        }
        if state.episode > state.step {
            return Err(resume_err(format!(
                "its state.json says {} episodes in {} steps (each episode takes a step at least)",
                state.episode, state.step
            )));
        }
        if state.evaluations > state.step {
            return Err(resume_err(format!(
                "its state.json says {} evaluations in {} steps",
                state.evaluations, state.step
            )));
        }
        if !(state.wall_time >= 0.0 && state.wall_time.is_finite()) {
            return Err(resume_err(format!("its state.json has wall_time {}", state.wall_time)));
        }
        let (outputs, tensors): (Vec<_>, Vec<_>) =
            ckpt.tensors.into_iter().partition(|t| t.name.starts_with(OUTPUT_PREFIX));
        let state = AgentState { tensors, replay: ckpt.replay, counters: ckpt.state.agent };
        self.agent.load(state).map_err(|e| resume_err(e.to_string()))?;
        // The outputs the metrics read: a loss of sparse updates reports its
        // last value until the next one, as in a run that never stopped.
        // (Checkpoints from before they were kept have none.)
        for (name, t) in self.graph_outputs() {
            if let Some(saved) = outputs.iter().find(|o| o.name == name) {
                if saved.data.len() != t.len {
                    return Err(resume_err(format!(
                        "its output {name} holds {} values, the model's {}",
                        saved.data.len(),
                        t.len
                    )));
                }
                self.agent.executor().upload(t, &saved.data)?;
            }
        }
        self.agent.executor().set_counters(&ckpt.state.counters)?;
        self.step = ckpt.state.step;
        self.episode = ckpt.state.episode;
        self.evaluations = ckpt.state.evaluations;
        self.wall_time_before = ckpt.state.wall_time;
        self.reached_stop_return = ckpt.state.reached_stop_return;
        let names: Vec<&str> = self.agent.metrics().iter().map(|m| m.name).collect();
        for (slot, name) in self.metrics.iter_mut().zip(names) {
            *slot = ckpt.state.losses.iter().find(|(n, _)| n == name).and_then(|(_, v)| *v);
        }
        Ok(())
    }

    /// The graph's `out.*` tensors: losses and diagnostics the metrics read
    /// back, and actions.
    fn graph_outputs(&self) -> Vec<(String, crate::nn::graph::T)> {
        self.agent.graph().named().iter().filter(|(name, _)| name.starts_with(OUTPUT_PREFIX)).cloned().collect()
    }

    fn checkpoint(&mut self, wall_time: f64) -> Result<Checkpoint, TrainError> {
        let AgentState { mut tensors, replay, counters: agent } = self.agent.save()?;
        for (name, t) in self.graph_outputs() {
            let data = self.agent.executor().download(t)?;
            tensors.push(crate::run::checkpoint::NamedTensor { name, shape: vec![t.len], data });
        }
        let names: Vec<&str> = self.agent.metrics().iter().map(|m| m.name).collect();
        Ok(Checkpoint {
            state: TrainerState {
                algo: self.config.algo.clone(),
                step: self.step,
                episode: self.episode,
                counters: self.agent.executor().counters()?,
                losses: names.iter().zip(&self.metrics).map(|(n, v)| (n.to_string(), *v)).collect(),
                agent,
                evaluations: self.evaluations,
                model_config: model_config(&self.config),
                wall_time,
                reached_stop_return: self.reached_stop_return,
                checksummed: true,
            },
            tensors,
            replay,
        })
    }

    fn read_metrics(&mut self, run: &str) -> Result<(), TrainError> {
        let record = self.agent.read_metrics(self.step)?;
        for (slot, (spec, v)) in self.metrics.iter_mut().zip(record.iter()) {
            if let Some(x) = v {
                *slot = Some(x);
                if spec.kind == MetricKind::Loss && !x.is_finite() {
                    let loss = spec.name.to_string();
                    return Err(TrainError::NonFinite { loss, value: x, step: self.step, run: run.to_string() });
                }
            }
        }
        Ok(())
    }

    /// The deterministic policy's action for `obs`, in the task's control range.
    pub fn deterministic_action(&mut self, obs: &[f32]) -> Result<Vec<f64>, TrainError> {
        let action: Vec<f64> = self.agent.policy(obs)?.iter().map(|&a| a as f64).collect();
        Ok(to_control(&action, &self.action_bounds))
    }

    /// Runs `episodes` deterministic-policy episodes; returns (mean, std) of
    /// their returns. The episodes step in lockstep: one batched policy
    /// forward for all of them per step (finished ones ride along, their
    /// actions unused), the same episodes, actions and returns as running
    /// them one after another.
    pub fn evaluate(&mut self, episodes: u32) -> Result<(f64, f64), TrainError> {
        if episodes > crate::config::MAX_EVAL_EPISODES {
            return Err(TrainError::Config(format!(
                "{episodes} evaluation episodes: at most {} (each evaluation has that many episode seeds)",
                crate::config::MAX_EVAL_EPISODES
            )));
        }
        // At most EVAL_AT_ONCE simulators run in lockstep; every episode keeps its own seed, so
        // the returns are the same whatever the chunking (a row's action does not depend on the batch).
        let mut returns = Vec::with_capacity(episodes as usize);
        for first in (0..episodes as usize).step_by(EVAL_AT_ONCE) {
            let k = (episodes as usize - first).min(EVAL_AT_ONCE);
            returns.extend(self.evaluate_chunk(first, k)?);
        }
        self.evaluations += 1;
        Ok(mean_and_std(&returns))
    }

    /// The returns of evaluation episodes `first..first + k`, run in lockstep.
    fn evaluate_chunk(&mut self, first: usize, k: usize) -> Result<Vec<f64>, TrainError> {
        while self.eval_tasks.len() < k {
            self.eval_tasks.push(Task::new(self.kind, self.params.clone(), 0)?);
        }
        let tasks = &mut self.eval_tasks[..k];
        let mut obs: Vec<Vec<f64>> = Vec::with_capacity(k);
        for (e, task) in tasks.iter_mut().enumerate() {
            task.seed(stream_seed(self.config.seed, PURPOSE_EVAL, self.evaluations * 1000 + (first + e) as u64));
            obs.push(task.reset());
        }
        let (obs_dim, act_dim) = (obs.first().map_or(0, Vec::len), self.action_bounds.len());
        let mut states = vec![0.0f32; k * obs_dim];
        let mut returns = vec![0.0; k];
        let mut running = vec![true; k];
        while running.iter().any(|&r| r) {
            if self.deadline.is_some_and(|at| Instant::now() >= at) {
                return Err(TrainError::Deadline);
            }
            for (e, o) in obs.iter().enumerate().filter(|&(e, _)| running[e]) {
                for (dst, &x) in states[e * obs_dim..(e + 1) * obs_dim].iter_mut().zip(o) {
                    *dst = x as f32;
                }
            }
            let actions = self.agent.policy_rows(&states, k)?;
            for (e, task) in tasks.iter_mut().enumerate() {
                if !running[e] {
                    continue;
                }
                let action: Vec<f64> = actions[e * act_dim..(e + 1) * act_dim].iter().map(|&a| a as f64).collect();
                let step = task.step(&to_control(&action, task.action_bounds()))?;
                returns[e] += step.reward;
                running[e] = !step.done();
                obs[e] = step.obs;
            }
        }
        Ok(returns)
    }

    /// Runs `episodes` deterministic-policy episodes one after another,
    /// calling `watch` with the task after each reset and each step (to
    /// render it); the same episodes and returns as [`evaluate`](Self::evaluate).
    pub fn evaluate_watched(
        &mut self,
        episodes: u32,
        watch: &mut dyn FnMut(&mut Task) -> Result<(), TrainError>,
    ) -> Result<(f64, f64), TrainError> {
        if episodes > crate::config::MAX_EVAL_EPISODES {
            let most = crate::config::MAX_EVAL_EPISODES;
            return Err(TrainError::Config(format!("{episodes} evaluation episodes: at most {most}")));
        }
        let mut task = Task::new(self.kind, self.params.clone(), 0)?;
        let mut returns = Vec::new();
        for e in 0..episodes {
            task.seed(stream_seed(self.config.seed, PURPOSE_EVAL, self.evaluations * 1000 + e as u64));
            let mut obs = task.reset();
            watch(&mut task)?;
            let mut total = 0.0;
            loop {
                let obs32: Vec<f32> = obs.iter().map(|&x| x as f32).collect();
                let action: Vec<f64> = self.agent.policy(&obs32)?.iter().map(|&a| a as f64).collect();
                let step = task.step(&to_control(&action, task.action_bounds()))?;
                watch(&mut task)?;
                total += step.reward;
                if step.done() {
                    break;
                }
                obs = step.obs;
            }
            returns.push(total);
        }
        self.evaluations += 1;
        Ok(mean_and_std(&returns))
    }

    /// Trains until `total_steps`, or until an evaluation reaches
    /// `run.stop_at_return` (or until `stop` is raised, then up to the end
    /// of the current episode, checkpointing there).
    pub fn train(
        &mut self,
        run: &RunDir,
        stop: &AtomicBool,
        mut on_progress: impl FnMut(&Progress),
    ) -> Result<TrainSummary, TrainError> {
        let run_name = run.path.display().to_string();
        let resumed_at = (self.step > 0).then_some(self.step);
        if resumed_at.is_some() {
            check_logs_are_files(&[run.metrics_path(), run.eval_path()])
                .and_then(|()| check_metrics_reach_checkpoint(&run.metrics_path(), self.step, self.episode))
                .and_then(|()| check_evaluations_reach_checkpoint(&run.eval_path(), self.step, self.evaluations))
                .map_err(|message| TrainError::Resume { run: run_name.clone(), message })?;
        }
        let mut columns = vec!["step", "episode", "charts/episodic_return", "charts/episodic_length"];
        columns.extend(self.agent.metrics().iter().map(|m| m.name));
        columns.extend_from_slice(&["charts/SPS", "wall_time"]);
        let mut metrics = CsvLog::open(&run.metrics_path(), &columns, resumed_at)?;
        let mut evals = CsvLog::open(&run.eval_path(), &EVAL_COLUMNS, resumed_at)?;
        let mut events = EventWriter::create(&run.path, resumed_at)?;
        if resumed_at.is_none() {
            // Seeds of one config form one group in the HParams table.
            let group = crate::run::checkpoint::sha256_hex(self.config.without_seed().as_bytes());
            events.config(&self.config.hyperparameters(), &self.config.to_toml(), &group[..16])?;
        }
        // TensorBoard's scalars: the CSV columns but the step (the event's own) and wall_time.
        let metric_tags: Vec<&str> = columns[1..columns.len() - 1].to_vec();
        let total = self.config.total_steps;
        let spec = EnvSpec { kind: self.kind, params: self.params.clone(), delay: self.config.env.delay };
        let mut runner =
            EnvRunner::spawn_from(spec, 1, stream_seed(self.config.seed, PURPOSE_EPISODE, 0), self.episode)?;
        let bounds = self.action_bounds.clone();
        let mut obs: Vec<f32> = runner.initial_observations()[0].iter().map(|&x| x as f32).collect();
        let mut ep_states: Vec<f32> = Vec::new();
        let mut ep_actions: Vec<f32> = Vec::new();
        let mut ep_rewards: Vec<f64> = Vec::new();
        let start = Instant::now();
        let start_step = self.step;
        let mut last_checkpoint = self.step;
        let mut interrupted = false;
        let sps = |s: &Instant, steps: u64| steps as f64 / s.elapsed().as_secs_f64().max(1e-9);
        // Training seconds so far, across resumes.
        let wall_before = self.wall_time_before;
        let wall_time = || wall_before + start.elapsed().as_secs_f64();

        while self.step < total && !self.reached_stop_return {
            if self.past_deadline() {
                interrupted = true;
                break;
            }
            // An observation beyond f32 comes from the simulation, not from training: say so, naming the task's settings.
            if let Some(&value) = obs.iter().find(|x| !x.is_finite()) {
                return Err(TrainError::Env(crate::env::EnvError::Unstable(format!(
                    "the observation became {value} at step {} (episode {}): the simulation is unstable, not the training; check env.params (reset_noise_scale = {:e})",
                    self.step,
                    self.episode + 1,
                    self.params.reset_noise_scale
                ))));
            }
            let mut noise = StdRng::seed_from_u64(stream_seed(self.config.seed, PURPOSE_EXPLORE, self.step));
            let action: Vec<f64> = match self.agent.exploration(self.step) {
                Exploration::Gaussian(std) => {
                    let mean = self.agent.policy(&obs)?;
                    mean.iter()
                        .map(|&a| (a as f64 + std * crate::kernels::rng::host_normal(&mut noise)).clamp(-1.0, 1.0))
                        .collect()
                }
                Exploration::Uniform => bounds.iter().map(|_| noise.random_range(-1.0..1.0)).collect(),
                Exploration::Sampled => self.agent.sample_action(&obs, self.step)?.iter().map(|&a| a as f64).collect(),
            };
            if let Some(&value) = action.iter().find(|a| !a.is_finite()) {
                return Err(TrainError::NonFiniteAction { value, step: self.step, run: run_name });
            }
            runner.send(vec![to_control(&action, &bounds)])?;
            let logs = (self.step + 1).is_multiple_of(self.config.run.log_every) || self.step + 1 == total;
            if logs {
                // The metrics' readback at the step's end takes the step's training along: one submit.
                self.agent.executor().defer_until_readback();
            }
            self.agent.updates(self.step)?;
            let outcome = runner.receive()?.remove(0);
            let action32: Vec<f32> = action.iter().map(|&a| a as f32).collect();
            let next_obs: Vec<f32> = outcome.obs.iter().map(|&x| x as f32).collect();
            self.agent.observe(&obs, &action32, outcome.reward, &next_obs, outcome.terminated)?;
            ep_states.extend_from_slice(&obs);
            ep_actions.extend_from_slice(&action32);
            ep_rewards.push(outcome.reward);
            self.step += 1;

            if logs {
                self.read_metrics(&run_name)?;
            }
            if self.config.run.eval_every > 0 && self.step.is_multiple_of(self.config.run.eval_every) {
                let (mean, std) = match self.evaluate(self.config.run.eval_episodes) {
                    Err(TrainError::Deadline) => {
                        interrupted = true;
                        break;
                    }
                    result => result?,
                };
                self.last_eval = Some((mean, std));
                self.last_eval_step = Some(self.step);
                // Stops after this step's episode-end work, as the last step of a run would.
                self.reached_stop_return = self.config.run.stops_at(mean);
                evals.row(&[
                    self.step.to_string(),
                    cell(Some(mean)),
                    cell(Some(std)),
                    self.config.run.eval_episodes.to_string(),
                ])?;
                let episodes = Some(self.config.run.eval_episodes as f64);
                events.scalars(self.step, EVAL_COLUMNS[1..].iter().copied().zip([Some(mean), Some(std), episodes]))?;
                events.flush()?;
            }

            match outcome.finished {
                None => obs = next_obs,
                Some(done) => {
                    self.agent.episode_end(
                        self.step,
                        EpisodeData { states: &ep_states, actions: &ep_actions, rewards: &ep_rewards },
                    )?;
                    ep_states.clear();
                    ep_actions.clear();
                    ep_rewards.clear();
                    self.episode += 1;
                    self.recent_returns.push_back(done.episodic_return);
                    if self.recent_returns.len() > 100 {
                        self.recent_returns.pop_front();
                    }
                    let mut row = vec![
                        self.step.to_string(),
                        self.episode.to_string(),
                        cell(Some(done.episodic_return)),
                        done.length.to_string(),
                    ];
                    row.extend(self.metrics.iter().map(|&m| cell(m)));
                    let steps_per_second = format!("{:.1}", sps(&start, self.step - start_step));
                    let logged_sps = steps_per_second.parse::<f64>().ok();
                    row.push(steps_per_second);
                    row.push(format!("{:.3}", wall_time()));
                    metrics.row(&row)?;
                    let values = [Some(self.episode as f64), Some(done.episodic_return), Some(done.length as f64)]
                        .into_iter()
                        .chain(self.metrics.iter().copied())
                        .chain([logged_sps]);
                    events.scalars(self.step, metric_tags.iter().copied().zip(values))?;
                    events.flush()?;
                    obs = done.next_obs.iter().map(|&x| x as f32).collect();
                    let every = self.config.run.checkpoint_every;
                    let due = every > 0 && self.step - last_checkpoint >= every;
                    let stopping = stop.load(Ordering::Relaxed);
                    if due || stopping {
                        metrics.flush()?;
                        evals.flush()?;
                        let ckpt = self.checkpoint(wall_time())?;
                        checkpoint::save(&run.path, &ckpt)?;
                        last_checkpoint = self.step;
                    }
                    if stopping {
                        interrupted = true;
                        break;
                    }
                }
            }
            if self.step.is_multiple_of(self.progress_every) || self.step == total || self.reached_stop_return {
                let mean = (!self.recent_returns.is_empty())
                    .then(|| self.recent_returns.iter().sum::<f64>() / self.recent_returns.len() as f64);
                on_progress(&Progress {
                    step: self.step,
                    total,
                    phase: self.agent.phase(self.step),
                    latest_return: self.recent_returns.back().copied(),
                    mean_return: mean,
                    steps_per_second: sps(&start, self.step - start_step),
                    last_eval: self.last_eval_step.zip(self.last_eval).map(|(at, (m, sd))| (at, m, sd)),
                    counts: self.agent.executor().counts(),
                    host_recording_ns: self.agent.executor().host_recording_ns(),
                });
            }
        }
        metrics.flush()?;
        evals.flush()?;
        if !interrupted && last_checkpoint != self.step {
            // The end of the run: checkpoint the final state (a partial episode is dropped).
            let ckpt = self.checkpoint(wall_time())?;
            checkpoint::save(&run.path, &ckpt)?;
        }
        runner.stop()?;
        Ok(TrainSummary {
            steps: self.step,
            episodes: self.episode,
            interrupted,
            reached_stop_return: self.reached_stop_return,
            last_eval: self.last_eval,
            steps_per_second: sps(&start, self.step - start_step),
        })
    }
}

/// Refuses logs that are symbolic links: a resume rewrites them in place
/// (dropping rows after the checkpoint), which would replace the link.
fn check_logs_are_files(paths: &[std::path::PathBuf]) -> Result<(), String> {
    for path in paths {
        if std::fs::symlink_metadata(path).is_ok_and(|m| m.file_type().is_symlink()) {
            return Err(format!(
                "{} is a symbolic link; a resume rewrites it in place, so put the file itself there",
                path.display()
            ));
        }
    }
    Ok(())
}

/// The complete rows of a run's CSV log as (first, second) columns, parsed
/// (rows that do not parse, such as one torn by a crash, are skipped).
fn leading_columns(text: &str) -> Vec<(u64, String)> {
    text.lines()
        .skip(1)
        .filter_map(|line| {
            let mut cells = line.split(',');
            Some((cells.next()?.parse().ok()?, cells.next()?.to_string()))
        })
        .collect()
}

/// Checks that `metrics.csv` agrees with the checkpoint: the rows up to the
/// checkpoint's step are episodes 1, 2, ... in order and end with the
/// checkpoint's last episode, and every row after its step belongs to a
/// later episode. A resume then drops only rows written after the
/// checkpoint; a state edited or damaged to another step or episode, or a
/// log edited or cut short, is refused.
fn check_metrics_reach_checkpoint(path: &std::path::Path, step: u64, episode: u64) -> Result<(), String> {
    if episode == 0 {
        return Ok(());
    }
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("its checkpoint is at episode {episode}, but {} cannot be read: {e}", path.display()))?;
    let shown = path.display();
    let mut last_kept: Option<(u64, u64)> = None;
    for (row_step, cell) in leading_columns(&text) {
        let Ok(row_episode) = cell.parse::<u64>() else { continue };
        if row_step > step {
            if row_episode <= episode {
                return Err(format!(
                    "its state.json says episode {episode} at step {step}, but {shown} has episode {row_episode} ending at step {row_step}"
                ));
            }
            continue;
        }
        let expected = last_kept.map_or(1, |(_, e)| e + 1);
        if row_episode > episode || row_episode < expected {
            return Err(format!(
                "its state.json says episode {episode} at step {step}, but {shown} has episode {row_episode} at step {row_step}{}",
                last_kept.map(|(s, e)| format!(" after episode {e} at step {s}")).unwrap_or_default()
            ));
        }
        last_kept = Some((row_step, row_episode));
    }
    match last_kept {
        Some((_, e)) if e == episode => Ok(()),
        _ => {
            let ends =
                last_kept.map_or("has no episode rows".to_string(), |(s, e)| format!("ends at episode {e} (step {s})"));
            Err(format!("its state.json says episode {episode} at step {step}, but {shown} {ends}"))
        }
    }
}

/// Checks that `eval.csv` holds the checkpoint's evaluations: one row for
/// each of them up to its step (an emptied or truncated log would otherwise
/// lose them silently).
fn check_evaluations_reach_checkpoint(path: &std::path::Path, step: u64, evaluations: u64) -> Result<(), String> {
    if evaluations == 0 {
        return Ok(());
    }
    let text = std::fs::read_to_string(path).map_err(|e| {
        format!("its checkpoint has {evaluations} evaluations, but {} cannot be read: {e}", path.display())
    })?;
    let found = leading_columns(&text).iter().filter(|(row_step, _)| *row_step <= step).count() as u64;
    if found != evaluations {
        return Err(format!(
            "its checkpoint has {evaluations} evaluations up to step {step}, but {} holds {found}: restore the file (it was emptied, cut short or edited)",
            path.display()
        ));
    }
    Ok(())
}

/// Maps an action in `[-1, 1]` per dimension onto the control range.
pub fn to_control(action: &[f64], bounds: &[[f64; 2]]) -> Vec<f64> {
    action.iter().zip(bounds).map(|(&a, [lo, hi])| lo + (a.clamp(-1.0, 1.0) + 1.0) * 0.5 * (hi - lo)).collect()
}

/// The Adam moments of a parameter set's tensor: the parameter `t` (which = 0),
/// its first (1) or second (2) moment.
pub fn moment_view(set: &crate::nn::layers::ParamSet, t: crate::nn::graph::T, which: usize) -> crate::nn::graph::T {
    let base = [set.span_param, set.span_m, set.span_v][which];
    crate::nn::graph::T { offset: base.offset + (t.offset - set.span_param.offset), len: t.len }
}

/// The mean of a tensor read back from the executor.
pub fn mean_of(exec: &mut dyn Executor, t: crate::nn::graph::T) -> Result<f64, TrainError> {
    let [mean] = means_of(exec, [t])?;
    Ok(mean)
}

/// The means of several tensors, read back in one submit (a log row's metrics).
pub fn means_of<const N: usize>(exec: &mut dyn Executor, ts: [crate::nn::graph::T; N]) -> Result<[f64; N], TrainError> {
    let values = exec.download_many(&ts)?;
    Ok(std::array::from_fn(|i| values[i].iter().map(|&x| x as f64).sum::<f64>() / values[i].len().max(1) as f64))
}

/// The tensors a checkpoint keeps of each parameter: suffix of its name and
/// [`moment_view`]'s index.
const SAVED_VIEWS: [(&str, usize); 3] = [("", 0), (".adam_m", 1), (".adam_v", 2)];

/// Every parameter of `sets` with its Adam moments, by name (for checkpoints).
pub fn save_param_sets(
    exec: &mut dyn Executor,
    sets: &[&crate::nn::layers::ParamSet],
) -> Result<Vec<NamedTensor>, TrainError> {
    let mut tensors = Vec::new();
    for set in sets {
        for (name, shape, t) in set.named_params() {
            for (suffix, which) in SAVED_VIEWS {
                tensors.push(NamedTensor {
                    name: format!("{name}{suffix}"),
                    shape: shape.to_vec(),
                    data: exec.download(moment_view(set, t, which))?,
                });
            }
        }
    }
    Ok(tensors)
}

/// Loads what [`save_param_sets`] saved.
pub fn load_param_sets(
    exec: &mut dyn Executor,
    sets: &[&crate::nn::layers::ParamSet],
    tensors: &[NamedTensor],
) -> Result<(), LoadError> {
    let by_name: std::collections::HashMap<&str, &[f32]> =
        tensors.iter().map(|t| (t.name.as_str(), t.data.as_slice())).collect();
    for set in sets {
        for (name, _, t) in set.named_params() {
            for (suffix, which) in SAVED_VIEWS {
                let key = format!("{name}{suffix}");
                let values = by_name.get(key.as_str()).ok_or_else(|| LoadError::MissingTensor(key.clone()))?;
                let target = moment_view(set, t, which);
                if values.len() != target.len {
                    return Err(LoadError::WrongSize { name: key, found: values.len(), needed: target.len });
                }
                exec.upload(target, values)?;
            }
        }
    }
    Ok(())
}

/// Uploads each set's initial parameters, drawn from the run's seed.
pub fn init_param_sets(
    exec: &mut dyn Executor,
    sets: &[&crate::nn::layers::ParamSet],
    seed: u64,
) -> Result<(), TrainError> {
    for (i, set) in sets.iter().enumerate() {
        for (t, values) in set.initial_values(stream_seed(seed, PURPOSE_INIT + i as u64, 0)) {
            exec.upload(t, &values)?;
        }
    }
    Ok(())
}
