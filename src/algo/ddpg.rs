//! DDPG (Lillicrap et al. 2016) with the VDFP paper's Appendix B settings,
//! as an [`Agent`](super::trainer::Agent) (through [`super::transitions::OffPolicyAgent`]) of the shared training loop:
//! - actor `s -> 200 -> 100 -> a` (ReLU, tanh out); critic `s -> 200`, then
//!   `(200 + a) -> 100 -> 1` (ReLU);
//! - target networks for both, soft-updated with rate `tau` after every update;
//! - replay of transitions (100k, uniform), batch 64, one critic and one actor
//!   update per env step after `random_steps` (10k) steps of collection
//!   (counted in the total);
//! - exploration N(0, 0.1) on the actor's action from the first step, and
//!   the time feature `t / 1000` in the observation, as the VDFP authors'
//!   DDPG script has them (`ddpg.warmup = "uniform"` collects with random
//!   actions instead);
//! - weights normal with std sqrt(1 / fan_in), biases zero (the authors' code).
//!
//! Programs: `act`, `train_critic` (target actor and critic on s', TD target,
//! MSE, Adam), `train_actor` (-mean Q(s, pi(s)) through the critic, Adam),
//! `update_targets` (two soft updates).

use super::batched_policy::BatchedPolicy;
use super::config::DdpgConfig;
use super::config::ddpg::{TargetInit, UpdateOrder};
use super::trainer::{MetricSpec, MetricsRecord, TrainError, means_of};
pub use super::transitions::TransitionReplay;
use super::transitions::{OffPolicyAgent, OffPolicyModel, OffPolicySchedule, TransitionInputs};
use crate::config::RunConfig;
use crate::error::Result;
use crate::kernels::dense::Activation;
use crate::kernels::elementwise::CopyCols;
use crate::kernels::optim::AdamConfig;
use crate::nn::autodiff::Tape;
use crate::nn::executor::Executor;
use crate::nn::graph::{Graph, Op, Program, T};
use crate::nn::layers::{Dense, InitScheme, ParamSet, ParamSetBuilder, actor_builder};

/// The critic's layers: `h1 = relu(s W1)`, `h2 = relu([h1, a] W2)`, `q = h2 W3`.
#[derive(Clone, Copy)]
struct Critic {
    state: Dense,
    hidden: Dense,
    out: Dense,
}

impl Critic {
    /// Q(s, a) of a batch of `rows`.
    fn q(&self, t: &mut Tape, name: &str, s: T, a: T, rows: usize) -> T {
        let h1 = t.dense(&format!("{name}.h1"), &self.state, s, rows, Activation::Relu);
        let x2 = t.concat(
            &format!("{name}.x2"),
            &[(h1, self.state.outputs), (a, self.hidden.inputs - self.state.outputs)],
            rows,
        );
        let h2 = t.dense(&format!("{name}.h2"), &self.hidden, x2, rows, Activation::Relu);
        t.dense(&format!("{name}.q"), &self.out, h2, rows, Activation::Identity)
    }
}

/// Host-facing tensors.
#[derive(Clone, Copy, Debug)]
pub struct DdpgIo {
    /// The replay batch.
    pub batch: TransitionInputs,
    pub act_state: T,
    pub act_action: T,
    pub loss_critic: T,
    pub loss_actor: T,
    pub q_values: T,
}

/// DDPG's graph and programs.
pub struct DdpgModel {
    pub graph: Graph,
    pub io: DdpgIo,
    pub actor: ParamSet,
    pub critic: ParamSet,
    pub actor_target: ParamSet,
    pub critic_target: ParamSet,
    pub act: Program,
    pub eval_act: Option<BatchedPolicy>,
    pub train_critic: Program,
    pub train_actor: Program,
    pub update_targets: Program,
    pub target_init: TargetInit,
    pub update_order: UpdateOrder,
}

fn critic_builder(
    name: &'static str,
    obs: usize,
    act: usize,
    cfg: &DdpgConfig,
) -> (ParamSetBuilder, [crate::nn::layers::DenseIndex; 3]) {
    let mut bld = ParamSetBuilder::new(name);
    let s = bld.dense("state", obs, cfg.critic_state_hidden);
    let h = bld.dense("hidden", cfg.critic_state_hidden + act, cfg.critic_hidden);
    let o = bld.dense("out", cfg.critic_hidden, 1);
    (bld, [s, h, o])
}

