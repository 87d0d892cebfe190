//! VDFP's networks as graph programs (the paper's Table "VDFP critic" and the
//! open details in `docs/reference.md`):
//!
//! - representation `f(window)`: for windows longer than 64 an aggregation
//!   layer (dense + ReLU over 64 rows of `L/64` steps), then the conv bank
//!   (heights {1..64}, ReLU, max over time; or, as the paper's ablation, one
//!   LSTM layer's last hidden state: `vdfp.representation = "lstm"`), a
//!   highway layer, dropout (only while the return model trains) and a
//!   linear layer to `m` values;
//! - return model `U`: linear `m -> 1` (or, as the paper's ablation, a ReLU
//!   layer first: `vdfp.return_hidden = 50`); `f` and `U` train together on
//!   MSE to the window's truncated discounted return;
//! - conditional VAE with pairwise-product conditioning
//!   `sigmoid(W x) * relu(W' y)` (or, as the paper's ablation,
//!   concatenation: `vdfp.conditioning = "concat"`), log-sigma clipped,
//!   training noise clipped;
//!   (or, as the paper's ablation, an MLP `P(s, a) -> m`: `vdfp.predictor = "mlp"`);
//! - actor `s -> 200 -> 100 -> a` (ReLU, tanh), trained on `-mean U(decoder(s, pi(s), eps))`
//!   with generative noise clipped to `+-c`; gradients flow through `U` and
//!   the decoder into the actor only.
//!
//! Programs: `act` (one state), `gather`, `train_return`, `train_vae`,
//! `vae_adam`, `train_actor` and `prefetch_batch`, `vae_step` (a
//! pre-training step) and one program per [`StepPlan`] (where the batch
//! comes from, and whether the actor's update overlaps the VAE's). Host inputs are the batch tensors; outputs are the one-value
//! loss tensors and the action.

use std::sync::Arc;

use super::batched_policy::BatchedPolicy;
use super::config::vdfp::{ActorBatch, Conditioning, Predictor, RepresentationKind, VdfpConfig};
use crate::error::Result;
use crate::kernels::conv::{ConvBank, aggregation_view};
use crate::kernels::dense::Activation;
use crate::kernels::elementwise::CopyCols;
use crate::kernels::loss::LogSigmaClip;
use crate::kernels::optim::AdamConfig;
use crate::kernels::rng::RngKey;
use crate::nn::autodiff::Tape;
use crate::nn::graph::{Graph, Op, Program, T, U};
use crate::nn::layers::{Dense, ParamSet, ParamSetBuilder, actor_builder, mlp_builder};
use crate::nn::lstm::{Lstm, LstmActs, lstm_params};

/// Sizes the networks are built for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct VdfpDims {
    pub obs: usize,
    pub act: usize,
    pub window: usize,
    pub batch: usize,
    /// Steps in the replay's ring on the executor ([`super::replay::ring_steps`]).
    pub replay_ring: usize,
    /// Evaluation episodes that step in lockstep ([`BatchedPolicy`]).
    pub eval_rows: usize,
}

impl VdfpDims {
    /// Values per time step of a window: `(s, a)`.
    pub fn features(&self) -> usize {
        self.obs + self.act
    }
}

