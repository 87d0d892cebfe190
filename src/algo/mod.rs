//! The algorithms. [`trainer`] is the one training loop; each algorithm is
//! an [`trainer::Agent`] that reads top to bottom: its networks as graph
//! programs, its replay store and its per-step schedule. Each algorithm's
//! settings are its section of the run config, in [`config`].
//! - VDFP: [`vdfp`] (agent), [`vdfp_model`] (networks), [`replay`] (episodes);
//! - DDPG: [`ddpg`]; DDSR: [`ddsr`]; TD3: [`td3`]; SAC: [`sac`]; all on [`transitions`] (transition replay and
//!   shared jobs); TD3's and SAC's Q networks: [`critics`];
//! - PPO and A2C: [`ppo`] (on-policy, from rollouts).

pub mod batched_policy;
pub mod config;
pub mod critics;
pub mod ddpg;
pub mod ddsr;
pub mod ppo;
pub mod replay;
pub mod sac;
pub mod td3;
pub mod trainer;
pub mod transitions;
pub mod vdfp;
pub mod vdfp_model;
