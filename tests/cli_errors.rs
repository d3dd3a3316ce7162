//! Bad input gets a non-zero exit and one message naming the input, never a panic.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

const BIN: &str = env!("CARGO_BIN_EXE_topodiffuser");

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn tmp(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("cli_errors");
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// An untrained compact checkpoint made once by `topodiffuser init`.
fn weights() -> &'static Path {
    static W: OnceLock<PathBuf> = OnceLock::new();
    W.get_or_init(|| {
        let path = tmp("untrained-compact.safetensors");
        let out = Command::new(BIN).args(["init", "--preset", "compact", "--seed", "0", "--out"]).arg(&path).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        path
    })
}

struct Inputs {
    scan: PathBuf,
    history: PathBuf,
    route: PathBuf,
}

fn good() -> Inputs {
    let ex = root().join("data/examples/07_000000");
    Inputs { scan: root().join("data/kitti/velodyne/07/000000.bin"), history: ex.join("history.csv"), route: ex.join("route.csv") }
}

/// Runs `predict` and returns (success, stderr).
fn predict(inp: &Inputs, weights: &Path, extra: &[&str]) -> (bool, String) {
    let out = Command::new(BIN)
        .arg("predict")
        .arg("--weights")
        .arg(weights)
        .arg("--scan")
        .arg(&inp.scan)
        .arg("--history")
        .arg(&inp.history)
        .arg("--route")
        .arg(&inp.route)
        .args(extra)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!stderr.contains("panicked"), "panic: {stderr}");
    (out.status.success(), stderr)
}

/// Asserts a clean failure whose message contains every one of `needles`.
fn fails_naming(result: (bool, String), needles: &[&str]) {
    let (ok, stderr) = result;
    assert!(!ok, "expected failure, got success");
    assert!(stderr.starts_with("error: "), "one-line error expected: {stderr}");
    for n in needles {
        assert!(stderr.contains(n), "message should name `{n}`: {stderr}");
    }
}

