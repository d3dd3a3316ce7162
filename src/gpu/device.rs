//! Adapter choice, device creation with the adapter's limits, error scopes and device loss.
//!
//! Adapter choice: Vulkan/Metal/DX12 adapters are preferred over GL (GL via llvmpipe compiles
//! shaders slowly and is only tried when no primary-backend adapter exists). Among those, a
//! discrete GPU beats an integrated one, then virtual, other and CPU-type software adapters
//! (lavapipe, llvmpipe, WARP). `TOPODIFFUSER_ADAPTER` (a case-insensitive substring of the adapter
//! name) restricts the choice to matching adapters.
//!
//! wgpu reports most errors asynchronously; every fallible group of calls runs inside
//! [`Gpu::scope`] (validation, out-of-memory and internal error scopes, popped and awaited), and
//! anything that escapes a scope, as well as device loss, is recorded by callbacks and turned
//! into [`Error::Gpu`] by [`Gpu::check`] instead of wgpu's default panic.

use std::sync::{Arc, Mutex};

use crate::error::{Error, Result};

/// Environment variable naming the adapter to use (substring of its name, case-insensitive).
pub const ADAPTER_ENV: &str = "TOPODIFFUSER_ADAPTER";

/// Which adapters may be chosen.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AdapterPolicy {
    /// Any adapter, software ones included (`BackendChoice::Gpu`).
    Any,
    /// Only a real GPU: discrete, integrated or virtual (`BackendChoice::Auto`).
    RealGpu,
}

/// Whether an adapter type is real GPU hardware (not a CPU rasteriser such as lavapipe).
pub fn is_real_gpu(t: wgpu::DeviceType) -> bool {
    matches!(t, wgpu::DeviceType::DiscreteGpu | wgpu::DeviceType::IntegratedGpu | wgpu::DeviceType::VirtualGpu)
}

fn type_rank(t: wgpu::DeviceType) -> u32 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

fn backend_rank(b: wgpu::Backend) -> u32 {
    match b {
        wgpu::Backend::Vulkan | wgpu::Backend::Metal => 0,
        wgpu::Backend::Dx12 => 1,
        wgpu::Backend::Gl => 2,
        _ => 3,
    }
}

/// How [`select_adapter`] orders admissible adapters: by type, then backend (lower first).
fn rank(info: &wgpu::AdapterInfo) -> (u32, u32) {
    (type_rank(info.device_type), backend_rank(info.backend))
}

fn describe(info: &wgpu::AdapterInfo) -> String {
    format!("{} ({:?}, {:?})", info.name, info.backend, info.device_type)
}

/// The adapter filter from `TOPODIFFUSER_ADAPTER`, if set and non-empty.
pub fn adapter_filter_from_env() -> Option<String> {
    std::env::var(ADAPTER_ENV).ok().map(|s| s.trim().to_string()).filter(|s| !s.is_empty())
}

fn instance(backends: wgpu::Backends) -> wgpu::Instance {
    wgpu::Instance::new(wgpu::InstanceDescriptor { backends, ..wgpu::InstanceDescriptor::new_without_display_handle() })
}

fn name_matches(a: &wgpu::Adapter, filter: Option<&str>) -> bool {
    filter.is_none_or(|f| a.get_info().name.to_lowercase().contains(&f.to_lowercase()))
}

fn admissible(a: &wgpu::Adapter, policy: AdapterPolicy, filter: Option<&str>) -> bool {
    // A named adapter is used whatever its type.
    name_matches(a, filter) && (filter.is_some() || policy == AdapterPolicy::Any || is_real_gpu(a.get_info().device_type))
}

