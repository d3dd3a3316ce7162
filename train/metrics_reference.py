"""Independent numpy/scipy check of the metric fixture in tests/metrics_hand_computed.rs.

What it checks
--------------
`tests/metrics_hand_computed.rs` (`CASES`, test `numpy_reference_cases`) stores six scenes with
their expected metric values as f64 bit patterns. This script reads those literals with a small
regex reader (nothing from the Rust build is used), recomputes every value with numpy and scipy,
and compares them bit for bit:

* per sample: the upstream lateral ADE / FDE / MAX of `interp_l2_distance(pred, gt, samples=20)`
  and the symmetric Hausdorff distance of `hausdorff_dist(pred, gt)` (two scipy
  `directed_hausdorff` calls), as in lidardet's `datasets/trajectory/utils.py`;
* the upstream greedy selection over the K samples, as in EI-Nav/TopoDiffuser
  `lidardet/datasets/trajectory/heatmap_dataset.py`, `HeatMapDataset.generate_prediction_dicts`:
  ADE, FDE, HD, the hit flag and the index of the last sample that overwrote the stored values;
* the paper definitions (docs/METRICS.md): minADE, minFDE over the samples with the Euclidean
  per-waypoint distance, min HD, and hit = [min_k max_t e^k_t < d].

The upstream logic is re-typed here from a reading of that code (not copied from it, and not
ported from src/metrics.rs); numpy's own `interp`, `linspace`, `mean`, `linalg.norm` and scipy's
`directed_hausdorff` do the arithmetic, so agreement means the Rust port reproduces numpy/scipy.
The hit threshold and resampling count are read from src/metrics.rs (`HIT_THRESHOLD_M`,
`UPSTREAM_SAMPLES`) and the options from the test body (`MetricOptions::upstream()` /
`::paper()`); the upstream variant uses upstream's hard-coded 2 m and 20 points and the script
fails if the Rust constants disagree with them.

It prints one line per case (OK, or the first mismatch with both values), the numpy/scipy/Python
versions used, and exits 1 on any mismatch (2 if the fixture cannot be parsed).

How to run (from the repository root; these are the commands used when it was written)
---------------------------------------------------------------------------------------
    python3 -m venv /tmp/venv-metrics
    /tmp/venv-metrics/bin/pip install numpy==2.4.6 scipy==1.17.1
    /tmp/venv-metrics/bin/python train/metrics_reference.py

With numpy 2.4.6, scipy 1.17.1 and Python 3.11.7 all six cases agree bit for bit. Other versions
may legitimately differ in the last bits (e.g. a changed summation or interp kernel).

This script is not part of CI (CI installs no Python packages); it is a manual, independent check
of the fixture. Options: `--repo PATH` (default: this file's parent's parent), `-v` prints every
recomputed value.
"""

from __future__ import annotations

import argparse
import math
import re
import struct
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy
from scipy.spatial.distance import directed_hausdorff

# Upstream's hard-coded values: `interp_l2_distance(traj, traj_ref, samples=20)` and
# `metric['MAX'] < 2` in generate_prediction_dicts.
UPSTREAM_SAMPLES_HARDCODED = 20
UPSTREAM_HIT_HARDCODED = 2.0


# ------------------------------------------------------------------------------------------------
# Bit patterns
# ------------------------------------------------------------------------------------------------

def u64_to_f64(u: int) -> float:
    return struct.unpack("<d", struct.pack("<Q", u))[0]


def f64_to_u64(x: float) -> int:
    return struct.unpack("<Q", struct.pack("<d", float(x)))[0]


def show(x: float) -> str:
    return f"0x{f64_to_u64(x):016x} ({float(x).hex()}, {float(x)!r})"


# ------------------------------------------------------------------------------------------------
# Reading the Rust sources
# ------------------------------------------------------------------------------------------------

HEX = r"0x[0-9a-fA-F]{16}"
PAIR_RE = re.compile(rf"\[\s*({HEX})\s*,\s*({HEX})\s*\]")
FIELDS = ("gt", "preds", "per_sample", "upstream", "upstream_hit", "upstream_selected", "paper", "paper_hit")


