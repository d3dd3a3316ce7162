"""Trained-weights parity fixture: PyTorch outputs of an exported checkpoint on real dataset scenes.

    /work/venv-torch/bin/python train/export_parity.py --weights weights/compact.safetensors \\
        --data D --out tests/fixtures/trained_parity.safetensors [--samples 5] [--steps 10] [--n-scenes 2]

The network is built only from the weights file (config from its `__metadata__`). Scenes are taken
from D's test split, evenly spaced (first and last for 2); their BEV PNGs are dequantised as
value = u8 / 255 (float32) and, for an ablation checkpoint (`modalities` L or LM), the dropped
channels are zeroed exactly as in training, so `bev_i` is the network's actual input. x_T and z come
from train/rng.py exactly as in export_goldens.py (x_T = noise step 0, z[j] = noise step j+1,
row = k, element = t*2 + d), shared by all scenes. Sampling is diffusers' DDPMScheduler (SPEC §5),
float32, eval mode, 2 threads; every step is cross-checked against SPEC §5's formula.

Tensors (i = 0 .. n_scenes-1):
    bev_i        [5, H0, W0]  f32   network input
    road_map_i   [1, H1, W1]  f32   sigmoid road map
    c_i          [cond_dim]   f32   condition vector
    eps0_i       [K, T, 2]    f32   first denoiser output
    x0_norm_i    [K, T, 2]    f32   final sample, normalised deltas
    traj_i       [K, T, 2]    f32   decoded waypoints, metres (ego frame)
    gt_i         [T, 2]       f32   ground-truth future of the scene (metres), for reference
    x_T          [K, T, 2]    f32
    z            [N, K, T, 2] f32
    timesteps    [N]          i64
Metadata: format, steps, samples, n_scenes, noise_seed, scene_ids (JSON list), modalities,
weights_file, weights_sha256, config (the weights' config JSON), torch_version, made_by.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import dataset as D  # noqa: E402
import export_goldens as G  # noqa: E402
import model as M  # noqa: E402

def load_weights(path: Path):
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        meta = f.metadata() or {}
        if "config" not in meta:
            raise SystemExit(f"error: {path}: no `config` in __metadata__")
        cfg = json.loads(meta["config"])
        M.validate_config(cfg)
        net = M.TopoDiffuser(cfg).eval()
        want = net.state_dict()
        missing = [k for k in want if k not in f.keys()]
        if missing:
            raise SystemExit(f"error: {path}: missing tensors {missing[:5]}")
        net.load_state_dict({k: f.get_tensor(k).to(want[k].dtype) for k in want}, strict=True)
    return net, cfg, meta


def pick_scenes(root: Path, meta: dict, n: int) -> list[tuple[str, dict]]:
    recs = [(s, r) for s in meta["splits"]["test"] for r in D.read_records(root, s)]
    if not recs:
        raise SystemExit(f"error: {root}: the test split has no samples")
    n = min(n, len(recs))
    idx = sorted({int(round(i * (len(recs) - 1) / max(1, n - 1))) for i in range(n)})
    return [recs[i] for i in idx]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--out", default=str(HERE.parent / "tests" / "fixtures" / "trained_parity.safetensors"))
    ap.add_argument("--samples", type=int, default=5)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--n-scenes", type=int, default=2)
    ap.add_argument("--noise-seed", type=int, default=G.NOISE_SEED)
    a = ap.parse_args()
    torch.set_num_threads(2)
    wpath, root = Path(a.weights), Path(a.data)
    net, cfg, wmeta = load_weights(wpath)
    modalities = wmeta.get("modalities", "LMH")
    channels = M.MODALITIES[modalities]
    try:
        dmeta = D.read_meta(root)
    except D.DatasetError as e:
        raise SystemExit(f"error: {e}")
    why = D.grid_mismatch(dmeta["config"], cfg)
    if why:
        raise SystemExit(f"error: the dataset's grid is not the weights' ({why})")
    H0, W0 = cfg["bev"]["height"], cfg["bev"]["width"]
    K, N, T = a.samples, a.steps, cfg["waypoints"]
    if not 1 <= N <= cfg["schedule"]["num_train_timesteps"]:
        raise SystemExit(f"error: --steps must be 1..{cfg['schedule']['num_train_timesteps']}")
    x_T_np, z_np = G.sampler_noise(a.noise_seed, N, K, T)
    x_T, z = torch.from_numpy(x_T_np), torch.from_numpy(z_np)
    if net.is_mtp:
        K, N = cfg["mtp"]["modes"], 0  # no sampling: the fixture holds every mode

    tensors: dict[str, torch.Tensor] = {} if net.is_mtp else {"x_T": x_T, "z": z}
    ids = []
    for i, (seq, rec) in enumerate(pick_scenes(root, dmeta, a.n_scenes)):
        u8 = D.decode_png(D.png_path(root, seq, "bev", rec["frame"]))
        if u8.shape != (5 * H0, W0):
            raise SystemExit(f"error: {seq}/{rec['frame']}: BEV PNG is {u8.shape[1]}x{u8.shape[0]}, expected {W0}x{5 * H0}")
        bev = torch.from_numpy(D.dequantise(u8).reshape(5, H0, W0).copy())
        for c in range(5):
            if c not in channels:
                bev[c] = 0
        gt = torch.tensor(rec["future"], dtype=torch.float32)
        if net.is_mtp:  # the MTP baseline: one pass, all M modes in the head's order, and their logits
            with torch.inference_mode():
                road, c = net.encode(bev)
                deltas, logits = net.mtp(c)
                traj = M.decode_traj(cfg, deltas[0])
            out = {"bev": bev, "road_map": road[0], "c": c[0], "mtp_x0_norm": deltas[0], "mtp_logits": logits[0],
                   "traj": traj, "gt": gt}
            trace = {"road_map": road[0], "c": c[0], "formula_max_abs_diff": 0.0}
        else:
            with torch.inference_mode():
                x0, trace, sched = G.run_sampler(net, cfg, bev, K, N, x_T, z)
                traj = M.decode_traj(cfg, x0)
            tensors["timesteps"] = trace["timesteps"].to(torch.int64)
            out = {"bev": bev, "road_map": trace["road_map"], "c": trace["c"], "eps0": trace["eps0"], "x0_norm": x0,
                   "traj": traj, "gt": gt}
        for k, v in out.items():
            v = v.detach().clone().contiguous()
            if not torch.isfinite(v).all():
                raise SystemExit(f"error: scene {i}: `{k}` is not finite")
            tensors[f"{k}_{i}"] = v
        ids.append(rec.get("id", f"{seq}_{int(rec['frame']):06d}"))
        err = (traj - out["gt"][None]).norm(dim=-1)
        print(f"scene {i} {ids[-1]}: road mean {float(trace['road_map'].mean()):.3f}, |c| max {float(trace['c'].abs().max()):.3f}, "
              f"minADE{K} {float(err.mean(1).min()):.2f} m, minFDE{K} {float(err[:, -1].min()):.2f} m "
              f"(SPEC-formula check {trace['formula_max_abs_diff']:.1e})")

    meta = {
        "format": "topodiffuser-trained-parity/1",
        "steps": str(N),
        "samples": str(K),
        "n_scenes": str(len(ids)),
        "noise_seed": str(a.noise_seed),
        "scene_ids": json.dumps(ids),
        "modalities": modalities,
        "head": "mtp" if net.is_mtp else "diffusion",
        "weights_file": wpath.name,
        "weights_sha256": hashlib.sha256(wpath.read_bytes()).hexdigest(),
        "config": wmeta["config"],
        "dataset": str(root.resolve()),
        "torch_version": torch.__version__,
        "made_by": "train/export_parity.py",
    }
    from safetensors.torch import save_file

    outp = Path(a.out)
    outp.parent.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(outp), metadata=meta)
    # Reload and reproduce from the file alone.
    from safetensors import safe_open

    with safe_open(str(outp), "pt") as f:
        for i in range(len(ids)):
            with torch.inference_mode():
                if net.is_mtp:
                    deltas = net.mtp(net.encode(f.get_tensor(f"bev_{i}"))[1])[0][0]
                    assert torch.equal(deltas, f.get_tensor(f"mtp_x0_norm_{i}")), "reload does not reproduce the modes"
                else:
                    x0 = net.sample(f.get_tensor(f"bev_{i}"), K, N, f.get_tensor("x_T"), f.get_tensor("z"))
                    assert torch.equal(x0, f.get_tensor(f"x0_norm_{i}")), "reload does not reproduce x0_norm"
    print(f"wrote {outp} ({outp.stat().st_size} bytes): {len(ids)} scenes {ids}, K {K}, N {N}, weights sha256 "
          f"{meta['weights_sha256'][:16]}…")


if __name__ == "__main__":
    main()
