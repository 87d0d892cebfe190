//! TD3 (Fujimoto et al. 2018), with its paper's defaults, as an [`Agent`](super::trainer::Agent) (through [`super::transitions::OffPolicyAgent`]):
//! twin critics `(s, a) -> 256 -> 256 -> 1` and their minimum in the target,
//! target policy smoothing (noise 0.2 clipped to 0.5), actor and target
//! updates every `policy_delay` (2) critic updates, actor `s -> 256 -> 256
//! -> a` (tanh), lr 3e-4, batch 256, tau 0.005, 25k uniformly random steps,
//! exploration N(0, 0.1); layers start as PyTorch's `nn.Linear` defaults (as
//! in the TD3 authors' code).
//!
//! Programs: `act`, `train_critics` (smoothed target action, min of the two
//! target critics, TD target, both critics' MSE and Adam), `train_actor`
//! (-mean Q1(s, pi(s)), Adam, then the three soft target updates).

use super::batched_policy::BatchedPolicy;
use super::config::{Td3Config, Warmup};
use super::critics::{QNet, q_builder};
use super::trainer::{MetricSpec, MetricsRecord, TrainError, mean_of, means_of};
use super::transitions::{OffPolicyAgent, OffPolicyModel, OffPolicySchedule, TransitionInputs};
use crate::config::RunConfig;
use crate::error::Result;
use crate::kernels::dense::Activation;
use crate::kernels::elementwise::CopyCols;
use crate::kernels::loss::LogSigmaClip;
use crate::kernels::optim::AdamConfig;
use crate::kernels::rng::RngKey;
use crate::nn::autodiff::Tape;
use crate::nn::executor::Executor;
use crate::nn::graph::{Graph, Op, Program, T};
use crate::nn::layers::{InitScheme, ParamSet, actor_builder};

/// Host-facing tensors.
#[derive(Clone, Copy, Debug)]
pub struct Td3Io {
    /// The replay batch.
    pub batch: TransitionInputs,
    pub act_state: T,
    pub act_action: T,
    pub loss_critic: T,
    pub loss_critic2: T,
    pub loss_actor: T,
    pub q_values: T,
    /// `[B, a]` filled with ln(policy_noise): the smoothing noise is the reparameterised sample at mu = 0.
    pub noise_log_sigma: T,
}

pub struct Td3Model {
    pub graph: Graph,
    pub io: Td3Io,
    pub actor: ParamSet,
    pub critic1: ParamSet,
    pub critic2: ParamSet,
    pub actor_target: ParamSet,
    pub critic1_target: ParamSet,
    pub critic2_target: ParamSet,
    pub act: Program,
    pub eval_act: Option<BatchedPolicy>,
    pub train_critics: Program,
    pub train_actor: Program,
    /// Critic updates per actor (and target) update.
    pub policy_delay: u64,
}

