//! `ModelConfig`: every dimension of the network, and the named presets (`paper`, `compact`).
//!
//! The config travels inside the weights file (`__metadata__["config"]`, JSON), so a checkpoint
//! always carries the shape of the network it belongs to. SPEC.md is the reference for `paper`.

use serde::{Deserialize, Serialize};

use crate::error::Error;

/// The bird's-eye-view raster: grid, metric extent and channel encodings (SPEC §2).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BevConfig {
    /// Rows (H0) of the raster; row 0 is the far front.
    pub height: usize,
    /// Columns (W0) of the raster.
    pub width: usize,
    /// Metres per pixel.
    pub resolution: f64,
    /// Lateral extent `[x_min, x_max)` in metres (ego frame, x right).
    pub x_range: [f64; 2],
    /// Longitudinal extent `[y_min, y_max)` in metres (ego frame, y forward).
    pub y_range: [f64; 2],
    /// Kept ground-relative heights `[z_min, z_max]` in metres.
    pub z_range: [f64; 2],
    /// Points per cell at which the density channel saturates (`ln(n+1)/ln(density_saturation)`).
    pub density_saturation: f64,
    /// Width in metres of the route and history corridors (`int(width / resolution)` pixels).
    pub line_width_m: f64,
}

/// One backbone stage of bottleneck blocks; its first block has stride 2 and a downsample path.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageConfig {
    /// Bottleneck width `p`; the stage outputs `4 p` channels.
    pub planes: usize,
    /// Number of bottleneck blocks.
    pub blocks: usize,
}

/// The conditioning encoder (SPEC §3).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderConfig {
    /// Channels of the BEV raster (intensity, height, density, route, history).
    pub in_channels: usize,
    /// Width of the two stem convolutions.
    pub stem_channels: usize,
    /// block2..block5 of the backbone.
    pub stages: Vec<StageConfig>,
    /// Output widths of latlayer1, latlayer2 (= deconv1 out) and latlayer3 (= deconv2 out).
    pub lateral: [usize; 3],
    /// Number of 3x3 conv+BN layers in the segmentation head.
    pub header_convs: usize,
    /// Output channels of conv7 (it is also the MLP's "token" count).
    pub conv7_channels: usize,
    /// Hidden and output widths of the per-token MLP; the last one times `conv7_channels` is `cond_dim`.
    pub mlp: Vec<usize>,
}

/// The ConditionalUnet1D denoiser (SPEC §4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UnetConfig {
    /// Per-waypoint dimensions of the sample (x, y).
    pub input_dim: usize,
    /// Channel widths of the down path levels.
    pub down_dims: Vec<usize>,
    /// Conv1d kernel size of the Conv1dBlocks.
    pub kernel_size: usize,
    /// GroupNorm groups.
    pub n_groups: usize,
    /// Width of the sinusoidal step embedding.
    pub step_embed_dim: usize,
}

/// The DDPM noise schedule (diffusers `DDPMScheduler`, SPEC §5).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScheduleConfig {
    pub num_train_timesteps: usize,
    /// Only `squaredcos_cap_v2` is implemented.
    pub beta_schedule: String,
    pub clip_sample_range: f32,
}

/// Per-dimension min/max used to map waypoint deltas to `[-1, 1]` (SPEC §6).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrajNorm {
    pub min: [f32; 2],
    pub max: [f32; 2],
}

/// The largest waypoint delta, in metres, a `traj_norm` bound may name: far beyond any vehicle's
/// motion between waypoints (the presets' bounds are 2–3 m), and far below where mapping the
/// sampler's `[-1, 1]` back to metres and summing the deltas could overflow f32.
pub const TRAJ_NORM_MAX_M: f32 = 1000.0;

/// Which BEV channels the network sees: the paper's input-modality ablation (L: LiDAR intensity,
/// height and density; M: the map route; H: the ego's history). The others are zero, in
/// training as in inference; the model builder zeroes their stem weights, which is the same map.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Modalities {
    #[default]
    LMH,
    LM,
    L,
}

impl Modalities {
    /// The BEV channels (SPEC §2 order) this set keeps.
    pub fn channels(self) -> &'static [usize] {
        match self {
            Modalities::LMH => &[0, 1, 2, 3, 4],
            Modalities::LM => &[0, 1, 2, 3],
            Modalities::L => &[0, 1, 2],
        }
    }

    pub fn is_all(&self) -> bool {
        *self == Modalities::LMH
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Modalities::LMH => "LMH",
            Modalities::LM => "LM",
            Modalities::L => "L",
        }
    }
}

