//! PPO (Schulman et al. 2017) and A2C (Mnih et al. 2016, non-parallel) as
//! the paper ran them, as one on-policy [`Agent`]: a Gaussian policy whose
//! mean is the paper's actor `s -> 200 -> 100 -> a` (ReLU, tanh out) with a
//! state-independent log-std (starting at 0), a value network `s -> 200 ->
//! 100 -> 1`, GAE (lambda 0.95, gamma 0.99) on the rollout, advantages
//! normalised over the rollout, and an update after every 2 episodes
//! (`episodes_per_update`; the paper used 5 on Walker2d) once at least a
//! batch of steps is stored: 10 actor epochs then 10 critic epochs of
//! shuffled minibatches of 256 (a final partial minibatch is left out of
//! that epoch), lr 1e-4 (actor) and 1e-3 (critic).
//!
//! The actor's objective is `policy/clipped_surrogate`: PPO clips the ratio
//! to 1 +- 0.2 against the rollout's log-probs. A2C takes each minibatch's
//! own log-probs as the old ones, so the ratio is 1 and the gradient is
//! A2C's `-mean(A grad log pi)`; `ppo.clip = inf` gives PPO's unclipped
//! importance-weighted surrogate.
//!
//! Programs: `act` (the mean, for evaluation), `sample` (mean plus sigma
//! times N(0, 1) from the counter RNG), `evaluate` (log-probs of stored
//! actions and V of states and next states, a batch at a time, before an
//! update), `train_actor`, `train_critic`.

use rand::SeedableRng;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;

use super::batched_policy::BatchedPolicy;
use super::config::PolicyGradientConfig;
use super::config::policy_gradient::{ActorUpdate, ValueTarget};
use super::trainer::{
    Agent, AgentState, EpisodeData, Exploration, LoadError, MetricSpec, MetricsRecord, PURPOSE_BATCH, TrainError,
    init_param_sets, load_param_sets, means_of, policy_row_by_row, save_param_sets, saved_counter, stream_seed,
};
use crate::config::RunConfig;
use crate::env::Task;
use crate::error::Result;
use crate::kernels::dense::Activation;
use crate::kernels::elementwise::CopyCols;
use crate::kernels::loss::LogSigmaClip;
use crate::kernels::optim::AdamConfig;
use crate::kernels::rng::RngKey;
use crate::nn::autodiff::Tape;
use crate::nn::executor::Executor;
use crate::nn::graph::{Graph, Op, Program, T};
use crate::nn::layers::{Dense, Init, InitScheme, ParamSet, mlp_builder, mlp_forward};

/// Host-facing tensors (all batch tensors are `[B, ...]`).
#[derive(Clone, Copy, Debug)]
pub struct PgIo {
    pub states: T,
    pub actions: T,
    pub next_states: T,
    pub logp_old: T,
    pub advantages: T,
    pub returns: T,
    pub logp: T,
    pub values: T,
    pub next_values: T,
    pub act_state: T,
    pub act_action: T,
    pub sample_action: T,
    pub loss_actor: T,
    pub loss_critic: T,
    pub clip_fraction: T,
    pub log_std: T,
}

pub struct PgModel {
    pub graph: Graph,
    pub io: PgIo,
    /// The mean network and the log-std, one Adam op.
    pub actor: ParamSet,
    pub critic: ParamSet,
    pub act: Program,
    /// The mean action over evaluation's lockstep episodes.
    pub eval_act: Option<BatchedPolicy>,
    pub sample: Program,
    pub evaluate: Program,
    /// The policy's step on one minibatch; with `actor_update = "full_batch"`
    /// its gradient only, which the agent sums over the rollout before
    /// `actor_adam` steps.
    pub train_actor: Program,
    /// Adam on the policy's gradient as it stands (full-batch updates only).
    pub actor_adam: Option<Program>,
    pub train_critic: Program,
}

fn layer_tensors(g: &mut Graph, prefix: &str, layers: &[Dense], rows: usize) -> Vec<T> {
    layers.iter().enumerate().map(|(i, l)| g.tensor(format!("{prefix}{i}"), rows * l.outputs)).collect()
}

