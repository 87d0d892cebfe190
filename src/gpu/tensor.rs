//! Device buffers: a [`GpuTensor`] is a typed view (offset and length) into a
//! storage buffer, so a whole parameter set can live in one buffer (one Adam
//! dispatch updates it) while each layer binds its own slice.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::GpuContext;

/// Element type of a tensor; every kernel works on 4-byte words.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DType {
    F32,
    U32,
}

/// A view of `len` 4-byte elements at byte `offset` in a storage buffer.
#[derive(Debug, Clone)]
pub struct GpuTensor {
    pub buffer: Arc<wgpu::Buffer>,
    pub offset: u64,
    pub len: usize,
    pub dtype: DType,
}

impl GpuTensor {
    /// Size of the view in bytes.
    pub fn bytes(&self) -> u64 {
        self.len as u64 * 4
    }

    pub(crate) fn binding(&self) -> wgpu::BindingResource<'_> {
        wgpu::BindingResource::Buffer(wgpu::BufferBinding {
            buffer: &self.buffer,
            offset: self.offset,
            size: wgpu::BufferSize::new(self.bytes()),
        })
    }
}

const STORAGE_USAGE: wgpu::BufferUsages =
    wgpu::BufferUsages::STORAGE.union(wgpu::BufferUsages::COPY_SRC).union(wgpu::BufferUsages::COPY_DST);

/// The work submitted with a readback ([`GpuContext::submit_and_read`]).
pub enum Work {
    Nothing,
    /// Command buffers to submit before the copies (programs, recorded ahead or just now).
    Recorded(Vec<wgpu::CommandBuffer>),
}

impl GpuContext {
    /// A zero-filled storage buffer of `len` elements.
    pub fn tensor(&self, label: &str, len: usize, dtype: DType) -> Result<GpuTensor> {
        let views = self.tensors(label, &[len], dtype)?;
        Ok(views.into_iter().next().expect("one view"))
    }

