"""TopoDiffuser in PyTorch: the reference network of SPEC.md, built from a ModelConfig dict.

The config is the JSON schema of src/config.rs (`ModelConfig`), e.g. `json.loads(meta["config"])`.
Module attribute names are chosen so that, for the paper preset, `model.state_dict()` has exactly
the upstream keys and shapes of shared/spec/upstream_state_dict.tsv, in the same order
(`check_upstream_names()` verifies it).

    backbone   stem (conv1, conv2, bn1, bn2), block2..block5 (bottlenecks), latlayer1..3, deconv1..2
    header     conv1..N + bn1..N (no activation), road_head (-> sigmoid), conv7,
               waypoint_predictor.noise_pred_net   (Diffusion Policy's ConditionalUnet1D)
               waypoint_predictor.feature_encoder.encoder  (per-token MLP as 1x1 Conv1d)

Entry points: `TopoDiffuser(cfg)`, `.encode(bev)`, `.denoise(x, t, c)`, `.sample(...)`,
`make_scheduler(cfg)`, `decode_traj(cfg, x0)`, `encode_traj(cfg, waypoints)`,
`q_sample(...)` / `TopoDiffuser.training_loss(...)` for the trainer.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

# ----------------------------------------------------------------------------------------------
# ModelConfig (same JSON schema and field order as src/config.rs)
# ----------------------------------------------------------------------------------------------

PAPER_CONFIG = {
    "name": "paper",
    "bev": {
        "height": 300,
        "width": 400,
        "resolution": 0.16,
        "x_range": [-32.0, 32.0],
        "y_range": [-16.0, 32.0],
        "z_range": [-2.5, 3.5],
        "density_saturation": 64.0,
        "line_width_m": 2.0,
    },
    "encoder": {
        "in_channels": 5,
        "stem_channels": 32,
        "stages": [
            {"planes": 24, "blocks": 3},
            {"planes": 48, "blocks": 6},
            {"planes": 64, "blocks": 6},
            {"planes": 96, "blocks": 3},
        ],
        "lateral": [196, 128, 96],
        "header_convs": 4,
        "conv7_channels": 8,
        "mlp": [256, 128, 64],
    },
    "unet": {"input_dim": 2, "down_dims": [64, 128, 256], "kernel_size": 3, "n_groups": 8, "step_embed_dim": 256},
    "waypoints": 8,
    "schedule": {"num_train_timesteps": 100, "beta_schedule": "squaredcos_cap_v2", "clip_sample_range": 1.0},
    "traj_norm": {"min": [-2.6, -3.1], "max": [2.0, 3.1]},
}


def paper_config() -> dict:
    return copy.deepcopy(PAPER_CONFIG)


def compact_config() -> dict:
    c = paper_config()
    c["name"] = "compact"
    c["bev"].update(height=150, width=200, resolution=0.32)
    c["encoder"].update(
        stem_channels=16,
        stages=[{"planes": 8, "blocks": 1}, {"planes": 16, "blocks": 2}, {"planes": 24, "blocks": 2}, {"planes": 32, "blocks": 1}],
        lateral=[64, 48, 32],
        header_convs=2,
        mlp=[128, 64, 64],
    )
    return c


def load_config(src) -> dict:
    """A config from a dict, a JSON string, a preset name (`paper`, `compact`) or a .json path."""
    if isinstance(src, dict):
        cfg = copy.deepcopy(src)
    elif src == "paper":
        cfg = paper_config()
    elif src == "compact":
        cfg = compact_config()
    elif isinstance(src, (str, Path)) and str(src).lstrip().startswith("{"):
        cfg = json.loads(str(src))
    else:
        cfg = json.loads(Path(src).read_text())
    validate_config(cfg)
    return cfg


def config_json(cfg: dict) -> str:
    """Compact JSON in the field order of src/config.rs (what serde_json writes for the presets)."""
    return json.dumps(cfg, separators=(",", ":"))


def halve(n: int) -> int:
    return (n + 1) // 2


def level_sizes(cfg: dict) -> list[tuple[int, int]]:
    sizes = [(cfg["bev"]["height"], cfg["bev"]["width"])]
    for _ in cfg["encoder"]["stages"]:
        h, w = sizes[-1]
        sizes.append((halve(h), halve(w)))
    return sizes


def road_size(cfg: dict) -> tuple[int, int]:
    return level_sizes(cfg)[2]


def mlp_in(cfg: dict) -> int:
    h, w = road_size(cfg)
    return halve(h) * halve(w)


def cond_dim(cfg: dict) -> int:
    return cfg["encoder"]["mlp"][-1] * cfg["encoder"]["conv7_channels"]


# BEV channels each input-modality set sees (L: LiDAR intensity/height/density, M: map route,
# H: history); the others are zero in training and evaluation.
MODALITIES = {"LMH": [0, 1, 2, 3, 4], "LM": [0, 1, 2, 3], "L": [0, 1, 2]}


# src/config.rs TRAJ_NORM_MAX_M: the largest waypoint delta a traj_norm bound may name.
TRAJ_NORM_MAX_M = 1000.0


def validate_config(cfg: dict) -> None:
    """The rules of src/config.rs `ModelConfig::validate`; raises ValueError naming the field."""

    def bad(field, want):
        raise ValueError(f"config field `{field}`: expected {want}")

    b, e, u = cfg["bev"], cfg["encoder"], cfg["unet"]
    for sect, keys in {
        "": ["name", "bev", "encoder", "unet", "waypoints", "schedule", "traj_norm"],
        "bev": ["height", "width", "resolution", "x_range", "y_range", "z_range", "density_saturation", "line_width_m"],
        "encoder": ["in_channels", "stem_channels", "stages", "lateral", "header_convs", "conv7_channels", "mlp"],
        "unet": ["input_dim", "down_dims", "kernel_size", "n_groups", "step_embed_dim"],
        "schedule": ["num_train_timesteps", "beta_schedule", "clip_sample_range"],
        "traj_norm": ["min", "max"],
    }.items():
        d = cfg[sect] if sect else cfg
        missing = [k for k in keys if k not in d]
        if missing:
            bad(f"{sect}.{missing[0]}" if sect else missing[0], "present")
    ints = [b["height"], b["width"], e["in_channels"], e["stem_channels"], e["header_convs"], e["conv7_channels"],
            u["input_dim"], u["kernel_size"], u["n_groups"], u["step_embed_dim"], cfg["waypoints"],
            cfg["schedule"]["num_train_timesteps"], *e["lateral"], *e["mlp"], *u["down_dims"],
            *[s["planes"] for s in e["stages"]], *[s["blocks"] for s in e["stages"]]]
    if any(not isinstance(v, int) or isinstance(v, bool) or v < 0 for v in ints):
        bad("(integer field)", "non-negative integers (serde reads usize)")
    # serde's deny_unknown_fields: a key the config does not have (a typo) is refused by name.
    known = {
        "": {"name", "bev", "encoder", "unet", "waypoints", "schedule", "traj_norm", "modalities", "mtp"},
        "bev": {"height", "width", "resolution", "x_range", "y_range", "z_range", "density_saturation", "line_width_m"},
        "encoder": {"in_channels", "stem_channels", "stages", "lateral", "header_convs", "conv7_channels", "mlp"},
        "unet": {"input_dim", "down_dims", "kernel_size", "n_groups", "step_embed_dim"},
        "schedule": {"num_train_timesteps", "beta_schedule", "clip_sample_range"},
        "traj_norm": {"min", "max"},
        "mtp": {"modes", "hidden"},
    }
    for sect, keys in known.items():
        d = cfg.get(sect) if sect else cfg
        for k in sorted(set(d or {}) - keys):
            bad(f"{sect}.{k}" if sect else k, "one of the config's fields, got an unknown one")
    for i, s in enumerate(e["stages"]):
        for k in sorted(set(s) - {"planes", "blocks"}):
            bad(f"encoder.stages[{i}].{k}", "one of the config's fields, got an unknown one")
    # config::limits in src/config.rs, the sizes a config may name.
    mtp = cfg.get("mtp") or {}
    for field, got, most in [("bev.height", b["height"], 8192), ("bev.width", b["width"], 8192),
                             ("bev.height × bev.width", b["height"] * b["width"], 1 << 22),
                             ("waypoints", cfg["waypoints"], 1024), ("unet.kernel_size", u["kernel_size"], 31),
                             ("encoder.stem_channels", e["stem_channels"], 4096),
                             ("encoder.conv7_channels", e["conv7_channels"], 4096),
                             ("unet.step_embed_dim", u["step_embed_dim"], 4096), ("unet.n_groups", u["n_groups"], 4096),
                             *[(f"encoder.lateral[{i}]", w, 4096) for i, w in enumerate(e["lateral"])],
                             *[(f"encoder.mlp[{i}]", w, 4096) for i, w in enumerate(e["mlp"])],
                             *[(f"unet.down_dims[{i}]", w, 4096) for i, w in enumerate(u["down_dims"])],
                             *[(f"encoder.stages[{i}].planes × 4", 4 * s["planes"], 4096) for i, s in enumerate(e["stages"])],
                             *[(f"encoder.stages[{i}].blocks", s["blocks"], 64) for i, s in enumerate(e["stages"])],
                             ("encoder.stages (stages)", len(e["stages"]), 64), ("encoder.header_convs", e["header_convs"], 64),
                             ("encoder.mlp (layers)", len(e["mlp"]), 64), ("unet.down_dims (levels)", len(u["down_dims"]), 64),
                             ("mtp.hidden", mtp.get("hidden", 0), 4096), ("mtp.modes", mtp.get("modes", 0), 1024)]:
        if got > most:
            bad(field, f"at most {most}, got {got} (config::limits)")
    if len(e["stages"]) == 4:
        lv = level_sizes(cfg)
        maps = [("encoder.stem_channels", lv[0], e["stem_channels"]), ("encoder.lateral", lv[2], max(e["lateral"]))]
        maps += [("encoder.stages[].planes", hw, 4 * s["planes"]) for s, hw in zip(e["stages"], lv[1:])]
        for field, (h, w), c in maps:
            if h * w * c > 1 << 28:
                raise ValueError(f"config field `{field}` at a {b['height']}×{b['width']} grid: expected a feature map of at "
                                 f"most {1 << 28} floats, got {h} × {w} × {c} (config::limits)")
    if b["height"] == 0 or b["width"] == 0:
        bad("bev.height/width", "positive sizes")
    finite = lambda v: isinstance(v, (int, float)) and math.isfinite(v)
    if not (finite(b["resolution"]) and b["resolution"] > 0):
        bad("bev.resolution", "a positive number of metres per pixel")
    for field in ["x_range", "y_range", "z_range"]:
        lo, hi = b[field]
        if not (finite(lo) and finite(hi) and lo < hi):
            bad(f"bev.{field}", "[min, max] in metres with min < max")
    for field, (lo, hi), cells, axis in [("bev.width", b["x_range"], b["width"], "x_range"),
                                         ("bev.height", b["y_range"], b["height"], "y_range")]:
        fit = (hi - lo) / b["resolution"]
        if abs(fit - cells) > 1e-6 * max(fit, 1.0):
            bad(field, f"bev.{axis} / bev.resolution = ({hi} - {lo}) / {b['resolution']} = {fit} pixels, got {cells} "
                       "(the raster must cover its extent at its resolution)")
    if not (finite(b["density_saturation"]) and b["density_saturation"] > 1):
        bad("bev.density_saturation", "a point count > 1 (the density channel is ln(n + 1) / ln(saturation))")
    longest = max(b["height"], b["width"]) * b["resolution"]
    if not (finite(b["line_width_m"]) and b["resolution"] <= b["line_width_m"] <= longest):
        bad("bev.line_width_m", f"a corridor width in metres from one pixel ({b['resolution']} m) to the grid's extent ({longest} m)")
    if e["in_channels"] != 5:
        bad("encoder.in_channels", "5 (intensity, height, density, route, history)")
    if len(e["stages"]) != 4 or any(s["planes"] == 0 or s["blocks"] == 0 for s in e["stages"]):
        bad("encoder.stages", "4 stages with planes > 0 and blocks > 0")
    if len(e["lateral"]) != 3 or 0 in e["lateral"] or e["stem_channels"] == 0 or e["conv7_channels"] == 0:
        bad("encoder.lateral/stem_channels/conv7_channels", "positive widths")
    if not e["mlp"] or 0 in e["mlp"]:
        bad("encoder.mlp", "a non-empty list of positive widths")
    lv = level_sizes(cfg)
    for frm, to in [(lv[4], lv[3]), (lv[3], lv[2])]:
        for a, t in [(frm[0], to[0]), (frm[1], to[1])]:
            base = 2 * a - 1
            if t < base or t > base + 1:
                bad("bev.height/width", "a grid whose levels halve cleanly (deconv output_padding 0 or 1)")
    if len(u["down_dims"]) < 2 or 0 in u["down_dims"]:
        bad("unet.down_dims", "at least two positive widths")
    if u["kernel_size"] % 2 != 1:
        bad("unet.kernel_size", "an odd kernel size")
    if u["n_groups"] == 0 or any(d % u["n_groups"] for d in u["down_dims"]):
        bad("unet.n_groups", "a divisor of every down_dims width")
    if u["step_embed_dim"] < 4 or u["step_embed_dim"] % 2:
        bad("unet.step_embed_dim", "an even width >= 4")
    if u["input_dim"] != 2:
        bad("unet.input_dim", "2 (x, y)")
    if cfg["waypoints"] == 0 or cfg["waypoints"] % (1 << (len(u["down_dims"]) - 1)):
        bad("waypoints", "a multiple of 2^(len(down_dims)-1)")
    s = cfg["schedule"]
    if s["beta_schedule"] != "squaredcos_cap_v2":
        bad("schedule.beta_schedule", '"squaredcos_cap_v2"')
    if not 0 < s["num_train_timesteps"] <= 1000:
        bad("schedule.num_train_timesteps", "1..=1000")
    if not (finite(s["clip_sample_range"]) and s["clip_sample_range"] > 0):
        bad("schedule.clip_sample_range", "a positive number")
    for d in range(2):
        lo, hi = cfg["traj_norm"]["min"][d], cfg["traj_norm"]["max"][d]
        if not (finite(lo) and finite(hi) and abs(lo) <= TRAJ_NORM_MAX_M and abs(hi) <= TRAJ_NORM_MAX_M and lo < hi):
            bad("traj_norm", f"max > min in both dimensions, in metres within ±{TRAJ_NORM_MAX_M:g}")
    if cfg.get("modalities", "LMH") not in MODALITIES:
        bad("modalities", "one of " + ", ".join(MODALITIES))
    if "mtp" in cfg:
        m = cfg["mtp"]
        if set(m) != {"modes", "hidden"} or any(not isinstance(m[k], int) or isinstance(m[k], bool) or m[k] < 1 for k in m):
            bad("mtp", "{\"modes\": M >= 1, \"hidden\": H >= 1}")


def deconv_output_padding(frm: tuple[int, int], to: tuple[int, int]) -> tuple[int, int]:
    """output_padding of a k3 s2 p1 ConvTranspose2d taking `frm` to `to` (out = 2*in - 1 + op)."""
    op = tuple(t - (2 * f - 1) for f, t in zip(frm, to))
    if any(o not in (0, 1) for o in op):
        raise ValueError(f"deconv from {frm} cannot reach {to} with output_padding 0/1")
    return op


# ----------------------------------------------------------------------------------------------
# Conditioning encoder: backbone + segmentation header (SPEC §3)
# ----------------------------------------------------------------------------------------------


class Bottleneck(nn.Module):
    """torchvision-style bottleneck (expansion 4), stride on the 3x3, 1x1-stride downsample."""

    expansion = 4

    def __init__(self, in_planes: int, planes: int, stride: int = 1):
        super().__init__()
        out = planes * self.expansion
        self.conv1 = nn.Conv2d(in_planes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, out, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out)
        self.downsample = None
        if stride != 1 or in_planes != out:
            self.downsample = nn.Sequential(nn.Conv2d(in_planes, out, 1, stride=stride, bias=False), nn.BatchNorm2d(out))

    def forward(self, x):
        y = F.relu(self.bn1(self.conv1(x)))
        y = F.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        res = x if self.downsample is None else self.downsample(x)
        return F.relu(y + res)


class Backbone(nn.Module):
    def __init__(self, cfg: dict):
        super().__init__()
        e = cfg["encoder"]
        stem = e["stem_channels"]
        self.conv1 = nn.Conv2d(e["in_channels"], stem, 3, padding=1, bias=False)
        self.conv2 = nn.Conv2d(stem, stem, 3, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(stem)
        self.bn2 = nn.BatchNorm2d(stem)
        in_planes = stem
        widths = []
        for i, st in enumerate(e["stages"]):
            blocks = []
            for j in range(st["blocks"]):
                blocks.append(Bottleneck(in_planes, st["planes"], stride=2 if j == 0 else 1))
                in_planes = st["planes"] * Bottleneck.expansion
            setattr(self, f"block{i + 2}", nn.Sequential(*blocks))
            widths.append(in_planes)
        c3, c4, c5 = widths[1], widths[2], widths[3]
        l1, l2, l3 = e["lateral"]
        lv = level_sizes(cfg)
        self.latlayer1 = nn.Conv2d(c5, l1, 1)
        self.latlayer2 = nn.Conv2d(c4, l2, 1)
        self.latlayer3 = nn.Conv2d(c3, l3, 1)
        self.deconv1 = nn.ConvTranspose2d(l1, l2, 3, stride=2, padding=1, output_padding=deconv_output_padding(lv[4], lv[3]))
        self.deconv2 = nn.ConvTranspose2d(l2, l3, 3, stride=2, padding=1, output_padding=deconv_output_padding(lv[3], lv[2]))

    def forward(self, x):
        x = F.relu(self.bn1(self.conv1(x)))
        c1 = F.relu(self.bn2(self.conv2(x)))
        c2 = self.block2(c1)
        c3 = self.block3(c2)
        c4 = self.block4(c3)
        c5 = self.block5(c4)
        l5 = self.latlayer1(c5)
        p5 = self.latlayer2(c4) + self.deconv1(l5)
        p4 = self.latlayer3(c3) + self.deconv2(p5)
        return p4


class FeatureEncoder(nn.Module):
    """Per-token MLP as 1x1 Conv1d over the mlp_in 'channels' (H*W of conv7's map)."""

    def __init__(self, in_dim: int, widths: list[int]):
        super().__init__()
        layers: list[nn.Module] = []
        d = in_dim
        for i, w in enumerate(widths):
            layers.append(nn.Conv1d(d, w, 1))
            if i < len(widths) - 1:
                layers += [nn.BatchNorm1d(w), nn.ReLU()]
            d = w
        self.encoder = nn.Sequential(*layers)

    def forward(self, x):  # [B, mlp_in, conv7_ch] -> [B, mlp[-1], conv7_ch]
        return self.encoder(x)


# ----------------------------------------------------------------------------------------------
# Denoiser: Diffusion Policy's ConditionalUnet1D (SPEC §4), written from its documented structure
# ----------------------------------------------------------------------------------------------


class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim
        self.compute_dtype = None  # None: float32 as in Diffusion Policy; float64 for reference runs

    def forward(self, t):  # t: [B] (integer) -> [B, dim] float32
        half = self.dim // 2
        scale = math.log(10000) / (half - 1)
        freqs = torch.exp(torch.arange(half, device=t.device, dtype=self.compute_dtype) * -scale)
        arg = t[:, None] * freqs[None, :]
        return torch.cat((arg.sin(), arg.cos()), dim=-1)


class Rearrange(nn.Module):
    """einops' Rearrange('batch t -> batch t 1') (parameter-free; keeps cond_encoder indices 0,1,2)."""

    def forward(self, x):
        return x.unsqueeze(-1)


class Conv1dBlock(nn.Module):
    def __init__(self, inp: int, out: int, kernel_size: int, n_groups: int = 8):
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(inp, out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, out),
            nn.Mish(),
        )

    def forward(self, x):
        return self.block(x)