impl PgModel {
    /// `refresh_old_logp`: A2C (the minibatch's own log-probs are the old ones).
    pub fn build(
        obs: usize,
        act: usize,
        cfg: &PolicyGradientConfig,
        refresh_old_logp: bool,
        seed: u32,
        eval_rows: usize,
    ) -> Result<Self> {
        let b = cfg.batch_size;
        let mut g = Graph::new();
        let (mut ab, a_idx) = mlp_builder("actor", obs, act, &cfg.actor_hidden, InitScheme::Authors);
        let ls_idx = ab.param("log_std", act, Init::Zeros);
        let actor = ab.allocate(&mut g, AdamConfig::with_lr(cfg.lr_actor as f32));
        let (cb, c_idx) = mlp_builder("critic", obs, 1, &cfg.critic_hidden, InitScheme::Authors);
        let critic = cb.allocate(&mut g, AdamConfig::with_lr(cfg.lr_critic as f32));
        let actor_l: Vec<Dense> = actor.dense_layers(&a_idx);
        let critic_l: Vec<Dense> = critic.dense_layers(&c_idx);
        let (log_std, dlog_std) = actor.param(ls_idx);
        let io = PgIo {
            states: g.tensor("in.states", b * obs),
            actions: g.tensor("in.actions", b * act),
            next_states: g.tensor("in.next_states", b * obs),
            logp_old: g.tensor("in.logp_old", b),
            advantages: g.tensor("in.advantages", b),
            returns: g.tensor("in.returns", b),
            logp: g.tensor("out.logp", b),
            values: g.tensor("out.values", b),
            next_values: g.tensor("out.next_values", b),
            act_state: g.tensor("in.act_state", obs),
            act_action: g.tensor("out.act_action", act),
            sample_action: g.tensor("out.sample_action", act),
            loss_actor: g.tensor("out.loss_actor", 1),
            loss_critic: g.tensor("out.loss_critic", 1),
            clip_fraction: g.tensor("out.clip_fraction", 1),
            log_std,
        };
        let whole = |rows: usize, cols: usize| CopyCols::block(rows, cols, (cols, 0), (cols, 0));
        let mean = |p: &mut Program, x: T, h: &[T], rows: usize| mlp_forward(p, &actor_l, x, h, rows, Activation::Tanh);
        let value =
            |p: &mut Program, x: T, h: &[T], rows: usize| mlp_forward(p, &critic_l, x, h, rows, Activation::Identity);

        let one = layer_tensors(&mut g, "act.h", &actor_l, 1);
        let mut act_p = Program::new("act");
        mean(&mut act_p, io.act_state, &one, 1);
        act_p.push(Op::CopyCols { src: *one.last().unwrap(), dst: io.act_action, shape: whole(1, act) });

        let sample_slot = g.counter();
        let drawn = layer_tensors(&mut g, "sample.h", &actor_l, 1);
        let eps = g.tensor("sample.eps", act);
        let mut sample_p = Program::new("sample");
        sample_p.push(Op::CounterIncrement { slot: sample_slot });
        mean(&mut sample_p, io.act_state, &drawn, 1);
        let unclipped = LogSigmaClip { lo: -20.0, hi: 20.0 };
        let key = RngKey { seed, stream: 31, counter_slot: sample_slot };
        sample_p.push(Op::ReparamForward {
            mu: *drawn.last().unwrap(),
            log_sigma: log_std,
            z: io.sample_action,
            eps,
            noise_clip: f32::MAX,
            clip: unclipped,
            key,
        });

        let (eh, ev, en) = (
            layer_tensors(&mut g, "evaluate.pi", &actor_l, b),
            layer_tensors(&mut g, "evaluate.v", &critic_l, b),
            layer_tensors(&mut g, "evaluate.next_v", &critic_l, b),
        );
        let mut evaluate = Program::new("evaluate");
        mean(&mut evaluate, io.states, &eh, b);
        evaluate.push(Op::GaussianLogProb {
            mu: *eh.last().unwrap(),
            log_std,
            action: io.actions,
            logp: io.logp,
            rows: b,
        });
        value(&mut evaluate, io.states, &ev, b);
        evaluate.push(Op::CopyCols { src: *ev.last().unwrap(), dst: io.values, shape: whole(b, 1) });
        value(&mut evaluate, io.next_states, &en, b);
        evaluate.push(Op::CopyCols { src: *en.last().unwrap(), dst: io.next_values, shape: whole(b, 1) });

        // train_actor: the clipped surrogate (PPO) or the plain policy gradient (A2C: clip = inf)
        // of the Gaussian policy's log-probabilities of the rollout's actions.
        let mut t = Tape::new(&mut g, "train_actor");
        let mu = t.mlp("mu", &actor_l, io.states, b, Activation::Tanh);
        t.gaussian_log_prob(mu, (log_std, dlog_std), io.actions, io.logp, b);
        if refresh_old_logp {
            t.constant(Op::CopyCols { src: io.logp, dst: io.logp_old, shape: whole(b, 1) });
        }
        t.clipped_surrogate(io.logp, io.logp_old, io.advantages, io.loss_actor, io.clip_fraction, cfg.clip as f32);
        t.backward(io.loss_actor, &[&actor]);
        // The log std (the set's last parameter) may step at its own multiple of the rate.
        let adam = |set: &ParamSet, program: &mut Program| {
            if cfg.log_std_lr_scale == 1.0 {
                set.adam_step(program);
            } else {
                set.adam_step_in_parts_at_rates(program, &[(set.params.len() - 1, cfg.log_std_lr_scale as f32)]);
            }
        };
        let full_batch = cfg.actor_update == ActorUpdate::FullBatch;
        if !full_batch {
            adam(&actor, t.program());
        }
        let train_actor = t.finish();
        let actor_adam = full_batch.then(|| {
            let mut program = Program::new("actor_adam");
            adam(&actor, &mut program);
            program
        });

        // train_critic: V on the MSE to the rollout's returns.
        let mut t = Tape::new(&mut g, "train_critic");
        let v = t.mlp("v", &critic_l, io.states, b, Activation::Identity);
        t.mse_loss(v, io.returns, io.loss_critic, 1.0);
        t.backward(io.loss_critic, &[&critic]);
        critic.adam_step(t.program());
        let train_critic = t.finish();
        let eval_act = (eval_rows > 1).then(|| {
            let states = g.tensor("in.eval_states", eval_rows * obs);
            let h = layer_tensors(&mut g, "eval_act.h", &actor_l, eval_rows);
            let mut program = Program::new("eval_act");
            mean(&mut program, states, &h, eval_rows);
            BatchedPolicy { program, states, actions: *h.last().expect("layers"), rows: eval_rows }
        });
        Ok(PgModel {
            graph: g,
            io,
            actor,
            critic,
            act: act_p,
            eval_act,
            sample: sample_p,
            evaluate,
            train_actor,
            actor_adam,
            train_critic,
        })
    }
}

