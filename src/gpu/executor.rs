//! The wgpu executor: runs the same [`Plan`] as [`crate::cpu::CpuBackend`], op for op.
//!
//! Load time does all input-independent work: every plan buffer is allocated once for
//! `max_rows` rows, each op's parameters are re-laid-out and uploaded once into its own storage
//! buffer, each op gets its 256-byte slot in one uniform buffer and one bind group, and every
//! pipeline is compiled. A prediction only writes the BEV, the per-step uniforms (DDPM
//! coefficients and timestep, rows, seed) and, for supplied noise, the noise buffer with
//! `queue.write_buffer`, records and submits the encoder pass, then records and submits the
//! denoising pass while the GPU runs the first (each pass with timestamp writes when the adapter
//! has them; the second command buffer ends with copies of every result into one staging
//! buffer), and maps that staging buffer once. It creates no buffers, bind groups or pipelines.

use std::num::NonZeroU64;
use std::sync::{Arc, Condvar, Mutex, PoisonError};
use std::time::{Duration, Instant};

use super::device::{AdapterPolicy, Gpu};
use super::launch::{check_setups, setup_op, Grid, OpSetup, Res};
use super::pipelines::{binding, Conv1dShape, Kernel, Pipelines, SLOT, STEP_BYTES};
use crate::backend::{refill, Backend, GpuTimes, RawPrediction, Request, StageTimes};
use crate::error::{Error, Result};
use crate::model::sampler::StepCoefs;
use crate::noise::Noise;
use crate::plan::{BufId, Op, Plan};

/// A device plus its pipelines, shareable by several executors (the tests share one).
pub struct GpuContext {
    pub gpu: Gpu,
    pipelines: Mutex<Pipelines>,
}

impl GpuContext {
    /// Opens the adapter chosen by `policy` (see [`super::device`]); `Ok(None)` when the policy
    /// is [`AdapterPolicy::RealGpu`] and there is no real GPU.
    pub fn open(policy: AdapterPolicy) -> Result<Option<Arc<GpuContext>>> {
        match Gpu::open(policy)? {
            Some(gpu) => Ok(Some(Arc::new(GpuContext::new(gpu)?))),
            None => Ok(None),
        }
    }

    pub fn new(gpu: Gpu) -> Result<GpuContext> {
        let pipelines = Pipelines::new(&gpu)?;
        Ok(GpuContext { gpu, pipelines: Mutex::new(pipelines) })
    }

    /// The compute pipeline of `kernel` (compiled once per context).
    pub fn pipeline(&self, kernel: Kernel) -> Result<wgpu::ComputePipeline> {
        let mut p = self.pipelines.lock().map_err(|_| Error::Gpu("pipeline cache poisoned".into()))?;
        p.get(&self.gpu, kernel)
    }

    /// Compiles arbitrary WGSL against the shared layout (for tests of the error paths).
    pub fn compile_wgsl(&self, label: &str, source: &str, entry_point: &str) -> Result<wgpu::ComputePipeline> {
        let p = self.pipelines.lock().map_err(|_| Error::Gpu("pipeline cache poisoned".into()))?;
        p.compile(&self.gpu, label, source, entry_point)
    }

    fn layouts<T>(&self, f: impl FnOnce(&wgpu::BindGroupLayout, &wgpu::BindGroupLayout) -> T) -> Result<T> {
        let p = self.pipelines.lock().map_err(|_| Error::Gpu("pipeline cache poisoned".into()))?;
        Ok(f(&p.op_layout, &p.step_layout))
    }
}

/// One recorded op: pipeline, bind group and launch size.
struct Dispatch {
    pipeline: wgpu::ComputePipeline,
    bind_group: wgpu::BindGroup,
    grid: Grid,
    kernel: Kernel,
}

/// The per-step uniform (`Step` in shaders/common.wgsl).
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
struct StepSlot {
    coefs: StepCoefs,
    rows: u32,
    samples_per_scene: u32,
    seed_lo: u32,
    seed_hi: u32,
    noise_mode: u32,
    steps: u32,
    first_step: u32,
    _pad: u32,
}

const _: () = assert!(std::mem::size_of::<StepSlot>() as u64 == STEP_BYTES);

/// Which parts of a prediction to record (everything, for [`Backend::predict`]).
#[derive(Clone, Copy, Debug)]
pub struct Stages {
    pub encoder: bool,
    /// x_T init before the steps.
    pub init: bool,
    pub finish: bool,
}

impl Stages {
    pub const ALL: Stages = Stages { encoder: true, init: true, finish: true };
}

/// Byte ranges of the results in the staging buffer.
#[derive(Clone, Copy, Debug)]
struct Readback {
    traj: u64,
    sample: u64,
    first_eps: u64,
    road: u64,
    cond: u64,
    /// The MTP baseline's mode logits (`n_logits` = 0 otherwise).
    logits: u64,
    n_logits: usize,
    ts: u64,
    size: u64,
}

