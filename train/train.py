"""Trains TopoDiffuser (train/model.py) on a `topodiffuser dataset` folder and exports safetensors
the Rust engine loads unchanged. See docs/TRAINING.md.

    /work/venv-torch/bin/python train/train.py --data D --out weights/compact.safetensors \\
        --preset compact --minutes 60 --log-dir out/train

Loss: MSE(eps_hat, eps) with t ~ U{0..T-1}, x_t = sqrt(ab_t) x0 + sqrt(1-ab_t) eps (SPEC §5), plus
lambda_road * BCE(road map, target). Adam, cosine (or one-cycle) schedule over the planned steps.
`--minutes` is a hard wall-clock budget for the whole run (loading and export included): the
number of steps is planned from the measured time of the first steps, re-planned each epoch, and
training stops on time.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import signal
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import dataset as D  # noqa: E402
import model as M  # noqa: E402

MEASURE_STEPS = 20  # steps timed (after MEASURE_SKIP warm-up steps) before the plan is made
MEASURE_SKIP = 3
PRINT_EVERY_S = 30.0
LOG_EVERY_STEPS = 10
MODALITY_CHANNELS = M.MODALITIES


def log_print(*a):
    print(*a, flush=True)


# ----------------------------------------------------------------------------------------------
# Config and normalisation
# ----------------------------------------------------------------------------------------------


def model_config(preset: str, data_cfg: dict) -> dict:
    cfg = M.load_config(preset)
    why = D.grid_mismatch(data_cfg, cfg)
    if why:
        raise SystemExit(
            f"error: the dataset's rasters are not on preset `{preset}`'s grid ({why}).\n"
            f"       The dataset was made for config `{data_cfg.get('name')}` "
            f"({data_cfg['bev']['height']}x{data_cfg['bev']['width']} @ {data_cfg['bev']['resolution']} m): "
            f"pass --preset {data_cfg.get('name')} or rebuild it with `topodiffuser dataset --preset {preset}`."
        )
    return cfg


def f32(v: float) -> float:
    """A float whose decimal repr is exactly a float32 (so Rust's f32 parse and torch agree)."""
    return float(np.float32(v))


def traj_norm(future: np.ndarray, flip: bool) -> dict:
    """SPEC §6: per-dimension min/max of the training GT deltas ((0,0) prepended, 8 deltas).

    With left-right flip augmentation the trained deltas also include x -> -x, so the x range is
    made symmetric (min_x = -max|x|) to cover them. Rounded outward to 1e-4 m, float32-exact.
    """
    d = D.gt_deltas(future.astype(np.float64)).reshape(-1, 2)
    lo, hi = d.min(0), d.max(0)
    if flip:
        m = max(abs(lo[0]), abs(hi[0]))
        lo[0], hi[0] = -m, m
    for k in range(2):  # a degenerate range (all-straight data) would make the normalisation singular
        if hi[k] - lo[k] < 1e-2:
            c = (hi[k] + lo[k]) / 2
            lo[k], hi[k] = c - 5e-3, c + 5e-3
    lo = [f32(math.floor(v * 1e4) / 1e4) for v in lo]
    hi = [f32(math.ceil(v * 1e4) / 1e4) for v in hi]
    return {"min": lo, "max": hi}


# ----------------------------------------------------------------------------------------------
# Batches, augmentation, forward
# ----------------------------------------------------------------------------------------------


def shift_columns(img: np.ndarray, s: int) -> np.ndarray:
    """Shift [H, W] by s columns (positive: right), zero fill."""
    if s == 0:
        return img
    out = np.zeros_like(img)
    if s > 0:
        out[:, s:] = img[:, :-s]
    else:
        out[:, :s] = img[:, -s:]
    return out


def make_batch(split: D.Split, idx, cfg: dict, channels: list[int], rng: np.random.Generator | None, aug: dict):
    """-> bev float [B,5,H0,W0], target float [B,1,H1,W1], future metres [B,T,2] (augmented when rng)."""
    bev = split.bev_u8(idx).copy()
    tgt = split.target[idx].copy()
    fut = split.future[idx].copy()
    if rng is not None:
        if aug["flip"] > 0:
            fl = rng.random(len(idx)) < aug["flip"]
            bev[fl] = bev[fl][..., ::-1]
            tgt[fl] = tgt[fl][..., ::-1]
            fut[fl, :, 0] *= -1
        n = aug["route_shift_px"]
        if n > 0:
            for b, s in enumerate(rng.integers(-n, n + 1, len(idx))):
                bev[b, 3] = shift_columns(bev[b, 3], int(s))
    x = torch.from_numpy(np.ascontiguousarray(bev)).float() / 255.0
    for c in range(5):
        if c not in channels:
            x[:, c] = 0
    if aug.get("channels_last"):
        x = x.contiguous(memory_format=torch.channels_last)
    return x, torch.from_numpy(np.ascontiguousarray(tgt)).float()[:, None], torch.from_numpy(fut)


def head_key(cfg: dict) -> str:
    """Log/metadata name of the trajectory loss: `eps_mse` (diffusion) or `mtp` (the MTP baseline)."""
    return "mtp" if "mtp" in cfg else "eps_mse"


def road_logits_and_c(net: M.TopoDiffuser, bev):
    h = net.backbone(bev)
    hd = net.header
    for i in range(1, hd.n_convs + 1):
        h = getattr(hd, f"bn{i}")(getattr(hd, f"conv{i}")(h))
    logits = hd.road_head(h)
    return logits, hd.condition(torch.sigmoid(logits))


MTP_MIN_TRAVEL_M = 1.0  # below this final displacement the heading is noise: match by ADE


def mtp_losses(cfg: dict, traj, mode_logits, fut):
    """MTP's winner-takes-all loss (Cui et al. 2019): the matched mode is regressed (smooth L1 on
    the normalised deltas) and classified (cross-entropy). As in the paper, the match is the mode
    whose last point has the closest heading from the ego to the ground truth's last point;
    matching by distance collapsed onto one mode here in the first 500 steps (mode CE -> 0.008).
    Scenes whose ground truth ends within MTP_MIN_TRAVEL_M of the ego match by ADE."""
    x0 = M.encode_traj(cfg, fut)  # [B, T, 2]
    with torch.no_grad():
        wp = M.decode_traj(cfg, traj)  # [B, M, T, 2] metres
        ade = (wp - fut[:, None]).norm(dim=-1).mean(-1)  # [B, M]
        heading = lambda p: torch.atan2(p[..., 0], p[..., 1])  # noqa: E731  (from +y, the ego's forward)
        d = heading(wp[:, :, -1]) - heading(fut[:, None, -1])
        ang = torch.atan2(torch.sin(d), torch.cos(d)).abs()  # wrapped to [0, pi]
        moving = fut[:, -1].norm(dim=-1) >= MTP_MIN_TRAVEL_M
        best = torch.where(moving, ang.argmin(1), ade.argmin(1))
    chosen = traj[torch.arange(len(best)), best]
    return F.smooth_l1_loss(chosen, x0) + F.cross_entropy(mode_logits, best)


def losses(net, cfg, ab, bev, tgt, fut, t, eps):
    """-> (trajectory loss: ε-MSE, or the MTP loss; road BCE)."""
    logits, c = road_logits_and_c(net, bev)
    bce = F.binary_cross_entropy_with_logits(logits, tgt)
    if net.is_mtp:
        return mtp_losses(cfg, *net.mtp(c), fut), bce
    x_t = M.q_sample(ab, M.encode_traj(cfg, fut), t, eps)
    return F.mse_loss(net.denoise(x_t, t, c), eps), bce


# ----------------------------------------------------------------------------------------------
# Schedule and plan
# ----------------------------------------------------------------------------------------------


class Schedule:
    """Learning rate as a function of training progress p in [0, 1].

    The first MEASURE_SKIP + MEASURE_STEPS steps (timed to make the plan) run at the warm-up start
    lr/25. After that, p = max(step progress towards the planned total, elapsed fraction of the
    training time left at planning), kept monotone: linear warm-up (5 % of p for cosine, 30 % for
    one-cycle) from lr/25 to lr, then cosine decay to lr * 1e-3. The step term is the plan; the time
    term guarantees the decay completes by the deadline even when the shared machine slows down.
    """

    def __init__(self, a):
        self.a, self.p = a, 0.0
        self.m = MEASURE_STEPS + MEASURE_SKIP
        self.t_plan = self.t_end = None

    def plan(self, t_plan: float, t_end: float) -> None:
        self.t_plan, self.t_end = t_plan, t_end

    def progress(self, step: int, total: int, now: float) -> float:
        if step < self.m or self.t_plan is None:
            return 0.0
        ps = (step - self.m) / max(1, total - self.m)
        pt = (now - self.t_plan) / max(1e-9, self.t_end - self.t_plan)
        self.p = min(1.0, max(self.p, ps, pt))
        return self.p

    def lr(self, step: int, total: int, now: float) -> float:
        a = self.a
        lr0, lr_min = a.lr / 25.0, a.lr * 1e-3
        if step < self.m or self.t_plan is None:
            return lr0
        p = self.progress(step, total, now)
        w = 0.3 if a.schedule == "onecycle" else 0.05
        if p < w:
            return lr0 + (a.lr - lr0) * p / w
        q = (p - w) / (1 - w)
        return lr_min + 0.5 * (a.lr - lr_min) * (1 + math.cos(math.pi * q))


# ----------------------------------------------------------------------------------------------
# Validation, export, plot
# ----------------------------------------------------------------------------------------------


class Validator:
    """Fixed t and eps per hold-out sample (same every epoch), no augmentation, eval mode."""

    def __init__(self, split, cfg, channels, batch, seed, ab, channels_last=False):
        self.split, self.cfg, self.channels, self.batch, self.ab = split, cfg, channels, batch, ab
        self.aug = {"channels_last": channels_last}
        g = torch.Generator().manual_seed(seed + 12345)
        n, T = len(split), cfg["waypoints"]
        self.t = torch.randint(0, cfg["schedule"]["num_train_timesteps"], (n,), generator=g)
        self.eps = torch.randn(n, T, 2, generator=g)

    def __call__(self, net) -> dict:
        if len(self.split) == 0:
            return {}
        net.eval()
        hk = head_key(self.cfg)
        tot = {hk: 0.0, "bce": 0.0}
        with torch.inference_mode():
            for i in range(0, len(self.split), self.batch):
                idx = np.arange(i, min(i + self.batch, len(self.split)))
                bev, tgt, fut = make_batch(self.split, idx, self.cfg, self.channels, None, self.aug)
                mse, bce = losses(net, self.cfg, self.ab, bev, tgt, fut, self.t[idx], self.eps[idx])
                tot[hk] += float(mse) * len(idx)
                tot["bce"] += float(bce) * len(idx)
        net.train()
        out = {k: v / len(self.split) for k, v in tot.items()}
        return out

    def min_ade(self, net, K=5, steps=10, limit=200, deadline=None) -> dict:
        """minADE/minFDE over K samples (torch noise), in metres, on up to `limit` hold-out scenes."""
        net.eval()
        ades, fdes = [], []
        T = self.cfg["waypoints"]
        g = torch.Generator().manual_seed(7)
        with torch.inference_mode():
            for i in range(min(limit, len(self.split))):
                if deadline is not None and time.time() > deadline:
                    break
                bev, _, fut = make_batch(self.split, [i], self.cfg, self.channels, None, {})
                x_T = torch.randn(K, T, 2, generator=g)
                z = torch.randn(steps, K, T, 2, generator=g)
                if net.is_mtp:  # the K most probable modes
                    deltas, logit = net.mtp(net.encode(bev)[1])
                    x0 = deltas[0, logit[0].argsort(descending=True)[:K]]
                else:
                    x0 = net.sample(bev[0], K, steps, x_T, z)
                traj = M.decode_traj(self.cfg, x0)
                err = (traj - fut[0][None]).norm(dim=-1)  # [K, T]
                ades.append(float(err.mean(1).min()))
                fdes.append(float(err[:, -1].min()))
        net.train()
        if not ades:
            return {}
        return {"minADE5": float(np.mean(ades)), "minFDE5": float(np.mean(fdes)), "scenes": len(ades)}


def export(net, cfg, path: Path, extra_meta: dict) -> str:
    from safetensors.torch import save_file

    tensors = {}
    for k, v in net.state_dict().items():
        v = v.detach().cpu()
        v = v.to(torch.int64) if k.endswith("num_batches_tracked") else v.to(torch.float32)
        tensors[k] = v.contiguous(memory_format=torch.contiguous_format).clone()  # plain C order (not channels_last)
        if v.is_floating_point() and not torch.isfinite(v).all():
            raise RuntimeError(f"weight `{k}` is not finite; not exporting")
    meta = {"format": "topodiffuser-weights/1", "config": M.config_json(cfg), "trained": "true"}
    meta.update({k: str(v) for k, v in extra_meta.items()})
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata=meta)
    tmp.replace(path)
    return hashlib.sha256(path.read_bytes()).hexdigest()


