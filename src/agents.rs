//! The library's factories: the executor a `--device` choice resolves to,
//! and the agent a config names on it, after checking that its tensors fit.

use anyhow::{Result, bail};

use crate::algo::trainer::Agent;
use crate::algo::vdfp::VdfpAgent;
use crate::config::RunConfig;
use crate::gpu::{self, DeviceChoice, GpuContext, Resolved};
use crate::nn::cpu_executor::CpuExecutor;
use crate::nn::executor::Executor;
use crate::nn::gpu_executor::GpuExecutor;
use crate::nn::graph::Graph;
use crate::nn::seed_batch::SeedBatch;
use std::sync::{Arc, Mutex};

/// The executor `device` resolves to, laid out for `graph`.
pub fn executor(device: DeviceChoice, graph: &Graph) -> crate::Result<Box<dyn Executor>> {
    executor_on(device, &gpu::resolve(device, &gpu::list_adapters())?, graph)
}

/// The executor for `device`, already resolved to `resolved`.
pub fn executor_on(device: DeviceChoice, resolved: &Resolved, graph: &Graph) -> crate::Result<Box<dyn Executor>> {
    Ok(match resolved {
        Resolved::NativeCpu => Box::new(CpuExecutor::new(graph)),
        Resolved::Adapter(..) => Box::new(GpuExecutor::new(GpuContext::new(device)?, graph)?),
    })
}

/// The agent the config names, on `device`.
pub fn agent(config: &RunConfig, device: DeviceChoice) -> Result<Box<dyn Agent>> {
    agent_of_group(config, device, 1).map(|(agent, _)| agent)
}

/// The agent the config names, on `device`, as one of `seeds` seeds that
/// train at once in this process, and the bytes of its tensors (arena and
/// replay). On the CPU twins the seeds' tensors must fit the host's memory
/// together.
pub fn agent_of_group(config: &RunConfig, device: DeviceChoice, seeds: usize) -> Result<(Box<dyn Agent>, u64)> {
    let bytes = std::cell::Cell::new(0);
    let make = |g: &Graph| {
        // One adapter enumeration serves the memory check and the executor.
        let resolved = gpu::resolve(device, &gpu::list_adapters())?;
        bytes.set(check_fits_memory(config, g, &resolved, seeds)?);
        executor_on(device, &resolved, g)
    };
    let agent = agent_from(config, &make)?;
    Ok((agent, bytes.get()))
}

/// The seeds of a group on one wgpu adapter, trained with one set of
/// dispatches (`nn::seed_batch`): each seed's agent gets a member of one
/// [`SeedBatch`], made when the first seed lays out its graph.
pub struct SeedBatchSlot {
    device: DeviceChoice,
    seeds: usize,
    batch: Mutex<Option<Arc<SeedBatch>>>,
    /// Seeds that left before the batch was made.
    left: Mutex<Vec<usize>>,
}

impl SeedBatchSlot {
    pub fn new(device: DeviceChoice, seeds: usize) -> Self {
        SeedBatchSlot { device, seeds, batch: Mutex::new(None), left: Mutex::new(Vec::new()) }
    }

    /// The agent of the group's seed `index` (0-based) for `config`.
    pub fn agent(&self, config: &RunConfig, index: usize) -> Result<Box<dyn Agent>> {
        agent_from(config, &|g| self.executor(index, g))
    }

    /// The executor of the group's seed `index` (0-based) for `graph`: its member of the batch.
    pub fn executor(&self, index: usize, graph: &Graph) -> crate::Result<Box<dyn Executor>> {
        let mut slot = self.batch.lock().unwrap_or_else(|p| p.into_inner());
        let batch = match &*slot {
            Some(batch) => Arc::clone(batch),
            None => {
                let batch = SeedBatch::new(GpuContext::new(self.device)?, graph, self.seeds)?;
                for &seed in self.left.lock().unwrap_or_else(|p| p.into_inner()).iter() {
                    batch.leave(seed);
                }
                *slot = Some(Arc::clone(&batch));
                batch
            }
        };
        Ok(Box::new(batch.member(index, graph)?))
    }

