//! Pipelines built once, bind groups built once, and a [`DispatchList`]: a fixed
//! list of kernel invocations recorded into one command encoder and submitted
//! with one `submit`, step after step (the closest wgpu gets to CUDA graphs).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use wgpu::util::DeviceExt;

use crate::error::{Error, Result};
use crate::gpu::shader::{self, BindingKind, Reflection};
use crate::gpu::{GpuContext, GpuTensor};

/// A compiled kernel: pipeline, bind group layout and what naga said about it.
pub struct Kernel {
    pub name: &'static str,
    pub pipeline: wgpu::ComputePipeline,
    pub layout: wgpu::BindGroupLayout,
    pub reflection: Reflection,
}

/// One recorded kernel invocation over fixed buffers.
pub struct Dispatch {
    pub kernel: Arc<Kernel>,
    pub bind_group: wgpu::BindGroup,
    pub workgroups: [u32; 3],
}

/// A fixed list of dispatches, replayed as one compute pass.
#[derive(Default)]
pub struct DispatchList {
    pub dispatches: Vec<Dispatch>,
}

impl DispatchList {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn push(&mut self, d: Dispatch) -> &mut Self {
        self.dispatches.push(d);
        self
    }

    pub fn extend(&mut self, ds: impl IntoIterator<Item = Dispatch>) -> &mut Self {
        self.dispatches.extend(ds);
        self
    }

    /// Records every dispatch, in order, into one compute pass of `encoder`.
    /// wgpu orders storage writes between dispatches of a pass.
    pub fn record(&self, encoder: &mut wgpu::CommandEncoder) {
        let mut pass =
            encoder.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("program"), timestamp_writes: None });
        for d in &self.dispatches {
            pass.set_pipeline(&d.kernel.pipeline);
            pass.set_bind_group(0, &d.bind_group, &[]);
            pass.dispatch_workgroups(d.workgroups[0], d.workgroups[1], d.workgroups[2]);
        }
    }
}

/// Device plus pipeline cache: what kernel constructors need.
pub struct Gpu {
    pub ctx: Arc<GpuContext>,
    cache: Mutex<HashMap<String, Arc<Kernel>>>,
    /// Compile every storage binding as `read_write` (see [`Gpu::for_arena`]).
    all_read_write: bool,
}

impl Gpu {
    pub fn new(ctx: Arc<GpuContext>) -> Self {
        Gpu { ctx, cache: Mutex::new(HashMap::new()), all_read_write: false }
    }

    /// A `Gpu` whose kernels bind views of one shared buffer: WebGPU forbids
    /// binding one buffer read-only and read-write in the same dispatch, but
    /// allows several read-write bindings, so every storage binding is
    /// compiled `read_write` (the kernels themselves are unchanged).
    pub fn for_arena(ctx: Arc<GpuContext>) -> Self {
        Gpu { ctx, cache: Mutex::new(HashMap::new()), all_read_write: true }
    }