/// Every adapter wgpu finds on the primary backends (Vulkan, Metal, DX12); GL adapters are
/// enumerated too only when none of those is admissible.
fn enumerate(policy: AdapterPolicy, filter: Option<&str>) -> Vec<wgpu::Adapter> {
    let primary = pollster::block_on(instance(wgpu::Backends::PRIMARY).enumerate_adapters(wgpu::Backends::PRIMARY));
    if primary.iter().any(|a| admissible(a, policy, filter)) {
        return primary;
    }
    let mut all = primary;
    all.extend(pollster::block_on(instance(wgpu::Backends::GL).enumerate_adapters(wgpu::Backends::GL)));
    all
}

/// Picks an adapter: `filter` (the `TOPODIFFUSER_ADAPTER` value) restricts the choice to adapters
/// whose name contains it, case-insensitively, and then any type is allowed. Otherwise
/// [`AdapterPolicy::RealGpu`] admits only real GPUs and returns `Ok(None)` when there is none.
/// Among the admissible ones: discrete > integrated > virtual > other > CPU, then Vulkan/Metal >
/// DX12 > GL.
pub fn select_adapter(policy: AdapterPolicy, filter: Option<&str>) -> Result<Option<wgpu::Adapter>> {
    let all = enumerate(policy, filter);
    let names: Vec<String> = all.iter().map(|a| describe(&a.get_info())).collect();
    let mut candidates: Vec<wgpu::Adapter> = all.into_iter().filter(|a| admissible(a, policy, filter)).collect();
    if candidates.is_empty() {
        let found = if names.is_empty() { "none".to_string() } else { names.join(", ") };
        return match (filter, policy) {
            (Some(f), _) => Err(Error::Gpu(format!("{ADAPTER_ENV}=`{f}` matches no adapter; found: {found}"))),
            (None, AdapterPolicy::RealGpu) => Ok(None),
            (None, AdapterPolicy::Any) => Err(Error::Gpu(
                "no GPU adapter found: wgpu sees no Vulkan, Metal, DX12 or GL device (for a software adapter \
                 install mesa-vulkan-drivers, i.e. lavapipe)"
                    .into(),
            )),
        };
    }
    candidates.sort_by_key(|a| rank(&a.get_info()));
    Ok(candidates.into_iter().next())
}

/// One adapter wgpu finds, as `topodiffuser adapters` reports it.
pub struct AdapterReport {
    pub info: wgpu::AdapterInfo,
    /// Whether it has timestamp queries (the GPU's own per-stage times).
    pub timestamps: bool,
    /// Its largest storage buffer binding, in bytes (what bounds K for a preset).
    pub max_storage_binding: u64,
    /// The workgroup shape the GPU backend gives its 1-D convolutions there.
    pub conv1d: super::pipelines::Conv1dShape,
}

impl AdapterReport {
    /// The report on `a`.
    pub fn of(a: &wgpu::Adapter) -> Self {
        let limits = a.limits();
        AdapterReport {
            info: a.get_info(),
            timestamps: a.features().contains(wgpu::Features::TIMESTAMP_QUERY),
            max_storage_binding: limits.max_storage_buffer_binding_size.min(limits.max_buffer_size),
            conv1d: super::pipelines::Conv1dShape::for_adapter(a.get_info().device_type, &limits),
        }
    }

    /// Adapter name, backend and type, as everywhere else.
    pub fn describe(&self) -> String {
        describe(&self.info)
    }

    /// Whether it is real GPU hardware ([`is_real_gpu`]).
    pub fn real_gpu(&self) -> bool {
        is_real_gpu(self.info.device_type)
    }
}

/// Every adapter wgpu finds on every backend, in the order [`select_adapter`] prefers them with
/// [`AdapterPolicy::Any`] and no name filter: GL ones last, since it takes a GL adapter only where
/// no other backend has one; within each, by type, then backend.
pub fn survey() -> Vec<AdapterReport> {
    let mut all = pollster::block_on(instance(wgpu::Backends::all()).enumerate_adapters(wgpu::Backends::all()));
    all.sort_by_key(|a| {
        let i = a.get_info();
        (i.backend == wgpu::Backend::Gl, rank(&i))
    });
    all.iter().map(AdapterReport::of).collect()
}