    /// Seed `index` trains no more (it finished, failed or never started):
    /// the others stop waiting for it. Idempotent.
    pub fn leave(&self, index: usize) {
        let slot = self.batch.lock().unwrap_or_else(|p| p.into_inner());
        match &*slot {
            Some(batch) => batch.leave(index),
            None => self.left.lock().unwrap_or_else(|p| p.into_inner()).push(index),
        }
    }

    /// The batch, once a seed has made it.
    pub fn batch(&self) -> Option<Arc<SeedBatch>> {
        self.batch.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }
}

/// Where the seeds of a group (`train --seeds`, `bench train --seeds`) get
/// their agents: on a wgpu adapter, members of one [`SeedBatchSlot`]; on the
/// CPU twins, each its own executor.
pub struct SeedAgents {
    device: DeviceChoice,
    batch: Option<SeedBatchSlot>,
}

impl SeedAgents {
    /// For `seeds` seeds on `device` (resolved here, once).
    pub fn new(device: DeviceChoice, seeds: usize) -> crate::Result<Self> {
        let batch = match gpu::resolve(device, &gpu::list_adapters())? {
            Resolved::Adapter(..) if seeds > 1 => Some(SeedBatchSlot::new(device, seeds)),
            _ => None,
        };
        Ok(SeedAgents { device, batch })
    }

    /// The agent of the group's seed `index` (0-based) for `config`.
    pub fn agent(&self, config: &RunConfig, index: usize) -> Result<Box<dyn Agent>> {
        match &self.batch {
            Some(slot) => slot.agent(config, index),
            None => agent(config, self.device),
        }
    }

    /// Seed `index` trains no more: in a batch, the others stop waiting for it.
    pub fn done(&self, index: usize) {
        if let Some(slot) = &self.batch {
            slot.leave(index);
        }
    }

    /// The seeds' batch, where they share one.
    pub fn batch(&self) -> Option<Arc<SeedBatch>> {
        self.batch.as_ref().and_then(SeedBatchSlot::batch)
    }
}

/// The agent the config names, its executor made by `make`.
/// The agent the config names, on the executor `make` lays out for its graph.
pub fn agent_from(
    config: &RunConfig,
    make: &dyn Fn(&Graph) -> crate::Result<Box<dyn Executor>>,
) -> Result<Box<dyn Agent>> {
    Ok(match config.algo.as_str() {
        "vdfp" => Box::new(VdfpAgent::new(config, make)?),
        "ddpg" => Box::new(crate::algo::ddpg::DdpgAgent::new(config, make)?),
        "ddsr" => Box::new(crate::algo::ddsr::DdsrAgent::new(config, make)?),
        "td3" => Box::new(crate::algo::td3::Td3Agent::new(config, make)?),
        "sac" => Box::new(crate::algo::sac::SacAgent::new(config, make)?),
        "ppo" | "a2c" => Box::new(crate::algo::ppo::PolicyGradientAgent::new(config, make)?),
        other => bail!("unknown algo {other:?}; known algorithms: {}", crate::config::ALGORITHMS.join(", ")),
    })
}