/// Tensors the host writes before running a program, or reads after.
#[derive(Clone, Copy, Debug)]
pub struct VdfpIo {
    /// `[ring, s + a]`: the replay's steps, written once per stored episode.
    pub replay_steps: T,
    /// `[B]` ring position of each sampled window's first step, and its valid steps.
    pub window_starts: crate::nn::graph::U,
    pub window_lengths: crate::nn::graph::U,
    /// `[B, L * (s + a)]` windows (gathered from `replay_steps`).
    pub windows: T,
    /// `[B, s + a]` conditions `(s_i, a_i)`.
    pub conditions: T,
    /// `[B, s]` the VAE batch's states (the actor's too, unless `actor_batch = "separate"`).
    pub states: T,
    /// `[B, 1]` truncated discounted returns.
    pub returns: T,
    /// Ring positions and valid steps of the next step's batch, which the
    /// prefetching step programs gather and encode (see `VdfpModel::prefetch_batch`).
    pub next_window_starts: crate::nn::graph::U,
    pub next_window_lengths: crate::nn::graph::U,
    /// With `actor_batch = "separate"`: ring positions and valid steps of the
    /// windows whose first states the actor trains on (`train_actor` gathers them).
    pub actor_starts: crate::nn::graph::U,
    pub actor_lengths: crate::nn::graph::U,
    /// `[1, s]` the state to act on, and `[1, a]` the actor's action.
    pub act_state: T,
    pub act_action: T,
    pub loss_return: T,
    pub loss_reconstruction: T,
    pub loss_kl: T,
    pub loss_actor: T,
    /// `[B, 1]` U's predictions in the return-model pass (for diagnostics).
    pub predicted_returns: T,
    /// `[B, a]` the actor's actions in the actor pass (for saturation diagnostics).
    pub actor_actions: T,
}

/// Most return-model updates one submit runs (see `VdfpModel::return_updates`).
pub const RETURN_UPDATES_PER_SUBMIT: usize = 20;

/// Where one return-model update's batch is uploaded.
#[derive(Clone, Copy, Debug)]
pub struct ReturnSlot {
    pub starts: U,
    pub lengths: U,
    pub returns: T,
}

/// The graph, its programs and the parameter sets.
pub struct VdfpModel {
    pub dims: VdfpDims,
    pub graph: Graph,
    pub io: VdfpIo,
    pub return_model: ParamSet,
    /// The CVAE, or the MLP predictor of the `predictor = "mlp"` ablation.
    pub vae: ParamSet,
    pub actor: ParamSet,
    pub act: Program,
    pub eval_act: Option<BatchedPolicy>,
    /// Gathers the sampled windows, their conditions and states from the replay's ring.
    pub gather: Program,
    pub train_return: Program,
    /// Upload slots for the batches of several return-model updates in one
    /// submit (an episode end's): uploads to one tensor all land before the
    /// next submit, so each update of a submit needs a slot of its own.
    pub return_slots: Vec<ReturnSlot>,
    /// `return_updates[k - 1]` runs k return-model updates, update i on
    /// `return_slots[i]`'s batch: its lengths and returns copied to where
    /// `train_return` reads them, its windows gathered, then `train_return`.
    pub return_updates: Vec<Program>,
    /// The predictor's loss and gradients (no optimiser step).
    pub train_vae: Program,
    /// `train_vae` then the predictor's Adam step: a pre-training step.
    pub vae_step: Program,
    pub train_actor: Program,
    /// Gathers the batch named by `io.next_window_*` into buffers of its own
    /// and computes its code `f(window)` (no dropout): the VAE's target for
    /// the next step. f changes only in `train_return` and the windows only
    /// when an episode is stored, so while neither happens the prefetched
    /// code is exactly what the next step would compute itself.
    pub prefetch_batch: Program,
    /// One program per post-pre-training step plan (see [`StepPlan`]).
    steps: Vec<(StepPlan, Program)>,
    /// Counters the RNG ops read; bumped at the start of each program that draws.
    pub rng_counters: [u32; 3],
}

/// Where a step's VAE batch comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BatchSource {
    /// Uploaded and gathered before the step (`vdfp.prefetch_batch = false`).
    Gathered,
    /// Gathered and encoded by the step before (copied in first); the step
    /// prefetches the next batch at its end, where on the CPU twins the
    /// conv bank runs on the core the 64-row dense chain leaves idle.
    Prefetched,
    /// A step whose batch was not prefetched (an episode was stored or f
    /// trained since): it gathers its own batch first and prefetches the
    /// next one at its end, so that it too is one program (one submit on a GPU).
    Cold,
}