/// The transitions since the last update.
#[derive(Default)]
struct Rollout {
    states: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    next_states: Vec<f32>,
    terminated: Vec<f32>,
    /// 1 where an episode ended (termination or time limit).
    episode_end: Vec<f32>,
    episodes: u32,
}

impl Rollout {
    fn len(&self) -> usize {
        self.rewards.len()
    }

    fn clear(&mut self) {
        *self = Rollout::default();
    }

    fn tensors(&self) -> Vec<(String, Vec<f32>)> {
        [
            ("states", &self.states),
            ("actions", &self.actions),
            ("rewards", &self.rewards),
            ("next_states", &self.next_states),
            ("terminated", &self.terminated),
            ("episode_end", &self.episode_end),
        ]
        .into_iter()
        .map(|(n, v)| (n.to_string(), v.clone()))
        .collect()
    }

    fn restore(
        &mut self,
        tensors: Vec<(String, Vec<f32>)>,
        episodes: u32,
        obs: usize,
        act: usize,
    ) -> std::result::Result<(), String> {
        let mut map: std::collections::HashMap<String, Vec<f32>> = tensors.into_iter().collect();
        let mut take = |name: &str| map.remove(name).ok_or_else(|| format!("the checkpoint's rollout lacks {name}"));
        let r = Rollout {
            states: take("states")?,
            actions: take("actions")?,
            rewards: take("rewards")?,
            next_states: take("next_states")?,
            terminated: take("terminated")?,
            episode_end: take("episode_end")?,
            episodes,
        };
        let n = r.len();
        if r.states.len() != n * obs
            || r.actions.len() != n * act
            || r.next_states.len() != n * obs
            || r.terminated.len() != n
            || r.episode_end.len() != n
        {
            return Err(format!(
                "the checkpoint's rollout tensors do not fit {n} transitions of {obs} observations and {act} actions"
            ));
        }
        *self = r;
        Ok(())
    }
}

