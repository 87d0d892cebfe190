//! The wgpu side of the compute core: adapter choice ([`context`]), device
//! buffers ([`tensor`]), embedded WGSL with naga reflection ([`shader`]) and
//! the pipeline cache plus recorded programs ([`program`]).

pub mod context;
pub mod program;
pub mod recorder;
pub mod shader;
pub mod tensor;
pub mod upload;

pub use context::{AdapterSummary, DeviceChoice, GpuContext, Resolved, list_adapters, resolve};
pub use program::{Dispatch, DispatchList, Gpu, Kernel};
pub use tensor::{DType, GpuTensor, Work};
