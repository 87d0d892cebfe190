//! VDFP's networks as graph programs (the paper's Table "VDFP critic" and the
//! open details in `shared/notes/reference.md`):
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
//! `vae_adam` and `train_actor`, and the concatenations a step runs
//! (`vae_step`, `vae_then_actor`, `vae_and_actor`, and their `_prefetched`
//! forms, which train on a batch `prefetch_batch` gathered and encoded in
//! the step before, and `_cold` forms, which gather their own batch
//! first). Host inputs are the batch tensors; outputs are the one-value
//! loss tensors and the action.

use std::sync::Arc;

use super::vdfp_config::{ActorBatch, Conditioning, Predictor, RepresentationKind, VdfpConfig};
use crate::error::Result;
use crate::kernels::conv::{ConvBank, aggregation_view};
use crate::kernels::dense::Activation;
use crate::kernels::elementwise::{Cols, CopyCols};
use crate::kernels::loss::LogSigmaClip;
use crate::kernels::optim::AdamConfig;
use crate::kernels::rng::RngKey;
use crate::nn::graph::{Graph, Op, Program, T};
use crate::nn::layers::{
    Dense, MlpPass, ParamSet, ParamSetBuilder, actor_backward, actor_builder, actor_forward, mlp_builder,
};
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
    /// Gathers the sampled windows, their conditions and states from the replay's ring.
    pub gather: Program,
    pub train_return: Program,
    /// The predictor's loss and gradients (no optimiser step).
    pub train_vae: Program,
    /// `train_vae` then the predictor's Adam step: a pre-training step.
    pub vae_step: Program,
    pub train_actor: Program,
    /// `train_vae`, `vae_adam`, `train_actor` as one program: the paper's
    /// step, in which the actor trains through the updated decoder (the
    /// CPU twins still overlap what does not depend on that).
    pub vae_then_actor: Program,
    /// `train_vae`, `train_actor`, `vae_adam` as one program
    /// (`overlap_actor_update`): the actor reads the decoder from before
    /// this step's `vae_adam`, so the two backward passes, which touch
    /// disjoint memory, can run at once.
    pub vae_and_actor: Program,
    /// Gathers the batch named by `io.next_window_*` into buffers of its own
    /// and computes its code `f(window)` (no dropout): the VAE's target for
    /// the next step. f changes only in `train_return` and the windows only
    /// when an episode is stored, so while neither happens the prefetched
    /// code is exactly what the next step would compute itself.
    pub prefetch_batch: Program,
    /// `vae_then_actor` / `vae_and_actor` on the prefetched batch (copied in
    /// first), with `prefetch_batch` for the step after appended: on the CPU
    /// twins its conv bank runs on the core the 64-row dense chain leaves idle.
    pub vae_then_actor_prefetched: Program,
    pub vae_and_actor_prefetched: Program,
    /// A step whose batch was not prefetched (an episode was stored or f
    /// trained since): `gather`, `vae_then_actor` / `vae_and_actor` on it,
    /// and `prefetch_batch` for the step after, so that it too is one
    /// program (one submit on a GPU).
    pub vae_then_actor_cold: Program,
    pub vae_and_actor_cold: Program,
    /// Counters the RNG ops read; bumped at the start of each program that draws.
    pub rng_counters: [u32; 3],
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

/// Activations of one pass through U.
struct ReturnActs {
    h: Option<(T, T, T)>, // (hidden output, its dz scratch, its gradient)
    u: T,
}

impl ReturnHead {
    fn acts(&self, g: &mut Graph, prefix: &str, b: usize, u: T) -> ReturnActs {
        ReturnActs {
            h: self.hidden.map(|l| {
                (
                    g.tensor(format!("{prefix}.u_h"), b * l.outputs),
                    g.tensor(format!("{prefix}.u_dz"), b * l.outputs),
                    g.tensor(format!("{prefix}.u_dh"), b * l.outputs),
                )
            }),
            u,
        }
    }

    fn forward(&self, p: &mut Program, x: T, acts: &ReturnActs, b: usize) {
        let mut input = x;
        if let (Some(l), Some((h, _, _))) = (self.hidden, acts.h) {
            l.forward(p, x, h, b, Activation::Relu);
            input = h;
        }
        self.out.forward(p, input, acts.u, b, Activation::Identity);
    }

