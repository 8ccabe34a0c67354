//! wgpu device selection and the host side of every compute stage.
//!
//! [`Gpu::new`] picks a hardware adapter (discrete, integrated or virtual GPU) first and a
//! software one (lavapipe, llvmpipe) only when no hardware adapter exists; which one a command
//! uses is the engine's rule ([`crate::engine`]). Every stage is built through [`kernel`] from
//! its contract in [`crate::stages`]; each has a CPU twin under [`crate::cpu`] with the same name
//! and binding order. Every `shaders/*.wgsl` is parsed and validated with naga by `build.rs`.

pub mod fit;
pub mod forward;
pub mod kernel;
pub mod nlsq;
pub mod render;

use std::sync::{Arc, Mutex};
use thiserror::Error;

/// Everything that can go wrong between asking for a GPU and reading results back.
#[derive(Debug, Error)]
pub enum GpuError {
    /// No usable adapter (hardware or software) was found.
    #[error("no GPU adapter: {0}")]
    NoAdapter(String),
    /// The adapter refused to create a device.
    #[error("cannot create a device on {adapter}: {source}")]
    RequestDevice { adapter: String, source: wgpu::RequestDeviceError },
    /// wgpu reported a validation, out-of-memory or internal error.
    #[error("wgpu error in {context}: {message}")]
    Wgpu { context: &'static str, message: String },
    /// Mapping a buffer for readback failed.
    #[error("buffer readback failed: {0}")]
    Map(String),
    /// Waiting for the device failed (timeout or lost device).
    #[error("waiting for the GPU failed: {0}")]
    Poll(#[from] wgpu::PollError),
    /// The job is beyond what this adapter can run correctly.
    #[error("unsupported on this adapter: {0}")]
    Unsupported(String),
}

/// A wgpu device and queue on the chosen adapter, plus lazily built pipelines.
pub struct Gpu {
    /// The adapter the device was created on.
    pub adapter: wgpu::Adapter,
    /// The logical device.
    pub device: wgpu::Device,
    /// Its queue.
    pub queue: wgpu::Queue,
    /// Adapter name, type, backend and driver.
    pub info: wgpu::AdapterInfo,
    forward: KernelSlot<forward::ForwardKernel>,
    render: KernelSlot<render::RenderKernel>,
    nlsq: KernelSlot<nlsq::NlsqKernel>,
    profile: KernelSlot<ProfileKernel>,
    image_normal: KernelSlot<ImageNormalKernel>,
    /// The first wgpu error raised outside an error scope (wgpu would otherwise panic on it).
    uncaptured: Arc<Mutex<Option<String>>>,
}

/// The profile-matched fit stage (`shaders/profile.wgsl`, contract [`crate::stages::profile`]).
pub type ProfileKernel = fit::FitKernel<
    crate::stages::profile::ProfileParams,
    crate::stages::profile::ProfileFrame,
    crate::stages::profile::ProfileOut,
>;

/// The image-domain normal-equations stage (`shaders/image_normal.wgsl`, contract
/// [`crate::stages::image_normal`]): a fit stage whose "pixels" are a frame's rows.
pub type ImageNormalKernel = fit::FitKernel<
    crate::stages::image_normal::ImageNormalParams,
    crate::stages::image_normal::ImageNormalFrame,
    crate::stages::image_normal::ImageNormalOut,
>;

/// A pipeline compiled on first use and shared afterwards.
type KernelSlot<K> = Mutex<Option<Arc<K>>>;

/// The cached kernel in `slot`, built by `make` the first time.
fn cached<K>(slot: &KernelSlot<K>, make: impl FnOnce() -> Result<K, GpuError>) -> Result<Arc<K>, GpuError> {
    let mut slot = slot.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(k) = slot.as_ref() {
        return Ok(Arc::clone(k));
    }
    let k = Arc::new(make()?);
    *slot = Some(Arc::clone(&k));
    Ok(k)
}

impl std::fmt::Debug for Gpu {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Gpu").field("info", &self.info).finish_non_exhaustive()
    }
}

/// Rank of an adapter type: lower is preferred; `None` is never used.
fn type_rank(t: wgpu::DeviceType) -> Option<u8> {
    match t {
        wgpu::DeviceType::DiscreteGpu => Some(0),
        wgpu::DeviceType::IntegratedGpu => Some(1),
        wgpu::DeviceType::VirtualGpu => Some(2),
        wgpu::DeviceType::Cpu => Some(3),
        wgpu::DeviceType::Other => None,
    }
}

/// Rank of a backend among adapters of the same type: native APIs before GL.
fn backend_rank(b: wgpu::Backend) -> u8 {
    match b {
        wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12 => 0,
        _ => 1,
    }
}

/// One-line description of an adapter: `name (type, backend)`.
pub fn describe(info: &wgpu::AdapterInfo) -> String {
    format!("{} ({:?}, {})", info.name, info.device_type, info.backend)
}

impl Gpu {
    /// Pick the best adapter (hardware first, then CPU-type) and create a device on it.
    /// Honours `WGPU_BACKEND` (e.g. `vulkan`, `gl`) to restrict the backends searched.
    pub fn new() -> Result<Gpu, GpuError> {
        Gpu::from_adapter(Gpu::best_adapter()?)
    }