    /// One buffer holding several views, each aligned to the adapter's minimum
    /// storage-binding offset so each can be bound on its own.
    pub fn tensors(&self, label: &str, lens: &[usize], dtype: DType) -> Result<Vec<GpuTensor>> {
        if let Some(i) = lens.iter().position(|&l| l == 0) {
            return Err(crate::error::shape_error(
                "tensor",
                format!("view {i} of {label} has zero elements"),
                format!("{lens:?}"),
            ));
        }
        let align = self.limits.min_storage_buffer_offset_alignment as u64;
        let mut offsets = Vec::with_capacity(lens.len());
        let mut end = 0u64;
        for &len in lens {
            offsets.push(end);
            end = (end + len as u64 * 4).div_ceil(align) * align;
        }
        let biggest = lens.iter().map(|&l| l as u64 * 4).max().unwrap_or(0);
        if biggest > self.limits.max_storage_buffer_binding_size {
            return Err(Error::Limit {
                kernel: "tensor",
                what: "a storage binding",
                needed: biggest,
                limit: self.limits.max_storage_buffer_binding_size,
            });
        }
        if end > self.limits.max_buffer_size {
            return Err(Error::Limit {
                kernel: "tensor",
                what: "a buffer",
                needed: end,
                limit: self.limits.max_buffer_size,
            });
        }
        let buffer = self.scoped(&format!("allocating {label} ({end} bytes)"), || {
            self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: end.max(4),
                usage: STORAGE_USAGE,
                mapped_at_creation: false,
            })
        })?;
        let buffer = Arc::new(buffer);
        Ok(offsets
            .into_iter()
            .zip(lens)
            .map(|(offset, &len)| GpuTensor { buffer: buffer.clone(), offset, len, dtype })
            .collect())
    }

    /// A new tensor holding `data`.
    pub fn tensor_from(&self, label: &str, data: &[f32]) -> Result<GpuTensor> {
        let t = self.tensor(label, data.len(), DType::F32)?;
        self.write(&t, data)?;
        Ok(t)
    }

    /// A new u32 tensor holding `data`.
    pub fn tensor_from_u32(&self, label: &str, data: &[u32]) -> Result<GpuTensor> {
        let t = self.tensor(label, data.len(), DType::U32)?;
        self.write_u32(&t, data)?;
        Ok(t)
    }

    pub(crate) fn check_len(t: &GpuTensor, len: usize, what: &str) -> Result<()> {
        if t.len != len {
            return Err(crate::error::shape_error(
                "tensor",
                format!("{what}: host data has {len} elements"),
                format!("tensor has {}", t.len),
            ));
        }
        Ok(())
    }

    /// Uploads `data` into the view (queued; ordered before the next submit).
    pub fn write(&self, t: &GpuTensor, data: &[f32]) -> Result<()> {
        Self::check_len(t, data.len(), "write")?;
        self.queue.write_buffer(&t.buffer, t.offset, bytemuck::cast_slice(data));
        Ok(())
    }

    /// Uploads u32 `data` into the view.
    pub fn write_u32(&self, t: &GpuTensor, data: &[u32]) -> Result<()> {
        Self::check_len(t, data.len(), "write")?;
        self.queue.write_buffer(&t.buffer, t.offset, bytemuck::cast_slice(data));
        Ok(())
    }

    /// Copies the view back to the host, waiting for all work before it.
    pub fn read(&self, t: &GpuTensor) -> Result<Vec<f32>> {
        Ok(bytemuck::cast_slice(&self.read_bytes(t)?).to_vec())
    }

    /// Copies a u32 view back to the host.
    pub fn read_u32(&self, t: &GpuTensor) -> Result<Vec<u32>> {
        Ok(bytemuck::cast_slice(&self.read_bytes(t)?).to_vec())
    }

    /// Copies several views back in one submit and one wait.
    pub fn read_many(&self, ts: &[GpuTensor]) -> Result<Vec<Vec<f32>>> {
        self.submit_and_read_many(Work::Nothing, ts)
    }

    /// Submits `work` and copies several views back after it, in one submit and one wait.
    pub fn submit_and_read_many(&self, work: Work, ts: &[GpuTensor]) -> Result<Vec<Vec<f32>>> {
        let views: Vec<&GpuTensor> = ts.iter().collect();
        let bytes = self.submit_and_read_all(work, &views)?;
        Ok(bytes.iter().map(|b| bytemuck::pod_collect_to_vec(b)).collect())
    }

    fn read_bytes(&self, t: &GpuTensor) -> Result<Vec<u8>> {
        self.submit_and_read(Work::Nothing, t)
    }

    /// Submits `work` and the copy of `t` into a staging buffer at once,
    /// and returns `t`'s bytes: a program and the readback of its result
    /// cost one submit.
    pub fn submit_and_read(&self, work: Work, t: &GpuTensor) -> Result<Vec<u8>> {
        let mut bytes = self.submit_and_read_all(work, &[t])?;
        Ok(bytes.pop().expect("one tensor read"))
    }

    /// Submits `work` and the copies of `ts`, one after another, into one
    /// staging buffer, waits once and returns each
    /// tensor's bytes.
    fn submit_and_read_all(&self, work: Work, ts: &[&GpuTensor]) -> Result<Vec<Vec<u8>>> {
        let what = || match ts {
            [t] => format!("a tensor of {} elements", t.len),
            _ => format!("{} tensors", ts.len()),
        };
        let total: u64 = ts.iter().map(|t| t.bytes()).sum();
        let (staging, copies) = self.recording(|| {
            let staging = self.take_staging(total);
            let mut encoder = self.device.create_command_encoder(&Default::default());
            let mut at = 0;
            for t in ts {
                encoder.copy_buffer_to_buffer(&t.buffer, t.offset, &staging, at, t.bytes());
                at += t.bytes();
            }
            (staging, encoder.finish())
        });
        let recorded = match work {
            Work::Nothing => Vec::new(),
            Work::Recorded(buffers) => buffers,
        };
        self.queue.submit(recorded.into_iter().chain([copies]));
        if total == 0 {
            self.return_staging(staging);
            return Ok(ts.iter().map(|_| Vec::new()).collect());
        }
        let out = self.wait_and_read(&staging, total, &what, |view| {
            let mut out = Vec::with_capacity(ts.len());
            let mut at = 0usize;
            for t in ts {
                let n = t.bytes() as usize;
                out.push(view[at..at + n].to_vec());
                at += n;
            }
            out
        })?;
        self.return_staging(staging);
        Ok(out)
    }

    /// Submits `buffers`, whose last copies `readback.src` into
    /// `readback.staging` (`DispatchList::record_with`), calls `submitted`,
    /// waits and returns the tensor's bytes.
    pub fn submit_and_map(
        &self,
        buffers: Vec<wgpu::CommandBuffer>,
        readback: &crate::gpu::program::Readback,
        submitted: impl FnOnce(),
    ) -> Result<Vec<u8>> {
        let what = || format!("a tensor of {} elements", readback.src.len);
        self.queue.submit(buffers);
        submitted();
        self.wait_and_read(&readback.staging, readback.src.bytes(), &what, |view| view.to_vec())
    }

    /// Maps the first `bytes` of `staging` (copied into by work already
    /// submitted), waits for the GPU, hands them to `read` and unmaps; a
    /// failure names `what` was read.
    fn wait_and_read<T>(
        &self,
        staging: &wgpu::Buffer,
        bytes: u64,
        what: &dyn Fn() -> String,
        read: impl FnOnce(&[u8]) -> T,
    ) -> Result<T> {
        let fail = |e: &dyn std::fmt::Display| Error::Readback { what: what(), message: e.to_string() };
        let (tx, rx) = std::sync::mpsc::channel();
        staging.slice(..bytes).map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.wait()?;
        rx.recv().map_err(|e| fail(&e))?.map_err(|e| fail(&e))?;
        let view = staging.slice(..bytes).get_mapped_range().map_err(|e| fail(&e))?;
        let out = read(&view);
        drop(view);
        staging.unmap();
        Ok(out)
    }

    /// A staging buffer of at least `bytes`: a pooled one that fits, or a new
    /// one rounded up to a power of two (from 4 KiB) so that later reads reuse it.
    fn take_staging(&self, bytes: u64) -> wgpu::Buffer {
        let mut pool = self.staging.lock().expect("no readback panicked holding the pool");
        if let Some(i) = pool.iter().position(|b| b.size() >= bytes) {
            return pool.swap_remove(i);
        }
        drop(pool);
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: bytes.next_power_of_two().max(4096),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    /// Back into the pool, which keeps the largest few.
    fn return_staging(&self, buffer: wgpu::Buffer) {
        const KEEP: usize = 4;
        let mut pool = self.staging.lock().expect("no readback panicked holding the pool");
        pool.push(buffer);
        if pool.len() > KEEP {
            pool.sort_by_key(|b| std::cmp::Reverse(b.size()));
            pool.truncate(KEEP);
        }
    }
}
