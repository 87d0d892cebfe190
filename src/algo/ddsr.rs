//! DDSR: DDPG with the factored critic of Deep Successor Representation
//! (Kulkarni et al. 2016), as the VDFP paper's baseline (Appendix B, table
//! "DDSR critic"), as an [`Agent`](super::trainer::Agent) (through [`super::transitions::OffPolicyAgent`]):
//! - representation `phi: s -> 200 -> 100 -> 100` (ReLU, linear out), with a
//!   reconstruction network `phi -> 100 -> 200 -> s` and a linear reward
//!   vector `w` without bias, `r ~ phi . w`;
//! - successor representation `m: phi(s) -> 200`, then `[h, a] -> 100 -> 100`
//!   (the action joins at the second layer, as in the authors' code; the
//!   paper's table gives the SR network the representation alone, but a
//!   deterministic actor needs Q to depend on the action), so that
//!   `Q(s, a) = m(s, a) . w`;
//! - SR trained by TD against target SR and target actor networks,
//!   `m(s, a) <- phi(s) + gamma (1 - done) m'(s', pi'(s'))`, and the reward
//!   `r ~ phi(s) . w`, as in DSR and the authors' code;
//! - features (representation and reconstruction, lr 1e-3) trained on the
//!   reconstruction MSE of s plus the reward MSE; reward vector lr 5e-4;
//!   SR lr 1e-3; actor `s -> 200 -> 100 -> a` lr 2.5e-4, through `m . w`;
//! - DDPG's schedule otherwise: tau 1e-3, batch 64, 100k replay, 10k random
//!   steps, N(0, 0.1) exploration, one update of every network per step.
//!
//! Programs: `act`, `train_features`, `train_sr`, `train_actor` (then the
//! two soft target updates).

use super::batched_policy::BatchedPolicy;
use super::config::{DdsrConfig, Warmup};
use super::trainer::{MetricSpec, MetricsRecord, TrainError, means_of};
use super::transitions::{OffPolicyAgent, OffPolicyModel, OffPolicySchedule, TransitionInputs};
use crate::config::RunConfig;
use crate::error::Result;
use crate::kernels::dense::{Activation, MatmulShape};
use crate::kernels::elementwise::CopyCols;
use crate::kernels::optim::AdamConfig;
use crate::nn::autodiff::Tape;
use crate::nn::executor::Executor;
use crate::nn::graph::{Graph, Op, Program, T};
use crate::nn::layers::{Dense, DenseIndex, InitScheme, ParamSet, ParamSetBuilder, actor_builder, mlp_builder};

/// Host-facing tensors.
#[derive(Clone, Copy, Debug)]
pub struct DdsrIo {
    /// The replay batch.
    pub batch: TransitionInputs,
    pub act_state: T,
    pub act_action: T,
    pub loss_sr: T,
    pub loss_reward: T,
    pub loss_reconstruction: T,
    pub loss_actor: T,
    pub q_values: T,
    /// `[1, d]` of ones: spreads the batch's done flags over the SR's columns.
    pub ones_row: T,
}

pub struct DdsrModel {
    pub graph: Graph,
    pub io: DdsrIo,
    pub actor: ParamSet,
    pub actor_target: ParamSet,
    /// Representation and reconstruction networks.
    pub features: ParamSet,
    pub reward: ParamSet,
    pub sr: ParamSet,
    pub sr_target: ParamSet,
    pub act: Program,
    pub eval_act: Option<BatchedPolicy>,
    pub train_features: Program,
    pub train_sr: Program,
    pub train_actor: Program,
}

/// The SR network's layers: `phi` through the first, then the action joins
/// (the authors' DDSR adds it at the second layer): `d -> h0`, `(h0 + a) ->
/// h1 ...`, `-> d`.
fn sr_builder(name: &'static str, d: usize, act: usize, hidden: &[usize]) -> (ParamSetBuilder, Vec<DenseIndex>) {
    let mut bld = ParamSetBuilder::with_init(name, InitScheme::Authors);
    let mut idx = vec![bld.dense("hidden0", d, hidden[0])];
    let mut w = hidden[0] + act;
    for (i, &h) in hidden.iter().enumerate().skip(1) {
        idx.push(bld.dense(&format!("hidden{i}"), w, h));
        w = h;
    }
    idx.push(bld.dense("out", w, d));
    (bld, idx)
}

/// The SR network `m(phi, a)` (see [`sr_builder`]) on a tape: its first
/// layer on `phi`, then `[h0, a]` through the rest.
fn successor(t: &mut Tape, name: &str, net: &[Dense], phi: T, a: T, b: usize) -> T {
    let h0 = t.dense(&format!("{name}.h0"), &net[0], phi, b, Activation::Relu);
    let x = t.concat(&format!("{name}.x"), &[(h0, net[0].outputs), (a, net[1].inputs - net[0].outputs)], b);
    t.mlp(&format!("{name}.tail"), &net[1..], x, b, Activation::Identity)
}