impl DdpgModel {
    /// `eval_rows`: the evaluation episodes that step in lockstep ([`BatchedPolicy`]).
    pub fn build(obs: usize, act: usize, cfg: &DdpgConfig, eval_rows: usize) -> Result<Self> {
        let b = cfg.batch_size;
        let mut g = Graph::new();
        let (ab, a_idx) = actor_builder("actor", obs, act, &cfg.actor_hidden, InitScheme::Authors);
        let actor = ab.allocate(&mut g, AdamConfig::with_lr(cfg.lr_actor as f32));
        let (cb, c_idx) = critic_builder("critic", obs, act, cfg);
        let critic = cb.allocate(&mut g, AdamConfig::with_lr(cfg.lr_critic as f32));
        let (atb, at_idx) = actor_builder("actor_target", obs, act, &cfg.actor_hidden, InitScheme::Authors);
        let actor_target = atb.allocate(&mut g, AdamConfig::with_lr(cfg.lr_actor as f32));
        let (ctb, ct_idx) = critic_builder("critic_target", obs, act, cfg);
        let critic_target = ctb.allocate(&mut g, AdamConfig::with_lr(cfg.lr_critic as f32));
        let actor_layers: Vec<Dense> = actor.dense_layers(&a_idx);
        let target_actor_layers: Vec<Dense> = actor_target.dense_layers(&at_idx);
        let crit =
            Critic { state: critic.dense(c_idx[0]), hidden: critic.dense(c_idx[1]), out: critic.dense(c_idx[2]) };
        let crit_t = Critic {
            state: critic_target.dense(ct_idx[0]),
            hidden: critic_target.dense(ct_idx[1]),
            out: critic_target.dense(ct_idx[2]),
        };

        let io = DdpgIo {
            batch: TransitionInputs::allocate(&mut g, b, obs, act),
            act_state: g.tensor("in.act_state", obs),
            act_action: g.tensor("out.act_action", act),
            loss_critic: g.tensor("out.loss_critic", 1),
            loss_actor: g.tensor("out.loss_actor", 1),
            q_values: g.tensor("out.q_values", b),
        };
        // act: the deterministic action.
        let mut t = Tape::new(&mut g, "act");
        let a = t.mlp("pi", &actor_layers, io.act_state, 1, Activation::Tanh);
        t.constant(Op::CopyCols { src: a, dst: io.act_action, shape: CopyCols::all(act) });
        let act_p = t.finish();

        // train_critic: y = r + gamma (1 - done) Q'(s', pi'(s')); minimise (Q(s, a) - y)^2.
        let mut t = Tape::new(&mut g, "train_critic");
        let next_pi = t.mlp("next_pi", &target_actor_layers, io.batch.next_states, b, Activation::Tanh);
        let q_next = crit_t.q(&mut t, "target", io.batch.next_states, next_pi, b);
        let y = t.new_tensor("y", b);
        t.constant(Op::TdTarget { reward: io.batch.rewards, done: io.batch.dones, q_next, y, gamma: cfg.gamma as f32 });
        let q = crit.q(&mut t, "online", io.batch.states, io.batch.actions, b);
        t.constant(Op::CopyCols { src: q, dst: io.q_values, shape: CopyCols::all(b) });
        t.mse_loss(q, y, io.loss_critic, 1.0);
        t.backward(io.loss_critic, &[&critic]);
        critic.adam_step(t.program());
        let train_critic = t.finish();

        // train_actor: maximise Q(s, pi(s)) through the critic.
        let mut t = Tape::new(&mut g, "train_actor");
        let pi = t.mlp("pi", &actor_layers, io.batch.states, b, Activation::Tanh);
        let q = crit.q(&mut t, "critic", io.batch.states, pi, b);
        t.sum_all(q, io.loss_actor, -1.0 / b as f32);
        t.backward(io.loss_actor, &[&actor]);
        actor.adam_step(t.program());
        let train_actor = t.finish();

        // update_targets
        let mut update_targets = Program::new("update_targets");
        update_targets.push(Op::Polyak {
            source: actor.span_param,
            target: actor_target.span_param,
            tau: cfg.tau as f32,
        });
        update_targets.push(Op::Polyak {
            source: critic.span_param,
            target: critic_target.span_param,
            tau: cfg.tau as f32,
        });

        let eval_act = BatchedPolicy::mlp(&mut g, &actor_layers, obs, eval_rows);

        Ok(DdpgModel {
            graph: g,
            io,
            actor,
            critic,
            actor_target,
            critic_target,
            act: act_p,
            eval_act,
            train_critic,
            train_actor,
            update_targets,
            target_init: cfg.target_init,
            update_order: cfg.update_order,
        })
    }
}

/// DDPG on an executor.
pub type DdpgAgent = OffPolicyAgent<DdpgModel>;

impl OffPolicyModel for DdpgModel {
    const ALGO: &'static str = "ddpg";
    const METRICS: &'static [MetricSpec] = &[
        MetricSpec::loss("losses/critic"),
        MetricSpec::loss("losses/actor"),
        MetricSpec::diagnostic("diagnostics/q_mean"),
    ];

    fn build(obs: usize, act: usize, config: &RunConfig) -> Result<Self> {
        DdpgModel::build(obs, act, &config.ddpg, config.run.eval_episodes as usize)
    }

    fn schedule(config: &RunConfig) -> OffPolicySchedule {
        let c = &config.ddpg;
        OffPolicySchedule {
            batch_size: c.batch_size,
            replay_size: c.replay_size,
            random_steps: c.random_steps,
            exploration_noise: c.exploration_noise,
            warmup: c.warmup,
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
        vec![&self.actor, &self.critic]
    }

    fn targets(&self) -> Vec<(&ParamSet, &ParamSet)> {
        vec![(&self.actor, &self.actor_target), (&self.critic, &self.critic_target)]
    }

    fn targets_start_as_copies(&self) -> bool {
        self.target_init == TargetInit::Copy
    }

    fn update_programs(&self, _n: u64) -> Vec<&Program> {
        match self.update_order {
            UpdateOrder::CriticFirst => vec![&self.train_critic, &self.train_actor, &self.update_targets],
            UpdateOrder::ActorFirst => vec![&self.train_actor, &self.train_critic, &self.update_targets],
        }
    }

    fn read_metrics(&self, exec: &mut dyn Executor, updates: u64) -> std::result::Result<MetricsRecord, TrainError> {
        let mut m = MetricsRecord::empty(Self::METRICS);
        if updates > 0 {
            let io = self.io;
            let [critic, actor, q] = means_of(exec, [io.loss_critic, io.loss_actor, io.q_values])?;
            m.set("losses/critic", critic);
            m.set("losses/actor", actor);
            m.set("diagnostics/q_mean", q);
        }
        Ok(m)
    }
}