/// A VAE-and-actor step: where its batch comes from, and whether the
/// actor's update overlaps the VAE's (`vdfp.overlap_actor_update`: the actor
/// reads the decoder from before this step's VAE update, so the two
/// backward passes, which touch disjoint memory, can run at once) or
/// follows it (the paper's order: the actor trains through the updated decoder).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StepPlan {
    pub batch: BatchSource,
    pub overlap: bool,
}

impl StepPlan {
    pub const ALL: [StepPlan; 6] = [
        StepPlan { batch: BatchSource::Gathered, overlap: false },
        StepPlan { batch: BatchSource::Gathered, overlap: true },
        StepPlan { batch: BatchSource::Prefetched, overlap: false },
        StepPlan { batch: BatchSource::Prefetched, overlap: true },
        StepPlan { batch: BatchSource::Cold, overlap: false },
        StepPlan { batch: BatchSource::Cold, overlap: true },
    ];

    fn name(&self) -> &'static str {
        match (self.batch, self.overlap) {
            (BatchSource::Gathered, false) => "vae_then_actor",
            (BatchSource::Gathered, true) => "vae_and_actor",
            (BatchSource::Prefetched, false) => "vae_then_actor_prefetched",
            (BatchSource::Prefetched, true) => "vae_and_actor_prefetched",
            (BatchSource::Cold, false) => "vae_then_actor_cold",
            (BatchSource::Cold, true) => "vae_and_actor_cold",
        }
    }
}

/// The window encoder before the highway layer.
enum Encoder {
    /// The conv bank (weights, biases and their gradients), max-pooled over time.
    Conv { w: T, b: T, dw: T, db: T, bank: Arc<ConvBank> },
    /// One LSTM layer; its last hidden state.
    Lstm(Lstm),
}

/// Layers of the representation and return model.
struct Representation {
    aggregation: Option<Dense>,
    encoder: Encoder,
    highway: Dense,
    code: Dense,
    u: ReturnHead,
}

/// U: linear `m -> 1` (the paper), or with a ReLU layer before it (its ablation).
struct ReturnHead {
    hidden: Option<Dense>,
    out: Dense,
}

impl VdfpModel {
    pub fn build(dims: VdfpDims, cfg: &VdfpConfig, seed: u32) -> Result<Self> {
        Self::build_with(dims, cfg, seed, true)
    }

