//! Each op's launch, derived from the plan alone: its kernel, uniform words, re-laid-out
//! parameters, bindings and workgroup grid ([`setup_op`]), and the check of a plan against a
//! device's limits before anything is allocated ([`check_limits`]).

use super::pipelines::{Conv1dShape, Kernel, Tile, SLOT};
use crate::error::{Error, Result};
use crate::plan::{Act, BufId, Op, Plan};

/// How many workgroups an op launches for `rows` denoiser rows.
#[derive(Clone, Copy, Debug)]
pub(super) enum Grid {
    Fixed([u32; 3]),
    /// `(x, rows, 1)`: one workgroup per (block, row).
    PerRow(u32),
    /// `ceil(rows * n / ELEMENTS_PER_GROUP)` workgroups, one element per thread (per
    /// `LANES` threads in conv_transpose1d's wide shape).
    Elements(u32),
}

/// Elements per workgroup of a [`Grid::Elements`] launch.
pub(super) const ELEMENTS_PER_GROUP: u32 = 64;

impl Grid {
    pub(super) fn dims(self, rows: usize) -> [u32; 3] {
        match self {
            Grid::Fixed(d) => d,
            Grid::PerRow(x) => [x, rows as u32, 1],
            Grid::Elements(n) => [(rows as u32 * n).div_ceil(ELEMENTS_PER_GROUP).max(1), 1, 1],
        }
    }
}

/// A resource bound to an op's input or output slot.
#[derive(Clone, Copy, Debug)]
pub(super) enum Res {
    Buf(BufId),
    Noise,
    FirstEps,
    /// The op's own parameter buffer (the 2-D convolutions read their tap table through it).
    Params,
}

/// Everything needed to bind and launch one op, derived from the plan alone.
pub(super) struct OpSetup {
    pub(super) kernel: Kernel,
    pub(super) uniform: Vec<u32>,
    pub(super) params: Vec<f32>,
    pub(super) ins: [Option<Res>; 4],
    pub(super) outs: [Option<Res>; 2],
    pub(super) grid: Grid,
    pub(super) name: String,
}

/// Outputs per workgroup of shaders/conv1d.wgsl without GroupNorm (with it: one group).
const CONV1D_BLOCK: usize = 64;

pub(super) fn act_code(a: Act) -> u32 {
    match a {
        Act::None => 0,
        Act::Relu => 1,
        Act::Sigmoid => 2,
        Act::Mish => 3,
    }
}

pub(super) fn u32_of(n: usize, what: &str) -> Result<u32> {
    u32::try_from(n).map_err(|_| Error::Gpu(format!("{what} = {n} does not fit the kernels' 32-bit indices")))
}

/// Appends a 2-D convolution's tap table to `params` (see shaders/conv2d_gemm.wgsl): per class a
/// header (entry offset relative to the table, tap count), then per tap (weight row,
/// ci << 16 | (dy + 128) << 8 | (dx + 128)). Returns the table's word offset.
pub(super) fn push_tap_table(params: &mut Vec<f32>, classes: &[Vec<(usize, usize, i64, i64)>], what: &str) -> Result<u32> {
    let off = params.len();
    let mut words: Vec<u32> = Vec::new();
    let mut entry = 2 * classes.len();
    for c in classes {
        words.push(entry as u32);
        words.push(c.len() as u32);
        entry += 2 * c.len();
    }
    for c in classes {
        for &(row, ci, dy, dx) in c {
            if ci >= 1 << 16 || !(-128..128).contains(&dy) || !(-128..128).contains(&dx) {
                return Err(Error::Gpu(format!("{what}: tap ({ci}, {dy}, {dx}) does not fit the kernel's tap table")));
            }
            words.push(u32_of(row, what)?);
            words.push(((ci as u32) << 16) | (((dy + 128) as u32) << 8) | ((dx + 128) as u32));
        }
    }
    params.extend(words.into_iter().map(f32::from_bits));
    u32_of(off, what)
}