    /// Backward from `du`; `param_grads` writes U's gradients; `dx` gets the input gradient.
    #[allow(clippy::too_many_arguments)]
    fn backward(&self, p: &mut Program, x: T, acts: &ReturnActs, du: T, b: usize, param_grads: bool, dx: T) {
        match (self.hidden, acts.h) {
            (Some(l), Some((h, dz, dh))) => {
                self.out.backward(
                    p,
                    h,
                    acts.u,
                    du,
                    None,
                    b,
                    Activation::Identity,
                    param_grads,
                    false,
                    Some((dh, false)),
                );
                l.backward(p, x, h, dh, Some(dz), b, Activation::Relu, param_grads, false, Some((dx, false)));
            }
            _ => self.out.backward(
                p,
                x,
                acts.u,
                du,
                None,
                b,
                Activation::Identity,
                param_grads,
                false,
                Some((dx, false)),
            ),
        }
    }
}

/// Activations of one representation pass (shared by the return and VAE programs).
struct RepActs {
    /// The LSTM's per-step states (its last hidden state is `conv_out`).
    lstm: Option<LstmActs>,
    aggregated: Option<T>,
    agg_dz: Option<T>,
    d_aggregated: Option<T>,
    conv_out: T,
    argmax: crate::nn::graph::U,
    highway_h: T,
    highway_y: T,
    dropped: T,
    code: T,
    d_code: T,
    d_dropped: T,
    d_highway_y: T,
    d_highway_h: T,
    d_conv_out: T,
}

impl RepActs {
    /// `c` values per window out of the encoder, `m` out of the code layer.
    /// `lengths`: the valid steps of each of the batch's windows (the LSTM stops at them).
    fn new(
        g: &mut Graph,
        prefix: &str,
        rep: &Representation,
        dims: VdfpDims,
        (c, m): (usize, usize),
        lengths: crate::nn::graph::U,
    ) -> Self {
        let (b, f) = (dims.batch, dims.features());
        let conv_out = g.tensor(format!("{prefix}.conv_out"), b * c);
        let lstm = match &rep.encoder {
            Encoder::Lstm(l) => {
                let steps = 64.min(dims.window);
                Some(LstmActs::with_lengths(g, &format!("{prefix}.lstm"), l, b, steps, dims.window, lengths, conv_out))
            }
            Encoder::Conv { .. } => None,
        };
        let argmax = g.u32_tensor(b * c);
        let mut t = |name: &str, len: usize| g.tensor(format!("{prefix}.{name}"), len);
        RepActs {
            lstm,
            aggregated: rep.aggregation.map(|_| t("aggregated", b * 64 * f)),
            agg_dz: rep.aggregation.map(|_| t("aggregated_dz", b * 64 * f)),
            d_aggregated: rep.aggregation.map(|_| t("d_aggregated", b * 64 * f)),
            conv_out,
            argmax,
            highway_h: t("highway_h", b * c),
            highway_y: t("highway_y", b * c),
            dropped: t("dropped", b * c),
            code: t("code", b * m),
            d_code: t("d_code", b * m),
            d_dropped: t("d_dropped", b * c),
            d_highway_y: t("d_highway_y", b * c),
            d_highway_h: t("d_highway_h", b * c),
            d_conv_out: t("d_conv_out", b * c),
        }
    }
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

        // ---- representation activations: this step's, and the prefetched next batch's ----
        let acts = RepActs::new(&mut g, "rep", &rep, dims, (c, m), io.window_lengths);
        let next_acts = RepActs::new(&mut g, "next_rep", &rep, dims, (c, m), io.next_window_lengths);
        let du = g.tensor("ret.du", b);
        let ret_acts = rep.u.acts(&mut g, "ret", b, io.predicted_returns);

