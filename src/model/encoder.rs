//! The conditioning encoder (SPEC §3): BEV → bottleneck ResNet → top-down sums → segmentation
//! head → sigmoid road map → conv7 → per-token MLP → condition vector `c`.

use super::Builder;
use crate::config::ModelConfig;
use crate::error::Result;
use crate::plan::{Act, BufId, Conv2d, ConvTranspose2d, Extent, Linear, Op};

/// Bottleneck expansion (torchvision's `Bottleneck.expansion`).
const EXPANSION: usize = 4;

pub struct EncoderOut {
    pub ops: Vec<Op>,
    pub bev: BufId,
    pub road_map: BufId,
    pub cond: BufId,
}

/// An activation `[c, h, w]` as the builder passes it along.
#[derive(Clone, Copy)]
struct Fm {
    buf: BufId,
    c: usize,
    h: usize,
    w: usize,
}

struct Enc<'a, 'w> {
    b: &'a mut Builder<'w>,
    ops: Vec<Op>,
}

impl Enc<'_, '_> {
    fn fm(&mut self, name: &str, c: usize, h: usize, w: usize) -> Fm {
        Fm { buf: self.b.buffer(name, c * h * w, Extent::Fixed), c, h, w }
    }

    /// Emits a k×k convolution (pad k/2) whose weights are `(weight, bias)` params.
    #[allow(clippy::too_many_arguments)]
    fn conv(
        &mut self,
        name: &str,
        x: Fm,
        params: (usize, usize),
        cout: usize,
        k: usize,
        stride: usize,
        residual: Option<Fm>,
        act: Act,
    ) -> Fm {
        let (oh, ow) = ((x.h + 2 * (k / 2) - k) / stride + 1, (x.w + 2 * (k / 2) - k) / stride + 1);
        let y = self.fm(name, cout, oh, ow);
        self.ops.push(Op::Conv2d(Conv2d {
            input: x.buf,
            output: y.buf,
            weight: params.0,
            bias: params.1,
            residual: residual.map(|r| r.buf),
            cin: x.c,
            cout,
            h: x.h,
            w: x.w,
            oh,
            ow,
            k,
            stride,
            pad: k / 2,
            act,
        }));
        y
    }

    /// Convolution `name` (no bias) + BatchNorm `bn`, folded.
    #[allow(clippy::too_many_arguments)]
    fn conv_bn(&mut self, name: &str, bn: &str, x: Fm, cout: usize, k: usize, stride: usize, residual: Option<Fm>, act: Act) -> Result<Fm> {
        let p = self.b.conv_bn(name, vec![cout, x.c, k, k], bn)?;
        Ok(self.conv(name, x, p, cout, k, stride, residual, act))
    }

    /// Convolution `name` with its own bias.
    fn conv_biased(&mut self, name: &str, x: Fm, cout: usize, k: usize, stride: usize, act: Act) -> Result<Fm> {
        let p = self.b.with_bias(name, vec![cout, x.c, k, k], cout)?;
        Ok(self.conv(name, x, p, cout, k, stride, None, act))
    }

    /// torchvision-style Bottleneck: 1×1 → 3×3 (stride) → 1×1, plus identity or downsample.
    fn bottleneck(&mut self, p: &str, x: Fm, planes: usize, stride: usize) -> Result<Fm> {
        let out_c = planes * EXPANSION;
        let residual = if stride != 1 || x.c != out_c {
            self.conv_bn(&format!("{p}.downsample.0"), &format!("{p}.downsample.1"), x, out_c, 1, stride, None, Act::None)?
        } else {
            x
        };
        let t = self.conv_bn(&format!("{p}.conv1"), &format!("{p}.bn1"), x, planes, 1, 1, None, Act::Relu)?;
        let t = self.conv_bn(&format!("{p}.conv2"), &format!("{p}.bn2"), t, planes, 3, stride, None, Act::Relu)?;
        self.conv_bn(&format!("{p}.conv3"), &format!("{p}.bn3"), t, out_c, 1, 1, Some(residual), Act::Relu)
    }

    /// `deconv(x) + lateral`, where the transposed conv is k3 s2 p1 with the output padding
    /// that lands exactly on the lateral's size.
    fn deconv_add(&mut self, name: &str, x: Fm, lateral: Fm) -> Result<Fm> {
        let (k, s, pad) = (3, 2, 1);
        let p = self.b.with_bias(name, vec![x.c, lateral.c, k, k], lateral.c)?;
        let y = self.fm(name, lateral.c, lateral.h, lateral.w);
        self.ops.push(Op::ConvTranspose2d(ConvTranspose2d {
            input: x.buf,
            output: y.buf,
            weight: p.0,
            bias: p.1,
            add: Some(lateral.buf),
            cin: x.c,
            cout: lateral.c,
            h: x.h,
            w: x.w,
            oh: lateral.h,
            ow: lateral.w,
            k,
            stride: s,
            pad,
        }));
        Ok(y)
    }

