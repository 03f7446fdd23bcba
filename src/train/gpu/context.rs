//! The device: adapter choice, device creation with the adapter's own limits, and every compute
//! pipeline, built once per process and per set of options (`GpuContext::shared`), as wgpu's
//! examples keep one context for the whole program. Adapter choice is explicit: without an
//! adapter name only a real GPU qualifies; lavapipe/llvmpipe (a CPU rasteriser, 2–25× slower than
//! the rayon backend) is used only when named, as the parity tests do. wgpu errors are captured
//! with error scopes and returned as values; the uncaptured-error hook only logs, never panics.

use std::sync::{Arc, Mutex};

use super::shaders::{self, Kernel};
use super::GpuError;

/// What to open.
#[derive(Clone, Debug, Default, PartialEq, Eq, Hash)]
pub struct GpuOptions {
    /// Case-insensitive substring of the adapter's name (e.g. "llvmpipe", "H100"); `None` takes
    /// the first real GPU (discrete before integrated) and never a software adapter.
    pub adapter: Option<String>,
    /// Use the compare-exchange loop even where the adapter has float atomics (tests the fallback).
    pub force_cas_atomics: bool,
    /// Cap on one page of the per-vertex arrays below the adapter's binding cap (tests the
    /// two-page split on small grids).
    pub page_bytes: Option<u64>,
    /// Cap on the train kernel's per-sample scratch (tests the ray batching on small steps).
    pub scratch_bytes: Option<u64>,
}

impl GpuOptions {
    pub fn named(adapter: &str) -> GpuOptions {
        GpuOptions { adapter: Some(adapter.to_string()), ..GpuOptions::default() }
    }
}

/// The compute pipelines, one per kernel.
pub struct Pipelines {
    pub ray: wgpu::ComputePipeline,
    pub grid_train_chunk: wgpu::ComputePipeline,
    pub render_chunk: wgpu::ComputePipeline,
    pub add_tv_grad: wgpu::ComputePipeline,
    pub clip_norm_f32: wgpu::ComputePipeline,
    pub step_sparse: wgpu::ComputePipeline,
    pub refresh_occupancy: wgpu::ComputePipeline,
    pub dilated: wgpu::ComputePipeline,
}

/// An open device with its pipelines.
pub struct GpuContext {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub adapter_name: String,
    pub device_type: wgpu::DeviceType,
    pub driver: String,
    /// Whether the kernels use `atomic<f32>` (else the compare-exchange loop).
    pub native_atomics: bool,
    /// Largest storage binding the adapter allows.
    pub max_binding_bytes: u64,
    /// Largest page of a per-vertex array (`max_binding_bytes` unless capped for tests).
    pub page_bytes: u64,
    /// Largest per-sample scratch of one train dispatch (likewise).
    pub scratch_bytes: u64,
    pub max_workgroups_per_dim: u32,
    pub pipelines: Pipelines,
}

impl std::fmt::Debug for GpuContext {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuContext")
            .field("adapter", &self.adapter_name)
            .field("device_type", &self.device_type)
            .field("native_atomics", &self.native_atomics)
            .finish()
    }
}

/// Whether an adapter is a CPU implementation (lavapipe, llvmpipe, SwiftShader).
fn is_software(info: &wgpu::AdapterInfo) -> bool {
    info.device_type == wgpu::DeviceType::Cpu || info.name.to_lowercase().contains("llvmpipe")
}

fn type_rank(t: wgpu::DeviceType) -> u8 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