        // ---- train_return: f and U on MSE to the truncated returns ----
        let dropout_rate = if cfg.dropout { cfg.dropout_rate as f32 } else { 0.0 };
        let mut train_return = Program::new("train_return");
        if dropout_rate > 0.0 {
            train_return.push(Op::CounterIncrement { slot: dropout_key.counter_slot });
        }
        rep_forward(
            &mut train_return,
            &rep,
            &acts,
            io.windows,
            dims,
            (dropout_rate > 0.0).then_some((dropout_rate, dropout_key)),
        )?;
        rep.u.forward(&mut train_return, acts.code, &ret_acts, b);
        train_return.push(Op::MseLoss {
            pred: io.predicted_returns,
            target: io.returns,
            grad: du,
            loss: io.loss_return,
            weight: 1.0,
        });
        rep.u.backward(&mut train_return, acts.code, &ret_acts, du, b, true, acts.d_code);
        let code_input = if dropout_rate > 0.0 { acts.dropped } else { acts.highway_y };
        rep.code.backward(
            &mut train_return,
            code_input,
            acts.code,
            acts.d_code,
            None,
            b,
            Activation::Identity,
            true,
            false,
            Some((acts.d_dropped, false)),
        );
        let d_highway_y = if dropout_rate > 0.0 {
            // Dropout's backward is the same mask (same key and counter) on the gradient.
            train_return.push(Op::Dropout {
                x: acts.d_dropped,
                out: acts.d_highway_y,
                rate: dropout_rate,
                key: dropout_key,
            });
            acts.d_highway_y
        } else {
            acts.d_dropped
        };
        train_return.push(Op::HighwayBackward {
            h: acts.highway_h,
            x: acts.conv_out,
            dy: d_highway_y,
            dh: acts.d_highway_h,
            dx: acts.d_conv_out,
        });
        rep.highway.backward(
            &mut train_return,
            acts.conv_out,
            acts.highway_h,
            acts.d_highway_h,
            None,
            b,
            Activation::Identity,
            true,
            false,
            Some((acts.d_conv_out, true)),
        );
        let conv_in = acts.aggregated.unwrap_or(io.windows);
        let d_conv_in = acts.d_aggregated;
        match (&rep.encoder, &acts.lstm) {
            (Encoder::Conv { w, dw, db, bank, .. }, _) => {
                train_return.push(Op::ConvBackwardFilter {
                    bank: bank.clone(),
                    x: conv_in,
                    y: acts.conv_out,
                    dy: acts.d_conv_out,
                    argmax: acts.argmax,
                    dw: *dw,
                    dbias: *db,
                    batch: b,
                });
                if let Some(dx) = d_conv_in {
                    train_return.push(Op::ConvBackwardInput {
                        bank: bank.clone(),
                        w: *w,
                        y: acts.conv_out,
                        dy: acts.d_conv_out,
                        argmax: acts.argmax,
                        dx,
                        batch: b,
                    });
                }
            }
            (Encoder::Lstm(l), Some(la)) => la.backward(&mut train_return, l, conv_in, acts.d_conv_out, d_conv_in),
            (Encoder::Lstm(_), None) => unreachable!("LSTM activations are built with the LSTM"),
        }
        if let (Some(agg), Some(aggregated), Some(agg_dz), Some(d_aggregated)) =
            (rep.aggregation, acts.aggregated, acts.agg_dz, acts.d_aggregated)
        {
            let (rows, _) = aggregation_view(b, dims.window, f)?;
            agg.backward(
                &mut train_return,
                io.windows,
                aggregated,
                d_aggregated,
                Some(agg_dz),
                rows,
                Activation::Relu,
                true,
                false,
                None,
            );
        }
        if optimizer {
            return_model.adam_step(&mut train_return);
        }

