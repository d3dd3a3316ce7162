"""Writes the golden fixtures tests/fixtures/golden_<name>.safetensors (see docs/GOLDENS.md).

    /work/venv-torch/bin/python train/export_goldens.py            # all fixtures
    /work/venv-torch/bin/python train/export_goldens.py --only small_a_10 --f64-report

Everything runs in float32, eval mode, torch.inference_mode, 2 threads. Weights come from the
shared init rule (train/init_weights.py) with `init_seed`; sampler noise from train/rng.py with
`noise_seed`. Each run also checks: diffusers' step == SPEC §5's formula (per step), the noise
injection took effect, the timesteps follow `leading` spacing, and every output is finite.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import init_weights  # noqa: E402
import model as M  # noqa: E402
import rng  # noqa: E402

RNG_CHECK_KEY = 0x0123456789ABCDEF
INIT_SEED = 1
NOISE_SEED = 2


def _small(name, h, w, stem, stages, lateral, header_convs, conv7, mlp, down_dims, kernel, groups, sed):
    c = M.paper_config()
    c["name"] = name
    # 2 m pixels over an extent the grid covers exactly, 16 m of it behind the ego (as the paper's).
    c["bev"].update(height=h, width=w, resolution=2.0, x_range=[-w * 1.0, w * 1.0], y_range=[-16.0, h * 2.0 - 16.0])
    c["encoder"].update(
        stem_channels=stem,
        stages=[{"planes": p, "blocks": b} for p, b in stages],
        lateral=list(lateral),
        header_convs=header_convs,
        conv7_channels=conv7,
        mlp=list(mlp),
    )
    c["unet"].update(down_dims=list(down_dims), kernel_size=kernel, n_groups=groups, step_embed_dim=sed)
    c["waypoints"] = 8
    return c


CONFIGS = {
    # 24x32 -> 12x16 -> 6x8 -> 3x4 -> 2x2; deconv1 op (0,1), deconv2 op (1,1); road 6x8, mlp_in 12.
    "small_a": _small("small_a", 24, 32, 8, [(4, 1), (4, 2), (8, 1), (8, 1)], [12, 10, 8], 2, 4, [16, 8],
                      [16, 32], 3, 4, 16),
    # 20x28 -> 10x14 -> 5x7 -> 3x4 -> 2x2; deconv1 op (0,1), deconv2 op (0,0); road 5x7, mlp_in 12.
    "small_b": _small("small_b", 20, 28, 6, [(4, 2), (6, 1), (8, 2), (8, 1)], [10, 8, 8], 3, 3, [12, 10, 6],
                      [16, 24, 32], 5, 8, 8),
    "paper": M.paper_config(),
}

# name: (config, K samples, N steps, weights inline)
FIXTURES = {
    "small_a_10": ("small_a", 3, 10, True),
    "small_a_100": ("small_a", 3, 100, True),
    "small_b_10": ("small_b", 5, 10, True),
    "small_b_7": ("small_b", 1, 7, True),
    "paper_10": ("paper", 5, 10, False),
    "paper_100": ("paper", 5, 100, False),
}


def sampler_noise(seed: int, steps: int, K: int, T: int) -> tuple[np.ndarray, np.ndarray]:
    """x_T = noise step 0; z[j] = noise step j+1; element = t*2 + d, row = k."""
    x_T = rng.noise_block(seed, 0, K, T, 2)
    z = np.stack([rng.noise_block(seed, j + 1, K, T, 2) for j in range(steps)])
    return x_T, z


def rng_check() -> tuple[np.ndarray, np.ndarray]:
    ctr = np.zeros((64, 4), dtype=np.uint32)
    ctr[:, 0] = np.arange(64)
    ctr[:, 1] = 7
    ctr[:, 2] = 3
    return rng.normal(RNG_CHECK_KEY, ctr), rng.philox4x32(RNG_CHECK_KEY, ctr).view(np.int32)


def run_sampler(net, cfg, bev, K, steps, x_T, z, check_formula=True):
    """Samples with diffusers (injected noise) and, step by step, checks SPEC §5's formula."""
    sched = M.make_scheduler(cfg)
    trace: dict = {}
    x0 = net.sample(bev, K, steps, x_T, z, scheduler=sched, trace=trace)
    if check_formula:
        # Replay: same eps, the manual formula vs diffusers.step at every step.
        sched2 = M.make_scheduler(cfg)
        sched2.set_timesteps(steps)
        ts = [int(t) for t in sched2.timesteps]
        c = trace["c"][None].expand(K, -1)
        x = x_T.clone()
        worst = 0.0
        state = {"calls": 0}
        with M.injected_noise(state):
            for j, t in enumerate(sched2.timesteps):
                eps = net.denoise(x, t, c)
                state["z"] = z[j]
                want = sched2.step(eps, t, x).prev_sample
                prev = ts[j + 1] if j + 1 < len(ts) else -1
                got = M.manual_step(sched2, eps, ts[j], prev, x, z[j], cfg["schedule"]["clip_sample_range"])
                worst = max(worst, float((want - got).abs().max()))
                x = want
        trace["formula_max_abs_diff"] = worst
        if worst > 1e-6:
            raise AssertionError(f"diffusers step and SPEC formula differ by {worst}")
        if not torch.equal(x, x0):
            raise AssertionError("replayed sampling differs from the first run")
    return x0, trace, sched


