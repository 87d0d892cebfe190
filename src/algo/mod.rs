//! The algorithms. [`trainer`] is the one training loop; each algorithm is
//! an [`trainer::Agent`] that reads top to bottom: its settings, its networks
//! as graph programs, its replay store and its per-step schedule.
//! - VDFP: [`vdfp`] (agent), [`vdfp_model`] (networks), [`vdfp_config`], [`replay`] (episodes);
//! - DDPG: [`ddpg`]; TD3: [`td3`]; both on [`transitions`] (transition replay and shared jobs).

pub mod ddpg;
pub mod replay;
pub mod td3;
pub mod trainer;
pub mod transitions;
pub mod vdfp;
pub mod vdfp_config;
pub mod vdfp_model;
