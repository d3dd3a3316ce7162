//! The MTP baseline's head (Cui et al., ICRA 2019) on the conditioning encoder's `c`:
//! `h = mish(fc(c))`, then M trajectories and M mode logits from `h` (train/model.py `MTPHead`).
//!
//! The trajectory layer writes straight into the sample buffer, whose `[M, 2, T]` layout it was
//! trained in, so the diffusion model's [`Decode`] turns the modes into waypoints unchanged.

use super::Builder;
use crate::config::{ModelConfig, MtpConfig};
use crate::error::Result;
use crate::plan::{Act, BufId, Decode, Extent, Linear, MtpOutputs, Op};

const HEAD: &str = "mtp_head";

pub struct MtpOut {
    /// fc → trajectories → logits → decode; they run after the (empty) step loop.
    pub ops: Vec<Op>,
    pub sample: BufId,
    pub trajectories: BufId,
    pub outputs: MtpOutputs,
}

fn linear(b: &mut Builder, name: &str, input: BufId, output: BufId, inp: usize, out: usize, act: Act) -> Result<Op> {
    let (weight, bias) = b.with_bias(&format!("{HEAD}.{name}"), vec![out, inp], out)?;
    Ok(Op::Linear(Linear { input, output, weight, bias, rows: 1, inp, out, pre_act: Act::None, act, transpose_out: false }))
}

pub fn build(b: &mut Builder, cfg: &ModelConfig, m: &MtpConfig, cond: BufId) -> Result<MtpOut> {
    let t = cfg.waypoints;
    let hidden = b.buffer(format!("{HEAD}.hidden"), m.hidden, Extent::Fixed);
    let sample = b.buffer("sample", 2 * t, Extent::PerRow);
    let logits = b.buffer(format!("{HEAD}.logits"), m.modes, Extent::Fixed);
    let trajectories = b.buffer("trajectories", 2 * t, Extent::PerRow);
    let ops = vec![
        linear(b, "fc", cond, hidden, cfg.cond_dim(), m.hidden, Act::Mish)?,
        linear(b, "traj", hidden, sample, m.hidden, m.modes * 2 * t, Act::None)?,
        linear(b, "logits", hidden, logits, m.hidden, m.modes, Act::None)?,
        Op::Decode(Decode { sample, output: trajectories, min: cfg.traj_norm.min, max: cfg.traj_norm.max }),
    ];
    Ok(MtpOut { ops, sample, trajectories, outputs: MtpOutputs { modes: m.modes, logits } })
}
