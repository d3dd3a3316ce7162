//! The WGSL kernels, assembled from `shaders/*.wgsl`, and their compute pipelines.
//!
//! Every kernel's source is `common.wgsl` (binding convention, per-step uniform, activations)
//! plus its family file; the 2-D convolutions add tile constants, a gather hook file and the
//! shared GEMM core, the noise kernels add `rng.wgsl`. [`Kernel::source`] is the one place that
//! assembles a source, used both to build pipelines and by the naga validation test, so the test
//! validates exactly the text that runs.
//!
//! All pipelines share one pipeline layout: group 0 (per op: uniform slot, 4 read-only inputs,
//! the op's params, 2 read-write outputs) and group 1 (the per-step uniform, dynamic offset).

use std::collections::HashMap;
use std::num::NonZeroU64;

use super::device::Gpu;
use crate::error::{Error, Result};

const COMMON: &str = include_str!("../../shaders/common.wgsl");
const RNG: &str = include_str!("../../shaders/rng.wgsl");
const CONV2D_GEMM: &str = include_str!("../../shaders/conv2d_gemm.wgsl");
const CONV2D: &str = include_str!("../../shaders/conv2d.wgsl");
const CONV_TRANSPOSE2D: &str = include_str!("../../shaders/conv_transpose2d.wgsl");
const LINEAR: &str = include_str!("../../shaders/linear.wgsl");
const CONV1D: &str = include_str!("../../shaders/conv1d.wgsl");
const CONV_TRANSPOSE1D: &str = include_str!("../../shaders/conv_transpose1d.wgsl");
const DDPM: &str = include_str!("../../shaders/ddpm.wgsl");
const DECODE: &str = include_str!("../../shaders/decode.wgsl");
const RNG_TEST: &str = include_str!("../../shaders/rng_test.wgsl");

/// Bytes of one op's uniform slot and of one step's slot (the dynamic-offset stride).
pub const SLOT: u64 = 256;
/// Bytes of the `Step` struct the kernels read from group 1.
pub const STEP_BYTES: u64 = 64;

/// Output tile of the 2-D convolution GEMM: `bm` output channels x `bn` pixels, K-tiles of `bk`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Tile {
    M64N64,
    M32N128,
    M16N256,
}

impl Tile {
    pub const ALL: [Tile; 3] = [Tile::M64N64, Tile::M32N128, Tile::M16N256];

    /// (BM, BN, BK)
    pub fn dims(self) -> (u32, u32, u32) {
        match self {
            Tile::M64N64 => (64, 64, 16),
            Tile::M32N128 => (32, 128, 16),
            Tile::M16N256 => (16, 256, 8),
        }
    }

    /// Relative throughput of the tile (its FMA-to-load ratio is the same; smaller BM reuses each
    /// gathered input pixel over fewer output channels). Measured on lavapipe: 1 : 0.82 : 0.64.
    fn efficiency(self) -> f64 {
        match self {
            Tile::M64N64 => 1.0,
            Tile::M32N128 => 0.85,
            Tile::M16N256 => 0.65,
        }
    }

    /// The tile with the least estimated time for `cout` output channels: padded rows over
    /// efficiency (24 channels take 32x128, 48 take 64x64, 8 take 16x256).
    pub fn for_cout(cout: usize) -> Tile {
        let cost = |t: Tile| (cout as u32).div_ceil(t.dims().0) as f64 * t.dims().0 as f64 / t.efficiency();
        let mut best = Tile::M64N64;
        for t in [Tile::M32N128, Tile::M16N256] {
            if cost(t) < cost(best) {
                best = t;
            }
        }
        best
    }
}

