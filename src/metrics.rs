//! Trajectory metrics over K samples per scene (SPEC §7): minADE, minFDE, HitRate, HD.
//!
//! Two definitions, picked by [`MetricVariant`]:
//!
//! * [`MetricVariant::Paper`] (the default): the paper's formulas. Each metric takes its own
//!   minimum over the K samples.
//! * [`MetricVariant::Upstream`]: what the authors' evaluation code computes
//!   (`HeatMapDataset.generate_prediction_dicts`, with `interp_l2_distance` and `hausdorff_dist`
//!   from `lidardet/datasets/trajectory/utils.py`). ADE/FDE/hit are lateral-only distances between
//!   the two trajectories resampled at 20 points along the ground truth's dominant axis, and the
//!   samples are picked greedily. docs/METRICS.md states every detail and quirk.
//!
//! A trajectory is `&[[f64; 2]]`: T waypoints `(x, y)` in metres, ego frame (x right, y forward).
//! The K samples of a scene are any slice of things that view as trajectories
//! (`&[Vec<[f64; 2]>]`, `&[[[f64; 2]; 8]]`, `&[&[[f64; 2]]]`); [`scene_metrics_flat`] takes them
//! as one flat `K*T` slice instead, and [`samples_from_f32`] converts the sampler's flat
//! `[K, T, 2]` f32 output. An evaluation loop feeds each scene to a [`MetricsAccumulator`] and reads
//! the means from [`MetricsAccumulator::summary`].
//!
//! Every function validates its input (at least one sample, equal lengths, finite coordinates)
//! and returns [`Error::Arg`] instead of panicking.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// The paper's hit threshold `d` in metres: a scene is a hit when its best sample stays
/// strictly closer than this to the ground truth at every waypoint.
pub const HIT_THRESHOLD_M: f64 = 2.0;

/// Points the upstream variant resamples both trajectories at (`interp_l2_distance(samples=20)`).
pub const UPSTREAM_SAMPLES: usize = 20;

/// Which definition of the metrics to compute.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MetricVariant {
    /// SPEC §7's paper definitions: per-metric minimum over the samples, point-wise distances.
    #[default]
    Paper,
    /// The authors' evaluation code: lateral-only resampled distances, greedy sample selection.
    Upstream,
}

impl MetricVariant {
    /// Parses `paper` or `upstream` (for command lines).
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "paper" => Ok(MetricVariant::Paper),
            "upstream" => Ok(MetricVariant::Upstream),
            other => Err(Error::arg("metrics", format!("unknown variant `{other}` (expected `paper` or `upstream`)"))),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            MetricVariant::Paper => "paper",
            MetricVariant::Upstream => "upstream",
        }
    }
}

/// The variant and the hit threshold.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MetricOptions {
    pub variant: MetricVariant,
    /// `d` of HitRate_{k,d}, metres; a distance equal to it is not a hit.
    pub hit_threshold_m: f64,
}

impl Default for MetricOptions {
    fn default() -> Self {
        Self::paper()
    }
}

impl MetricOptions {
    /// Paper definitions, d = 2 m.
    pub fn paper() -> Self {
        MetricOptions { variant: MetricVariant::Paper, hit_threshold_m: HIT_THRESHOLD_M }
    }

    /// Upstream evaluation code, d = 2 m (hard-coded there).
    pub fn upstream() -> Self {
        MetricOptions { variant: MetricVariant::Upstream, hit_threshold_m: HIT_THRESHOLD_M }
    }

    pub fn with_variant(variant: MetricVariant) -> Self {
        MetricOptions { variant, hit_threshold_m: HIT_THRESHOLD_M }
    }
}

/// One scene's metrics.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SceneMetrics {
    /// minADE_k, metres.
    pub ade: f64,
    /// minFDE_k, metres.
    pub fde: f64,
    /// HD: Hausdorff distance to the ground truth, metres.
    pub hd: f64,
    /// Paper: `min_k max_t ‖ŝ^k_t − s*_t‖`. Upstream: the stored sample's `MAX` (lateral).
    pub max_err: f64,
    /// `max_err < d` (paper); upstream: the stored hit flag, see docs/METRICS.md.
    pub hit: bool,
    /// Upstream: index of the last sample that overwrote the stored values. Paper: `None`
    /// (each metric has its own best sample).
    pub selected: Option<usize>,
}

// ---------------------------------------------------------------------------------------------
// Validation
// ---------------------------------------------------------------------------------------------

fn check_traj(name: &'static str, t: &[[f64; 2]]) -> Result<()> {
    if t.is_empty() {
        return Err(Error::arg(name, "empty trajectory (need at least one waypoint)"));
    }
    if let Some(i) = t.iter().position(|p| !(p[0].is_finite() && p[1].is_finite())) {
        return Err(Error::arg(name, format!("waypoint {i} is not finite: {:?}", t[i])));
    }
    Ok(())
}

fn check_pair(pred: &[[f64; 2]], gt: &[[f64; 2]]) -> Result<()> {
    check_traj("ground_truth", gt)?;
    check_traj("prediction", pred)?;
    if pred.len() != gt.len() {
        return Err(Error::arg("prediction", format!("{} waypoints, ground truth has {}", pred.len(), gt.len())));
    }
    Ok(())
}

