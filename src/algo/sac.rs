//! SAC (Haarnoja et al. 2018, "Soft Actor-Critic Algorithms and
//! Applications") with automatic entropy tuning, as an [`Agent`](super::trainer::Agent) (through [`super::transitions::OffPolicyAgent`]): twin
//! critics `(s, a) -> 256 -> 256 -> 1` with Polyak-averaged targets (tau
//! 0.005), a tanh-squashed Gaussian actor `s -> 256 -> 256 -> [mu | log_std]`
//! (log-std clamped to [-5, 2]), temperature trained towards the entropy
//! target -|A|, lr 3e-4 everywhere, batch 256, gamma 0.99, 5k uniformly
//! random steps first (CleanRL's `learning_starts`); layers start as
//! PyTorch's `nn.Linear` defaults, as in the reference implementations.
//!
//! Programs: `act` (the mean action tanh(mu), for evaluation), `sample` (a
//! drawn action, for exploration), `train_critics` (soft TD target
//! `r + gamma (1 - done) (min Q'(s', a') - alpha logp(a'|s'))` with a' drawn
//! from the current policy; both critics' MSE and Adam), `train_actor`
//! (`mean alpha logp - min Q(s, a~pi)`, through the squashed sample; then the
//! temperature loss and the critics' target updates). alpha enters every
//! op as `log_alpha`, the trained parameter, so each use sees its current value.

use super::batched_policy::BatchedPolicy;
use super::config::{SacConfig, Warmup};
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
use crate::nn::layers::{Dense, Init, InitScheme, ParamSet, ParamSetBuilder, mlp_builder, mlp_forward};

/// Host-facing tensors.
#[derive(Clone, Copy, Debug)]
pub struct SacIo {
    /// The replay batch.
    pub batch: TransitionInputs,
    pub act_state: T,
    pub act_action: T,
    pub sample_action: T,
    pub loss_critic1: T,
    pub loss_critic2: T,
    pub loss_actor: T,
    pub loss_alpha: T,
    pub q_values: T,
    /// Log-probs of the actor update's sampled actions (for the entropy diagnostic).
    pub logp: T,
    /// `[B]` of ones (the log-prob gradient is alpha / B times it).
    pub ones: T,
}

/// The squashed Gaussian actor's tensors for one batch size.
struct PolicyPass {
    h: Vec<T>,
    action: T,
    eps: T,
    logp: T,
}

impl PolicyPass {
    fn new(g: &mut Graph, prefix: &str, layers: &[Dense], rows: usize, act: usize) -> Self {
        PolicyPass {
            h: layers.iter().enumerate().map(|(i, l)| g.tensor(format!("{prefix}.h{i}"), rows * l.outputs)).collect(),
            action: g.tensor(format!("{prefix}.action"), rows * act),
            eps: g.tensor(format!("{prefix}.eps"), rows * act),
            logp: g.tensor(format!("{prefix}.logp"), rows),
        }
    }

    fn head(&self) -> T {
        *self.h.last().expect("layers")
    }

    #[allow(clippy::too_many_arguments)]
    fn forward(
        &self,
        p: &mut Program,
        layers: &[Dense],
        x: T,
        rows: usize,
        clip: LogSigmaClip,
        sample: bool,
        key: RngKey,
    ) {
        mlp_forward(p, layers, x, &self.h, rows, Activation::Identity);
        p.push(Op::SquashedGaussianForward {
            head: self.head(),
            action: self.action,
            eps: self.eps,
            logp: self.logp,
            rows,
            clip,
            sample,
            key,
        });
    }
}

pub struct SacModel {
    pub graph: Graph,
    pub io: SacIo,
    pub actor: ParamSet,
    pub critic1: ParamSet,
    pub critic2: ParamSet,
    pub critic1_target: ParamSet,
    pub critic2_target: ParamSet,
    /// One value, log alpha.
    pub temperature: ParamSet,
    pub log_alpha: T,
    pub act: Program,
    pub eval_act: Option<BatchedPolicy>,
    pub sample: Program,
    pub train_critics: Program,
    pub train_actor: Program,
    /// Whether the temperature trains (its loss is logged).
    pub autotune: bool,
}

