//! The network compiled once into a plan: a list of ops over numbered buffers and parameters.
//!
//! [`crate::model`] emits the plan from a [`crate::ModelConfig`] and the weights; the CPU and GPU
//! executors run it. An op says *what* to compute, never how: layouts are fixed here, tiling and
//! threading are the executor's business.
//!
//! Layouts: 2-D activations are `[C, H, W]` (one scene). Denoiser activations are
//! `[R, C, T]` with `R = scenes · K` rows; row `r` belongs to scene `r / K`.

/// Index of an activation buffer in [`Plan::buffers`].
pub type BufId = usize;
/// Index of a parameter tensor in [`Plan::params`].
pub type ParamId = usize;

/// Element-wise activation applied in an op's epilogue.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Act {
    None,
    Relu,
    Sigmoid,
    /// `x · tanh(softplus(x))`, softplus with PyTorch's threshold 20.
    Mish,
}

/// 2-D convolution with folded BatchNorm: `out = act(conv(x, W) + b + residual)`.
#[derive(Clone, Debug)]
pub struct Conv2d {
    pub input: BufId,    // [cin, h, w]
    pub output: BufId,   // [cout, oh, ow]
    pub weight: ParamId, // [cout, cin, k, k]
    pub bias: ParamId,   // [cout]
    /// Added before the activation (the bottleneck's skip connection).
    pub residual: Option<BufId>, // [cout, oh, ow]
    pub cin: usize,
    pub cout: usize,
    pub h: usize,
    pub w: usize,
    pub oh: usize,
    pub ow: usize,
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
    pub act: Act,
}

/// Transposed 2-D convolution: `out = conv_transpose(x, W) + b + add`.
#[derive(Clone, Debug)]
pub struct ConvTranspose2d {
    pub input: BufId,    // [cin, h, w]
    pub output: BufId,   // [cout, oh, ow]
    pub weight: ParamId, // [cin, cout, k, k] (PyTorch layout)
    pub bias: ParamId,   // [cout]
    /// The lateral branch of the top-down sum.
    pub add: Option<BufId>, // [cout, oh, ow]
    pub cin: usize,
    pub cout: usize,
    pub h: usize,
    pub w: usize,
    pub oh: usize,
    pub ow: usize,
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
}

/// Row-wise affine map: `out[r] = act(W · pre_act(x[r]) + b)`.
#[derive(Clone, Debug)]
pub struct Linear {
    pub input: BufId,    // [rows, inp]
    pub output: BufId,   // [rows, out], or [out, rows] when `transpose_out`
    pub weight: ParamId, // [out, inp]
    pub bias: ParamId,   // [out]
    pub rows: usize,
    pub inp: usize,
    pub out: usize,
    pub pre_act: Act,
    pub act: Act,
    pub transpose_out: bool,
}

/// GroupNorm (affine) followed by Mish, fused into a [`Conv1d`].
#[derive(Clone, Debug)]
pub struct GroupNormMish {
    pub gamma: ParamId, // [cout]
    pub beta: ParamId,  // [cout]
    pub groups: usize,
    pub eps: f32,
}

/// 1-D convolution over `[R, C, T]` with an optional fused epilogue, in this order:
/// bias → GroupNorm + Mish → FiLM bias → residual add.
#[derive(Clone, Debug)]
pub struct Conv1d {
    pub input: BufId, // [R, cin_a, t_in]
    /// Second input concatenated after `input` along channels (the U-Net's skip), `cin_b` channels.
    pub input_b: Option<BufId>, // [R, cin_b, t_in]
    pub cin_a: usize,
    pub cin_b: usize,
    pub output: BufId,   // [R, cout, t_out]
    pub weight: ParamId, // [cout, cin_a + cin_b, k]
    pub bias: ParamId,   // [cout]
    pub cout: usize,
    pub t_in: usize,
    pub t_out: usize,
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
    pub gn_mish: Option<GroupNormMish>,
    /// Column offset of this block's FiLM bias in the FiLM tables (see [`Plan::film`]).
    pub film: Option<usize>,
    pub residual: Option<BufId>, // [R, cout, t_out]
}