# The MTP baseline on small_a, trained on L + M only: (config, modes, hidden, modalities).
MTP_FIXTURES = {"mtp_small_a": ("small_a", 4, 24, "LM")}


def export_mtp(name: str, out_dir: Path, init_seed: int) -> dict:
    """MTP head + modality masking: PyTorch sees the masked channels as zeros; the stored `bev` is
    NOT masked, so the engine has to apply the checkpoint's `modalities` itself."""
    cfg_name, modes, hidden, modalities = MTP_FIXTURES[name]
    cfg = copy.deepcopy(CONFIGS[cfg_name])
    cfg["mtp"] = {"modes": modes, "hidden": hidden}
    cfg["modalities"] = modalities
    M.validate_config(cfg)
    net = M.TopoDiffuser(cfg).eval()
    init_weights.init_state_dict(net, init_seed)
    H0, W0 = cfg["bev"]["height"], cfg["bev"]["width"]
    bev = torch.from_numpy(init_weights.synthetic_bev(init_seed, H0, W0))
    seen = bev.clone()
    seen[[c for c in range(5) if c not in M.MODALITIES[modalities]]] = 0
    with torch.inference_mode():
        road, c = net.encode(seen)
        deltas, logits = net.mtp(c)
        traj = M.decode_traj(cfg, deltas[0])
        unmasked = net.mtp(net.encode(bev)[1])[0]
    if torch.equal(unmasked, deltas):
        raise AssertionError("masking the unused channels changed nothing: the fixture would not test it")
    out = {"bev": bev, "road_map": road[0], "c": c[0], "mtp_x0_norm": deltas[0], "mtp_logits": logits[0], "traj": traj}
    tensors = {k: v.detach().clone() for k, v in net.state_dict().items()}
    for k, v in out.items():
        if not torch.isfinite(v).all():
            raise AssertionError(f"{name}: `{k}` is not finite")
        tensors[k] = v.detach().clone().contiguous()
    meta = {"format": "topodiffuser-golden/1", "config": M.config_json(cfg), "samples": str(modes), "init_seed": str(init_seed),
            "weights_inline": "true", "torch_version": torch.__version__, "made_by": "train/export_goldens.py"}
    from safetensors.torch import save_file

    path = out_dir / f"golden_{name}.safetensors"
    save_file(tensors, str(path), metadata=meta)
    return {"bytes": path.stat().st_size, "logits": logits[0].tolist(), "traj_absmax": float(traj.abs().max())}