        // ---- train_vae: the CVAE (or the MLP predictor) on (s, a) -> m = f(window), no gradient into f ----
        // Built as a head that provides the code m (computed here, or copied
        // from the prefetch) and a body that trains on it.
        let mut vae_head = Program::new("vae_head");
        if cvae_layers.is_some() {
            vae_head.push(Op::CounterIncrement { slot: vae_noise_key.counter_slot });
        }
        let mut prefetched_head = vae_head.clone();
        rep_forward(&mut vae_head, &rep, &acts, io.windows, dims, None)?;
        let next_windows = g.tensor("next.windows", b * dims.window * f);
        let next_conditions = g.tensor("next.conditions", b * f);
        let next_states = g.tensor("next.states", b * s);
        for (src, dst) in [(next_conditions, io.conditions), (next_states, io.states), (next_acts.code, acts.code)] {
            prefetched_head.push(Op::CopyCols { src, dst, shape: CopyCols::all(src.len) });
        }
        let mut prefetch_batch = Program::new("prefetch_batch");
        prefetch_batch.push(Op::GatherWindows {
            steps: io.replay_steps,
            starts: io.next_window_starts,
            lengths: io.next_window_lengths,
            windows: next_windows,
            conditions: next_conditions,
            states: next_states,
            shape,
        });
        rep_forward(&mut prefetch_batch, &rep, &next_acts, next_windows, dims, None)?;
        let mut vae_body = Program::new("vae_body");
        let mut decoder_layers = None;
        if let Some(layers) = &predictor_layers {
            let pass = MlpPass::new(&mut g, "predictor", layers, b);
            pass.forward(&mut vae_body, layers, io.conditions, b, Activation::Identity);
            vae_body.push(Op::MseLoss {
                pred: pass.out(),
                target: acts.code,
                grad: pass.dout(),
                loss: io.loss_reconstruction,
                weight: 1.0,
            });
            pass.backward(&mut vae_body, layers, io.conditions, b, Activation::Identity, true, None);
        }
        if let Some([e_cond, e_code, e_hidden, e_mu, e_ls, d_cond, d_latent, d_hidden, d_out]) = cvae_layers {
            decoder_layers = Some([d_cond, d_latent, d_hidden, d_out]);
            let vt = |g: &mut Graph, name: &str, len: usize| g.tensor(format!("vae.{name}"), len);
            let e_a = vt(&mut g, "enc_a", b * enc_w);
            let e_b = vt(&mut g, "enc_b", b * enc_w);
            let e_h1 = vt(&mut g, "enc_h1", b * enc_w);
            let e_h2 = vt(&mut g, "enc_h2", b * enc_h);
            let mu = vt(&mut g, "mu", b * z);
            let ls = vt(&mut g, "log_sigma", b * z);
            let latent = vt(&mut g, "z", b * z);
            let eps = vt(&mut g, "eps", b * z);
            let dvae = DecoderActs::new(&mut g, "vae", b, dec_w, dec_h, m);
            let d_e_a = vt(&mut g, "d_enc_a", b * enc_w);
            let d_e_b = vt(&mut g, "d_enc_b", b * enc_w);
            let d_e_h1 = vt(&mut g, "d_enc_h1", b * enc_w);
            let d_e_h2 = vt(&mut g, "d_enc_h2", b * enc_h);
            let e_h2_dz = vt(&mut g, "enc_h2_dz", b * enc_h);
            let d_mu = vt(&mut g, "d_mu", b * z);
            let d_ls = vt(&mut g, "d_log_sigma", b * z);
            let grad_latent = vt(&mut g, "d_z", b * z);

            let code = acts.code;
            e_cond.forward(&mut vae_body, io.conditions, e_a, b, Activation::Identity);
            e_code.forward(&mut vae_body, code, e_b, b, Activation::Identity);
            condition_forward(&mut vae_body, cfg.conditioning, e_a, e_b, e_h1);
            e_hidden.forward(&mut vae_body, e_h1, e_h2, b, Activation::Relu);
            e_mu.forward(&mut vae_body, e_h2, mu, b, Activation::Identity);
            e_ls.forward(&mut vae_body, e_h2, ls, b, Activation::Identity);
            vae_body.push(Op::KlNormal {
                mu,
                log_sigma: ls,
                dmu: d_mu,
                dlog_sigma: d_ls,
                loss: io.loss_kl,
                rows: b,
                clip,
                weight: cfg.kl_weight as f32,
            });
            vae_body.push(Op::ReparamForward {
                mu,
                log_sigma: ls,
                z: latent,
                eps,
                noise_clip: cfg.train_noise_clip as f32,
                clip,
                key: vae_noise_key,
            });
            decoder_forward(
                &mut vae_body,
                [d_cond, d_latent, d_hidden, d_out],
                &dvae,
                io.conditions,
                latent,
                b,
                cfg.conditioning,
            );
            vae_body.push(Op::MseLoss {
                pred: dvae.out,
                target: code,
                grad: dvae.d_out,
                loss: io.loss_reconstruction,
                weight: 1.0,
            });
            decoder_backward(
                &mut vae_body,
                [d_cond, d_latent, d_hidden, d_out],
                &dvae,
                io.conditions,
                latent,
                b,
                cfg.conditioning,
                true,
                None,
                Some(grad_latent),
            );
            vae_body.push(Op::ReparamBackward {
                log_sigma: ls,
                eps,
                dz: grad_latent,
                dmu: d_mu,
                dlog_sigma: d_ls,
                clip,
                accumulate: true,
            });
            e_mu.backward(
                &mut vae_body,
                e_h2,
                mu,
                d_mu,
                None,
                b,
                Activation::Identity,
                true,
                false,
                Some((d_e_h2, false)),
            );
            e_ls.backward(
                &mut vae_body,
                e_h2,
                ls,
                d_ls,
                None,
                b,
                Activation::Identity,
                true,
                false,
                Some((d_e_h2, true)),
            );
            e_hidden.backward(
                &mut vae_body,
                e_h1,
                e_h2,
                d_e_h2,
                Some(e_h2_dz),
                b,
                Activation::Relu,
                true,
                false,
                Some((d_e_h1, false)),
            );
            condition_backward(&mut vae_body, cfg.conditioning, [e_a, e_b, e_h1], d_e_h1, d_e_a, d_e_b, b * enc_w);
            e_cond.backward(&mut vae_body, io.conditions, e_a, d_e_a, None, b, Activation::Identity, true, false, None);
            e_code.backward(&mut vae_body, code, e_b, d_e_b, None, b, Activation::Identity, true, false, None);
        }