impl std::str::FromStr for Modalities {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "LMH" => Ok(Modalities::LMH),
            "LM" => Ok(Modalities::LM),
            "L" => Ok(Modalities::L),
            other => Err(format!("expected LMH, LM or L, got `{other}`")),
        }
    }
}

/// The MTP baseline (Cui et al., ICRA 2019) in place of the denoiser: on the same encoder,
/// `h = mish(W₁ c + b₁)`, M trajectories `[M, 2, T]` (normalised deltas) and M mode logits from `h`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MtpConfig {
    pub modes: usize,
    pub hidden: usize,
}

/// Every dimension of the network. Two presets share the topology: [`ModelConfig::paper`], [`ModelConfig::compact`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Preset name the config was derived from (informational).
    pub name: String,
    pub bev: BevConfig,
    pub encoder: EncoderConfig,
    pub unet: UnetConfig,
    /// Waypoints per trajectory (the denoiser's time axis).
    pub waypoints: usize,
    pub schedule: ScheduleConfig,
    pub traj_norm: TrajNorm,
    /// Input channels the network was trained on (default: all).
    #[serde(default, skip_serializing_if = "Modalities::is_all")]
    pub modalities: Modalities,
    /// When set, the network is the MTP baseline: the encoder plus an MTP head; `unet` and
    /// `schedule` are not used.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mtp: Option<MtpConfig>,
}

/// Upper bounds on a config's sizes, checked by [`ModelConfig::validate`]: far beyond any
/// TopoDiffuser network (the paper's sizes are in the comments), and small enough that the
/// products the model builder and the executors form from them (a feature map's floats, a
/// weight's, K rows of a buffer) stay far inside `usize`, and that no encoder feature map
/// exceeds [`limits::MAP_FLOATS`]: a corrupt or hostile config is refused by name instead of
/// wrapping around or aborting on an allocation of tens of gigabytes.
pub mod limits {
    /// Rows or columns of the BEV raster (paper: 300 × 400).
    pub const BEV_SIDE: usize = 8192;
    /// Pixels of the BEV raster, H × W (paper: 120,000).
    pub const BEV_PIXELS: usize = 1 << 22;
    /// Any channel width: stem, `4 × planes`, lateral, conv7, MLP, U-Net, step embedding, MTP
    /// hidden (paper: at most 384).
    pub const WIDTH: usize = 4096;
    /// Layers in a list: blocks per stage, header convs, MLP layers, U-Net levels (paper: 6).
    pub const DEPTH: usize = 64;
    /// Waypoints per trajectory (paper: 8).
    pub const WAYPOINTS: usize = 1024;
    /// The U-Net's Conv1d kernel size (paper: 3).
    pub const KERNEL: usize = 31;
    /// Modes of the MTP baseline (the shipped one: 5).
    pub const MODES: usize = 1024;
    /// Floats of one encoder feature map, pixels × channels at its level, 1 GiB (paper: the
    /// stem's 300 × 400 × 32 = 3.84 M).
    pub const MAP_FLOATS: usize = 1 << 28;
}

/// Spatial size after a stride-2, pad-1, kernel-3 (or 1x1 stride-2) convolution: rounds up.
pub fn halve(n: usize) -> usize {
    n.div_ceil(2)
}

impl ModelConfig {
    /// The network exactly as SPEC.md describes it (300x400 at 0.16 m).
    pub fn paper() -> Self {
        ModelConfig {
            name: "paper".into(),
            bev: BevConfig {
                height: 300,
                width: 400,
                resolution: 0.16,
                x_range: [-32.0, 32.0],
                y_range: [-16.0, 32.0],
                z_range: [-2.5, 3.5],
                density_saturation: 64.0,
                line_width_m: 2.0,
            },
            encoder: EncoderConfig {
                in_channels: 5,
                stem_channels: 32,
                stages: vec![
                    StageConfig { planes: 24, blocks: 3 },
                    StageConfig { planes: 48, blocks: 6 },
                    StageConfig { planes: 64, blocks: 6 },
                    StageConfig { planes: 96, blocks: 3 },
                ],
                lateral: [196, 128, 96],
                header_convs: 4,
                conv7_channels: 8,
                mlp: vec![256, 128, 64],
            },
            unet: UnetConfig { input_dim: 2, down_dims: vec![64, 128, 256], kernel_size: 3, n_groups: 8, step_embed_dim: 256 },
            waypoints: 8,
            schedule: ScheduleConfig { num_train_timesteps: 100, beta_schedule: "squaredcos_cap_v2".into(), clip_sample_range: 1.0 },
            traj_norm: TrajNorm { min: [-2.6, -3.1], max: [2.0, 3.1] },
            modalities: Modalities::LMH,
            mtp: None,
        }
    }