    /// The adapter [`Gpu::new`] would use, without creating a device on it (cheap: lets a caller
    /// decline a software adapter before paying for its device).
    pub fn best_adapter() -> Result<wgpu::Adapter, GpuError> {
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
        // Compute needs a native API; probing GL (EGL) costs a tenth of a second and logs driver
        // errors on headless machines. WGPU_BACKEND=gl still asks for it.
        if std::env::var_os("WGPU_BACKEND").is_none() {
            desc.backends = wgpu::Backends::PRIMARY;
        }
        let backends = desc.backends;
        let instance = wgpu::Instance::new(desc);
        let adapters = pollster::block_on(instance.enumerate_adapters(backends));
        let seen: Vec<String> = adapters.iter().map(|a| describe(&a.get_info())).collect();
        let best = adapters
            .into_iter()
            .filter_map(|a| {
                let info = a.get_info();
                type_rank(info.device_type).map(|r| ((r, backend_rank(info.backend)), a))
            })
            .min_by_key(|(rank, _)| *rank);
        let Some((_, adapter)) = best else {
            let reason = if seen.is_empty() {
                format!("none found on backends {backends:?}")
            } else {
                format!("only unusable adapters: {}", seen.join(", "))
            };
            return Err(GpuError::NoAdapter(reason));
        };
        Ok(adapter)
    }

    /// Create a device on `adapter` with WebGPU's downlevel limits (ample for these kernels).
    pub fn from_adapter(adapter: wgpu::Adapter) -> Result<Gpu, GpuError> {
        let info = adapter.get_info();
        let desc = wgpu::DeviceDescriptor {
            label: Some("suncal"),
            required_limits: wgpu::Limits::downlevel_defaults(),
            ..Default::default()
        };
        let (device, queue) = pollster::block_on(adapter.request_device(&desc))
            .map_err(|source| GpuError::RequestDevice { adapter: describe(&info), source })?;
        // Errors outside an error scope would otherwise panic inside wgpu; keep the first one and
        // report it from the next scoped call (a library does not print).
        let uncaptured = Arc::new(Mutex::new(None::<String>));
        let sink = Arc::clone(&uncaptured);
        device.on_uncaptured_error(Arc::new(move |e| {
            let mut slot = sink.lock().unwrap_or_else(|p| p.into_inner());
            slot.get_or_insert_with(|| e.to_string());
        }));
        Ok(Gpu {
            adapter,
            device,
            queue,
            info,
            forward: Mutex::new(None),
            render: Mutex::new(None),
            nlsq: Mutex::new(None),
            profile: Mutex::new(None),
            image_normal: Mutex::new(None),
            uncaptured,
        })
    }

    /// One-line description of the adapter in use.
    pub fn describe(&self) -> String {
        describe(&self.info)
    }

    /// True for a software (CPU-type) adapter such as lavapipe.
    pub fn is_software(&self) -> bool {
        self.info.device_type == wgpu::DeviceType::Cpu
    }

    /// The forward-model pipeline, built on first use and shared afterwards.
    pub fn forward_kernel(&self) -> Result<Arc<forward::ForwardKernel>, GpuError> {
        cached(&self.forward, || forward::ForwardKernel::new(self))
    }

    /// The renderer's optics and detector pipelines, built on first use and shared afterwards.
    pub fn render_kernel(&self) -> Result<Arc<render::RenderKernel>, GpuError> {
        cached(&self.render, || render::RenderKernel::new(self))
    }

    /// The NLSQ pipeline, built on first use and shared afterwards.
    pub fn nlsq_kernel(&self) -> Result<Arc<nlsq::NlsqKernel>, GpuError> {
        cached(&self.nlsq, || nlsq::NlsqKernel::new(self))
    }

    /// The profile-matched fit's pipeline, built on first use and shared afterwards.
    pub fn profile_kernel(&self) -> Result<Arc<ProfileKernel>, GpuError> {
        cached(&self.profile, || fit::FitKernel::new(self, "profile.wgsl", crate::stages::profile::PROFILE_WGSL))
    }

    /// The image-domain normal-equations pipeline, built on first use and shared afterwards.
    pub fn image_normal_kernel(&self) -> Result<Arc<ImageNormalKernel>, GpuError> {
        cached(&self.image_normal, || {
            fit::FitKernel::new(self, "image_normal.wgsl", crate::stages::image_normal::IMAGE_NORMAL_WGSL)
        })
    }

    /// Run `f` inside validation, out-of-memory and internal error scopes; any captured error
    /// becomes [`GpuError::Wgpu`] tagged with `context`.
    pub fn scoped<T>(&self, context: &'static str, f: impl FnOnce() -> T) -> Result<T, GpuError> {
        let internal = self.device.push_error_scope(wgpu::ErrorFilter::Internal);
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let validation = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let value = f();
        let errors =
            [pollster::block_on(validation.pop()), pollster::block_on(oom.pop()), pollster::block_on(internal.pop())];
        if let Some(e) = errors.into_iter().flatten().next() {
            return Err(GpuError::Wgpu { context, message: e.to_string() });
        }
        if let Some(message) = self.uncaptured.lock().unwrap_or_else(|p| p.into_inner()).take() {
            return Err(GpuError::Wgpu { context, message });
        }
        Ok(value)
    }
}

/// Test helper: a [`Gpu`], or `None` after printing
/// `no GPU adapter, skipping <name>: <reason>`.
///
/// # Panics
/// When the environment sets `SUNCAL_REQUIRE_GPU=1` (CI does) and no GPU can be created.
#[allow(clippy::print_stderr)] // a test helper: the skip reason must reach the test log
pub fn gpu_or_skip(test_name: &str) -> Option<Gpu> {
    match Gpu::new() {
        Ok(gpu) => {
            eprintln!("{test_name}: using {}", gpu.describe());
            Some(gpu)
        }
        Err(e) => {
            if std::env::var("SUNCAL_REQUIRE_GPU").is_ok_and(|v| v == "1") {
                panic!("SUNCAL_REQUIRE_GPU=1 but {test_name} found no GPU: {e}");
            }
            let reason = match e {
                GpuError::NoAdapter(reason) => reason,
                other => other.to_string(),
            };
            eprintln!("no GPU adapter, skipping {test_name}: {reason}");
            None
        }
    }
}