/// Generalised advantage estimates and the value targets (advantage + V(s)).
/// `next_values` bootstraps time-limit ends; terminations get no bootstrap.
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    next_values: &[f32],
    terminated: &[f32],
    episode_end: &[f32],
    gamma: f64,
    lambda: f64,
) -> (Vec<f64>, Vec<f64>) {
    let n = rewards.len();
    let mut adv = vec![0.0f64; n];
    let mut running = 0.0f64;
    for t in (0..n).rev() {
        if episode_end[t] != 0.0 {
            running = 0.0;
        }
        let bootstrap = if terminated[t] != 0.0 { 0.0 } else { next_values[t] as f64 };
        let delta = rewards[t] as f64 + gamma * bootstrap - values[t] as f64;
        running = delta + gamma * lambda * running;
        adv[t] = running;
    }
    let returns = adv.iter().zip(values).map(|(a, &v)| a + v as f64).collect();
    (adv, returns)
}

/// Rows `start..start + rows` of `v` (rows of `width`), zero-padded to `batch` rows.
fn padded_rows(v: &[f32], start: usize, rows: usize, batch: usize, width: usize) -> Vec<f32> {
    let mut c = v[start * width..(start + rows) * width].to_vec();
    c.resize(batch * width, 0.0);
    c
}

/// Each step's discounted return to the end of its episode, without a
/// bootstrap at time limits: the VDFP authors' PPO value targets.
pub fn monte_carlo_returns(rewards: &[f32], episode_end: &[f32], gamma: f64) -> Vec<f64> {
    let mut returns = vec![0.0f64; rewards.len()];
    let mut running = 0.0f64;
    for t in (0..rewards.len()).rev() {
        if episode_end[t] != 0.0 {
            running = 0.0;
        }
        running = rewards[t] as f64 + gamma * running;
        returns[t] = running;
    }
    returns
}

const METRICS: [MetricSpec; 4] = [
    MetricSpec::loss("losses/actor"),
    MetricSpec::loss("losses/value"),
    MetricSpec::diagnostic("diagnostics/clip_fraction"),
    MetricSpec::diagnostic("diagnostics/action_std"),
];

/// Per rollout step: the log-prob of its action, V(s) and V(s').
type RolloutEvaluation = (Vec<f32>, Vec<f32>, Vec<f32>);

/// PPO or A2C on an executor.
pub struct PolicyGradientAgent {
    algo: &'static str,
    model: PgModel,
    exec: Box<dyn Executor>,
    cfg: PolicyGradientConfig,
    obs: usize,
    act: usize,
    seed: u64,
    rollout: Rollout,
    /// The previous rollout's states and value targets, which the value
    /// network fits again with `critic_previous_rollout` (else empty).
    previous: (Vec<f32>, Vec<f32>),
    updates: u64,
}