pub struct GpuBackend {
    ctx: Arc<GpuContext>,
    bufs: Vec<wgpu::Buffer>,
    _params: Vec<wgpu::Buffer>,
    _op_uniforms: wgpu::Buffer,
    step_uniforms: wgpu::Buffer,
    step_bind_group: wgpu::BindGroup,
    noise: wgpu::Buffer,
    first_eps: wgpu::Buffer,
    staging: wgpu::Buffer,
    queries: Option<(wgpu::QuerySet, wgpu::Buffer)>,
    encoder_ops: Vec<Dispatch>,
    init: Dispatch,
    step_ops: Vec<Dispatch>,
    finish_ops: Vec<Dispatch>,
    readback: Readback,
    max_rows: usize,
    max_steps: usize,
    waypoints: usize,
    n_buffers: usize,
    step_bytes: Vec<u8>,
    /// Where the staging buffer's map callback reports, kept from one prediction to the next.
    mapped: MapSignal,
    conv1d: Conv1dShape,
}

impl GpuBackend {
    /// `BackendChoice::Gpu`: any adapter (software ones included), `TOPODIFFUSER_ADAPTER` honoured.
    pub fn new(plan: &Plan, max_rows: usize) -> Result<Self> {
        let ctx = GpuContext::open(AdapterPolicy::Any)?.ok_or_else(|| Error::Gpu("no GPU adapter found".into()))?;
        Self::with_context(ctx, plan, max_rows)
    }

    /// Sets the plan up on an open device: checks limits, allocates, uploads, compiles, binds.
    /// The 1-D convolutions take the adapter's shape ([`Conv1dShape::for_adapter`]).
    pub fn with_context(ctx: Arc<GpuContext>, plan: &Plan, max_rows: usize) -> Result<Self> {
        let shape = Conv1dShape::for_adapter(ctx.gpu.info.device_type, &ctx.gpu.limits);
        Self::with_conv1d_shape(ctx, plan, max_rows, shape)
    }