type Cache = Mutex<Vec<(GpuOptions, Result<&'static GpuContext, GpuError>)>>;
static SHARED: Cache = Mutex::new(Vec::new());

impl GpuContext {
    /// The process-wide context for `opts`, opened on first use. The context is leaked on purpose:
    /// a device lives as long as the daemon, and a `'static` reference keeps `Backend` `Copy`.
    /// Failures are remembered too, so a machine without a GPU probes only once.
    pub fn shared(opts: &GpuOptions) -> Result<&'static GpuContext, GpuError> {
        let mut cache = SHARED.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        if let Some((_, r)) = cache.iter().find(|(o, _)| o == opts) {
            return r.clone();
        }
        let r = GpuContext::open(opts).map(|c| &*Box::leak(Box::new(c)));
        cache.push((opts.clone(), r.clone()));
        r
    }

    /// Open a new device (prefer `shared`).
    pub fn open(opts: &GpuOptions) -> Result<GpuContext, GpuError> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
            backends: wgpu::Backends::VULKAN,
            ..wgpu::InstanceDescriptor::new_without_display_handle()
        });
        let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::VULKAN));
        let seen: Vec<String> =
            adapters.iter().map(|a| a.get_info()).map(|i| format!("{} ({:?})", i.name, i.device_type)).collect();
        let seen_list = if seen.is_empty() { "no Vulkan adapter at all".to_string() } else { seen.join(", ") };
        let adapter = match &opts.adapter {
            Some(want) => {
                let want_lc = want.to_lowercase();
                adapters
                    .into_iter()
                    .find(|a| a.get_info().name.to_lowercase().contains(&want_lc))
                    .ok_or_else(|| GpuError::NoAdapter(format!("none named like {want:?}; found {seen_list}")))?
            }
            None => {
                let mut real: Vec<wgpu::Adapter> =
                    adapters.into_iter().filter(|a| !is_software(&a.get_info())).collect();
                real.sort_by_key(|a| type_rank(a.get_info().device_type));
                real.into_iter().next().ok_or_else(|| {
                    GpuError::NoAdapter(format!(
                        "no hardware GPU; found {seen_list} (a software adapter runs only when named, e.g. adapter = \"llvmpipe\")"
                    ))
                })?
            }
        };
        let info = adapter.get_info();
        let native_atomics =
            adapter.features().contains(wgpu::Features::SHADER_FLOAT32_ATOMIC) && !opts.force_cas_atomics;
        let limits = adapter.limits();
        let required_features =
            if native_atomics { wgpu::Features::SHADER_FLOAT32_ATOMIC } else { wgpu::Features::empty() };
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("satd"),
            required_features,
            // The adapter's own limits: WebGPU's defaults would cap a binding at 128 MiB and
            // storage buffers per stage at 8, below what the train kernel binds.
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| GpuError::Device { adapter: info.name.clone(), reason: e.to_string() })?;
        device.on_uncaptured_error(Arc::new(|e: wgpu::Error| tracing::error!(error = %e, "uncaptured wgpu error")));
        if limits.max_storage_buffers_per_shader_stage < 10 {
            return Err(GpuError::Device {
                adapter: info.name.clone(),
                reason: format!(
                    "{} storage buffers per shader stage; the train kernel binds 10",
                    limits.max_storage_buffers_per_shader_stage
                ),
            });
        }
        let adapter_cap = (limits.max_storage_buffer_binding_size as u64).min(limits.max_buffer_size);
        let max_binding_bytes = adapter_cap;
        let page_bytes = opts.page_bytes.map_or(adapter_cap, |c| c.min(adapter_cap));
        let scratch_bytes = opts.scratch_bytes.map_or(adapter_cap, |c| c.min(adapter_cap));
        let pipelines = Pipelines {
            ray: pipeline(&device, &shaders::RAY, native_atomics)?,
            grid_train_chunk: pipeline(&device, &shaders::GRID_TRAIN_CHUNK, native_atomics)?,
            render_chunk: pipeline(&device, &shaders::RENDER_CHUNK, native_atomics)?,
            add_tv_grad: pipeline(&device, &shaders::ADD_TV_GRAD, native_atomics)?,
            clip_norm_f32: pipeline(&device, &shaders::CLIP_NORM_F32, native_atomics)?,
            step_sparse: pipeline(&device, &shaders::STEP_SPARSE, native_atomics)?,
            refresh_occupancy: pipeline(&device, &shaders::REFRESH_OCCUPANCY, native_atomics)?,
            dilated: pipeline(&device, &shaders::DILATED, native_atomics)?,
        };
        tracing::info!(
            adapter = %info.name,
            device_type = ?info.device_type,
            driver = %info.driver,
            native_atomics,
            max_binding_mib = max_binding_bytes >> 20,
            "gpu device opened"
        );
        Ok(GpuContext {
            device,
            queue,
            adapter_name: info.name,
            device_type: info.device_type,
            driver: format!("{} {}", info.driver, info.driver_info),
            native_atomics,
            max_binding_bytes,
            page_bytes,
            scratch_bytes,
            max_workgroups_per_dim: limits.max_compute_workgroups_per_dimension,
            pipelines,
        })
    }

    /// Whether this is a CPU implementation of Vulkan rather than a GPU.
    pub fn is_software(&self) -> bool {
        self.device_type == wgpu::DeviceType::Cpu || self.adapter_name.to_lowercase().contains("llvmpipe")
    }
}

fn pipeline(device: &wgpu::Device, kernel: &Kernel, native_atomics: bool) -> Result<wgpu::ComputePipeline, GpuError> {
    let src = shaders::assemble(kernel, native_atomics)?;
    let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
    let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some(kernel.name),
        source: wgpu::ShaderSource::Wgsl(src.into()),
    });
    let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(kernel.name),
        layout: None,
        module: &module,
        entry_point: Some(kernel.name),
        compilation_options: wgpu::PipelineCompilationOptions::default(),
        cache: None,
    });
    match pollster::block_on(scope.pop()) {
        Some(e) => Err(GpuError::Shader { kernel: kernel.name.into(), reason: e.to_string() }),
        None => Ok(pipeline),
    }
}
