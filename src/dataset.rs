//! `topodiffuser dataset`: simulated KITTI-like samples around the real KITTI trajectories,
//! rasterised by the engine's own rasteriser, in the format `train/dataset.py` reads.
//!
//! Layout (docs/DATASET.md):
//! ```text
//! D/meta.json                    format, config, splits, counts, seed
//! D/NN/samples.jsonl             {"id", "frame", "history" [5], "future" [8], "route" [20]} per line
//! D/NN/bev/FFFFFF.png            8-bit grey, W0 × 5·H0: channel c is rows [c·H0, (c+1)·H0)
//! D/NN/target/FFFFFF.png         8-bit grey, W1 × H1: road-segmentation target (0 / 255)
//! D/NN/velodyne/FFFFFF.bin       the simulated scan (only with --keep-scans)
//! ```

use std::io::Write;
use std::path::{Path, PathBuf};

use nalgebra::Matrix4;
use rayon::prelude::*;
use serde::Serialize;

use crate::bev::{self, Bev};
use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::kitti;
use crate::sim::{self, Hdl64e, MapRoute, RouteParams, World, WorldParams};

pub const FORMAT: &str = "topodiffuser-dataset/1";
/// Train and test sequences of the paper (SPEC §8).
pub const TRAIN: [&str; 4] = ["00", "02", "05", "07"];
pub const TEST: [&str; 3] = ["08", "09", "10"];
/// The paper's sample counts, printed next to ours.
pub const PAPER_COUNTS: [(&str, usize); 4] = [("train", 3860), ("08", 1391), ("09", 530), ("10", 349)];

pub const N_HISTORY: usize = 5;
pub const KEYFRAME_SPACING_M: f64 = 2.0;
/// Thickness of the road-segmentation target's path (SPEC §2).
pub const TARGET_THICKNESS_PX: i32 = 3;

/// One sample's trajectories, as written to `samples.jsonl`.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct SampleRecord {
    pub id: String,
    pub frame: usize,
    pub history: Vec<[f64; 2]>,
    pub future: Vec<[f64; 2]>,
    pub route: Vec<[f64; 2]>,
    /// Scene type of a hand-picked example (intersection, curve, straight).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kind: Option<String>,
}

/// What to generate.
#[derive(Clone, Debug)]
pub struct DatasetOptions {
    pub out: PathBuf,
    /// Folder with `poses/NN.txt`.
    pub kitti_dir: PathBuf,
    pub config: ModelConfig,
    pub sequences: Vec<String>,
    pub seed: u64,
    /// Keep every `stride`-th sample (1 = all); for small test subsets.
    pub stride: usize,
    /// At most this many samples per sequence.
    pub max_per_sequence: Option<usize>,
    pub keep_scans: bool,
    pub progress: bool,
}

/// A sequence's scene generator: the world around its real path, the sensor and the map route.
pub struct SequenceSim {
    pub velo: Vec<Matrix4<f64>>,
    pub keyframes: Vec<usize>,
    pub world: World,
    pub route: MapRoute,
    pub lidar: Hdl64e,
    pub seed: u64,
}

/// The seed of sequence `seq` derived from the dataset seed.
pub fn sequence_seed(seed: u64, seq: u32) -> u64 {
    sim::mix64(seed ^ (0x5345_5100 + seq as u64))
}

impl SequenceSim {
    pub fn new(kitti_dir: &Path, seq: &str, seed: u64) -> Result<Self> {
        let n: u32 = seq.parse().map_err(|_| Error::arg("sequence", format!("expected a two-digit KITTI sequence, got `{seq}`")))?;
        let cam = kitti::read_poses(&kitti_dir.join("poses").join(format!("{seq}.txt")))?;
        let velo = kitti::velo_poses(&cam, &kitti::tr_velo_to_cam(n)?);
        let keyframes = kitti::keyframes(&velo, KEYFRAME_SPACING_M);
        let seed = sequence_seed(seed, n);
        let world = World::generate(&velo, seed, &WorldParams::default());
        let route = MapRoute::build(&world, seed, &RouteParams::default());
        Ok(SequenceSim { velo, keyframes, world, route, lidar: Hdl64e::kitti(), seed })
    }

    /// Keyframe indices that have a full history and future.
    pub fn sample_keyframes(&self) -> Vec<usize> {
        (0..self.keyframes.len()).filter(|&k| kitti::ego_tracks(&self.velo, &self.keyframes, k, N_HISTORY, 8).is_some()).collect()
    }