    /// [`GpuBackend::with_context`] with the 1-D convolutions in workgroups of `shape`, whatever
    /// the adapter (the tests hold both shapes to the CPU on lavapipe; the profile compares them).
    pub fn with_conv1d_shape(ctx: Arc<GpuContext>, plan: &Plan, max_rows: usize, shape: Conv1dShape) -> Result<Self> {
        if max_rows == 0 {
            return Err(Error::arg("samples", "K must be at least 1"));
        }
        let gpu = &ctx.gpu;
        gpu.check()?;
        let n_train = plan.num_train_timesteps;
        let t = plan.waypoints;
        let all_ops: Vec<&Op> = plan.encoder.iter().chain(&plan.step).chain(&plan.finish).collect();
        let mut setups = all_ops.iter().map(|op| setup_op(plan, op, n_train, shape)).collect::<Result<Vec<_>>>()?;
        check_setups(plan, &setups, max_rows, &gpu.limits)?;
        let (n, l) = (shape.threads(), &gpu.limits);
        if !n.is_power_of_two()
            || !(64..=1024).contains(&n)
            || n > l.max_compute_invocations_per_workgroup.min(l.max_compute_workgroup_size_x)
        {
            return Err(Error::Gpu(format!(
                "conv1d workgroups of {n} threads: expected a power of two from 64 to 1024 within the device's limits \
                 (max_compute_invocations_per_workgroup {}, max_compute_workgroup_size_x {})",
                l.max_compute_invocations_per_workgroup, l.max_compute_workgroup_size_x
            )));
        }
        // The x_T init: a launch of its own, no plan op.
        setups.push(OpSetup {
            kernel: Kernel::DdpmInit,
            uniform: vec![t as u32, 0, 0, 0],
            params: Vec::new(),
            ins: [None, Some(Res::Noise), None, None],
            outs: [Some(Res::Buf(plan.sample)), None],
            grid: Grid::Elements(2 * t as u32),
            name: "ddpm_init".into(),
        });
        let pipelines = setups.iter().map(|s| ctx.pipeline(s.kernel)).collect::<Result<Vec<_>>>()?;

        let rb = {
            let f = |n: usize| (n * 4) as u64;
            let traj = 0;
            let sample = traj + f(max_rows * t * 2);
            let first_eps = sample + f(max_rows * 2 * t);
            let road = first_eps + f(max_rows * 2 * t);
            let cond = road + f(plan.buffer_len(plan.road_map, max_rows));
            let logits = cond + f(plan.buffer_len(plan.cond, max_rows));
            let n_logits = plan.mtp.as_ref().map_or(0, |m| m.modes);
            let ts = (logits + f(n_logits)).next_multiple_of(8);
            Readback { traj, sample, first_eps, road, cond, logits, n_logits, ts, size: ts + 32 }
        };

        let setup = gpu.scope("allocating and uploading buffers", || {
            let d = &gpu.device;
            let storage = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::COPY_SRC;
            let mk = |label: &str, bytes: u64, usage| {
                d.create_buffer(&wgpu::BufferDescriptor {
                    label: Some(label),
                    size: bytes.max(16).next_multiple_of(4),
                    usage,
                    mapped_at_creation: false,
                })
            };
            let bufs: Vec<wgpu::Buffer> =
                (0..plan.buffers.len()).map(|i| mk(&plan.buffers[i].name, plan.buffer_len(i, max_rows) as u64 * 4, storage)).collect();
            let params: Vec<Option<wgpu::Buffer>> = setups
                .iter()
                .map(|s| {
                    (!s.params.is_empty()).then(|| {
                        let b = mk(&format!("{} params", s.name), s.params.len() as u64 * 4, storage);
                        gpu.queue.write_buffer(&b, 0, bytemuck::cast_slice(&s.params));
                        b
                    })
                })
                .collect();
            let op_uniforms = mk("op uniforms", SLOT * setups.len() as u64, wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST);
            let mut words = vec![0u32; setups.len() * (SLOT as usize / 4)];
            for (i, s) in setups.iter().enumerate() {
                words[i * SLOT as usize / 4..][..s.uniform.len()].copy_from_slice(&s.uniform);
            }
            gpu.queue.write_buffer(&op_uniforms, 0, bytemuck::cast_slice(&words));
            let step_uniforms =
                mk("step uniforms", SLOT * n_train.max(1) as u64, wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST);
            let noise = mk("noise", ((n_train + 1) * max_rows * 2 * t) as u64 * 4, storage);
            let first_eps = mk("first_eps", (max_rows * 2 * t) as u64 * 4, storage);
            let staging = mk("staging", rb.size, wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST);
            let dummy_ro = mk("unused input", 16, wgpu::BufferUsages::STORAGE);
            let dummy_rw = mk("unused output", 16, wgpu::BufferUsages::STORAGE);
            let queries = gpu.timestamps.then(|| {
                let qs = d.create_query_set(&wgpu::QuerySetDescriptor {
                    label: Some("stage timestamps"),
                    ty: wgpu::QueryType::Timestamp,
                    count: 4,
                });
                let qb = mk("timestamps", 256, wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC);
                (qs, qb)
            });
            (bufs, params, op_uniforms, step_uniforms, noise, first_eps, staging, dummy_ro, dummy_rw, queries)
        })?;
        let (bufs, params, op_uniforms, step_uniforms, noise, first_eps, staging, dummy_ro, dummy_rw, queries) = setup;

        let (dispatches, step_bind_group) = gpu.scope("creating bind groups", || {
            ctx.layouts(|op_layout, step_layout| {
                // `None`: the op's own param buffer.
                let shared = |r: Res| match r {
                    Res::Buf(id) => Some(&bufs[id]),
                    Res::Noise => Some(&noise),
                    Res::FirstEps => Some(&first_eps),
                    Res::Params => None,
                };
                let dispatches: Vec<Dispatch> = setups
                    .iter()
                    .zip(&params)
                    .zip(pipelines)
                    .enumerate()
                    .map(|(i, ((s, prm), pipeline))| {
                        let mut entries = vec![wgpu::BindGroupEntry {
                            binding: binding::UNIFORM,
                            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                                buffer: &op_uniforms,
                                offset: i as u64 * SLOT,
                                size: NonZeroU64::new(SLOT),
                            }),
                        }];
                        for (slot, r) in s.ins.iter().enumerate() {
                            let b = r.map_or(&dummy_ro, |r| shared(r).unwrap_or_else(|| prm.as_ref().unwrap_or(&dummy_ro)));
                            entries.push(wgpu::BindGroupEntry { binding: binding::IN[slot], resource: b.as_entire_binding() });
                        }
                        entries.push(wgpu::BindGroupEntry {
                            binding: binding::PARAMS,
                            resource: prm.as_ref().unwrap_or(&dummy_ro).as_entire_binding(),
                        });
                        for (slot, r) in s.outs.iter().enumerate() {
                            let b = r.map_or(&dummy_rw, |r| shared(r).unwrap_or(&dummy_rw));
                            entries.push(wgpu::BindGroupEntry { binding: binding::OUT[slot], resource: b.as_entire_binding() });
                        }
                        let bind_group = gpu.device.create_bind_group(&wgpu::BindGroupDescriptor {
                            label: Some(&s.name),
                            layout: op_layout,
                            entries: &entries,
                        });
                        Dispatch { pipeline, bind_group, grid: s.grid, kernel: s.kernel }
                    })
                    .collect();
                let step_bind_group = gpu.device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some("step"),
                    layout: step_layout,
                    entries: &[wgpu::BindGroupEntry {
                        binding: 0,
                        resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                            buffer: &step_uniforms,
                            offset: 0,
                            size: NonZeroU64::new(STEP_BYTES),
                        }),
                    }],
                });
                (dispatches, step_bind_group)
            })
        })??;

        let mut it = dispatches.into_iter();
        let encoder_ops: Vec<Dispatch> = it.by_ref().take(plan.encoder.len()).collect();
        let step_ops: Vec<Dispatch> = it.by_ref().take(plan.step.len()).collect();
        let finish_ops: Vec<Dispatch> = it.by_ref().take(plan.finish.len()).collect();
        let init = it.next().expect("init dispatch");
        // Flush the uploads now so that load time, not the first prediction, pays for them.
        gpu.queue.submit([]);
        gpu.device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| Error::Gpu(format!("uploading weights: {e}")))?;
        gpu.check()?;
        Ok(GpuBackend {
            bufs,
            _params: params.into_iter().flatten().collect(),
            _op_uniforms: op_uniforms,
            step_uniforms,
            step_bind_group,
            noise,
            first_eps,
            staging,
            queries,
            encoder_ops,
            init,
            step_ops,
            finish_ops,
            readback: rb,
            max_rows,
            max_steps: n_train,
            waypoints: t,
            n_buffers: plan.buffers.len(),
            step_bytes: vec![0u8; n_train.max(1) * SLOT as usize],
            mapped: MapSignal::default(),
            conv1d: shape,
            ctx,
        })
    }

    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    /// The workgroup shape of this executor's 1-D convolutions.
    pub fn conv1d_shape(&self) -> Conv1dShape {
        self.conv1d
    }

    /// Dispatches one prediction records: encoder ops, init, `steps` x step ops, finish ops.
    pub fn dispatch_count(&self, steps: usize) -> usize {
        self.encoder_ops.len() + 1 + steps * self.step_ops.len() + self.finish_ops.len()
    }

    fn validate(&self, plan: &Plan, rows: usize, steps: usize) -> Result<()> {
        if plan.buffers.len() != self.n_buffers || plan.waypoints != self.waypoints {
            return Err(Error::Gpu("predict called with a plan other than the one this executor was built for".into()));
        }
        if rows == 0 || rows > self.max_rows {
            return Err(Error::arg("samples", format!("this predictor was built for 1..={} samples, got {rows}", self.max_rows)));
        }
        if steps > self.max_steps {
            return Err(Error::arg("steps", format!("at most {} steps, got {steps}", self.max_steps)));
        }
        Ok(())
    }

    /// Writes the per-step uniforms and, for supplied noise, the noise buffer.
    fn write_request(&mut self, rows: usize, coefs: &[StepCoefs], noise: &Noise) -> Result<()> {
        let (mode, seed) = match noise {
            Noise::Seeded(seed) => (0u32, *seed),
            Noise::Supplied { samples, steps, waypoints, x_t, z } => {
                let per = 2 * self.waypoints;
                if *samples != rows
                    || *steps != coefs.len()
                    || *waypoints != self.waypoints
                    || x_t.len() != rows * per
                    || z.len() != steps * rows * per
                {
                    return Err(Error::arg(
                        "noise",
                        format!("supplied noise is for K = {samples}, N = {steps}; the request is K = {rows}, N = {}", coefs.len()),
                    ));
                }
                let q = &self.ctx.gpu.queue;
                q.write_buffer(&self.noise, 0, bytemuck::cast_slice(x_t));
                if !z.is_empty() {
                    q.write_buffer(&self.noise, (rows * per * 4) as u64, bytemuck::cast_slice(z));
                }
                (1u32, 0)
            }
        };
        let n = coefs.len().max(1);
        for j in 0..n {
            let slot = StepSlot {
                coefs: coefs.get(j).copied().unwrap_or(StepCoefs {
                    t: 0,
                    noise_step: 0,
                    sqrt_ab: 1.0,
                    sqrt_one_minus_ab: 0.0,
                    c_x0: 1.0,
                    c_xt: 0.0,
                    sigma: 0.0,
                    clip: 1.0,
                }),
                rows: rows as u32,
                samples_per_scene: rows as u32,
                seed_lo: seed as u32,
                seed_hi: (seed >> 32) as u32,
                noise_mode: mode,
                steps: coefs.len() as u32,
                first_step: (j == 0) as u32,
                _pad: 0,
            };
            self.step_bytes[j * SLOT as usize..][..STEP_BYTES as usize].copy_from_slice(bytemuck::bytes_of(&slot));
        }
        self.ctx.gpu.queue.write_buffer(&self.step_uniforms, 0, &self.step_bytes[..n * SLOT as usize]);
        Ok(())
    }

    /// Records the encoder pass and the denoising pass (init, `steps` steps, finish).
    fn record(&self, enc: &mut wgpu::CommandEncoder, rows: usize, steps: usize, stages: Stages) -> usize {
        self.record_encoder(enc, rows, stages) + self.record_denoise(enc, rows, steps, stages)
    }

    /// The timestamp writes of the pass whose first query is `begin`.
    fn timestamps(&self, begin: u32) -> Option<wgpu::ComputePassTimestampWrites<'_>> {
        self.queries.as_ref().map(|(qs, _)| wgpu::ComputePassTimestampWrites {
            query_set: qs,
            beginning_of_pass_write_index: Some(begin),
            end_of_pass_write_index: Some(begin + 1),
        })
    }

    /// Records the encoder pass (empty unless `stages.encoder`); returns its dispatch count.
    fn record_encoder(&self, enc: &mut wgpu::CommandEncoder, rows: usize, stages: Stages) -> usize {
        let mut count = 0;
        let mut pass =
            enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("encoder"), timestamp_writes: self.timestamps(0) });
        pass.set_bind_group(1, &self.step_bind_group, &[0]);
        if stages.encoder {
            for d in &self.encoder_ops {
                launch(&mut pass, d, rows, &mut count);
            }
        }
        count
    }

    /// Records the denoising pass (init, `steps` steps, finish, as `stages` says) and the
    /// resolve of both passes' timestamps; returns its dispatch count.
    fn record_denoise(&self, enc: &mut wgpu::CommandEncoder, rows: usize, steps: usize, stages: Stages) -> usize {
        let mut count = 0;
        {
            let mut pass =
                enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("denoise"), timestamp_writes: self.timestamps(2) });
            pass.set_bind_group(1, &self.step_bind_group, &[0]);
            if stages.init {
                launch(&mut pass, &self.init, rows, &mut count);
            }
            for j in 0..steps {
                pass.set_bind_group(1, &self.step_bind_group, &[(j as u64 * SLOT) as u32]);
                for d in &self.step_ops {
                    launch(&mut pass, d, rows, &mut count);
                }
            }
            if stages.finish {
                for d in &self.finish_ops {
                    launch(&mut pass, d, rows, &mut count);
                }
            }
        }
        if let Some((qs, qb)) = &self.queries {
            enc.resolve_query_set(qs, 0..4, qb, 0);
        }
        count
    }

    /// Submits `enc`, maps `staging[..size]` and hands its bytes to `read`.
    fn submit_and_read<T>(&self, enc: wgpu::CommandEncoder, staging: &wgpu::Buffer, size: u64, read: impl FnOnce(&[u8]) -> T) -> Result<T> {
        self.submit_for_read(enc, staging, size)?;
        self.read_mapped(staging, size, read)
    }

    /// Submits `enc` and asks for `staging[..size]` to be mapped once it has run.
    fn submit_for_read(&self, enc: wgpu::CommandEncoder, staging: &wgpu::Buffer, size: u64) -> Result<()> {
        let gpu = &self.ctx.gpu;
        gpu.scope("submitting the prediction", || {
            gpu.queue.submit([enc.finish()]);
            staging.slice(..size).map_async(wgpu::MapMode::Read, self.mapped.callback());
        })
    }

    /// Waits for [`Self::submit_for_read`]'s mapping and hands the bytes to `read`.
    fn read_mapped<T>(&self, staging: &wgpu::Buffer, size: u64, read: impl FnOnce(&[u8]) -> T) -> Result<T> {
        let gpu = &self.ctx.gpu;
        let slice = staging.slice(..size);
        wait_for_map(gpu, &self.mapped)?;
        let out = {
            let view = slice.get_mapped_range().map_err(|e| Error::Gpu(e.to_string()))?;
            read(&view)
        };
        staging.unmap();
        Ok(out)
    }

    /// Test hook: uploads `inputs` into plan buffers, runs `stages` with `coefs.len()` steps for
    /// `rows` rows and returns the contents of `reads` (first `rows`-scaled length of each).
    /// Unlike [`Backend::predict`] it allocates a staging buffer per call.
    #[allow(clippy::too_many_arguments)]
    pub fn run_stages(
        &mut self,
        plan: &Plan,
        inputs: &[(BufId, &[f32])],
        stages: Stages,
        rows: usize,
        coefs: &[StepCoefs],
        noise: &Noise,
        reads: &[BufId],
    ) -> Result<Vec<Vec<f32>>> {
        self.validate(plan, rows, coefs.len())?;
        self.write_request(rows, coefs, noise)?;
        let gpu = self.ctx.gpu.clone_handles();
        for &(id, data) in inputs {
            gpu.1.write_buffer(&self.bufs[id], 0, bytemuck::cast_slice(data));
        }
        let lens: Vec<usize> = reads.iter().map(|&id| plan.buffer_len(id, rows)).collect();
        let total: u64 = lens.iter().map(|&l| l as u64 * 4).sum::<u64>().max(4);
        let staging = self.ctx.gpu.scope("test staging buffer", || {
            gpu.0.create_buffer(&wgpu::BufferDescriptor {
                label: Some("test staging"),
                size: total,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            })
        })?;
        let mut enc = gpu.0.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("test") });
        self.record(&mut enc, rows, coefs.len(), stages);
        let mut off = 0u64;
        for (&id, &len) in reads.iter().zip(&lens) {
            enc.copy_buffer_to_buffer(&self.bufs[id], 0, &staging, off, len as u64 * 4);
            off += len as u64 * 4;
        }
        self.submit_and_read(enc, &staging, total, |bytes| {
            let all: &[f32] = bytemuck::cast_slice(bytes);
            let mut off = 0;
            lens.iter()
                .map(|&l| {
                    let v = all[off..off + l].to_vec();
                    off += l;
                    v
                })
                .collect()
        })
    }
}

