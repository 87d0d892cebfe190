//! DDSR's settings.

use serde::{Deserialize, Serialize};

use super::check;

/// DDSR's settings (the paper's Appendix B values as defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DdsrConfig {
    /// Hidden widths of the actor s -> a (ReLU, tanh out).
    pub actor_hidden: Vec<usize>,
    /// Hidden widths of the representation phi: s -> phi (ReLU, linear out).
    pub representation_hidden: Vec<usize>,
    /// Size of the representation phi, and of the reward vector w.
    pub representation_dim: usize,
    /// Hidden widths of the reconstruction phi -> s (ReLU).
    pub reconstruction_hidden: Vec<usize>,
    /// Widths of the successor-representation network m(phi(s), a), the action joining at its second
    /// layer.
    pub sr_hidden: Vec<usize>,
    /// Adam learning rate of the actor (positive).
    pub lr_actor: f64,
    /// Adam learning rate of the successor representation (positive).
    pub lr_sr: f64,
    /// Adam learning rate of the reward vector w (positive).
    pub lr_reward: f64,
    /// Adam learning rate of the representation and reconstruction networks (positive).
    pub lr_features: f64,
    /// Soft target-update rate of the target SR and actor, in (0, 1].
    pub tau: f64,
    /// Discount of the successor representation's TD target, in (0, 1].
    pub gamma: f64,
    /// Transitions per update, 1 to 262144.
    pub batch_size: usize,
    /// Replay capacity in transitions (first in, first out), 1 to 2^32.
    pub replay_size: usize,
    /// Std of the Gaussian noise added to the actor's action while collecting, as a share of the
    /// control range's half-width (at least 0).
    pub exploration_noise: f64,
    /// Steps of collection before learning starts (counted in the total), acting with the untrained
    /// actor plus noise.
    pub random_steps: u64,
}

impl Default for DdsrConfig {
    fn default() -> Self {
        DdsrConfig {
            actor_hidden: vec![200, 100],
            representation_hidden: vec![200, 100],
            representation_dim: 100,
            reconstruction_hidden: vec![100, 200],
            sr_hidden: vec![200, 100],
            lr_actor: 2.5e-4,
            lr_sr: 1e-3,
            lr_reward: 5e-4,
            lr_features: 1e-3,
            tau: 1e-3,
            gamma: 0.99,
            batch_size: 64,
            replay_size: 100_000,
            exploration_noise: 0.1,
            random_steps: 10_000,
        }
    }
}

impl DdsrConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        check::positive(
            "ddsr",
            &[
                ("lr_actor", self.lr_actor),
                ("lr_sr", self.lr_sr),
                ("lr_reward", self.lr_reward),
                ("lr_features", self.lr_features),
            ],
        )?;
        check::unit_interval("ddsr", &[("tau", self.tau), ("gamma", self.gamma)])?;
        check::counts("ddsr", &[("batch_size", self.batch_size), ("representation_dim", self.representation_dim)])?;
        check::buffers("ddsr", &[("replay_size", self.replay_size)])?;
        check::widths(
            "ddsr",
            &[
                ("actor_hidden", &self.actor_hidden),
                ("representation_hidden", &self.representation_hidden),
                ("reconstruction_hidden", &self.reconstruction_hidden),
                ("sr_hidden", &self.sr_hidden),
            ],
        )?;
        if self.sr_hidden.is_empty() {
            return Err("ddsr.sr_hidden needs at least one layer: the action joins the SR network at its second".into());
        }
        check::non_negative("ddsr", &[("exploration_noise", self.exploration_noise)])
    }
}