impl DdsrModel {
    /// `eval_rows`: the evaluation episodes that step in lockstep ([`BatchedPolicy`]).
    pub fn build(obs: usize, act: usize, cfg: &DdsrConfig, eval_rows: usize) -> Result<Self> {
        let (b, d) = (cfg.batch_size, cfg.representation_dim);
        let mut g = Graph::new();
        let adam = |x: f64| AdamConfig::with_lr(x as f32);
        let (ab, a_idx) = actor_builder("actor", obs, act, &cfg.actor_hidden, InitScheme::Authors);
        let actor = ab.allocate(&mut g, adam(cfg.lr_actor));
        let (atb, at_idx) = actor_builder("actor_target", obs, act, &cfg.actor_hidden, InitScheme::Authors);
        let actor_target = atb.allocate(&mut g, adam(cfg.lr_actor));
        // One set for the representation and the reconstruction, so one Adam op trains both.
        let (mut fb, rep_idx) = mlp_builder("features", obs, d, &cfg.representation_hidden, InitScheme::Authors);
        let mut rec_idx = Vec::new();
        let mut w = d;
        for (i, &h) in cfg.reconstruction_hidden.iter().chain(std::iter::once(&obs)).enumerate() {
            rec_idx.push(fb.dense(&format!("reconstruction{i}"), w, h));
            w = h;
        }
        let features = fb.allocate(&mut g, adam(cfg.lr_features));
        let mut rb = ParamSetBuilder::new("reward");
        let w_idx = rb.param("weight", d, InitScheme::Authors.weight(d));
        let reward = rb.allocate(&mut g, adam(cfg.lr_reward));
        let (w_reward, dw_reward) = reward.param(w_idx);
        let (sb, s_idx) = sr_builder("sr", d, act, &cfg.sr_hidden);
        let sr = sb.allocate(&mut g, adam(cfg.lr_sr));
        let (stb, st_idx) = sr_builder("sr_target", d, act, &cfg.sr_hidden);
        let sr_target = stb.allocate(&mut g, adam(cfg.lr_sr));
        let (actor_l, actor_t_l) = (actor.dense_layers(&a_idx), actor_target.dense_layers(&at_idx));
        let (rep_l, rec_l) = (features.dense_layers(&rep_idx), features.dense_layers(&rec_idx));
        let (sr_l, sr_t_l) = (sr.dense_layers(&s_idx), sr_target.dense_layers(&st_idx));

        let io = DdsrIo {
            batch: TransitionInputs::allocate(&mut g, b, obs, act),
            act_state: g.tensor("in.act_state", obs),
            act_action: g.tensor("out.act_action", act),
            loss_sr: g.tensor("out.loss_sr", 1),
            loss_reward: g.tensor("out.loss_reward", 1),
            loss_reconstruction: g.tensor("out.loss_reconstruction", 1),
            loss_actor: g.tensor("out.loss_actor", 1),
            q_values: g.tensor("out.q_values", b),
            ones_row: g.tensor("const.ones_row", d),
        };
        // phi . w over rows: [rows, d] x [d, 1].
        let dot_w = |p: &mut Program, phi: T, out: T, rows: usize| {
            p.push(Op::Matmul {
                a: phi,
                b: w_reward,
                bias: None,
                c: out,
                shape: MatmulShape::new(rows, 1, d),
                act: Activation::Identity,
                accumulate: false,
            });
        };

        let mut t = Tape::new(&mut g, "act");
        let action = t.mlp("pi", &actor_l, io.act_state, 1, Activation::Tanh);
        t.constant(Op::CopyCols { src: action, dst: io.act_action, shape: CopyCols::all(act) });
        let act_p = t.finish();

        // train_features: phi(s), its reward prediction phi(s) . w and its reconstruction of s.
        let mut t = Tape::new(&mut g, "train_features");
        let phi = t.mlp("phi", &rep_l, io.batch.states, b, Activation::Identity);
        let r_pred = t.linear("r_pred", (w_reward, dw_reward), phi, b, 1);
        t.mse_loss(r_pred, io.batch.rewards, io.loss_reward, 1.0);
        let reconstructed = t.mlp("reconstruction", &rec_l, phi, b, Activation::Identity);
        t.mse_loss(reconstructed, io.batch.states, io.loss_reconstruction, 1.0);
        t.backward_sum(&[io.loss_reward, io.loss_reconstruction], &[&features, &reward]);
        features.adam_step(t.program());
        reward.adam_step(t.program());
        let train_features = t.finish();

        // train_sr: m(s, a) <- phi(s) + gamma (1 - done) m'(s', pi'(s')), as DSR and the authors have it.
        let mut t = Tape::new(&mut g, "train_sr");
        let phi = t.mlp("phi", &rep_l, io.batch.states, b, Activation::Identity);
        let phi_next = t.mlp("phi_next", &rep_l, io.batch.next_states, b, Activation::Identity);
        let next_pi = t.mlp("next_pi", &actor_t_l, io.batch.next_states, b, Activation::Tanh);
        let m_next = successor(&mut t, "target", &sr_t_l, phi_next, next_pi, b);
        let (dones_wide, y) = (t.new_tensor("dones_wide", b * d), t.new_tensor("y", b * d));
        t.constant(Op::Matmul {
            a: io.batch.dones,
            b: io.ones_row,
            bias: None,
            c: dones_wide,
            shape: MatmulShape::new(b, d, 1),
            act: Activation::Identity,
            accumulate: false,
        });
        t.constant(Op::TdTarget { reward: phi, done: dones_wide, q_next: m_next, y, gamma: cfg.gamma as f32 });
        let m = successor(&mut t, "online", &sr_l, phi, io.batch.actions, b);
        t.mse_loss(m, y, io.loss_sr, 1.0);
        t.backward(io.loss_sr, &[&sr]);
        sr.adam_step(t.program());
        dot_w(t.program(), m, io.q_values, b);
        let train_sr = t.finish();

        // train_actor: maximise Q(s, pi(s)) = m(phi(s), pi(s)) . w.
        let mut t = Tape::new(&mut g, "train_actor");
        let phi = t.mlp("phi", &rep_l, io.batch.states, b, Activation::Identity);
        let pi = t.mlp("pi", &actor_l, io.batch.states, b, Activation::Tanh);
        let m = successor(&mut t, "sr", &sr_l, phi, pi, b);
        let q = t.linear("q", (w_reward, dw_reward), m, b, 1);
        t.sum_all(q, io.loss_actor, -1.0 / b as f32);
        t.backward(io.loss_actor, &[&actor]);
        actor.adam_step(t.program());
        let mut train_actor = t.finish();
        let tau = cfg.tau as f32;
        for (src, dst) in [(&actor, &actor_target), (&sr, &sr_target)] {
            train_actor.push(Op::Polyak { source: src.span_param, target: dst.span_param, tau });
        }
        let eval_act = BatchedPolicy::mlp(&mut g, &actor_l, obs, eval_rows);
        Ok(DdsrModel {
            graph: g,
            io,
            actor,
            actor_target,
            features,
            reward,
            sr,
            sr_target,
            act: act_p,
            eval_act,
            train_features,
            train_sr,
            train_actor,
        })
    }
}

