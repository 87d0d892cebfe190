//! TD3's settings.

use serde::{Deserialize, Serialize};

use super::check;

/// TD3's settings (its paper's values as defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Td3Config {
    /// Hidden widths of the actor s -> a (ReLU, tanh out).
    pub actor_hidden: Vec<usize>,
    /// Hidden widths of each of the twin critics on (s, a) (ReLU).
    pub critic_hidden: Vec<usize>,
    /// Adam learning rate of the actor (positive).
    pub lr_actor: f64,
    /// Adam learning rate of both critics (positive).
    pub lr_critic: f64,
    /// Soft target-update rate of the target actor and critics, in (0, 1].
    pub tau: f64,
    /// Discount of the clipped double-Q target, in (0, 1].
    pub gamma: f64,
    /// Transitions per update, 1 to 262144.
    pub batch_size: usize,
    /// Replay capacity in transitions (first in, first out), 1 to 2^32.
    pub replay_size: usize,
    /// Std of the Gaussian noise added to the actor's action while collecting, as a share of the
    /// control range's half-width (at least 0).
    pub exploration_noise: f64,
    /// Std of the target policy smoothing noise, in the normalised action space (at least 0).
    pub policy_noise: f64,
    /// Clip of the target policy smoothing noise (at least 0).
    pub noise_clip: f64,
    /// Critic updates per actor (and target) update, at least 1.
    pub policy_delay: u64,
    /// Steps of uniformly random actions before learning starts (counted in the total).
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