class Downsample1d(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.conv = nn.Conv1d(dim, dim, 3, 2, 1)

    def forward(self, x):
        return self.conv(x)


class Upsample1d(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.conv = nn.ConvTranspose1d(dim, dim, 4, 2, 1)

    def forward(self, x):
        return self.conv(x)


class ConditionalResidualBlock1D(nn.Module):
    def __init__(self, cin: int, cout: int, cond: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.blocks = nn.ModuleList([Conv1dBlock(cin, cout, kernel_size, n_groups), Conv1dBlock(cout, cout, kernel_size, n_groups)])
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond, cout), Rearrange())  # FiLM bias only
        self.residual_conv = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x, cond):
        out = self.blocks[0](x) + self.cond_encoder(cond)
        out = self.blocks[1](out)
        return out + self.residual_conv(x)


class ConditionalUnet1D(nn.Module):
    """input_dim, global_cond_dim, step-embed dim, down_dims, kernel, n_groups; cond_predict_scale=False.

    `final_groups`: GroupNorm groups of final_conv's Conv1dBlock. Diffusion Policy leaves it at
    its default 8 regardless of n_groups; this reference uses the config's n_groups everywhere
    (identical for every preset, whose n_groups is 8). Pass final_groups=8 to get DP's quirk.
    """

    def __init__(self, input_dim, global_cond_dim, step_embed_dim, down_dims, kernel_size, n_groups, final_groups=None):
        super().__init__()
        all_dims = [input_dim] + list(down_dims)
        start = down_dims[0]
        dsed = step_embed_dim
        cond = dsed + global_cond_dim
        in_out = list(zip(all_dims[:-1], all_dims[1:]))
        mid = all_dims[-1]
        blk = lambda i, o: ConditionalResidualBlock1D(i, o, cond, kernel_size, n_groups)  # noqa: E731
        # Registration order follows Diffusion Policy (mid, step encoder, up, down, final).
        self.mid_modules = nn.ModuleList([blk(mid, mid), blk(mid, mid)])
        self.diffusion_step_encoder = nn.Sequential(
            SinusoidalPosEmb(dsed), nn.Linear(dsed, dsed * 4), nn.Mish(), nn.Linear(dsed * 4, dsed)
        )
        self.up_modules = nn.ModuleList()
        for ind, (din, dout) in enumerate(reversed(in_out[1:])):
            is_last = ind >= len(in_out) - 1  # never true: every up level upsamples
            self.up_modules.append(
                nn.ModuleList([blk(dout * 2, din), blk(din, din), Upsample1d(din) if not is_last else nn.Identity()])
            )
        self.down_modules = nn.ModuleList()
        for ind, (din, dout) in enumerate(in_out):
            is_last = ind >= len(in_out) - 1
            self.down_modules.append(
                nn.ModuleList([blk(din, dout), blk(dout, dout), Downsample1d(dout) if not is_last else nn.Identity()])
            )
        self.final_conv = nn.Sequential(
            Conv1dBlock(start, start, kernel_size, n_groups if final_groups is None else final_groups),
            nn.Conv1d(start, input_dim, 1),
        )

    def forward(self, sample, timestep, global_cond):
        """sample [B, T, input_dim], timestep int / 0-d / [B] tensor, global_cond [B, G] -> [B, T, input_dim]."""
        x = sample.transpose(1, 2)  # [B, C, T]
        t = timestep
        if not torch.is_tensor(t):
            t = torch.tensor([t], dtype=torch.long, device=sample.device)
        elif t.dim() == 0:
            t = t[None].to(sample.device)
        t = t.expand(sample.shape[0])
        feat = torch.cat([self.diffusion_step_encoder(t), global_cond], dim=-1)
        skips = []
        for res1, res2, down in self.down_modules:
            x = res2(res1(x, feat), feat)
            skips.append(x)
            x = down(x)
        for m in self.mid_modules:
            x = m(x, feat)
        for res1, res2, up in self.up_modules:
            x = torch.cat((x, skips.pop()), dim=1)
            x = up(res2(res1(x, feat), feat))
        x = self.final_conv(x)  # the level-0 skip is never popped (Diffusion Policy quirk, kept)
        return x.transpose(1, 2)


