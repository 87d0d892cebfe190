//! Pipelines built once, bind groups built once, and a [`DispatchList`]: a fixed
//! list of kernel invocations recorded into command buffers and submitted
//! with one `submit`, step after step (the closest wgpu gets to CUDA graphs).
//!
//! Barriers: wgpu tracks each buffer's use, and before a dispatch it puts a
//! barrier wherever a buffer bound there was written earlier in the command
//! buffer, or is written there after an earlier use. A barrier waits for
//! all the work before it, so within one command buffer a level of
//! independent dispatches whose inputs were written earlier would still run
//! one at a time. A list ordered by dependency level is therefore recorded
//! as one command buffer per level: wgpu resolves a command buffer's first
//! use of each buffer at the submit, in one barrier before it, so a level
//! costs one barrier and its dispatches run together.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use wgpu::util::DeviceExt;

use crate::error::{Error, Result};
use crate::gpu::shader::{self, BindingKind, Reflection};
use crate::gpu::{GpuContext, GpuTensor};

/// A compiled kernel: pipeline, bind group layout and what naga said about it.
pub struct Kernel {
    pub name: &'static str,
    /// The defines it was composed with.
    pub defines: Vec<(String, String)>,
    pub pipeline: wgpu::ComputePipeline,
    pub layout: wgpu::BindGroupLayout,
    pub reflection: Reflection,
}

/// One recorded kernel invocation over fixed buffers.
pub struct Dispatch {
    pub kernel: Arc<Kernel>,
    pub bind_group: wgpu::BindGroup,
    pub workgroups: [u32; 3],
    /// The storage buffers it binds, each once: (identity, written).
    pub uses: Vec<(BufferId, bool)>,
    /// What it was built from, so that dispatches of several seeds can be
    /// merged into one ([`Gpu::merge_seeds`]): its params and its buffers.
    pub params: Vec<u8>,
    pub buffers: Vec<GpuTensor>,
}

/// A buffer's identity (its allocation's address), for barrier accounting.
pub type BufferId = usize;

/// The copy of a program's result into a mappable buffer, recorded with
/// the program ([`DispatchList::record_with`]).
#[derive(Clone)]
pub struct Readback {
    pub src: GpuTensor,
    /// `MAP_READ | COPY_DST`, at least `src.bytes()` long.
    pub staging: Arc<wgpu::Buffer>,
}

/// A fixed list of dispatches, replayed in one submit.
#[derive(Default)]
pub struct DispatchList {
    pub dispatches: Vec<Dispatch>,
    /// Where each dependency level starts in `dispatches` (ascending, from 0),
    /// each recorded as a command buffer of its own; empty: one command
    /// buffer for the whole list.
    pub level_starts: Vec<usize>,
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

    /// `dispatches` ordered by their dependency `levels` (one per dispatch;
    /// a dispatch's level is above every level it waits for), stably within
    /// a level, with a command buffer per level where `buffer_per_level`,
    /// else one for the whole list.
    pub fn by_level(dispatches: Vec<Dispatch>, levels: &[usize], buffer_per_level: bool) -> Self {
        assert_eq!(dispatches.len(), levels.len(), "a level per dispatch");
        let mut order: Vec<(usize, Dispatch)> = levels.iter().copied().zip(dispatches).collect();
        order.sort_by_key(|(level, _)| *level);
        let level_starts = match buffer_per_level {
            true => (0..order.len()).filter(|&i| i == 0 || order[i].0 != order[i - 1].0).collect(),
            false => Vec::new(),
        };
        DispatchList { dispatches: order.into_iter().map(|(_, d)| d).collect(), level_starts }
    }

    /// The dispatches of each command buffer, in order.
    fn command_buffers(&self) -> impl Iterator<Item = &[Dispatch]> {
        let starts: &[usize] = if self.level_starts.is_empty() { &[0] } else { &self.level_starts };
        let ends = starts.iter().skip(1).copied().chain([self.dispatches.len()]);
        starts.iter().zip(ends).map(|(&a, b)| &self.dispatches[a..b]).filter(|ds| !ds.is_empty())
    }

    /// Records the list: one command buffer per level, one compute pass each.
    /// wgpu orders storage writes between dispatches of a pass, and between
    /// command buffers of a submit.
    pub fn record(&self, device: &wgpu::Device) -> Vec<wgpu::CommandBuffer> {
        self.record_with(device, None)
    }

