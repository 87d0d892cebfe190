//! PPO's and A2C's settings (one type, two sections with their own defaults).

use serde::{Deserialize, Serialize};

use super::check;

/// PPO's and A2C's settings (the paper's Appendix B as defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyGradientConfig {
    pub actor_hidden: Vec<usize>,
    pub critic_hidden: Vec<usize>,
    pub lr_actor: f64,
    pub lr_critic: f64,
    pub gamma: f64,
    pub gae_lambda: f64,
    /// PPO's ratio clip (`inf`: no clipping). A2C takes none (`inf`).
    pub clip: f64,
    pub batch_size: usize,
    pub actor_epochs: u32,
    pub critic_epochs: u32,
    /// Update after this many episodes...
    pub episodes_per_update: u32,
    /// ...once at least this many steps are stored (at least a batch).
    pub min_steps_per_update: usize,
    pub initial_log_std: f64,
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
        if !self.initial_log_std.is_finite() {
            return Err(format!("{algo}.initial_log_std must be finite"));
        }
        Ok(())
    }
}
