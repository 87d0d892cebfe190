//! DDPG's settings.

use serde::{Deserialize, Serialize};

use super::{Warmup, check};

/// DDPG's settings (the paper's Appendix B values as defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DdpgConfig {
    /// Hidden widths of the actor s -> a (ReLU, tanh out).
    pub actor_hidden: Vec<usize>,
    /// Width of the critic's first layer, on the state alone (ReLU).
    pub critic_state_hidden: usize,
    /// Width of the critic's second layer, where the action joins (ReLU).
    pub critic_hidden: usize,
    /// Adam learning rate of the actor (positive).
    pub lr_actor: f64,
    /// Adam learning rate of the critic (positive).
    pub lr_critic: f64,
    /// Soft target-update rate: each update moves the targets this share of the way to the online
    /// networks, in (0, 1].
    pub tau: f64,
    /// Discount of the critic's TD target, in (0, 1].
    pub gamma: f64,
    /// Transitions per update, 1 to 262144.
    pub batch_size: usize,
    /// Replay capacity in transitions (first in, first out), 1 to 2^32.
    pub replay_size: usize,
    /// Std of the Gaussian noise added to the actor's action while collecting, as a share of the
    /// control range's half-width (at least 0; the noisy action is clipped to the range).
    pub exploration_noise: f64,
    /// Steps of collection before learning starts (counted in the total).
    pub random_steps: u64,
    /// How those steps act: `"policy"` (the untrained actor plus the
    /// exploration noise, as the VDFP authors' DDPG script does) or
    /// `"uniform"` (uniformly random actions).
    pub warmup: Warmup,
    /// How the target networks start: `"copy"` (copies of the online
    /// networks, as DDPG's paper) or `"independent"` (their own random
    /// weights, reached only through the tau soft updates: the VDFP authors'
    /// code never copies them).
    pub target_init: TargetInit,
    /// Which network each update trains first: `"critic_first"` (DDPG's
    /// paper) or `"actor_first"` (the VDFP authors' code, whose actor then
    /// trains against the critic before that step's critic update).
    pub update_order: UpdateOrder,
}

/// How DDPG's target networks start.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TargetInit {
    #[default]
    Copy,
    Independent,
}

/// Which of DDPG's two networks an update trains first.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum UpdateOrder {
    #[default]
    CriticFirst,
    ActorFirst,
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
            target_init: TargetInit::Copy,
            update_order: UpdateOrder::CriticFirst,
        }
    }
}

impl DdpgConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        check::positive("ddpg", &[("lr_actor", self.lr_actor), ("lr_critic", self.lr_critic)])?;
        check::unit_interval("ddpg", &[("tau", self.tau), ("gamma", self.gamma)])?;
        check::counts(
            "ddpg",
            &[
                ("batch_size", self.batch_size),
                ("critic_hidden", self.critic_hidden),
                ("critic_state_hidden", self.critic_state_hidden),
            ],
        )?;
        check::buffers("ddpg", &[("replay_size", self.replay_size)])?;
        check::widths("ddpg", &[("actor_hidden", &self.actor_hidden)])?;
        check::non_negative("ddpg", &[("exploration_noise", self.exploration_noise)])
    }
}