@dataclass
class Case:
    gt: np.ndarray                 # (T, 2) float64
    preds: list                    # K arrays (T, 2) float64
    per_sample: list               # K x [ADE, FDE, MAX, HD] as u64
    upstream: list                 # [ADE, FDE, HD] as u64
    upstream_hit: bool
    upstream_selected: int
    paper: list                    # [minADE, minFDE, min HD] as u64
    paper_hit: bool


class FixtureError(Exception):
    pass


def _traj(text: str) -> np.ndarray:
    pts = [[u64_to_f64(int(a, 16)), u64_to_f64(int(b, 16))] for a, b in PAIR_RE.findall(text)]
    if not pts:
        raise FixtureError(f"no waypoints in {text[:60]!r}")
    return np.array(pts, dtype=np.float64)


def _hex_list(text: str) -> list:
    return [int(h, 16) for h in re.findall(HEX, text)]


def _bool(text: str) -> bool:
    t = text.strip()
    if t not in ("true", "false"):
        raise FixtureError(f"expected a bool, got {t!r}")
    return t == "true"


def parse_cases(src: str) -> list:
    m = re.search(r"const\s+CASES\s*:\s*&\[\s*NumpyCase\s*\]\s*=\s*&\[(.*?)\n\];", src, re.S)
    if not m:
        raise FixtureError("`const CASES: &[NumpyCase] = &[ ... ];` not found")
    bodies = re.split(r"\bNumpyCase\s*\{", m.group(1))[1:]
    cases = []
    for n, body in enumerate(bodies):
        # Cut the literal into its fields: each runs from `name:` to the next field's `name:`.
        starts = []
        for f in FIELDS:
            fm = re.search(rf"(?<![A-Za-z_]){f}\s*:", body)
            if not fm:
                raise FixtureError(f"case {n}: field `{f}` not found")
            starts.append((fm.start(), fm.end(), f))
        starts.sort()
        raw = {}
        for i, (_, end, f) in enumerate(starts):
            stop = starts[i + 1][0] if i + 1 < len(starts) else len(body)
            raw[f] = body[end:stop].strip().rstrip(" \t\r\n,}")
        preds = [_traj(p) for p in re.findall(r"&\[((?:\s*\[\s*" + HEX + r"\s*,\s*" + HEX + r"\s*\]\s*,?)+)\s*\]",
                                              raw["preds"])]
        per_sample = [_hex_list(row) for row in re.findall(r"\[([^\[\]]*)\]", raw["per_sample"])]
        c = Case(
            gt=_traj(raw["gt"]),
            preds=preds,
            per_sample=per_sample,
            upstream=_hex_list(raw["upstream"]),
            upstream_hit=_bool(raw["upstream_hit"]),
            upstream_selected=int(raw["upstream_selected"]),
            paper=_hex_list(raw["paper"]),
            paper_hit=_bool(raw["paper_hit"]),
        )
        if not c.preds or any(p.shape != c.gt.shape for p in c.preds):
            raise FixtureError(f"case {n}: {len(c.preds)} samples, shapes {[p.shape for p in c.preds]} vs gt {c.gt.shape}")
        if len(c.per_sample) != len(c.preds) or any(len(r) != 4 for r in c.per_sample):
            raise FixtureError(f"case {n}: per_sample must be K={len(c.preds)} rows of 4")
        if len(c.upstream) != 3 or len(c.paper) != 3:
            raise FixtureError(f"case {n}: upstream/paper must have 3 values each")
        cases.append(c)
    if not cases:
        raise FixtureError("CASES is empty")
    return cases