impl SacModel {
    /// `eval_rows`: the evaluation episodes that step in lockstep ([`BatchedPolicy`]).
    pub fn build(obs: usize, act: usize, cfg: &SacConfig, seed: u32, eval_rows: usize) -> Result<Self> {
        let b = cfg.batch_size;
        let mut g = Graph::new();
        let lr = |x: f64| AdamConfig::with_lr(x as f32);
        let clip = LogSigmaClip { lo: cfg.log_std_min as f32, hi: cfg.log_std_max as f32 };
        let (ab, a_idx) = mlp_builder("actor", obs, 2 * act, &cfg.actor_hidden, InitScheme::Torch);
        let actor = ab.allocate(&mut g, lr(cfg.lr_actor));
        let mut sets = Vec::new();
        for name in ["critic1", "critic2", "critic1_target", "critic2_target"] {
            let (bld, idx) = q_builder(name, obs + act, &cfg.critic_hidden);
            let set = bld.allocate(&mut g, lr(cfg.lr_critic));
            let q = QNet { layers: set.dense_layers(&idx) };
            sets.push((set, q));
        }
        let mut tb = ParamSetBuilder::new("temperature");
        let la_idx = tb.param("log_alpha", 1, Init::Zeros);
        let temperature = tb.allocate(&mut g, lr(cfg.lr_alpha));
        let (log_alpha, dlog_alpha) = temperature.param(la_idx);
        let actor_l: Vec<Dense> = actor.dense_layers(&a_idx);
        let [(critic1, q1), (critic2, q2), (critic1_target, q1t), (critic2_target, q2t)]: [(ParamSet, QNet); 4] =
            sets.try_into().ok().expect("four critics");

        let io = SacIo {
            batch: TransitionInputs::allocate(&mut g, b, obs, act),
            act_state: g.tensor("in.act_state", obs),
            act_action: g.tensor("out.act_action", act),
            sample_action: g.tensor("out.sample_action", act),
            loss_critic1: g.tensor("out.loss_critic1", 1),
            loss_critic2: g.tensor("out.loss_critic2", 1),
            loss_actor: g.tensor("out.loss_actor", 1),
            loss_alpha: g.tensor("out.loss_alpha", 1),
            q_values: g.tensor("out.q_values", b),
            logp: g.tensor("out.logp", b),
            ones: g.tensor("const.ones", b),
        };
        let whole = |rows: usize, cols: usize| -> CopyCols { CopyCols::block(rows, cols, (cols, 0), (cols, 0)) };
        let stream = |n: u32, slot: u32| RngKey { seed, stream: n, counter_slot: slot };

        // act: the mean action; sample: a drawn one (its own counter, bumped per call).
        let one = PolicyPass::new(&mut g, "act", &actor_l, 1, act);
        let mut act_p = Program::new("act");
        one.forward(&mut act_p, &actor_l, io.act_state, 1, clip, false, stream(21, 0));
        act_p.push(Op::CopyCols { src: one.action, dst: io.act_action, shape: whole(1, act) });
        let sample_slot = g.counter();
        let drawn = PolicyPass::new(&mut g, "sample", &actor_l, 1, act);
        let mut sample_p = Program::new("sample");
        sample_p.push(Op::CounterIncrement { slot: sample_slot });
        drawn.forward(&mut sample_p, &actor_l, io.act_state, 1, clip, true, stream(22, sample_slot));
        sample_p.push(Op::CopyCols { src: drawn.action, dst: io.sample_action, shape: whole(1, act) });

        // train_critics: y = r + gamma (1 - done) (min Q'(s', a') - alpha log pi(a' | s')), a' ~ pi(s');
        // each critic minimises (Q_i(s, a) - y)^2.
        let critic_slot = g.counter();
        let mut t = Tape::new(&mut g, "train_critics");
        t.constant(Op::CounterIncrement { slot: critic_slot });
        let head = t.mlp("next_pi", &actor_l, io.batch.next_states, b, Activation::Identity);
        let (next_a, next_logp) = t.squashed_gaussian("next_pi", head, b, clip, true, stream(23, critic_slot));
        let q1_next = q1t.q_on(&mut t, "target1", io.batch.next_states, next_a, b);
        let q2_next = q2t.q_on(&mut t, "target2", io.batch.next_states, next_a, b);
        let (q_min, soft, y) = (t.new_tensor("q_min", b), t.new_tensor("soft_value", b), t.new_tensor("y", b));
        t.constant(Op::Minimum { a: q1_next, b: q2_next, out: q_min });
        t.constant(Op::AddExpScaled { a: q_min, b: next_logp, log_s: log_alpha, out: soft, k: -1.0 });
        t.constant(Op::TdTarget {
            reward: io.batch.rewards,
            done: io.batch.dones,
            q_next: soft,
            y,
            gamma: cfg.gamma as f32,
        });
        let critics = [(&q1, &critic1, io.loss_critic1), (&q2, &critic2, io.loss_critic2)];
        let q1_sa = QNet::fit_pair(&mut t, critics, (io.batch.states, io.batch.actions), y, b);
        t.constant(Op::CopyCols { src: q1_sa, dst: io.q_values, shape: whole(b, 1) });
        let train_critics = t.finish();

        // train_actor: minimise mean(alpha log pi(a | s) - min Q(s, a)), a ~ pi(s) reparameterised;
        // then the temperature and the soft target updates.
        let actor_slot = g.counter();
        let mut t = Tape::new(&mut g, "train_actor");
        t.constant(Op::CounterIncrement { slot: actor_slot });
        let head = t.mlp("pi", &actor_l, io.batch.states, b, Activation::Identity);
        let (action, logp) = t.squashed_gaussian("pi", head, b, clip, true, stream(24, actor_slot));
        let q1_pi = q1.q_on(&mut t, "q1", io.batch.states, action, b);
        let q2_pi = q2.q_on(&mut t, "q2", io.batch.states, action, b);
        let q_min = t.minimum("q_min", q1_pi, q2_pi);
        // loss = mean(alpha logp - min Q) = -(1/B) sum(min Q - alpha logp)
        let objective = t.add_exp_scaled("objective", q_min, logp, log_alpha, -1.0);
        t.sum_all(objective, io.loss_actor, -1.0 / b as f32);
        t.backward(io.loss_actor, &[&actor]);
        actor.adam_step(t.program());
        t.constant(Op::CopyCols { src: logp, dst: io.logp, shape: whole(b, 1) });
        let pi_logp = logp;
        let mut train_actor = t.finish();
        if cfg.autotune {
            let target = cfg.target_entropy.unwrap_or(-(act as f64)) as f32;
            train_actor.push(Op::EntropyTemperature {
                log_alpha,
                logp: pi_logp,
                dlog_alpha,
                loss: io.loss_alpha,
                target_entropy: target,
            });
            temperature.adam_step(&mut train_actor);
        }
        let tau = cfg.tau as f32;
        for (src, dst) in [(&critic1, &critic1_target), (&critic2, &critic2_target)] {
            train_actor.push(Op::Polyak { source: src.span_param, target: dst.span_param, tau });
        }
        // The mean action for every evaluation episode at once.
        let eval_act = (eval_rows > 1).then(|| {
            let states = g.tensor("in.eval_states", eval_rows * obs);
            let pass = PolicyPass::new(&mut g, "eval_act", &actor_l, eval_rows, act);
            let mut program = Program::new("eval_act");
            pass.forward(&mut program, &actor_l, states, eval_rows, clip, false, stream(21, 0));
            BatchedPolicy { program, states, actions: pass.action, rows: eval_rows }
        });
        Ok(SacModel {
            graph: g,
            io,
            actor,
            critic1,
            critic2,
            critic1_target,
            critic2_target,
            temperature,
            log_alpha,
            act: act_p,
            eval_act,
            sample: sample_p,
            train_critics,
            train_actor,
            autotune: cfg.autotune,
        })
    }
}

