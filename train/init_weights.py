"""The deterministic random initialiser shared with Rust (keep both sides exactly the same rule).

For each state-dict tensor `name` of shape S (float32), n = init_normals(seed, name, numel(S))
reshaped to S in C order; then, in float64 of those float32 values, by the name's suffix:

    num_batches_tracked          int64 scalar 0
    running_mean                 0.1 * n
    running_var                  exp(0.25 * n)
    bias                         0.1 * n
    weight, len(S) == 1          1 + 0.1 * n            (BatchNorm / GroupNorm gamma)
    weight, len(S) >= 2          n / sqrt(prod(S[1:]))  (conv, deconv [in,out,k..], linear)

rounded once to float32. The synthetic input is `bev` = init_normals(seed, "input.bev", 5*H0*W0)
clipped to [0, 1] (the raster's range, which the engine's predictor enforces) and reshaped to
[5, H0, W0]; Rust's `bev::synthetic` is the same, bit for bit. Usage:

    python train/init_weights.py --config paper --seed 1 --out weights/random_paper.safetensors
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import rng  # noqa: E402


def init_tensor(seed: int, name: str, shape: tuple[int, ...]) -> np.ndarray:
    """The value of one state-dict tensor under the init rule (float32, or int64 for num_batches_tracked)."""
    shape = tuple(int(s) for s in shape)
    if name.endswith("num_batches_tracked"):
        return np.zeros(shape, dtype=np.int64)
    numel = int(np.prod(shape)) if shape else 1
    n = rng.init_normals(seed, name, numel).reshape(shape).astype(np.float64)
    if name.endswith("running_mean"):
        v = 0.1 * n
    elif name.endswith("running_var"):
        v = np.exp(0.25 * n)
    elif name.endswith("bias"):
        v = 0.1 * n
    elif name.endswith("weight") and len(shape) == 1:
        v = 1.0 + 0.1 * n
    elif name.endswith("weight") and len(shape) >= 2:
        v = n / math.sqrt(float(np.prod(shape[1:])))
    else:
        raise ValueError(f"init rule has no case for tensor `{name}` of shape {shape}")
    return v.astype(np.float32)


def init_state_dict(model, seed: int) -> dict:
    """Fill `model` (a train.model.TopoDiffuser) in place by the rule; returns the numpy state dict."""
    import torch

    out = {}
    sd = model.state_dict()
    for name, t in sd.items():
        arr = init_tensor(seed, name, tuple(t.shape))
        out[name] = arr
        with torch.no_grad():
            t.copy_(torch.from_numpy(arr))
    return out


def synthetic_bev(seed: int, height: int, width: int, channels: int = 5) -> np.ndarray:
    normals = rng.init_normals(seed, "input.bev", channels * height * width)
    return np.clip(normals, np.float32(0.0), np.float32(1.0)).reshape(channels, height, width)


def main() -> None:
    import torch
    from safetensors.torch import save_file

    import model as M

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="paper", help="preset name, JSON string or path")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    torch.set_num_threads(2)
    cfg = M.load_config(a.config)
    net = M.TopoDiffuser(cfg)
    init_state_dict(net, a.seed)
    tensors = {k: v.contiguous() for k, v in net.state_dict().items()}
    meta = {"format": "topodiffuser-weights/1", "config": M.config_json(cfg), "trained": "false",
            "source": f"train/init_weights.py seed {a.seed}"}
    save_file(tensors, a.out, metadata=meta)
    print(f"wrote {a.out}: {len(tensors)} tensors")


if __name__ == "__main__":
    main()