/// `f`'s output, polled once before anything waits on it: the futures of wgpu's native backends
/// are ready when made, and `pollster::block_on` allocates its waker on every call (three times a
/// prediction, for the error scopes).
fn resolve<F: std::future::IntoFuture>(f: F) -> F::Output {
    use std::future::Future;
    use std::task::{Context, Poll, Waker};
    let mut f = std::pin::pin!(f.into_future());
    match f.as_mut().poll(&mut Context::from_waker(Waker::noop())) {
        Poll::Ready(v) => v,
        Poll::Pending => pollster::block_on(f),
    }
}

/// A device and queue, with error capture.
pub struct Gpu {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
    /// Whether `TIMESTAMP_QUERY` was enabled.
    pub timestamps: bool,
    uncaptured: Arc<Mutex<Vec<String>>>,
    lost: Arc<Mutex<Option<String>>>,
}

impl Gpu {
    /// Opens the adapter chosen by `policy` and `TOPODIFFUSER_ADAPTER`; `Ok(None)` when the policy
    /// is [`AdapterPolicy::RealGpu`] and there is none.
    pub fn open(policy: AdapterPolicy) -> Result<Option<Gpu>> {
        let filter = adapter_filter_from_env();
        match select_adapter(policy, filter.as_deref())? {
            Some(adapter) => Gpu::from_adapter(&adapter).map(Some),
            None => Ok(None),
        }
    }

    /// Requests a device with the adapter's own limits (not WebGPU's defaults: the paper preset's
    /// activations need large storage bindings) and timestamp queries where supported.
    pub fn from_adapter(adapter: &wgpu::Adapter) -> Result<Gpu> {
        let info = adapter.get_info();
        let limits = adapter.limits();
        let timestamps = adapter.features().contains(wgpu::Features::TIMESTAMP_QUERY);
        let features = if timestamps { wgpu::Features::TIMESTAMP_QUERY } else { wgpu::Features::empty() };
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("topodiffuser"),
            required_features: features,
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| Error::Gpu(format!("{}: request_device failed: {e}", describe(&info))))?;
        let uncaptured = Arc::new(Mutex::new(Vec::new()));
        let sink = uncaptured.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            if let Ok(mut v) = sink.lock() {
                v.push(e.to_string());
            }
        }));
        let lost = Arc::new(Mutex::new(None));
        let lost_sink = lost.clone();
        device.set_device_lost_callback(move |reason, msg| {
            if let Ok(mut l) = lost_sink.lock() {
                *l = Some(format!("{reason:?}: {msg}"));
            }
        });
        Ok(Gpu { device, queue, info, limits, timestamps, uncaptured, lost })
    }

    /// Adapter name, backend and type, for logs and [`crate::backend::Backend::name`].
    pub fn describe(&self) -> String {
        describe(&self.info)
    }

    /// Runs `f` inside validation, out-of-memory and internal error scopes and returns its value,
    /// or the first captured error, prefixed by `what`.
    pub fn scope<T>(&self, what: &str, f: impl FnOnce() -> T) -> Result<T> {
        let internal = self.device.push_error_scope(wgpu::ErrorFilter::Internal);
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let validation = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let value = f();
        let errors = [validation.pop(), oom.pop(), internal.pop()].map(resolve);
        if let Some(e) = errors.into_iter().flatten().next() {
            return Err(Error::Gpu(format!("{what}: {e}")));
        }
        self.check()?;
        Ok(value)
    }

    /// Fails if the device was lost or an error escaped the error scopes.
    pub fn check(&self) -> Result<()> {
        if let Some(reason) = self.lost.lock().ok().and_then(|l| l.clone()) {
            return Err(Error::Gpu(format!("device lost ({}): {reason}", self.describe())));
        }
        if let Some(e) = self.uncaptured.lock().ok().and_then(|mut v| v.drain(..).next()) {
            return Err(Error::Gpu(e));
        }
        Ok(())
    }
}