class WaypointPredictor(nn.Module):
    def __init__(self, cfg: dict, final_groups=None):
        super().__init__()
        u = cfg["unet"]
        if "mtp" not in cfg:  # the MTP baseline keeps the encoder and drops the denoiser
            self.noise_pred_net = ConditionalUnet1D(
                u["input_dim"], cond_dim(cfg), u["step_embed_dim"], u["down_dims"], u["kernel_size"], u["n_groups"], final_groups
            )
        self.feature_encoder = FeatureEncoder(mlp_in(cfg), cfg["encoder"]["mlp"])


class MTPHead(nn.Module):
    """The MTP baseline's head (Cui et al., ICRA 2019): M trajectories and M mode logits from c.

    h = mish(fc(c)); `traj(h)` is laid out [M, 2, T] (normalised deltas, the sampler's layout),
    `logits(h)` [M]. Trained winner-takes-all (see train/train.py `mtp_losses`).
    """

    def __init__(self, cfg: dict):
        super().__init__()
        m = cfg["mtp"]
        self.modes, self.waypoints = m["modes"], cfg["waypoints"]
        self.fc = nn.Linear(cond_dim(cfg), m["hidden"])
        self.traj = nn.Linear(m["hidden"], self.modes * 2 * self.waypoints)
        self.logits = nn.Linear(m["hidden"], self.modes)

    def forward(self, c):  # c [B, cond_dim] -> (normalised deltas [B, M, T, 2], logits [B, M])
        h = F.mish(self.fc(c))
        traj = self.traj(h).reshape(c.shape[0], self.modes, 2, self.waypoints).transpose(-1, -2)
        return traj, self.logits(h)


