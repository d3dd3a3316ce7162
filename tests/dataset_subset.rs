//! A small seeded subset of the dataset: written by the engine, read back, byte-identical for
//! the same seed, different for another.

use std::path::{Path, PathBuf};

use topodiffuser::dataset::{self, DatasetOptions, DatasetReader};
use topodiffuser::ModelConfig;

fn write(name: &str, seed: u64) -> PathBuf {
    let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    std::fs::remove_dir_all(&out).ok();
    let opts = DatasetOptions {
        out: out.clone(),
        kitti_dir: PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("data/kitti"),
        config: ModelConfig::compact(),
        sequences: vec!["07".into(), "10".into()],
        seed,
        stride: 40,
        max_per_sequence: Some(3),
        keep_scans: false,
        progress: false,
    };
    let counts = dataset::write(&opts).unwrap();
    assert_eq!(counts, vec![("07".to_string(), 3), ("10".to_string(), 3)]);
    out
}

fn file_bytes(root: &Path, rel: &str) -> Vec<u8> {
    std::fs::read(root.join(rel)).unwrap()
}

#[test]
fn small_subset_round_trips_and_is_deterministic() {
    let a = write("ds_a", 7);
    let b = write("ds_b", 7);
    let c = write("ds_c", 8);
    let reader = DatasetReader::open(&a).unwrap();
    assert_eq!(reader.sequences, vec!["07", "10"]);
    let cfg = ModelConfig::compact();
    for seq in ["07", "10"] {
        let recs = reader.records(seq).unwrap();
        assert_eq!(recs.len(), 3);
        for r in &recs {
            assert_eq!(r.history.len(), 5);
            assert_eq!(r.future.len(), 8);
            assert_eq!(r.route.len(), 20);
            assert_eq!(r.future[0], [0.0, 0.0]);
            // Consecutive ground-truth waypoints are keyframes ≥ 2 m apart on the ground.
            for w in r.future.windows(2) {
                assert!(((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt() > 1.8);
            }
            let bev = reader.bev(seq, r.frame).unwrap();
            assert_eq!(bev.len(), 5 * cfg.bev.height * cfg.bev.width);
            let plane = cfg.bev.height * cfg.bev.width;
            assert!(bev[2 * plane..3 * plane].iter().filter(|&&v| v > 0.0).count() > 1000, "density channel has LiDAR");
            assert!(bev[3 * plane..4 * plane].contains(&1.0), "route channel is drawn");
            let target = image::open(a.join(seq).join("target").join(format!("{:06}.png", r.frame))).unwrap().to_luma8();
            assert_eq!((target.height() as usize, target.width() as usize), cfg.road_size());
            assert!(target.pixels().any(|p| p.0[0] == 255));
        }
        let jsonl = format!("{seq}/samples.jsonl");
        assert_eq!(file_bytes(&a, &jsonl), file_bytes(&b, &jsonl), "same seed, same records");
        assert_ne!(file_bytes(&a, &jsonl), file_bytes(&c, &jsonl), "another seed moves the routes");
        let png = format!("{seq}/bev/{:06}.png", recs[0].frame);
        assert_eq!(file_bytes(&a, &png), file_bytes(&b, &png), "same seed, same raster bytes");
        assert_ne!(file_bytes(&a, &png), file_bytes(&c, &png), "another seed, another world");
    }
}

#[test]
fn a_dataset_without_meta_is_refused_by_name() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("ds_empty");
    std::fs::create_dir_all(&dir).unwrap();
    let msg = DatasetReader::open(&dir).err().unwrap().to_string();
    assert!(msg.contains("meta.json"), "{msg}");
}

#[test]
fn a_record_that_does_not_fit_the_config_is_refused_by_file_line_and_id() {
    let root = write("ds_bad", 7);
    let path = root.join("07/samples.jsonl");
    let text = std::fs::read_to_string(&path).unwrap();
    let edit = |line: usize, f: &dyn Fn(&mut serde_json::Value)| {
        let mut lines: Vec<String> = text.lines().map(String::from).collect();
        let mut rec: serde_json::Value = serde_json::from_str(&lines[line]).unwrap();
        f(&mut rec);
        lines[line] = rec.to_string();
        std::fs::write(&path, lines.join("\n") + "\n").unwrap();
        rec["id"].as_str().unwrap().to_string()
    };
    let reader = DatasetReader::open(&root).unwrap();
    let refused = |needles: &[&str]| {
        let msg = reader.records("07").unwrap_err().to_string();
        for n in needles {
            assert!(msg.contains(n), "`{n}` missing from: {msg}");
        }
        assert!(msg.contains("samples.jsonl"), "{msg}");
    };
    let id = edit(1, &|r| r["future"].as_array_mut().unwrap().truncate(3));
    refused(&["line 2", &id, "field `future`", "expected 8 waypoints", "got 3"]);
    let id = edit(2, &|r| r["route"].as_array_mut().unwrap().truncate(1));
    refused(&["line 3", &id, "field `route`", "at least 2 points, got 1"]);
    std::fs::write(&path, &text).unwrap();
    assert_eq!(reader.records("07").unwrap().len(), 3, "the untouched file reads");
}

#[test]
fn a_sequence_the_dataset_does_not_list_is_refused() {
    let root = write("ds_sequences", 7);
    let reader = DatasetReader::open(&root).unwrap();
    assert_eq!(reader.sequence_number("10").unwrap(), 10);
    // `7` would be read from a directory that is not there, `..` from outside the dataset.
    for seq in ["7", "08", ".."] {
        let msg = reader.records(seq).unwrap_err().to_string();
        assert!(msg.starts_with(&format!("argument sequence: `{seq}` is not in the dataset")) && msg.ends_with("has 07, 10"), "{msg}");
    }
    // meta.json may list only KITTI sequence numbers, as the writer does.
    let meta_path = root.join("meta.json");
    let mut meta: serde_json::Value = serde_json::from_slice(&file_bytes(&root, "meta.json")).unwrap();
    meta["counts"]["../07"] = serde_json::json!(3);
    std::fs::write(&meta_path, meta.to_string()).unwrap();
    let msg = DatasetReader::open(&root).err().expect("refused").to_string();
    assert!(msg.contains("meta.json: field `counts`: key `../07`: expected a KITTI sequence number"), "{msg}");
}