def export(name: str, out_dir: Path, init_seed: int, noise_seed: int, f64_report: bool = False) -> dict:
    cfg_name, K, steps, inline = FIXTURES[name]
    cfg = copy.deepcopy(CONFIGS[cfg_name])
    M.validate_config(cfg)
    T = cfg["waypoints"]
    net = M.TopoDiffuser(cfg).eval()
    init_weights.init_state_dict(net, init_seed)
    H0, W0 = cfg["bev"]["height"], cfg["bev"]["width"]
    bev_np = init_weights.synthetic_bev(init_seed, H0, W0)
    x_T_np, z_np = sampler_noise(noise_seed, steps, K, T)
    bev, x_T, z = torch.from_numpy(bev_np), torch.from_numpy(x_T_np), torch.from_numpy(z_np)

    with torch.inference_mode():
        x0, trace, sched = run_sampler(net, cfg, bev, K, steps, x_T, z)
        traj = M.decode_traj(cfg, x0)
        # The noise must matter: a different z gives a different sample (when any step adds noise).
        if steps > 1:
            x0_alt = net.sample(bev, K, steps, x_T, z * 0.5, scheduler=M.make_scheduler(cfg))
            if torch.equal(x0_alt, x0):
                raise AssertionError("injected noise had no effect")
    ts = trace["timesteps"]
    ratio = cfg["schedule"]["num_train_timesteps"] // steps
    want_ts = [(steps - 1 - j) * ratio for j in range(steps)]
    assert ts.tolist() == want_ts, (ts.tolist(), want_ts)

    road, c, eps0 = trace["road_map"], trace["c"], trace["eps0"]
    H1, W1 = M.road_size(cfg)
    assert tuple(road.shape) == (1, H1, W1) and tuple(c.shape) == (M.cond_dim(cfg),)
    out = {
        "bev": bev,
        "x_T": x_T,
        "z": z,
        "road_map": road,
        "c": c,
        "eps0": eps0,
        "x0_norm": x0,
        "traj": traj,
        "timesteps": ts.to(torch.int64),
        "alphas_cumprod": sched.alphas_cumprod.to(torch.float32),
    }
    chk, bits = rng_check()
    out["rng_check"] = torch.from_numpy(chk)
    out["rng_check_bits"] = torch.from_numpy(bits.copy())
    for k, v in out.items():
        if v.is_floating_point() and not torch.isfinite(v).all():
            raise AssertionError(f"{name}: `{k}` is not finite")
    if not inline:
        del out["bev"]  # Rust regenerates it from init_seed
    tensors = {}
    if inline:
        for k, v in net.state_dict().items():
            tensors[k] = v.detach().clone()
    for k, v in out.items():
        if k in tensors:
            raise AssertionError(f"fixture tensor `{k}` collides with a weight name")
        tensors[k] = v.detach().clone().contiguous()

    stats = {
        "road_min": float(road.min()),
        "road_max": float(road.max()),
        "road_mean": float(road.mean()),
        "road_saturated_frac": float(((road < 1e-4) | (road > 1 - 1e-4)).float().mean()),
        "c_std": float(c.std()),
        "c_absmax": float(c.abs().max()),
        "eps0_std": float(eps0.std()),
        "x0_clipped_frac": float((x0.abs() >= 0.999999).float().mean()),
        "x0_std": float(x0.std()),
        "traj_absmax": float(traj.abs().max()),
        "formula_max_abs_diff": trace["formula_max_abs_diff"],
        "noise_calls": trace["noise_calls"],
        "timesteps": ts.tolist(),
    }
    if f64_report:
        stats.update(f64_deviation(net, cfg, bev, K, steps, x_T, z, out))

    meta = {
        "format": "topodiffuser-golden/1",
        "config": M.config_json(cfg),
        "steps": str(steps),
        "samples": str(K),
        "init_seed": str(init_seed),
        "noise_seed": str(noise_seed),
        "weights_inline": "true" if inline else "false",
        "torch_version": torch.__version__,
        "made_by": "train/export_goldens.py",
    }
    from safetensors.torch import save_file

    path = out_dir / f"golden_{name}.safetensors"
    save_file(tensors, str(path), metadata=meta)
    stats["bytes"] = path.stat().st_size
    verify_file(path, name)
    return stats