/// Transposed 1-D convolution over `[R, C, T]`: `out = conv_transpose(x, W) + b`.
#[derive(Clone, Debug)]
pub struct ConvTranspose1d {
    pub input: BufId,    // [R, cin, t_in]
    pub output: BufId,   // [R, cout, t_out]
    pub weight: ParamId, // [cin, cout, k]
    pub bias: ParamId,   // [cout]
    pub cin: usize,
    pub cout: usize,
    pub t_in: usize,
    pub t_out: usize,
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
}

/// One DDPM update of the whole sample buffer (SPEC §5), coefficients from the step context.
#[derive(Clone, Debug)]
pub struct DdpmStep {
    pub sample: BufId, // [R, 2, T], updated in place
    pub eps: BufId,    // [R, 2, T]
}

/// Un-normalise the deltas and integrate them into waypoints (SPEC §6).
#[derive(Clone, Debug)]
pub struct Decode {
    pub sample: BufId, // [R, 2, T] normalised deltas
    pub output: BufId, // [R, T, 2] metres
    pub min: [f32; 2],
    pub max: [f32; 2],
}

#[derive(Clone, Debug)]
pub enum Op {
    Conv2d(Conv2d),
    ConvTranspose2d(ConvTranspose2d),
    Linear(Linear),
    Conv1d(Conv1d),
    ConvTranspose1d(ConvTranspose1d),
    DdpmStep(DdpmStep),
    Decode(Decode),
}

/// Whether a buffer's size scales with the number of denoiser rows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Extent {
    /// `len` elements, fixed.
    Fixed,
    /// `len` elements per denoiser row.
    PerRow,
}

#[derive(Clone, Debug)]
pub struct BufferDesc {
    pub name: String,
    pub len: usize,
    pub extent: Extent,
}

/// A parameter tensor after load-time folding, with its shape.
#[derive(Clone, Debug)]
pub struct Param {
    pub name: String,
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// The FiLM bias of every ResBlock, split into a timestep part and a condition part.
///
/// Block `b`'s bias for timestep `t` and scene `s` is
/// `table_t[t, off_b..off_b + cout_b] + cond[s, off_b..off_b + cout_b]`.
#[derive(Clone, Debug)]
pub struct FilmTables {
    /// `[num_train_timesteps, width]`: `W_t · mish(step_emb(t)) + b`, precomputed at load.
    pub table_t: ParamId,
    /// The buffer the encoder's last op fills with `W_c · mish(c)`: `[scenes, width]`.
    pub cond: BufId,
    pub width: usize,
}

/// The MTP baseline's outputs: its head writes M rows of the sample buffer and M mode logits.
#[derive(Clone, Debug)]
pub struct MtpOutputs {
    pub modes: usize,
    /// `[M]` mode logits.
    pub logits: BufId,
}

/// The compiled network.
#[derive(Clone, Debug)]
pub struct Plan {
    pub buffers: Vec<BufferDesc>,
    pub params: Vec<Param>,
    /// Runs once per scene: BEV → road map → c → FiLM condition terms.
    pub encoder: Vec<Op>,
    /// Runs once per denoising step: ε̂ = U-Net(x_t, t, c), then the DDPM update (empty for MTP).
    pub step: Vec<Op>,
    /// Runs once at the end: decoding (after the MTP head, for the MTP baseline).
    pub finish: Vec<Op>,
    /// The denoiser's FiLM tables (`None` for the MTP baseline).
    pub film: Option<FilmTables>,
    /// Training timesteps of the schedule (the largest step count a request may ask for).
    pub num_train_timesteps: usize,
    /// Set when the network is the MTP baseline rather than the diffusion denoiser.
    pub mtp: Option<MtpOutputs>,
    /// The BEV input buffer `[5, H0, W0]`.
    pub bev: BufId,
    /// The road map `[1, H1, W1]` (sigmoid output).
    pub road_map: BufId,
    /// The condition vector `c` `[cond_dim]`.
    pub cond: BufId,
    /// The sample `[R, 2, T]` (normalised deltas, channels-first).
    pub sample: BufId,
    /// The denoiser output ε̂ `[R, 2, T]` (`None` for the MTP baseline).
    pub eps: Option<BufId>,
    /// The decoded trajectories `[R, T, 2]` in metres.
    pub trajectories: BufId,
    pub waypoints: usize,
}

impl Plan {
    /// Elements of buffer `id` for `rows` denoiser rows.
    pub fn buffer_len(&self, id: BufId, rows: usize) -> usize {
        let b = &self.buffers[id];
        match b.extent {
            Extent::Fixed => b.len,
            Extent::PerRow => b.len * rows,
        }
    }