    /// One layer of the per-token MLP (`Conv1d(k=1)` on `[tokens, inp]` rows), BN folded when `bn`.
    #[allow(clippy::too_many_arguments)]
    fn mlp_layer(&mut self, name: &str, bn: Option<&str>, x: BufId, rows: usize, inp: usize, out: usize, last: bool) -> Result<BufId> {
        let w = self.b.tensor(&format!("{name}.weight"), &[out, inp, 1])?;
        let bias = self.b.tensor(&format!("{name}.bias"), &[out])?;
        let (wp, bp) = match bn {
            Some(bn) => self.b.fold_bn(name, w, vec![out, inp], Some(bias), bn)?,
            None => (self.b.param(format!("{name}.weight"), vec![out, inp], w), self.b.param(format!("{name}.bias"), vec![out], bias)),
        };
        let y = self.b.buffer(name, rows * out, Extent::Fixed);
        self.ops.push(Op::Linear(Linear {
            input: x,
            output: y,
            weight: wp,
            bias: bp,
            rows,
            inp,
            out,
            pre_act: Act::None,
            act: if last { Act::None } else { Act::Relu },
            transpose_out: last,
        }));
        Ok(y)
    }
}

/// Emits the encoder ops for one scene.
pub fn build(b: &mut Builder, cfg: &ModelConfig) -> Result<EncoderOut> {
    let e = &cfg.encoder;
    let mut g = Enc { b, ops: Vec::new() };
    let bev = g.fm("bev", e.in_channels, cfg.bev.height, cfg.bev.width);

    // Stem at full resolution. Channels outside the trained modalities are zero inputs, which is
    // the same map as zero weights: zero them here, so both executors see one network.
    let shape = vec![e.stem_channels, e.in_channels, 3, 3];
    let mut w1 = g.b.tensor("backbone.conv1.weight", &shape)?;
    let kept = cfg.modalities.channels();
    for (i, k) in w1.chunks_exact_mut(9).enumerate() {
        if !kept.contains(&(i % e.in_channels)) {
            k.fill(0.0);
        }
    }
    let p = g.b.fold_bn("backbone.conv1", w1, shape, None, "backbone.bn1")?;
    let x = g.conv("backbone.conv1", bev, p, e.stem_channels, 3, 1, None, Act::Relu);
    let mut x = g.conv_bn("backbone.conv2", "backbone.bn2", x, e.stem_channels, 3, 1, None, Act::Relu)?;

    // block2..block5; keep c3, c4, c5 for the top-down path.
    let mut levels = Vec::new();
    for (si, stage) in e.stages.iter().enumerate() {
        for bi in 0..stage.blocks {
            let stride = if bi == 0 { 2 } else { 1 };
            x = g.bottleneck(&format!("backbone.block{}.{bi}", si + 2), x, stage.planes, stride)?;
        }
        levels.push(x);
    }
    let (c3, c4, c5) = (levels[1], levels[2], levels[3]);

    // Top-down fusion; no activation after the sums.
    let [l1, l2, l3] = e.lateral;
    let l5 = g.conv_biased("backbone.latlayer1", c5, l1, 1, 1, Act::None)?;
    let lat4 = g.conv_biased("backbone.latlayer2", c4, l2, 1, 1, Act::None)?;
    let p5 = g.deconv_add("backbone.deconv1", l5, lat4)?;
    let lat3 = g.conv_biased("backbone.latlayer3", c3, l3, 1, 1, Act::None)?;
    let p4 = g.deconv_add("backbone.deconv2", p5, lat3)?;

    // Segmentation head: conv+BN with no activation in between, then the sigmoid road map.
    let mut h = p4;
    for i in 1..=e.header_convs {
        h = g.conv_bn(&format!("header.conv{i}"), &format!("header.bn{i}"), h, l3, 3, 1, None, Act::None)?;
    }
    let road = g.conv_biased("header.road_head", h, 1, 3, 1, Act::Sigmoid)?;
    let tokens = g.conv_biased("header.conv7", road, e.conv7_channels, 3, 2, Act::None)?;

    // Per-token MLP: conv7's [tokens, H·W] rows are the Conv1d's length axis after the transpose.
    let fe = "header.waypoint_predictor.feature_encoder.encoder";
    let rows = e.conv7_channels;
    let mut inp = tokens.h * tokens.w;
    debug_assert_eq!(inp, cfg.mlp_in());
    let mut y = tokens.buf;
    for (i, &out) in e.mlp.iter().enumerate() {
        let last = i + 1 == e.mlp.len();
        let bn = format!("{fe}.{}", 3 * i + 1);
        y = g.mlp_layer(&format!("{fe}.{}", 3 * i), (!last).then_some(bn.as_str()), y, rows, inp, out, last)?;
        inp = out;
    }
    Ok(EncoderOut { ops: g.ops, bev: bev.buf, road_map: road.buf, cond: y })
}
