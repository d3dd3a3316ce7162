//! Each WGSL kernel against its CPU twin in `src/ops` on lavapipe (or any adapter): random and odd
//! shapes, rows K = 1, 5 and 64, through the real executor (a one-op plan, its bind groups and
//! per-step uniforms), plus the Philox stream bit for bit.
//!
//! Tolerances (stated per test): convolutions and linear maps |gpu − cpu| ≤ 2e-5 · max(|cpu|,
//! rms(cpu)) element-wise (f32 accumulation in a different order over ≤ 3456 terms);
//! GroupNorm + Mish + FiLM 5e-5 (normalisation amplifies the rounding of the pre-norm sums);
//! DDPM update 2e-6 absolute and decoding 1.6e-5 (the sum of 8 updated deltas, metres); Philox
//! words and uniforms bit-exact; normals within
//! 4 f32 ulp of |x| ≤ 6 (2e-6 absolute).
//!
//! Without an adapter every test prints a loud SKIPPED banner; with TOPODIFFUSER_REQUIRE_GPU=1
//! they fail instead.

use std::sync::Arc;

use topodiffuser::gpu::{test_context, Conv1dShape, GpuBackend, GpuContext, Stages};
use topodiffuser::model::sampler::{Schedule, StepCoefs};
use topodiffuser::ops::conv1d::{Seq, SeqLayout};
use topodiffuser::ops::skinny_gemm::{Kernel, Packed};
use topodiffuser::ops::{conv1d, conv2d, conv_transpose, linear, trajectory};
use topodiffuser::plan::*;
use topodiffuser::rng::{self, init_normals};
use topodiffuser::{ModelConfig, Noise};

/// A plan holding only the ops under test.
#[derive(Default)]
struct Mini {
    buffers: Vec<BufferDesc>,
    params: Vec<Param>,
}

impl Mini {
    fn buf(&mut self, len: usize, extent: Extent) -> BufId {
        self.buffers.push(BufferDesc { name: format!("b{}", self.buffers.len()), len, extent });
        self.buffers.len() - 1
    }
    fn param(&mut self, shape: Vec<usize>, data: Vec<f32>) -> ParamId {
        assert_eq!(shape.iter().product::<usize>(), data.len());
        self.params.push(Param { name: format!("p{}", self.params.len()), shape, data });
        self.params.len() - 1
    }
    /// `film`: (table_t param, cond buffer, width); a dummy table when `None`.
    fn plan(self, encoder: Vec<Op>, step: Vec<Op>, finish: Vec<Op>, film: Option<(ParamId, BufId, usize)>, waypoints: usize) -> Plan {
        let film = film.map(|(table_t, cond, width)| FilmTables { table_t, cond, width });
        let num_train_timesteps = film.as_ref().map_or(1, |f| self.params[f.table_t].shape[0]);
        Plan {
            buffers: self.buffers,
            params: self.params,
            encoder,
            step,
            finish,
            film,
            num_train_timesteps,
            mtp: None,
            bev: 0,
            road_map: 0,
            cond: 0,
            sample: 0,
            eps: None,
            trajectories: 0,
            waypoints,
        }
    }
}

fn ctx() -> Option<Arc<GpuContext>> {
    test_context()
}

/// |a − b| ≤ rel · max(|b|, rms(b)) element-wise; returns the worst ratio.
fn assert_close(got: &[f32], want: &[f32], rel: f32, what: &str) -> f32 {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let rms = (want.iter().map(|v| (*v as f64).powi(2)).sum::<f64>() / want.len().max(1) as f64).sqrt() as f32;
    let (mut worst, mut at) = (0f32, 0);
    for (i, (a, b)) in got.iter().zip(want).enumerate() {
        let r = (a - b).abs() / b.abs().max(rms).max(1e-30);
        // NaN counts as the worst.
        if r.is_nan() || r > worst {
            (worst, at) = (r, i);
        }
    }
    assert!(worst <= rel, "{what}: element {at}: gpu {} vs cpu {} (relative {worst:.2e} > {rel:.0e})", got[at], want[at]);
    worst
}

/// Deterministic shape generator (xorshift).
struct Shapes(u64);
impl Shapes {
    fn next(&mut self, lo: usize, hi: usize) -> usize {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        lo + (self.0 % (hi - lo + 1) as u64) as usize
    }
}

