//! Uploads during training without a buffer created per upload.
//! `queue.write_buffer` makes a staging buffer for every call (three per
//! env step of VDFP); here the data goes into reused, mapped chunks (wgpu's
//! `StagingBelt`) and a copy into the tensor is recorded into a command
//! buffer that goes first in the next submit, where `write_buffer`'s data
//! would have landed: programs submitted before see the old values, those
//! after see the new.

use crate::error::Result;
use crate::gpu::{GpuContext, GpuTensor};

/// Bytes per staging chunk: a step's uploads (hundreds of bytes to a few
/// KiB) share one; a larger upload gets a chunk of its own size.
const CHUNK_BYTES: u64 = 64 << 10;

pub struct Uploads {
    device: wgpu::Device,
    belt: wgpu::util::StagingBelt,
    /// The copies recorded since the last [`take`](Self::take).
    encoder: Option<wgpu::CommandEncoder>,
}

impl Uploads {
    pub fn new(device: wgpu::Device) -> Self {
        Uploads { belt: wgpu::util::StagingBelt::new(device.clone(), CHUNK_BYTES), device, encoder: None }
    }

    /// Records the copy of `words` (f32 or u32 values) into `t`'s view,
    /// which must be as long.
    pub fn write<W: bytemuck::Pod>(&mut self, t: &GpuTensor, words: &[W]) -> Result<()> {
        GpuContext::check_len(t, words.len(), "write")?;
        let bytes: &[u8] = bytemuck::cast_slice(words);
        let Some(size) = wgpu::BufferSize::new(bytes.len() as u64) else { return Ok(()) };
        let encoder = self.encoder.get_or_insert_with(|| {
            self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("uploads") })
        });
        self.belt.write_buffer(encoder, &t.buffer, t.offset, size).copy_from_slice(bytes);
        Ok(())
    }

    /// The command buffer of the copies recorded since the last call, to go
    /// first in the next submit; the chunks return to the belt once that
    /// submit has run. `None` where nothing was uploaded.
    pub fn take(&mut self) -> Option<wgpu::CommandBuffer> {
        let encoder = self.encoder.take()?;
        self.belt.finish_and_recall_on_submit(&encoder);
        Some(encoder.finish())
    }
}