/// SAC on an executor.
pub type SacAgent = OffPolicyAgent<SacModel>;

impl OffPolicyModel for SacModel {
    const ALGO: &'static str = "sac";
    const METRICS: &'static [MetricSpec] = &[
        MetricSpec::loss("losses/qf1"),
        MetricSpec::loss("losses/qf2"),
        MetricSpec::loss("losses/actor"),
        MetricSpec::loss("losses/alpha"),
        MetricSpec::diagnostic("diagnostics/alpha"),
        MetricSpec::diagnostic("diagnostics/q_mean"),
        MetricSpec::diagnostic("diagnostics/entropy"),
    ];

    fn build(obs: usize, act: usize, config: &RunConfig) -> Result<Self> {
        SacModel::build(obs, act, &config.sac, (config.seed as u32) ^ 0x5ac, config.run.eval_episodes as usize)
    }

    fn schedule(config: &RunConfig) -> OffPolicySchedule {
        let c = &config.sac;
        OffPolicySchedule {
            batch_size: c.batch_size,
            replay_size: c.replay_size,
            random_steps: c.random_steps,
            exploration_noise: 0.0,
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

    fn sample(&self) -> Option<(&Program, T, T)> {
        Some((&self.sample, self.io.act_state, self.io.sample_action))
    }

    fn online(&self) -> Vec<&ParamSet> {
        vec![&self.actor, &self.critic1, &self.critic2, &self.temperature]
    }

    fn targets(&self) -> Vec<(&ParamSet, &ParamSet)> {
        vec![(&self.critic1, &self.critic1_target), (&self.critic2, &self.critic2_target)]
    }

    fn constants(&self, config: &RunConfig) -> Vec<(T, Vec<f32>)> {
        vec![
            (self.log_alpha, vec![libm::logf(config.sac.initial_alpha as f32)]),
            (self.io.ones, vec![1.0; self.io.ones.len]),
        ]
    }

    fn update_programs(&self, _n: u64) -> Vec<&Program> {
        vec![&self.train_critics, &self.train_actor]
    }

    fn read_metrics(&self, exec: &mut dyn Executor, updates: u64) -> std::result::Result<MetricsRecord, TrainError> {
        let io = self.io;
        let mut m = MetricsRecord::empty(Self::METRICS);
        m.set("diagnostics/alpha", mean_of(exec, self.log_alpha)?.exp());
        if updates > 0 {
            let [qf1, qf2, actor, alpha, q, logp] =
                means_of(exec, [io.loss_critic1, io.loss_critic2, io.loss_actor, io.loss_alpha, io.q_values, io.logp])?;
            m.set("losses/qf1", qf1);
            m.set("losses/qf2", qf2);
            m.set("losses/actor", actor);
            if self.autotune {
                m.set("losses/alpha", alpha);
            }
            m.set("diagnostics/q_mean", q);
            m.set("diagnostics/entropy", -logp);
        }
        Ok(m)
    }
}