fn check_samples<S: AsRef<[[f64; 2]]>>(samples: &[S], gt: &[[f64; 2]]) -> Result<()> {
    check_traj("ground_truth", gt)?;
    if samples.is_empty() {
        return Err(Error::arg("predictions", "no samples (K = 0)"));
    }
    for (k, s) in samples.iter().enumerate() {
        let s = s.as_ref();
        if s.len() != gt.len() {
            return Err(Error::arg("predictions", format!("sample {k} has {} waypoints, ground truth has {}", s.len(), gt.len())));
        }
        if let Some(i) = s.iter().position(|p| !(p[0].is_finite() && p[1].is_finite())) {
            return Err(Error::arg("predictions", format!("sample {k} waypoint {i} is not finite: {:?}", s[i])));
        }
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// numpy-exact building blocks (the upstream variant is numpy code; these reproduce it bit for bit)
// ---------------------------------------------------------------------------------------------

/// numpy's pairwise summation of a contiguous float64 array (`np.sum` / `np.mean`'s kernel).
fn pairwise_sum(a: &[f64]) -> f64 {
    let n = a.len();
    if n < 8 {
        let mut res = 0.0;
        for &v in a {
            res += v;
        }
        res
    } else if n <= 128 {
        let mut r = [0.0f64; 8];
        r.copy_from_slice(&a[..8]);
        let mut i = 8;
        while i < n - (n % 8) {
            for j in 0..8 {
                r[j] += a[i + j];
            }
            i += 8;
        }
        let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        while i < n {
            res += a[i];
            i += 1;
        }
        res
    } else {
        let mut n2 = n / 2;
        n2 -= n2 % 8;
        pairwise_sum(&a[..n2]) + pairwise_sum(&a[n2..])
    }
}

/// `np.mean` of a non-empty 1-D float64 array.
fn np_mean(a: &[f64]) -> f64 {
    pairwise_sum(a) / a.len() as f64
}

/// `np.linspace(start, stop, num)` (endpoint included), num >= 2.
fn np_linspace(start: f64, stop: f64, num: usize) -> Vec<f64> {
    let div = (num - 1) as f64;
    let delta = stop - start;
    let step = delta / div;
    let mut y: Vec<f64> = (0..num).map(|i| if step == 0.0 { (i as f64 / div) * delta + start } else { i as f64 * step + start }).collect();
    y[num - 1] = stop;
    y
}

/// numpy's `binary_search_with_guess` (compiled_base.c): index `j` with `arr[j] <= key < arr[j+1]`
/// for a sorted `arr`, -1 below, `len` above. For unsorted `arr` it returns what numpy returns.
fn binary_search_with_guess(key: f64, arr: &[f64], guess: isize) -> isize {
    const LIKELY_IN_CACHE_SIZE: isize = 8;
    let len = arr.len() as isize;
    let at = |i: isize| arr[i as usize];
    let mut imin: isize = 0;
    let mut imax: isize = len;
    if key > at(len - 1) {
        return len;
    } else if key < at(0) {
        return -1;
    }
    if len <= 4 {
        let mut i = 1;
        while i < len && key >= at(i) {
            i += 1;
        }
        return i - 1;
    }
    let mut guess = guess;
    if guess > len - 3 {
        guess = len - 3;
    }
    if guess < 1 {
        guess = 1;
    }
    if key < at(guess) {
        if key < at(guess - 1) {
            imax = guess - 1;
            if guess > LIKELY_IN_CACHE_SIZE && key >= at(guess - LIKELY_IN_CACHE_SIZE) {
                imin = guess - LIKELY_IN_CACHE_SIZE;
            }
        } else {
            return guess - 1;
        }
    } else if key < at(guess + 1) {
        return guess;
    } else if key < at(guess + 2) {
        return guess + 1;
    } else {
        imin = guess + 2;
        if guess < len - LIKELY_IN_CACHE_SIZE - 1 && key < at(guess + LIKELY_IN_CACHE_SIZE) {
            imax = guess + LIKELY_IN_CACHE_SIZE;
        }
    }
    while imin < imax {
        let imid = imin + ((imax - imin) >> 1);
        if key >= at(imid) {
            imin = imid + 1;
        } else {
            imax = imid;
        }
    }
    imin - 1
}

/// `np.interp(x, xp, fp)` with default `left = fp[0]`, `right = fp[-1]`: linear interpolation,
/// constant extrapolation. A port of numpy's `arr_interp`, including its behaviour when `xp` is
/// not increasing (numpy does not check; the guess is carried from one query to the next).
fn np_interp(x: &[f64], xp: &[f64], fp: &[f64]) -> Vec<f64> {
    let n = xp.len();
    debug_assert!(n >= 1 && fp.len() == n);
    let (lval, rval) = (fp[0], fp[n - 1]);
    if n == 1 {
        return x
            .iter()
            .map(|&v| {
                if v < xp[0] {
                    lval
                } else if v > xp[0] {
                    rval
                } else {
                    fp[0]
                }
            })
            .collect();
    }
    let nl = n as isize;
    let mut j: isize = 0;
    let mut out = Vec::with_capacity(x.len());
    for &v in x {
        if v.is_nan() {
            out.push(v);
            continue;
        }
        j = binary_search_with_guess(v, xp, j);
        let r = if j == -1 {
            lval
        } else if j == nl {
            rval
        } else if j == nl - 1 {
            fp[j as usize]
        } else {
            let ju = j as usize;
            if xp[ju] == v {
                fp[ju]
            } else {
                let slope = (fp[ju + 1] - fp[ju]) / (xp[ju + 1] - xp[ju]);
                let mut r = slope * (v - xp[ju]) + fp[ju];
                if r.is_nan() {
                    r = slope * (v - xp[ju + 1]) + fp[ju + 1];
                    if r.is_nan() && fp[ju] == fp[ju + 1] {
                        r = fp[ju];
                    }
                }
                r
            }
        };
        out.push(r);
    }
    out
}

#[inline]
fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    (dx * dx + dy * dy).sqrt()
}

#[inline]
fn dist2(a: [f64; 2], b: [f64; 2]) -> f64 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    dx * dx + dy * dy
}

// ---------------------------------------------------------------------------------------------
// Per-trajectory distances
// ---------------------------------------------------------------------------------------------

/// ADE, FDE and MAX of one prediction against the ground truth (point-wise L2, same T).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Displacement {
    /// Mean over the waypoints of the distance.
    pub ade: f64,
    /// Distance at the last waypoint.
    pub fde: f64,
    /// Largest distance over the waypoints.
    pub max: f64,
}

fn displacement_of(d: &[f64]) -> Displacement {
    Displacement { ade: np_mean(d), fde: d[d.len() - 1], max: d.iter().copied().fold(f64::NEG_INFINITY, f64::max) }
}

/// Point-wise ADE / FDE / MAX: `(1/T) Σ_t ‖p_t − g_t‖`, `‖p_{T−1} − g_{T−1}‖`, `max_t ‖p_t − g_t‖`.
pub fn displacement(pred: &[[f64; 2]], gt: &[[f64; 2]]) -> Result<Displacement> {
    check_pair(pred, gt)?;
    Ok(displacement_unchecked(pred, gt))
}

fn displacement_unchecked(pred: &[[f64; 2]], gt: &[[f64; 2]]) -> Displacement {
    let d: Vec<f64> = pred.iter().zip(gt).map(|(&p, &g)| dist(p, g)).collect();
    displacement_of(&d)
}

/// Average displacement error of one prediction.
pub fn ade(pred: &[[f64; 2]], gt: &[[f64; 2]]) -> Result<f64> {
    Ok(displacement(pred, gt)?.ade)
}

/// Final displacement error of one prediction.
pub fn fde(pred: &[[f64; 2]], gt: &[[f64; 2]]) -> Result<f64> {
    Ok(displacement(pred, gt)?.fde)
}

/// Symmetric Hausdorff distance between two point sets (any non-zero sizes):
/// `max(max_a min_b ‖a − b‖, max_b min_a ‖a − b‖)`. The same value as upstream's
/// `hausdorff_dist` (two scipy `directed_hausdorff` calls).
pub fn hausdorff(a: &[[f64; 2]], b: &[[f64; 2]]) -> Result<f64> {
    check_traj("hausdorff: first set", a)?;
    check_traj("hausdorff: second set", b)?;
    Ok(hausdorff_unchecked(a, b))
}

fn directed_hausdorff2(a: &[[f64; 2]], b: &[[f64; 2]]) -> f64 {
    a.iter().map(|&p| b.iter().map(|&q| dist2(p, q)).fold(f64::INFINITY, f64::min)).fold(0.0, f64::max)
}

fn hausdorff_unchecked(a: &[[f64; 2]], b: &[[f64; 2]]) -> f64 {
    // scipy keeps squared distances and takes the root of the winner: same as here.
    directed_hausdorff2(a, b).sqrt().max(directed_hausdorff2(b, a).sqrt())
}

