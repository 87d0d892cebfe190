//! VDFP's hyperparameters, each with the paper's value (or, where the paper
//! is silent, the authors' code's) as its default. See
//! `docs/reference.md` for where each comes from.

use serde::{Deserialize, Serialize};

use super::check;
use crate::nn::layers::InitScheme;

/// How the CVAE combines the condition (s, a) with its stream (m in the
/// encoder, z in the decoder).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Conditioning {
    /// `sigmoid(W x) * relu(W' y)` (the paper).
    #[default]
    Pairwise,
    /// `relu(W [x, y])`, the paper's concatenation ablation (computed as
    /// `relu(W_x x + W_y y)`, the same map).
    Concat,
}

/// What encodes a trajectory window before the highway layer.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RepresentationKind {
    /// The multi-width convolutions and max-pool over time (the paper).
    #[default]
    Cnn,
    /// The paper's VDFP_LSTM ablation: one LSTM layer (`lstm_hidden` units)
    /// over the window's steps, its last hidden state in place of the pooled filters.
    Lstm,
}

/// What predicts the future trajectory's representation m from (s, a).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Predictor {
    /// The conditional VAE (the paper).
    #[default]
    Cvae,
    /// The paper's VDFP_MLP ablation: a deterministic MLP `P(s, a) -> m`
    /// (`predictor_hidden`, ReLU) trained by MSE to f(window).
    Mlp,
}

/// When the return model trains after pre-training.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReturnSchedule {
    /// After each episode is stored, one update for every `return_every`-th
    /// step of the episode (the paper's Algorithm 1 and the authors' code).
    #[default]
    EpisodeEnd,
    /// One update on every `return_every`-th step, as that step trains.
    Interleaved,
}

/// Which states the actor's update trains on after pre-training.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActorBatch {
    /// The states of the step's VAE batch (the paper's Algorithm 1: one
    /// mini-batch per step).
    #[default]
    Shared,
    /// A batch of its own, drawn from the replay like the VAE's (the
    /// authors' code: `train_actor` samples its own indices).
    Separate,
}

