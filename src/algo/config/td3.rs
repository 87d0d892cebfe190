//! TD3's settings.

use serde::{Deserialize, Serialize};

use super::check;

/// TD3's settings (its paper's values as defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Td3Config {
    pub actor_hidden: Vec<usize>,
    pub critic_hidden: Vec<usize>,
    pub lr_actor: f64,
    pub lr_critic: f64,
    pub tau: f64,
    pub gamma: f64,
    pub batch_size: usize,
    pub replay_size: usize,
    pub exploration_noise: f64,
    /// Std of the target policy smoothing noise, and its clip.
    pub policy_noise: f64,
    pub noise_clip: f64,
    /// Critic updates per actor (and target) update.
    pub policy_delay: u64,
    pub random_steps: u64,
}

impl Default for Td3Config {
    fn default() -> Self {
        Td3Config {
            actor_hidden: vec![256, 256],
            critic_hidden: vec![256, 256],
            lr_actor: 3e-4,
            lr_critic: 3e-4,
            tau: 0.005,
            gamma: 0.99,
            batch_size: 256,
            replay_size: 1_000_000,
            exploration_noise: 0.1,
            policy_noise: 0.2,
            noise_clip: 0.5,
            policy_delay: 2,
            random_steps: 25_000,
        }
    }
}

impl Td3Config {
    pub fn validate(&self) -> std::result::Result<(), String> {
        check::positive(
            "td3",
            &[
                ("lr_actor", self.lr_actor),
                ("lr_critic", self.lr_critic),
                ("policy_noise", self.policy_noise),
                ("noise_clip", self.noise_clip),
            ],
        )?;
        check::unit_interval("td3", &[("tau", self.tau), ("gamma", self.gamma)])?;
        check::counts("td3", &[("batch_size", self.batch_size), ("policy_delay", self.policy_delay as usize)])?;
        check::buffers("td3", &[("replay_size", self.replay_size)])?;
        check::widths("td3", &[("actor_hidden", &self.actor_hidden), ("critic_hidden", &self.critic_hidden)])?;
        check::non_negative("td3", &[("exploration_noise", self.exploration_noise)])
    }
}