def parse_rust_constants(metrics_src: str) -> dict:
    """HIT_THRESHOLD_M, UPSTREAM_SAMPLES and the threshold each MetricOptions constructor uses."""
    out = {}
    m = re.search(r"pub\s+const\s+HIT_THRESHOLD_M\s*:\s*f64\s*=\s*([0-9eE.+-_]+)\s*;", metrics_src)
    if not m:
        raise FixtureError("HIT_THRESHOLD_M not found in src/metrics.rs")
    out["HIT_THRESHOLD_M"] = float(m.group(1).replace("_", ""))
    m = re.search(r"pub\s+const\s+UPSTREAM_SAMPLES\s*:\s*usize\s*=\s*([0-9_]+)\s*;", metrics_src)
    if not m:
        raise FixtureError("UPSTREAM_SAMPLES not found in src/metrics.rs")
    out["UPSTREAM_SAMPLES"] = int(m.group(1).replace("_", ""))
    # `pub fn paper() -> Self { MetricOptions { variant: MetricVariant::Paper, hit_threshold_m: X } }`
    for ctor in ("paper", "upstream"):
        m = re.search(rf"pub\s+fn\s+{ctor}\s*\(\s*\)\s*->\s*Self\s*\{{\s*MetricOptions\s*\{{\s*variant\s*:\s*"
                      rf"MetricVariant::(\w+)\s*,\s*hit_threshold_m\s*:\s*([A-Za-z_0-9.]+)\s*\}}", metrics_src)
        if not m:
            raise FixtureError(f"MetricOptions::{ctor}() not found in src/metrics.rs")
        thr = m.group(2)
        value = out["HIT_THRESHOLD_M"] if thr == "HIT_THRESHOLD_M" else float(thr)
        out[f"{ctor}()"] = (m.group(1), value)
    # upstream_lateral must resample with UPSTREAM_SAMPLES.
    if not re.search(r"upstream_lateral_unchecked\(\s*pred\s*,\s*gt\s*,\s*UPSTREAM_SAMPLES\s*\)", metrics_src):
        raise FixtureError("`upstream_lateral` no longer calls upstream_lateral_unchecked(pred, gt, UPSTREAM_SAMPLES)")
    return out


def parse_test_options(test_src: str, consts: dict) -> dict:
    """The MetricOptions the test `numpy_reference_cases` compares `upstream` and `paper` under."""
    m = re.search(r"fn\s+numpy_reference_cases\s*\(\s*\)\s*\{(.*?)\n\}", test_src, re.S)
    if not m:
        raise FixtureError("test fn numpy_reference_cases not found")
    body = m.group(1)
    got = re.search(r"let\s+got\s*=\s*\[([^\]]*)\]", body)
    if not got or re.sub(r"\s", "", got.group(1)) != "r.errors.ade,r.errors.fde,r.errors.max,h":
        raise FixtureError("per-sample order in the test is not [ade, fde, max, hausdorff]")
    opts = {}
    for name in ("up", "pa"):
        om = re.search(rf"let\s+{name}\s*=\s*scene_metrics\(\s*&preds\s*,\s*&gt\s*,\s*&MetricOptions::(\w+)\(\)\s*\)", body)
        if not om or f"{om.group(1)}()" not in consts:
            raise FixtureError(f"`let {name} = scene_metrics(&preds, &gt, &MetricOptions::...())` not understood")
        opts[name] = consts[f"{om.group(1)}()"]
    if opts["up"][0] != "Upstream" or opts["pa"][0] != "Paper":
        raise FixtureError(f"unexpected variants in the test: {opts}")
    return {"upstream": opts["up"][1], "paper": opts["pa"][1]}


# ------------------------------------------------------------------------------------------------
# Upstream evaluation, re-typed (lidardet utils.py + heatmap_dataset.py)
# ------------------------------------------------------------------------------------------------

