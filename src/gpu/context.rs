//! Adapter discovery and device choice, shared by every command.
//!
//! `--device` picks the executor: a hardware GPU adapter, wgpu's CPU adapter
//! (Mesa's lavapipe, or wgpu's fallback adapter), or the native CPU twins of
//! the kernels (no wgpu at all). `auto` prefers a hardware GPU and otherwise
//! takes the native CPU twins, the fastest path on a machine without a GPU.

use std::fmt;
use std::sync::Arc;

use crate::error::{Error, Result};

/// Which executor a command runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum DeviceChoice {
    /// A hardware GPU if there is one, else the native CPU twins.
    #[default]
    Auto,
    /// A hardware GPU adapter (discrete, integrated or virtual).
    Gpu,
    /// wgpu's CPU adapter: Mesa lavapipe or wgpu's fallback adapter.
    CpuAdapter,
    /// The native CPU twins of the kernels, without wgpu.
    Cpu,
}

impl fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.pad(match self {
            DeviceChoice::Auto => "auto",
            DeviceChoice::Gpu => "gpu",
            DeviceChoice::CpuAdapter => "cpu-adapter",
            DeviceChoice::Cpu => "cpu",
        })
    }
}

/// One adapter as wgpu reports it, with the limits that matter here.
#[derive(Debug, Clone)]
pub struct AdapterSummary {
    pub name: String,
    pub backend: wgpu::Backend,
    pub device_type: wgpu::DeviceType,
    pub driver: String,
    pub driver_info: String,
    pub max_buffer_size: u64,
    pub max_storage_buffer_binding_size: u64,
    pub max_compute_workgroups_per_dimension: u32,
    pub max_compute_invocations_per_workgroup: u32,
    pub max_compute_workgroup_storage_size: u32,
}

impl AdapterSummary {
    fn of(adapter: &wgpu::Adapter) -> Self {
        let info = adapter.get_info();
        let limits = adapter.limits();
        AdapterSummary {
            name: info.name,
            backend: info.backend,
            device_type: info.device_type,
            driver: info.driver,
            driver_info: info.driver_info,
            max_buffer_size: limits.max_buffer_size,
            max_storage_buffer_binding_size: limits.max_storage_buffer_binding_size,
            max_compute_workgroups_per_dimension: limits.max_compute_workgroups_per_dimension,
            max_compute_invocations_per_workgroup: limits.max_compute_invocations_per_workgroup,
            max_compute_workgroup_storage_size: limits.max_compute_workgroup_storage_size,
        }
    }

    /// A hardware GPU, as opposed to a CPU rasteriser or an unknown device.
    pub fn is_hardware(&self) -> bool {
        matches!(
            self.device_type,
            wgpu::DeviceType::DiscreteGpu | wgpu::DeviceType::IntegratedGpu | wgpu::DeviceType::VirtualGpu
        )
    }

    /// wgpu's CPU adapter (lavapipe reports `Cpu`).
    pub fn is_cpu_adapter(&self) -> bool {
        self.device_type == wgpu::DeviceType::Cpu
    }

    /// "name (backend, type)" for messages.
    pub fn label(&self) -> String {
        format!("{} ({:?}, {:?})", self.name, self.backend, self.device_type)
    }
}

/// What a [`DeviceChoice`] resolves to on this machine.
#[derive(Debug, Clone)]
pub enum Resolved {
    /// This adapter (index into [`list_adapters`]).
    Adapter(usize, AdapterSummary),
    /// The native CPU twins.
    NativeCpu,
}