/// One op's GPU time from [`GpuBackend::profile`].
#[derive(Clone, Debug)]
pub struct OpTime {
    /// `encoder`, `init`, `step` or `finish`, and the op's index in that list.
    pub stage: &'static str,
    pub index: usize,
    pub kernel: String,
    /// Multiply-accumulates of the op ([`Op::macs`]).
    pub macs: u64,
    pub seconds: f64,
}

impl GpuBackend {
    /// Profiling hook (needs `TIMESTAMP_QUERY`): runs one prediction's encoder, init and one
    /// denoising step with every op in its own compute pass with timestamp writes, and returns each
    /// op's GPU time. Allocates its query set and buffers per call; not for the prediction path.
    pub fn profile(&mut self, plan: &Plan, bev: &[f32], req: &Request) -> Result<Vec<OpTime>> {
        let rows = req.samples;
        self.validate(plan, rows, req.coefs.len())?;
        if self.queries.is_none() {
            return Err(Error::Gpu("profiling needs TIMESTAMP_QUERY".into()));
        }
        self.write_request(rows, req.coefs, req.noise)?;
        let (device, queue) = self.ctx.gpu.clone_handles();
        queue.write_buffer(&self.bufs[plan.bev], 0, bytemuck::cast_slice(bev));
        let mut list: Vec<(&'static str, usize, &Dispatch, u64)> = Vec::new();
        for (i, (d, op)) in self.encoder_ops.iter().zip(&plan.encoder).enumerate() {
            list.push(("encoder", i, d, op.macs(rows)));
        }
        list.push(("init", 0, &self.init, 0));
        for (i, (d, op)) in self.step_ops.iter().zip(&plan.step).enumerate() {
            list.push(("step", i, d, op.macs(rows)));
        }
        for (i, (d, op)) in self.finish_ops.iter().zip(&plan.finish).enumerate() {
            list.push(("finish", i, d, op.macs(rows)));
        }
        let n = list.len() as u32;
        let (qs, qb, staging) = self.ctx.gpu.scope("profiling queries", || {
            let qs =
                device.create_query_set(&wgpu::QuerySetDescriptor { label: Some("profile"), ty: wgpu::QueryType::Timestamp, count: 2 * n });
            let size = (16 * n as u64).next_multiple_of(256);
            let qb = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("profile"),
                size,
                usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            });
            let st = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("profile staging"),
                size,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            (qs, qb, st)
        })?;
        let mut enc = device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("profile") });
        for (i, (_, _, d, _)) in list.iter().enumerate() {
            let tw = wgpu::ComputePassTimestampWrites {
                query_set: &qs,
                beginning_of_pass_write_index: Some(2 * i as u32),
                end_of_pass_write_index: Some(2 * i as u32 + 1),
            };
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: None, timestamp_writes: Some(tw) });
            pass.set_bind_group(1, &self.step_bind_group, &[0]);
            let [x, y, z] = d.grid.dims(rows);
            pass.set_pipeline(&d.pipeline);
            pass.set_bind_group(0, &d.bind_group, &[]);
            pass.dispatch_workgroups(x, y, z);
        }
        enc.resolve_query_set(&qs, 0..2 * n, &qb, 0);
        enc.copy_buffer_to_buffer(&qb, 0, &staging, 0, 16 * n as u64);
        let period = queue.get_timestamp_period() as f64 * 1e-9;
        let ticks: Vec<u64> = self.submit_and_read(enc, &staging, 16 * n as u64, |b| bytemuck::cast_slice(b).to_vec())?;
        Ok(list
            .iter()
            .enumerate()
            .map(|(i, (stage, index, d, macs))| OpTime {
                stage,
                index: *index,
                kernel: d.kernel.label(),
                macs: *macs,
                seconds: ticks[2 * i + 1].saturating_sub(ticks[2 * i]) as f64 * period,
            })
            .collect())
    }
}

