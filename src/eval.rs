//! `topodiffuser eval`: the paper's Table I (FDE, minADE, HitRate, HD, time) per test sequence,
//! for TopoDiffuser and honest baselines, under the paper's metrics and the upstream variant.

use serde::Serialize;

use crate::baselines;
use crate::dataset::{self, DatasetReader, SampleRecord};
use crate::error::{Error, Result};
use crate::metrics::{MetricOptions, MetricsAccumulator, MetricsSummary};
use crate::noise::Noise;
use crate::predictor::{PredictOptions, Predictor};
use crate::sim::mix64;

#[derive(Clone, Debug)]
pub struct EvalOptions {
    pub sequences: Vec<String>,
    pub samples: usize,
    pub steps: usize,
    pub seed: u64,
    /// Evaluate at most this many scenes per sequence (evenly spaced).
    pub max_scenes: Option<usize>,
    pub progress: bool,
}

/// One method on one sequence.
#[derive(Clone, Debug, Serialize)]
pub struct Row {
    pub method: String,
    pub sequence: String,
    /// Hypotheses per scene.
    pub k: usize,
    pub paper: MetricsSummary,
    pub upstream: MetricsSummary,
    /// Median seconds per prediction (the learned method only).
    pub time_s: Option<f64>,
}

struct Acc {
    paper: MetricsAccumulator,
    upstream: MetricsAccumulator,
}

impl Acc {
    fn new() -> Self {
        Acc { paper: MetricsAccumulator::new(MetricOptions::paper()), upstream: MetricsAccumulator::new(MetricOptions::upstream()) }
    }
    fn add<S: AsRef<[[f64; 2]]>>(&mut self, samples: &[S], gt: &[[f64; 2]]) -> Result<()> {
        self.paper.add_scene(samples, gt)?;
        self.upstream.add_scene(samples, gt)?;
        Ok(())
    }
    fn row(&self, method: &str, seq: &str, k: usize, time_s: Option<f64>) -> Result<Row> {
        let none = || Error::arg("data", format!("sequence {seq} has no scenes"));
        Ok(Row {
            method: method.into(),
            sequence: seq.into(),
            k,
            paper: self.paper.summary().ok_or_else(none)?,
            upstream: self.upstream.summary().ok_or_else(none)?,
            time_s,
        })
    }
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    v.sort_by(f64::total_cmp);
    (!v.is_empty()).then(|| v[v.len() / 2])
}

/// The scenes of `seq`, at most `max` of them, evenly spaced.
fn scenes(data: &DatasetReader, seq: &str, max: Option<usize>) -> Result<Vec<SampleRecord>> {
    let records = data.records(seq)?;
    Ok(match max.filter(|&m| m < records.len()) {
        Some(m) => {
            let stride = records.len() as f64 / m as f64;
            (0..m).map(|i| records[(i as f64 * stride) as usize].clone()).collect()
        }
        None => records,
    })
}

/// The noise of scene `i` of sequence number `seq`: its own Philox key, so scenes do not share
/// noise.
fn scene_noise(seed: u64, seq: u32, i: usize) -> Noise {
    Noise::Seeded(mix64(seed ^ ((u64::from(seq) << 32) | i as u64)))
}

fn check_grid(predictor: &Predictor, data: &DatasetReader) -> Result<()> {
    if predictor.config().bev == data.config.bev {
        return Ok(());
    }
    Err(Error::input(
        data.root.join("meta.json"),
        format!(
            "the dataset's raster grid (preset `{}`) differs from the weights' (preset `{}`)",
            data.config.name,
            predictor.config().name
        ),
    ))
}

/// One ablation setting, pooled over the evaluated sequences.
#[derive(Clone, Debug, Serialize)]
pub struct AblationRow {
    pub steps: usize,
    pub samples: usize,
    pub paper: MetricsSummary,
    pub upstream: MetricsSummary,
    pub time_s: Option<f64>,
}

/// TopoDiffuser at each `(steps, samples)` of `grid`, pooled over `opts.sequences`.
/// Refuses an ablation grid of `(steps, K)` the predictor cannot run: any for the MTP baseline
/// (it has neither), else what [`Predictor::check`] refuses.
pub fn check_ablation(predictor: &Predictor, grid: &[(usize, usize)]) -> Result<()> {
    if predictor.is_mtp() && !grid.is_empty() {
        return Err(Error::arg("ablate", "the steps and samples ablations are for the diffusion model, not the MTP baseline"));
    }
    grid.iter().try_for_each(|&(steps, samples)| predictor.check(samples, steps))
}

pub fn ablate(predictor: &mut Predictor, data: &DatasetReader, opts: &EvalOptions, grid: &[(usize, usize)]) -> Result<Vec<AblationRow>> {
    check_grid(predictor, data)?;
    check_ablation(predictor, grid)?;
    let all: Vec<(&str, u32, Vec<SampleRecord>)> = (opts.sequences.iter())
        .map(|s| Ok((s.as_str(), data.sequence_number(s)?, scenes(data, s, opts.max_scenes)?)))
        .collect::<Result<_>>()?;
    let n: usize = all.iter().map(|(_, _, r)| r.len()).sum();
    let bar = dataset::progress_bar(opts.progress, (n * grid.len()) as u64, "ablation");
    let mut rows = Vec::new();
    for &(steps, samples) in grid {
        let mut acc = Acc::new();
        let mut times = Vec::new();
        for &(seq, number, ref records) in &all {
            for (i, r) in records.iter().enumerate() {
                let bev = data.bev(seq, r.frame)?;
                let out = predictor.predict(&bev, &PredictOptions { samples, steps, noise: scene_noise(opts.seed, number, i) })?;
                times.push(out.times.total_s);
                acc.add(&out.trajectories, &r.future)?;
                bar.inc(1);
            }
        }
        let row = acc.row(&method_label(predictor), "pooled", samples, median(times))?;
        rows.push(AblationRow { steps, samples, paper: row.paper, upstream: row.upstream, time_s: row.time_s });
    }
    bar.finish_and_clear();
    Ok(rows)
}