def upstream_lateral(pred: np.ndarray, gt: np.ndarray, samples: int) -> tuple:
    """interp_l2_distance: resample both along gt's dominant axis (chosen by gt's LAST point),
    at `samples` values linspace(min, max) of gt's coordinate; the other coordinate of each
    trajectory comes from np.interp over that trajectory's own waypoints (numpy does not check
    that xp increases). Returns (ADE, FDE, MAX) of the point-wise L2 over the resampled pairs."""
    end_x, end_y = gt[-1, 0], gt[-1, 1]
    dom, lat = (1, 0) if abs(end_y) > abs(end_x) else (0, 1)
    keys = np.linspace(np.min(gt[:, dom]), np.max(gt[:, dom]), samples)
    res_pred = np.empty((samples, 2))
    res_gt = np.empty((samples, 2))
    res_pred[:, dom] = keys
    res_gt[:, dom] = keys
    res_pred[:, lat] = np.interp(keys, pred[:, dom], pred[:, lat])
    res_gt[:, lat] = np.interp(keys, gt[:, dom], gt[:, lat])
    d = np.linalg.norm(res_pred - res_gt, axis=1)          # l2_distance
    return float(np.mean(d)), float(d[-1]), float(np.max(d))


def symmetric_hausdorff(a: np.ndarray, b: np.ndarray) -> float:
    """hausdorff_dist: the larger of the two directed Hausdorff distances (scipy)."""
    return float(max(directed_hausdorff(a, b)[0], directed_hausdorff(b, a)[0]))


def upstream_scene(preds: list, gt: np.ndarray, samples: int, hit_d: float) -> tuple:
    """generate_prediction_dicts' per-scene loop: visit the samples in order; one whose ADE, FDE
    or HD is strictly below the stored one, or that hits (MAX < 2) while no hit is stored,
    overwrites ALL stored values (ADE, FDE, HD and hit = MAX < 2). If nothing ever updates, the
    scene keeps np.zeros' 0 and a miss. Returns (ADE, FDE, HD, hit, index of last overwrite)."""
    best = [math.inf, math.inf, math.inf]
    hit = 0
    chosen = None
    for k, p in enumerate(preds):
        ade, fde, mx = upstream_lateral(p, gt, samples)
        hd = symmetric_hausdorff(p, gt)
        if ade < best[0] or fde < best[1] or hd < best[2] or (mx < hit_d and hit == 0):
            best = [ade, fde, hd]
            hit = 1 if mx < hit_d else 0
            chosen = k
    if chosen is None:
        return 0.0, 0.0, 0.0, False, None
    return best[0], best[1], best[2], bool(hit), chosen


# ------------------------------------------------------------------------------------------------
# Paper definitions (docs/METRICS.md)
# ------------------------------------------------------------------------------------------------

def paper_scene(preds: list, gt: np.ndarray, hit_d: float) -> tuple:
    """minADE, minFDE, min HD over the samples (each its own minimum) and hit = min_k max_t e < d,
    with e^k_t = ||pred^k_t - gt_t|| at the T waypoints. Per sample with 1-D numpy arrays."""
    ades, fdes, maxes, hds = [], [], [], []
    for p in preds:
        e = np.linalg.norm(p - gt, axis=1)
        ades.append(np.mean(e))
        fdes.append(e[-1])
        maxes.append(np.max(e))
        hds.append(symmetric_hausdorff(p, gt))
    return (float(np.min(ades)), float(np.min(fdes)), float(np.min(hds)), bool(np.min(maxes) < hit_d))


# ------------------------------------------------------------------------------------------------
# Comparison
# ------------------------------------------------------------------------------------------------