/// Builds the launch description of `op`: uniform words, re-laid-out params, bindings, grid;
/// its 1-D convolutions in workgroups of shape `conv1d`.
pub(super) fn setup_op(plan: &Plan, op: &Op, n_train: usize, conv1d: Conv1dShape) -> Result<OpSetup> {
    let p = |id: usize| plan.params[id].data.as_slice();
    let name = |id: BufId| plan.buffers[id].name.clone();
    Ok(match op {
        Op::Conv2d(c) => {
            let tile = Tile::for_cout(c.cout);
            let (bm, bn, _) = tile.dims();
            let kf = c.cin * c.k * c.k;
            let w = p(c.weight);
            let mut params = vec![0f32; kf * c.cout + c.cout];
            for co in 0..c.cout {
                for kidx in 0..kf {
                    params[kidx * c.cout + co] = w[co * kf + kidx];
                }
            }
            params[kf * c.cout..].copy_from_slice(p(c.bias));
            let taps: Vec<(usize, usize, i64, i64)> =
                (0..kf).map(|kidx| (kidx, kidx / (c.k * c.k), ((kidx % (c.k * c.k)) / c.k) as i64, (kidx % c.k) as i64)).collect();
            let tap_off = push_tap_table(&mut params, &[taps], &name(c.output))?;
            let uniform = vec![
                c.cin as u32,
                c.cout as u32,
                c.h as u32,
                c.w as u32,
                c.oh as u32,
                c.ow as u32,
                c.k as u32,
                c.stride as u32,
                c.pad as u32,
                act_code(c.act),
                c.residual.is_some() as u32,
                u32_of(kf * c.cout, "conv2d weight size")?,
                tap_off,
                0,
                0,
                0,
            ];
            let pixels = u32_of(c.oh * c.ow, "conv2d pixels")?;
            OpSetup {
                kernel: Kernel::Conv2d(tile),
                uniform,
                params,
                ins: [Some(Res::Buf(c.input)), c.residual.map(Res::Buf), None, Some(Res::Params)],
                outs: [Some(Res::Buf(c.output)), None],
                grid: Grid::Fixed([pixels.div_ceil(bn), (c.cout as u32).div_ceil(bm), 1]),
                name: name(c.output),
            }
        }
        Op::ConvTranspose2d(c) => {
            let tile = Tile::for_cout(c.cout);
            let (bm, bn, _) = tile.dims();
            let kk = c.k * c.k;
            let w = p(c.weight);
            let mut params = vec![0f32; c.cin * kk * c.cout + c.cout];
            for ci in 0..c.cin {
                for co in 0..c.cout {
                    for r in 0..kk {
                        params[(ci * kk + r) * c.cout + co] = w[(ci * c.cout + co) * kk + r];
                    }
                }
            }
            params[c.cin * kk * c.cout..].copy_from_slice(p(c.bias));
            let s = c.stride;
            // Sub-pixel classes (py, px): taps ky = ky0, ky0 + s, .. with ky0 = (py + pad) mod s.
            let classes: Vec<Vec<(usize, usize, i64, i64)>> = (0..s * s)
                .map(|z| {
                    let (py, px) = (z / s, z % s);
                    let kys: Vec<usize> = ((py + c.pad) % s..c.k).step_by(s).collect();
                    let kxs: Vec<usize> = ((px + c.pad) % s..c.k).step_by(s).collect();
                    let mut taps = Vec::new();
                    for ci in 0..c.cin {
                        for &ky in &kys {
                            for &kx in &kxs {
                                let dy = (py as i64 + c.pad as i64 - ky as i64) / s as i64;
                                let dx = (px as i64 + c.pad as i64 - kx as i64) / s as i64;
                                taps.push(((ci * c.k + ky) * c.k + kx, ci, dy, dx));
                            }
                        }
                    }
                    taps
                })
                .collect();
            let tap_off = push_tap_table(&mut params, &classes, &name(c.output))?;
            let uniform = vec![
                c.cin as u32,
                c.cout as u32,
                c.h as u32,
                c.w as u32,
                c.oh as u32,
                c.ow as u32,
                c.k as u32,
                s as u32,
                c.pad as u32,
                act_code(Act::None),
                c.add.is_some() as u32,
                u32_of(c.cin * kk * c.cout, "conv_transpose2d weight size")?,
                tap_off,
                0,
                0,
                0,
            ];
            // The largest sub-pixel class has ceil(oh / s) x ceil(ow / s) pixels.
            let class_pixels = u32_of(c.oh.div_ceil(s) * c.ow.div_ceil(s), "conv_transpose2d pixels")?;
            OpSetup {
                kernel: Kernel::ConvTranspose2d(tile),
                uniform,
                params,
                ins: [Some(Res::Buf(c.input)), c.add.map(Res::Buf), None, Some(Res::Params)],
                outs: [Some(Res::Buf(c.output)), None],
                grid: Grid::Fixed([class_pixels.div_ceil(bn), (c.cout as u32).div_ceil(bm), (s * s) as u32]),
                name: name(c.output),
            }
        }
        Op::Linear(l) => {
            let w = p(l.weight);
            let mut params = vec![0f32; l.inp * l.out + l.out];
            for o in 0..l.out {
                for i in 0..l.inp {
                    params[i * l.out + o] = w[o * l.inp + i];
                }
            }
            params[l.inp * l.out..].copy_from_slice(p(l.bias));
            let uniform = vec![
                l.rows as u32,
                l.inp as u32,
                l.out as u32,
                act_code(l.pre_act),
                act_code(l.act),
                l.transpose_out as u32,
                u32_of(l.inp * l.out, "linear weight size")?,
                0,
            ];
            OpSetup {
                kernel: Kernel::Linear,
                uniform,
                params,
                ins: [Some(Res::Buf(l.input)), None, None, None],
                outs: [Some(Res::Buf(l.output)), None],
                grid: Grid::Fixed([(l.out as u32).div_ceil(64), l.rows as u32, 1]),
                name: name(l.output),
            }
        }
        Op::Conv1d(c) => {
            let cin = c.cin_a + c.cin_b;
            let cpg = match &c.gn_mish {
                Some(g) => {
                    if g.groups == 0 || c.cout % g.groups != 0 {
                        return Err(Error::Gpu(format!("conv1d {}: {} channels in {} groups", name(c.output), c.cout, g.groups)));
                    }
                    c.cout / g.groups
                }
                None => (CONV1D_BLOCK / c.t_out.max(1)).clamp(1, c.cout),
            };
            // Split K over input channels only when the block has fewer outputs than threads.
            let n_out = cpg * c.t_out;
            let threads = conv1d.threads() as usize;
            let mut lanes = 1usize;
            while lanes * 2 * n_out <= threads && lanes * 2 <= cin {
                lanes *= 2;
            }
            let mut params = p(c.weight).to_vec();
            let bias_off = params.len();
            params.extend_from_slice(p(c.bias));
            let (gamma_off, beta_off, eps) = match &c.gn_mish {
                Some(g) => {
                    let go = params.len();
                    params.extend_from_slice(p(g.gamma));
                    let bo = params.len();
                    params.extend_from_slice(p(g.beta));
                    (go, bo, g.eps)
                }
                None => (0, 0, 0.0),
            };
            let film_t_off = params.len();
            let film = match (c.film, &plan.film) {
                (Some(off), Some(f)) => Some((off, f)),
                (None, _) => None,
                (Some(_), None) => return Err(Error::Config("a FiLM Conv1d in a plan without FiLM tables".into())),
            };
            if let Some((off, f)) = film {
                // This block's columns of the timestep table, [n_train, cout].
                let (table, width) = (p(f.table_t), f.width);
                for t in 0..n_train {
                    params.extend_from_slice(&table[t * width + off..][..c.cout]);
                }
            }
            let uniform = vec![
                c.cin_a as u32,
                c.cin_b as u32,
                c.cout as u32,
                c.t_in as u32,
                c.t_out as u32,
                c.k as u32,
                c.stride as u32,
                c.pad as u32,
                cpg as u32,
                lanes as u32,
                c.gn_mish.is_some() as u32,
                c.film.is_some() as u32,
                c.residual.is_some() as u32,
                u32_of(bias_off, "conv1d params")?,
                gamma_off as u32,
                beta_off as u32,
                u32_of(film_t_off, "conv1d params")?,
                c.film.unwrap_or(0) as u32,
                plan.film.as_ref().map_or(0, |f| f.width) as u32,
                eps.to_bits(),
            ];
            OpSetup {
                kernel: Kernel::Conv1d(conv1d),
                uniform,
                params,
                ins: [Some(Res::Buf(c.input)), c.input_b.map(Res::Buf), c.residual.map(Res::Buf), film.map(|(_, f)| Res::Buf(f.cond))],
                outs: [Some(Res::Buf(c.output)), None],
                grid: Grid::PerRow((c.cout as u32).div_ceil(cpg as u32)),
                name: name(c.output),
            }
        }
        Op::ConvTranspose1d(c) => {
            let w = p(c.weight);
            let mut params = vec![0f32; c.k * c.cin * c.cout + c.cout];
            for ci in 0..c.cin {
                for co in 0..c.cout {
                    for j in 0..c.k {
                        params[(j * c.cin + ci) * c.cout + co] = w[(ci * c.cout + co) * c.k + j];
                    }
                }
            }
            params[c.k * c.cin * c.cout..].copy_from_slice(p(c.bias));
            let uniform = vec![
                c.cin as u32,
                c.cout as u32,
                c.t_in as u32,
                c.t_out as u32,
                c.k as u32,
                c.stride as u32,
                c.pad as u32,
                u32_of(c.k * c.cin * c.cout, "conv_transpose1d weight size")?,
            ];
            OpSetup {
                kernel: Kernel::ConvTranspose1d(conv1d),
                uniform,
                params,
                ins: [Some(Res::Buf(c.input)), None, None, None],
                outs: [Some(Res::Buf(c.output)), None],
                // ELEMENTS_PER_GROUP outputs per workgroup in either shape.
                grid: Grid::Elements((c.cout * c.t_out) as u32),
                name: name(c.output),
            }
        }
        Op::DdpmStep(d) => OpSetup {
            kernel: Kernel::DdpmStep,
            uniform: vec![plan.waypoints as u32, 0, 0, 0],
            params: Vec::new(),
            ins: [Some(Res::Buf(d.eps)), Some(Res::Noise), None, None],
            outs: [Some(Res::Buf(d.sample)), Some(Res::FirstEps)],
            grid: Grid::Elements(2 * plan.waypoints as u32),
            name: "ddpm_step".into(),
        },
        Op::Decode(d) => OpSetup {
            kernel: Kernel::Decode,
            uniform: vec![plan.waypoints as u32, 0, 0, 0, d.min[0].to_bits(), d.min[1].to_bits(), d.max[0].to_bits(), d.max[1].to_bits()],
            params: Vec::new(),
            ins: [Some(Res::Buf(d.sample)), None, None, None],
            outs: [Some(Res::Buf(d.output)), None],
            grid: Grid::Elements(2),
            name: "decode".into(),
        },
    })
}

