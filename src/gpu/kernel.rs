//! The one helper every GPU stage uses: a compute pipeline built from its binding list, buffers,
//! bind groups in binding order, one submission of a list of passes and copies, and readback.
//! The per-stage host files (`forward.rs`, `nlsq.rs`, `render.rs`) keep only what is particular
//! to their stage: buffer sizes, chunking and which blocks change per dispatch.

use super::{Gpu, GpuError};
use bytemuck::Pod;

/// How a shader reads one `@binding`, in binding order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Binding {
    /// `var<uniform>`.
    Uniform,
    /// `var<storage, read>`.
    Read,
    /// `var<storage, read_write>`.
    ReadWrite,
}

impl Binding {
    fn layout_entry(self, binding: u32) -> wgpu::BindGroupLayoutEntry {
        let ty = match self {
            Binding::Uniform => wgpu::BufferBindingType::Uniform,
            Binding::Read => wgpu::BufferBindingType::Storage { read_only: true },
            Binding::ReadWrite => wgpu::BufferBindingType::Storage { read_only: false },
        };
        wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer { ty, has_dynamic_offset: false, min_binding_size: None },
            count: None,
        }
    }
}

/// A compiled compute stage: its pipeline (entry point `main`), bind-group layout and bindings.
#[derive(Debug, Clone)]
pub struct Kernel {
    /// The shader's file name, used as the label of everything built for it.
    pub name: &'static str,
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
    bindings: Vec<Binding>,
}

impl Kernel {
    /// Compile `wgsl` with one bind group whose entries are `bindings` in order.
    pub fn new(gpu: &Gpu, name: &'static str, wgsl: &str, bindings: &[Binding]) -> Result<Kernel, GpuError> {
        gpu.scoped("pipeline", || {
            let device = &gpu.device;
            let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(name),
                source: wgpu::ShaderSource::Wgsl(wgsl.to_owned().into()),
            });
            let entries: Vec<_> = bindings.iter().enumerate().map(|(i, b)| b.layout_entry(i as u32)).collect();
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
            Kernel { name, pipeline, layout, bindings: bindings.to_vec() }
        })
    }

    /// Bind `buffers` to bindings `0..n` in order.
    ///
    /// # Panics
    /// When the count differs from the kernel's binding list (a host-code bug, not input).
    pub fn bind(&self, gpu: &Gpu, buffers: &[&wgpu::Buffer]) -> wgpu::BindGroup {
        assert_eq!(buffers.len(), self.bindings.len(), "{}: one buffer per binding", self.name);
        let entries: Vec<_> = buffers
            .iter()
            .enumerate()
            .map(|(i, b)| wgpu::BindGroupEntry { binding: i as u32, resource: b.as_entire_binding() })
            .collect();
        gpu.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(self.name),
            layout: &self.layout,
            entries: &entries,
        })
    }
}

/// What a buffer is for; sets its usage flags.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Usage {
    /// A uniform block written from the host.
    Uniform,
    /// Storage the host writes (inputs).
    Input,
    /// Storage that stays on the device (between two stages).
    Scratch,
    /// Storage a stage writes and the host reads back through a [`Usage::Readback`] buffer.
    Output,
    /// Host-mappable staging for readback.
    Readback,
}

/// A device buffer of `bytes` (at least 4) for `usage`.
pub fn buffer(gpu: &Gpu, label: &str, bytes: usize, usage: Usage) -> wgpu::Buffer {
    use wgpu::BufferUsages as U;
    let usage = match usage {
        Usage::Uniform => U::UNIFORM | U::COPY_DST,
        Usage::Input => U::STORAGE | U::COPY_DST,
        Usage::Scratch => U::STORAGE,
        Usage::Output => U::STORAGE | U::COPY_SRC,
        Usage::Readback => U::MAP_READ | U::COPY_DST,
    };
    gpu.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: bytes.max(4) as u64,
        usage,
        mapped_at_creation: false,
    })
}

/// Write `data` at the start of `buf` (nothing for an empty slice).
pub fn write<T: Pod>(gpu: &Gpu, buf: &wgpu::Buffer, data: &[T]) {
    if !data.is_empty() {
        gpu.queue.write_buffer(buf, 0, bytemuck::cast_slice(data));
    }
}