        let mut vae_adam = Program::new("vae_adam");
        if optimizer {
            // The decoder's part first and on its own: the actor's update
            // reads the decoder only, so it need not wait for the encoder's.
            match cvae_idx {
                Some(idx) => vae.adam_step_in_parts(&mut vae_adam, &[idx[5].first_param()]),
                None => vae.adam_step(&mut vae_adam),
            }
        }

        // ---- actor programs ----
        let actor_acts: Vec<T> =
            actor_layers.iter().enumerate().map(|(i, l)| g.tensor(format!("actor.h{i}"), b * l.outputs)).collect();
        let actor_dz: Vec<T> =
            actor_layers.iter().enumerate().map(|(i, l)| g.tensor(format!("actor.dz{i}"), b * l.outputs)).collect();
        let actor_d: Vec<T> =
            actor_layers.iter().enumerate().map(|(i, l)| g.tensor(format!("actor.d{i}"), b * l.outputs)).collect();
        let one_acts: Vec<T> =
            actor_layers.iter().enumerate().map(|(i, l)| g.tensor(format!("act.h{i}"), l.outputs)).collect();
        let cond_pi = g.tensor("actor.condition", b * f);
        let d_cond_pi = g.tensor("actor.d_condition", b * f);
        let zeros_z = g.tensor("actor.zeros", b * z);
        let gen_z = g.tensor("actor.z", b * z);
        let gen_eps = g.tensor("actor.eps", b * z);
        let dact = DecoderActs::new(&mut g, "actor_decoder", b, dec_w, dec_h, m);
        let u_pred = g.tensor("actor.u", b);
        let d_u_pred = g.tensor("actor.du", b);

        let mut act = Program::new("act");
        actor_forward(&mut act, &actor_layers, io.act_state, &one_acts, 1);
        act.push(Op::CopyCols { src: *one_acts.last().unwrap(), dst: io.act_action, shape: CopyCols::all(a) });