    /// Scan, trajectories and route of keyframe `k`.
    pub fn sample(&self, seq: &str, k: usize) -> Option<(Vec<[f32; 4]>, SampleRecord)> {
        let tracks = kitti::ego_tracks(&self.velo, &self.keyframes, k, N_HISTORY, 8)?;
        let frame = self.keyframes[k];
        let pose = &self.velo[frame];
        let scan = self.lidar.scan(&self.world, pose, sim::frame_seed(self.seed, frame as u64));
        let route = self.route.route_for(&self.world, frame, pose);
        let record =
            SampleRecord { id: format!("{seq}_{frame:06}"), frame, history: tracks.history, future: tracks.future, route, kind: None };
        Some((scan, record))
    }
}

/// The raster as 8-bit grey, channels stacked vertically (`round(255 · v)`).
pub fn bev_png(b: &Bev) -> image::GrayImage {
    let data = b.data.iter().map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8).collect();
    image::GrayImage::from_raw(b.width as u32, (5 * b.height) as u32, data).expect("5·H·W bytes")
}

/// The road-segmentation target of one sample on the road map's grid.
pub fn road_target(cfg: &ModelConfig, r: &SampleRecord) -> Vec<f32> {
    let path: Vec<[f64; 2]> = r.history.iter().chain(&r.future).copied().collect();
    bev::road_target(&cfg.bev, cfg.road_size(), &path, TARGET_THICKNESS_PX)
}

fn save_png(img: &image::GrayImage, path: &Path) -> Result<()> {
    img.save(path).map_err(|e| Error::input(path, format!("cannot write PNG: {e}")))
}

fn mkdir(p: &Path) -> Result<()> {
    std::fs::create_dir_all(p).map_err(|e| Error::io(p, e))
}

/// Writes the dataset and returns the sample count per sequence.
pub fn write(opts: &DatasetOptions) -> Result<Vec<(String, usize)>> {
    mkdir(&opts.out)?;
    let cfg = &opts.config;
    let (h1, w1) = cfg.road_size();
    let mut counts = Vec::new();
    for seq in &opts.sequences {
        let sim = SequenceSim::new(&opts.kitti_dir, seq, opts.seed)?;
        let mut keys: Vec<usize> = sim.sample_keyframes().into_iter().step_by(opts.stride.max(1)).collect();
        if let Some(m) = opts.max_per_sequence {
            keys.truncate(m);
        }
        let dir = opts.out.join(seq);
        for sub in ["bev", "target"].iter().chain(opts.keep_scans.then_some(&"velodyne")) {
            mkdir(&dir.join(sub))?;
        }
        let bar = progress_bar(opts.progress, keys.len() as u64, seq);
        let records: Vec<SampleRecord> = keys
            .par_iter()
            .map(|&k| -> Result<SampleRecord> {
                let (scan, rec) = sim.sample(seq, k).expect("sample keyframes have tracks");
                let raster = bev::rasterize(&cfg.bev, &scan, &rec.history, &rec.route);
                save_png(&bev_png(&raster), &dir.join("bev").join(format!("{:06}.png", rec.frame)))?;
                let target: Vec<u8> = road_target(cfg, &rec).iter().map(|&v| if v > 0.5 { 255 } else { 0 }).collect();
                let img = image::GrayImage::from_raw(w1 as u32, h1 as u32, target).expect("H1·W1 bytes");
                save_png(&img, &dir.join("target").join(format!("{:06}.png", rec.frame)))?;
                if opts.keep_scans {
                    kitti::write_velodyne(&dir.join("velodyne").join(format!("{:06}.bin", rec.frame)), &scan)?;
                }
                bar.inc(1);
                Ok(rec)
            })
            .collect::<Result<_>>()?;
        bar.finish_and_clear();
        let path = dir.join("samples.jsonl");
        let mut f = std::io::BufWriter::new(std::fs::File::create(&path).map_err(|e| Error::io(&path, e))?);
        for r in &records {
            writeln!(f, "{}", serde_json::to_string(r).expect("json")).map_err(|e| Error::io(&path, e))?;
        }
        counts.push((seq.clone(), records.len()));
    }
    let meta = serde_json::json!({
        "format": FORMAT,
        "config": serde_json::from_str::<serde_json::Value>(&cfg.to_json()).expect("config json"),
        "splits": {"train": TRAIN, "test": TEST},
        "counts": counts.iter().cloned().collect::<std::collections::BTreeMap<_, _>>(),
        "seed": opts.seed,
        "stride": opts.stride,
        "bev_encoding": "u8 = round(255 * value)",
        "made_by": "topodiffuser dataset",
    });
    let path = opts.out.join("meta.json");
    std::fs::write(&path, serde_json::to_string_pretty(&meta).expect("json")).map_err(|e| Error::io(&path, e))?;
    Ok(counts)
}