/// Refuses a model whose tensors need more than the memory they would live
/// in (the host's available memory for the CPU twins, `seeds` copies of
/// them for a group of seeds; the adapter's largest buffer for wgpu, where
/// each seed has its own), before anything is allocated, naming the bytes,
/// the largest tensors and the config's size keys. Returns one seed's bytes.
pub fn check_fits_memory(config: &RunConfig, graph: &Graph, resolved: &Resolved, seeds: usize) -> crate::Result<u64> {
    let per_seed = (graph.f32_len() as u64 + graph.u32_len() as u64) * 4;
    let (needed, limit, what) = match resolved {
        Resolved::NativeCpu => match available_memory() {
            Some(bytes) => (per_seed * seeds as u64, bytes, "the memory available on this machine"),
            None => return Ok(per_seed),
        },
        Resolved::Adapter(_, a) if seeds > 1 => {
            // A batch of seeds (`nn::seed_batch`) holds every seed's copy of a region in one buffer and binds them all.
            let needed = graph.arena_layout().largest_seed_buffer(seeds);
            let limit = a.max_storage_buffer_binding_size.min(a.max_buffer_size);
            if needed > limit {
                return Err(crate::Error::TooLarge(format!(
                    "{seeds} seeds of the {} model in one set of dispatches need {} for the copies of its largest \
                     tensor, more than the adapter binds ({}); train fewer seeds at once",
                    config.algo,
                    bytes_text(needed),
                    bytes_text(limit)
                )));
            }
            (per_seed, a.max_buffer_size, "the adapter's largest buffer")
        }
        Resolved::Adapter(_, a) => (per_seed, a.max_buffer_size, "the adapter's largest buffer"),
    };
    if needed <= limit {
        return Ok(per_seed);
    }
    if seeds > 1 && per_seed <= limit {
        return Err(crate::Error::TooLarge(format!(
            "{seeds} seeds of the {} model need {} ({} each), more than {what} ({}); train fewer seeds at once",
            config.algo,
            bytes_text(needed),
            bytes_text(per_seed),
            bytes_text(limit)
        )));
    }
    let mut largest: Vec<&(String, crate::nn::graph::T)> = graph.named().iter().collect();
    largest.sort_by_key(|(_, t)| std::cmp::Reverse(t.len));
    let largest: Vec<String> =
        largest.iter().take(3).map(|(name, t)| format!("{name} {}", bytes_text(t.len as u64 * 4))).collect();
    Err(crate::Error::TooLarge(format!(
        "the {} model's tensors need {}, more than {what} ({}); the largest are {}. Its sizes come from {}",
        config.algo,
        bytes_text(per_seed),
        bytes_text(limit),
        largest.join(", "),
        size_keys(config).join(", ")
    )))
}

/// The config's keys (with their values) that set tensor sizes: the
/// algorithm's whole-number settings (batch, replay, window and layer sizes).
fn size_keys(config: &RunConfig) -> Vec<String> {
    let Ok(toml::Value::Table(root)) = toml::from_str::<toml::Value>(&config.to_toml()) else { return Vec::new() };
    let Some(toml::Value::Table(section)) = root.get(&config.algo) else { return Vec::new() };
    let is_size = |v: &toml::Value| match v {
        toml::Value::Integer(n) => *n > 1,
        toml::Value::Array(items) => !items.is_empty() && items.iter().all(|i| i.is_integer()),
        _ => false,
    };
    let mut keys: Vec<(i64, String)> = section
        .iter()
        .filter(|(key, v)| {
            is_size(v)
                && !key.starts_with("min_")
                && !key.ends_with("_steps")
                && !key.ends_with("_every")
                && !key.ends_with("_until")
        })
        .map(|(key, v)| {
            let weight = match v {
                toml::Value::Integer(n) => *n,
                toml::Value::Array(items) => items.iter().filter_map(toml::Value::as_integer).sum(),
                _ => 0,
            };
            (weight, format!("{}.{key} = {v}", config.algo))
        })
        .collect();
    // The episode length sizes every per-episode buffer (a VDFP episode's windows, a rollout).
    if let Ok((_, params)) = config.task() {
        keys.push((
            params.max_episode_steps as i64,
            format!("env.params.max_episode_steps = {}", params.max_episode_steps),
        ));
    }
    keys.sort_by_key(|(w, _)| std::cmp::Reverse(*w));
    keys.into_iter().map(|(_, k)| k).collect()
}

/// `MemAvailable` from `/proc/meminfo`, in bytes (None where there is no such file).
fn available_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

pub fn bytes_text(bytes: u64) -> String {
    let gib = bytes as f64 / (1u64 << 30) as f64;
    if gib >= 1.0 { format!("{gib:.1} GiB") } else { format!("{:.1} MiB", bytes as f64 / (1u64 << 20) as f64) }
}

/// Runs `f` on a thread pool of its own for one of `seeds` seeds trained
/// at once: the process's threads shared out (at least one each), so that
/// the CPU twins' ops of K seeds run side by side on separate cores instead
/// of contending in one pool. The twins' bits do not depend on the thread
/// count.
pub fn in_seed_pool<R: Send>(seeds: usize, f: impl FnOnce() -> R + Send) -> Result<R> {
    let threads = (rayon::current_num_threads() / seeds.max(1)).max(1);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("seed pool {i}"))
        .build()
        .map_err(|e| anyhow::anyhow!("cannot start a seed's {threads} threads: {e}"))?;
    Ok(pool.install(f))
}