/// Bytes of the largest buffer the executor would bind for `plan` at `max_rows`, by name.
pub(super) fn buffer_sizes(plan: &Plan, max_rows: usize, n_train: usize) -> Vec<(String, u64)> {
    let mut v: Vec<(String, u64)> =
        (0..plan.buffers.len()).map(|i| (plan.buffers[i].name.clone(), plan.buffer_len(i, max_rows) as u64 * 4)).collect();
    v.push(("noise".into(), ((n_train + 1) * max_rows * 2 * plan.waypoints) as u64 * 4));
    v
}

/// Checks the plan against the device limits before anything is allocated: every buffer within
/// `max_storage_buffer_binding_size` and `max_buffer_size`, the kernels' workgroup size, memory
/// and binding counts, and every launch within `max_compute_workgroups_per_dimension`.
pub fn check_limits(plan: &Plan, max_rows: usize, limits: &wgpu::Limits) -> Result<()> {
    let n_train = plan.num_train_timesteps;
    // Either 1-D convolution shape launches the same grid with the same buffers.
    let shape = Conv1dShape::Narrow;
    let setups = plan
        .encoder
        .iter()
        .chain(&plan.step)
        .chain(&plan.finish)
        .map(|op| setup_op(plan, op, n_train, shape))
        .collect::<Result<Vec<_>>>()?;
    check_setups(plan, &setups, max_rows, limits)
}

