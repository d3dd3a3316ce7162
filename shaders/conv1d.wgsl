// 1-D convolution over [R, C, T] (k3, k1, stride 2, any k), with the ResBlock epilogue fused:
// bias -> GroupNorm + Mish -> FiLM bias -> residual add, and an optional second input
// concatenated after the first along channels (the U-Net skip). CPU twin: src/ops/conv1d.rs.
//
// The host prepends `const WG: u32` (threads per workgroup) and `const TREE: bool`, the shape it
// chose for the adapter (`Conv1dShape` in src/gpu/pipelines.rs): 64 threads with serial sums for
// software rasterisers, up to 1024 with tree sums for real GPUs.
//
// Grid (ceil(cout / cpg), rows): one workgroup per (channel block, row). With GroupNorm the block
// is exactly one group (cpg = cout / groups), so the group statistics are a workgroup reduction;
// without it a block holds 64 outputs (cpg = 64 / t_out), whatever WG is. Each output is summed by
// `lanes` threads, K (cin * k, split into the two concatenated inputs) split over input channels:
// the host sets lanes to the largest power of two with n_out * lanes <= WG (lanes <= cin), and
// lane 0 adds the lanes' partial sums in order. With lanes = 1 each thread computes outputs
// t, t + WG, .. of the block over the whole K. Pre-norm values go to the output buffer; after a
// storage barrier the mean and then the variance of the deviations (two-pass, like the CPU) are
// each one workgroup reduction (`wg_sum`); a last pass applies normalisation, Mish, FiLM and the
// residual in place.
//
// The reductions: with TREE a log-depth tree over the partials that can be nonzero
// (min(n_out, WG) rounded up to a power of two: log2 of that + 1 barriers each), where a
// workgroup's time is its longest serial chain (a real GPU); without, every thread sums the WG
// partials in the same order after one barrier (barriers are what software rasterisers pay for:
// 3 barriers per workgroup in all, 4 with lanes > 1).
//
// params: W [cout, cin * k] (plan layout), bias [cout], gamma [cout], beta [cout], and this
// block's FiLM timestep columns [n_train, cout] (a column slice of the plan's table_t).
// FiLM bias of row r at this step: prm[film_t_off + t * cout + c] + cond[scene, film_off + c].

struct Conv1dU {
    cin_a: u32,
    cin_b: u32,
    cout: u32,
    t_in: u32,
    t_out: u32,
    k: u32,
    stride: u32,
    pad: u32,
    cpg: u32,
    lanes: u32,
    has_gn: u32,
    has_film: u32,
    has_res: u32,
    bias_off: u32,
    gamma_off: u32,
    beta_off: u32,
    film_t_off: u32,
    film_off: u32,
    film_width: u32,
    eps: f32,
}

@group(0) @binding(0) var<uniform> u: Conv1dU;
@group(0) @binding(1) var<storage, read> x_a: array<f32>;
@group(0) @binding(2) var<storage, read> x_b: array<f32>;
@group(0) @binding(3) var<storage, read> res_in: array<f32>;
@group(0) @binding(4) var<storage, read> film_cond: array<f32>;
@group(0) @binding(5) var<storage, read> prm: array<f32>;
@group(0) @binding(6) var<storage, read_write> y_out: array<f32>;

// Two slots of WG partial sums, used in turn so that no reduction writes what the one before it
// may still read: slot 1 for the lanes' sums, slot 0 for the mean, slot 1 for the variance.
var<workgroup> red: array<f32, 2u * WG>;

