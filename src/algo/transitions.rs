//! What the transition-replay agents (DDPG, DDSR, TD3, SAC) share: the
//! replay ring buffer; [`OffPolicyCore`], which owns the executor and the
//! replay and does the jobs every such agent does the same way (random
//! phase, policy call, batch upload, target initialisation, checkpoint
//! layout); and [`OffPolicyAgent`], the one [`Agent`] over them, for which
//! an algorithm only describes its networks and programs ([`OffPolicyModel`]).

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::batched_policy::BatchedPolicy;
use super::config::Warmup;
use super::trainer::{
    Agent, AgentState, Exploration, LoadError, MetricSpec, MetricsRecord, PURPOSE_BATCH, PURPOSE_INIT, TrainError,
    init_param_sets, load_param_sets, policy_row_by_row, save_param_sets, saved_counter, stream_seed,
};
use crate::config::RunConfig;
use crate::env::Task;
use crate::nn::executor::Executor;
use crate::nn::graph::{Graph, Program, T};
use crate::nn::layers::ParamSet;
use crate::run::checkpoint::NamedTensor;

/// A ring buffer of transitions.
pub struct TransitionReplay {
    obs: usize,
    act: usize,
    capacity: usize,
    len: usize,
    next: usize,
    states: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    next_states: Vec<f32>,
    dones: Vec<f32>,
}