/// Which ground-truth coordinate the upstream variant resamples along.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum DominantAxis {
    /// `|y_end| > |x_end|`: sample y, compare x.
    Y,
    /// Otherwise (ties and a ground truth ending at the origin included): sample x, compare y.
    X,
}

/// Upstream's `interp_l2_distance(pred, gt, samples=20)`: both trajectories resampled at the same
/// 20 values of the ground truth's dominant coordinate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LateralResample {
    pub axis: DominantAxis,
    /// The resampled prediction, 20 points `(x, y)`.
    pub pred: Vec<[f64; 2]>,
    /// The resampled ground truth, 20 points `(x, y)`.
    pub gt: Vec<[f64; 2]>,
    /// ADE / FDE / MAX over the 20 resampled pairs (lateral distances).
    pub errors: Displacement,
}

/// The upstream resampling (see [`LateralResample`] and docs/METRICS.md).
///
/// The dominant axis is chosen by the ground truth's **last** waypoint only. The sample values are
/// `linspace(min, max, 20)` of the ground truth's dominant coordinate, and the other coordinate
/// of each trajectory comes from `np.interp` over that trajectory's own waypoints (constant
/// beyond its ends). The two points of a pair share the dominant coordinate, so each distance is
/// the lateral offset only.
pub fn upstream_lateral(pred: &[[f64; 2]], gt: &[[f64; 2]]) -> Result<LateralResample> {
    check_pair(pred, gt)?;
    Ok(upstream_lateral_unchecked(pred, gt, UPSTREAM_SAMPLES))
}

fn upstream_lateral_unchecked(pred: &[[f64; 2]], gt: &[[f64; 2]], samples: usize) -> LateralResample {
    let [x1, y1] = gt[gt.len() - 1];
    // (a, b): a = dominant (sampled) coordinate index, b = the interpolated one.
    let (axis, a, b) = if y1.abs() > x1.abs() { (DominantAxis::Y, 1, 0) } else { (DominantAxis::X, 0, 1) };
    let g_a: Vec<f64> = gt.iter().map(|p| p[a]).collect();
    let g_b: Vec<f64> = gt.iter().map(|p| p[b]).collect();
    let p_a: Vec<f64> = pred.iter().map(|p| p[a]).collect();
    let p_b: Vec<f64> = pred.iter().map(|p| p[b]).collect();
    let lo = g_a.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = g_a.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let vals = np_linspace(lo, hi, samples);
    let interp_pred = np_interp(&vals, &p_a, &p_b);
    let interp_gt = np_interp(&vals, &g_a, &g_b);
    let point = |s: f64, o: f64| {
        let mut p = [0.0; 2];
        p[a] = s;
        p[b] = o;
        p
    };
    let rp: Vec<[f64; 2]> = vals.iter().zip(&interp_pred).map(|(&s, &o)| point(s, o)).collect();
    let rg: Vec<[f64; 2]> = vals.iter().zip(&interp_gt).map(|(&s, &o)| point(s, o)).collect();
    let d: Vec<f64> = rp.iter().zip(&rg).map(|(&p, &g)| dist(p, g)).collect();
    LateralResample { axis, pred: rp, gt: rg, errors: displacement_of(&d) }
}

// ---------------------------------------------------------------------------------------------
// Per-scene metrics
// ---------------------------------------------------------------------------------------------

/// The metrics of one scene from its K samples (each with the ground truth's T waypoints).
pub fn scene_metrics<S: AsRef<[[f64; 2]]>>(samples: &[S], gt: &[[f64; 2]], opts: &MetricOptions) -> Result<SceneMetrics> {
    check_samples(samples, gt)?;
    if !(opts.hit_threshold_m.is_finite() && opts.hit_threshold_m >= 0.0) {
        return Err(Error::arg("hit_threshold_m", format!("{} is not a finite distance >= 0", opts.hit_threshold_m)));
    }
    Ok(match opts.variant {
        MetricVariant::Paper => paper_scene(samples, gt, opts.hit_threshold_m),
        MetricVariant::Upstream => upstream_scene(samples, gt, opts.hit_threshold_m),
    })
}

/// [`scene_metrics`] with the K samples as one flat slice of `K * gt.len()` waypoints.
pub fn scene_metrics_flat(flat: &[[f64; 2]], gt: &[[f64; 2]], opts: &MetricOptions) -> Result<SceneMetrics> {
    check_traj("ground_truth", gt)?;
    if flat.is_empty() || !flat.len().is_multiple_of(gt.len()) {
        return Err(Error::arg(
            "predictions",
            format!("{} waypoints is not a positive multiple of the ground truth's {}", flat.len(), gt.len()),
        ));
    }
    let samples: Vec<&[[f64; 2]]> = flat.chunks(gt.len()).collect();
    scene_metrics(&samples, gt, opts)
}

/// Splits the sampler's flat f32 output `[K, T, 2]` (metres) into K trajectories of `waypoints`.
pub fn samples_from_f32(data: &[f32], waypoints: usize) -> Result<Vec<Vec<[f64; 2]>>> {
    if waypoints == 0 {
        return Err(Error::arg("waypoints", "must be positive"));
    }
    let per = 2 * waypoints;
    if data.is_empty() || !data.len().is_multiple_of(per) {
        return Err(Error::arg("predictions", format!("{} values is not a positive multiple of 2 x {waypoints} waypoints", data.len())));
    }
    Ok(data.chunks(per).map(|s| s.chunks(2).map(|p| [p[0] as f64, p[1] as f64]).collect()).collect())
}

fn paper_scene<S: AsRef<[[f64; 2]]>>(samples: &[S], gt: &[[f64; 2]], d: f64) -> SceneMetrics {
    let mut m =
        SceneMetrics { ade: f64::INFINITY, fde: f64::INFINITY, hd: f64::INFINITY, max_err: f64::INFINITY, hit: false, selected: None };
    for s in samples {
        let s = s.as_ref();
        let e = displacement_unchecked(s, gt);
        m.ade = m.ade.min(e.ade);
        m.fde = m.fde.min(e.fde);
        m.max_err = m.max_err.min(e.max);
        m.hd = m.hd.min(hausdorff_unchecked(s, gt));
    }
    m.hit = m.max_err < d;
    m
}

fn upstream_scene<S: AsRef<[[f64; 2]]>>(samples: &[S], gt: &[[f64; 2]], d: f64) -> SceneMetrics {
    // Upstream initialises ADE/FDE/HD to +inf and the hit to 0, and writes 0 for every metric
    // when no sample ever updates. With finite inputs (checked) the first sample always updates.
    let (mut ade, mut fde, mut hd, mut max_err, mut hit) = (f64::INFINITY, f64::INFINITY, f64::INFINITY, 0.0, false);
    let mut selected = None;
    for (k, s) in samples.iter().enumerate() {
        let s = s.as_ref();
        let e = upstream_lateral_unchecked(s, gt, UPSTREAM_SAMPLES).errors;
        let h = hausdorff_unchecked(s, gt);
        if e.ade < ade || e.fde < fde || h < hd || (e.max < d && !hit) {
            // A sample that improves any one metric overwrites all of them, hit included.
            ade = e.ade;
            fde = e.fde;
            hd = h;
            max_err = e.max;
            hit = e.max < d;
            selected = Some(k);
        }
    }
    match selected {
        Some(_) => SceneMetrics { ade, fde, hd, max_err, hit, selected },
        None => SceneMetrics { ade: 0.0, fde: 0.0, hd: 0.0, max_err: 0.0, hit: false, selected: None },
    }
}