/// The smallest device vdfp-gpu supports, limit by limit as wgpu reports
/// it: the least of Metal on Apple M1, DX12 at feature level 12_0 (resource
/// binding tier 2) and NVIDIA's Vulkan driver, for every limit the trainer
/// depends on (docs/install.md states it). The suite trains every algorithm
/// on lavapipe with its limits lowered to these.
pub fn minimum_device_limits() -> wgpu::Limits {
    wgpu::Limits {
        // DX12 tier 2: 64 UAVs across stages, which wgpu halves per stage and again between buffers and textures.
        max_storage_buffers_per_shader_stage: 16,
        // Metal's floor on macOS (M1's maxBufferLength is larger); DX12 binds up to 2 GiB, NVIDIA 4 GiB.
        max_buffer_size: 1 << 30,
        max_storage_buffer_binding_size: 1 << 30,
        // DX12's constant buffers.
        max_uniform_buffer_binding_size: 1 << 16,
        max_uniform_buffers_per_shader_stage: 12,
        // M1 and DX12 (NVIDIA: 48 KiB).
        max_compute_workgroup_storage_size: 32 << 10,
        max_compute_invocations_per_workgroup: 1024,
        max_compute_workgroup_size_x: 1024,
        max_compute_workgroup_size_y: 1024,
        max_compute_workgroup_size_z: 64,
        max_compute_workgroups_per_dimension: 65535,
        max_bind_groups: 4,
        ..wgpu::Limits::defaults()
    }
}

/// `limits` lowered to `to` wherever `to` is lower, for the limits
/// [`minimum_device_limits`] states.
pub fn lower_limits(limits: &mut wgpu::Limits, to: &wgpu::Limits) {
    macro_rules! lower {
        ($($field:ident),*) => { $(limits.$field = limits.$field.min(to.$field);)* };
    }
    lower!(
        max_storage_buffers_per_shader_stage,
        max_buffer_size,
        max_storage_buffer_binding_size,
        max_uniform_buffer_binding_size,
        max_uniform_buffers_per_shader_stage,
        max_compute_workgroup_storage_size,
        max_compute_invocations_per_workgroup,
        max_compute_workgroup_size_x,
        max_compute_workgroup_size_y,
        max_compute_workgroup_size_z,
        max_compute_workgroups_per_dimension,
        max_bind_groups
    );
}

fn instance() -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
    if desc.backends.is_empty() {
        desc.backends = wgpu::Backends::all();
    }
    wgpu::Instance::new(desc)
}

/// Every adapter wgpu sees on this machine, in enumeration order.
pub fn list_adapters() -> Vec<AdapterSummary> {
    let instance = instance();
    pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all())).iter().map(AdapterSummary::of).collect()
}

fn describe(adapters: &[AdapterSummary]) -> String {
    if adapters.is_empty() {
        "none (install a Vulkan driver; on Debian: scripts/setup.sh installs Mesa's lavapipe)".into()
    } else {
        adapters.iter().map(AdapterSummary::label).collect::<Vec<_>>().join("; ")
    }
}

/// Picks an adapter for `choice` from `adapters` (a pure function, so the
/// policy is tested without a machine that has each kind of adapter).
pub fn resolve(choice: DeviceChoice, adapters: &[AdapterSummary]) -> Result<Resolved> {
    // Vulkan first: on Linux it is the backend our kernels are tested on.
    let rank = |a: &AdapterSummary| (a.backend != wgpu::Backend::Vulkan) as u8;
    let pick = |pred: &dyn Fn(&AdapterSummary) -> bool| {
        adapters
            .iter()
            .enumerate()
            .filter(|(_, a)| pred(a))
            .min_by_key(|(_, a)| rank(a))
            .map(|(i, a)| Resolved::Adapter(i, a.clone()))
    };
    let no_adapter = || Error::NoAdapter { requested: choice.to_string(), available: describe(adapters) };
    match choice {
        DeviceChoice::Cpu => Ok(Resolved::NativeCpu),
        DeviceChoice::Auto => Ok(pick(&|a| a.is_hardware()).unwrap_or(Resolved::NativeCpu)),
        DeviceChoice::Gpu => pick(&|a| a.is_hardware()).ok_or_else(no_adapter),
        DeviceChoice::CpuAdapter => pick(&|a| a.is_cpu_adapter()).ok_or_else(no_adapter),
    }
}