class Header(nn.Module):
    def __init__(self, cfg: dict, final_groups=None):
        super().__init__()
        e = cfg["encoder"]
        ch = e["lateral"][2]
        self.n_convs = e["header_convs"]
        for i in range(1, self.n_convs + 1):
            setattr(self, f"conv{i}", nn.Conv2d(ch, ch, 3, padding=1, bias=False))
            setattr(self, f"bn{i}", nn.BatchNorm2d(ch))
        self.road_head = nn.Conv2d(ch, 1, 3, padding=1)
        self.conv7 = nn.Conv2d(1, e["conv7_channels"], 3, stride=2, padding=1)
        self.waypoint_predictor = WaypointPredictor(cfg, final_groups)

    def road(self, p4):
        x = p4
        for i in range(1, self.n_convs + 1):
            x = getattr(self, f"bn{i}")(getattr(self, f"conv{i}")(x))
        return torch.sigmoid(self.road_head(x))

    def condition(self, road_map):
        f = self.conv7(road_map)  # [B, C7, h, w]
        b, c7 = f.shape[:2]
        tokens = f.reshape(b, c7, -1).transpose(1, 2)  # [B, h*w, C7]
        out = self.waypoint_predictor.feature_encoder(tokens)  # [B, mlp[-1], C7]
        return out.reshape(b, -1)  # c[h*C7 + t]