/// A progress bar on stderr, or a hidden one.
pub fn progress_bar(show: bool, len: u64, label: &str) -> indicatif::ProgressBar {
    if !show {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(len);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{prefix:>4} [{bar:40}] {pos}/{len} {per_sec} eta {eta}")
            .expect("template")
            .progress_chars("=> "),
    );
    bar.set_prefix(label.to_string());
    bar
}

/// Reads one sequence of a dataset back: records and the dequantised rasters on demand.
pub struct DatasetReader {
    pub root: PathBuf,
    pub config: ModelConfig,
    /// The sequences listed in `counts`, in order.
    pub sequences: Vec<String>,
}

impl DatasetReader {
    pub fn open(root: &Path) -> Result<Self> {
        let path = root.join("meta.json");
        let text = crate::input_file::read_text(&path)?;
        let meta: serde_json::Value = serde_json::from_str(&text).map_err(|e| Error::input(&path, format!("not JSON: {e}")))?;
        if meta["format"] != FORMAT {
            return Err(Error::input(&path, format!("field `format`: expected \"{FORMAT}\"")));
        }
        let config = ModelConfig::from_json(&meta["config"].to_string())
            .map_err(|e| Error::input(&path, format!("field `config`: {}", e.into_detail())))?;
        let counts = meta["counts"].as_object().ok_or_else(|| Error::input(&path, "field `counts`: expected an object"))?;
        // The writer names sequences by their KITTI number; a key that is not one would name a
        // directory outside the dataset (`..`) and key no scene's noise.
        let number = |k: &str| !k.is_empty() && k.bytes().all(|b| b.is_ascii_digit()) && k.parse::<u32>().is_ok();
        if let Some(key) = counts.keys().find(|k| !number(k)) {
            return Err(Error::input(&path, format!("field `counts`: key `{key}`: expected a KITTI sequence number such as \"08\"")));
        }
        Ok(DatasetReader { root: root.to_path_buf(), config, sequences: counts.keys().cloned().collect() })
    }

    /// `seq`'s KITTI number, refusing a sequence the dataset does not list.
    pub fn sequence_number(&self, seq: &str) -> Result<u32> {
        match self.sequences.iter().find(|s| *s == seq) {
            Some(s) => s.parse().map_err(|_| Error::Internal(format!("dataset sequence `{s}` was checked to be a number"))),
            None => Err(Error::arg(
                "sequence",
                format!("`{seq}` is not in the dataset at {}, which has {}", self.root.display(), self.sequences.join(", ")),
            )),
        }
    }

    /// The records of sequence `seq`, refusing one whose future has another count of waypoints
    /// than the config's or whose route has fewer than 2 points: the error names the file, the
    /// line and the record's id. (A non-finite coordinate cannot be read: JSON has no NaN, and
    /// serde_json refuses a number out of f64's range.)
    pub fn records(&self, seq: &str) -> Result<Vec<SampleRecord>> {
        self.sequence_number(seq)?;
        let path = self.root.join(seq).join("samples.jsonl");
        let text = crate::input_file::read_text(&path)?;
        let waypoints = self.config.waypoints;
        text.lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty())
            .map(|(i, l)| {
                let bad = |what: String| Error::input(&path, format!("line {}: {what}", i + 1));
                let r: SampleRecord = serde_json::from_str(l).map_err(|e| bad(e.to_string()))?;
                let bad = |what: String| bad(format!("record `{}`: {what}", r.id));
                if r.future.len() != waypoints {
                    return Err(bad(format!("field `future`: expected {waypoints} waypoints (the config's), got {}", r.future.len())));
                }
                if r.route.len() < 2 {
                    return Err(bad(format!("field `route`: expected at least 2 points, got {}", r.route.len())));
                }
                Ok(r)
            })
            .collect()
    }

    /// The raster of one sample, `[5, H0, W0]` in [0, 1].
    pub fn bev(&self, seq: &str, frame: usize) -> Result<Vec<f32>> {
        let path = self.root.join(seq).join("bev").join(format!("{frame:06}.png"));
        let img = image::open(&path).map_err(|e| Error::input(&path, format!("cannot read PNG: {e}")))?.to_luma8();
        let (h, w) = (self.config.bev.height, self.config.bev.width);
        if img.width() as usize != w || img.height() as usize != 5 * h {
            return Err(Error::input(&path, format!("size {}x{}, expected {w}x{}", img.width(), img.height(), 5 * h)));
        }
        Ok(img.into_raw().into_iter().map(|v| v as f32 / 255.0).collect())
    }
}
