"""The PyTorch peer of `topodiffuser bench`: times a full prediction of the same weights.

Usage: bench_peer.py --weights W.safetensors --samples K --steps N [--iters 20] [--warmup 2]
       [--mode eager|compile] [--threads 2] [--device cpu|cuda]
       bench_peer.py --check [--device cpu|cuda]
`--check` imports what a run needs (torch, numpy, safetensors, diffusers), checks the device and
prints one JSON line, {"torch", "device"} or {"error"}: `topodiffuser bench --peer` runs it
before its first configuration. Otherwise it prints one JSON line: {"mode", "device", "samples",
"steps", "iters", "p50_s", "p99_s", "max_s", "encoder_p50_s"}. Eager runs train/model.py under
torch.inference_mode with diffusers' DDPMScheduler, exactly like the goldens; `compile` wraps the
encoder and the U-Net in torch.compile (reported as an error line if compilation fails on this
machine). With `--device cuda` the network, its inputs and the noise live on the GPU, and each
timed span ends with torch.cuda.synchronize(), so it holds the GPU's work and not only its launch.
"""

import argparse
import json
import math
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
try:
    import torch

    import init_weights
    import model as M
except ImportError as e:  # `--check` reports it; a run stops on it
    MISSING = e
else:
    MISSING = None


def load_weights(path: Path):
    """train/model.py's network from a weights file (config in metadata); BatchNorm counters
    (`num_batches_tracked`), which the engine neither needs nor writes, may be absent."""
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        cfg = json.loads((f.metadata() or {})["config"])
        net = M.TopoDiffuser(cfg).eval()
        state = net.state_dict()
        missing = [k for k in state if k not in f.keys() and not k.endswith("num_batches_tracked")]
        if missing:
            raise SystemExit(f"error: {path}: missing tensors {missing[:5]}")
        state.update({k: f.get_tensor(k).to(state[k].dtype) for k in f.keys() if k in state})
        net.load_state_dict(state, strict=True)
    return net, cfg


def quantile(v, q):
    s = sorted(v)
    return s[min(len(s), max(1, math.ceil(q * len(s)))) - 1]


def check(device: str):
    """One JSON line: what a run on `device` would use, or why it cannot run."""
    try:
        if MISSING is not None:
            raise MISSING
        import diffusers  # noqa: F401  (make_scheduler's, imported there on first use)
        import safetensors  # noqa: F401
    except ImportError as e:
        print(json.dumps({"error": f"{e} (train/torch-venv.sh installs what the peer needs)"}))
        return
    if device == "cuda" and not torch.cuda.is_available():
        print(json.dumps({"error": "torch sees no CUDA device"}))
        return
    print(json.dumps({"torch": torch.__version__, "device": device}))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--check", action="store_true")
    ap.add_argument("--weights")
    ap.add_argument("--samples", type=int)
    ap.add_argument("--steps", type=int)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--mode", choices=["eager", "compile"], default="eager")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    a = ap.parse_args()
    if a.check:
        check(a.device)
        return
    if a.weights is None or a.samples is None or a.steps is None:
        ap.error("--weights, --samples and --steps are required (or --check)")
    if MISSING is not None:
        raise MISSING
    torch.set_num_threads(a.threads)
    if a.device == "cuda" and not torch.cuda.is_available():
        print(json.dumps({"mode": a.mode, "device": a.device, "error": "torch sees no CUDA device"}))
        return
    dev = torch.device(a.device)
    net, cfg = load_weights(Path(a.weights))
    net = net.to(dev)
    h, w, t = cfg["bev"]["height"], cfg["bev"]["width"], cfg["waypoints"]
    g = torch.Generator().manual_seed(0)
    # The raster `topodiffuser bench` feeds (bev::synthetic, seed 0): normals clipped to 0-1.
    bev = torch.from_numpy(init_weights.synthetic_bev(0, h, w))[None].to(dev)
    x_t = torch.randn(a.samples, t, 2, generator=g).to(dev)
    z = torch.randn(a.steps, a.samples, t, 2, generator=g).to(dev)

    def now():
        if a.device == "cuda":
            torch.cuda.synchronize()
        return time.perf_counter()

    if a.mode == "compile":
        try:
            net.backbone = torch.compile(net.backbone)
            net.header.waypoint_predictor.noise_pred_net = torch.compile(net.header.waypoint_predictor.noise_pred_net)
        except Exception as e:  # noqa: BLE001
            print(json.dumps({"mode": a.mode, "device": a.device, "error": str(e)[:200]}))
            return
    sched = M.make_scheduler(cfg)
    times, enc = [], []
    with torch.inference_mode():
        if a.mode == "compile":  # compilation happens on the first call: report its failure as a row
            try:
                t0 = now()
                net.sample(bev, a.samples, a.steps, x_t, z, scheduler=sched)
                compile_s = now() - t0
            except Exception as e:  # noqa: BLE001
                print(json.dumps({"mode": a.mode, "device": a.device, "error": f"{type(e).__name__}: {str(e)[:200]}"}))
                return
            print(f"torch.compile: first call {compile_s:.1f} s", file=sys.stderr)
        for i in range(a.warmup + a.iters):
            t0 = now()
            net.encode(bev)
            t1 = now()
            net.sample(bev, a.samples, a.steps, x_t, z, scheduler=sched)
            t2 = now()
            if i >= a.warmup:
                # `sample` encodes again, so the prediction's time is t2 - t1.
                times.append(t2 - t1)
                enc.append(t1 - t0)
    print(json.dumps({"mode": a.mode, "device": a.device, "samples": a.samples, "steps": a.steps, "iters": a.iters, "p50_s": quantile(times, 0.5),
                      "p99_s": quantile(times, 0.99), "max_s": max(times), "encoder_p50_s": quantile(enc, 0.5)}))


if __name__ == "__main__":
    main()