impl TransitionReplay {
    pub fn new(obs: usize, act: usize, capacity: usize) -> Self {
        TransitionReplay {
            obs,
            act,
            capacity,
            len: 0,
            next: 0,
            states: vec![0.0; capacity * obs],
            actions: vec![0.0; capacity * act],
            rewards: vec![0.0; capacity],
            next_states: vec![0.0; capacity * obs],
            dones: vec![0.0; capacity],
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn push(&mut self, s: &[f32], a: &[f32], r: f64, s2: &[f32], done: bool) {
        let i = self.next;
        self.states[i * self.obs..(i + 1) * self.obs].copy_from_slice(s);
        self.actions[i * self.act..(i + 1) * self.act].copy_from_slice(a);
        self.rewards[i] = r as f32;
        self.next_states[i * self.obs..(i + 1) * self.obs].copy_from_slice(s2);
        self.dones[i] = done as u32 as f32;
        self.next = (i + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    /// The stored transitions as named tensors, with the fill level and write position (for checkpoints).
    pub fn export(&self) -> (Vec<(String, Vec<f32>)>, usize, usize) {
        let n = self.len;
        let tensors = vec![
            ("states".into(), self.states[..n * self.obs].to_vec()),
            ("actions".into(), self.actions[..n * self.act].to_vec()),
            ("rewards".into(), self.rewards[..n].to_vec()),
            ("next_states".into(), self.next_states[..n * self.obs].to_vec()),
            ("dones".into(), self.dones[..n].to_vec()),
        ];
        (tensors, self.len, self.next)
    }

    /// Restores what [`export`](Self::export) wrote.
    pub fn import(
        &mut self,
        tensors: Vec<(String, Vec<f32>)>,
        len: usize,
        next: usize,
    ) -> std::result::Result<(), String> {
        if len > self.capacity || next >= self.capacity.max(1) {
            return Err(format!(
                "the replay checkpoint holds {len} transitions, more than the replay size {}",
                self.capacity
            ));
        }
        let map: std::collections::HashMap<String, Vec<f32>> = tensors.into_iter().collect();
        for (name, dst, width) in [
            ("states", &mut self.states, self.obs),
            ("actions", &mut self.actions, self.act),
            ("rewards", &mut self.rewards, 1),
            ("next_states", &mut self.next_states, self.obs),
            ("dones", &mut self.dones, 1),
        ] {
            let v = map.get(name).ok_or_else(|| format!("the replay checkpoint lacks {name}"))?;
            if v.len() != len * width {
                return Err(format!("replay tensor {name} has {} values, expected {}", v.len(), len * width));
            }
            dst[..v.len()].copy_from_slice(v);
        }
        self.len = len;
        self.next = next;
        Ok(())
    }

    /// Gathers `batch` uniformly sampled transitions into `out` (s, a, r, s', done).
    pub fn sample(&self, rng: &mut impl Rng, batch: usize, out: &mut [Vec<f32>; 5]) {
        let (o, a) = (self.obs, self.act);
        out[0].resize(batch * o, 0.0);
        out[1].resize(batch * a, 0.0);
        out[2].resize(batch, 0.0);
        out[3].resize(batch * o, 0.0);
        out[4].resize(batch, 0.0);
        for b in 0..batch {
            let i = rng.random_range(0..self.len);
            out[0][b * o..(b + 1) * o].copy_from_slice(&self.states[i * o..(i + 1) * o]);
            out[1][b * a..(b + 1) * a].copy_from_slice(&self.actions[i * a..(i + 1) * a]);
            out[2][b] = self.rewards[i];
            out[3][b * o..(b + 1) * o].copy_from_slice(&self.next_states[i * o..(i + 1) * o]);
            out[4][b] = self.dones[i];
        }
    }
}

/// The batch tensors of a transition-replay model.
#[derive(Clone, Copy, Debug)]
pub struct TransitionInputs {
    pub states: T,
    pub actions: T,
    pub rewards: T,
    pub next_states: T,
    pub dones: T,
}

impl TransitionInputs {
    /// A batch of `batch` transitions of a task with `obs` observations and `act` actions.
    pub fn allocate(g: &mut Graph, batch: usize, obs: usize, act: usize) -> Self {
        TransitionInputs {
            states: g.tensor("in.states", batch * obs),
            actions: g.tensor("in.actions", batch * act),
            rewards: g.tensor("in.rewards", batch),
            next_states: g.tensor("in.next_states", batch * obs),
            dones: g.tensor("in.dones", batch),
        }
    }
}

/// Executor, replay and the schedule knobs shared by DDPG and TD3.
pub struct OffPolicyCore {
    pub exec: Box<dyn Executor>,
    pub replay: TransitionReplay,
    batch: [Vec<f32>; 5],
    seed: u64,
    pub batch_size: usize,
    pub random_steps: u64,
    pub exploration_noise: f64,
    pub warmup: Warmup,
}

impl OffPolicyCore {
    pub fn new(exec: Box<dyn Executor>, replay: TransitionReplay, seed: u64, schedule: &OffPolicySchedule) -> Self {
        let s = schedule;
        OffPolicyCore {
            exec,
            replay,
            batch: Default::default(),
            seed,
            batch_size: s.batch_size,
            random_steps: s.random_steps,
            exploration_noise: s.exploration_noise,
            warmup: s.warmup,
        }
    }

    /// During the random phase, uniform actions or the policy plus noise
    /// (as `warmup` says); then the policy plus Gaussian noise.
    pub fn exploration(&self, step: u64) -> Exploration {
        if step < self.random_steps && self.warmup == Warmup::Uniform {
            Exploration::Uniform
        } else {
            Exploration::Gaussian(self.exploration_noise)
        }
    }

    pub fn phase(&self, step: u64) -> &'static str {
        if step < self.random_steps { "collect" } else { "train" }
    }

    /// Whether step `step` trains (past the random phase, with a batch's worth stored).
    pub fn trains_at(&self, step: u64) -> bool {
        step >= self.random_steps && self.replay.len() >= self.batch_size
    }

    /// Runs the `act` program on one observation.
    pub fn policy(&mut self, act: &Program, state: T, action: T, obs: &[f32]) -> Result<Vec<f32>, TrainError> {
        self.exec.upload(state, obs)?;
        Ok(self.exec.run_and_download(act, action)?)
    }

    /// Samples step `step`'s batch (the same on every executor for a seed) and uploads it.
    pub fn upload_batch(&mut self, inputs: &TransitionInputs, step: u64) -> Result<(), TrainError> {
        let mut rng = StdRng::seed_from_u64(stream_seed(self.seed, PURPOSE_BATCH, step));
        self.replay.sample(&mut rng, self.batch_size, &mut self.batch);
        for (t, v) in [inputs.states, inputs.actions, inputs.rewards, inputs.next_states, inputs.dones]
            .into_iter()
            .zip(&self.batch)
        {
            self.exec.upload(t, v)?;
        }
        Ok(())
    }

    /// Target sets from their own random initialisation: init streams
    /// `first_stream`, `first_stream + 1`, ... (after the online sets').
    pub fn init_independent_targets(
        &mut self,
        targets: &[&ParamSet],
        seed: u64,
        first_stream: u64,
    ) -> Result<(), TrainError> {
        for (i, set) in targets.iter().enumerate() {
            let stream = stream_seed(seed, PURPOSE_INIT + first_stream + i as u64, 0);
            for (t, values) in set.initial_values(stream) {
                self.exec.upload(t, &values)?;
            }
        }
        Ok(())
    }

    /// Copies each online set's parameters into its target set.
    pub fn init_targets(&mut self, pairs: &[(&ParamSet, &ParamSet)]) -> Result<(), TrainError> {
        for (src, dst) in pairs {
            let values = self.exec.download(src.span_param)?;
            self.exec.upload(dst.span_param, &values)?;
        }
        Ok(())
    }

    /// Online sets with their Adam moments, target sets' parameters, the replay, and `agent` plus the replay's position.
    pub fn save(
        &mut self,
        online: &[&ParamSet],
        targets: &[&ParamSet],
        mut agent: serde_json::Value,
    ) -> Result<AgentState, TrainError> {
        let mut tensors = save_param_sets(self.exec.as_mut(), online)?;
        for set in targets {
            for (name, shape, t) in set.named_params() {
                tensors.push(NamedTensor {
                    name: name.to_string(),
                    shape: shape.to_vec(),
                    data: self.exec.download(t)?,
                });
            }
        }
        let (replay, len, next) = self.replay.export();
        agent["replay_len"] = len.into();
        agent["replay_next"] = next.into();
        Ok(AgentState { tensors, replay, counters: agent })
    }

    /// Restores what [`save`](Self::save) wrote.
    pub fn load(&mut self, online: &[&ParamSet], targets: &[&ParamSet], state: AgentState) -> Result<(), LoadError> {
        let AgentState { tensors, replay, counters: agent } = state;
        load_param_sets(self.exec.as_mut(), online, &tensors)?;
        let by_name: std::collections::HashMap<&str, &[f32]> =
            tensors.iter().map(|t| (t.name.as_str(), t.data.as_slice())).collect();
        for set in targets {
            for (name, _, t) in set.named_params() {
                let v = by_name.get(name).ok_or_else(|| LoadError::MissingTensor(name.to_string()))?;
                self.exec.upload(t, v)?;
            }
        }
        let (len, next) = (saved_counter(&agent, "replay_len")?, saved_counter(&agent, "replay_next")?);
        self.replay.import(replay, len as usize, next as usize).map_err(LoadError::Replay)
    }
}

/// The schedule knobs every transition-replay algorithm's config has.
#[derive(Clone, Copy, Debug)]
pub struct OffPolicySchedule {
    pub batch_size: usize,
    pub replay_size: usize,
    /// Steps of collection before learning starts (counted in the total).
    pub random_steps: u64,
    /// Std of the Gaussian noise on a deterministic actor's action.
    pub exploration_noise: f64,
    /// How those first steps act.
    pub warmup: Warmup,
}

/// A transition-replay algorithm's networks and programs, as
/// [`OffPolicyAgent`] drives them.
pub trait OffPolicyModel: Sized {
    /// The config's `algo` name.
    const ALGO: &'static str;
    /// The losses and diagnostics it reports (`metrics.csv` columns).
    const METRICS: &'static [MetricSpec];

    /// Builds the networks for the run's task (`obs`, `act`) and config.
    fn build(obs: usize, act: usize, config: &RunConfig) -> crate::error::Result<Self>;
    fn schedule(config: &RunConfig) -> OffPolicySchedule;
    fn graph(&self) -> &Graph;
    fn inputs(&self) -> TransitionInputs;
    /// The deterministic policy: program, its state input, its action output.
    fn act(&self) -> (&Program, T, T);
    /// The deterministic policy over evaluation's lockstep episodes, if built.
    fn eval_act(&self) -> Option<&BatchedPolicy> {
        None
    }
    /// A stochastic policy's sampling program (state, action), if the
    /// algorithm explores with its own policy instead of Gaussian noise.
    fn sample(&self) -> Option<(&Program, T, T)> {
        None
    }
    /// Trained parameter sets (checkpointed with their Adam moments).
    fn online(&self) -> Vec<&ParamSet>;
    /// (online, target) pairs; targets are checkpointed.
    fn targets(&self) -> Vec<(&ParamSet, &ParamSet)>;
    /// Whether the targets start as copies of their online sets (else from
    /// their own random initialisation, as the VDFP authors' DDPG).
    fn targets_start_as_copies(&self) -> bool {
        true
    }
    /// Constant tensors to upload once after initialisation.
    fn constants(&self, _config: &RunConfig) -> Vec<(T, Vec<f32>)> {
        Vec::new()
    }
    /// The programs of update number `n` (0-based), in order.
    fn update_programs(&self, n: u64) -> Vec<&Program>;
    /// The metrics after `updates` updates.
    fn read_metrics(&self, exec: &mut dyn Executor, updates: u64) -> Result<MetricsRecord, TrainError>;
}

/// A transition-replay algorithm on an executor.
pub struct OffPolicyAgent<M: OffPolicyModel> {
    pub model: M,
    core: OffPolicyCore,
    updates: u64,
}

impl<M: OffPolicyModel> OffPolicyAgent<M> {
    pub fn new(
        config: &RunConfig,
        make_exec: &dyn Fn(&Graph) -> crate::error::Result<Box<dyn Executor>>,
    ) -> Result<Self, TrainError> {
        let (kind, params) = config.task()?;
        let probe = Task::new(kind, params, 0)?;
        let (obs, act) = (probe.obs_dim(), probe.action_dim());
        let model = M::build(obs, act, config)?;
        let mut exec = make_exec(model.graph())?;
        init_param_sets(exec.as_mut(), &model.online(), config.seed)?;
        for (t, values) in model.constants(config) {
            exec.upload(t, &values)?;
        }
        let s = M::schedule(config);
        let replay = TransitionReplay::new(obs, act, s.replay_size);
        let mut core = OffPolicyCore::new(exec, replay, config.seed, &s);
        if model.targets_start_as_copies() {
            core.init_targets(&model.targets())?;
        } else {
            // Streams after the online sets' own, so the online networks start as they do with copies.
            let targets = target_sets(&model);
            let online = model.online().len() as u64;
            core.init_independent_targets(&targets, config.seed, online)?;
        }
        Ok(OffPolicyAgent { model, core, updates: 0 })
    }
}

/// The target sets of `model`'s (online, target) pairs.
fn target_sets<M: OffPolicyModel>(model: &M) -> Vec<&ParamSet> {
    model.targets().into_iter().map(|(_, t)| t).collect()
}

impl<M: OffPolicyModel> Agent for OffPolicyAgent<M> {
    fn algo(&self) -> &'static str {
        M::ALGO
    }

    fn metrics(&self) -> &'static [MetricSpec] {
        M::METRICS
    }

    fn policy(&mut self, obs: &[f32]) -> Result<Vec<f32>, TrainError> {
        let (program, state, action) = self.model.act();
        self.core.policy(program, state, action, obs)
    }

    fn policy_rows(&mut self, obs: &[f32], rows: usize) -> Result<Vec<f32>, TrainError> {
        match self.model.eval_act().and_then(|b| b.run(self.core.exec.as_mut(), obs, rows)) {
            Some(actions) => Ok(actions?),
            None => policy_row_by_row(self, obs, rows),
        }
    }

    fn sample_action(&mut self, obs: &[f32], _step: u64) -> Result<Vec<f32>, TrainError> {
        match self.model.sample() {
            Some((program, state, action)) => self.core.policy(program, state, action, obs),
            None => self.policy(obs),
        }
    }

    fn exploration(&self, step: u64) -> Exploration {
        match (self.core.exploration(step), self.model.sample()) {
            (Exploration::Gaussian(_), Some(_)) => Exploration::Sampled,
            (e, _) => e,
        }
    }

    fn phase(&self, step: u64) -> &'static str {
        self.core.phase(step)
    }

