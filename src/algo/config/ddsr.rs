//! DDSR's settings.

use serde::{Deserialize, Serialize};

use super::check;

/// DDSR's settings (the paper's Appendix B values as defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DdsrConfig {
    pub actor_hidden: Vec<usize>,
    pub representation_hidden: Vec<usize>,
    pub representation_dim: usize,
    pub reconstruction_hidden: Vec<usize>,
    pub sr_hidden: Vec<usize>,
    pub lr_actor: f64,
    pub lr_sr: f64,
    pub lr_reward: f64,
    /// Representation and reconstruction networks.
    pub lr_features: f64,
    pub tau: f64,
    pub gamma: f64,
    pub batch_size: usize,
    pub replay_size: usize,
    pub exploration_noise: f64,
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
