"""Plots of `topodiffuser eval --json` ablations: minADE / FDE / HitRate / HD against steps and K,
and the input-modality ablation from one eval JSON per checkpoint.

Usage: plot_results.py RESULTS.json OUT_DIR   (writes ablation_steps.png and ablation_samples.png)
       plot_results.py --modalities OUT_DIR L=eval_L.json LM=eval_LM.json LMH=eval_LMH.json
           (writes ablation_modalities.png and prints the markdown table)
"""

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def plot(rows, key, label, path):
    xs = [r[key] for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    for ax, (metric, name) in zip(axes, [(("min_ade", "min_fde", "hd"), "metres"), (("hit_rate",), "HitRate (2 m)"), (None, "ms")]):
        if metric is None:
            ax.plot(xs, [1e3 * (r["time_s"] or 0) for r in rows], "o-", color="k")
            ax.set_title("time per prediction (CPU)")
        else:
            for m in metric:
                ax.plot(xs, [r["paper"][m] for r in rows], "o-", label=m.replace("min_", "min").replace("_", " "))
            if len(metric) > 1:
                ax.legend()
            ax.set_title(name)
        ax.set_xscale("log", base=2)
        ax.set_xticks(xs, [str(x) for x in xs])
        ax.set_xlabel(label)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print("wrote", path)


def modalities(out: Path, specs: list[str]):
    """One eval JSON per modality set; the learned method's rows (the first row of each sequence)."""
    runs = []
    for spec in specs:
        name, path = spec.split("=", 1)
        rows = json.loads(Path(path).read_text())["table"]
        learned = [r for r in rows if r["method"].startswith(("TopoDiffuser", "MTP"))]
        runs.append((name, {r["sequence"]: r for r in learned if r["method"].startswith("TopoDiffuser")}))
    seqs = sorted({s for _, by in runs for s in by})
    print("| inputs | seq | scenes | FDE (m) | minADE (m) | HitRate (2 m) | HD (m) | upstream FDE | upstream minADE |")
    print("|---|---|---|---|---|---|---|---|---|")
    for s in seqs:
        for name, by in runs:
            r = by[s]
            p, u = r["paper"], r["upstream"]
            print(f"| {name} | {s} | {p['scenes']} | {p['min_fde']:.3f} | {p['min_ade']:.3f} | {p['hit_rate']:.3f} | {p['hd']:.3f} | {u['min_fde']:.3f} | {u['min_ade']:.3f} |")
    fig, axes = plt.subplots(1, 4, figsize=(14, 3.4))
    width = 0.8 / len(runs)
    for ax, (m, title) in zip(axes, [("min_fde", "FDE (m)"), ("min_ade", "minADE (m)"), ("hit_rate", "HitRate (2 m)"), ("hd", "HD (m)")]):
        for i, (name, by) in enumerate(runs):
            ax.bar([j + i * width for j in range(len(seqs))], [by[s]["paper"][m] for s in seqs], width, label=name)
        ax.set_xticks([j + width * (len(runs) - 1) / 2 for j in range(len(seqs))], seqs)
        ax.set_title(title)
        ax.grid(alpha=0.3, axis="y")
    axes[0].legend(title="inputs")
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / "ablation_modalities.png", dpi=110)
    print("wrote", out / "ablation_modalities.png")


def main():
    if sys.argv[1] == "--modalities":
        modalities(Path(sys.argv[2]), sys.argv[3:])
        return
    doc = json.loads(Path(sys.argv[1]).read_text())
    out = Path(sys.argv[2])
    out.mkdir(parents=True, exist_ok=True)
    if doc.get("ablation_steps"):
        plot(doc["ablation_steps"], "steps", "denoising steps", out / "ablation_steps.png")
    if doc.get("ablation_samples"):
        plot(doc["ablation_samples"], "samples", "samples K", out / "ablation_samples.png")


if __name__ == "__main__":
    main()