const CONV_TOL: f32 = 2e-5;
const GN_TOL: f32 = 5e-5;

#[allow(clippy::too_many_arguments)]
fn conv2d_case(
    ctx: &Arc<GpuContext>,
    cin: usize,
    cout: usize,
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    act: Act,
    with_res: bool,
) -> f32 {
    let pad = k / 2;
    let (oh, ow) = ((h + 2 * pad - k) / stride + 1, (w + 2 * pad - k) / stride + 1);
    let mut m = Mini::default();
    let x = m.buf(cin * h * w, Extent::Fixed);
    let y = m.buf(cout * oh * ow, Extent::Fixed);
    let r = m.buf(cout * oh * ow, Extent::Fixed);
    let tag = format!("{cin}_{cout}_{h}_{w}_{k}_{stride}");
    let wt = m.param(vec![cout, cin, k, k], init_normals(2, &format!("w{tag}"), cout * cin * k * k));
    let b = m.param(vec![cout], init_normals(3, &format!("b{tag}"), cout));
    let op =
        Conv2d { input: x, output: y, weight: wt, bias: b, residual: with_res.then_some(r), cin, cout, h, w, oh, ow, k, stride, pad, act };
    let xv = init_normals(1, &format!("x{tag}"), cin * h * w);
    let rv = init_normals(4, &format!("r{tag}"), cout * oh * ow);
    let plan = m.plan(vec![Op::Conv2d(op.clone())], vec![], vec![], None, 8);
    let mut want = vec![0f32; cout * oh * ow];
    let mut scratch = vec![0f32; conv2d::scratch_len(&op, 1)];
    let p = |id: usize| plan.params[id].data.as_slice();
    conv2d::conv2d(&op, &xv, p(wt), None, p(b), with_res.then_some(rv.as_slice()), &mut want, &mut scratch, 1);
    let mut gpu = GpuBackend::with_context(ctx.clone(), &plan, 1).unwrap();
    let stages = Stages { encoder: true, init: false, finish: false };
    let got = gpu.run_stages(&plan, &[(x, &xv), (r, &rv)], stages, 1, &[], &Noise::Seeded(0), &[y]).unwrap();
    assert_close(&got[0], &want, CONV_TOL, &format!("conv2d {cin}->{cout} {h}x{w} k{k} s{stride} {act:?} res {with_res}"))
}

#[test]
fn conv2d_matches_cpu_on_odd_and_random_shapes() {
    let Some(ctx) = ctx() else { return };
    let mut worst = 0f32;
    // Odd sizes, every act, with and without residual, every tile (cout 1..70 picks 16/32/64-row tiles).
    for &(cin, cout, h, w, k, s, act, res) in &[
        (3, 5, 7, 9, 3, 1, Act::Relu, false),
        (4, 6, 9, 7, 3, 2, Act::None, true),
        (5, 3, 11, 5, 1, 2, Act::None, false),
        (6, 7, 5, 13, 1, 1, Act::Relu, true),
        (1, 8, 6, 10, 3, 2, Act::Sigmoid, false),
        (40, 70, 17, 23, 3, 1, Act::Relu, true),
        (33, 1, 19, 21, 3, 1, Act::Sigmoid, false),
        (17, 24, 13, 31, 1, 1, Act::Relu, true),
        (9, 40, 21, 16, 5, 2, Act::None, false),
        (96, 96, 9, 11, 3, 1, Act::None, false),
    ] {
        worst = worst.max(conv2d_case(&ctx, cin, cout, h, w, k, s, act, res));
    }
    let mut g = Shapes(0x9E3779B97F4A7C15);
    for _ in 0..6 {
        let k = [1, 3, 3, 5][g.next(0, 3)];
        let act = [Act::None, Act::Relu, Act::Sigmoid][g.next(0, 2)];
        worst = worst.max(conv2d_case(
            &ctx,
            g.next(1, 48),
            g.next(1, 100),
            g.next(1, 29),
            g.next(1, 29),
            k,
            g.next(1, 2),
            act,
            g.next(0, 1) == 1,
        ));
    }
    println!("conv2d worst relative error {worst:.2e} (tolerance {CONV_TOL:.0e})");
}