fn write(name: &str, bytes: &[u8]) -> PathBuf {
    let p = tmp(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

#[test]
fn good_inputs_predict_and_are_labelled_untrained() {
    let json = tmp("good.json");
    let out = Command::new(BIN)
        .args(["predict", "--samples", "3", "--steps", "4", "--json"])
        .arg(&json)
        .arg("--weights")
        .arg(weights())
        .arg("--scan")
        .arg(good().scan)
        .arg("--history")
        .arg(good().history)
        .arg("--route")
        .arg(good().route)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("UNTRAINED"));
    let doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(doc["trained"], false);
    assert_eq!(doc["trajectories"].as_array().unwrap().len(), 3);
    assert_eq!(doc["trajectories"][0].as_array().unwrap().len(), 8);
}

#[test]
fn truncated_or_odd_sized_scan_is_refused() {
    let real = std::fs::read(good().scan).unwrap();
    let odd = write("odd.bin", &real[..real.len() - 6]);
    fails_naming(predict(&Inputs { scan: odd, ..good() }, weights(), &[]), &["odd.bin", "16"]);
}

#[test]
fn empty_scan_is_refused() {
    let empty = write("empty.bin", &[]);
    fails_naming(predict(&Inputs { scan: empty, ..good() }, weights(), &[]), &["empty.bin"]);
}

#[test]
fn non_finite_scan_values_are_refused() {
    let mut bytes = std::fs::read(good().scan).unwrap();
    bytes[16 * 10..16 * 10 + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    let nan = write("nan.bin", &bytes);
    fails_naming(predict(&Inputs { scan: nan, ..good() }, weights(), &[]), &["nan.bin"]);
    bytes[16 * 10..16 * 10 + 4].copy_from_slice(&f32::INFINITY.to_le_bytes());
    let inf = write("inf.bin", &bytes);
    fails_naming(predict(&Inputs { scan: inf, ..good() }, weights(), &[]), &["inf.bin"]);
}

#[test]
fn malformed_csv_is_refused() {
    let text = write("text.csv", b"x,y\n1.0,2.0\nhello,world\n");
    fails_naming(predict(&Inputs { history: text, ..good() }, weights(), &[]), &["text.csv", "3"]);
    let one_col = write("one_col.csv", b"1.0\n2.0\n");
    fails_naming(predict(&Inputs { route: one_col, ..good() }, weights(), &[]), &["one_col.csv"]);
    let nan = write("nan.csv", b"1.0,2.0\nNaN,3.0\n");
    fails_naming(predict(&Inputs { route: nan, ..good() }, weights(), &[]), &["nan.csv"]);
    let inf = write("inf.csv", b"1.0,inf\n2.0,3.0\n");
    fails_naming(predict(&Inputs { history: inf, ..good() }, weights(), &[]), &["inf.csv"]);
}

#[test]
fn route_with_fewer_than_two_points_is_refused() {
    let short = write("short_route.csv", b"x,y\n0.0,2.0\n");
    fails_naming(predict(&Inputs { route: short, ..good() }, weights(), &[]), &["short_route.csv", "2 points"]);
}

#[test]
fn malformed_safetensors_header_is_refused() {
    let garbage = write("garbage.safetensors", b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all");
    fails_naming(predict(&good(), &garbage, &[]), &["garbage.safetensors", "safetensors"]);
    let huge = write("huge_header.safetensors", &u64::MAX.to_le_bytes());
    fails_naming(predict(&good(), &huge, &[]), &["huge_header.safetensors"]);
}

#[test]
fn weights_without_config_need_a_preset() {
    // A file with the right tensors but no metadata, like a converted upstream checkpoint.
    let bytes = std::fs::read(weights()).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    header.as_object_mut().unwrap().remove("__metadata__");
    let mut h = serde_json::to_vec(&header).unwrap();
    h.resize(h.len().div_ceil(8) * 8, b' ');
    let mut out = (h.len() as u64).to_le_bytes().to_vec();
    out.extend(h);
    out.extend(&bytes[8 + n..]);
    let bare = write("bare.safetensors", &out);
    fails_naming(predict(&good(), &bare, &[]), &["bare.safetensors", "--preset"]);
    let (ok, err) = predict(&good(), &bare, &["--preset", "compact", "--steps", "2", "--samples", "1"]);
    assert!(ok, "{err}");
    fails_naming(predict(&good(), &bare, &["--preset", "paper"]), &["bare.safetensors", "tensor"]);
}

#[test]
fn zero_samples_and_steps_out_of_range_are_refused() {
    fails_naming(predict(&good(), weights(), &["--samples", "0"]), &["samples"]);
    fails_naming(predict(&good(), weights(), &["--steps", "0"]), &["steps", "1..=100"]);
    fails_naming(predict(&good(), weights(), &["--steps", "101"]), &["steps", "1..=100"]);
}

#[test]
fn bad_noise_files_are_refused() {
    let mk = |name: &str, k: usize, n: usize, poison: bool| {
        let mut x_t = vec![0.5f32; k * 16];
        if poison {
            x_t[3] = f32::NAN;
        }
        let z = vec![0.1f32; n * k * 16];
        let path = tmp(name);
        topodiffuser::weights::write_f32(
            &path,
            &[("x_T".into(), vec![k, 8, 2], x_t), ("z".into(), vec![n, k, 8, 2], z)],
            Default::default(),
        )
        .unwrap();
        path
    };
    let good_noise = mk("noise_ok.safetensors", 2, 3, false);
    let (ok, err) = predict(&good(), weights(), &["--samples", "2", "--steps", "3", "--noise", good_noise.to_str().unwrap()]);
    assert!(ok, "{err}");
    let nan = mk("noise_nan.safetensors", 2, 3, true);
    fails_naming(
        predict(&good(), weights(), &["--samples", "2", "--steps", "3", "--noise", nan.to_str().unwrap()]),
        &["noise_nan", "x_T", "non-finite"],
    );
    fails_naming(
        predict(&good(), weights(), &["--samples", "3", "--steps", "3", "--noise", good_noise.to_str().unwrap()]),
        &["noise_ok", "x_T", "shape"],
    );
}

#[test]
fn gpu_backend_name_is_validated() {
    fails_naming(predict(&good(), weights(), &["--backend", "tpu"]), &["backend", "tpu"]);
}

#[test]
fn an_unknown_or_misplaced_cpu_option_is_refused() {
    fails_naming(predict(&good(), weights(), &["--backend", "cpu", "--denoiser-weights", "f8"]), &["denoiser-weights", "f8", "f16"]);
    fails_naming(predict(&good(), weights(), &["--backend", "gpu", "--denoiser-weights", "f16"]), &["denoiser-weights", "cpu"]);
    fails_naming(
        predict(&good(), weights(), &["--backend", "cpu", "--encoder-convs", "fft"]),
        &["encoder-convs", "fft", "winograd", "direct"],
    );
    fails_naming(predict(&good(), weights(), &["--backend", "gpu", "--encoder-convs", "direct"]), &["encoder-convs", "cpu"]);
    fails_naming(
        predict(&good(), weights(), &["--backend", "cpu", "--denoise-split", "halves"]),
        &["denoise-split", "halves", "auto", "team", "rows"],
    );
    fails_naming(predict(&good(), weights(), &["--backend", "gpu", "--denoise-split", "team"]), &["denoise-split", "team", "cpu"]);
    let bench = |args: &[&str]| {
        let out = Command::new(BIN).arg("bench").args(args).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr).to_string();
        assert!(!stderr.contains("panicked"), "panic: {stderr}");
        (out.status.success(), stderr)
    };
    fails_naming(bench(&["--backends", "gpu", "--denoiser-weights", "f16"]), &["denoiser-weights", "f16", "cpu"]);
    fails_naming(bench(&["--denoiser-weights", "f32,bf16"]), &["denoiser-weights", "bf16"]);
    fails_naming(bench(&["--backends", "cpu,gpu", "--encoder-convs", "direct"]), &["encoder-convs", "Gpu", "cpu"]);
    fails_naming(bench(&["--denoise-split", "auto,bogus"]), &["denoise-split", "bogus"]);
    fails_naming(bench(&["--backends", "gpu", "--denoise-split", "rows"]), &["denoise-split", "Gpu", "cpu"]);
}