/// An open wgpu device and queue with the adapter they came from.
pub struct GpuContext {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub adapter: AdapterSummary,
    pub limits: wgpu::Limits,
    /// Mappable buffers that readbacks copy into, reused across reads
    /// instead of one created per read (see `tensor.rs`).
    pub(crate) staging: std::sync::Mutex<Vec<wgpu::Buffer>>,
    /// Nanoseconds the host has spent recording work
    /// ([`recording`](Self::recording)).
    host_recording_ns: std::sync::atomic::AtomicU64,
    /// Kernels clamp every index into range instead of wgpu's reading zero
    /// out of bounds ([`clamping_out_of_bounds`](Self::clamping_out_of_bounds)).
    pub clamps_indices: bool,
}

impl GpuContext {
    /// Opens the adapter `choice` resolves to. Fails for a choice that
    /// resolves to the native CPU twins (they need no context).
    pub fn new(choice: DeviceChoice) -> Result<Arc<GpuContext>> {
        Self::with_limits(choice, |_| {})
    }

    /// [`new`](Self::new), with every kernel compiled to clamp its buffer
    /// indices into range (`shader::spirv_clamped`), as Metal and DX12 treat
    /// accesses out of bounds, where wgpu's Vulkan path reads zero and skips
    /// the write: the same results as a default context show that no
    /// kernel relies on either.
    pub fn clamping_out_of_bounds(choice: DeviceChoice) -> Result<Arc<GpuContext>> {
        let ctx = Self::with_limits(choice, |_| {})?;
        let mut ctx = Arc::into_inner(ctx).expect("a context no one else holds yet");
        ctx.clamps_indices = true;
        Ok(Arc::new(ctx))
    }

    /// [`new`](Self::new), with the device's limits lowered by `lower` from
    /// the adapter's own (a smaller adapter's, to check what runs there).
    pub fn with_limits(choice: DeviceChoice, lower: impl FnOnce(&mut wgpu::Limits)) -> Result<Arc<GpuContext>> {
        let instance = instance();
        let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
        let summaries: Vec<_> = adapters.iter().map(AdapterSummary::of).collect();
        match resolve(choice, &summaries)? {
            Resolved::NativeCpu => Err(Error::Unsupported(format!(
                "--device {choice} resolves to the native CPU executor, which has no wgpu context; adapters: {}",
                describe(&summaries)
            ))),
            Resolved::Adapter(index, summary) => Self::open(&adapters[index], summary, lower),
        }
    }

    fn open(
        adapter: &wgpu::Adapter,
        summary: AdapterSummary,
        lower: impl FnOnce(&mut wgpu::Limits),
    ) -> Result<Arc<GpuContext>> {
        // Ask for the adapter's own limits: big storage buffers for replay data.
        let mut limits = adapter.limits();
        lower(&mut limits);
        let desc = wgpu::DeviceDescriptor {
            label: Some("vdfp-gpu"),
            required_features: wgpu::Features::empty(),
            required_limits: limits.clone(),
            ..Default::default()
        };
        let (device, queue) = pollster::block_on(adapter.request_device(&desc))
            .map_err(|source| Error::RequestDevice { adapter: summary.label(), source })?;
        // Errors are captured by error scopes where they can happen; anything
        // else is reported instead of aborting the process.
        device.on_uncaptured_error(Arc::new(|e: wgpu::Error| crate::note!("vdfp-gpu: uncaptured GPU error: {e}")));
        Ok(Arc::new(GpuContext {
            device,
            queue,
            adapter: summary,
            limits,
            staging: Default::default(),
            host_recording_ns: Default::default(),
            clamps_indices: false,
        }))
    }