/// How the U-Net's 1-D convolution kernels (shaders/conv1d.wgsl and conv_transpose1d.wgsl) shape
/// their workgroups, chosen per adapter ([`Conv1dShape::for_adapter`]). Both shapes compute the
/// same block of outputs per workgroup, so the grid is the same; they differ in how many threads
/// share an output's sum and in how the group statistics are reduced.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Conv1dShape {
    /// 64 threads; a block's 64 outputs are one per thread, each a serial sum over its whole
    /// K (up to 768 products in the U-Net), and each statistic is a serial sum of the 64 partials
    /// in every thread after one barrier (the transposed kernel has none). For software
    /// rasterisers (lavapipe), which run a workgroup's threads as loops and pay for each barrier
    /// with a pass over all of them.
    Narrow,
    /// This many threads (a power of two, 64 to 1024): an output's K split over as many lanes as
    /// fit (16 for a 64-output block at 1024 threads: 48 products each instead of 768), and tree
    /// reductions over the partials that can be nonzero. For real GPUs, where each of the denoiser's
    /// small dispatches takes as long as its longest serial chain.
    Wide(u32),
}

impl Conv1dShape {
    /// Threads per workgroup.
    pub fn threads(self) -> u32 {
        match self {
            Conv1dShape::Narrow => 64,
            Conv1dShape::Wide(n) => n,
        }
    }

    /// Narrow on software adapters (and any whose type is not a GPU's), [`Conv1dShape::widest`]
    /// on a real GPU.
    pub fn for_adapter(device_type: wgpu::DeviceType, limits: &wgpu::Limits) -> Conv1dShape {
        if super::device::is_real_gpu(device_type) {
            Conv1dShape::widest(limits)
        } else {
            Conv1dShape::Narrow
        }
    }

    /// Wide, with the largest power of two up to 1024 threads that a device with `limits`
    /// allows (the executor refuses a device that allows fewer than 256, see `check_setups`).
    pub fn widest(limits: &wgpu::Limits) -> Conv1dShape {
        let max = limits.max_compute_invocations_per_workgroup.min(limits.max_compute_workgroup_size_x).clamp(64, 1024);
        Conv1dShape::Wide(1 << max.ilog2())
    }
}

impl std::fmt::Display for Conv1dShape {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Conv1dShape::Narrow => write!(f, "narrow (64 threads, serial sums)"),
            Conv1dShape::Wide(n) => write!(f, "wide ({n} threads, tree sums)"),
        }
    }
}

/// One compute kernel (a pipeline): a source and an entry point.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Kernel {
    Conv2d(Tile),
    ConvTranspose2d(Tile),
    Linear,
    Conv1d(Conv1dShape),
    ConvTranspose1d(Conv1dShape),
    DdpmInit,
    DdpmStep,
    Decode,
    /// Raw Philox output, for the bit-exactness test only.
    RngTest,
}

impl Kernel {
    /// Every kernel, for the validation test.
    pub fn all() -> Vec<Kernel> {
        let mut v: Vec<Kernel> = Tile::ALL.iter().flat_map(|&t| [Kernel::Conv2d(t), Kernel::ConvTranspose2d(t)]).collect();
        v.extend([
            Kernel::Linear,
            Kernel::Conv1d(Conv1dShape::Narrow),
            Kernel::Conv1d(Conv1dShape::Wide(256)),
            Kernel::Conv1d(Conv1dShape::Wide(1024)),
            Kernel::ConvTranspose1d(Conv1dShape::Narrow),
            Kernel::ConvTranspose1d(Conv1dShape::Wide(256)),
            Kernel::ConvTranspose1d(Conv1dShape::Wide(1024)),
            Kernel::DdpmInit,
            Kernel::DdpmStep,
            Kernel::Decode,
            Kernel::RngTest,
        ]);
        v
    }

    pub fn label(&self) -> String {
        match self {
            Kernel::Conv2d(t) | Kernel::ConvTranspose2d(t) => {
                let (m, n, k) = t.dims();
                let base = if matches!(self, Kernel::Conv2d(_)) { "conv2d" } else { "conv_transpose2d" };
                format!("{base}_{m}x{n}x{k}")
            }
            Kernel::Linear => "linear".into(),
            Kernel::Conv1d(Conv1dShape::Narrow) => "conv1d".into(),
            Kernel::Conv1d(Conv1dShape::Wide(n)) => format!("conv1d_wide{n}"),
            Kernel::ConvTranspose1d(Conv1dShape::Narrow) => "conv_transpose1d".into(),
            Kernel::ConvTranspose1d(Conv1dShape::Wide(n)) => format!("conv_transpose1d_wide{n}"),
            Kernel::DdpmInit => "ddpm_init".into(),
            Kernel::DdpmStep => "ddpm_step".into(),
            Kernel::Decode => "decode".into(),
            Kernel::RngTest => "rng_test".into(),
        }
    }

