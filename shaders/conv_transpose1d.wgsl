// Transposed 1-D convolution over [R, C, T] (the U-Net's upsampling, k4 s2 p1, any k / stride):
// y = conv_transpose(x, W) + b, x [R, cin, t_in], W [cin, cout, k], y [R, cout, t_out].
// CPU twin: src/ops/conv_transpose.rs.
//
// The host prepends `const WG: u32` and `const LANES: u32` (the adapter's `Conv1dShape`, as for
// conv1d.wgsl): a workgroup computes OUTS = WG / LANES = 64 consecutive output elements, each
// summed by LANES threads over interleaved input channels (lane, lane + LANES, ..), whose
// partial sums lane 0 adds in order. Narrow: 64 threads, one per output, no barrier; wide (real
// GPUs): up to 16 lanes, so a thread's serial chain is cin * 2 / 16 products instead of cin * 2.
// Gather form over the valid taps only (to + pad - j divisible by the stride). W is re-laid-out
// to [k, cin, cout] at upload, and a lane's 64 outputs are 64 consecutive threads: the outputs
// of one channel (neighbouring `to`) read the same weight or another tap's, the next channel's
// the neighbouring weights. ~0.3 % of the denoiser's FLOPs; not worth a tiled kernel.

struct ConvT1dU {
    cin: u32,
    cout: u32,
    t_in: u32,
    t_out: u32,
    k: u32,
    stride: u32,
    pad: u32,
    bias_off: u32,
}

@group(0) @binding(0) var<uniform> u: ConvT1dU;
@group(0) @binding(1) var<storage, read> x_in: array<f32>;
@group(0) @binding(5) var<storage, read> prm: array<f32>;
@group(0) @binding(6) var<storage, read_write> y_out: array<f32>;

const OUTS: u32 = WG / LANES;

var<workgroup> red: array<f32, WG>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let lane = t / OUTS;
    let o = t % OUTS;
    let idx = wg.x * OUTS + o;
    let per_row = u.cout * u.t_out;
    let in_range = idx < st.rows * per_row;
    let r = idx / per_row;
    let rem = idx - r * per_row;
    let co = rem / u.t_out;
    let to = rem - co * u.t_out;
    // One lane starts from the bias (the sum in the CPU's order when it is the only one).
    var acc = 0.0;
    if (LANES == 1u && in_range) {
        acc = prm[u.bias_off + co];
    }
    if (in_range) {
        // Only the taps with to + pad - j divisible by the stride, in ascending order: about
        // k / stride iterations a thread, where a loop over all k with the others skipped would
        // make a GPU's threads step through all k (neighbouring outputs skip different taps).
        for (var j = (to + u.pad) % u.stride; j < u.k && j <= to + u.pad; j += u.stride) {
            let ti = (to + u.pad - j) / u.stride;
            if (ti >= u.t_in) {
                continue;
            }
            for (var ci = lane; ci < u.cin; ci += LANES) {
                acc += prm[(j * u.cin + ci) * u.cout + co] * x_in[(r * u.cin + ci) * u.t_in + ti];
            }
        }
    }
    if (LANES == 1u) {
        if (in_range) {
            y_out[idx] = acc;
        }
        return;
    }
    red[t] = acc;
    workgroupBarrier();
    if (lane == 0u && in_range) {
        var s = 0.0;
        for (var l = 0u; l < LANES; l++) {
            s += red[l * OUTS + o];
        }
        y_out[idx] = s + prm[u.bias_off + co];
    }
}