impl PolicyGradientAgent {
    pub fn new(
        config: &RunConfig,
        make_exec: &dyn Fn(&Graph) -> Result<Box<dyn Executor>>,
    ) -> std::result::Result<Self, TrainError> {
        let (kind, params) = config.task()?;
        let probe = Task::new(kind, params, 0)?;
        let (obs, act) = (probe.obs_dim(), probe.action_dim());
        let (algo, cfg) = match config.algo.as_str() {
            "a2c" => ("a2c", config.a2c.clone()),
            _ => ("ppo", config.ppo.clone()),
        };
        let eval_rows = config.run.eval_episodes as usize;
        let model = PgModel::build(obs, act, &cfg, algo == "a2c", (config.seed as u32) ^ 0x990, eval_rows)?;
        let mut exec = make_exec(&model.graph)?;
        init_param_sets(exec.as_mut(), &[&model.actor, &model.critic], config.seed)?;
        exec.upload(model.io.log_std, &vec![cfg.initial_log_std as f32; act])?;
        Ok(PolicyGradientAgent {
            algo,
            model,
            exec,
            cfg,
            obs,
            act,
            seed: config.seed,
            rollout: Rollout::default(),
            previous: (Vec::new(), Vec::new()),
            updates: 0,
        })
    }

    /// Runs `evaluate` over the rollout a batch at a time (the last batch padded): log-probs, V(s), V(s').
    fn evaluate_rollout(&mut self) -> std::result::Result<RolloutEvaluation, TrainError> {
        let (b, n, io) = (self.cfg.batch_size, self.rollout.len(), self.model.io);
        let (mut logp, mut values, mut next_values) =
            (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n));
        for start in (0..n).step_by(b) {
            let rows = b.min(n - start);
            let chunk = |v: &[f32], width: usize| padded_rows(v, start, rows, b, width);
            self.exec.upload(io.states, &chunk(&self.rollout.states, self.obs))?;
            self.exec.upload(io.actions, &chunk(&self.rollout.actions, self.act))?;
            self.exec.upload(io.next_states, &chunk(&self.rollout.next_states, self.obs))?;
            self.exec.run(&self.model.evaluate)?;
            logp.extend_from_slice(&self.exec.download(io.logp)?[..rows]);
            values.extend_from_slice(&self.exec.download(io.values)?[..rows]);
            next_values.extend_from_slice(&self.exec.download(io.next_values)?[..rows]);
        }
        Ok((logp, values, next_values))
    }

    /// One update on the rollout: GAE, then the actor's and the critic's epochs.
    fn update(&mut self) -> std::result::Result<(), TrainError> {
        let (logp_old, values, next_values) = self.evaluate_rollout()?;
        let r = &self.rollout;
        let (adv, gae_returns) =
            gae(&r.rewards, &values, &next_values, &r.terminated, &r.episode_end, self.cfg.gamma, self.cfg.gae_lambda);
        let n = adv.len();
        let mean = adv.iter().sum::<f64>() / n as f64;
        let std = (adv.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / n as f64).sqrt();
        let adv: Vec<f32> = adv.iter().map(|a| ((a - mean) / (std + 1e-8)) as f32).collect();
        let targets: Vec<f32> = match self.cfg.value_target {
            ValueTarget::Gae => gae_returns.iter().map(|&x| x as f32).collect(),
            ValueTarget::MonteCarlo => {
                monte_carlo_returns(&r.rewards, &r.episode_end, self.cfg.gamma).iter().map(|&x| x as f32).collect()
            }
        };
        let (b, io) = (self.cfg.batch_size, self.model.io);
        let gather = |v: &[f32], idx: &[usize], width: usize| -> Vec<f32> {
            idx.iter().flat_map(|&i| v[i * width..(i + 1) * width].iter().copied()).collect()
        };
        let mut order: Vec<usize> = (0..n).collect();
        for epoch in 0..self.cfg.actor_epochs {
            let r = &self.rollout;
            match &self.model.actor_adam {
                None => {
                    let stream = self.updates * 1000 + epoch as u64 * 2;
                    order.shuffle(&mut StdRng::seed_from_u64(stream_seed(self.seed, PURPOSE_BATCH, stream)));
                    for idx in order.chunks_exact(b) {
                        self.exec.upload(io.states, &gather(&r.states, idx, self.obs))?;
                        self.exec.upload(io.actions, &gather(&r.actions, idx, self.act))?;
                        self.exec.upload(io.logp_old, &gather(&logp_old, idx, 1))?;
                        self.exec.upload(io.advantages, &gather(&adv, idx, 1))?;
                        self.exec.run(&self.model.train_actor)?;
                    }
                }
                Some(actor_adam) => {
                    // The whole rollout's mean gradient, a batch at a time: each batch's mean
                    // weighted by its share (padding rows have advantage 0, so no gradient).
                    let span = self.model.actor.span_grad;
                    let mut sum = vec![0.0f64; span.len];
                    for start in (0..n).step_by(b) {
                        let rows = b.min(n - start);
                        let chunk = |v: &[f32], width: usize| padded_rows(v, start, rows, b, width);
                        self.exec.upload(io.states, &chunk(&r.states, self.obs))?;
                        self.exec.upload(io.actions, &chunk(&r.actions, self.act))?;
                        self.exec.upload(io.logp_old, &chunk(&logp_old, 1))?;
                        self.exec.upload(io.advantages, &chunk(&adv, 1))?;
                        self.exec.run(&self.model.train_actor)?;
                        let weight = b as f64 / n as f64;
                        for (total, g) in sum.iter_mut().zip(self.exec.download(span)?) {
                            *total += weight * g as f64;
                        }
                    }
                    self.exec.upload(span, &sum.iter().map(|&g| g as f32).collect::<Vec<f32>>())?;
                    self.exec.run(actor_adam)?;
                }
            }
        }
        // The value network: this rollout, and the previous one's states and targets where asked.
        let (states, all_targets) = if self.cfg.critic_previous_rollout {
            let r = &self.rollout;
            ([r.states.as_slice(), &self.previous.0].concat(), [targets.as_slice(), &self.previous.1].concat())
        } else {
            (self.rollout.states.clone(), targets.clone())
        };
        if order.len() != all_targets.len() {
            order = (0..all_targets.len()).collect();
        }
        for epoch in 0..self.cfg.critic_epochs {
            let stream = self.updates * 1000 + epoch as u64 * 2 + 1;
            order.shuffle(&mut StdRng::seed_from_u64(stream_seed(self.seed, PURPOSE_BATCH, stream)));
            for idx in order.chunks_exact(b) {
                self.exec.upload(io.states, &gather(&states, idx, self.obs))?;
                self.exec.upload(io.returns, &gather(&all_targets, idx, 1))?;
                self.exec.run(&self.model.train_critic)?;
            }
        }
        if self.cfg.critic_previous_rollout {
            self.previous = (std::mem::take(&mut self.rollout.states), targets);
        }
        self.updates += 1;
        self.rollout.clear();
        Ok(())
    }
}