        let mut train_actor = Program::new("train_actor");
        train_actor.push(Op::CounterIncrement { slot: gen_noise_key.counter_slot });
        // The states the actor trains on: the VAE batch's, or the first
        // steps of windows of its own (a one-step gather of those windows).
        let actor_states = match cfg.actor_batch {
            ActorBatch::Shared => io.states,
            ActorBatch::Separate => {
                let states = g.tensor("actor.states", b * s);
                let first_steps = g.tensor("actor.first_steps", b * f);
                let conditions = g.tensor("actor.first_conditions", b * f);
                let first_step = crate::kernels::replay::GatherShape { window: 1, ..shape };
                train_actor.push(Op::GatherWindows {
                    steps: io.replay_steps,
                    starts: io.actor_starts,
                    lengths: io.actor_lengths,
                    windows: first_steps,
                    conditions,
                    states,
                    shape: first_step,
                });
                states
            }
        };
        actor_forward(&mut train_actor, &actor_layers, actor_states, &actor_acts, b);
        let pi = *actor_acts.last().unwrap();
        train_actor.push(Op::CopyCols {
            src: pi,
            dst: io.actor_actions,
            shape: CopyCols {
                rows: b,
                cols: a,
                src: Cols { stride: a, offset: 0 },
                dst: Cols { stride: a, offset: 0 },
                accumulate: false,
            },
        });
        train_actor.push(Op::CopyCols {
            src: actor_states,
            dst: cond_pi,
            shape: CopyCols {
                rows: b,
                cols: s,
                src: Cols { stride: s, offset: 0 },
                dst: Cols { stride: f, offset: 0 },
                accumulate: false,
            },
        });
        train_actor.push(Op::CopyCols {
            src: pi,
            dst: cond_pi,
            shape: CopyCols {
                rows: b,
                cols: a,
                src: Cols { stride: a, offset: 0 },
                dst: Cols { stride: f, offset: s },
                accumulate: false,
            },
        });
        let actor_u_acts = rep.u.acts(&mut g, "actor", b, u_pred);
        // The predicted future representation of (s, pi(s)), and where its gradient goes.
        let (future, d_future) = match (&predictor_layers, decoder_layers) {
            (Some(layers), _) => {
                let pass = MlpPass::new(&mut g, "actor_predictor", layers, b);
                pass.forward(&mut train_actor, layers, cond_pi, b, Activation::Identity);
                (pass.out(), Some((pass, layers)))
            }
            (None, Some(dec)) => {
                // Generative noise: z = clip(N(0, 1), -c, c), i.e. the reparameterised sample at mu = 0, sigma = 1.
                train_actor.push(Op::ReparamForward {
                    mu: zeros_z,
                    log_sigma: zeros_z,
                    z: gen_z,
                    eps: gen_eps,
                    noise_clip: cfg.generative_noise_clip as f32,
                    clip,
                    key: gen_noise_key,
                });
                decoder_forward(&mut train_actor, dec, &dact, cond_pi, gen_z, b, cfg.conditioning);
                (dact.out, None)
            }
            (None, None) => unreachable!("one predictor is built"),
        };
        rep.u.forward(&mut train_actor, future, &actor_u_acts, b);
        train_actor.push(Op::SumAll { x: u_pred, out: io.loss_actor, scale: -1.0 / b as f32 });
        train_actor.push(Op::Fill { out: d_u_pred, value: -1.0 / b as f32 });
        match d_future {
            Some((pass, layers)) => {
                rep.u.backward(&mut train_actor, future, &actor_u_acts, d_u_pred, b, false, pass.dout());
                pass.backward(&mut train_actor, layers, cond_pi, b, Activation::Identity, false, Some(d_cond_pi));
            }
            None => {
                rep.u.backward(&mut train_actor, future, &actor_u_acts, d_u_pred, b, false, dact.d_out);
                decoder_backward(
                    &mut train_actor,
                    decoder_layers.expect("the CVAE"),
                    &dact,
                    cond_pi,
                    gen_z,
                    b,
                    cfg.conditioning,
                    false,
                    Some(d_cond_pi),
                    None,
                );
            }
        }
        let d_pi = *actor_d.last().unwrap();
        train_actor.push(Op::CopyCols {
            src: d_cond_pi,
            dst: d_pi,
            shape: CopyCols {
                rows: b,
                cols: a,
                src: Cols { stride: f, offset: s },
                dst: Cols { stride: a, offset: 0 },
                accumulate: false,
            },
        });
        actor_backward(&mut train_actor, &actor_layers, actor_states, &actor_acts, &actor_d, &actor_dz, b);
        if optimizer {
            actor.adam_step(&mut train_actor);
        }