# ----------------------------------------------------------------------------------------------
# Schedule, sampler, trajectory coding (SPEC §5, §6)
# ----------------------------------------------------------------------------------------------


def make_scheduler(cfg: dict):
    from diffusers import DDPMScheduler

    s = cfg["schedule"]
    return DDPMScheduler(
        num_train_timesteps=s["num_train_timesteps"],
        beta_schedule=s["beta_schedule"],
        variance_type="fixed_small",
        clip_sample=True,
        clip_sample_range=float(s["clip_sample_range"]),
        prediction_type="epsilon",
        timestep_spacing="leading",
        steps_offset=0,
    )


@contextlib.contextmanager
def injected_noise(state: dict):
    """Make diffusers' DDPMScheduler.step draw `state["z"]` instead of torch randomness.

    scheduling_ddpm imports `randn_tensor` into its own namespace; we patch that name. Each call
    increments state["calls"]; the returned tensor must match the requested shape.
    """
    import diffusers.schedulers.scheduling_ddpm as sd

    orig = sd.randn_tensor

    def fake(shape, generator=None, device=None, dtype=None, layout=None, **kw):
        z = state["z"]
        if tuple(z.shape) != tuple(shape):
            raise RuntimeError(f"injected noise has shape {tuple(z.shape)}, scheduler asked for {tuple(shape)}")
        state["calls"] = state.get("calls", 0) + 1
        return z.to(device=device, dtype=dtype)

    sd.randn_tensor = fake
    try:
        yield state
    finally:
        sd.randn_tensor = orig


