//! SAC's settings.

use serde::{Deserialize, Serialize};

use super::check;

/// SAC's settings (its paper's values as defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    /// Hidden widths of the Gaussian policy (ReLU; a mean and a log std per action, tanh-squashed).
    pub actor_hidden: Vec<usize>,
    /// Hidden widths of each of the two Q networks (ReLU).
    pub critic_hidden: Vec<usize>,
    /// Adam learning rate of the policy (positive).
    pub lr_actor: f64,
    /// Adam learning rate of both Q networks (positive).
    pub lr_critic: f64,
    /// Adam learning rate of the temperature's log (positive).
    pub lr_alpha: f64,
    /// Soft target-update rate of the target Q networks, in (0, 1].
    pub tau: f64,
    /// Discount of the soft TD target, in (0, 1].
    pub gamma: f64,
    /// Transitions per update, 1 to 262144.
    pub batch_size: usize,
    /// Replay capacity in transitions (first in, first out), 1 to 2^32.
    pub replay_size: usize,
    /// Steps of uniformly random actions before learning starts (counted in the total).
    pub random_steps: u64,
    /// Train the temperature towards `target_entropy` (else alpha stays `initial_alpha`).
    pub autotune: bool,
    /// The entropy temperature alpha at the start (positive).
    pub initial_alpha: f64,
    /// Entropy target; unset means -(action dimensions), the paper's heuristic.
    pub target_entropy: Option<f64>,
    /// Lower clip of the policy's log std (below `log_std_max`).
    pub log_std_min: f64,
    /// Upper clip of the policy's log std.
    pub log_std_max: f64,
}

impl Default for SacConfig {
    fn default() -> Self {
        SacConfig {
            actor_hidden: vec![256, 256],
            critic_hidden: vec![256, 256],
            lr_actor: 3e-4,
            lr_critic: 3e-4,
            lr_alpha: 3e-4,
            tau: 0.005,
            gamma: 0.99,
            batch_size: 256,
            replay_size: 1_000_000,
            random_steps: 5_000,
            autotune: true,
            initial_alpha: 1.0,
            target_entropy: None,
            log_std_min: -5.0,
            log_std_max: 2.0,
        }
    }
}

impl SacConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        check::positive(
            "sac",
            &[
                ("lr_actor", self.lr_actor),
                ("lr_critic", self.lr_critic),
                ("lr_alpha", self.lr_alpha),
                ("initial_alpha", self.initial_alpha),
            ],
        )?;
        check::unit_interval("sac", &[("tau", self.tau), ("gamma", self.gamma)])?;
        check::counts("sac", &[("batch_size", self.batch_size)])?;
        check::buffers("sac", &[("replay_size", self.replay_size)])?;
        check::widths("sac", &[("actor_hidden", &self.actor_hidden), ("critic_hidden", &self.critic_hidden)])?;
        if !(self.log_std_min.is_finite() && self.log_std_max.is_finite() && self.log_std_min < self.log_std_max) {
            return Err(format!(
                "sac.log_std_min ({}) must be below sac.log_std_max ({})",
                self.log_std_min, self.log_std_max
            ));
        }
        if let Some(h) = self.target_entropy
            && !h.is_finite()
        {
            return Err(format!("sac.target_entropy must be finite, got {h}"));
        }
        Ok(())
    }
}