impl Agent for PolicyGradientAgent {
    fn algo(&self) -> &'static str {
        self.algo
    }

    fn metrics(&self) -> &'static [MetricSpec] {
        &METRICS
    }

    fn policy(&mut self, obs: &[f32]) -> std::result::Result<Vec<f32>, TrainError> {
        self.exec.upload(self.model.io.act_state, obs)?;
        Ok(self.exec.run_and_download(&self.model.act, self.model.io.act_action)?)
    }

    fn policy_rows(&mut self, obs: &[f32], rows: usize) -> std::result::Result<Vec<f32>, TrainError> {
        match self.model.eval_act.as_ref().and_then(|b| b.run(self.exec.as_mut(), obs, rows)) {
            Some(actions) => Ok(actions?),
            None => policy_row_by_row(self, obs, rows),
        }
    }

    fn sample_action(&mut self, obs: &[f32], _step: u64) -> std::result::Result<Vec<f32>, TrainError> {
        self.exec.upload(self.model.io.act_state, obs)?;
        Ok(self.exec.run_and_download(&self.model.sample, self.model.io.sample_action)?)
    }

    fn exploration(&self, _step: u64) -> Exploration {
        Exploration::Sampled
    }

    fn phase(&self, _step: u64) -> &'static str {
        "train"
    }

    fn updates(&mut self, _step: u64) -> std::result::Result<(), TrainError> {
        Ok(())
    }

    fn observe(
        &mut self,
        obs: &[f32],
        action: &[f32],
        reward: f64,
        next_obs: &[f32],
        terminated: bool,
    ) -> std::result::Result<(), TrainError> {
        let r = &mut self.rollout;
        r.states.extend_from_slice(obs);
        if self.cfg.store_clipped_actions {
            r.actions.extend(action.iter().map(|a| a.clamp(-1.0, 1.0)));
        } else {
            r.actions.extend_from_slice(action);
        }
        r.rewards.push(reward as f32);
        r.next_states.extend_from_slice(next_obs);
        r.terminated.push(terminated as u32 as f32);
        r.episode_end.push(0.0);
        Ok(())
    }

    fn episode_end(&mut self, _step: u64, _episode: EpisodeData<'_>) -> std::result::Result<(), TrainError> {
        if let Some(last) = self.rollout.episode_end.last_mut() {
            *last = 1.0;
        }
        self.rollout.episodes += 1;
        if self.rollout.episodes >= self.cfg.episodes_per_update && self.rollout.len() >= self.cfg.min_steps_per_update
        {
            self.update()?;
        }
        Ok(())
    }

    fn read_metrics(&mut self, _step: u64) -> std::result::Result<MetricsRecord, TrainError> {
        let io = self.model.io;
        let log_std = self.exec.download(io.log_std)?;
        let mut m = MetricsRecord::empty(&METRICS);
        m.set("diagnostics/action_std", log_std.iter().map(|&l| (l as f64).exp()).sum::<f64>() / log_std.len() as f64);
        if self.updates > 0 {
            let exec = self.exec.as_mut();
            let [actor, value, clip_fraction] = means_of(exec, [io.loss_actor, io.loss_critic, io.clip_fraction])?;
            m.set("losses/actor", actor);
            m.set("losses/value", value);
            m.set("diagnostics/clip_fraction", clip_fraction);
        }
        Ok(m)
    }

    fn executor(&mut self) -> &mut dyn Executor {
        self.exec.as_mut()
    }

    fn graph(&self) -> &Graph {
        &self.model.graph
    }

    fn save(&mut self) -> std::result::Result<AgentState, TrainError> {
        let tensors = save_param_sets(self.exec.as_mut(), &[&self.model.actor, &self.model.critic])?;
        let mut replay = self.rollout.tensors();
        if self.cfg.critic_previous_rollout {
            replay.push(("previous_states".into(), self.previous.0.clone()));
            replay.push(("previous_targets".into(), self.previous.1.clone()));
        }
        Ok(AgentState {
            tensors,
            replay,
            counters: serde_json::json!({ "updates": self.updates, "rollout_episodes": self.rollout.episodes }),
        })
    }

    fn load(&mut self, state: AgentState) -> std::result::Result<(), LoadError> {
        load_param_sets(self.exec.as_mut(), &[&self.model.actor, &self.model.critic], &state.tensors)?;
        self.updates = saved_counter(&state.counters, "updates")?;
        let episodes = saved_counter(&state.counters, "rollout_episodes")? as u32;
        let (previous, rollout): (Vec<_>, Vec<_>) =
            state.replay.into_iter().partition(|(name, _)| name.starts_with("previous_"));
        let find = |name: &str| previous.iter().find(|(n, _)| n == name).map(|(_, v)| v.clone()).unwrap_or_default();
        let (states, targets) = (find("previous_states"), find("previous_targets"));
        if states.len() != targets.len() * self.obs {
            return Err(LoadError::Replay(format!(
                "the checkpoint's previous rollout has {} state values for {} targets of {} observations",
                states.len(),
                targets.len(),
                self.obs
            )));
        }
        self.previous = (states, targets);
        self.rollout.restore(rollout, episodes, self.obs, self.act).map_err(LoadError::Replay)
    }
}