def manual_step(scheduler, eps, t: int, prev_t: int, x, z, clip: float = 1.0):
    """SPEC §5's step formula in float32 (to cross-check diffusers)."""
    ac = scheduler.alphas_cumprod
    a_t = ac[t]
    a_p = ac[prev_t] if prev_t >= 0 else torch.tensor(1.0)
    x0 = ((x - (1 - a_t).sqrt() * eps) / a_t.sqrt()).clamp(-clip, clip)
    alpha = a_t / a_p
    beta = 1 - alpha
    mu = (a_p.sqrt() * beta / (1 - a_t)) * x0 + (alpha.sqrt() * (1 - a_p) / (1 - a_t)) * x
    if t > 0:
        var = torch.clamp((1 - a_p) / (1 - a_t) * beta, min=1e-20)
        return mu + var.sqrt() * z
    return mu


def decode_traj(cfg: dict, x0_norm):
    """Normalised deltas [..., T, 2] -> waypoints in metres (un-normalise, then cumsum over T)."""
    lo = torch.tensor(cfg["traj_norm"]["min"], dtype=torch.float32)
    hi = torch.tensor(cfg["traj_norm"]["max"], dtype=torch.float32)
    d = (x0_norm + 1) / 2 * (hi - lo) + lo
    return torch.cumsum(d, dim=-2)