    pub fn entry_point(&self) -> &'static str {
        match self {
            Kernel::DdpmInit => "ddpm_init",
            Kernel::DdpmStep => "ddpm_step",
            _ => "main",
        }
    }

    /// The complete WGSL source of this kernel, exactly as it is compiled.
    pub fn source(&self) -> String {
        let mut s = String::from(COMMON);
        match self {
            Kernel::Conv2d(t) | Kernel::ConvTranspose2d(t) => {
                let (m, n, k) = t.dims();
                s += &format!("\nconst BM: u32 = {m}u;\nconst BN: u32 = {n}u;\nconst BK: u32 = {k}u;\n\n");
                s += if matches!(self, Kernel::Conv2d(_)) { CONV2D } else { CONV_TRANSPOSE2D };
                s += CONV2D_GEMM;
            }
            Kernel::Linear => s += LINEAR,
            Kernel::Conv1d(shape) => {
                let tree = matches!(shape, Conv1dShape::Wide(_));
                s += &format!("\nconst WG: u32 = {}u;\nconst TREE: bool = {tree};\n\n", shape.threads());
                s += CONV1D;
            }
            Kernel::ConvTranspose1d(shape) => {
                // The launch grid's outputs per workgroup in either shape.
                let (wg, lanes) = (shape.threads(), shape.threads() / super::launch::ELEMENTS_PER_GROUP);
                s += &format!("\nconst WG: u32 = {wg}u;\nconst LANES: u32 = {lanes}u;\n\n");
                s += CONV_TRANSPOSE1D;
            }
            Kernel::DdpmInit | Kernel::DdpmStep => {
                s += RNG;
                s += DDPM;
            }
            Kernel::Decode => s += DECODE,
            Kernel::RngTest => {
                s += RNG;
                s += RNG_TEST;
            }
        }
        s
    }
}

/// Validates a WGSL source with naga (no adapter needed); the error names the kernel and line.
pub fn validate_wgsl(label: &str, source: &str) -> Result<()> {
    let module = naga::front::wgsl::parse_str(source).map_err(|e| Error::Gpu(format!("shader {label}: {}", e.emit_to_string(source))))?;
    naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::default())
        .validate(&module)
        .map_err(|e| Error::Gpu(format!("shader {label}: {}", e.emit_to_string(source))))?;
    Ok(())
}

/// The shared layouts and the pipelines built so far (each kernel compiled once per device).
pub struct Pipelines {
    pub op_layout: wgpu::BindGroupLayout,
    pub step_layout: wgpu::BindGroupLayout,
    layout: wgpu::PipelineLayout,
    cache: HashMap<Kernel, wgpu::ComputePipeline>,
}

/// Group-0 binding numbers (see shaders/common.wgsl).
pub mod binding {
    pub const UNIFORM: u32 = 0;
    pub const IN: [u32; 4] = [1, 2, 3, 4];
    pub const PARAMS: u32 = 5;
    pub const OUT: [u32; 2] = [6, 7];
}

fn storage(binding: u32, read_only: bool) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Storage { read_only },
            has_dynamic_offset: false,
            min_binding_size: None,
        },
        count: None,
    }
}