/// Every VDFP setting. Unknown keys in a config file are rejected.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VdfpConfig {
    /// Window length L in env steps (64 for HalfCheetah, 256 for Walker2d); above 64 it must be a
    /// multiple of 64.
    pub window: usize,
    /// Windows whose start lies in an episode's last `min_window` steps are not stored.
    pub min_window: usize,
    /// Discount of the return the return model U learns, in (0, 1].
    pub gamma: f64,
    /// Replay capacity in windows (first in, first out), 1 to 2^32.
    pub replay_windows: usize,
    /// Windows per VAE (and return-model, and actor) update, 1 to 262144.
    pub batch_size: usize,
    /// Size m of the trajectory representation.
    pub code_size: usize,
    /// Size of the VAE's latent z.
    pub latent_size: usize,
    /// The trajectory convolutions' heights in steps, one per filter bank (each at most `window`, or 64
    /// above it).
    pub conv_heights: Vec<usize>,
    /// Filters per bank, one per entry of `conv_heights` (their sum is the pooled features' width).
    pub conv_filters: Vec<usize>,
    /// Dropout after the highway layer while the return model trains (the paper; the authors' code never fired it).
    pub dropout: bool,
    /// Dropout's drop probability when `dropout` is on, in [0, 1).
    pub dropout_rate: f64,
    /// Width of the VAE encoder's conditioning layer (the pairwise product of (s, a) and m).
    pub encoder_width: usize,
    /// Width of the VAE encoder's hidden ReLU layer before mu and log sigma.
    pub encoder_hidden: usize,
    /// Width of the VAE decoder's conditioning layer (the pairwise product of (s, a) and z).
    pub decoder_width: usize,
    /// Width of the VAE decoder's hidden ReLU layer before the predicted m.
    pub decoder_hidden: usize,
    /// `cnn` (the paper) or `lstm` (its ablation).
    pub representation: RepresentationKind,
    /// LSTM units when `representation = "lstm"`.
    pub lstm_hidden: usize,
    /// `pairwise` (the paper) or `concat` (its ablation).
    pub conditioning: Conditioning,
    /// `cvae` (the paper) or `mlp` (its ablation).
    pub predictor: Predictor,
    /// Hidden widths of the MLP predictor.
    pub predictor_hidden: Vec<usize>,
    /// Width of a ReLU layer before U's linear output: 0 (the paper, U linear) or e.g. 50 (its ablation).
    pub return_hidden: usize,
    /// Hidden widths of the actor s -> a (ReLU, tanh out).
    pub actor_hidden: Vec<usize>,
    /// Weight beta of the VAE's KL term against its reconstruction (the paper's 1000; at least 0).
    pub kl_weight: f64,
    /// Lower clip of the VAE encoder's log sigma (below `log_sigma_max`).
    pub log_sigma_min: f64,
    /// Upper clip of the VAE encoder's log sigma.
    pub log_sigma_max: f64,
    /// Clip of the VAE's reparameterisation noise while it trains (at least 0).
    pub train_noise_clip: f64,
    /// Clip c of the generative noise when the actor trains (0: the mean; `inf`: none).
    pub generative_noise_clip: f64,
    /// Adam learning rate of the return model U and the representation it trains (positive).
    pub lr_return: f64,
    /// Adam learning rate of the conditional VAE (positive).
    pub lr_vae: f64,
    /// Adam learning rate of the actor (positive).
    pub lr_actor: f64,
    /// Std of the Gaussian noise added to the actor's action while collecting, as a share of the
    /// control range's half-width (at least 0).
    pub exploration_noise: f64,
    /// Env steps of collection only, before the VAE and return model train (at most `pretrain_until`).
    pub collect_steps: u64,
    /// Env step at which the actor starts training (the end of pre-training).
    pub pretrain_until: u64,
    /// During pre-training: at each episode end, one return-model update per
    /// multiple of this among the episode's steps (the authors' count).
    pub pretrain_return_every: u64,
    /// After pre-training: one return-model update per this many env steps.
    pub return_every: u64,
    /// `episode_end` (the paper and the authors' code: the episode's share
    /// of return-model updates after it is stored) or `interleaved` (each on
    /// its step; the earliest recorded runs).
    pub return_schedule: ReturnSchedule,
    /// `shared` (the paper: the actor trains on the VAE batch's states) or
    /// `separate` (the authors' code: it draws a batch of its own).
    pub actor_batch: ActorBatch,
    /// false (the paper's Algorithm 1): the actor's update follows the
    /// step's VAE update and goes through the updated decoder. true: the two
    /// backward passes run at once (two threads on the CPU twins, about 15%
    /// faster there) and the actor's gradient goes through the decoder as it
    /// was before the step's VAE update.
    pub overlap_actor_update: bool,
    /// After pre-training, gather and encode the next step's batch during
    /// this step's updates (`VdfpModel::prefetch_batch`), so on the CPU twins
    /// the conv bank runs beside the dense chain. Exact: the results are the
    /// same bits as without it (the prefetch is redone whenever an episode
    /// is stored or the return model trains in between).
    pub prefetch_batch: bool,
    /// How every VDFP network's weights start: `authors` (the authors'
    /// code: normal with std sqrt(1 / fan_in), conv Glorot uniform),
    /// `std_inv_fan_in` (normal with std 1 / fan_in, the earliest recorded
    /// runs) or `torch`.
    pub weight_init: InitScheme,
}