#[allow(clippy::too_many_arguments)]
fn conv_t2d_case(
    ctx: &Arc<GpuContext>,
    cin: usize,
    cout: usize,
    h: usize,
    w: usize,
    k: usize,
    s: usize,
    pad: usize,
    out_pad: (usize, usize),
    with_add: bool,
) -> f32 {
    let oh = (h - 1) * s + k - 2 * pad + out_pad.0;
    let ow = (w - 1) * s + k - 2 * pad + out_pad.1;
    let mut m = Mini::default();
    let x = m.buf(cin * h * w, Extent::Fixed);
    let y = m.buf(cout * oh * ow, Extent::Fixed);
    let a = m.buf(cout * oh * ow, Extent::Fixed);
    let tag = format!("t{cin}_{cout}_{h}_{w}_{k}_{s}");
    let wt = m.param(vec![cin, cout, k, k], init_normals(2, &format!("w{tag}"), cin * cout * k * k));
    let b = m.param(vec![cout], init_normals(3, &format!("b{tag}"), cout));
    let op = ConvTranspose2d {
        input: x,
        output: y,
        weight: wt,
        bias: b,
        add: with_add.then_some(a),
        cin,
        cout,
        h,
        w,
        oh,
        ow,
        k,
        stride: s,
        pad,
    };
    let xv = init_normals(1, &format!("x{tag}"), cin * h * w);
    let av = init_normals(4, &format!("a{tag}"), cout * oh * ow);
    let plan = m.plan(vec![Op::ConvTranspose2d(op.clone())], vec![], vec![], None, 8);
    // NaN where the CPU kernel must write (it adds its scatter to what it starts the output at).
    let mut want = vec![f32::NAN; cout * oh * ow];
    let mut scratch = vec![0f32; conv_transpose::scratch_len_2d(&op)];
    let p = |id: usize| plan.params[id].data.as_slice();
    conv_transpose::conv_transpose2d(&op, &xv, p(wt), p(b), with_add.then_some(av.as_slice()), &mut want, &mut scratch, 1);
    let mut gpu = GpuBackend::with_context(ctx.clone(), &plan, 1).unwrap();
    let stages = Stages { encoder: true, init: false, finish: false };
    let got = gpu.run_stages(&plan, &[(x, &xv), (a, &av)], stages, 1, &[], &Noise::Seeded(0), &[y]).unwrap();
    assert_close(&got[0], &want, CONV_TOL, &format!("conv_transpose2d {cin}->{cout} {h}x{w} -> {oh}x{ow} k{k} s{s} p{pad}"))
}

#[test]
fn conv_transpose2d_matches_cpu_with_every_output_padding() {
    let Some(ctx) = ctx() else { return };
    let mut worst = 0f32;
    // The model's k3 s2 p1 with output padding (0,0), (1,0), (0,1), (1,1); other k / s / pad.
    for &(cin, cout, h, w, k, s, pad, op, add) in &[
        (4, 3, 5, 7, 3, 2, 1, (1, 0), false),
        (7, 9, 3, 4, 3, 2, 1, (0, 1), true),
        (20, 70, 6, 5, 3, 2, 1, (1, 1), true),
        (5, 2, 4, 4, 3, 2, 1, (0, 0), false),
        (3, 17, 5, 3, 4, 2, 1, (0, 0), true),
        (6, 5, 4, 5, 3, 3, 0, (2, 1), false),
        (8, 33, 3, 3, 2, 2, 0, (0, 0), true),
        (5, 4, 6, 7, 1, 2, 0, (1, 0), false),
    ] {
        worst = worst.max(conv_t2d_case(&ctx, cin, cout, h, w, k, s, pad, op, add));
    }
    println!("conv_transpose2d worst relative error {worst:.2e} (tolerance {CONV_TOL:.0e})");
}

