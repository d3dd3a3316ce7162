"""Latency-scaling plots from `topodiffuser bench --json` files: p50 against K and against steps,
one line per backend x preset (dotted: the denoising loop alone; PyTorch eager dashed where the
run had `--peer`), plus a fitted cost model per line printed to stdout (least squares of
p50 = a + b·steps, or a + b·K).

Usage: plot_bench.py OUT_DIR BENCH.json [BENCH.json ...]
Writes OUT_DIR/latency_vs_samples.png and OUT_DIR/latency_vs_steps.png.
"""

import json
import sys
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def series(rows, fixed_key, fixed_val, x_key):
    """{label: [(x, p50_ms)]} for rows with rows[fixed_key] == fixed_val, ours and the peer's."""
    out = defaultdict(list)
    for r in rows:
        if r[fixed_key] != fixed_val:
            continue
        name = r["backend"].split(" (")[0]
        if name == "gpu":
            adapter = r["backend"][len("gpu ("):]
            name = "gpu: lavapipe (software)" if "llvmpipe" in adapter else "gpu: " + adapter.split(" (")[0]
        out[f"{name}, {r['preset']}"].append((r[x_key], 1e3 * r["p50_s"]))
        if r.get("denoise_p50_s") == r.get("denoise_p50_s"):  # not NaN (GPU without timestamps)
            out[f"{name}, {r['preset']}: denoising loop"].append((r[x_key], 1e3 * r["denoise_p50_s"]))
        for p in r.get("peer") or []:
            if p.get("p50_s") is not None:
                out[f"PyTorch {p['mode']}, {r['preset']}"].append((r[x_key], 1e3 * p["p50_s"]))
    return {k: sorted(v) for k, v in out.items()}


def fit(points):
    """Least-squares a + b·x over the points; None with fewer than two distinct x."""
    xs, ys = [p[0] for p in points], [p[1] for p in points]
    if len(set(xs)) < 2:
        return None
    n, mx, my = len(xs), sum(xs) / len(xs), sum(ys) / len(ys)
    b = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)
    return my - b * mx, b


def plot(rows, fixed_key, fixed_vals, x_key, xlabel, path):
    fig, axes = plt.subplots(1, len(fixed_vals), figsize=(6 * len(fixed_vals), 4.2), squeeze=False)
    for ax, fv in zip(axes[0], fixed_vals):
        for label, pts in series(rows, fixed_key, fv, x_key).items():
            style = "--" if label.startswith("PyTorch") else ":" if label.endswith("loop") else "-"
            ax.plot([p[0] for p in pts], [p[1] for p in pts], style, marker="o", label=label)
            f = fit(pts)
            if f:
                print(f"{path.stem} [{fixed_key} = {fv}] {label}: p50 ≈ {f[0]:.1f} ms + {f[1]:.3f} ms per {x_key[:-1] if x_key.endswith('s') else x_key}")
        ax.set_xscale("log")
        ax.set_yscale("log")
        xs = sorted({r[x_key] for r in rows if r[fixed_key] == fv})
        ax.set_xticks(xs, [str(x) for x in xs])
        ax.set_xlabel(xlabel)
        ax.set_ylabel("p50 latency per prediction (ms)")
        ax.set_title(f"{fixed_key} = {fv}")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print("wrote", path)


def main():
    out = Path(sys.argv[1])
    rows = [r for f in sys.argv[2:] for r in json.loads(Path(f).read_text())]
    out.mkdir(parents=True, exist_ok=True)
    steps = sorted({r["steps"] for r in rows})
    ks = sorted({r["samples"] for r in rows})
    plot(rows, "steps", [s for s in (10, 100) if s in steps] or steps[:1], "samples", "samples K", out / "latency_vs_samples.png")
    plot(rows, "samples", [k for k in (1, 5) if k in ks] or ks[:1], "steps", "denoising steps N", out / "latency_vs_steps.png")


if __name__ == "__main__":
    main()
