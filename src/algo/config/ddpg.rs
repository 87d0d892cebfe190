//! DDPG's settings.

use serde::{Deserialize, Serialize};

use super::{Warmup, check};

/// DDPG's settings (the paper's Appendix B values as defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DdpgConfig {
    pub actor_hidden: Vec<usize>,
    pub critic_state_hidden: usize,
    pub critic_hidden: usize,
    pub lr_actor: f64,
    pub lr_critic: f64,
    /// Soft target-update rate.
    pub tau: f64,
    pub gamma: f64,
    pub batch_size: usize,
    pub replay_size: usize,
    pub exploration_noise: f64,
    /// Steps of collection before learning starts (counted in the total).
    pub random_steps: u64,
    /// How those steps act: `"policy"` (the untrained actor plus the
    /// exploration noise, as the VDFP authors' DDPG script does) or
    /// `"uniform"` (uniformly random actions).
    pub warmup: Warmup,
}

impl Default for DdpgConfig {
    fn default() -> Self {
        DdpgConfig {
            actor_hidden: vec![200, 100],
            critic_state_hidden: 200,
            critic_hidden: 100,
            lr_actor: 1e-4,
            lr_critic: 1e-3,
            tau: 1e-3,
            gamma: 0.99,
            batch_size: 64,
            replay_size: 100_000,
            exploration_noise: 0.1,
            random_steps: 10_000,
            warmup: Warmup::Policy,
        }
    }
}

impl DdpgConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        check::positive("ddpg", &[("lr_actor", self.lr_actor), ("lr_critic", self.lr_critic)])?;
        check::unit_interval("ddpg", &[("tau", self.tau), ("gamma", self.gamma)])?;
        check::at_least_one(
            "ddpg",
            &[
                ("batch_size", self.batch_size),
                ("replay_size", self.replay_size),
                ("critic_hidden", self.critic_hidden),
                ("critic_state_hidden", self.critic_state_hidden),
            ],
        )?;
        check::widths("ddpg", &[("actor_hidden", &self.actor_hidden)])?;
        check::non_negative("ddpg", &[("exploration_noise", self.exploration_noise)])
    }
}