        let train_vae = Program::concat("train_vae", &[&vae_head, &vae_body]);
        let train_vae_prefetched = Program::concat("train_vae_prefetched", &[&prefetched_head, &vae_body]);
        let vae_then_actor_prefetched = Program::concat(
            "vae_then_actor_prefetched",
            &[&train_vae_prefetched, &vae_adam, &train_actor, &prefetch_batch],
        );
        let vae_and_actor_prefetched = Program::concat(
            "vae_and_actor_prefetched",
            &[&train_vae_prefetched, &train_actor, &vae_adam, &prefetch_batch],
        );
        let vae_step = Program::concat("vae_step", &[&train_vae, &vae_adam]);
        let vae_then_actor = Program::concat("vae_then_actor", &[&train_vae, &vae_adam, &train_actor]);
        let vae_and_actor = Program::concat("vae_and_actor", &[&train_vae, &train_actor, &vae_adam]);
        let vae_then_actor_cold = Program::concat("vae_then_actor_cold", &[&gather, &vae_then_actor, &prefetch_batch]);
        let vae_and_actor_cold = Program::concat("vae_and_actor_cold", &[&gather, &vae_and_actor, &prefetch_batch]);
        Ok(VdfpModel {
            dims,
            graph: g,
            io,
            return_model,
            vae,
            actor,
            act,
            gather,
            train_return,
            train_vae,
            vae_step,
            train_actor,
            vae_then_actor,
            vae_and_actor,
            prefetch_batch,
            vae_then_actor_prefetched,
            vae_and_actor_prefetched,
            vae_then_actor_cold,
            vae_and_actor_cold,
            rng_counters,
        })
    }

    /// Every parameter set.
    pub fn param_sets(&self) -> [&ParamSet; 3] {
        [&self.return_model, &self.vae, &self.actor]
    }
}

fn rep_forward(
    p: &mut Program,
    rep: &Representation,
    acts: &RepActs,
    windows: T,
    dims: VdfpDims,
    dropout: Option<(f32, RngKey)>,
) -> Result<()> {
    let b = dims.batch;
    let conv_in = match (rep.aggregation, acts.aggregated) {
        (Some(agg), Some(aggregated)) => {
            let (rows, _) = aggregation_view(b, dims.window, dims.features())?;
            agg.forward(p, windows, aggregated, rows, Activation::Relu);
            aggregated
        }
        _ => windows,
    };
    match (&rep.encoder, &acts.lstm) {
        (Encoder::Conv { w, b: bias, bank, .. }, _) => p.push(Op::ConvForward {
            bank: bank.clone(),
            x: conv_in,
            w: *w,
            bias: *bias,
            y: acts.conv_out,
            argmax: acts.argmax,
            batch: b,
        }),
        (Encoder::Lstm(l), Some(la)) => la.forward(p, l, conv_in),
        (Encoder::Lstm(_), None) => unreachable!("LSTM activations are built with the LSTM"),
    }
    rep.highway.forward(p, acts.conv_out, acts.highway_h, b, Activation::Identity);
    p.push(Op::HighwayForward { h: acts.highway_h, x: acts.conv_out, y: acts.highway_y });
    let code_input = match dropout {
        Some((rate, key)) => {
            p.push(Op::Dropout { x: acts.highway_y, out: acts.dropped, rate, key });
            acts.dropped
        }
        None => acts.highway_y,
    };
    rep.code.forward(p, code_input, acts.code, b, Activation::Identity);
    Ok(())
}

/// Activations of one decoder pass.
struct DecoderActs {
    a: T,
    b: T,
    h1: T,
    h2: T,
    out: T,
    d_out: T,
    d_h2: T,
    h2_dz: T,
    d_h1: T,
    d_a: T,
    d_b: T,
}