def f64_deviation(net, cfg, bev, K, steps, x_T, z, out) -> dict:
    """How far the float32 golden is from the same computation in float64 (tolerance guidance)."""
    net64 = copy.deepcopy(net).double()
    net64.unet.diffusion_step_encoder[0].compute_dtype = torch.float64
    with torch.inference_mode():
        road, c = net64.encode(bev.double())
        x = x_T.double()
        sched = M.make_scheduler(cfg)
        sched.set_timesteps(steps)
        state = {"calls": 0}
        cK = c.expand(K, -1)
        with M.injected_noise(state):
            for j, t in enumerate(sched.timesteps):
                eps = net64.denoise(x, t, cK)
                if j == 0:
                    eps0 = eps
                state["z"] = z[j].double()
                x = sched.step(eps, t, x).prev_sample
        traj = M.decode_traj(cfg, x.float()).double()

    def rel(a, b):
        return float((a.double() - b).abs().max() / b.abs().max().clamp_min(1e-30))

    return {
        "f64_rel_road": rel(out["road_map"], road[0]),
        "f64_rel_c": rel(out["c"], c[0]),
        "f64_rel_eps0": rel(out["eps0"], eps0),
        "f64_abs_x0": float((out["x0_norm"].double() - x).abs().max()),
        "f64_abs_traj_m": float((out["traj"].double() - traj).abs().max()),
    }


def verify_file(path: Path, name: str) -> None:
    """Reload: metadata parses, and (inline) the stored weights reproduce the stored outputs."""
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        meta = f.metadata()
        keys = set(f.keys())
        get = f.get_tensor
        cfg = json.loads(meta["config"])
        M.validate_config(cfg)
        K, steps = int(meta["samples"]), int(meta["steps"])
        net = M.TopoDiffuser(cfg).eval()
        if meta["weights_inline"] == "true":
            net.load_state_dict({k: get(k) for k in net.state_dict()}, strict=True)
            bev = get("bev")
        else:
            init_weights.init_state_dict(net, int(meta["init_seed"]))
            assert "bev" not in keys
            bev = torch.from_numpy(
                init_weights.synthetic_bev(int(meta["init_seed"]), cfg["bev"]["height"], cfg["bev"]["width"])
            )
        with torch.inference_mode():
            x0 = net.sample(bev, K, steps, get("x_T"), get("z"))
            road, c = net.encode(bev)
        assert torch.equal(x0, get("x0_norm")), f"{name}: reload does not reproduce x0_norm"
        assert torch.equal(c[0], get("c")) and torch.equal(road[0], get("road_map"))
        x_T_np, z_np = sampler_noise(int(meta["noise_seed"]), steps, K, cfg["waypoints"])
        assert np.array_equal(get("x_T").numpy(), x_T_np) and np.array_equal(get("z").numpy(), z_np)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(HERE.parent / "tests" / "fixtures"))
    ap.add_argument("--only", nargs="*", default=None, help="fixture names (default: all)")
    ap.add_argument("--init-seed", type=int, default=INIT_SEED)
    ap.add_argument("--noise-seed", type=int, default=NOISE_SEED)
    ap.add_argument("--f64-report", action="store_true", help="also measure float32-vs-float64 deviation")
    ap.add_argument("--print-configs", action="store_true", help="print each config's JSON and exit")
    a = ap.parse_args()
    torch.set_num_threads(2)
    torch.manual_seed(0)
    if a.print_configs:
        for c in CONFIGS.values():
            print(M.config_json(c))
        return
    M.check_upstream_names()
    out_dir = Path(a.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    total = 0
    for name in a.only or [*FIXTURES, *MTP_FIXTURES]:
        if name in MTP_FIXTURES:
            s = export_mtp(name, out_dir, a.init_seed)
        else:
            s = export(name, out_dir, a.init_seed, a.noise_seed, a.f64_report)
        total += s["bytes"]
        print(name, json.dumps(s))
    print(f"total {total} bytes")


if __name__ == "__main__":
    main()
