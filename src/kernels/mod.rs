//! The kernel library: one module per kernel family, each with its shapes,
//! its GPU dispatch constructors (WGSL under `shaders/` of the same name) and
//! its CPU twin in a `cpu` submodule. The twins are the reference in tests
//! and the native CPU executor: every twin computes in a fixed order, so it gives
//! the same bits on every CPU and thread count (see [`gemm`] and [`simd`]).

pub mod conv;
pub mod denormals;
pub mod dense;
pub mod elementwise;
pub mod gemm;
pub mod loss;
pub mod lstm;
pub mod math;
pub mod optim;
pub mod policy;
pub mod reduce;
pub mod replay;
pub mod rng;
pub mod simd;

use crate::error::{Result, shape_error};
use crate::gpu::GpuTensor;

/// Kernels that read a step counter check its slot exists.
pub(crate) fn check_counter_slot(kernel: &'static str, counters: &GpuTensor, slot: u32) -> Result<()> {
    if slot as usize >= counters.len {
        return Err(shape_error(
            kernel,
            format!("counter slot {slot} is out of range"),
            format!("{} counters", counters.len),
        ));
    }
    Ok(())
}