impl Default for VdfpConfig {
    fn default() -> Self {
        VdfpConfig {
            window: 64,
            min_window: 16,
            gamma: 0.99,
            replay_windows: 100_000,
            batch_size: 64,
            code_size: 100,
            latent_size: 50,
            conv_heights: vec![1, 2, 4, 8, 16, 32, 64],
            conv_filters: vec![20, 20, 10, 10, 5, 5, 5],
            dropout: true,
            dropout_rate: 0.2,
            encoder_width: 400,
            encoder_hidden: 200,
            decoder_width: 200,
            decoder_hidden: 400,
            representation: RepresentationKind::Cnn,
            lstm_hidden: 100,
            conditioning: Conditioning::Pairwise,
            predictor: Predictor::Cvae,
            predictor_hidden: vec![200, 100],
            return_hidden: 0,
            actor_hidden: vec![200, 100],
            kl_weight: 1000.0,
            log_sigma_min: -4.0,
            log_sigma_max: 15.0,
            train_noise_clip: 2.0,
            generative_noise_clip: 0.2,
            lr_return: 5e-4,
            lr_vae: 1e-3,
            lr_actor: 2.5e-4,
            exploration_noise: 0.1,
            collect_steps: 5_000,
            pretrain_until: 20_000,
            pretrain_return_every: 10,
            return_every: 50,
            return_schedule: ReturnSchedule::EpisodeEnd,
            actor_batch: ActorBatch::Shared,
            overlap_actor_update: false,
            prefetch_batch: true,
            weight_init: InitScheme::Authors,
        }
    }
}

impl VdfpConfig {
    /// Checks ranges; the message names the key.
    pub fn validate(&self) -> Result<(), String> {
        check::positive(
            "vdfp",
            &[("lr_return", self.lr_return), ("lr_vae", self.lr_vae), ("lr_actor", self.lr_actor)],
        )?;
        if self.window == 0 || (self.window > 64 && !self.window.is_multiple_of(64)) {
            return Err(format!("vdfp.window must be at most 64 or a multiple of 64, got {}", self.window));
        }
        if self.window < 64 && self.conv_heights.iter().any(|&h| h > self.window) {
            return Err(format!(
                "vdfp.window {} is shorter than a conv height in {:?}",
                self.window, self.conv_heights
            ));
        }
        if self.min_window >= self.window.max(1000) {
            return Err("vdfp.min_window must be shorter than an episode".into());
        }
        check::counts(
            "vdfp",
            &[
                ("batch_size", self.batch_size),
                ("window", self.window),
                ("code_size", self.code_size),
                ("latent_size", self.latent_size),
            ],
        )?;
        check::buffers("vdfp", &[("replay_windows", self.replay_windows)])?;
        if self.conv_heights.len() != self.conv_filters.len()
            || self.conv_heights.is_empty()
            || self.conv_heights.iter().chain(&self.conv_filters).any(|&n| n == 0 || n > check::MAX_COUNT)
        {
            return Err(format!(
                "vdfp.conv_heights and vdfp.conv_filters must be non-empty lists of equal length, each number 1 to {}",
                check::MAX_COUNT
            ));
        }
        if !(0.0..1.0).contains(&self.dropout_rate) {
            return Err(format!("vdfp.dropout_rate must be in [0, 1), got {}", self.dropout_rate));
        }
        check::unit_interval("vdfp", &[("gamma", self.gamma)])?;
        if !(self.kl_weight >= 0.0)
            || !(self.generative_noise_clip >= 0.0)
            || !(self.train_noise_clip >= 0.0)
            || !(self.exploration_noise >= 0.0)
        {
            return Err("vdfp.kl_weight, the noise clips and exploration_noise must not be negative".into());
        }
        if !(self.log_sigma_min < self.log_sigma_max) {
            return Err("vdfp.log_sigma_min must be below log_sigma_max".into());
        }
        if self.collect_steps > self.pretrain_until {
            return Err("vdfp.collect_steps must not exceed vdfp.pretrain_until".into());
        }
        if self.pretrain_return_every == 0 || self.return_every == 0 {
            return Err("vdfp.pretrain_return_every and vdfp.return_every must be at least 1".into());
        }
        // Layer widths: a zero-wide layer is an error naming its key, never a panic inside a kernel.
        check::counts(
            "vdfp",
            &[
                ("encoder_width", self.encoder_width),
                ("encoder_hidden", self.encoder_hidden),
                ("decoder_width", self.decoder_width),
                ("decoder_hidden", self.decoder_hidden),
                ("lstm_hidden", self.lstm_hidden),
            ],
        )?;
        check::widths("vdfp", &[("actor_hidden", &self.actor_hidden), ("predictor_hidden", &self.predictor_hidden)])?;
        Ok(())
    }
}
