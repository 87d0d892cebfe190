//! The algorithms. Each file reads top to bottom: its networks as graph
//! programs, its replay store, its training loop.

pub mod ddpg;
pub mod replay;
pub mod td3;
pub mod trainer;
pub mod transitions;
pub mod vdfp;
pub mod vdfp_config;
pub mod vdfp_model;