impl Td3Model {
    /// `eval_rows`: the evaluation episodes that step in lockstep ([`BatchedPolicy`]).
    pub fn build(obs: usize, act: usize, cfg: &Td3Config, seed: u32, eval_rows: usize) -> Result<Self> {
        let b = cfg.batch_size;
        let mut g = Graph::new();
        let lr = |x: f64| AdamConfig::with_lr(x as f32);
        let (ab, a_idx) = actor_builder("actor", obs, act, &cfg.actor_hidden, InitScheme::Torch);
        let actor = ab.allocate(&mut g, lr(cfg.lr_actor));
        let (c1b, c1_idx) = q_builder("critic1", obs + act, &cfg.critic_hidden);
        let critic1 = c1b.allocate(&mut g, lr(cfg.lr_critic));
        let (c2b, c2_idx) = q_builder("critic2", obs + act, &cfg.critic_hidden);
        let critic2 = c2b.allocate(&mut g, lr(cfg.lr_critic));
        let (atb, at_idx) = actor_builder("actor_target", obs, act, &cfg.actor_hidden, InitScheme::Torch);
        let actor_target = atb.allocate(&mut g, lr(cfg.lr_actor));
        let (c1tb, c1t_idx) = q_builder("critic1_target", obs + act, &cfg.critic_hidden);
        let critic1_target = c1tb.allocate(&mut g, lr(cfg.lr_critic));
        let (c2tb, c2t_idx) = q_builder("critic2_target", obs + act, &cfg.critic_hidden);
        let critic2_target = c2tb.allocate(&mut g, lr(cfg.lr_critic));
        let actor_l = actor.dense_layers(&a_idx);
        let actor_t_l = actor_target.dense_layers(&at_idx);
        let q1 = QNet { layers: critic1.dense_layers(&c1_idx) };
        let q2 = QNet { layers: critic2.dense_layers(&c2_idx) };
        let q1t = QNet { layers: critic1_target.dense_layers(&c1t_idx) };
        let q2t = QNet { layers: critic2_target.dense_layers(&c2t_idx) };

        let io = Td3Io {
            batch: TransitionInputs::allocate(&mut g, b, obs, act),
            act_state: g.tensor("in.act_state", obs),
            act_action: g.tensor("out.act_action", act),
            loss_critic: g.tensor("out.loss_critic1", 1),
            loss_critic2: g.tensor("out.loss_critic2", 1),
            loss_actor: g.tensor("out.loss_actor", 1),
            q_values: g.tensor("out.q_values", b),
            noise_log_sigma: g.tensor("const.noise_log_sigma", b * act),
        };
        // act: the deterministic action.
        let mut t = Tape::new(&mut g, "act");
        let a = t.mlp("pi", &actor_l, io.act_state, 1, Activation::Tanh);
        t.constant(Op::CopyCols { src: a, dst: io.act_action, shape: CopyCols::all(act) });
        let act_p = t.finish();

        // train_critics: y = r + gamma (1 - done) min(Q1', Q2')(s', clip(pi'(s') + clip(noise))),
        // and each critic minimises (Q_i(s, a) - y)^2.
        let noise_slot = g.counter();
        let key = RngKey { seed, stream: 11, counter_slot: noise_slot };
        let mut t = Tape::new(&mut g, "train_critics");
        let (zeros, noise, eps, next_a, q_min, y) = (
            t.new_tensor("zeros", b * act),
            t.new_tensor("noise", b * act),
            t.new_tensor("eps", b * act),
            t.new_tensor("next_a", b * act),
            t.new_tensor("q_min", b),
            t.new_tensor("y", b),
        );
        t.constant(Op::CounterIncrement { slot: noise_slot });
        let next_pi = t.mlp("next_pi", &actor_t_l, io.batch.next_states, b, Activation::Tanh);
        // noise = policy_noise * clip(N(0, 1), -noise_clip / policy_noise, +...) = clip(N(0, policy_noise^2), -noise_clip, noise_clip)
        t.constant(Op::ReparamForward {
            mu: zeros,
            log_sigma: io.noise_log_sigma,
            z: noise,
            eps,
            noise_clip: (cfg.noise_clip / cfg.policy_noise) as f32,
            clip: LogSigmaClip { lo: -20.0, hi: 20.0 },
            key,
        });
        t.constant(Op::AddClamp { a: next_pi, b: noise, out: next_a, lo: -1.0, hi: 1.0 });
        let q1_next = q1t.q_on(&mut t, "target1", io.batch.next_states, next_a, b);
        let q2_next = q2t.q_on(&mut t, "target2", io.batch.next_states, next_a, b);
        t.constant(Op::Minimum { a: q1_next, b: q2_next, out: q_min });
        t.constant(Op::TdTarget {
            reward: io.batch.rewards,
            done: io.batch.dones,
            q_next: q_min,
            y,
            gamma: cfg.gamma as f32,
        });
        let critics = [(&q1, &critic1, io.loss_critic), (&q2, &critic2, io.loss_critic2)];
        let q1_sa = QNet::fit_pair(&mut t, critics, (io.batch.states, io.batch.actions), y, b);
        t.constant(Op::CopyCols { src: q1_sa, dst: io.q_values, shape: CopyCols::all(b) });
        let train_critics = t.finish();

        // train_actor (every policy_delay critic updates): maximise Q1(s, pi(s)), then the soft target updates.
        let mut t = Tape::new(&mut g, "train_actor");
        let pi = t.mlp("pi", &actor_l, io.batch.states, b, Activation::Tanh);
        let q = q1.q_on(&mut t, "q1", io.batch.states, pi, b);
        t.sum_all(q, io.loss_actor, -1.0 / b as f32);
        t.backward(io.loss_actor, &[&actor]);
        actor.adam_step(t.program());
        let mut train_actor = t.finish();
        let tau = cfg.tau as f32;
        for (src, dst) in [(&actor, &actor_target), (&critic1, &critic1_target), (&critic2, &critic2_target)] {
            train_actor.push(Op::Polyak { source: src.span_param, target: dst.span_param, tau });
        }
        let eval_act = BatchedPolicy::mlp(&mut g, &actor_l, obs, eval_rows);
        Ok(Td3Model {
            graph: g,
            io,
            actor,
            critic1,
            critic2,
            actor_target,
            critic1_target,
            critic2_target,
            act: act_p,
            eval_act,
            train_critics,
            train_actor,
            policy_delay: cfg.policy_delay,
        })
    }
}