    /// Runs `f`, counting its time as the host's recording: building the
    /// command buffers of uploads, programs not recorded ahead and readback
    /// copies, the work the stepping thread does between the GPU's results.
    /// The submits themselves are not counted (a CPU adapter such as
    /// lavapipe runs the work inside them), nor waits for the GPU, nor the
    /// helper thread's recording ahead.
    pub fn recording<T>(&self, f: impl FnOnce() -> T) -> T {
        let began = std::time::Instant::now();
        let value = f();
        let ns = began.elapsed().as_nanos() as u64;
        self.host_recording_ns.fetch_add(ns, std::sync::atomic::Ordering::Relaxed);
        value
    }

    /// The host's recording time so far ([`recording`](Self::recording)), in
    /// nanoseconds: this context's, so all seeds' where seeds share one.
    pub fn host_recording_ns(&self) -> u64 {
        self.host_recording_ns.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Runs `f` inside a validation + out-of-memory error scope and turns a
    /// captured error into [`Error::Gpu`] naming `context`.
    pub fn scoped<T>(&self, context: &str, f: impl FnOnce() -> T) -> Result<T> {
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let validation = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let value = f();
        let v = pollster::block_on(validation.pop());
        let o = pollster::block_on(oom.pop());
        match v.or(o) {
            Some(e) => Err(Error::Gpu { context: context.into(), message: e.to_string() }),
            None => Ok(value),
        }
    }

    /// Blocks until all submitted work has finished.
    pub fn wait(&self) -> Result<()> {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map(|_| ())
            .map_err(|e| Error::Gpu { context: "waiting for the device".into(), message: e.to_string() })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn adapter(name: &str, backend: wgpu::Backend, device_type: wgpu::DeviceType) -> AdapterSummary {
        AdapterSummary {
            name: name.into(),
            backend,
            device_type,
            driver: String::new(),
            driver_info: String::new(),
            max_buffer_size: 1 << 30,
            max_storage_buffer_binding_size: 1 << 27,
            max_compute_workgroups_per_dimension: 65535,
            max_compute_invocations_per_workgroup: 256,
            max_compute_workgroup_storage_size: 16384,
        }
    }

    #[test]
    fn auto_prefers_hardware_gpu_then_native_cpu() {
        let lavapipe = adapter("llvmpipe", wgpu::Backend::Vulkan, wgpu::DeviceType::Cpu);
        let gpu = adapter("H100", wgpu::Backend::Vulkan, wgpu::DeviceType::DiscreteGpu);
        assert!(matches!(resolve(DeviceChoice::Auto, std::slice::from_ref(&lavapipe)).unwrap(), Resolved::NativeCpu));
        match resolve(DeviceChoice::Auto, &[lavapipe.clone(), gpu]).unwrap() {
            Resolved::Adapter(1, a) => assert_eq!(a.name, "H100"),
            other => panic!("{other:?}"),
        }
        assert!(matches!(resolve(DeviceChoice::CpuAdapter, &[lavapipe]).unwrap(), Resolved::Adapter(0, _)));
    }

    #[test]
    fn missing_adapter_names_the_ones_that_exist() {
        let lavapipe = adapter("llvmpipe (LLVM 19)", wgpu::Backend::Vulkan, wgpu::DeviceType::Cpu);
        let err = resolve(DeviceChoice::Gpu, &[lavapipe]).unwrap_err().to_string();
        assert!(err.contains("--device gpu") && err.contains("llvmpipe (LLVM 19)"), "{err}");
        let err = resolve(DeviceChoice::CpuAdapter, &[]).unwrap_err().to_string();
        assert!(err.contains("none"), "{err}");
    }

    #[test]
    fn vulkan_is_preferred_among_equals() {
        let gl = adapter("gl", wgpu::Backend::Gl, wgpu::DeviceType::IntegratedGpu);
        let vk = adapter("vk", wgpu::Backend::Vulkan, wgpu::DeviceType::IntegratedGpu);
        assert!(matches!(resolve(DeviceChoice::Gpu, &[gl, vk]).unwrap(), Resolved::Adapter(1, _)));
    }
}