    /// With `optimizer` false the training programs stop after the backward
    /// pass (gradients in each set's `grads`, parameters untouched): for
    /// finite-difference checks of the whole model.
    pub fn build_with(dims: VdfpDims, cfg: &VdfpConfig, seed: u32, optimizer: bool) -> Result<Self> {
        let (b, f, s, a) = (dims.batch, dims.features(), dims.obs, dims.act);
        let m = cfg.code_size;
        let z = cfg.latent_size;
        let mut g = Graph::new();

        // ---- parameters ----
        let mut rb = ParamSetBuilder::with_init("return_model", cfg.weight_init);
        let agg_idx = (dims.window > 64).then(|| rb.dense("aggregation", dims.window / 64 * f, f));
        let lstm_idx =
            (cfg.representation == RepresentationKind::Lstm).then(|| lstm_params(&mut rb, "lstm", f, cfg.lstm_hidden));
        let bank = lstm_idx.is_none().then(|| {
            Arc::new(ConvBank {
                heights: cfg.conv_heights.clone(),
                counts: cfg.conv_filters.clone(),
                time: 64.min(dims.window),
                features: f,
            })
        });
        if let Some(bank) = &bank {
            bank.validate()?;
        }
        let conv_idx = bank.map(|bank| {
            let w = rb.param("conv.weight", bank.weights(), cfg.weight_init.conv_weights(&bank));
            let b = rb.param("conv.bias", bank.filters(), cfg.weight_init.conv_bias(&bank));
            (bank, w, b)
        });
        let c = conv_idx.as_ref().map_or(cfg.lstm_hidden, |(bank, _, _)| bank.filters());
        let hw_idx = rb.dense("highway", c, c);
        let code_idx = rb.dense("code", c, m);
        let u_hidden_idx = (cfg.return_hidden > 0).then(|| rb.dense("u_hidden", m, cfg.return_hidden));
        let u_idx = rb.dense("u", if cfg.return_hidden > 0 { cfg.return_hidden } else { m }, 1);
        let return_model = rb.allocate(&mut g, AdamConfig::with_lr(cfg.lr_return as f32));
        let encoder = match (conv_idx, lstm_idx) {
            (Some((bank, wi, bi)), _) => {
                let ((w, dw), (b, db)) = (return_model.param(wi), return_model.param(bi));
                Encoder::Conv { w, b, dw, db, bank }
            }
            (None, Some(li)) => Encoder::Lstm(Lstm::from_set(&return_model, li)),
            (None, None) => unreachable!("one encoder is built"),
        };
        let rep = Representation {
            aggregation: agg_idx.map(|i| return_model.dense(i)),
            encoder,
            highway: return_model.dense(hw_idx),
            code: return_model.dense(code_idx),
            u: ReturnHead { hidden: u_hidden_idx.map(|i| return_model.dense(i)), out: return_model.dense(u_idx) },
        };

        let (enc_w, enc_h, dec_w, dec_h) =
            (cfg.encoder_width, cfg.encoder_hidden, cfg.decoder_width, cfg.decoder_hidden);
        let mlp = cfg.predictor == Predictor::Mlp;
        let mut vb = ParamSetBuilder::with_init(if mlp { "predictor" } else { "vae" }, cfg.weight_init);
        let cvae_idx = (!mlp).then(|| {
            [
                vb.dense("encoder.condition", f, enc_w),
                vb.dense("encoder.code", m, enc_w),
                vb.dense("encoder.hidden", enc_w, enc_h),
                vb.dense("encoder.mu", enc_h, z),
                vb.dense("encoder.log_sigma", enc_h, z),
                vb.dense("decoder.condition", f, dec_w),
                vb.dense("decoder.latent", z, dec_w),
                vb.dense("decoder.hidden", dec_w, dec_h),
                vb.dense("decoder.out", dec_h, m),
            ]
        });
        let predictor_idx = mlp.then(|| {
            let (pb, idx) = mlp_builder("predictor", f, m, &cfg.predictor_hidden, cfg.weight_init);
            vb = pb;
            idx
        });
        let vae = vb.allocate(&mut g, AdamConfig::with_lr(cfg.lr_vae as f32));
        let cvae_layers = cvae_idx.map(|idx| idx.map(|i| vae.dense(i)));
        let predictor_layers: Option<Vec<Dense>> = predictor_idx.map(|idx| vae.dense_layers(&idx));

        let (ab, actor_idx) = actor_builder("actor", s, a, &cfg.actor_hidden, cfg.weight_init);
        let actor = ab.allocate(&mut g, AdamConfig::with_lr(cfg.lr_actor as f32));
        let actor_layers: Vec<Dense> = actor.dense_layers(&actor_idx);

        // ---- inputs and outputs ----
        let io = VdfpIo {
            replay_steps: g.tensor("replay.steps", dims.replay_ring * f),
            window_starts: g.u32_tensor(b),
            window_lengths: g.u32_tensor(b),
            windows: g.tensor("in.windows", b * dims.window * f),
            conditions: g.tensor("in.conditions", b * f),
            states: g.tensor("in.states", b * s),
            returns: g.tensor("in.returns", b),
            next_window_starts: g.u32_tensor(b),
            next_window_lengths: g.u32_tensor(b),
            actor_starts: g.u32_tensor(b),
            actor_lengths: g.u32_tensor(b),
            act_state: g.tensor("in.act_state", s),
            act_action: g.tensor("out.act_action", a),
            loss_return: g.tensor("out.loss_return", 1),
            loss_reconstruction: g.tensor("out.loss_reconstruction", 1),
            loss_kl: g.tensor("out.loss_kl", 1),
            loss_actor: g.tensor("out.loss_actor", 1),
            predicted_returns: g.tensor("out.predicted_returns", b),
            actor_actions: g.tensor("out.actor_actions", b * a),
        };
        let mut gather = Program::new("gather");
        let shape = crate::kernels::replay::GatherShape {
            batch: b,
            window: dims.window,
            features: f,
            obs: s,
            ring: dims.replay_ring,
        };
        gather.push(Op::GatherWindows {
            steps: io.replay_steps,
            starts: io.window_starts,
            lengths: io.window_lengths,
            windows: io.windows,
            conditions: io.conditions,
            states: io.states,
            shape,
        });
        let rng_counters = [g.counter(), g.counter(), g.counter()];
        let dropout_key = RngKey { seed, stream: 1, counter_slot: rng_counters[0] };
        let vae_noise_key = RngKey { seed, stream: 2, counter_slot: rng_counters[1] };
        let gen_noise_key = RngKey { seed, stream: 3, counter_slot: rng_counters[2] };
        let clip = LogSigmaClip { lo: cfg.log_sigma_min as f32, hi: cfg.log_sigma_max as f32 };

        // ---- train_return: U(f(window)) on MSE to the windows' truncated returns ----
        let dropout = cfg.dropout.then_some((cfg.dropout_rate as f32, dropout_key)).filter(|d| d.0 > 0.0);
        let mut t = Tape::new(&mut g, "train_return");
        if dropout.is_some() {
            t.constant(Op::CounterIncrement { slot: dropout_key.counter_slot });
        }
        let code = t.new_tensor("code", b * m);
        represent(&mut t, &rep, io.windows, io.window_lengths, code, dims, dropout)?;
        predict_return(&mut t, &rep.u, code, io.predicted_returns, b);
        t.mse_loss(io.predicted_returns, io.returns, io.loss_return, 1.0);
        t.backward(io.loss_return, &[&return_model]);
        if optimizer {
            return_model.adam_step(t.program());
        }
        let train_return = t.finish();

        // ---- train_vae: the CVAE (or the MLP predictor) on (s, a) -> m = f(window), no gradient into f ----
        // A head gives the target code m (computed here, or copied from the
        // prefetch), and a body trains on it.
        let target_code = g.tensor("vae.target_code", b * m);
        let mut t = Tape::new(&mut g, "vae_head");
        if cvae_layers.is_some() {
            t.constant(Op::CounterIncrement { slot: vae_noise_key.counter_slot });
        }
        let mut prefetched_head = t.program().clone();
        represent(&mut t, &rep, io.windows, io.window_lengths, target_code, dims, None)?;
        let vae_head = t.finish();
        let next_windows = g.tensor("next.windows", b * dims.window * f);
        let next_conditions = g.tensor("next.conditions", b * f);
        let next_states = g.tensor("next.states", b * s);
        let next_code = g.tensor("next.code", b * m);
        for (src, dst) in [(next_conditions, io.conditions), (next_states, io.states), (next_code, target_code)] {
            prefetched_head.push(Op::CopyCols { src, dst, shape: CopyCols::all(src.len) });
        }
        let mut t = Tape::new(&mut g, "prefetch_batch");
        t.constant(Op::GatherWindows {
            steps: io.replay_steps,
            starts: io.next_window_starts,
            lengths: io.next_window_lengths,
            windows: next_windows,
            conditions: next_conditions,
            states: next_states,
            shape,
        });
        represent(&mut t, &rep, next_windows, io.next_window_lengths, next_code, dims, None)?;
        let prefetch_batch = t.finish();

        let mut t = Tape::new(&mut g, "vae_body");
        let mut decoder_layers = None;
        if let Some(layers) = &predictor_layers {
            let predicted = t.mlp("predictor", layers, io.conditions, b, Activation::Identity);
            t.mse_loss(predicted, target_code, io.loss_reconstruction, 1.0);
            t.backward(io.loss_reconstruction, &[&vae]);
        }
        if let Some([e_cond, e_code, e_hidden, e_mu, e_ls, d_cond, d_latent, d_hidden, d_out]) = cvae_layers {
            let decoder = [d_cond, d_latent, d_hidden, d_out];
            decoder_layers = Some(decoder);
            // Encoder q(z | s, a, m).
            let e_a = t.dense("enc_a", &e_cond, io.conditions, b, Activation::Identity);
            let e_b = t.dense("enc_b", &e_code, target_code, b, Activation::Identity);
            let e_h1 = condition(&mut t, cfg.conditioning, "enc_h1", e_a, e_b);
            let e_h2 = t.dense("enc_h2", &e_hidden, e_h1, b, Activation::Relu);
            // log sigma before mu: the derived pass then writes mu's input gradient first, as it always has.
            let log_sigma = t.dense("log_sigma", &e_ls, e_h2, b, Activation::Identity);
            let mu = t.dense("mu", &e_mu, e_h2, b, Activation::Identity);
            t.kl_normal(mu, log_sigma, io.loss_kl, b, clip, cfg.kl_weight as f32);
            // Decoder p(m | s, a, z) on a reparameterised sample.
            let latent = t.reparam("z", mu, log_sigma, cfg.train_noise_clip as f32, clip, vae_noise_key);
            let decoded = decode(&mut t, "vae", decoder, io.conditions, latent, b, cfg.conditioning);
            t.mse_loss(decoded, target_code, io.loss_reconstruction, 1.0);
            t.backward_sum(&[io.loss_reconstruction, io.loss_kl], &[&vae]);
        }
        let vae_body = t.finish();

        let mut vae_adam = Program::new("vae_adam");
        if optimizer {
            // The decoder's part first and on its own: the actor's update
            // reads the decoder only, so it need not wait for the encoder's.
            match cvae_idx {
                Some(idx) => vae.adam_step_in_parts(&mut vae_adam, &[idx[5].first_param()]),
                None => vae.adam_step(&mut vae_adam),
            }
        }

        // ---- act: the deterministic action ----
        let mut t = Tape::new(&mut g, "act");
        let action = t.mlp("pi", &actor_layers, io.act_state, 1, Activation::Tanh);
        t.constant(Op::CopyCols { src: action, dst: io.act_action, shape: CopyCols::all(a) });
        let act = t.finish();

        // ---- train_actor: maximise U of the future the predictor expects after (s, pi(s)) ----
        let mut t = Tape::new(&mut g, "train_actor");
        t.constant(Op::CounterIncrement { slot: gen_noise_key.counter_slot });
        // The states the actor trains on: the VAE batch's, or the first
        // steps of windows of its own (a one-step gather of those windows).
        let actor_states = match cfg.actor_batch {
            ActorBatch::Shared => io.states,
            ActorBatch::Separate => {
                let states = t.new_tensor("states", b * s);
                let (first_steps, conditions) =
                    (t.new_tensor("first_steps", b * f), t.new_tensor("first_conditions", b * f));
                t.constant(Op::GatherWindows {
                    steps: io.replay_steps,
                    starts: io.actor_starts,
                    lengths: io.actor_lengths,
                    windows: first_steps,
                    conditions,
                    states,
                    shape: crate::kernels::replay::GatherShape { window: 1, ..shape },
                });
                states
            }
        };
        let pi = t.mlp("pi", &actor_layers, actor_states, b, Activation::Tanh);
        t.constant(Op::CopyCols { src: pi, dst: io.actor_actions, shape: CopyCols::all(b * a) });
        let cond_pi = t.concat("condition", &[(actor_states, s), (pi, a)], b);
        let future = match (&predictor_layers, decoder_layers) {
            (Some(layers), _) => t.mlp("predictor", layers, cond_pi, b, Activation::Identity),
            (None, Some(decoder)) => {
                // Generative noise: z = clip(N(0, 1), -c, c), the reparameterised sample at mu = 0, sigma = 1.
                let (zeros, gen_z, gen_eps) =
                    (t.new_tensor("zeros", b * z), t.new_tensor("z", b * z), t.new_tensor("eps", b * z));
                t.constant(Op::ReparamForward {
                    mu: zeros,
                    log_sigma: zeros,
                    z: gen_z,
                    eps: gen_eps,
                    noise_clip: cfg.generative_noise_clip as f32,
                    clip,
                    key: gen_noise_key,
                });
                decode(&mut t, "actor", decoder, cond_pi, gen_z, b, cfg.conditioning)
            }
            (None, None) => unreachable!("one predictor is built"),
        };
        let u_pred = t.new_tensor("u", b);
        predict_return(&mut t, &rep.u, future, u_pred, b);
        t.sum_all(u_pred, io.loss_actor, -1.0 / b as f32);
        t.backward(io.loss_actor, &[&actor]);
        if optimizer {
            actor.adam_step(t.program());
        }
        let train_actor = t.finish();

        let train_vae = Program::concat("train_vae", &[&vae_head, &vae_body]);
        let train_vae_prefetched = Program::concat("train_vae_prefetched", &[&prefetched_head, &vae_body]);
        let steps = StepPlan::ALL
            .iter()
            .map(|&plan| {
                let (vae, tail): (&Program, &[&Program]) = match plan.batch {
                    BatchSource::Gathered => (&train_vae, &[]),
                    BatchSource::Prefetched => (&train_vae_prefetched, &[&prefetch_batch]),
                    BatchSource::Cold => (&train_vae, &[&prefetch_batch]),
                };
                let head: &[&Program] = if plan.batch == BatchSource::Cold { &[&gather] } else { &[] };
                let updates: [&Program; 3] =
                    if plan.overlap { [vae, &train_actor, &vae_adam] } else { [vae, &vae_adam, &train_actor] };
                let parts: Vec<&Program> = head.iter().copied().chain(updates).chain(tail.iter().copied()).collect();
                (plan, Program::concat(plan.name(), &parts))
            })
            .collect();
        let vae_step = Program::concat("vae_step", &[&train_vae, &vae_adam]);
        let return_slots: Vec<ReturnSlot> = (0..RETURN_UPDATES_PER_SUBMIT)
            .map(|i| ReturnSlot {
                starts: g.u32_tensor(b),
                lengths: g.u32_tensor(b),
                returns: g.tensor(format!("in.return_slot{i}.returns"), b),
            })
            .collect();
        let slot_update = |slot: &ReturnSlot| {
            let mut p = Program::new("return update on a slot");
            p.push(Op::CopyU32 { src: slot.lengths, dst: io.window_lengths });
            p.push(Op::CopyCols { src: slot.returns, dst: io.returns, shape: CopyCols::all(b) });
            p.push(Op::GatherWindows {
                steps: io.replay_steps,
                starts: slot.starts,
                lengths: slot.lengths,
                windows: io.windows,
                conditions: io.conditions,
                states: io.states,
                shape,
            });
            Program::concat("return update on a slot", &[&p, &train_return])
        };
        let slot_updates: Vec<Program> = return_slots.iter().map(slot_update).collect();
        let return_updates = (1..=RETURN_UPDATES_PER_SUBMIT)
            .map(|k| Program::concat("return_updates", &slot_updates[..k].iter().collect::<Vec<_>>()))
            .collect();
        let eval_act = BatchedPolicy::mlp(&mut g, &actor_layers, s, dims.eval_rows);
        Ok(VdfpModel {
            dims,
            graph: g,
            io,
            return_model,
            vae,
            actor,
            act,
            eval_act,
            gather,
            train_return,
            return_slots,
            return_updates,
            train_vae,
            vae_step,
            train_actor,
            prefetch_batch,
            steps,
            rng_counters,
        })
    }