/// TD3 on an executor.
pub type Td3Agent = OffPolicyAgent<Td3Model>;

impl OffPolicyModel for Td3Model {
    const ALGO: &'static str = "td3";
    const METRICS: &'static [MetricSpec] = &[
        MetricSpec::loss("losses/critic1"),
        MetricSpec::loss("losses/critic2"),
        MetricSpec::loss("losses/actor"),
        MetricSpec::diagnostic("diagnostics/q_mean"),
    ];

    fn build(obs: usize, act: usize, config: &RunConfig) -> Result<Self> {
        Td3Model::build(obs, act, &config.td3, (config.seed as u32) ^ 0x7d3, config.run.eval_episodes as usize)
    }

    fn schedule(config: &RunConfig) -> OffPolicySchedule {
        let c = &config.td3;
        OffPolicySchedule {
            batch_size: c.batch_size,
            replay_size: c.replay_size,
            random_steps: c.random_steps,
            exploration_noise: c.exploration_noise,
            warmup: Warmup::Uniform,
        }
    }

    fn graph(&self) -> &Graph {
        &self.graph
    }

    fn inputs(&self) -> TransitionInputs {
        self.io.batch
    }

    fn eval_act(&self) -> Option<&BatchedPolicy> {
        self.eval_act.as_ref()
    }

    fn act(&self) -> (&Program, T, T) {
        (&self.act, self.io.act_state, self.io.act_action)
    }

    fn online(&self) -> Vec<&ParamSet> {
        vec![&self.actor, &self.critic1, &self.critic2]
    }

    fn targets(&self) -> Vec<(&ParamSet, &ParamSet)> {
        vec![
            (&self.actor, &self.actor_target),
            (&self.critic1, &self.critic1_target),
            (&self.critic2, &self.critic2_target),
        ]
    }

    fn constants(&self, config: &RunConfig) -> Vec<(T, Vec<f32>)> {
        vec![(self.io.noise_log_sigma, vec![libm::logf(config.td3.policy_noise as f32); self.io.noise_log_sigma.len])]
    }

    /// The critics every update; the actor and the targets every `policy_delay`-th.
    fn update_programs(&self, n: u64) -> Vec<&Program> {
        if (n + 1).is_multiple_of(self.policy_delay) {
            vec![&self.train_critics, &self.train_actor]
        } else {
            vec![&self.train_critics]
        }
    }

    fn read_metrics(&self, exec: &mut dyn Executor, updates: u64) -> std::result::Result<MetricsRecord, TrainError> {
        let io = self.io;
        let mut m = MetricsRecord::empty(Self::METRICS);
        if updates > 0 {
            let [critic1, critic2, q] = means_of(exec, [io.loss_critic, io.loss_critic2, io.q_values])?;
            m.set("losses/critic1", critic1);
            m.set("losses/critic2", critic2);
            m.set("diagnostics/q_mean", q);
        }
        if updates >= self.policy_delay {
            m.set("losses/actor", mean_of(exec, io.loss_actor)?);
        }
        Ok(m)
    }
}