/// DDSR on an executor.
pub type DdsrAgent = OffPolicyAgent<DdsrModel>;

impl OffPolicyModel for DdsrModel {
    const ALGO: &'static str = "ddsr";
    const METRICS: &'static [MetricSpec] = &[
        MetricSpec::loss("losses/sr"),
        MetricSpec::loss("losses/reward"),
        MetricSpec::loss("losses/reconstruction"),
        MetricSpec::loss("losses/actor"),
        MetricSpec::diagnostic("diagnostics/q_mean"),
    ];

    fn build(obs: usize, act: usize, config: &RunConfig) -> Result<Self> {
        DdsrModel::build(obs, act, &config.ddsr, config.run.eval_episodes as usize)
    }

    fn schedule(config: &RunConfig) -> OffPolicySchedule {
        let c = &config.ddsr;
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
        vec![&self.actor, &self.features, &self.reward, &self.sr]
    }

    fn targets(&self) -> Vec<(&ParamSet, &ParamSet)> {
        vec![(&self.actor, &self.actor_target), (&self.sr, &self.sr_target)]
    }

    fn constants(&self, _config: &RunConfig) -> Vec<(T, Vec<f32>)> {
        vec![(self.io.ones_row, vec![1.0; self.io.ones_row.len])]
    }

    fn update_programs(&self, _n: u64) -> Vec<&Program> {
        vec![&self.train_features, &self.train_sr, &self.train_actor]
    }

    fn read_metrics(&self, exec: &mut dyn Executor, updates: u64) -> std::result::Result<MetricsRecord, TrainError> {
        let mut m = MetricsRecord::empty(Self::METRICS);
        if updates > 0 {
            let io = self.io;
            let [sr, reward, reconstruction, actor, q] =
                means_of(exec, [io.loss_sr, io.loss_reward, io.loss_reconstruction, io.loss_actor, io.q_values])?;
            m.set("losses/sr", sr);
            m.set("losses/reward", reward);
            m.set("losses/reconstruction", reconstruction);
            m.set("losses/actor", actor);
            m.set("diagnostics/q_mean", q);
        }
        Ok(m)
    }
}