// ---------------------------------------------------------------------------------------------
// Accumulation over scenes
// ---------------------------------------------------------------------------------------------

/// Means over the scenes seen so far.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MetricsSummary {
    pub variant: MetricVariant,
    pub hit_threshold_m: f64,
    /// Number of scenes.
    pub scenes: usize,
    /// Mean of the scenes' minADE_k.
    pub min_ade: f64,
    /// Mean of the scenes' minFDE_k.
    pub min_fde: f64,
    /// Fraction of scenes that are hits.
    pub hit_rate: f64,
    /// Mean of the scenes' HD.
    pub hd: f64,
}

/// Running sums over scenes: feed each scene with [`add_scene`](Self::add_scene) (or
/// [`push`](Self::push) precomputed [`SceneMetrics`]), [`merge`](Self::merge) per-thread
/// accumulators, then read [`summary`](Self::summary).
#[derive(Clone, Debug, PartialEq)]
pub struct MetricsAccumulator {
    opts: MetricOptions,
    scenes: usize,
    hits: usize,
    sum_ade: f64,
    sum_fde: f64,
    sum_hd: f64,
}

impl MetricsAccumulator {
    pub fn new(opts: MetricOptions) -> Self {
        MetricsAccumulator { opts, scenes: 0, hits: 0, sum_ade: 0.0, sum_fde: 0.0, sum_hd: 0.0 }
    }

    pub fn options(&self) -> &MetricOptions {
        &self.opts
    }

    /// Computes one scene's metrics with this accumulator's options, adds them and returns them.
    /// On error nothing is added.
    pub fn add_scene<S: AsRef<[[f64; 2]]>>(&mut self, samples: &[S], gt: &[[f64; 2]]) -> Result<SceneMetrics> {
        let m = scene_metrics(samples, gt, &self.opts)?;
        self.push(&m);
        Ok(m)
    }

    /// Adds a scene's metrics computed elsewhere (with the same options).
    pub fn push(&mut self, m: &SceneMetrics) {
        self.scenes += 1;
        self.hits += m.hit as usize;
        self.sum_ade += m.ade;
        self.sum_fde += m.fde;
        self.sum_hd += m.hd;
    }

    /// Adds another accumulator's scenes (e.g. one per worker thread).
    pub fn merge(&mut self, other: &MetricsAccumulator) -> Result<()> {
        if other.opts != self.opts {
            return Err(Error::arg("metrics", "cannot merge accumulators with different options"));
        }
        self.scenes += other.scenes;
        self.hits += other.hits;
        self.sum_ade += other.sum_ade;
        self.sum_fde += other.sum_fde;
        self.sum_hd += other.sum_hd;
        Ok(())
    }

    /// Number of scenes added.
    pub fn count(&self) -> usize {
        self.scenes
    }

    /// Number of scenes that were hits.
    pub fn hits(&self) -> usize {
        self.hits
    }

    /// The means, or `None` before the first scene.
    pub fn summary(&self) -> Option<MetricsSummary> {
        if self.scenes == 0 {
            return None;
        }
        let n = self.scenes as f64;
        Some(MetricsSummary {
            variant: self.opts.variant,
            hit_threshold_m: self.opts.hit_threshold_m,
            scenes: self.scenes,
            min_ade: self.sum_ade / n,
            min_fde: self.sum_fde / n,
            hit_rate: self.hits as f64 / n,
            hd: self.sum_hd / n,
        })
    }
}

// ---------------------------------------------------------------------------------------------
// Tests: every expected value is worked out by hand in the comments.
// ---------------------------------------------------------------------------------------------

#[cfg(test)]
mod tests {
    use super::*;

