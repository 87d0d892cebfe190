//! `vdfp-gpu bench`: kernel microbenchmarks (kernels) and the training
//! loop's speed per executor with a per-component breakdown (train).

pub mod kernels;
pub mod train;

pub use kernels::*;

use anyhow::Result;

use crate::gpu::{self, DeviceChoice};

/// The executors `--device` names for a benchmark: `all` is every adapter kind found plus the CPU twins.
pub fn bench_devices(device: &str) -> Result<Vec<DeviceChoice>> {
    let adapters = gpu::list_adapters();
    Ok(match device {
        "all" => {
            let mut c = Vec::new();
            if adapters.iter().any(|a| a.is_hardware()) {
                c.push(DeviceChoice::Gpu);
            }
            if adapters.iter().any(|a| a.is_cpu_adapter()) {
                c.push(DeviceChoice::CpuAdapter);
            }
            c.push(DeviceChoice::Cpu);
            c
        }
        other => vec![
            <DeviceChoice as clap::ValueEnum>::from_str(other, true)
                .map_err(|_| anyhow::anyhow!("unknown --device {other:?}: use all, auto, gpu, cpu-adapter or cpu"))?,
        ],
    })
}