/// One dispatch of a kernel over a bind group.
pub struct Pass<'a> {
    pub kernel: &'a Kernel,
    pub group: &'a wgpu::BindGroup,
    /// Workgroups in x and y.
    pub groups: (u32, u32),
}

/// A buffer-to-buffer copy recorded after the passes: `(src, src_offset, dst, dst_offset, bytes)`.
pub type Copy<'a> = (&'a wgpu::Buffer, u64, &'a wgpu::Buffer, u64, u64);

/// Record `passes` then `copies` in one command buffer, submit it and wait for it to finish.
pub fn submit(gpu: &Gpu, label: &'static str, passes: &[Pass<'_>], copies: &[Copy<'_>]) -> Result<(), GpuError> {
    let submission = gpu.scoped(label, || {
        let mut encoder = gpu.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(label) });
        for p in passes {
            let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some(p.kernel.name),
                timestamp_writes: None,
            });
            pass.set_pipeline(&p.kernel.pipeline);
            pass.set_bind_group(0, p.group, &[]);
            pass.dispatch_workgroups(p.groups.0, p.groups.1, 1);
        }
        for &(src, so, dst, d_o, bytes) in copies {
            encoder.copy_buffer_to_buffer(src, so, dst, d_o, bytes);
        }
        gpu.queue.submit([encoder.finish()])
    })?;
    gpu.device.poll(wgpu::PollType::Wait { submission_index: Some(submission), timeout: None })?;
    Ok(())
}

/// Map the first `bytes` of a readback buffer, hand them to `f`, unmap.
pub fn read_back<R>(gpu: &Gpu, readback: &wgpu::Buffer, bytes: u64, f: impl FnOnce(&[u8]) -> R) -> Result<R, GpuError> {
    let slice = readback.slice(..bytes);
    map_read(gpu, &slice)?;
    let r = {
        let view = slice.get_mapped_range().map_err(|e| GpuError::Map(e.to_string()))?;
        f(&view[..])
    };
    readback.unmap();
    Ok(r)
}

/// Append the Pod items in `bytes` to `out` (mapped memory need not be aligned for `T`).
pub fn extend_from_bytes<T: Pod>(out: &mut Vec<T>, bytes: &[u8]) {
    match bytemuck::try_cast_slice::<u8, T>(bytes) {
        Ok(items) => out.extend_from_slice(items),
        Err(_) => out.extend(bytes.chunks_exact(size_of::<T>()).map(bytemuck::pod_read_unaligned::<T>)),
    }
}

/// Map a readback slice for reading and block until it is mapped.
fn map_read(gpu: &Gpu, slice: &wgpu::BufferSlice<'_>) -> Result<(), GpuError> {
    let (tx, rx) = std::sync::mpsc::channel();
    slice.map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    gpu.device.poll(wgpu::PollType::wait_indefinitely())?;
    match rx.recv() {
        Ok(Ok(())) => Ok(()),
        Ok(Err(e)) => Err(GpuError::Map(e.to_string())),
        Err(_) => Err(GpuError::Map("map callback never ran".into())),
    }
}

/// A 2-D grid of at least `n` workgroups with at most `max` in x and no empty row.
pub fn grid(n: u32, max: u32) -> (u32, u32) {
    let x = n.clamp(1, max.max(1));
    (x, n.div_ceil(x))
}

/// Most items of `item_bytes` one storage binding of this device holds.
pub fn items_per_binding(gpu: &Gpu, item_bytes: u64) -> u64 {
    let limits = gpu.device.limits();
    limits.max_storage_buffer_binding_size.min(limits.max_buffer_size) / item_bytes.max(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_covers_every_workgroup() {
        assert_eq!(grid(1, 65535), (1, 1));
        assert_eq!(grid(65535, 65535), (65535, 1));
        assert_eq!(grid(65536, 65535), (65535, 2));
        assert_eq!(grid(0, 65535), (1, 0));
        for n in [1u32, 7, 100, 65_535, 65_536, 200_000, 4_000_000] {
            let (x, y) = grid(n, 65535);
            assert!(x <= 65535 && y <= 65535 && x as u64 * y as u64 >= n as u64);
            assert!((x as u64 * (y as u64 - 1)) < n as u64, "no empty row for {n}");
        }
    }
}