def encode_traj(cfg: dict, waypoints):
    """Waypoints [..., T, 2] in metres (waypoint 0 = ego (0,0)) -> normalised deltas (SPEC §6)."""
    lo = torch.tensor(cfg["traj_norm"]["min"], dtype=torch.float32)
    hi = torch.tensor(cfg["traj_norm"]["max"], dtype=torch.float32)
    prev = torch.cat([torch.zeros_like(waypoints[..., :1, :]), waypoints[..., :-1, :]], dim=-2)
    d = waypoints - prev
    return (d - lo) / (hi - lo) * 2 - 1


def q_sample(alphas_cumprod, x0, t, eps):
    """Training forward: x_t = sqrt(ab_t) x0 + sqrt(1 - ab_t) eps, t [B] long."""
    ab = alphas_cumprod.to(x0.dtype)[t].reshape(-1, *([1] * (x0.dim() - 1)))
    return ab.sqrt() * x0 + (1 - ab).sqrt() * eps


class TopoDiffuser(nn.Module):
    def __init__(self, cfg: dict, final_groups=None):
        super().__init__()
        validate_config(cfg)
        self.cfg = copy.deepcopy(cfg)
        self.backbone = Backbone(cfg)
        self.header = Header(cfg, final_groups)
        if "mtp" in cfg:
            self.mtp_head = MTPHead(cfg)

    @property
    def is_mtp(self) -> bool:
        return "mtp" in self.cfg

    def mtp(self, c):
        """MTP baseline: c [B, cond_dim] -> (normalised deltas [B, M, T, 2], mode logits [B, M])."""
        return self.mtp_head(c)

    @property
    def unet(self) -> ConditionalUnet1D:
        return self.header.waypoint_predictor.noise_pred_net

    def encode(self, bev):
        """bev [B,5,H0,W0] (or [5,H0,W0]) -> (road_map [B,1,H1,W1], c [B, cond_dim])."""
        if bev.dim() == 3:
            bev = bev[None]
        road = self.header.road(self.backbone(bev))
        return road, self.header.condition(road)

    def denoise(self, x, t, c):
        """x [B,T,2], t (int / 0-d / [B]), c [B, cond_dim] -> eps [B,T,2]."""
        return self.unet(x, t, c)

    def forward(self, bev, x, t):
        road, c = self.encode(bev)
        return road, self.denoise(x, t, c)

    def training_loss(self, bev, x0_norm, t, eps, road_target=None, lambda_road=1.0, alphas_cumprod=None):
        """MSE(eps_hat, eps) (+ lambda * BCE(road, target)); bev [B,...], x0_norm/eps [B,T,2], t [B]."""
        if alphas_cumprod is None:
            alphas_cumprod = make_scheduler(self.cfg).alphas_cumprod
        road, c = self.encode(bev)
        x_t = q_sample(alphas_cumprod, x0_norm, t, eps)
        loss = F.mse_loss(self.denoise(x_t, t, c), eps)
        if road_target is not None:
            loss = loss + lambda_road * F.binary_cross_entropy(road, road_target)
        return loss

    def sample(self, bev, K: int, steps: int, x_T, z, scheduler=None, trace: dict | None = None):
        """DDPM sampling of one scene with diffusers' DDPMScheduler and caller noise.

        bev [5,H0,W0] (or [1,...]); x_T [K,T,2]; z [steps,K,T,2] (z[j] is added by step j; the last
        step, at t = 0, adds none). Returns x0_norm [K,T,2] (normalised deltas). If `trace` is a
        dict it receives road_map, c, timesteps, eps0 and the per-step noise calls.
        """
        if scheduler is None:
            scheduler = make_scheduler(self.cfg)
        scheduler.set_timesteps(steps)
        road, c = self.encode(bev)
        cK = c.expand(K, -1)  # one scene's c, repeated per row
        x = x_T.clone()
        state = {"calls": 0}
        with injected_noise(state):
            for j, t in enumerate(scheduler.timesteps):
                eps = self.denoise(x, t, cK)
                if j == 0 and trace is not None:
                    trace["eps0"] = eps.clone()
                state["z"] = z[j]
                x = scheduler.step(eps, t, x).prev_sample
        expected = sum(1 for t in scheduler.timesteps if int(t) > 0)
        if state["calls"] != expected:
            raise RuntimeError(f"noise injection ran {state['calls']} times, expected {expected}")
        if trace is not None:
            trace.update(road_map=road[0], c=c[0], timesteps=scheduler.timesteps.clone(), noise_calls=state["calls"])
        return x