    const EPS: f64 = 1e-12;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= EPS * (1.0 + b.abs())
    }

    macro_rules! assert_close {
        ($a:expr, $b:expr) => {{
            let (a, b) = ($a, $b);
            assert!(close(a, b), "{} = {a}, expected {b}", stringify!($a));
        }};
    }

    /// GT: straight ahead, 2 m per step: (0,0), (0,2), ..., (0,14).
    fn straight() -> Vec<[f64; 2]> {
        (0..8).map(|t| [0.0, 2.0 * t as f64]).collect()
    }

    fn shifted(t: &[[f64; 2]], dx: f64, dy: f64) -> Vec<[f64; 2]> {
        t.iter().map(|p| [p[0] + dx, p[1] + dy]).collect()
    }

    fn paper() -> MetricOptions {
        MetricOptions::paper()
    }

    fn upstream() -> MetricOptions {
        MetricOptions::upstream()
    }

    #[test]
    fn paper_lateral_offsets_k1() {
        // K = 1, sample = GT shifted 0.5 m right: every waypoint is 0.5 m off.
        // ADE = 0.5, FDE = 0.5, max = 0.5 < 2 -> hit. Hausdorff: each GT point's nearest sample
        // point is its shifted twin (0.5 m; the next one is sqrt(0.25 + 4) > 0.5), so HD = 0.5.
        let gt = straight();
        let m = scene_metrics(&[shifted(&gt, 0.5, 0.0)], &gt, &paper()).unwrap();
        assert_close!(m.ade, 0.5);
        assert_close!(m.fde, 0.5);
        assert_close!(m.hd, 0.5);
        assert_close!(m.max_err, 0.5);
        assert!(m.hit);
        assert_eq!(m.selected, None);
    }

    #[test]
    fn paper_growing_lateral_error() {
        // Sample drifts right by 0.25 m per step: offsets 0, .25, .5, ..., 1.75.
        // ADE = 0.25 * (0+1+...+7) / 8 = 0.25 * 28 / 8 = 0.875; FDE = 1.75; max = 1.75 -> hit.
        let gt = straight();
        let s: Vec<[f64; 2]> = gt.iter().enumerate().map(|(t, p)| [0.25 * t as f64, p[1]]).collect();
        let m = scene_metrics(&[s], &gt, &paper()).unwrap();
        assert_close!(m.ade, 0.875);
        assert_close!(m.fde, 1.75);
        assert_close!(m.max_err, 1.75);
        assert!(m.hit);
    }

    #[test]
    fn paper_min_is_per_metric() {
        // A: 1 m right everywhere -> ADE 1, FDE 1, max 1, HD 1 (each point's nearest is its
        //    twin at 1 m; the next nearest is sqrt(1 + 4)).
        // B: 3 m right at t = 0..6, exact at t = 7 -> ADE = 21/8 = 2.625, FDE = 0, max = 3.
        //    HD(B) = 3: B's (3, y) points are 3 m from the GT; GT (0,0) is 3 m from (3,0).
        // Paper: minADE = 1 (A), minFDE = 0 (B), min max = 1 (A) -> hit, min HD = 1 (A).
        let gt = straight();
        let a = shifted(&gt, 1.0, 0.0);
        let mut b = shifted(&gt, 3.0, 0.0);
        b[7] = gt[7];
        let m = scene_metrics(&[a.clone(), b.clone()], &gt, &paper()).unwrap();
        assert_close!(m.ade, 1.0);
        assert_close!(m.fde, 0.0);
        assert_close!(m.max_err, 1.0);
        assert_close!(m.hd, 1.0);
        assert!(m.hit);
        // The order of the samples does not matter for the paper definitions.
        let m2 = scene_metrics(&[b, a], &gt, &paper()).unwrap();
        assert_eq!(m, m2);
    }

    #[test]
    fn hit_threshold_is_strict() {
        // 2.0 m lateral everywhere: max = 2.0 exactly (2.0 is representable, sqrt(4) = 2) -> no hit.
        let gt = straight();
        let m = scene_metrics(&[shifted(&gt, 2.0, 0.0)], &gt, &paper()).unwrap();
        assert_eq!(m.max_err, 2.0);
        assert!(!m.hit);
        // Slightly inside: hit.
        let m = scene_metrics(&[shifted(&gt, 1.999, 0.0)], &gt, &paper()).unwrap();
        assert!(m.hit);
        // Upstream: lateral 2.0 everywhere, MAX = 2.0 -> `MAX < 2` is false.
        let m = scene_metrics(&[shifted(&gt, 2.0, 0.0)], &gt, &upstream()).unwrap();
        assert_eq!(m.max_err, 2.0);
        assert!(!m.hit);
        // One waypoint at (2, 0) offset among exact ones: max = 2 -> not a hit either.
        let mut s = gt.clone();
        s[3][0] = 2.0;
        let m = scene_metrics(&[s], &gt, &paper()).unwrap();
        assert_eq!(m.max_err, 2.0);
        assert!(!m.hit);
    }

    #[test]
    fn hit_needs_one_sample_within_everywhere() {
        // A is 3 m off at t = 0 only, B is 3 m off at t = 7 only: each sample has max 3, so the
        // scene is not a hit even though every waypoint is matched by one of them.
        let gt = straight();
        let mut a = gt.clone();
        a[0][0] = 3.0;
        let mut b = gt.clone();
        b[7][0] = 3.0;
        let m = scene_metrics(&[a, b], &gt, &paper()).unwrap();
        assert_close!(m.max_err, 3.0);
        assert!(!m.hit);
        // ADE: each is 3/8 = 0.375. FDE: A is exact at the end -> 0.
        assert_close!(m.ade, 0.375);
        assert_close!(m.fde, 0.0);
    }

    #[test]
    fn hausdorff_asymmetric_sets() {
        // A = {(0,0), (1,0)}, B = {(0,0), (1,0), (5,0)}.
        // directed(A->B) = 0 (A ⊂ B); directed(B->A) = dist((5,0), (1,0)) = 4. HD = 4 both ways.
        let a = [[0.0, 0.0], [1.0, 0.0]];
        let b = [[0.0, 0.0], [1.0, 0.0], [5.0, 0.0]];
        assert_close!(hausdorff(&a, &b).unwrap(), 4.0);
        assert_close!(hausdorff(&b, &a).unwrap(), 4.0);
        // Off-axis point: C = {(0,0)}, D = {(3,4), (0,1)}.
        // C->D: min(5, 1) = 1. D->C: max(5, 1) = 5. HD = 5.
        let c = [[0.0, 0.0]];
        let d = [[3.0, 4.0], [0.0, 1.0]];
        assert_close!(hausdorff(&c, &d).unwrap(), 5.0);
        assert_close!(hausdorff(&d, &c).unwrap(), 5.0);
        // Hausdorff ignores order: a reversed GT has HD 0 but ADE > 0.
        let gt = straight();
        let rev: Vec<_> = gt.iter().rev().copied().collect();
        let m = scene_metrics(&[rev], &gt, &paper()).unwrap();
        assert_close!(m.hd, 0.0);
        // ADE of the reversal: |14 - 4t| for t = 0..7 -> 14,10,6,2,2,6,10,14 -> 64/8 = 8.
        assert_close!(m.ade, 8.0);
        assert_close!(m.fde, 14.0);
    }

    #[test]
    fn hd_is_min_over_samples() {
        // A: 1 m lateral -> HD 1. B: 0.5 m lateral but its last waypoint 4 m further ahead
        // (0.5, 18): ADE = (7*0.5 + sqrt(0.25+16))/8, HD: B's (0.5,18) is sqrt(0.25+16) from
        // GT's (0,14) = 4.0311...; so HD(B) = 4.0311 > 1 and min HD = 1 (from A), while
        // minADE = ADE(B) = (3.5 + 4.0311)/8 = 0.9414 < 1 comes from B.
        let gt = straight();
        let a = shifted(&gt, 1.0, 0.0);
        let mut b = shifted(&gt, 0.5, 0.0);
        b[7] = [0.5, 18.0];
        let far = (0.25f64 + 16.0).sqrt();
        let m = scene_metrics(&[a, b], &gt, &paper()).unwrap();
        assert_close!(m.hd, 1.0);
        assert_close!(m.ade, (3.5 + far) / 8.0);
        assert_close!(m.fde, 1.0);
    }

    #[test]
    fn upstream_longitudinal_shift_is_free() {
        // GT straight ahead along y; sample = GT moved 1 m forward: (0,2), (0,4), ..., (0,16).
        // Dominant axis: |14| > |0| -> Y. Samples y = linspace(0, 14, 20). The sample's x is 0
        // at every y (np.interp of a constant, clamped at y < 2), GT's x is 0: lateral error 0.
        // Paper ADE would be 2 m, the Hausdorff distance is 2 m (GT (0,0) -> nearest (0,2);
        // sample (0,16) -> nearest (0,14)).
        let gt = straight();
        let s = shifted(&gt, 0.0, 2.0);
        let r = upstream_lateral(&s, &gt).unwrap();
        assert_eq!(r.axis, DominantAxis::Y);
        assert_eq!(r.errors.ade, 0.0);
        assert_eq!(r.errors.fde, 0.0);
        assert_eq!(r.errors.max, 0.0);
        let m = scene_metrics(std::slice::from_ref(&s), &gt, &upstream()).unwrap();
        assert_eq!(m.ade, 0.0);
        assert_eq!(m.fde, 0.0);
        assert!(m.hit);
        assert_close!(m.hd, 2.0);
        let p = scene_metrics(&[s], &gt, &paper()).unwrap();
        assert_close!(p.ade, 2.0);
        assert_close!(p.fde, 2.0);
    }

    #[test]
    fn upstream_lateral_offset_and_extrapolation() {
        // Sample: 0.5 m right of GT and only half as long: (0.5, t) for t = 0..7 (y 0..7).
        // Y-dominant, y samples 0..14. For y <= 7 the sample's x is 0.5 (constant); for y > 7
        // np.interp holds the last value, 0.5. Lateral error 0.5 everywhere: ADE = FDE = MAX = 0.5.
        let gt = straight();
        let s: Vec<[f64; 2]> = (0..8).map(|t| [0.5, t as f64]).collect();
        let r = upstream_lateral(&s, &gt).unwrap();
        assert_close!(r.errors.ade, 0.5);
        assert_close!(r.errors.fde, 0.5);
        assert_close!(r.errors.max, 0.5);
        // Resampled points: the pair shares y; 20 of them from y = 0 to 14 in steps of 14/19.
        assert_eq!(r.pred.len(), 20);
        assert_eq!(r.gt[0], [0.0, 0.0]);
        assert_eq!(r.gt[19], [0.0, 14.0]);
        assert_close!(r.pred[1][1], 14.0 / 19.0);
        assert_close!(r.pred[1][0], 0.5);
    }

    #[test]
    fn upstream_x_dominant_and_ties() {
        // GT along +x: (2t, 0). |x_end| = 14 > |y_end| = 0 -> X axis; sample 0.3 m "up" (y + 0.3):
        // lateral error 0.3 everywhere.
        let gt: Vec<[f64; 2]> = (0..8).map(|t| [2.0 * t as f64, 0.0]).collect();
        let s = shifted(&gt, 0.0, 0.3);
        let r = upstream_lateral(&s, &gt).unwrap();
        assert_eq!(r.axis, DominantAxis::X);
        assert_close!(r.errors.ade, 0.3);
        // Tie |x_end| == |y_end| goes to X; only the last waypoint decides.
        let diag: Vec<[f64; 2]> = (0..8).map(|t| [t as f64, t as f64]).collect();
        assert_eq!(upstream_lateral(&diag, &diag).unwrap().axis, DominantAxis::X);
        // A GT that goes far in y but ends with |x| > |y| is X-dominant.
        let mut hook = straight();
        hook[7] = [20.0, 10.0];
        assert_eq!(upstream_lateral(&hook, &hook).unwrap().axis, DominantAxis::X);
    }

    #[test]
    fn upstream_decreasing_axis_quirk() {
        // Sharp left turn: GT x = -2t, y = 0.1t -> |x_end| = 14 > 0.7 -> X axis, but the GT's x
        // decreases, and np.interp assumes an increasing xp. For the keys linspace(-14, 0, 20):
        // key -14 is not > xp[-1] = -14 but is < xp[0] = 0 -> "below" -> fp[0]; every other key
        // is > xp[-1] = -14 -> "above" -> fp[-1]. Both trajectories collapse to their first and
        // last lateral values.
        // The sample is 3 m off laterally at t = 2..5 and exact at both ends: upstream sees
        // nothing (ADE = FDE = MAX = 0, a hit); the paper sees max 3.
        let gt: Vec<[f64; 2]> = (0..8).map(|t| [-2.0 * t as f64, 0.1 * t as f64]).collect();
        let mut s = gt.clone();
        for p in &mut s[2..=5] {
            p[1] += 3.0;
        }
        let r = upstream_lateral(&s, &gt).unwrap();
        assert_eq!(r.axis, DominantAxis::X);
        assert_eq!(r.gt[0][1], 0.0);
        assert!(r.gt[1..].iter().all(|p| p[1] == gt[7][1]));
        assert_eq!((r.errors.ade, r.errors.fde, r.errors.max), (0.0, 0.0, 0.0));
        assert!(scene_metrics(std::slice::from_ref(&s), &gt, &upstream()).unwrap().hit);
        let p = scene_metrics(std::slice::from_ref(&s), &gt, &paper()).unwrap();
        assert_close!(p.max_err, 3.0);
        assert!(!p.hit);
        // The mirrored right turn (x = +2t) is interpolated properly: the 3 m offset shows
        // (e.g. at key x = 14*6/19 = 4.42, between waypoints 2 and 3, the error is 3).
        let mirror = |t: &[[f64; 2]]| t.iter().map(|p| [-p[0], p[1]]).collect::<Vec<_>>();
        let r = upstream_lateral(&mirror(&s), &mirror(&gt)).unwrap();
        assert_close!(r.errors.max, 3.0);
        assert!(!scene_metrics(&[mirror(&s)], &mirror(&gt), &upstream()).unwrap().hit);
    }

    #[test]
    fn upstream_linear_interpolation_value() {
        // GT: (0,0), (0,14) padded to 8 waypoints on the y axis. Sample: x = y / 14 (a line from
        // (0,0) to (1,14)) with the same y. Lateral error at y is y/14; at the 20 samples
        // y_i = 14 i / 19 it is i / 19. ADE = (0+1+...+19)/19/20 = 190/380 = 0.5, FDE = 1, MAX = 1.
        let gt = straight();
        let s: Vec<[f64; 2]> = gt.iter().map(|p| [p[1] / 14.0, p[1]]).collect();
        let r = upstream_lateral(&s, &gt).unwrap();
        assert_close!(r.errors.ade, 0.5);
        assert_close!(r.errors.fde, 1.0);
        assert_close!(r.errors.max, 1.0);
        // Paper on the same pair: offsets t/7 -> ADE = 28/7/8 = 0.5, FDE = 1. Same here by design.
        let p = scene_metrics(&[s], &gt, &paper()).unwrap();
        assert_close!(p.ade, 0.5);
        assert_close!(p.fde, 1.0);
    }

    #[test]
    fn upstream_degenerate_ground_truth() {
        // GT all at the origin (the car stands still): X axis (0 > 0 is false), linspace(0, 0)
        // = twenty zeros. GT's own np.interp at 0 over xp = [0; 8] returns fp[7] = 0.
        // Sample: (1, 1), (1, 2), ..., x = 1 for all; np.interp(0, [1;8], ...) is below xp[0]
        // -> left value fp[0] = y_0 = 1. Lateral error = |1 - 0| = 1 at all 20 points.
        let gt = vec![[0.0, 0.0]; 8];
        let s: Vec<[f64; 2]> = (0..8).map(|t| [1.0, 1.0 + t as f64]).collect();
        let r = upstream_lateral(&s, &gt).unwrap();
        assert_eq!(r.axis, DominantAxis::X);
        assert_eq!(r.errors.ade, 1.0);
        assert_eq!(r.errors.max, 1.0);
        assert!(r.gt.iter().all(|p| *p == [0.0, 0.0]));
        // T = 1 works too (np.interp with one point returns fp[0]).
        let r = upstream_lateral(&[[3.0, 4.0]], &[[0.0, 1.0]]).unwrap();
        // Y axis; samples y = 1 (x20); sample's x at y = 1 -> its only x, 3; GT's x 0 -> error 3.
        assert_eq!(r.axis, DominantAxis::Y);
        assert_eq!(r.errors.ade, 3.0);
    }

    #[test]
    fn upstream_greedy_overwrites_everything() {
        // Lateral-only errors (Y axis, all samples are GT shifted in x, so lateral = |dx|
        // at all 20 points and the Hausdorff distance = |dx| too; see paper_lateral_offsets_k1).
        // Sample order: A (dx = 1.0), B (dx = 0.5), C: dx = 3.0 except the last waypoint exact.
        // A: first -> stored (ADE 1, FDE 1, HD 1, MAX 1, hit).
        // B: improves -> stored (0.5, 0.5, 0.5, hit).
        // C: lateral error at y in [0, 12] is 3, between y = 12 and 14 it falls linearly to 0, so
        //    the last resampled point (y = 14) has error 0 -> FDE 0 < 0.5 -> C overwrites ALL
        //    values although its ADE and HD are worse and it is not a hit.
        let gt = straight();
        let a = shifted(&gt, 1.0, 0.0);
        let b = shifted(&gt, 0.5, 0.0);
        let mut c = shifted(&gt, 3.0, 0.0);
        c[7] = gt[7];
        let m = scene_metrics(&[a.clone(), b.clone(), c.clone()], &gt, &upstream()).unwrap();
        assert_eq!(m.selected, Some(2));
        assert_eq!(m.fde, 0.0);
        assert!(m.ade > 2.0, "ADE of C is stored: {}", m.ade);
        assert_close!(m.hd, 3.0);
        assert_close!(m.max_err, 3.0);
        assert!(!m.hit, "the hit of B was overwritten by C");
        // C's ADE by hand: y_i = 14 i / 19; error 3 for y <= 12 (i <= 16, since 14*16/19 = 11.79),
        // and 3 * (14 - y) / 2 for i = 17, 18, 19: y = 12.526, 13.263, 14 -> 2.2105, 1.1053, 0.
        // ADE = (17 * 3 + 3 * (14 - 238/19)/2 + 3 * (14 - 252/19)/2) / 20
        //     = (51 + 1.5 * 28/19 + 1.5 * 14/19) / 20 = (51 + 63/19) / 20 = 2.7157...
        assert!((m.ade - (51.0 + 63.0 / 19.0) / 20.0).abs() < 1e-12);
        // The paper definitions take each minimum separately: ADE 0.5 (B), FDE 0 (C), HD 0.5 (B),
        // hit (B).
        let p = scene_metrics(&[a.clone(), b.clone(), c.clone()], &gt, &paper()).unwrap();
        assert_close!(p.ade, 0.5);
        assert_close!(p.fde, 0.0);
        assert_close!(p.hd, 0.5);
        assert!(p.hit);
        // Order matters upstream: C, B, A -> C stored (ADE 2.72, FDE 0, HD 3, no hit); B improves
        // ADE -> overwrites (0.5, 0.5, 0.5, hit); A improves nothing and is not a first hit
        // -> stays B. FDE is then 0.5 although C's FDE was 0.
        let m = scene_metrics(&[c, b, a], &gt, &upstream()).unwrap();
        assert_eq!(m.selected, Some(1));
        assert_close!(m.ade, 0.5);
        assert_close!(m.fde, 0.5);
        assert_close!(m.hd, 0.5);
        assert!(m.hit);
    }

    #[test]
    fn upstream_first_hit_overwrites() {
        let gt = straight();
        // Equal metrics are not an improvement: A = dx +2, B = dx -2 (mirror images, ADE = FDE =
        // HD = MAX = 2, neither a hit since 2 is not < 2). B does not overwrite A.
        let a = shifted(&gt, 2.0, 0.0);
        let b = shifted(&gt, -2.0, 0.0);
        let m = scene_metrics(&[a, b], &gt, &upstream()).unwrap();
        assert_eq!(m.selected, Some(0));
        assert!(!m.hit);

        // The first-hit clause alone, with d = 1 m.
        // A: exact except waypoint 6 at (2, 12). Its lateral profile is a tent of height 2 over
        //    y in [10, 14]: error y - 10 up to y = 12, 14 - y after. At the resampled
        //    y_i = 14 i / 19 the non-zero errors are (i = 14..18) 6/19, 20/19, 34/19, 28/19, 14/19
        //    and 0 at i = 19. ADE = (102/19)/20 = 0.2684, FDE = 0, MAX = 34/19 = 1.789 >= 1 (no
        //    hit). HD(A) = 2 ((2,12) to (0,12); GT (0,12) to (0,10), (2,12) or (0,14): all 2).
        // B: x = 0.9, 4 m ahead of GT: (0.9, 2t + 4). Lateral error 0.9 everywhere (a longitudinal
        //    shift is free): ADE 0.9 > 0.268, FDE 0.9 > 0, HD = |(0,0) - (0.9,4)| = sqrt(16.81)
        //    = 4.1 > 2. B improves nothing, but it is a hit (0.9 < 1) while the stored A is not,
        //    so B overwrites every stored value.
        let opts = MetricOptions { variant: MetricVariant::Upstream, hit_threshold_m: 1.0 };
        let mut a = gt.clone();
        a[6] = [2.0, 12.0];
        let b: Vec<[f64; 2]> = gt.iter().map(|p| [0.9, p[1] + 4.0]).collect();
        let ea = upstream_lateral(&a, &gt).unwrap().errors;
        assert_close!(ea.ade, 102.0 / 19.0 / 20.0);
        assert_close!(ea.max, 34.0 / 19.0);
        assert_eq!(ea.fde, 0.0);
        let m = scene_metrics(&[a.clone(), b.clone()], &gt, &opts).unwrap();
        assert_eq!(m.selected, Some(1));
        assert!(m.hit);
        assert_close!(m.ade, 0.9);
        assert_close!(m.fde, 0.9);
        assert_close!(m.hd, 16.81f64.sqrt());
        // C: a second, worse hit ((0.95, 2t + 5): ADE, FDE 0.95, HD 5.09) does not overwrite:
        // the clause fires only while the stored hit is 0.
        let c: Vec<[f64; 2]> = gt.iter().map(|p| [0.95, p[1] + 5.0]).collect();
        let m2 = scene_metrics(&[a.clone(), b.clone(), c], &gt, &opts).unwrap();
        assert_eq!(m2.selected, Some(1));
        // The paper definitions on [A, B] (d = 1) are point-wise: A's ADE = 2/8 = 0.25 (only
        // waypoint 6 is off, by 2), FDE 0, HD 2, max 2; B is 4.1 m off at every waypoint. So
        // min max = 2 -> not a hit, where upstream reports one.
        let p = scene_metrics(&[a, b], &gt, &MetricOptions { hit_threshold_m: 1.0, ..paper() }).unwrap();
        assert_close!(p.ade, 0.25);
        assert_eq!(p.fde, 0.0);
        assert_close!(p.hd, 2.0);
        assert_close!(p.max_err, 2.0);
        assert!(!p.hit);
    }

    #[test]
    fn numpy_interp_matches_numpy_on_unsorted_xp() {
        // Reference values from numpy's algorithm worked by hand.
        // xp = [0, 2, 1], fp = [0, 10, 20]. numpy first compares with xp[-1] and xp[0], then
        // (len <= 4) scans i = 1.. while key >= xp[i]:
        //  x = 0.5: not > xp[2] = 1, not < 0; 0.5 >= 2? no -> j = 0: slope 10/2 = 5 -> 2.5.
        //  x = 1.5 and x = 2: > xp[2] = 1 -> "above the range" -> right = fp[2] = 20.
        //  x = 1: not > 1; 1 >= 2? no -> j = 0 -> 5.
        let r = np_interp(&[0.5, 1.5, 2.0, 1.0], &[0.0, 2.0, 1.0], &[0.0, 10.0, 20.0]);
        assert_eq!(r, vec![2.5, 20.0, 20.0, 5.0]);
        // Sorted, with the exact-knot and end cases.
        let r = np_interp(&[-1.0, 0.0, 1.0, 2.5, 3.0, 4.0], &[0.0, 1.0, 2.0, 3.0], &[0.0, 10.0, 20.0, 30.0]);
        assert_eq!(r, vec![0.0, 0.0, 10.0, 25.0, 30.0, 30.0]);
        // len > 4 uses the guessed bisection: sorted xp gives plain linear interpolation.
        let xp: Vec<f64> = (0..8).map(|i| i as f64).collect();
        let fp: Vec<f64> = (0..8).map(|i| (i * i) as f64).collect();
        let r = np_interp(&[0.5, 3.5, 6.5, 7.0, 6.9], &xp, &fp);
        assert_eq!(r, vec![0.5, 12.5, 42.5, 49.0, 13.0 * (6.9 - 6.0) + 36.0]);
        // Pairwise sum: 20 elements, 8 accumulators then 4 in sequence.
        let v: Vec<f64> = (0..20).map(|i| i as f64).collect();
        assert_eq!(pairwise_sum(&v), 190.0);
        assert_eq!(np_linspace(0.0, 14.0, 20)[19], 14.0);
        assert_eq!(np_linspace(3.0, 3.0, 20), vec![3.0; 20]);
    }

    #[test]
    fn bad_inputs_are_errors() {
        let gt = straight();
        let short = vec![[0.0, 0.0]; 7];
        let empty: Vec<Vec<[f64; 2]>> = vec![];
        let is_arg = |r: Result<SceneMetrics>| matches!(r, Err(Error::Arg { .. }));
        for opts in [paper(), upstream()] {
            assert!(is_arg(scene_metrics(&empty, &gt, &opts)), "K = 0");
            assert!(is_arg(scene_metrics(std::slice::from_ref(&short), &gt, &opts)), "length mismatch");
            assert!(is_arg(scene_metrics(&[gt.clone(), short.clone()], &gt, &opts)), "second sample");
            assert!(is_arg(scene_metrics(&[Vec::<[f64; 2]>::new()], &[], &opts)), "empty GT");
            let mut nan = gt.clone();
            nan[3][1] = f64::NAN;
            assert!(is_arg(scene_metrics(&[nan.clone()], &gt, &opts)), "NaN sample");
            assert!(is_arg(scene_metrics(std::slice::from_ref(&gt), &nan, &opts)), "NaN GT");
            let mut inf = gt.clone();
            inf[0][0] = f64::INFINITY;
            assert!(is_arg(scene_metrics(&[inf], &gt, &opts)), "inf sample");
            assert!(is_arg(scene_metrics_flat(&gt[..7], &gt, &opts)), "flat not a multiple");
            assert!(is_arg(scene_metrics_flat(&[], &gt, &opts)), "flat empty");
        }
        let bad_d = MetricOptions { variant: MetricVariant::Paper, hit_threshold_m: f64::NAN };
        assert!(is_arg(scene_metrics(std::slice::from_ref(&gt), &gt, &bad_d)));
        assert!(matches!(hausdorff(&[], &gt), Err(Error::Arg { .. })));
        assert!(matches!(displacement(&short, &gt), Err(Error::Arg { .. })));
        assert!(matches!(upstream_lateral(&short, &gt), Err(Error::Arg { .. })));
        assert!(matches!(samples_from_f32(&[0.0; 15], 8), Err(Error::Arg { .. })));
        assert!(matches!(samples_from_f32(&[0.0; 16], 0), Err(Error::Arg { .. })));
        assert!(matches!(MetricVariant::parse("nope"), Err(Error::Arg { .. })));
        // The error names the offending sample.
        let msg = scene_metrics(&[gt.clone(), short], &gt, &paper()).unwrap_err().to_string();
        assert!(msg.contains("sample 1") && msg.contains("7 waypoints"), "{msg}");
    }

    #[test]
    fn flat_and_f32_inputs_agree() {
        let gt = straight();
        let a = shifted(&gt, 1.0, 0.0);
        let b = shifted(&gt, -0.5, 0.0);
        let flat: Vec<[f64; 2]> = a.iter().chain(&b).copied().collect();
        let m1 = scene_metrics(&[a.clone(), b.clone()], &gt, &paper()).unwrap();
        let m2 = scene_metrics_flat(&flat, &gt, &paper()).unwrap();
        assert_eq!(m1, m2);
        let f32s: Vec<f32> = flat.iter().flat_map(|p| [p[0] as f32, p[1] as f32]).collect();
        let samples = samples_from_f32(&f32s, 8).unwrap();
        assert_eq!(samples.len(), 2);
        assert_eq!(samples[1][7], [-0.5, 14.0]);
        assert_eq!(scene_metrics(&samples, &gt, &paper()).unwrap(), m1);
        // Fixed-size arrays work as samples too.
        let arr: [[[f64; 2]; 8]; 1] = [a.clone().try_into().unwrap()];
        assert_eq!(scene_metrics(&arr, &gt, &paper()).unwrap().ade, 1.0);
    }

    #[test]
    fn accumulator_means_and_count() {
        // Scene 1: dx 0.5 -> ADE 0.5, FDE 0.5, HD 0.5, hit.
        // Scene 2: dx 3 -> 3, 3, 3, no hit.
        // Means: ADE 1.75, FDE 1.75, HD 1.75, HitRate 0.5, count 2.
        let gt = straight();
        let mut acc = MetricsAccumulator::new(paper());
        assert!(acc.summary().is_none());
        acc.add_scene(&[shifted(&gt, 0.5, 0.0)], &gt).unwrap();
        acc.add_scene(&[shifted(&gt, 3.0, 0.0)], &gt).unwrap();
        // A failing scene is not counted.
        assert!(acc.add_scene(&[vec![[0.0, 0.0]; 3]], &gt).is_err());
        let s = acc.summary().unwrap();
        assert_eq!(s.scenes, 2);
        assert_eq!(acc.count(), 2);
        assert_eq!(acc.hits(), 1);
        assert_close!(s.min_ade, 1.75);
        assert_close!(s.min_fde, 1.75);
        assert_close!(s.hd, 1.75);
        assert_close!(s.hit_rate, 0.5);
        assert_eq!(s.variant, MetricVariant::Paper);
        // Merging two halves gives the same summary.
        let mut a = MetricsAccumulator::new(paper());
        a.add_scene(&[shifted(&gt, 0.5, 0.0)], &gt).unwrap();
        let mut b = MetricsAccumulator::new(paper());
        b.add_scene(&[shifted(&gt, 3.0, 0.0)], &gt).unwrap();
        a.merge(&b).unwrap();
        assert_eq!(a.summary(), acc.summary());
        assert!(a.merge(&MetricsAccumulator::new(upstream())).is_err());
        // The summary serialises (for eval reports).
        let json = serde_json::to_string(&s).unwrap();
        assert!(json.contains("\"variant\":\"paper\"") && json.contains("\"hit_rate\":0.5"), "{json}");
    }
}