    /// [`record`](Self::record), with `readback`'s copy after the last
    /// dispatch, in the last command buffer: a program and the readback of
    /// its result recorded together, ahead of the step that needs them.
    pub fn record_with(&self, device: &wgpu::Device, readback: Option<&Readback>) -> Vec<wgpu::CommandBuffer> {
        let groups: Vec<&[Dispatch]> = self.command_buffers().collect();
        if groups.is_empty() && readback.is_none() {
            return Vec::new();
        }
        // An empty list with a readback records the copy alone.
        let count = groups.len().max(1);
        (0..count)
            .map(|i| {
                let mut encoder =
                    device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("level") });
                if let Some(dispatches) = groups.get(i) {
                    let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                        label: Some("level"),
                        timestamp_writes: None,
                    });
                    for d in *dispatches {
                        pass.set_pipeline(&d.kernel.pipeline);
                        pass.set_bind_group(0, &d.bind_group, &[]);
                        pass.dispatch_workgroups(d.workgroups[0], d.workgroups[1], d.workgroups[2]);
                    }
                }
                if i + 1 == count
                    && let Some(r) = readback
                {
                    encoder.copy_buffer_to_buffer(&r.src.buffer, r.src.offset, &r.staging, 0, r.src.bytes());
                }
                encoder.finish()
            })
            .collect()
    }

    /// How many command buffers [`record`](Self::record) makes.
    pub fn command_buffer_count(&self) -> usize {
        self.command_buffers().count()
    }

    /// The barrier points one run of the list has, replayed step after
    /// step, by wgpu's rules (see the module docs): a barrier before a
    /// command buffer where a buffer it uses first was written by the run
    /// before it, or is written after an earlier use; and one before a
    /// dispatch where a buffer it binds was written earlier in the same
    /// command buffer, or is written after an earlier use there. Read-only
    /// use after read-only use needs none.
    pub fn barrier_points(&self) -> usize {
        // Uses after the previous command buffers (after a run before this one, at first).
        let mut device: HashMap<BufferId, bool> = HashMap::new();
        let mut points = 0;
        // Before the first run nothing is known: the steady state is the second run's.
        for _run in 0..2 {
            points = 0;
            for dispatches in self.command_buffers() {
                let mut first: HashMap<BufferId, bool> = HashMap::new();
                let mut last: HashMap<BufferId, bool> = HashMap::new();
                for d in dispatches {
                    let hazard = d.uses.iter().any(|(b, w)| last.get(b).is_some_and(|&was_w| was_w || *w));
                    points += hazard as usize;
                    for &(b, w) in &d.uses {
                        first.entry(b).or_insert(w);
                        last.insert(b, w);
                    }
                }
                let hazard = first.iter().any(|(b, w)| device.get(b).is_some_and(|&was_w| was_w || *w));
                points += hazard as usize;
                device.extend(last);
            }
        }
        points
    }
}

/// `kernel`'s bind group: `params` at binding 0, `buffers` at 1.., and a
/// seed-batched variant's offsets `table` after them.
fn bind_group<'a>(
    device: &wgpu::Device,
    kernel: &Kernel,
    params: &wgpu::Buffer,
    buffers: impl Iterator<Item = &'a GpuTensor>,
    table: Option<&wgpu::Buffer>,
) -> wgpu::BindGroup {
    let mut entries = vec![wgpu::BindGroupEntry { binding: 0, resource: params.as_entire_binding() }];
    for (i, t) in buffers.enumerate() {
        entries.push(wgpu::BindGroupEntry { binding: i as u32 + 1, resource: t.binding() });
    }
    if let Some(table) = table {
        entries.push(wgpu::BindGroupEntry { binding: entries.len() as u32, resource: table.as_entire_binding() });
    }
    device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some(kernel.name),
        layout: &kernel.layout,
        entries: &entries,
    })
}

/// Device plus pipeline cache: what kernel constructors need.
pub struct Gpu {
    pub ctx: Arc<GpuContext>,
    cache: Mutex<HashMap<String, Arc<Kernel>>>,
}

impl Gpu {
    pub fn new(ctx: Arc<GpuContext>) -> Self {
        Gpu { ctx, cache: Mutex::new(HashMap::new()) }
    }