# ----------------------------------------------------------------------------------------------
# Checks
# ----------------------------------------------------------------------------------------------

def _find_spec(name: str) -> Path:
    for base in [Path(__file__).resolve().parents[1] / "shared" / "spec", Path(__file__).resolve().parents[2] / "shared" / "spec", Path("/work/shared/spec")]:
        if (base / name).exists():
            return base / name
    raise FileNotFoundError(name)


def read_tsv(name: str) -> list[tuple[str, tuple[int, ...], str]]:
    rows = []
    for line in _find_spec(name).read_text().splitlines():
        if not line or line.startswith("#") or line.startswith("key\t"):
            continue
        parts = line.split("\t")
        shape = () if parts[1] in ("scalar", "") else tuple(int(v) for v in parts[1].split("x"))
        rows.append((parts[0], shape, parts[2]))
    return rows


def check_upstream_names(model: TopoDiffuser | None = None) -> None:
    """The paper model's state_dict has exactly upstream_state_dict.tsv's keys, shapes, dtypes and order."""
    model = model or TopoDiffuser(paper_config())
    sd = model.state_dict()
    want = read_tsv("upstream_state_dict.tsv")
    got = [(k, tuple(v.shape), str(v.dtype).replace("torch.", "")) for k, v in sd.items()]
    wk, gk = {r[0] for r in want}, {r[0] for r in got}
    if wk != gk:
        raise AssertionError(f"missing {sorted(wk - gk)[:5]}, extra {sorted(gk - wk)[:5]}")
    wd = {r[0]: r for r in want}
    bad = [(g, wd[g[0]]) for g in got if g != wd[g[0]]]
    if bad:
        raise AssertionError(f"shape/dtype mismatch: {bad[:5]}")
    if [r[0] for r in want] != [r[0] for r in got]:
        raise AssertionError("same keys, different order")


if __name__ == "__main__":
    torch.set_num_threads(2)
    check_upstream_names()
    n = sum(v.numel() for k, v in TopoDiffuser(paper_config()).state_dict().items() if not k.endswith("num_batches_tracked"))
    print(f"paper state_dict matches upstream_state_dict.tsv (keys, shapes, dtypes, order); {n} values")
