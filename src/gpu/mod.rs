//! The GPU backend: hand-written WGSL kernels (`shaders/*.wgsl`) run through wgpu, executing the
//! same compiled [`crate::plan::Plan`] as the CPU path. docs/GPU_KERNELS.md describes the kernels.
//!
//! - [`device`]: adapter choice (`TOPODIFFUSER_ADAPTER`), device with the adapter's limits, error
//!   scopes, device loss.
//! - [`pipelines`]: kernel sources and their compute pipelines.
//! - `launch`: each op's launch (kernel, uniforms, re-laid-out parameters, bindings, grid),
//!   derived from the plan alone, and the check of a plan against the device's limits.
//! - [`executor`]: [`GpuBackend`], the [`crate::backend::Backend`] implementation.

pub mod device;
pub mod executor;
mod launch;
pub mod pipelines;

pub use device::{AdapterPolicy, Gpu, ADAPTER_ENV};
pub use executor::{GpuBackend, GpuContext, Stages};
pub use launch::check_limits;
pub use pipelines::Conv1dShape;

use crate::plan::Plan;

/// Environment variable that makes GPU tests fail (instead of skip) when no adapter exists.
pub const REQUIRE_GPU_ENV: &str = "TOPODIFFUSER_REQUIRE_GPU";

/// `BackendChoice::Auto`: the GPU backend on a real GPU adapter (discrete, integrated or
/// virtual), or, for the CPU path, `Ok(None)` when there is none and `Err(why)` when there is
/// one that cannot be opened or set up. A CPU-type software adapter such as lavapipe is never
/// chosen here: it is slower than the CPU path. If `TOPODIFFUSER_ADAPTER` is set, the named
/// adapter is used whatever its type.
pub fn auto_backend(plan: &Plan, max_rows: usize) -> Result<Option<GpuBackend>, String> {
    let ctx = match GpuContext::open(AdapterPolicy::RealGpu) {
        Ok(Some(ctx)) => ctx,
        Ok(None) => return Ok(None),
        Err(e) => return Err(format!("no usable GPU ({e})")),
    };
    GpuBackend::with_context(ctx, plan, max_rows).map(Some).map_err(|e| format!("the GPU backend could not be set up ({e})"))
}

/// For GPU tests: a shared device on any adapter (lavapipe included). Without one, panics when
/// `TOPODIFFUSER_REQUIRE_GPU=1` (CI), else prints a loud skip message and returns `None`.
pub fn test_context() -> Option<std::sync::Arc<GpuContext>> {
    static CTX: std::sync::OnceLock<Result<std::sync::Arc<GpuContext>, String>> = std::sync::OnceLock::new();
    let ctx = CTX.get_or_init(|| match GpuContext::open(AdapterPolicy::Any) {
        Ok(Some(c)) => Ok(c),
        Ok(None) => Err("no adapter".into()),
        Err(e) => Err(e.to_string()),
    });
    match ctx {
        Ok(c) => Some(c.clone()),
        Err(e) => {
            if std::env::var(REQUIRE_GPU_ENV).is_ok_and(|v| v == "1") {
                panic!("{REQUIRE_GPU_ENV}=1 but no GPU adapter is usable: {e}");
            }
            // Straight to the process's stderr: libtest captures `eprintln!` of passing tests.
            use std::io::Write;
            let _ = writeln!(
                std::io::stderr(),
                "\n==================== SKIPPED: GPU TEST ====================\n\
                 no wgpu adapter is usable ({e}).\n\
                 Install lavapipe (mesa-vulkan-drivers) or set {REQUIRE_GPU_ENV}=1 to make this a failure.\n\
                 ==========================================================="
            );
            None
        }
    }
}