fn linear_case(ctx: &Arc<GpuContext>, rows: usize, inp: usize, out: usize, pre_act: Act, act: Act, transpose_out: bool) -> f32 {
    let mut m = Mini::default();
    let x = m.buf(rows * inp, Extent::Fixed);
    let y = m.buf(rows * out, Extent::Fixed);
    let tag = format!("l{rows}_{inp}_{out}");
    let wt = m.param(vec![out, inp], init_normals(2, &format!("w{tag}"), out * inp).iter().map(|v| v / (inp as f32).sqrt()).collect());
    let b = m.param(vec![out], init_normals(3, &format!("b{tag}"), out));
    let op = Linear { input: x, output: y, weight: wt, bias: b, rows, inp, out, pre_act, act, transpose_out };
    let xv = init_normals(1, &format!("x{tag}"), rows * inp);
    let plan = m.plan(vec![Op::Linear(op.clone())], vec![], vec![], None, 8);
    let mut want = vec![0f32; rows * out];
    let mut scratch = vec![0f32; linear::scratch_len(&op)];
    let p = |id: usize| plan.params[id].data.as_slice();
    linear::linear(&op, &xv, p(wt), p(b), &mut want, &mut scratch, 1);
    let mut gpu = GpuBackend::with_context(ctx.clone(), &plan, 1).unwrap();
    let stages = Stages { encoder: true, init: false, finish: false };
    let got = gpu.run_stages(&plan, &[(x, &xv)], stages, 1, &[], &Noise::Seeded(0), &[y]).unwrap();
    assert_close(&got[0], &want, CONV_TOL, &format!("linear {rows}x{inp}->{out} {pre_act:?}/{act:?} T{transpose_out}"))
}

#[test]
fn linear_matches_cpu_with_pre_act_act_and_transposed_output() {
    let Some(ctx) = ctx() else { return };
    let mut worst = 0f32;
    for &(rows, inp, out, pre, act, tr) in &[
        (8, 1900, 256, Act::None, Act::Relu, false),
        (8, 128, 64, Act::None, Act::None, true),
        (1, 512, 1792, Act::Mish, Act::None, false),
        (3, 7, 5, Act::Mish, Act::Relu, true),
        (5, 2049, 65, Act::None, Act::Sigmoid, false),
        (1, 1, 1, Act::None, Act::None, false),
    ] {
        worst = worst.max(linear_case(&ctx, rows, inp, out, pre, act, tr));
    }
    println!("linear worst relative error {worst:.2e} (tolerance {CONV_TOL:.0e})");
}

struct C1 {
    cin_a: usize,
    cin_b: usize,
    cout: usize,
    t_in: usize,
    k: usize,
    stride: usize,
    groups: Option<usize>,
    film: bool,
    res: bool,
}