// Output `o` of the block (channel c0 + o / t_out), partial sum over input channels
// lane, lane + lanes, .. of each input, weights and bias excluded.
fn conv_partial(r: u32, c: u32, to: u32, lane: u32, lanes: u32) -> f32 {
    let ti0 = i32(to * u.stride) - i32(u.pad);
    // Taps that land inside [0, t_in).
    let j_lo = u32(max(0, -ti0));
    let j_hi = u32(clamp(i32(u.t_in) - ti0, 0, i32(u.k)));
    let cin = u.cin_a + u.cin_b;
    let wrow = c * cin * u.k;
    var acc = 0.0;
    for (var ci = lane; ci < u.cin_a; ci += lanes) {
        let w0 = wrow + ci * u.k;
        let x0 = i32((r * u.cin_a + ci) * u.t_in) + ti0;
        for (var j = j_lo; j < j_hi; j++) {
            acc += prm[w0 + j] * x_a[u32(x0 + i32(j))];
        }
    }
    for (var cb = lane; cb < u.cin_b; cb += lanes) {
        let w0 = wrow + (u.cin_a + cb) * u.k;
        let x0 = i32((r * u.cin_b + cb) * u.t_in) + ti0;
        for (var j = j_lo; j < j_hi; j++) {
            acc += prm[w0 + j] * x_b[u32(x0 + i32(j))];
        }
    }
    return acc;
}

// Sum over the workgroup of each thread's `v`, through slot `slot` of `red`; every thread returns
// the same value. Only the first `n` partials can be nonzero (the others are 0): the tree starts
// at the power of two that covers them.
fn wg_sum(t: u32, v: f32, slot: u32, n: u32) -> f32 {
    let o = slot * WG;
    red[o + t] = v;
    workgroupBarrier();
    if (TREE) {
        let span = min(WG, 1u << (32u - countLeadingZeros(max(n, 1u) - 1u)));
        for (var half = span / 2u; half > 0u; half >>= 1u) {
            if (t < half) {
                red[o + t] += red[o + t + half];
            }
            workgroupBarrier();
        }
        return red[o];
    }
    var s = 0.0;
    for (var l = 0u; l < WG; l++) {
        s += red[o + l];
    }
    return s;
}

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let r = wg.y;
    let c0 = wg.x * u.cpg;
    let nc = min(u.cpg, u.cout - c0);
    let n_out = nc * u.t_out;
    let base = (r * u.cout + c0) * u.t_out;

    // Phase 1: convolution + bias into y (pre-norm).
    let lanes = u.lanes;
    if (lanes == 1u) {
        for (var o = t; o < n_out; o += WG) {
            let c = c0 + o / u.t_out;
            y_out[base + o] = conv_partial(r, c, o % u.t_out, 0u, 1u) + prm[u.bias_off + c];
        }
    } else {
        // n_out * lanes <= WG: one output per group of `lanes` threads.
        let lane = t % lanes;
        let o = t / lanes;
        let c = c0 + o / u.t_out;
        var acc = 0.0;
        if (o < n_out) {
            acc = conv_partial(r, c, o % u.t_out, lane, lanes);
        }
        red[WG + t] = acc;
        workgroupBarrier();
        if (lane == 0u && o < n_out) {
            var s = 0.0;
            for (var l = 0u; l < lanes; l++) {
                s += red[WG + t + l];
            }
            y_out[base + o] = s + prm[u.bias_off + c];
        }
    }
    storageBarrier();

    // Phase 2: GroupNorm statistics of this block (two-pass: mean, then mean squared deviation).
    var mean = 0.0;
    var inv = 1.0;
    if (u.has_gn != 0u) {
        var s = 0.0;
        for (var i = t; i < n_out; i += WG) {
            s += y_out[base + i];
        }
        mean = wg_sum(t, s, 0u, n_out) / f32(n_out);
        var q = 0.0;
        for (var i = t; i < n_out; i += WG) {
            let d = y_out[base + i] - mean;
            q += d * d;
        }
        let variance = wg_sum(t, q, 1u, n_out) / f32(n_out);
        inv = 1.0 / sqrt(variance + u.eps);
    }

    // Phase 3: normalise + Mish, FiLM bias, residual (each element read and written by one thread).
    let scene = r / max(st.samples_per_scene, 1u);
    for (var i = t; i < n_out; i += WG) {
        let c = c0 + i / u.t_out;
        var v = y_out[base + i];
        if (u.has_gn != 0u) {
            v = mish((v - mean) * inv * prm[u.gamma_off + c] + prm[u.beta_off + c]);
        }
        if (u.has_film != 0u) {
            v += prm[u.film_t_off + st.t * u.cout + c] + film_cond[scene * u.film_width + u.film_off + c];
        }
        if (u.has_res != 0u) {
            v += res_in[base + i];
        }
        y_out[base + i] = v;
    }
}