def verify_export(path: Path, net) -> None:
    """Reload: config parses and validates, every tensor equals the trained one, the model rebuilds."""
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        meta = f.metadata()
        cfg = json.loads(meta["config"])
        M.validate_config(cfg)
        net2 = M.TopoDiffuser(cfg)
        sd = {k: f.get_tensor(k) for k in f.keys()}
    net2.load_state_dict(sd, strict=True)
    for k, v in net.state_dict().items():
        if not torch.equal(v.to(sd[k].dtype), sd[k]):
            raise AssertionError(f"exported `{k}` differs from the trained tensor")


def plot(log_rows: list[dict], path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log_print("  (matplotlib not installed: no loss.png; pip install matplotlib)")
        return
    tr = [r for r in log_rows if r["kind"] == "train"]
    va = [r for r in log_rows if r["kind"] == "val"]
    if not tr:
        return
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    s = [r["step"] for r in tr]
    hk = "mtp" if "mtp" in tr[0] else "eps_mse"
    name = {"mtp": "MTP loss", "eps_mse": "ε-MSE"}[hk]
    ax[0].plot(s, [r[hk] for r in tr], label=f"train {name}", lw=0.8)
    if va:
        ax[0].plot([r["step"] for r in va], [r[hk] for r in va], "o-", label=f"val {name}")
    ax[0].set_yscale("log")
    ax[1].plot(s, [r["bce"] for r in tr], label="train road BCE", lw=0.8)
    if va:
        ax[1].plot([r["step"] for r in va], [r["bce"] for r in va], "o-", label="val road BCE")
    ax[1].set_yscale("log")
    for a in ax:
        a.set_xlabel("step")
        a.grid(alpha=0.3)
        a.legend()
    ax2 = ax[0].twinx()
    ax2.plot(s, [r["lr"] for r in tr], color="grey", alpha=0.4, lw=0.8)
    ax2.set_ylabel("lr", color="grey")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ----------------------------------------------------------------------------------------------
# Main
# ----------------------------------------------------------------------------------------------


def hold_out(split: D.Split, frac: float) -> tuple[np.ndarray, np.ndarray]:
    """Validation = the last `frac` of each sequence (contiguous: neighbouring keyframes are ~2 m
    apart and nearly identical, so a random hold-out would leak)."""
    tr, va = [], []
    seqs = np.asarray(split.seqs)
    for s in dict.fromkeys(split.seqs):
        idx = np.flatnonzero(seqs == s)
        nv = int(math.ceil(frac * len(idx))) if frac > 0 and len(idx) > 1 else 0
        tr += list(idx[: len(idx) - nv])
        va += list(idx[len(idx) - nv:])
    return np.asarray(tr, np.int64), np.asarray(va, np.int64)


def fmt_t(s: float) -> str:
    s = max(0, int(s))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


def main() -> None:
    t_start = time.time()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="dataset folder (topodiffuser dataset)")
    ap.add_argument("--out", required=True, help="output weights .safetensors")
    ap.add_argument("--preset", default="compact", choices=["compact", "paper"])
    ap.add_argument("--epochs", type=int, default=120, help="upper bound; the time budget usually binds first")
    ap.add_argument("--minutes", type=float, default=60.0, help="hard wall-clock budget of the whole run")
    ap.add_argument("--steps", type=int, default=None,
                    help="fixed step budget instead of the time plan (ablations: the same steps for every variant);"
                         " --minutes stays a hard cap")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--schedule", choices=["cosine", "onecycle"], default="cosine")
    ap.add_argument("--lambda-road", type=float, default=1.0)
    ap.add_argument("--modalities", choices=list(MODALITY_CHANNELS), default="LMH")
    ap.add_argument("--head", choices=["diffusion", "mtp"], default="diffusion",
                    help="mtp: the MTP baseline (multi-hypothesis regression head with mode probabilities on the same encoder)")
    ap.add_argument("--modes", type=int, default=5, help="MTP modes M")
    ap.add_argument("--mtp-hidden", type=int, default=256, help="MTP head hidden width")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--log-dir", default=None, help="loss.png and log.jsonl (default: next to --out)")
    ap.add_argument("--max-train", type=int, default=None, help="use at most N training samples (seeded subset)")
    ap.add_argument("--val-frac", type=float, default=0.05)
    ap.add_argument("--flip", type=float, default=0.5, help="probability of the left-right flip")
    ap.add_argument("--route-shift-m", type=float, default=1.5, help="max lateral route shift (metres, integer px)")
    ap.add_argument("--clip-grad", type=float, default=1.0, help="gradient-norm clip (0: off)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-channels-last", action="store_true",
                    help="train in NCHW (default: channels_last, ~25 %% faster on CPU; exported weights are plain C order)")
    ap.add_argument("--cache", choices=["auto", "decoded", "png"], default="auto",
                    help="keep rasters decoded (uint8) or as PNG bytes (decoded per batch); auto: decoded up to 3 GiB")
    ap.add_argument("--no-final-eval", action="store_true", help="skip the end-of-run minADE on the hold-out")
    a = ap.parse_args()

    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    deadline = t_start + a.minutes * 60.0
    out = Path(a.out)
    log_dir = Path(a.log_dir) if a.log_dir else out.parent / (out.stem + "_log")
    log_dir.mkdir(parents=True, exist_ok=True)
    log_f = open(log_dir / "log.jsonl", "w")
    log_rows: list[dict] = []

    def log(row: dict) -> None:
        row = {"time_s": round(time.time() - t_start, 2), **row}
        log_rows.append(row)
        log_f.write(json.dumps(row) + "\n")
        log_f.flush()

    stop = {"flag": False}

    def on_signal(sig, _frame):
        log_print(f"signal {sig}: stopping after this step and exporting")
        stop["flag"] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    # --- data ---
    try:
        meta = D.read_meta(Path(a.data))
        cfg = model_config(a.preset, meta["config"])
        log_print(f"data {a.data}: splits {meta['splits']}, counts {meta.get('counts')}")
        full = D.load_split(Path(a.data), meta["splits"]["train"], cfg, cache=a.cache, log=log_print)
    except D.DatasetError as e:
        raise SystemExit(f"error: {e}")
    tr_idx, va_idx = hold_out(full, a.val_frac)
    if a.max_train is not None and a.max_train < len(tr_idx):
        tr_idx = np.sort(rng.permutation(tr_idx)[: a.max_train])
    train, val = full.subset(tr_idx), full.subset(va_idx)
    del full
    if len(train) < a.batch:
        raise SystemExit(f"error: {len(train)} training samples, fewer than one batch of {a.batch}")
    sym = abs(cfg["bev"]["x_range"][0] + cfg["bev"]["x_range"][1]) < 1e-9
    if a.flip > 0 and not sym:
        raise SystemExit("error: left-right flip needs a symmetric bev.x_range; pass --flip 0")
    cfg["traj_norm"] = traj_norm(train.future, flip=a.flip > 0)
    if a.modalities != "LMH":
        cfg["modalities"] = a.modalities
    if a.head == "mtp":
        cfg["mtp"] = {"modes": a.modes, "hidden": a.mtp_hidden}
    M.validate_config(cfg)
    hk = head_key(cfg)
    channels = MODALITY_CHANNELS[a.modalities]
    aug = {"flip": a.flip, "route_shift_px": int(round(a.route_shift_m / cfg["bev"]["resolution"])),
           "channels_last": not a.no_channels_last}
    log_print(f"train {len(train)}, val {len(val)} (last {a.val_frac:.0%} of each sequence); traj_norm {cfg['traj_norm']};"
              f" modalities {a.modalities} (channels {channels}); aug flip p={a.flip}, route shift ±{aug['route_shift_px']} px")

    # --- model ---
    net = M.TopoDiffuser(cfg).train()
    n_params = sum(p.numel() for p in net.parameters())
    ab = M.make_scheduler(cfg).alphas_cumprod.to(torch.float32)
    T_train = cfg["schedule"]["num_train_timesteps"]
    if aug["channels_last"]:
        net = net.to(memory_format=torch.channels_last)
    try:  # the fused CPU Adam kernel (torch >= 2.4)
        opt = torch.optim.Adam(net.parameters(), lr=a.lr / 25.0, fused=True)
    except (RuntimeError, TypeError, ValueError):
        opt = torch.optim.Adam(net.parameters(), lr=a.lr / 25.0)
    validate = Validator(val, cfg, channels, a.batch, a.seed, ab, aug["channels_last"])
    spe = len(train) // a.batch  # steps per epoch (drop_last: BatchNorm wants full batches)
    max_steps = a.epochs * spe
    log_print(f"model `{cfg['name']}`: {n_params} parameters; {spe} steps/epoch; batch {a.batch}; "
              f"budget {a.minutes:g} min (deadline in {fmt_t(deadline - time.time())})")

    # --- loop ---
    step, epoch, total = 0, 0, (a.steps if a.steps is not None else max_steps)
    planned = False
    val_time = 0.0
    reserve = 15.0  # export + plot; grown by the measured val time below
    times: list[float] = []
    win = {hk: [], "bce": []}
    last_print = 0.0
    last_val: dict = {}
    last_train: dict = {}
    step_time = None
    perm = rng.permutation(len(train))
    pos = 0
    t_train0 = time.time()
    reason = "epochs"
    sched = Schedule(a)
    log_print(f"timing the first {MEASURE_SKIP + MEASURE_STEPS} steps (lr {a.lr / 25:.1e}) to plan the run ...")
    lr = sched.lr(0, total, time.time())
    while step < total:
        if stop["flag"]:
            reason = "signal"
            break
        now = time.time()
        if step_time is not None and now + step_time > deadline - reserve:
            reason = "time budget"
            break
        if pos + a.batch > len(perm):  # epoch end
            epoch += 1
            t_v = time.time()
            last_val = validate(net)
            val_time = time.time() - t_v
            log({"kind": "val", "epoch": epoch, "step": step, **last_val})
            if planned and a.steps is None:  # re-plan from the recent step time
                recent = float(np.median(times[-200:]))
                left = deadline - reserve - time.time()
                per = recent + val_time / spe
                total = min(max_steps, step + max(0, int(left / per)))
                step_time = recent
            if time.time() - last_print > PRINT_EVERY_S:
                last_print = time.time()
                log_print(f"epoch {epoch} done: val {hk} {last_val.get(hk, float('nan')):.4f} "
                          f"BCE {last_val.get('bce', float('nan')):.4f} (val {val_time:.1f} s)")
            perm = rng.permutation(len(train))
            pos = 0
            continue
        idx = np.sort(perm[pos: pos + a.batch])
        pos += a.batch
        t0 = time.time()
        lr = sched.lr(step, total, t0)
        for g in opt.param_groups:
            g["lr"] = lr
        bev, tgt, fut = make_batch(train, idx, cfg, channels, rng, aug)
        t = torch.randint(0, T_train, (len(idx),))
        eps = torch.randn(len(idx), cfg["waypoints"], 2)
        mse, bce = losses(net, cfg, ab, bev, tgt, fut, t, eps)
        loss = mse + a.lambda_road * bce
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if a.clip_grad > 0:
            torch.nn.utils.clip_grad_norm_(net.parameters(), a.clip_grad)
        opt.step()
        if not torch.isfinite(loss):
            raise SystemExit(f"error: loss became {float(loss)} at step {step}; try a lower --lr")
        times.append(time.time() - t0)
        win[hk].append(float(mse.detach()))
        win["bce"].append(float(bce.detach()))
        step += 1
        if step % LOG_EVERY_STEPS == 0:
            last_train = {k: float(np.mean(v)) for k, v in win.items()}
            log({"kind": "train", "step": step, "epoch": round(step / spe, 3), "lr": lr, **last_train})
            win = {k: [] for k in win}
        if not planned and step == MEASURE_SKIP + MEASURE_STEPS:
            step_time = float(np.mean(times[MEASURE_SKIP:]))
            # one validation pass, timed, to budget it per epoch
            t_v = time.time()
            validate(net)
            val_time = time.time() - t_v
            reserve = 15.0 + 2 * val_time + (0 if a.no_final_eval else min(30.0, 0.01 * a.minutes * 60))
            left = deadline - reserve - time.time()
            per = step_time + val_time / spe
            if a.steps is not None:  # a step budget: the lr schedule follows steps only
                total = a.steps
                sched.plan(time.time(), math.inf)
            else:
                total = min(max_steps, step + max(0, int(left / per)))
                sched.plan(time.time(), deadline - reserve)
            planned = True
            log({"kind": "plan", "step": step, "step_time_s": step_time, "val_time_s": val_time, "planned_steps": total,
                 "max_steps": max_steps, "reserve_s": reserve})
            log_print(f"measured {step_time * 1000:.0f} ms/step (batch {a.batch}, fwd+bwd+Adam, {a.threads} threads), "
                      f"val pass {val_time:.1f} s -> plan {total} steps = {total / spe:.1f} epochs "
                      f"(cap {a.epochs} epochs = {max_steps} steps)")
            last_print = time.time()
        if planned and time.time() - last_print > PRINT_EVERY_S:
            last_print = time.time()
            rec = times[-50:]
            its = len(rec) / sum(rec)
            el = time.time() - t_train0
            eta = (total - step) * float(np.median(rec)) + (total - step) / spe * val_time
            eta = min(eta, deadline - reserve - time.time())
            lt = {k: float(np.mean(v)) for k, v in win.items() if v} or last_train
            log_print(f"epoch {step / spe:6.2f} step {step}/{total}  {hk} {lt.get(hk, float('nan')):.4f} "
                      f"BCE {lt.get('bce', float('nan')):.4f}  lr {lr:.2e} (p {sched.p:.2f})  {its:.2f} it/s  "
                      f"elapsed {fmt_t(el)}  ETA {fmt_t(eta)}")
    if step >= total and reason == "epochs" and total < max_steps:
        reason = "step budget" if a.steps is not None else "time budget (planned steps done)"
    if win[hk]:
        last_train = {k: float(np.mean(v)) for k, v in win.items()}
        log({"kind": "train", "step": step, "epoch": round(step / spe, 3), "lr": lr, **last_train})
    train_minutes = (time.time() - t_train0) / 60
    last_val = validate(net)
    log({"kind": "val", "epoch": round(step / spe, 3), "step": step, "final": True, **last_val})
    extra = {}
    if not a.no_final_eval and len(val):
        extra = validate.min_ade(net, deadline=deadline - 10.0)
        if extra:
            log({"kind": "eval", "step": step, **extra})
    log_print(f"stopped ({reason}) at step {step} = {step / spe:.2f} epochs after {train_minutes:.1f} min of training; "
              f"final train {hk} {last_train.get(hk, float('nan')):.4f} BCE {last_train.get('bce', float('nan')):.4f}; "
              f"val {hk} {last_val.get(hk, float('nan')):.4f} BCE {last_val.get('bce', float('nan')):.4f}"
              + (f"; hold-out minADE5 {extra['minADE5']:.2f} m minFDE5 {extra['minFDE5']:.2f} m ({extra['scenes']} scenes, 10 steps)" if extra else ""))

    # --- export ---
    net.eval()
    dataset_desc = {"path": str(Path(a.data).resolve()), "format": meta["format"], "seed": meta.get("seed"),
                    "made_by": meta.get("made_by"), "train_sequences": meta["splits"]["train"], "n_train": len(train),
                    "n_val": len(val), "counts": meta.get("counts")}
    final_train = last_train.get(hk, float("nan")) + a.lambda_road * last_train.get("bce", float("nan"))
    final_val = last_val.get(hk, float("nan")) + a.lambda_road * last_val.get("bce", float("nan"))
    md = {
        "modalities": a.modalities,
        "head": a.head,
        "epochs": f"{step / spe:.2f}",
        "steps": step,
        "minutes": f"{train_minutes:.2f}",
        "final_train_loss": f"{final_train:.6f}",
        "final_val_loss": f"{final_val:.6f}",
        f"final_train_{hk}": f"{last_train.get(hk, float('nan')):.6f}",
        "final_train_road_bce": f"{last_train.get('bce', float('nan')):.6f}",
        f"final_val_{hk}": f"{last_val.get(hk, float('nan')):.6f}",
        "final_val_road_bce": f"{last_val.get('bce', float('nan')):.6f}",
        "dataset": json.dumps(dataset_desc, separators=(",", ":")),
        "made_by": "train/train.py",
        "training": json.dumps({"batch": a.batch, "lr": a.lr, "schedule": a.schedule, "lambda_road": a.lambda_road,
                                "flip": a.flip, "route_shift_px": aug["route_shift_px"], "clip_grad": a.clip_grad,
                                "seed": a.seed, "budget_minutes": a.minutes, "budget_steps": a.steps, "stop_reason": reason,
                                "step_time_s": step_time, "torch": torch.__version__, "threads": a.threads},
                               separators=(",", ":")),
    }
    if extra:
        md["holdout_eval"] = json.dumps(extra, separators=(",", ":"))
    sha = export(net, cfg, out, md)
    verify_export(out, net)
    log({"kind": "summary", "steps": step, "epochs": step / spe, "train_minutes": train_minutes, "reason": reason,
         "out": str(out), "sha256": sha, **{k: v for k, v in md.items() if k.startswith("final")}})
    plot(log_rows, log_dir / "loss.png")
    log_f.close()
    log_print(f"wrote {out} (sha256 {sha[:16]}…), {log_dir}/loss.png, {log_dir}/log.jsonl; "
              f"total wall {fmt_t(time.time() - t_start)} of {fmt_t(a.minutes * 60)}")


if __name__ == "__main__":
    main()