fn conv1d_case(ctx: &Arc<GpuContext>, c: &C1, rows: usize, timestep: u32, shape: Conv1dShape) -> f32 {
    let n_train = 10;
    let pad = c.k / 2;
    let t_out = (c.t_in + 2 * pad - c.k) / c.stride + 1;
    let cin = c.cin_a + c.cin_b;
    let mut m = Mini::default();
    let a = m.buf(c.cin_a * c.t_in, Extent::PerRow);
    let b = m.buf(c.cin_b.max(1) * c.t_in, Extent::PerRow);
    let y = m.buf(c.cout * t_out, Extent::PerRow);
    let r = m.buf(c.cout * t_out, Extent::PerRow);
    let tag = format!("c{}_{}_{}_{}_{}_{}", c.cin_a, c.cin_b, c.cout, c.t_in, c.k, c.stride);
    let wt = m.param(
        vec![c.cout, cin, c.k],
        init_normals(2, &format!("w{tag}"), c.cout * cin * c.k).iter().map(|v| v / ((cin * c.k) as f32).sqrt()).collect(),
    );
    let bias = m.param(vec![c.cout], init_normals(3, &format!("b{tag}"), c.cout));
    let gn = c.groups.map(|groups| GroupNormMish {
        gamma: m.param(vec![c.cout], init_normals(5, &format!("g{tag}"), c.cout).iter().map(|v| 1.0 + 0.1 * v).collect()),
        beta: m.param(vec![c.cout], init_normals(6, &format!("be{tag}"), c.cout).iter().map(|v| 0.1 * v).collect()),
        groups,
        eps: 1e-5,
    });
    // FiLM: this block's columns start at 3 in a table of width cout + 5.
    let width = c.cout + 5;
    let table = m.param(vec![n_train, width], init_normals(7, &format!("t{tag}"), n_train * width));
    let cond = m.buf(width, Extent::Fixed);
    let op = Conv1d {
        input: a,
        input_b: (c.cin_b > 0).then_some(b),
        cin_a: c.cin_a,
        cin_b: c.cin_b,
        output: y,
        weight: wt,
        bias,
        cout: c.cout,
        t_in: c.t_in,
        t_out,
        k: c.k,
        stride: c.stride,
        pad,
        gn_mish: gn,
        film: c.film.then_some(3),
        residual: c.res.then_some(r),
    };
    let av = init_normals(1, &format!("a{tag}{rows}"), rows * c.cin_a * c.t_in);
    let bv = init_normals(8, &format!("bb{tag}{rows}"), rows * c.cin_b.max(1) * c.t_in);
    let rv = init_normals(4, &format!("r{tag}{rows}"), rows * c.cout * t_out);
    let cv = init_normals(9, &format!("cond{tag}"), width);
    let plan = m.plan(vec![], vec![Op::Conv1d(op.clone())], vec![], Some((table, cond, width)), 8);
    let p = |id: usize| plan.params[id].data.as_slice();
    let film = c.film.then(|| conv1d::Film {
        t_row: &p(table)[timestep as usize * width..][..width],
        cond: &cv,
        width,
        samples_per_scene: rows,
        first_row: 0,
    });
    let first = |data| Seq { data, layout: SeqLayout::ChannelsFirst };
    let inputs =
        conv1d::Conv1dInputs { a: first(&av), b: (c.cin_b > 0).then_some(first(&bv)), residual: c.res.then_some(first(&rv)), film };
    let packed = conv1d::pack(&op, p(wt));
    let gn = op.gn_mish.as_ref().map(|g| (p(g.gamma), p(g.beta)));
    let params = conv1d::Conv1dParams { packed: Packed::F32(&packed), bias: p(bias), gn, kernel: Kernel::best() };
    let mut want = vec![0f32; rows * c.cout * t_out];
    let mut scratch = vec![0f32; conv1d::scratch_len(&op, rows)];
    conv1d::conv1d(&op, rows, &inputs, &params, &mut want, SeqLayout::ChannelsFirst, &mut scratch);

    let mut gpu = GpuBackend::with_conv1d_shape(ctx.clone(), &plan, rows, shape).unwrap();
    let coefs =
        [StepCoefs { t: timestep, noise_step: 1, sqrt_ab: 1.0, sqrt_one_minus_ab: 0.0, c_x0: 1.0, c_xt: 0.0, sigma: 0.0, clip: 1.0 }];
    let stages = Stages { encoder: false, init: false, finish: false };
    let got = gpu.run_stages(&plan, &[(a, &av), (b, &bv), (r, &rv), (cond, &cv)], stages, rows, &coefs, &Noise::Seeded(0), &[y]).unwrap();
    let tol = if c.groups.is_some() { GN_TOL } else { CONV_TOL };
    assert_close(
        &got[0],
        &want,
        tol,
        &format!(
            "conv1d {}+{}->{} t{} k{} s{} gn {:?} film {} res {} rows {rows} {shape:?}",
            c.cin_a, c.cin_b, c.cout, c.t_in, c.k, c.stride, c.groups, c.film, c.res
        ),
    )
}

/// Both workgroup shapes (`Conv1dShape`): the narrow one lavapipe gets, and wide ones at 256
/// threads (where the 600-channel case has more outputs than threads) and at the most this
/// adapter allows (a real GPU's), whose K splits and tree sums lavapipe runs too.
fn conv1d_shapes(ctx: &GpuContext) -> Vec<Conv1dShape> {
    let mut shapes = vec![Conv1dShape::Narrow, Conv1dShape::Wide(256), Conv1dShape::widest(&ctx.gpu.limits)];
    shapes.dedup();
    shapes
}