    /// The same topology sized for training on two CPU cores: 0.32 m/px over the same extent
    /// (150x200) and narrow, shallow stages. See docs/PRESETS.md for the FLOP budget.
    pub fn compact() -> Self {
        let mut c = Self::paper();
        c.name = "compact".into();
        c.bev.height = 150;
        c.bev.width = 200;
        c.bev.resolution = 0.32;
        c.encoder.stem_channels = 16;
        c.encoder.stages = vec![
            StageConfig { planes: 8, blocks: 1 },
            StageConfig { planes: 16, blocks: 2 },
            StageConfig { planes: 24, blocks: 2 },
            StageConfig { planes: 32, blocks: 1 },
        ];
        c.encoder.lateral = [64, 48, 32];
        c.encoder.header_convs = 2;
        c.encoder.mlp = vec![128, 64, 64];
        c
    }

    /// A named preset: `paper` or `compact`.
    pub fn preset(name: &str) -> Result<Self, Error> {
        match name {
            "paper" => Ok(Self::paper()),
            "compact" => Ok(Self::compact()),
            other => Err(Error::arg("preset", format!("expected `paper` or `compact`, got `{other}`"))),
        }
    }

    /// Parses the JSON stored in a weights file's metadata and validates it. A field of the
    /// wrong type, a missing one or one the config does not have is refused, naming it.
    pub fn from_json(json: &str) -> Result<Self, Error> {
        let cfg: ModelConfig = serde_path_to_error::deserialize(&mut serde_json::Deserializer::from_str(json)).map_err(|e| {
            let field = e.path().to_string();
            let inner = e.into_inner();
            if !inner.is_data() || field == "." {
                return Error::Config(format!("not a valid ModelConfig: {inner}"));
            }
            // serde_json's message ends in the position; the field names the place better.
            let what = inner.to_string();
            let what = what.split(" at line ").next().unwrap_or(&what).to_string();
            Error::Config(format!("config field `{field}`: {what}"))
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("ModelConfig serialises")
    }

    /// Spatial size (H, W) of each backbone level: c1 (stem), then one per stage.
    pub fn level_sizes(&self) -> Vec<(usize, usize)> {
        let mut sizes = vec![(self.bev.height, self.bev.width)];
        for _ in &self.encoder.stages {
            let (h, w) = *sizes.last().unwrap();
            sizes.push((halve(h), halve(w)));
        }
        sizes
    }

    /// (H1, W1): the road map's grid, which is c3's (the level the top-down path ends at).
    pub fn road_size(&self) -> (usize, usize) {
        self.level_sizes()[2]
    }

    /// Tokens per conv7 channel, i.e. the MLP's input width (H1/2 * W1/2 rounded up).
    pub fn mlp_in(&self) -> usize {
        let (h, w) = self.road_size();
        halve(h) * halve(w)
    }

    /// Width of the condition vector `c`.
    pub fn cond_dim(&self) -> usize {
        self.encoder.mlp.last().copied().unwrap_or(0) * self.encoder.conv7_channels
    }

    /// Checks the invariants the model builder relies on; the message names the field.
    pub fn validate(&self) -> Result<(), Error> {
        let bad = |field: &str, want: &str| Err(Error::Config(format!("config field `{field}`: expected {want}")));
        let e = &self.encoder;
        let u = &self.unet;
        self.check_limits()?;
        if self.bev.height == 0 || self.bev.width == 0 {
            return bad("bev.height/width", "positive sizes");
        }
        let b = &self.bev;
        if !b.resolution.is_finite() || b.resolution <= 0.0 {
            return bad("bev.resolution", "a positive number of metres per pixel");
        }
        for (field, [lo, hi]) in [("bev.x_range", b.x_range), ("bev.y_range", b.y_range), ("bev.z_range", b.z_range)] {
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return bad(field, "[min, max] in metres with min < max");
            }
        }
        // The raster covers its extent exactly: a pixel is `resolution` metres on each axis.
        for (field, [lo, hi], cells, axis) in [("bev.width", b.x_range, b.width, "x_range"), ("bev.height", b.y_range, b.height, "y_range")]
        {
            let fit = (hi - lo) / b.resolution;
            if (fit - cells as f64).abs() > 1e-6 * fit.max(1.0) {
                return bad(
                    field,
                    &format!(
                        "bev.{axis} / bev.resolution = ({hi} - {lo}) / {} = {fit} pixels, got {cells} (the raster must cover its extent at its resolution)",
                        b.resolution
                    ),
                );
            }
        }
        if !b.density_saturation.is_finite() || b.density_saturation <= 1.0 {
            return bad("bev.density_saturation", "a point count > 1 (the density channel is ln(n + 1) / ln(saturation))");
        }
        let longest = b.height.max(b.width) as f64 * b.resolution;
        if !b.line_width_m.is_finite() || b.line_width_m < b.resolution || b.line_width_m > longest {
            return bad(
                "bev.line_width_m",
                &format!("a corridor width in metres from one pixel ({} m) to the grid's extent ({longest} m)", b.resolution),
            );
        }
        if e.in_channels != 5 {
            return bad("encoder.in_channels", "5 (intensity, height, density, route, history)");
        }
        if e.stages.len() != 4 || e.stages.iter().any(|s| s.planes == 0 || s.blocks == 0) {
            return bad("encoder.stages", "4 stages with planes > 0 and blocks > 0");
        }
        if e.lateral.contains(&0) || e.stem_channels == 0 || e.conv7_channels == 0 {
            return bad("encoder.lateral/stem_channels/conv7_channels", "positive widths");
        }
        if e.mlp.is_empty() || e.mlp.contains(&0) {
            return bad("encoder.mlp", "a non-empty list of positive widths");
        }
        // The transposed convs must be able to reach the lateral sizes with output_padding in {0, 1}.
        let lv = self.level_sizes();
        for (from, to) in [(lv[4], lv[3]), (lv[3], lv[2])] {
            for (a, b) in [(from.0, to.0), (from.1, to.1)] {
                let base = 2 * a - 1;
                if b < base || b > base + 1 {
                    return bad("bev.height/width", "a grid whose levels halve cleanly (deconv output_padding 0 or 1)");
                }
            }
        }
        if u.down_dims.len() < 2 || u.down_dims.contains(&0) {
            return bad("unet.down_dims", "at least two positive widths");
        }
        if u.kernel_size % 2 != 1 {
            return bad("unet.kernel_size", "an odd kernel size");
        }
        if u.n_groups == 0 || u.down_dims.iter().any(|d| d % u.n_groups != 0) {
            return bad("unet.n_groups", "a divisor of every down_dims width");
        }
        if u.step_embed_dim < 4 || !u.step_embed_dim.is_multiple_of(2) {
            return bad("unet.step_embed_dim", "an even width >= 4");
        }
        if u.input_dim != 2 {
            return bad("unet.input_dim", "2 (x, y)");
        }
        let levels_down = u.down_dims.len() - 1;
        if self.waypoints == 0 || !self.waypoints.is_multiple_of(1 << levels_down) {
            return bad("waypoints", "a multiple of 2^(len(down_dims)-1)");
        }
        if self.schedule.beta_schedule != "squaredcos_cap_v2" {
            return bad("schedule.beta_schedule", "\"squaredcos_cap_v2\"");
        }
        if self.schedule.num_train_timesteps == 0 || self.schedule.num_train_timesteps > 1000 {
            return bad("schedule.num_train_timesteps", "1..=1000");
        }
        if !self.schedule.clip_sample_range.is_finite() || self.schedule.clip_sample_range <= 0.0 {
            return bad("schedule.clip_sample_range", "a positive number");
        }
        for d in 0..2 {
            let (lo, hi) = (self.traj_norm.min[d], self.traj_norm.max[d]);
            let metres = |v: f32| v.is_finite() && v.abs() <= TRAJ_NORM_MAX_M;
            if !(metres(lo) && metres(hi) && lo < hi) {
                return bad("traj_norm", &format!("max > min in both dimensions, in metres within ±{TRAJ_NORM_MAX_M}"));
            }
        }
        if let Some(m) = &self.mtp {
            if m.modes == 0 || m.hidden == 0 {
                return bad("mtp", "modes >= 1 and hidden >= 1");
            }
        }
        Ok(())
    }

    /// The sizes against [`limits`], first of all checks: everything after may multiply them.
    fn check_limits(&self) -> Result<(), Error> {
        let over = |field: &str, got: usize, most: usize| {
            Err(Error::Config(format!("config field `{field}`: expected at most {most}, got {got} (config::limits)")))
        };
        let (b, e, u) = (&self.bev, &self.encoder, &self.unet);
        for (field, got) in [("bev.height", b.height), ("bev.width", b.width)] {
            if got > limits::BEV_SIDE {
                return over(field, got, limits::BEV_SIDE);
            }
        }
        if b.height * b.width > limits::BEV_PIXELS {
            return over("bev.height × bev.width", b.height * b.width, limits::BEV_PIXELS);
        }
        let mut widths: Vec<(String, usize)> = vec![("encoder.stem_channels".into(), e.stem_channels)];
        widths.extend(e.stages.iter().enumerate().map(|(i, s)| (format!("encoder.stages[{i}].planes × 4"), s.planes.saturating_mul(4))));
        widths.extend(e.lateral.iter().enumerate().map(|(i, &w)| (format!("encoder.lateral[{i}]"), w)));
        widths.push(("encoder.conv7_channels".into(), e.conv7_channels));
        widths.extend(e.mlp.iter().enumerate().map(|(i, &w)| (format!("encoder.mlp[{i}]"), w)));
        widths.extend(u.down_dims.iter().enumerate().map(|(i, &w)| (format!("unet.down_dims[{i}]"), w)));
        widths.push(("unet.step_embed_dim".into(), u.step_embed_dim));
        widths.push(("unet.n_groups".into(), u.n_groups));
        if let Some(m) = &self.mtp {
            widths.push(("mtp.hidden".into(), m.hidden));
        }
        for (field, got) in widths {
            if got > limits::WIDTH {
                return over(&field, got, limits::WIDTH);
            }
        }
        let mut depths: Vec<(String, usize)> = vec![
            ("encoder.stages (stages)".into(), e.stages.len()),
            ("encoder.header_convs".into(), e.header_convs),
            ("encoder.mlp (layers)".into(), e.mlp.len()),
            ("unet.down_dims (levels)".into(), u.down_dims.len()),
        ];
        depths.extend(e.stages.iter().enumerate().map(|(i, s)| (format!("encoder.stages[{i}].blocks"), s.blocks)));
        for (field, got) in depths {
            if got > limits::DEPTH {
                return over(&field, got, limits::DEPTH);
            }
        }
        if self.waypoints > limits::WAYPOINTS {
            return over("waypoints", self.waypoints, limits::WAYPOINTS);
        }
        if u.kernel_size > limits::KERNEL {
            return over("unet.kernel_size", u.kernel_size, limits::KERNEL);
        }
        if let Some(m) = self.mtp.as_ref().filter(|m| m.modes > limits::MODES) {
            return over("mtp.modes", m.modes, limits::MODES);
        }
        // Each backbone level's map (the stem's, then each stage's 4 × planes), and the lateral
        // and header maps at the largest level they reach (c3's): every size is bounded above,
        // so these products cannot overflow.
        if e.stages.len() == 4 {
            let lv = self.level_sizes();
            let lateral = e.lateral.iter().copied().max().unwrap_or(0);
            let maps = [("encoder.stem_channels", lv[0], e.stem_channels), ("encoder.lateral", lv[2], lateral)]
                .into_iter()
                .chain(e.stages.iter().zip(&lv[1..]).map(|(s, &hw)| ("encoder.stages[].planes", hw, 4 * s.planes)));
            for (field, (h, w), c) in maps {
                if h * w * c > limits::MAP_FLOATS {
                    let what = format!("a feature map of at most {} floats, got {h} × {w} × {c} (config::limits)", limits::MAP_FLOATS);
                    return Err(Error::Config(format!("config field `{field}` at a {}×{} grid: expected {what}", b.height, b.width)));
                }
            }
        }
        Ok(())
    }
}