    /// The program of a VAE-and-actor step.
    pub fn step(&self, plan: StepPlan) -> &Program {
        &self.steps.iter().find(|(p, _)| *p == plan).expect("every plan is built").1
    }

    /// Every parameter set.
    pub fn param_sets(&self) -> [&ParamSet; 3] {
        [&self.return_model, &self.vae, &self.actor]
    }
}

/// The representation f: a batch of windows (each `lengths[b]` valid
/// steps, zero padding after) to its code `[batch, m]` in `code`: the
/// aggregation layer where the window is longer than 64, the conv bank
/// max-pooled over time (or the LSTM's last valid hidden state), the
/// highway layer, dropout where given, and the code layer.
fn represent(
    t: &mut Tape,
    rep: &Representation,
    windows: T,
    lengths: crate::nn::graph::U,
    code: T,
    dims: VdfpDims,
    dropout: Option<(f32, RngKey)>,
) -> Result<()> {
    let (b, f) = (dims.batch, dims.features());
    let x = match rep.aggregation {
        Some(agg) => {
            let (rows, _) = aggregation_view(b, dims.window, f)?;
            t.dense("aggregated", &agg, windows, rows, Activation::Relu)
        }
        None => windows,
    };
    let encoded = match &rep.encoder {
        Encoder::Conv { w, b: bias, dw, db, bank } => {
            let y = t.new_tensor("conv_out", b * bank.filters());
            t.conv(bank, (*w, *bias), (*dw, *db), x, y, b);
            y
        }
        Encoder::Lstm(l) => {
            let out = t.new_tensor("lstm_out", b * l.hidden);
            let steps = 64.min(dims.window);
            let acts = LstmActs::with_lengths(t.graph(), "lstm", l, b, steps, dims.window, lengths, out);
            t.lstm(l, &acts, x, out);
            out
        }
    };
    let h = t.dense("highway_h", &rep.highway, encoded, b, Activation::Identity);
    let mut y = t.highway("highway_y", h, encoded);
    if let Some((rate, key)) = dropout {
        y = t.dropout("dropped", y, rate, key);
    }
    t.dense_into(&rep.code, y, code, b, Activation::Identity);
    Ok(())
}