/// An ablation as markdown (paper metrics, with the upstream variant's HitRate beside).
pub fn ablation_markdown(title: &str, rows: &[AblationRow]) -> String {
    let mut out = format!(
        "\n**{title}**\n\n| steps | K | scenes | FDE (m) | minADE (m) | HitRate (2 m) | HD (m) | upstream HitRate | time / prediction |\n|---|---|---|---|---|---|---|---|---|\n"
    );
    for r in rows {
        let m = &r.paper;
        let t = r.time_s.map_or("–".to_string(), |t| format!("{:.1} ms", t * 1e3));
        out += &format!(
            "| {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {} |\n",
            r.steps, r.samples, m.scenes, m.min_fde, m.min_ade, m.hit_rate, m.hd, r.upstream.hit_rate, t
        );
    }
    out
}

/// The table's name for a learned method: TopoDiffuser or the MTP baseline, with its input
/// modalities when they are not all three, and a warning for untrained weights.
pub fn method_label(p: &Predictor) -> String {
    let mut label = match &p.config().mtp {
        Some(m) => format!("MTP ({} modes)", m.modes),
        None => "TopoDiffuser".to_string(),
    };
    if !p.config().modalities.is_all() {
        label += &format!(" [{}]", p.config().modalities.as_str());
    }
    if !p.trained() {
        label += " (UNTRAINED)";
    }
    label
}

/// Evaluates `predictor`, the MTP baseline when given, and the geometric baselines on the test
/// sequences of `data`, scene by scene on the same scenes.
pub fn evaluate(predictor: &mut Predictor, mut mtp: Option<&mut Predictor>, data: &DatasetReader, opts: &EvalOptions) -> Result<Vec<Row>> {
    check_grid(predictor, data)?;
    if let Some(m) = mtp.as_deref() {
        check_grid(m, data)?;
        if !m.is_mtp() {
            return Err(Error::arg("mtp", "the --mtp weights are not an MTP baseline (train it with train/train.py --head mtp)"));
        }
    }
    let mut rows = Vec::new();
    for seq in &opts.sequences {
        let number = data.sequence_number(seq)?;
        let records = scenes(data, seq, opts.max_scenes)?;
        let (mut model, mut cv, mut route, mut mtp_acc) = (Acc::new(), Acc::new(), Acc::new(), Acc::new());
        let (mut times, mut mtp_times) = (Vec::new(), Vec::new());
        let bar = dataset::progress_bar(opts.progress, records.len() as u64, seq);
        for (i, r) in records.iter().enumerate() {
            let bev = data.bev(seq, r.frame)?;
            let noise = scene_noise(opts.seed, number, i);
            let out = predictor.predict(&bev, &PredictOptions { samples: opts.samples, steps: opts.steps, noise })?;
            times.push(out.times.total_s);
            model.add(&out.trajectories, &r.future)?;
            if let Some(m) = mtp.as_deref_mut() {
                let out = m.predict(&bev, &PredictOptions { samples: opts.samples, steps: opts.steps, noise: Noise::Seeded(0) })?;
                mtp_times.push(out.times.total_s);
                mtp_acc.add(&out.trajectories, &r.future)?;
            }
            cv.add(&[baselines::constant_velocity(&r.history, r.future.len())], &r.future)?;
            route.add(&[baselines::follow_route(&r.route, &r.future)], &r.future)?;
            bar.inc(1);
        }
        bar.finish_and_clear();
        rows.push(model.row(&method_label(predictor), seq, opts.samples, median(times))?);
        if let Some(m) = mtp.as_deref() {
            rows.push(mtp_acc.row(&method_label(m), seq, opts.samples, median(mtp_times))?);
        }
        rows.push(cv.row("constant velocity", seq, 1, None)?);
        rows.push(route.row("follow the route", seq, 1, None)?);
    }
    Ok(rows)
}

/// Table I as markdown: one block per metric variant, methods × sequences.
pub fn markdown(rows: &[Row]) -> String {
    let mut out = String::new();
    for (variant, pick) in [("paper metrics (SPEC §7)", 0), ("upstream variant (lateral, greedy)", 1)] {
        out += &format!("\n**{variant}**\n\n| method | seq | K | scenes | FDE (m) | minADE (m) | HitRate (2 m) | HD (m) | time / prediction |\n|---|---|---|---|---|---|---|---|---|\n");
        for r in rows {
            let m = if pick == 0 { &r.paper } else { &r.upstream };
            let t = r.time_s.map_or("–".to_string(), |t| format!("{:.1} ms", t * 1e3));
            out += &format!(
                "| {} | {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {} |\n",
                r.method, r.sequence, r.k, m.scenes, m.min_fde, m.min_ade, m.hit_rate, m.hd, t
            );
        }
    }
    out
}