impl DecoderActs {
    fn new(g: &mut Graph, prefix: &str, b: usize, width: usize, hidden: usize, m: usize) -> Self {
        let mut t = |name: &str, len: usize| g.tensor(format!("{prefix}.dec_{name}"), len);
        DecoderActs {
            a: t("a", b * width),
            b: t("b", b * width),
            h1: t("h1", b * width),
            h2: t("h2", b * hidden),
            out: t("out", b * m),
            d_out: t("d_out", b * m),
            d_h2: t("d_h2", b * hidden),
            h2_dz: t("h2_dz", b * hidden),
            d_h1: t("d_h1", b * width),
            d_a: t("d_a", b * width),
            d_b: t("d_b", b * width),
        }
    }
}

/// `out = W_out relu(W_h (sigmoid(W_c cond) * relu(W_z z)))`.
fn decoder_forward(
    p: &mut Program,
    layers: [Dense; 4],
    acts: &DecoderActs,
    cond: T,
    z: T,
    b: usize,
    conditioning: Conditioning,
) {
    let [cond_l, latent_l, hidden_l, out_l] = layers;
    cond_l.forward(p, cond, acts.a, b, Activation::Identity);
    latent_l.forward(p, z, acts.b, b, Activation::Identity);
    condition_forward(p, conditioning, acts.a, acts.b, acts.h1);
    hidden_l.forward(p, acts.h1, acts.h2, b, Activation::Relu);
    out_l.forward(p, acts.h2, acts.out, b, Activation::Identity);
}

/// Backward from `acts.d_out`. With `param_grads` the decoder's own
/// gradients are written; `d_cond` / `d_z` receive the input gradients.
#[allow(clippy::too_many_arguments)]
fn decoder_backward(
    p: &mut Program,
    layers: [Dense; 4],
    acts: &DecoderActs,
    cond: T,
    z: T,
    b: usize,
    conditioning: Conditioning,
    param_grads: bool,
    d_cond: Option<T>,
    d_z: Option<T>,
) {
    let [cond_l, latent_l, hidden_l, out_l] = layers;
    out_l.backward(
        p,
        acts.h2,
        acts.out,
        acts.d_out,
        None,
        b,
        Activation::Identity,
        param_grads,
        false,
        Some((acts.d_h2, false)),
    );
    hidden_l.backward(
        p,
        acts.h1,
        acts.h2,
        acts.d_h2,
        Some(acts.h2_dz),
        b,
        Activation::Relu,
        param_grads,
        false,
        Some((acts.d_h1, false)),
    );
    condition_backward(p, conditioning, [acts.a, acts.b, acts.h1], acts.d_h1, acts.d_a, acts.d_b, acts.a.len);
    cond_l.backward(
        p,
        cond,
        acts.a,
        acts.d_a,
        None,
        b,
        Activation::Identity,
        param_grads,
        false,
        d_cond.map(|t| (t, false)),
    );
    if param_grads || d_z.is_some() {
        latent_l.backward(
            p,
            z,
            acts.b,
            acts.d_b,
            None,
            b,
            Activation::Identity,
            param_grads,
            false,
            d_z.map(|t| (t, false)),
        );
    }
}

/// Combines the condition branch `a` with the stream branch `b` into `out` (see [`Conditioning`]).
fn condition_forward(p: &mut Program, conditioning: Conditioning, a: T, b: T, out: T) {
    match conditioning {
        Conditioning::Pairwise => p.push(Op::PairwiseForward { a, b, out }),
        // relu(a + b): the two affine maps of a concatenated input, then ReLU.
        Conditioning::Concat => p.push(Op::AddClamp { a, b, out, lo: 0.0, hi: f32::MAX }),
    }
}

/// Gradients of [`condition_forward`] into `da` and `db` from `dout`; `[a, b, out]` are its tensors.
fn condition_backward(
    p: &mut Program,
    conditioning: Conditioning,
    [a, b, out]: [T; 3],
    dout: T,
    da: T,
    db: T,
    len: usize,
) {
    match conditioning {
        Conditioning::Pairwise => p.push(Op::PairwiseBackward { a, b, dout, da, db }),
        Conditioning::Concat => {
            // Both branches get the same gradient: dout where the ReLU is on.
            p.push(Op::ActivationBackward { y: out, dy: dout, dz: da, act: Activation::Relu });
            p.push(Op::CopyCols { src: da, dst: db, shape: CopyCols::all(len) });
        }
    }
}