def check_case(c: Case, samples: int, up_d: float, paper_d: float, verbose: bool) -> str | None:
    """Returns None when every value matches, else a description of the first mismatch."""
    def cmp(label: str, got: float, want_u64: int):
        if f64_to_u64(got) != want_u64:
            return f"{label}: numpy {show(got)} != fixture {show(u64_to_f64(want_u64))}"
        if verbose:
            print(f"    {label} = {show(got)}")
        return None

    for k, p in enumerate(c.preds):
        vals = (*upstream_lateral(p, c.gt, samples), symmetric_hausdorff(p, c.gt))
        for name, got, want in zip(("ADE", "FDE", "MAX", "HD"), vals, c.per_sample[k]):
            err = cmp(f"sample {k} upstream {name}", got, want)
            if err:
                return err
        # Upstream feeds float32 predictions (torch); when the fixture's are exactly float32,
        # the float32 array must give the same bits (np.interp and scipy widen to float64).
        p32 = p.astype(np.float32)
        if np.array_equal(p32.astype(np.float64), p):
            vals32 = (*upstream_lateral(p32, c.gt, samples), symmetric_hausdorff(p32, c.gt))
            if [f64_to_u64(v) for v in vals32] != [f64_to_u64(v) for v in vals]:
                return f"sample {k}: float32 input gives {vals32}, float64 input {vals}"

    ade, fde, hd, hit, sel = upstream_scene(c.preds, c.gt, samples, up_d)
    for name, got, want in zip(("ADE", "FDE", "HD"), (ade, fde, hd), c.upstream):
        err = cmp(f"upstream {name}", got, want)
        if err:
            return err
    if hit != c.upstream_hit:
        return f"upstream hit: numpy {hit} != fixture {c.upstream_hit}"
    if sel != c.upstream_selected:
        return f"upstream selected: numpy {sel} != fixture {c.upstream_selected}"

    pade, pfde, phd, phit = paper_scene(c.preds, c.gt, paper_d)
    for name, got, want in zip(("minADE", "minFDE", "minHD"), (pade, pfde, phd), c.paper):
        err = cmp(f"paper {name}", got, want)
        if err:
            return err
    if phit != c.paper_hit:
        return f"paper hit: numpy {phit} != fixture {c.paper_hit}"
    if verbose:
        print(f"    upstream hit = {hit}, selected = {sel}; paper hit = {phit}")
    return None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repo", type=Path, default=Path(__file__).resolve().parent.parent)
    ap.add_argument("-v", "--verbose", action="store_true", help="print every recomputed value")
    args = ap.parse_args()

    test_path = args.repo / "tests" / "metrics_hand_computed.rs"
    metrics_path = args.repo / "src" / "metrics.rs"
    print(f"python {sys.version.split()[0]}, numpy {np.__version__}, scipy {scipy.__version__}")
    try:
        test_src = test_path.read_text()
        consts = parse_rust_constants(metrics_path.read_text())
        thresholds = parse_test_options(test_src, consts)
        cases = parse_cases(test_src)
    except (OSError, FixtureError) as e:
        print(f"cannot read the fixture: {e}")
        return 2

    print(f"src/metrics.rs: HIT_THRESHOLD_M = {consts['HIT_THRESHOLD_M']}, UPSTREAM_SAMPLES = {consts['UPSTREAM_SAMPLES']}; "
          f"test options: upstream() d = {thresholds['upstream']}, paper() d = {thresholds['paper']}")
    failures = 0
    # The upstream variant follows upstream's hard-coded values; the Rust ones must agree.
    if consts["UPSTREAM_SAMPLES"] != UPSTREAM_SAMPLES_HARDCODED or thresholds["upstream"] != UPSTREAM_HIT_HARDCODED:
        print(f"MISMATCH: upstream hard-codes samples={UPSTREAM_SAMPLES_HARDCODED} and MAX < {UPSTREAM_HIT_HARDCODED}; "
              f"the Rust test uses {consts['UPSTREAM_SAMPLES']} and {thresholds['upstream']}")
        failures += 1

    for n, c in enumerate(cases):
        if args.verbose:
            print(f"case {n}:")
        err = check_case(c, UPSTREAM_SAMPLES_HARDCODED, UPSTREAM_HIT_HARDCODED, thresholds["paper"], args.verbose)
        dom = "Y" if abs(c.gt[-1, 1]) > abs(c.gt[-1, 0]) else "X"
        what = f"K={len(c.preds)} T={len(c.gt)} axis={dom}"
        if err is None:
            nvals = 4 * len(c.preds) + 5 + 4
            print(f"case {n}: OK ({what}; {nvals} values bit-exact)")
        else:
            print(f"case {n}: MISMATCH ({what}) {err}")
            failures += 1

    print(f"all {len(cases)} cases bit-exact" if failures == 0 else f"{failures} mismatch(es)")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