/// Records one dispatch of `d` for `rows` rows.
fn launch(pass: &mut wgpu::ComputePass, d: &Dispatch, rows: usize, count: &mut usize) {
    let [x, y, z] = d.grid.dims(rows);
    pass.set_pipeline(&d.pipeline);
    pass.set_bind_group(0, &d.bind_group, &[]);
    pass.dispatch_workgroups(x, y, z);
    *count += 1;
}

type MapResult = std::result::Result<(), wgpu::BufferAsyncError>;

/// Where a `map_async` callback leaves its result for [`wait_for_map`]. One is kept for all of
/// a backend's predictions: a channel made per readback allocated on every prediction.
#[derive(Clone, Default)]
struct MapSignal(Arc<(Mutex<MapSlot>, Condvar)>);

/// The latest mapping asked for (its number) and its result, once its callback has run.
#[derive(Default)]
struct MapSlot {
    mapping: u64,
    result: Option<MapResult>,
}

impl MapSignal {
    /// The callback for a new `map_async`. A callback of an earlier mapping (one given up on
    /// after a timeout or an error, that runs late) finds a newer number and leaves the slot be.
    fn callback(&self) -> impl FnOnce(MapResult) + Send + 'static {
        let mapping = {
            let mut slot = self.slot();
            slot.mapping += 1;
            slot.result = None;
            slot.mapping
        };
        let signal = self.clone();
        move |r| {
            let mut slot = signal.slot();
            if slot.mapping == mapping {
                slot.result = Some(r);
                signal.0 .1.notify_all();
            }
        }
    }

    fn slot(&self) -> std::sync::MutexGuard<'_, MapSlot> {
        // Only whole values are stored, so a panic elsewhere leaves nothing half-written.
        self.0 .0.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// The latest mapping's result, once its callback has run, or `None` after `timeout`.
    fn wait(&self, timeout: Duration) -> Option<MapResult> {
        let cv = &self.0 .1;
        let (mut slot, _) = cv.wait_timeout_while(self.slot(), timeout, |s| s.result.is_none()).unwrap_or_else(PoisonError::into_inner);
        slot.result.take()
    }
}