#[test]
fn conv1d_with_groupnorm_mish_film_residual_matches_cpu_for_k_1_5_64() {
    let Some(ctx) = ctx() else { return };
    let cases = [
        // The U-Net's shapes: ResBlock convs (GN + FiLM, GN + residual), residual 1x1, downsample s2,
        // the concatenated skip input, final 1x1.
        C1 { cin_a: 2, cin_b: 0, cout: 64, t_in: 8, k: 3, stride: 1, groups: Some(8), film: true, res: false },
        C1 { cin_a: 64, cin_b: 0, cout: 64, t_in: 8, k: 3, stride: 1, groups: Some(8), film: false, res: true },
        C1 { cin_a: 2, cin_b: 0, cout: 64, t_in: 8, k: 1, stride: 1, groups: None, film: false, res: false },
        C1 { cin_a: 64, cin_b: 0, cout: 64, t_in: 8, k: 3, stride: 2, groups: None, film: false, res: false },
        C1 { cin_a: 256, cin_b: 256, cout: 128, t_in: 2, k: 3, stride: 1, groups: Some(8), film: true, res: false },
        C1 { cin_a: 64, cin_b: 0, cout: 2, t_in: 8, k: 1, stride: 1, groups: None, film: false, res: false },
        // Odd sizes: any k, odd lengths, odd channel counts, film + residual without GN.
        C1 { cin_a: 5, cin_b: 3, cout: 12, t_in: 7, k: 5, stride: 1, groups: Some(4), film: true, res: true },
        C1 { cin_a: 7, cin_b: 0, cout: 9, t_in: 9, k: 3, stride: 2, groups: Some(3), film: false, res: false },
        C1 { cin_a: 3, cin_b: 2, cout: 11, t_in: 5, k: 4, stride: 1, groups: None, film: true, res: true },
        C1 { cin_a: 13, cin_b: 0, cout: 600, t_in: 3, k: 3, stride: 1, groups: Some(2), film: true, res: true },
    ];
    for shape in conv1d_shapes(&ctx) {
        let mut worst = 0f32;
        for (i, c) in cases.iter().enumerate() {
            for rows in [1, 5, 64] {
                worst = worst.max(conv1d_case(&ctx, c, rows, (3 + i as u32) % 10, shape));
            }
        }
        println!("conv1d {shape:?} worst relative error {worst:.2e} (tolerance {CONV_TOL:.0e} / GN {GN_TOL:.0e})");
    }
}

fn conv_t1d_case(
    ctx: &Arc<GpuContext>,
    (cin, cout, t_in, k, s, pad): (usize, usize, usize, usize, usize, usize),
    rows: usize,
    shape: Conv1dShape,
) -> f32 {
    let t_out = (t_in - 1) * s + k - 2 * pad;
    let mut m = Mini::default();
    let x = m.buf(cin * t_in, Extent::PerRow);
    let y = m.buf(cout * t_out, Extent::PerRow);
    let tag = format!("u{cin}_{cout}_{t_in}_{k}_{s}");
    let wt = m.param(vec![cin, cout, k], init_normals(2, &format!("w{tag}"), cin * cout * k));
    let b = m.param(vec![cout], init_normals(3, &format!("b{tag}"), cout));
    let op = ConvTranspose1d { input: x, output: y, weight: wt, bias: b, cin, cout, t_in, t_out, k, stride: s, pad };
    let xv = init_normals(1, &format!("x{tag}{rows}"), rows * cin * t_in);
    let plan = m.plan(vec![], vec![Op::ConvTranspose1d(op.clone())], vec![], None, 8);
    let p = |id: usize| plan.params[id].data.as_slice();
    let mut want = vec![0f32; rows * cout * t_out];
    let mut scratch = vec![0f32; conv1d::scratch_len_transposed(&op, rows)];
    let input = Seq { data: &xv, layout: SeqLayout::ChannelsFirst };
    let packed = conv1d::pack_transposed(&op, p(wt));
    let params = conv1d::TransposedParams { packed: Packed::F32(&packed), bias: p(b), kernel: Kernel::best() };
    conv1d::conv_transpose1d(&op, rows, input, &params, &mut want, SeqLayout::ChannelsFirst, &mut scratch);
    let mut gpu = GpuBackend::with_conv1d_shape(ctx.clone(), &plan, rows, shape).unwrap();
    let coefs = [StepCoefs { t: 0, noise_step: 1, sqrt_ab: 1.0, sqrt_one_minus_ab: 0.0, c_x0: 1.0, c_xt: 0.0, sigma: 0.0, clip: 1.0 }];
    let stages = Stages { encoder: false, init: false, finish: false };
    let got = gpu.run_stages(&plan, &[(x, &xv)], stages, rows, &coefs, &Noise::Seeded(0), &[y]).unwrap();
    assert_close(&got[0], &want, CONV_TOL, &format!("conv_transpose1d {cin}->{cout} t{t_in}->{t_out} k{k} s{s} rows {rows} {shape:?}"))
}