/// U: the predicted return of a code, into `u`.
fn predict_return(t: &mut Tape, head: &ReturnHead, code: T, u: T, b: usize) {
    let x = match head.hidden {
        Some(hidden) => t.dense("u_hidden", &hidden, code, b, Activation::Relu),
        None => code,
    };
    t.dense_into(&head.out, x, u, b, Activation::Identity);
}

/// The decoder `out = W_out relu(W_h (cond branch (x) latent branch))`, `(x)` the conditioning.
fn decode(
    t: &mut Tape,
    prefix: &str,
    [cond_l, latent_l, hidden_l, out_l]: [Dense; 4],
    cond: T,
    z: T,
    b: usize,
    conditioning: Conditioning,
) -> T {
    let a = t.dense(&format!("{prefix}.dec_a"), &cond_l, cond, b, Activation::Identity);
    let zb = t.dense(&format!("{prefix}.dec_b"), &latent_l, z, b, Activation::Identity);
    let h1 = condition(t, conditioning, &format!("{prefix}.dec_h1"), a, zb);
    let h2 = t.dense(&format!("{prefix}.dec_h2"), &hidden_l, h1, b, Activation::Relu);
    t.dense(&format!("{prefix}.dec_out"), &out_l, h2, b, Activation::Identity)
}

/// Combines the condition branch `a` with the stream branch `b` (see [`Conditioning`]).
fn condition(t: &mut Tape, conditioning: Conditioning, name: &str, a: T, b: T) -> T {
    match conditioning {
        Conditioning::Pairwise => t.pairwise(name, a, b),
        // relu(a + b): the two affine maps of a concatenated input, then ReLU.
        Conditioning::Concat => t.add_relu(name, a, b),
    }
}