/// Waits for the GPU, then for the map callback. With a device shared between threads, another
/// thread's poll may be the one that runs the callback, so it can arrive just after our poll.
fn wait_for_map(gpu: &Gpu, mapped: &MapSignal) -> Result<()> {
    gpu.device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| Error::Gpu(format!("waiting for the GPU: {e}")))?;
    gpu.check()?;
    match mapped.wait(Duration::from_secs(60)) {
        Some(Ok(())) => Ok(()),
        Some(Err(e)) => Err(Error::Gpu(format!("mapping the readback buffer: {e}"))),
        None => {
            gpu.check()?;
            Err(Error::Gpu("the readback buffer was not mapped 60 s after the GPU finished".into()))
        }
    }
}

impl Gpu {
    fn clone_handles(&self) -> (wgpu::Device, wgpu::Queue) {
        (self.device.clone(), self.queue.clone())
    }
}

impl Backend for GpuBackend {
    fn name(&self) -> String {
        format!("gpu ({})", self.ctx.gpu.describe())
    }

    fn max_rows(&self) -> usize {
        self.max_rows
    }

    fn real_gpu(&self) -> bool {
        super::device::is_real_gpu(self.ctx.gpu.info.device_type)
    }

    fn predict(&mut self, plan: &Plan, bev: &[f32], req: &Request, out: &mut RawPrediction) -> Result<()> {
        let start = Instant::now();
        let rows = req.samples;
        let steps = req.coefs.len();
        self.validate(plan, rows, steps)?;
        if bev.len() != plan.buffer_len(plan.bev, rows) {
            return Err(Error::arg("bev", format!("expected {} values, got {}", plan.buffer_len(plan.bev, rows), bev.len())));
        }
        self.ctx.gpu.check()?;
        self.write_request(rows, req.coefs, req.noise)?;
        let (device, queue) = self.ctx.gpu.clone_handles();
        queue.write_buffer(&self.bufs[plan.bev], 0, bytemuck::cast_slice(bev));

        // Two submissions: the encoder pass (with the uploads above) goes to the GPU before the
        // denoising pass, which is most of the dispatches, is recorded, so that recording it
        // overlaps the encoder's run instead of delaying it (wgpu records a dispatch in a few
        // µs of CPU, ≈ 440 of them at K = 5 and 10 steps). An error of the first submission
        // is caught with the second's (`Gpu::scope`, `Gpu::check`).
        let mut enc = device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("encoder") });
        let mut dispatches = self.record_encoder(&mut enc, rows, Stages::ALL);
        queue.submit([enc.finish()]);
        let mut enc = device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("denoise") });
        dispatches += self.record_denoise(&mut enc, rows, steps, Stages::ALL);
        let rb = self.readback;
        let t = self.waypoints;
        let per = (rows * 2 * t * 4) as u64;
        let road_bytes = plan.buffer_len(plan.road_map, rows) as u64 * 4;
        let cond_bytes = plan.buffer_len(plan.cond, rows) as u64 * 4;
        enc.copy_buffer_to_buffer(&self.bufs[plan.trajectories], 0, &self.staging, rb.traj, per);
        enc.copy_buffer_to_buffer(&self.bufs[plan.sample], 0, &self.staging, rb.sample, per);
        if steps > 0 {
            enc.copy_buffer_to_buffer(&self.first_eps, 0, &self.staging, rb.first_eps, per);
        }
        enc.copy_buffer_to_buffer(&self.bufs[plan.road_map], 0, &self.staging, rb.road, road_bytes);
        enc.copy_buffer_to_buffer(&self.bufs[plan.cond], 0, &self.staging, rb.cond, cond_bytes);
        let logit_bytes = rb.n_logits as u64 * 4;
        if let Some(m) = &plan.mtp {
            enc.copy_buffer_to_buffer(&self.bufs[m.logits], 0, &self.staging, rb.logits, logit_bytes);
        }
        if let Some((_, qb)) = &self.queries {
            enc.copy_buffer_to_buffer(qb, 0, &self.staging, rb.ts, 32);
        }
        let period_ns = queue.get_timestamp_period() as f64;
        let has_ts = self.queries.is_some();
        let floats = |dst: &mut Vec<f32>, bytes: &[u8], off: u64, len: u64| {
            refill(dst, bytemuck::cast_slice(&bytes[off as usize..(off + len) as usize]))
        };
        let has_logits = plan.mtp.is_some();
        self.submit_for_read(enc, &self.staging, rb.size)?;
        let host_s = start.elapsed().as_secs_f64();
        let gpu_times = self.read_mapped(&self.staging, rb.size, |b| {
            let ts: Option<[u64; 4]> = has_ts.then(|| {
                let mut v = [0u64; 4];
                for (i, x) in v.iter_mut().enumerate() {
                    let o = rb.ts as usize + 8 * i;
                    *x = u64::from_le_bytes(b[o..o + 8].try_into().expect("8 bytes"));
                }
                v
            });
            let gpu_times = ts.and_then(|v| {
                (v[1] >= v[0] && v[3] >= v[2] && period_ns > 0.0).then(|| GpuTimes {
                    encoder_s: (v[1] - v[0]) as f64 * period_ns * 1e-9,
                    denoise_s: (v[3] - v[2]) as f64 * period_ns * 1e-9,
                })
            });
            floats(&mut out.trajectories, b, rb.traj, per);
            floats(&mut out.sample, b, rb.sample, per);
            floats(&mut out.first_eps, b, rb.first_eps, if steps > 0 { per } else { 0 });
            floats(&mut out.road_map, b, rb.road, road_bytes);
            floats(&mut out.cond, b, rb.cond, cond_bytes);
            match has_logits {
                true => floats(out.mode_logits.get_or_insert_with(Vec::new), b, rb.logits, logit_bytes),
                false => out.mode_logits = None,
            }
            gpu_times
        })?;
        let total_s = start.elapsed().as_secs_f64();
        // The stages run on the GPU while the CPU waits: only its timestamps tell them apart.
        let (encoder_s, denoise_s) = gpu_times.as_ref().map_or((f64::NAN, f64::NAN), |g| (g.encoder_s, g.denoise_s));
        out.times = StageTimes { encoder_s, denoise_s, total_s, gpu: gpu_times, host_s: Some(host_s) };
        out.dispatches = Some(dispatches);
        Ok(())
    }
}