pub(super) fn check_setups(plan: &Plan, setups: &[OpSetup], max_rows: usize, limits: &wgpu::Limits) -> Result<()> {
    let n_train = plan.num_train_timesteps;
    let cap = limits.max_storage_buffer_binding_size.min(limits.max_buffer_size);
    let too_big = |name: &str, bytes: u64| {
        Error::Gpu(format!(
            "buffer `{name}` needs {bytes} bytes but the device allows {cap} per storage binding \
             (max_storage_buffer_binding_size {}, max_buffer_size {}); lower the samples K or use the CPU path",
            limits.max_storage_buffer_binding_size, limits.max_buffer_size
        ))
    };
    for (name, bytes) in buffer_sizes(plan, max_rows, n_train) {
        if bytes > cap {
            return Err(too_big(&name, bytes));
        }
    }
    let need = |ok: bool, what: String| if ok { Ok(()) } else { Err(Error::Gpu(format!("the device's limits are too low: {what}"))) };
    need(limits.max_bind_groups >= 2, format!("max_bind_groups {} < 2", limits.max_bind_groups))?;
    need(
        limits.max_storage_buffers_per_shader_stage >= 7,
        format!("max_storage_buffers_per_shader_stage {} < 7", limits.max_storage_buffers_per_shader_stage),
    )?;
    need(limits.max_dynamic_uniform_buffers_per_pipeline_layout >= 1, "no dynamic uniform buffers".into())?;
    need(
        limits.max_compute_invocations_per_workgroup >= 256,
        format!("max_compute_invocations_per_workgroup {} < 256", limits.max_compute_invocations_per_workgroup),
    )?;
    need(
        limits.max_compute_workgroup_size_x >= 256,
        format!("max_compute_workgroup_size_x {} < 256", limits.max_compute_workgroup_size_x),
    )?;
    need(
        limits.max_compute_workgroup_storage_size >= 10240,
        format!("max_compute_workgroup_storage_size {} < 10240", limits.max_compute_workgroup_storage_size),
    )?;
    need(limits.min_uniform_buffer_offset_alignment as u64 <= SLOT, "min_uniform_buffer_offset_alignment > 256".into())?;
    let max_dim = limits.max_compute_workgroups_per_dimension;
    for s in setups {
        let bytes = s.params.len() as u64 * 4;
        if bytes > cap {
            return Err(too_big(&format!("{} params", s.name), bytes));
        }
        if s.uniform.len() * 4 > SLOT as usize {
            return Err(Error::Gpu(format!("{}: uniform of {} bytes > {SLOT}", s.name, s.uniform.len() * 4)));
        }
        let dims = s.grid.dims(max_rows);
        if dims.iter().any(|&d| d > max_dim) {
            return Err(Error::Gpu(format!("{}: launch {dims:?} exceeds max_compute_workgroups_per_dimension {max_dim}", s.name)));
        }
    }
    Ok(())
}
