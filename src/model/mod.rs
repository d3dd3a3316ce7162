//! The model definition: builds the [`Plan`] from a config and weights, once, for both backends.
//!
//! Each submodule mirrors a part of the upstream PyTorch module tree and asks for its tensors
//! under the upstream names, so a checkpoint maps one-to-one. BatchNorm is folded here.

pub mod encoder;
pub mod mtp;
pub mod sampler;
pub mod unet;

use crate::config::ModelConfig;
use crate::error::Result;
use crate::plan::{BufId, BufferDesc, Extent, Op, Param, ParamId, Plan};
use crate::weights::WeightSource;

/// BatchNorm epsilon of every BatchNorm layer (PyTorch's default).
pub const BN_EPS: f64 = 1e-5;
/// GroupNorm epsilon of the denoiser (PyTorch's default).
pub const GN_EPS: f32 = 1e-5;

/// Accumulates buffers and parameters while the submodules emit ops.
pub struct Builder<'w> {
    w: &'w WeightSource,
    buffers: Vec<BufferDesc>,
    params: Vec<Param>,
}

impl<'w> Builder<'w> {
    pub fn new(w: &'w WeightSource) -> Self {
        Builder { w, buffers: Vec::new(), params: Vec::new() }
    }

    /// A new activation buffer of `len` elements (per row when `extent` is `PerRow`).
    pub fn buffer(&mut self, name: impl Into<String>, len: usize, extent: Extent) -> BufId {
        self.buffers.push(BufferDesc { name: name.into(), len, extent });
        self.buffers.len() - 1
    }

    /// Registers a (possibly derived) parameter tensor.
    pub fn param(&mut self, name: impl Into<String>, shape: Vec<usize>, data: Vec<f32>) -> ParamId {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        self.params.push(Param { name: name.into(), shape, data });
        self.params.len() - 1
    }

    /// The raw tensor `name` of `shape` from the weights.
    pub fn tensor(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
        self.w.tensor(name, shape)
    }

    /// A convolution's weight `[cout, rest...]` with BatchNorm `bn` folded in, and the folded bias.
    /// `bias` is the convolution's own bias, if it has one.
    pub fn fold_bn(
        &mut self,
        name: &str,
        mut weight: Vec<f32>,
        shape: Vec<usize>,
        bias: Option<Vec<f32>>,
        bn: &str,
    ) -> Result<(ParamId, ParamId)> {
        let cout = shape[0];
        let gamma = self.tensor(&format!("{bn}.weight"), &[cout])?;
        let beta = self.tensor(&format!("{bn}.bias"), &[cout])?;
        let mean = self.tensor(&format!("{bn}.running_mean"), &[cout])?;
        let var = self.tensor(&format!("{bn}.running_var"), &[cout])?;
        let per_out = weight.len() / cout;
        let mut folded_bias = vec![0f32; cout];
        for o in 0..cout {
            let scale = gamma[o] as f64 / (var[o] as f64 + BN_EPS).sqrt();
            for v in &mut weight[o * per_out..(o + 1) * per_out] {
                *v = (*v as f64 * scale) as f32;
            }
            let b0 = bias.as_ref().map_or(0.0, |b| b[o] as f64);
            folded_bias[o] = ((b0 - mean[o] as f64) * scale + beta[o] as f64) as f32;
        }
        let w = self.param(format!("{name}.weight+{bn}"), shape, weight);
        let b = self.param(format!("{name}.bias+{bn}"), vec![cout], folded_bias);
        Ok((w, b))
    }

    /// `name.weight` of `shape` followed by BatchNorm `bn` (the convolution has no bias).
    pub fn conv_bn(&mut self, name: &str, shape: Vec<usize>, bn: &str) -> Result<(ParamId, ParamId)> {
        let w = self.tensor(&format!("{name}.weight"), &shape)?;
        self.fold_bn(name, w, shape, None, bn)
    }

    /// `name.weight` of `shape` and `name.bias` of `[bias_len]`, unchanged.
    pub fn with_bias(&mut self, name: &str, shape: Vec<usize>, bias_len: usize) -> Result<(ParamId, ParamId)> {
        let w = self.tensor(&format!("{name}.weight"), &shape)?;
        let b = self.tensor(&format!("{name}.bias"), &[bias_len])?;
        Ok((self.param(format!("{name}.weight"), shape, w), self.param(format!("{name}.bias"), vec![bias_len], b)))
    }
}

/// Builds the whole plan for up to `max_rows` denoiser rows.
pub fn build(cfg: &ModelConfig, w: &WeightSource) -> Result<Plan> {
    cfg.validate()?;
    let mut b = Builder::new(w);
    let enc = encoder::build(&mut b, cfg)?;
    let mut encoder_ops = enc.ops;
    let (step, finish, film, sample, eps, trajectories, mtp_out) = match &cfg.mtp {
        None => {
            let net = unet::build(&mut b, cfg, enc.cond)?;
            encoder_ops.push(net.film_cond_op);
            (net.step_ops, vec![Op::Decode(net.decode)], Some(net.film), net.sample, Some(net.eps), net.trajectories, None)
        }
        Some(m) => {
            let head = mtp::build(&mut b, cfg, m, enc.cond)?;
            (Vec::new(), head.ops, None, head.sample, None, head.trajectories, Some(head.outputs))
        }
    };
    w.check_unused()?;
    Ok(Plan {
        buffers: b.buffers,
        params: b.params,
        encoder: encoder_ops,
        step,
        finish,
        film,
        num_train_timesteps: cfg.schedule.num_train_timesteps,
        mtp: mtp_out,
        bev: enc.bev,
        road_map: enc.road_map,
        cond: enc.cond,
        sample,
        eps,
        trajectories,
        waypoints: cfg.waypoints,
    })
}