/// Test hook: runs `shaders/rng_test.wgsl` on `counters` with key `seed` and returns, per counter,
/// the 4 Philox words and the bits of the two uniforms, and the Box-Muller normal.
pub fn philox_on_gpu(ctx: &GpuContext, seed: u64, counters: &[[u32; 4]]) -> Result<(Vec<[u32; 6]>, Vec<f32>)> {
    let gpu = &ctx.gpu;
    let pipeline = ctx.pipeline(Kernel::RngTest)?;
    let n = counters.len();
    let out_bytes = (n * 7 * 4) as u64;
    let (bg, out, staging) = gpu.scope("rng test", || {
        ctx.layouts(|op_layout, _| {
            let d = &gpu.device;
            let mk = |label: &str, size: u64, usage| {
                d.create_buffer(&wgpu::BufferDescriptor { label: Some(label), size, usage, mapped_at_creation: false })
            };
            let uniform = mk("rng uniform", SLOT, wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST);
            let mut words = vec![0u32; SLOT as usize / 4];
            words[..3].copy_from_slice(&[n as u32, seed as u32, (seed >> 32) as u32]);
            gpu.queue.write_buffer(&uniform, 0, bytemuck::cast_slice(&words));
            let ctr = mk("counters", (n * 16).max(16) as u64, wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST);
            gpu.queue.write_buffer(&ctr, 0, bytemuck::cast_slice(counters));
            let out = mk("rng out", out_bytes.max(16), wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC);
            let staging = mk("rng staging", out_bytes.max(16), wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST);
            let ro = mk("unused input", 16, wgpu::BufferUsages::STORAGE);
            let rw = mk("unused output", 16, wgpu::BufferUsages::STORAGE);
            let mut entries = vec![wgpu::BindGroupEntry { binding: binding::UNIFORM, resource: uniform.as_entire_binding() }];
            entries.push(wgpu::BindGroupEntry { binding: binding::IN[0], resource: ctr.as_entire_binding() });
            for &b in &binding::IN[1..] {
                entries.push(wgpu::BindGroupEntry { binding: b, resource: ro.as_entire_binding() });
            }
            entries.push(wgpu::BindGroupEntry { binding: binding::PARAMS, resource: ro.as_entire_binding() });
            entries.push(wgpu::BindGroupEntry { binding: binding::OUT[0], resource: out.as_entire_binding() });
            entries.push(wgpu::BindGroupEntry { binding: binding::OUT[1], resource: rw.as_entire_binding() });
            (
                d.create_bind_group(&wgpu::BindGroupDescriptor { label: Some("rng test"), layout: op_layout, entries: &entries }),
                out,
                staging,
            )
        })
    })??;
    let mut enc = gpu.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("rng test") });
    {
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("rng test"), timestamp_writes: None });
        pass.set_pipeline(&pipeline);
        pass.set_bind_group(0, &bg, &[]);
        // Group 1 is part of the shared layout; any step slot will do.
        let step = ctx.layouts(|_, step_layout| {
            let b = gpu.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("rng step"),
                size: SLOT,
                usage: wgpu::BufferUsages::UNIFORM,
                mapped_at_creation: false,
            });
            gpu.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("rng step"),
                layout: step_layout,
                entries: &[wgpu::BindGroupEntry {
                    binding: 0,
                    resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: &b,
                        offset: 0,
                        size: NonZeroU64::new(STEP_BYTES),
                    }),
                }],
            })
        })?;
        pass.set_bind_group(1, &step, &[0]);
        pass.dispatch_workgroups((n as u32).div_ceil(64).max(1), 1, 1);
    }
    enc.copy_buffer_to_buffer(&out, 0, &staging, 0, out_bytes.max(16));
    gpu.queue.submit([enc.finish()]);
    let slice = staging.slice(..);
    let mapped = MapSignal::default();
    slice.map_async(wgpu::MapMode::Read, mapped.callback());
    wait_for_map(gpu, &mapped)?;
    let words: Vec<u32> = bytemuck::cast_slice(&slice.get_mapped_range().map_err(|e| Error::Gpu(e.to_string()))?).to_vec();
    staging.unmap();
    let bits = (0..n).map(|i| words[7 * i..7 * i + 6].try_into().expect("6 words")).collect();
    let normals = (0..n).map(|i| f32::from_bits(words[7 * i + 6])).collect();
    Ok((bits, normals))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A readback's result reaches the wait for it, and a late callback of an earlier mapping
    /// (one given up on) does not stand in for the next one's.
    #[test]
    fn a_map_signal_answers_only_its_latest_mapping() {
        let signal = MapSignal::default();
        let abandoned = signal.callback();
        let latest = signal.callback();
        abandoned(Ok(()));
        assert!(signal.wait(Duration::from_millis(20)).is_none(), "the abandoned mapping's callback answered the latest");
        let waiter = {
            let signal = signal.clone();
            std::thread::spawn(move || signal.wait(Duration::from_secs(10)))
        };
        latest(Ok(()));
        assert!(matches!(waiter.join().unwrap(), Some(Ok(()))), "the latest mapping's result did not reach its wait");
        assert!(signal.wait(Duration::from_millis(1)).is_none(), "a result is taken once");
    }
}