#[test]
fn conv_transpose1d_matches_cpu_for_k_1_5_64() {
    let Some(ctx) = ctx() else { return };
    for shape in conv1d_shapes(&ctx) {
        let mut worst = 0f32;
        for rows in [1, 5, 64] {
            for case in [(128, 128, 2, 4, 2, 1), (64, 64, 4, 4, 2, 1), (5, 3, 4, 4, 2, 1), (7, 9, 5, 3, 2, 1), (3, 4, 3, 5, 3, 2)] {
                worst = worst.max(conv_t1d_case(&ctx, case, rows, shape));
            }
        }
        println!("conv_transpose1d {shape:?} worst relative error {worst:.2e} (tolerance {CONV_TOL:.0e})");
    }
}

/// A plan with the sample buffer, ε̂, the DDPM step and decoding.
fn sampler_plan(t: usize) -> (Plan, BufId, BufId, BufId) {
    let mut m = Mini::default();
    let sample = m.buf(2 * t, Extent::PerRow);
    let eps = m.buf(2 * t, Extent::PerRow);
    let traj = m.buf(2 * t, Extent::PerRow);
    let cfg = ModelConfig::paper();
    let step = vec![Op::DdpmStep(DdpmStep { sample, eps })];
    let finish = vec![Op::Decode(Decode { sample, output: traj, min: cfg.traj_norm.min, max: cfg.traj_norm.max })];
    let mut plan = m.plan(vec![], step, finish, None, t);
    plan.sample = sample;
    plan.eps = Some(eps);
    plan.trajectories = traj;
    // The step capacity is the number of training timesteps.
    plan.num_train_timesteps = cfg.schedule.num_train_timesteps;
    (plan, sample, eps, traj)
}

const DDPM_ABS: f32 = 2e-6;

/// The largest |a − b|, NaN if any difference is NaN (which `f32::max` would pass over).
fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, |m, d| if d.is_nan() || d > m { d } else { m })
}