impl Pipelines {
    pub fn new(gpu: &Gpu) -> Result<Self> {
        gpu.scope("bind group layouts", || {
            let d = &gpu.device;
            let mut entries = vec![wgpu::BindGroupLayoutEntry {
                binding: binding::UNIFORM,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer { ty: wgpu::BufferBindingType::Uniform, has_dynamic_offset: false, min_binding_size: None },
                count: None,
            }];
            entries.extend(binding::IN.iter().map(|&b| storage(b, true)));
            entries.push(storage(binding::PARAMS, true));
            entries.extend(binding::OUT.iter().map(|&b| storage(b, false)));
            let op_layout = d.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor { label: Some("op"), entries: &entries });
            let step_layout = d.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some("step"),
                entries: &[wgpu::BindGroupLayoutEntry {
                    binding: 0,
                    visibility: wgpu::ShaderStages::COMPUTE,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: true,
                        min_binding_size: NonZeroU64::new(STEP_BYTES),
                    },
                    count: None,
                }],
            });
            let layout = d.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some("topodiffuser"),
                bind_group_layouts: &[Some(&op_layout), Some(&step_layout)],
                immediate_size: 0,
            });
            Pipelines { op_layout, step_layout, layout, cache: HashMap::new() }
        })
    }

    /// The pipeline of `kernel`, compiled on first use (at load time) inside an error scope.
    pub fn get(&mut self, gpu: &Gpu, kernel: Kernel) -> Result<wgpu::ComputePipeline> {
        if let Some(p) = self.cache.get(&kernel) {
            return Ok(p.clone());
        }
        let pipeline = self.compile(gpu, &kernel.label(), &kernel.source(), kernel.entry_point())?;
        self.cache.insert(kernel, pipeline.clone());
        Ok(pipeline)
    }

    /// Compiles a WGSL source against the shared layout; shader and pipeline errors come back as
    /// [`Error::Gpu`] (captured by error scopes), never as a panic.
    pub fn compile(&self, gpu: &Gpu, label: &str, source: &str, entry_point: &str) -> Result<wgpu::ComputePipeline> {
        gpu.scope(&format!("compiling {label}"), || {
            let module = gpu
                .device
                .create_shader_module(wgpu::ShaderModuleDescriptor { label: Some(label), source: wgpu::ShaderSource::Wgsl(source.into()) });
            gpu.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(label),
                layout: Some(&self.layout),
                module: &module,
                entry_point: Some(entry_point),
                compilation_options: wgpu::PipelineCompilationOptions {
                    constants: &[],
                    // Every kernel writes its workgroup memory before reading it.
                    zero_initialize_workgroup_memory: false,
                },
                cache: None,
            })
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conv1d_shape_is_narrow_on_software_adapters_and_the_widest_allowed_on_gpus() {
        let limits =
            |n: u32| wgpu::Limits { max_compute_invocations_per_workgroup: n, max_compute_workgroup_size_x: n, ..Default::default() };
        assert_eq!(Conv1dShape::for_adapter(wgpu::DeviceType::Cpu, &limits(1024)), Conv1dShape::Narrow);
        assert_eq!(Conv1dShape::for_adapter(wgpu::DeviceType::Other, &limits(1024)), Conv1dShape::Narrow);
        assert_eq!(Conv1dShape::for_adapter(wgpu::DeviceType::DiscreteGpu, &limits(1024)), Conv1dShape::Wide(1024));
        assert_eq!(Conv1dShape::for_adapter(wgpu::DeviceType::IntegratedGpu, &limits(256)), Conv1dShape::Wide(256));
        // A power of two within both limits, and never above 1024.
        assert_eq!(Conv1dShape::widest(&limits(768)), Conv1dShape::Wide(512));
        assert_eq!(Conv1dShape::widest(&limits(2048)), Conv1dShape::Wide(1024));
        let l = wgpu::Limits { max_compute_invocations_per_workgroup: 1024, max_compute_workgroup_size_x: 256, ..Default::default() };
        assert_eq!(Conv1dShape::widest(&l), Conv1dShape::Wide(256));
    }

    #[test]
    fn conv1d_sources_carry_their_shape() {
        let narrow = Kernel::Conv1d(Conv1dShape::Narrow).source();
        assert!(narrow.contains("const WG: u32 = 64u;") && narrow.contains("const TREE: bool = false;"));
        let wide = Kernel::Conv1d(Conv1dShape::Wide(512)).source();
        assert!(wide.contains("const WG: u32 = 512u;") && wide.contains("const TREE: bool = true;"));
        assert_ne!(Kernel::Conv1d(Conv1dShape::Narrow).label(), Kernel::Conv1d(Conv1dShape::Wide(512)).label());
        let t = Kernel::ConvTranspose1d(Conv1dShape::Wide(1024)).source();
        assert!(t.contains("const WG: u32 = 1024u;") && t.contains("const LANES: u32 = 16u;"));
        assert!(Kernel::ConvTranspose1d(Conv1dShape::Narrow).source().contains("const LANES: u32 = 1u;"));
    }
}
