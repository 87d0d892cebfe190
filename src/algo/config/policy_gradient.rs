//! PPO's and A2C's settings (one type, two sections with their own defaults).

use serde::{Deserialize, Serialize};

use super::check;

/// PPO's and A2C's settings (the paper's Appendix B as defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyGradientConfig {
    /// Hidden widths of the Gaussian policy's mean network s -> a (ReLU, tanh out).
    pub actor_hidden: Vec<usize>,
    /// Hidden widths of the value network s -> V (ReLU, linear out).
    pub critic_hidden: Vec<usize>,
    /// Adam learning rate of the policy (mean network and log std) (positive).
    pub lr_actor: f64,
    /// Adam learning rate of the value network (positive).
    pub lr_critic: f64,
    /// Discount of the returns and advantages, in (0, 1].
    pub gamma: f64,
    /// GAE's lambda, in [0, 1] (1: Monte-Carlo advantages, 0: one-step TD).
    pub gae_lambda: f64,
    /// PPO's ratio clip epsilon, positive (`inf`: no clipping, the importance-weighted surrogate). A2C
    /// takes none (`inf`).
    pub clip: f64,
    /// Rollout steps per minibatch of an epoch, 1 to 262144 (at most `min_steps_per_update`).
    pub batch_size: usize,
    /// Passes over the rollout the policy takes per update, 1 to 262144.
    pub actor_epochs: u32,
    /// Passes over the rollout the value network takes per update, 1 to 262144.
    pub critic_epochs: u32,
    /// Update after this many episodes (at least 1)...
    pub episodes_per_update: u32,
    /// ...once at least this many steps are stored (at least `batch_size`).
    pub min_steps_per_update: usize,
    /// The policy's log std at the start, the same for every action (finite; 0 is std 1).
    pub initial_log_std: f64,
    /// The log std's Adam learning rate as a multiple of `lr_actor` (positive). The VDFP authors'
    /// code sums 13 copies of a log-variance parameter, so each step moves the log-variance 13
    /// times as far, the log std 6.5 times: their preset's value.
    pub log_std_lr_scale: f64,
    /// `minibatches` (each epoch one step per shuffled minibatch of `batch_size`) or `full_batch`
    /// (each epoch one step on the gradient of the whole rollout, as the VDFP authors' code, whose
    /// batch size applies to the value network only).
    pub actor_update: ActorUpdate,
    /// Store each sampled action clipped to [-1, 1], as the VDFP authors' code does, so the
    /// log-probabilities are taken there (false: the sample itself; the task clips it either way).
    pub store_clipped_actions: bool,
    /// What the value network fits: `gae` (the advantages plus V, bootstrapped at time limits)
    /// or `monte_carlo` (each step's discounted return to its episode's end, as the VDFP authors'
    /// PPO code).
    pub value_target: ValueTarget,
    /// Fit the value network on the previous rollout too (with its own targets), as the VDFP
    /// authors' PPO code does.
    pub critic_previous_rollout: bool,
}

/// How the policy's epochs step through a rollout.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActorUpdate {
    #[default]
    Minibatches,
    FullBatch,
}

/// The value network's regression target.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ValueTarget {
    #[default]
    Gae,
    MonteCarlo,
}

impl Default for PolicyGradientConfig {
    fn default() -> Self {
        Self::ppo()
    }
}

impl PolicyGradientConfig {
    /// PPO's defaults.
    pub fn ppo() -> Self {
        PolicyGradientConfig {
            actor_hidden: vec![200, 100],
            critic_hidden: vec![200, 100],
            lr_actor: 1e-4,
            lr_critic: 1e-3,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip: 0.2,
            batch_size: 256,
            actor_epochs: 10,
            critic_epochs: 10,
            episodes_per_update: 2,
            min_steps_per_update: 256,
            initial_log_std: 0.0,
            log_std_lr_scale: 1.0,
            actor_update: ActorUpdate::Minibatches,
            store_clipped_actions: false,
            value_target: ValueTarget::Gae,
            critic_previous_rollout: false,
        }
    }

    /// A2C's defaults: PPO's without the clip.
    pub fn a2c() -> Self {
        PolicyGradientConfig { clip: f64::INFINITY, ..Self::ppo() }
    }

    pub fn validate(&self, algo: &str) -> std::result::Result<(), String> {
        check::positive(algo, &[("lr_actor", self.lr_actor), ("lr_critic", self.lr_critic)])?;
        check::unit_interval(algo, &[("gamma", self.gamma)])?;
        if !(self.gae_lambda >= 0.0 && self.gae_lambda <= 1.0) {
            return Err(format!("{algo}.gae_lambda must be in [0, 1], got {}", self.gae_lambda));
        }
        if algo == "a2c" && self.clip.is_finite() {
            return Err("a2c.clip: A2C does not clip (leave it inf); for a clipped objective use algo = \"ppo\"".into());
        }
        if !(self.clip > 0.0) {
            return Err(format!("{algo}.clip must be positive (inf: no clipping), got {}", self.clip));
        }
        check::counts(
            algo,
            &[
                ("batch_size", self.batch_size),
                ("actor_epochs", self.actor_epochs as usize),
                ("critic_epochs", self.critic_epochs as usize),
                ("episodes_per_update", self.episodes_per_update as usize),
            ],
        )?;
        check::buffers(algo, &[("min_steps_per_update", self.min_steps_per_update)])?;
        check::widths(algo, &[("actor_hidden", &self.actor_hidden), ("critic_hidden", &self.critic_hidden)])?;
        if self.min_steps_per_update < self.batch_size {
            return Err(format!(
                "{algo}.min_steps_per_update ({}) must be at least {algo}.batch_size ({})",
                self.min_steps_per_update, self.batch_size
            ));
        }
        check::positive(algo, &[("log_std_lr_scale", self.log_std_lr_scale)])?;
        if !self.initial_log_std.is_finite() {
            return Err(format!("{algo}.initial_log_std must be finite"));
        }
        Ok(())
    }
}