    /// The buffers `op` reads (its output too, when it updates it in place).
    pub fn reads(&self, op: &Op) -> Vec<BufId> {
        match op {
            Op::Conv2d(c) => [Some(c.input), c.residual].into_iter().flatten().collect(),
            Op::ConvTranspose2d(c) => [Some(c.input), c.add].into_iter().flatten().collect(),
            Op::Linear(l) => vec![l.input],
            Op::Conv1d(c) => {
                let film = c.film.and(self.film.as_ref()).map(|f| f.cond);
                [Some(c.input), c.input_b, c.residual, film].into_iter().flatten().collect()
            }
            Op::ConvTranspose1d(c) => vec![c.input],
            Op::DdpmStep(d) => vec![d.sample, d.eps],
            Op::Decode(d) => vec![d.sample],
        }
    }

    /// Multiply-accumulate count of one pass over `ops` with `rows` denoiser rows.
    pub fn macs(ops: &[Op], rows: usize) -> u64 {
        ops.iter().map(|op| op.macs(rows)).sum()
    }
}

impl Op {
    /// The buffer the op writes.
    pub fn output(&self) -> BufId {
        match self {
            Op::Conv2d(c) => c.output,
            Op::ConvTranspose2d(c) => c.output,
            Op::Linear(l) => l.output,
            Op::Conv1d(c) => c.output,
            Op::ConvTranspose1d(c) => c.output,
            Op::DdpmStep(d) => d.sample,
            Op::Decode(d) => d.output,
        }
    }

    /// Multiply-accumulates of the op (FLOPs = 2 × MACs), for benchmarks.
    pub fn macs(&self, rows: usize) -> u64 {
        let m = |v: &[usize]| v.iter().map(|&x| x as u64).product::<u64>();
        match self {
            Op::Conv2d(c) => m(&[c.cout, c.oh, c.ow, c.cin, c.k, c.k]),
            Op::ConvTranspose2d(c) => m(&[c.cin, c.h, c.w, c.cout, c.k, c.k]),
            Op::Linear(l) => m(&[l.rows, l.inp, l.out]),
            Op::Conv1d(c) => m(&[rows, c.cout, c.t_out, c.cin_a + c.cin_b, c.k]),
            Op::ConvTranspose1d(c) => m(&[rows, c.cin, c.t_in, c.cout, c.k]),
            Op::DdpmStep(_) | Op::Decode(_) => 0,
        }
    }

    /// Short name for logs and dispatch counts.
    pub fn kind(&self) -> &'static str {
        match self {
            Op::Conv2d(_) => "conv2d",
            Op::ConvTranspose2d(_) => "conv_transpose2d",
            Op::Linear(_) => "linear",
            Op::Conv1d(_) => "conv1d",
            Op::ConvTranspose1d(_) => "conv_transpose1d",
            Op::DdpmStep(_) => "ddpm_step",
            Op::Decode(_) => "decode",
        }
    }
}