#[test]
fn ddpm_init_step_and_decode_match_cpu_for_k_1_5_64_seeded_and_supplied() {
    let Some(ctx) = ctx() else { return };
    let t = 8;
    let (plan, sample, eps, traj) = sampler_plan(t);
    let schedule = Schedule::new(&ModelConfig::paper().schedule);
    let coefs10 = schedule.coefs(10).unwrap();
    let mut gpu = GpuBackend::with_context(ctx.clone(), &plan, 64).unwrap();
    let decode = match &plan.finish[0] {
        Op::Decode(d) => d.clone(),
        _ => unreachable!(),
    };
    let mut worst = 0f32;
    for rows in [1, 5, 64] {
        let per = rows * 2 * t;
        let seeded = Noise::Seeded(0xDEAD_BEEF_0123_4567);
        // x_T init from the seed.
        let got = gpu.run_stages(&plan, &[], Stages { encoder: false, init: true, finish: false }, rows, &[], &seeded, &[sample]).unwrap();
        let mut want = vec![0f32; per];
        trajectory::init_sample(&seeded, rows, t, &mut want);
        worst = worst.max(max_abs(&got[0], &want));
        assert!(max_abs(&got[0], &want) <= DDPM_ABS, "init rows {rows}: {}", max_abs(&got[0], &want));

        // One update at every kind of step: first (t = 90), middle, last (t = 0, no noise).
        let x = init_normals(11, &format!("x{rows}"), per);
        let e = init_normals(12, &format!("e{rows}"), per);
        for c in [coefs10[0], coefs10[4], coefs10[9]] {
            let coefs = [c];
            let got = gpu
                .run_stages(
                    &plan,
                    &[(sample, &x), (eps, &e)],
                    Stages { encoder: false, init: false, finish: true },
                    rows,
                    &coefs,
                    &seeded,
                    &[sample, traj],
                )
                .unwrap();
            let mut want = x.clone();
            trajectory::ddpm_step(&c, &seeded, 0, rows, t, &mut want, &e);
            let mut want_traj = vec![0f32; per];
            trajectory::decode(&decode, rows, t, &want, &mut want_traj);
            let (d1, d2) = (max_abs(&got[0], &want), max_abs(&got[1], &want_traj));
            assert!(d1 <= DDPM_ABS, "ddpm step t {} rows {rows}: {d1}", c.t);
            assert!(d2 <= 8.0 * DDPM_ABS, "decode rows {rows}: {d2}");
            worst = worst.max(d1);
        }

        // Caller-supplied noise: x_T and z come from the buffer, not the RNG.
        let x_t = init_normals(13, &format!("xt{rows}"), per);
        let z = init_normals(14, &format!("z{rows}"), per);
        let supplied = Noise::Supplied { samples: rows, steps: 1, waypoints: t, x_t: x_t.clone(), z: z.clone() };
        let got = gpu
            .run_stages(
                &plan,
                &[],
                Stages { encoder: false, init: true, finish: false },
                rows,
                &[],
                &Noise::Supplied { samples: rows, steps: 0, waypoints: t, x_t: x_t.clone(), z: vec![] },
                &[sample],
            )
            .unwrap();
        let mut want = vec![0f32; per];
        trajectory::init_sample(&supplied, rows, t, &mut want);
        assert_eq!(got[0], want, "supplied x_T is copied exactly");
        // One step of a one-step request: its z is z[0] (noise step 1).
        let c = StepCoefs { noise_step: 1, ..coefs10[2] };
        let got = gpu
            .run_stages(
                &plan,
                &[(sample, &x), (eps, &e)],
                Stages { encoder: false, init: false, finish: false },
                rows,
                &[c],
                &supplied,
                &[sample],
            )
            .unwrap();
        let mut want = x.clone();
        trajectory::ddpm_step(&c, &supplied, 0, rows, t, &mut want, &e);
        assert!(max_abs(&got[0], &want) <= DDPM_ABS, "supplied-noise step rows {rows}: {}", max_abs(&got[0], &want));
    }
    println!("ddpm worst absolute error {worst:.2e} (tolerance {DDPM_ABS:.0e})");
}

#[test]
fn philox_uniform_bits_match_cpu_exactly_and_normals_within_4_ulp() {
    let Some(ctx) = ctx() else { return };
    let keys = [0u64, u64::MAX, 0x0123_4567_89AB_CDEF, 0x299F_31D0_A409_3822, 2];
    let mut counters = Vec::new();
    for i in 0..512u32 {
        counters.push([i, i / 16, i % 7, 0]);
    }
    counters.push([u32::MAX; 4]);
    counters.push([0x243F_6A88, 0x85A3_08D3, 0x1319_8A2E, 0x0370_7344]);
    let mut worst_ulp = 0f32;
    for &key in &keys {
        let (bits, normals) = topodiffuser::gpu::executor::philox_on_gpu(&ctx, key, &counters).unwrap();
        for (i, c) in counters.iter().enumerate() {
            let want = rng::philox4x32(key, *c);
            assert_eq!(bits[i][..4], want, "philox words, key {key:#x} counter {c:?}");
            let (u1, u2) = rng::uniforms(want);
            assert_eq!([bits[i][4], bits[i][5]], [u1.to_bits(), u2.to_bits()], "uniform bits, key {key:#x} counter {c:?}");
            let n = rng::normal(key, *c);
            let ulp = (normals[i] - n).abs() / (n.abs().max(f32::MIN_POSITIVE) * f32::EPSILON);
            let err = (normals[i] - n).abs();
            assert!(err <= 4.0 * f32::EPSILON * n.abs() || err <= 2e-6, "normal key {key:#x} counter {c:?}: gpu {} cpu {n}", normals[i]);
            if n.abs() > 1e-3 {
                worst_ulp = worst_ulp.max(ulp);
            }
        }
    }
    // The sampler's own stream: counter [element, row, step, 0].
    println!("normals: worst {worst_ulp:.2} ulp (|x| > 1e-3)");
}