    /// The compiled kernel `name` with `defines`, compiled on first use.
    pub fn kernel(&self, name: &'static str, defines: &[(&str, String)]) -> Result<Arc<Kernel>> {
        let key = format!("{name}{defines:?}");
        if let Some(k) = self.cache.lock().expect("pipeline cache").get(&key) {
            return Ok(k.clone());
        }
        let def = shader::kernel_def(name)?;
        if !shader::variants(name).iter().any(|v| v.as_slice() == defines) {
            return Err(Error::Shader {
                name: name.into(),
                message: format!("no variant with the defines {defines:?} (gpu::shader::variants lists them)"),
            });
        }
        let wgsl = shader::compose(&def, defines)?;
        let reflection = shader::reflect(name, &wgsl)?;
        let wg = reflection.workgroup_size;
        let limits = &self.ctx.limits;
        let invocations = wg[0] * wg[1] * wg[2];
        let storage = reflection.bindings.iter().filter(|b| matches!(b, BindingKind::Storage { .. })).count() as u32;
        let within = |what: &'static str, needed: u32, limit: u32| match needed > limit {
            true => Err(Error::Limit { kernel: def.name, what, needed: needed as u64, limit: limit as u64 }),
            false => Ok(()),
        };
        within("workgroup invocations", invocations, limits.max_compute_invocations_per_workgroup)?;
        within("storage buffers in one shader stage", storage, limits.max_storage_buffers_per_shader_stage)?;
        within("workgroup memory (bytes)", reflection.workgroup_memory, limits.max_compute_workgroup_storage_size)?;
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
        let clamped = if self.ctx.clamps_indices { Some(shader::spirv_clamped(name, &wgsl)?) } else { None };
        let kernel = self.ctx.scoped(&format!("compiling kernel {name}"), || {
            let source = match &clamped {
                Some(words) => wgpu::ShaderSource::SpirV(words.as_slice().into()),
                None => wgpu::ShaderSource::Wgsl(wgsl.as_str().into()),
            };
            let module = device.create_shader_module(wgpu::ShaderModuleDescriptor { label: Some(name), source });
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
            Kernel {
                name: def.name,
                defines: defines.iter().map(|(k, v)| (k.to_string(), v.clone())).collect(),
                pipeline,
                layout,
                reflection,
            }
        })?;
        let kernel = Arc::new(kernel);
        self.cache.lock().expect("pipeline cache").insert(key, kernel.clone());
        Ok(kernel)
    }

    /// `kernel` with every storage binding compiled `read_write`: WebGPU
    /// forbids binding one buffer read-only and read-write in one dispatch
    /// but allows several read-write bindings, so a dispatch that reads one
    /// part of a buffer and writes another (an LSTM step over one sequence
    /// tensor) binds this variant.
    fn all_read_write(&self, kernel: &Arc<Kernel>) -> Result<Arc<Kernel>> {
        let mut defines: Vec<(&str, String)> = kernel.defines.iter().map(|(k, v)| (k.as_str(), v.clone())).collect();
        if defines.iter().any(|(k, _)| *k == shader::ALL_READ_WRITE) {
            return Ok(kernel.clone());
        }
        defines.push((shader::ALL_READ_WRITE, "1".into()));
        self.kernel(kernel.name, &defines)
    }

    /// Builds one dispatch: `params` goes to binding 0 (a uniform made here, once),
    /// `buffers` to bindings 1.. in order. Checks the uniform's size and the
    /// number and access of the buffers against the shader's reflection.
    /// Each buffer is bound as the shader declares it (read-only where it
    /// only reads), but where one buffer is bound both ways the dispatch
    /// takes the kernel's all-read-write variant.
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
        let writes = |kernel: &Kernel, i: usize| {
            matches!(kernel.reflection.bindings[i + 1], BindingKind::Storage { read_only: false })
        };
        let same = |a: &GpuTensor, b: &GpuTensor| Arc::ptr_eq(&a.buffer, &b.buffer);
        let mixed = buffers.iter().enumerate().any(|(i, a)| {
            buffers.iter().enumerate().any(|(j, b)| same(a, b) && writes(kernel, i) && !writes(kernel, j))
        });
        let kernel = if mixed { &self.all_read_write(kernel)? } else { kernel };
        let mut uses: Vec<(BufferId, bool)> = Vec::new();
        for (i, t) in buffers.iter().enumerate() {
            let id = Arc::as_ptr(&t.buffer) as BufferId;
            match uses.iter_mut().find(|(b, _)| *b == id) {
                Some((_, w)) => *w |= writes(kernel, i),
                None => uses.push((id, writes(kernel, i))),
            }
        }
        let device = &self.ctx.device;
        self.ctx.scoped(&format!("binding buffers of {name}"), || {
            let uniform = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(name),
                contents: bytemuck::bytes_of(params),
                usage: wgpu::BufferUsages::UNIFORM,
            });
            let bind_group = bind_group(device, kernel, &uniform, buffers.iter().copied(), None);
            Dispatch {
                kernel: kernel.clone(),
                bind_group,
                workgroups,
                uses,
                params: bytemuck::bytes_of(params).to_vec(),
                buffers: buffers.iter().map(|&t| t.clone()).collect(),
            }
        })
    }

    /// One dispatch that does what `per_seed` do, one dispatch per seed of
    /// the same kernel over its seed's copies of the same tensors: the
    /// kernel's seed-batched variant ([`shader::seed_batched`]) with the
    /// seeds as the grid's z. Each binding spans every seed's view (all in
    /// one buffer, or the same view for all), and a table gives each seed's
    /// offset within it; the seeds' params go in one storage buffer. Each
    /// seed computes exactly what its own dispatch does.
    pub fn merge_seeds(&self, per_seed: &[&Dispatch]) -> Result<Dispatch> {
        let first = per_seed
            .first()
            .ok_or_else(|| Error::Shader { name: "merge_seeds".into(), message: "no dispatches to merge".into() })?;
        let name = first.kernel.name;
        let fail = |message: String| Error::Shader { name: name.into(), message: format!("merging seeds: {message}") };
        let same_buffer = |a: &GpuTensor, b: &GpuTensor| Arc::ptr_eq(&a.buffer, &b.buffer);
        for d in per_seed {
            if !Arc::ptr_eq(&d.kernel, &first.kernel) || d.workgroups != first.workgroups {
                return Err(fail(format!("{} and {} differ in kernel or grid", d.kernel.name, name)));
            }
            if d.buffers.len() != first.buffers.len() || d.params.len() != first.params.len() {
                return Err(fail("the dispatches bind different things".into()));
            }
            if let Some(i) = (0..d.buffers.len()).find(|&i| !same_buffer(&d.buffers[i], &first.buffers[i])) {
                return Err(fail(format!("binding {} lies in different buffers for different seeds", i + 1)));
            }
        }
        if first.workgroups[2] != 1 {
            return Err(fail("the kernel uses the grid's z itself".into()));
        }
        let mut defines: Vec<(&str, String)> =
            first.kernel.defines.iter().map(|(k, v)| (k.as_str(), v.clone())).collect();
        defines.push((shader::SEEDS, "1".into()));
        let kernel = self.kernel(name, &defines)?;
        let strides = &kernel.reflection.element_strides;
        let params_stride = strides[0] as usize;
        let mut params = vec![0u8; params_stride * per_seed.len()];
        for (s, d) in per_seed.iter().enumerate() {
            params[s * params_stride..s * params_stride + d.params.len()].copy_from_slice(&d.params);
        }
        // Each binding: the range from the lowest seed's view to the highest's end.
        let bindings = first.buffers.len();
        let mut views = Vec::with_capacity(bindings);
        let mut offsets = vec![0u32; bindings * per_seed.len()];
        for b in 0..bindings {
            let lo = per_seed.iter().map(|d| d.buffers[b].offset).min().expect("seeds");
            let hi = per_seed.iter().map(|d| d.buffers[b].offset + d.buffers[b].bytes()).max().expect("seeds");
            let stride = strides[b + 1].max(4) as u64;
            for (s, d) in per_seed.iter().enumerate() {
                let rel = d.buffers[b].offset - lo;
                if rel % stride != 0 {
                    return Err(fail(format!("binding {} of a seed is not on a {stride}-byte element", b + 1)));
                }
                offsets[s * bindings + b] = (rel / stride) as u32;
            }
            views.push(GpuTensor {
                buffer: first.buffers[b].buffer.clone(),
                offset: lo,
                len: ((hi - lo) / 4) as usize,
                dtype: first.buffers[b].dtype,
            });
        }
        let workgroups = [first.workgroups[0], first.workgroups[1], per_seed.len() as u32];
        let max = self.ctx.limits.max_compute_workgroups_per_dimension;
        if workgroups[2] > max {
            return Err(Error::Limit {
                kernel: name,
                what: "seeds in one dispatch",
                needed: workgroups[2] as u64,
                limit: max as u64,
            });
        }
        let device = &self.ctx.device;
        self.ctx.scoped(&format!("binding buffers of {name} for {} seeds", per_seed.len()), || {
            let storage = |label: &str, contents: &[u8]| {
                device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                    label: Some(label),
                    contents,
                    usage: wgpu::BufferUsages::STORAGE,
                })
            };
            let params_buffer = storage("seed params", &params);
            let table = storage("seed offsets", bytemuck::cast_slice(&offsets));
            let bind_group = bind_group(device, &kernel, &params_buffer, views.iter(), Some(&table));
            Dispatch {
                kernel: kernel.clone(),
                bind_group,
                workgroups,
                uses: first.uses.clone(),
                params,
                buffers: views,
            }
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

    /// Records `program` and submits it without waiting.
    pub fn submit(&self, program: &DispatchList) -> Result<()> {
        self.ctx.scoped("submitting a program", || {
            self.ctx.queue.submit(program.record(&self.ctx.device));
        })
    }

    /// Runs a single dispatch (tests and benchmarks).
    pub fn run_one(&self, d: Dispatch) -> Result<()> {
        let mut p = DispatchList::new();
        p.push(d);
        self.run(&p)
    }
}