    fn updates(&mut self, step: u64) -> Result<(), TrainError> {
        if !self.core.trains_at(step) {
            return Ok(());
        }
        self.core.upload_batch(&self.model.inputs(), step)?;
        for program in self.model.update_programs(self.updates) {
            self.core.exec.run(program)?;
        }
        self.updates += 1;
        Ok(())
    }

    fn observe(
        &mut self,
        obs: &[f32],
        action: &[f32],
        reward: f64,
        next_obs: &[f32],
        terminated: bool,
    ) -> Result<(), TrainError> {
        self.core.replay.push(obs, action, reward, next_obs, terminated);
        Ok(())
    }

    fn read_metrics(&mut self, _step: u64) -> Result<MetricsRecord, TrainError> {
        self.model.read_metrics(self.core.exec.as_mut(), self.updates)
    }

    /// Random transitions, as many as the random phase would have stored.
    fn prefill_for_benchmark(&mut self) -> Result<u64, TrainError> {
        use rand::{Rng, SeedableRng};
        let (obs, act) = (self.model.inputs().states.len, self.model.inputs().actions.len);
        let (obs, act) = (obs / self.core.batch_size, act / self.core.batch_size);
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let n = self.core.random_steps.max(self.core.batch_size as u64);
        let mut random = |len: usize| -> Vec<f32> { (0..len).map(|_| rng.random_range(-1.0..1.0)).collect() };
        for i in 0..n {
            let (s, a, next) = (random(obs), random(act), random(obs));
            self.core.replay.push(&s, &a, 0.1, &next, i % 1000 == 999);
        }
        Ok(self.core.random_steps)
    }

    fn executor(&mut self) -> &mut dyn Executor {
        self.core.exec.as_mut()
    }

    fn graph(&self) -> &Graph {
        self.model.graph()
    }

    fn save(&mut self) -> Result<AgentState, TrainError> {
        let (online, targets) = (self.model.online(), target_sets(&self.model));
        self.core.save(&online, &targets, serde_json::json!({ "updates": self.updates }))
    }

    fn load(&mut self, state: AgentState) -> Result<(), LoadError> {
        let (online, targets) = (self.model.online(), target_sets(&self.model));
        let updates = saved_counter(&state.counters, "updates")?;
        self.core.load(&online, &targets, state)?;
        self.updates = updates;
        Ok(())
    }
}
