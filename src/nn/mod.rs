//! Networks as data: the tensor layout and op lists of a training step
//! ([`graph`]) and layers and parameter sets built on them ([`layers`]).

pub mod autodiff;
pub mod counts;
pub mod cpu_executor;
pub mod executor;
pub mod fusion;
pub mod gpu_executor;
pub mod graph;
pub mod layers;
pub mod lstm;
pub mod operands;
pub mod ops;
pub mod seed_batch;
pub mod tensor;