    /// The compiled kernel `name` with `defines`, compiled on first use.
    pub fn kernel(&self, name: &'static str, defines: &[(&str, String)]) -> Result<Arc<Kernel>> {
        let mut defines = defines.to_vec();
        if self.all_read_write {
            defines.push((shader::ALL_READ_WRITE, "1".into()));
        }
        let defines = &defines[..];
        let key = format!("{name}{defines:?}");
        if let Some(k) = self.cache.lock().expect("pipeline cache").get(&key) {
            return Ok(k.clone());
        }
        let def = shader::kernel_def(name)?;
        let wgsl = shader::compose(&def, defines)?;
        let reflection = shader::reflect(name, &wgsl)?;
        let wg = reflection.workgroup_size;
        let limits = &self.ctx.limits;
        let invocations = wg[0] * wg[1] * wg[2];
        if invocations > limits.max_compute_invocations_per_workgroup {
            return Err(Error::Limit {
                kernel: def.name,
                what: "workgroup invocations",
                needed: invocations as u64,
                limit: limits.max_compute_invocations_per_workgroup as u64,
            });
        }
        if reflection.workgroup_memory > limits.max_compute_workgroup_storage_size {
            return Err(Error::Limit {
                kernel: def.name,
                what: "workgroup memory (bytes)",
                needed: reflection.workgroup_memory as u64,
                limit: limits.max_compute_workgroup_storage_size as u64,
            });
        }
        let entries: Vec<_> = reflection
            .bindings
            .iter()
            .enumerate()
            .map(|(i, kind)| wgpu::BindGroupLayoutEntry {
                binding: i as u32,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: match kind {
                        BindingKind::Uniform { .. } => wgpu::BufferBindingType::Uniform,
                        BindingKind::Storage { read_only } => {
                            wgpu::BufferBindingType::Storage { read_only: *read_only }
                        }
                    },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            })
            .collect();
        let device = &self.ctx.device;
        let kernel = self.ctx.scoped(&format!("compiling kernel {name}"), || {
            let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(name),
                source: wgpu::ShaderSource::Wgsl(wgsl.as_str().into()),
            });
            let layout = device
                .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor { label: Some(name), entries: &entries });
            let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some(name),
                bind_group_layouts: &[Some(&layout)],
                immediate_size: 0,
            });
            let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(name),
                layout: Some(&pipeline_layout),
                module: &module,
                entry_point: Some("main"),
                compilation_options: Default::default(),
                cache: None,
            });
            Kernel { name: def.name, pipeline, layout, reflection }
        })?;
        let kernel = Arc::new(kernel);
        self.cache.lock().expect("pipeline cache").insert(key, kernel.clone());
        Ok(kernel)
    }

    /// Builds one dispatch: `params` goes to binding 0 (a uniform made here, once),
    /// `buffers` to bindings 1.. in order. Checks the uniform's size and the
    /// number and access of the buffers against the shader's reflection.
    pub fn dispatch<P: bytemuck::Pod>(
        &self,
        kernel: &Arc<Kernel>,
        params: &P,
        buffers: &[&GpuTensor],
        workgroups: [u32; 3],
    ) -> Result<Dispatch> {
        let refl = &kernel.reflection;
        let name = kernel.name;
        match refl.bindings.first() {
            Some(BindingKind::Uniform { size }) if *size as usize == std::mem::size_of::<P>() => {}
            other => {
                return Err(Error::Shader {
                    name: name.into(),
                    message: format!(
                        "binding 0 is {other:?}, but the host passes {} bytes of params",
                        std::mem::size_of::<P>()
                    ),
                });
            }
        }
        if refl.bindings.len() != buffers.len() + 1 {
            return Err(Error::Shader {
                name: name.into(),
                message: format!(
                    "shader has {} buffer bindings, host passes {}",
                    refl.bindings.len() - 1,
                    buffers.len()
                ),
            });
        }
        let max = self.ctx.limits.max_compute_workgroups_per_dimension;
        if let Some(&w) = workgroups.iter().find(|&&w| w > max) {
            return Err(Error::Limit {
                kernel: name,
                what: "workgroups in one dimension",
                needed: w as u64,
                limit: max as u64,
            });
        }
        let device = &self.ctx.device;
        self.ctx.scoped(&format!("binding buffers of {name}"), || {
            let uniform = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(name),
                contents: bytemuck::bytes_of(params),
                usage: wgpu::BufferUsages::UNIFORM,
            });
            let mut entries = vec![wgpu::BindGroupEntry { binding: 0, resource: uniform.as_entire_binding() }];
            entries.extend(
                buffers
                    .iter()
                    .enumerate()
                    .map(|(i, t)| wgpu::BindGroupEntry { binding: i as u32 + 1, resource: t.binding() }),
            );
            let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some(name),
                layout: &kernel.layout,
                entries: &entries,
            });
            Dispatch { kernel: kernel.clone(), bind_group, workgroups }
        })
    }

    /// A 1-D problem of `n` items for a kernel with workgroup size `wg`, as a
    /// grid of at most 65535 workgroups per dimension (see common/index.wgsl).
    pub fn grid_1d(&self, n: usize, wg: u32) -> [u32; 3] {
        let groups = (n as u64).div_ceil(wg as u64).max(1);
        let max = self.ctx.limits.max_compute_workgroups_per_dimension as u64;
        if groups <= max { [groups as u32, 1, 1] } else { [max as u32, groups.div_ceil(max) as u32, 1] }
    }

    /// Records `program` into one encoder, submits it once and waits.
    pub fn run(&self, program: &DispatchList) -> Result<()> {
        self.submit(program)?;
        self.ctx.wait()
    }

    /// Records `program` into one encoder and submits it without waiting.
    pub fn submit(&self, program: &DispatchList) -> Result<()> {
        self.ctx.scoped("submitting a program", || {
            let mut encoder =
                self.ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("step") });
            program.record(&mut encoder);
            self.ctx.queue.submit([encoder.finish()]);
        })
    }

    /// Runs a single dispatch (tests and benchmarks).
    pub fn run_one(&self, d: Dispatch) -> Result<()> {
        let mut p = DispatchList::new();
        p.push(d);
        self.run(&p)
    }
}
