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

/// `predict` on these inputs and weights, then `extra`.
fn predict_command(inp: &Inputs, weights: &Path, extra: &[&str]) -> Command {
    let mut cmd = Command::new(BIN);
    cmd.arg("predict").arg("--weights").arg(weights);
    cmd.arg("--scan").arg(&inp.scan).arg("--history").arg(&inp.history).arg("--route").arg(&inp.route);
    cmd.args(extra);
    cmd
}

/// Runs `predict` and returns (success, stderr).
fn predict(inp: &Inputs, weights: &Path, extra: &[&str]) -> (bool, String) {
    let out = predict_command(inp, weights, extra).output().unwrap();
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
    let out = predict_command(&good(), weights(), &["--samples", "3", "--steps", "4", "--json", json.to_str().unwrap()]).output().unwrap();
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
fn an_endless_stream_given_as_a_file_is_refused_and_dev_null_is_empty() {
    // /dev/zero has no end: read whole, it would take memory until the process is killed.
    let zero = Path::new("/dev/zero");
    fails_naming(predict(&Inputs { scan: zero.to_path_buf(), ..good() }, weights(), &[]), &["/dev/zero", "more than 256 MiB"]);
    // /dev/null is an empty file: no history, or an empty scan (refused as one).
    let null = Path::new("/dev/null");
    let (ok, err) = predict(&Inputs { history: null.to_path_buf(), ..good() }, weights(), &["--samples", "1", "--steps", "1"]);
    assert!(ok, "{err}");
    fails_naming(predict(&Inputs { scan: null.to_path_buf(), ..good() }, weights(), &[]), &["/dev/null", "empty velodyne file"]);
}

#[test]
fn weights_without_config_need_a_preset() {
    // A file with the right tensors but no metadata, like a converted upstream checkpoint.
    let bare = with_header("bare.safetensors", |h| {
        h.as_object_mut().unwrap().remove("__metadata__");
    });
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
    fails_naming(bench(&["--backends", "cpu,gpu", "--encoder-convs", "direct"]), &["encoder-convs", "gpu runs", "cpu"]);
    fails_naming(bench(&["--denoise-split", "auto,bogus"]), &["denoise-split", "bogus"]);
    fails_naming(bench(&["--backends", "gpu", "--denoise-split", "rows"]), &["denoise-split", "gpu runs", "cpu"]);
    // The default backend is auto: the message names it as the flag does.
    fails_naming(predict(&good(), weights(), &["--denoiser-weights", "f16"]), &["denoiser-weights", "choose backend cpu (got auto)"]);
}

/// Runs a subcommand and returns (success, stdout, stderr), asserting it did not panic.
fn run(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(BIN).args(args).output().unwrap();
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout).to_string(), String::from_utf8_lossy(&out.stderr).to_string());
    assert!(!stderr.contains("panicked"), "panic: {stderr}");
    (out.status.success(), stdout, stderr)
}

#[test]
fn a_closed_stdout_drops_the_printout_but_not_the_files() {
    // `topodiffuser predict ... --json F | head -1`: the reader is gone before the lines are
    // written; the JSON is written all the same, and the exit is clean.
    let json = tmp("closed_stdout.json");
    std::fs::remove_file(&json).ok();
    let mut child =
        predict_command(&good(), weights(), &["--samples", "4", "--steps", "2", "--backend", "cpu", "--json", json.to_str().unwrap()])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && stderr.is_empty(), "exit {:?}, stderr: {stderr}", out.status);
    let doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).expect("the JSON was not written")).unwrap();
    assert_eq!(doc["trajectories"].as_array().unwrap().len(), 4);
}

#[test]
fn samples_beyond_the_limit_and_negative_numbers_are_refused() {
    let limit = topodiffuser::predictor::MAX_SAMPLES.to_string();
    let over = (topodiffuser::predictor::MAX_SAMPLES + 1).to_string();
    fails_naming(predict(&good(), weights(), &["--samples", &over]), &["samples", &limit, &over]);
    fails_naming(predict(&good(), weights(), &["--samples", "1000000000000"]), &["samples", &limit]);
    fails_naming(predict(&good(), weights(), &["--steps", "-1"]), &["invalid value '-1'", "--steps"]);
    fails_naming(predict(&good(), weights(), &["--samples", "-3"]), &["invalid value '-3'", "--samples"]);
}

#[test]
fn a_route_or_history_off_the_grid_is_refused() {
    // World coordinates where the ego frame's are expected: nothing lands on the raster.
    let far = write("far_route.csv", b"x,y\n4000.0,9000.0\n4010.0,9040.0\n");
    fails_naming(predict(&Inputs { route: far.clone(), ..good() }, weights(), &[]), &["far_route.csv", "no pixel", "ego frame"]);
    let far_history = write("far_history.csv", b"x,y\n4000.0,9000.0\n4010.0,9040.0\n");
    fails_naming(predict(&Inputs { history: far_history, ..good() }, weights(), &[]), &["far_history.csv", "no pixel", "ego frame"]);
    // A route that only crosses the grid, both ends outside it, is a route.
    let crossing = write("crossing_route.csv", b"x,y\n0.0,-100.0\n0.0,100.0\n");
    let (ok, err) = predict(&Inputs { route: crossing, ..good() }, weights(), &["--samples", "1", "--steps", "2"]);
    assert!(ok, "{err}");
}

#[test]
fn reflectance_and_raster_values_out_of_range_are_refused() {
    let mut bytes = std::fs::read(good().scan).unwrap();
    bytes[16 * 7 + 12..16 * 7 + 16].copy_from_slice(&37.0f32.to_le_bytes());
    let scan = write("reflectance_255_scale.bin", &bytes);
    fails_naming(predict(&Inputs { scan, ..good() }, weights(), &[]), &["reflectance_255_scale.bin", "point 7", "reflectance", "0 to 1"]);
    let cfg = topodiffuser::ModelConfig::compact();
    let mut bev = vec![0f32; 5 * cfg.bev.height * cfg.bev.width];
    bev[3 * cfg.bev.height * cfg.bev.width + 5] = 1e30;
    let path = tmp("bev_out_of_range.safetensors");
    topodiffuser::weights::write_f32(&path, &[("bev".into(), vec![5, cfg.bev.height, cfg.bev.width], bev)], Default::default()).unwrap();
    let out = run(&["predict", "--weights", weights().to_str().unwrap(), "--bev", path.to_str().unwrap()]);
    fails_naming((out.0, out.2), &["bev_out_of_range", "channel 3", "column 5", "0 to 1"]);
}

#[test]
fn a_raster_of_another_grid_or_without_a_route_is_refused() {
    let w = weights().to_str().unwrap();
    let made = tmp("made.safetensors");
    let s = good();
    let (ok, _, err) = run(&[
        "bev",
        "--weights",
        w,
        "--scan",
        s.scan.to_str().unwrap(),
        "--history",
        s.history.to_str().unwrap(),
        "--route",
        s.route.to_str().unwrap(),
        "--out",
        made.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let (ok, _, err) = run(&["predict", "--weights", w, "--bev", made.to_str().unwrap(), "--samples", "1", "--steps", "2"]);
    assert!(ok, "the raster `bev` wrote: {err}");
    // The same [5, 150, 200] at 0.16 m over a quarter of the extent: read as the model's grid,
    // every pixel would be twice as far from the ego as it is.
    let mut file = topodiffuser::weights::TensorFile::open(&made).unwrap();
    let bev = file.f32("bev", &[5, 150, 200]).unwrap();
    let mut cfg = topodiffuser::ModelConfig::compact();
    (cfg.bev.resolution, cfg.bev.x_range, cfg.bev.y_range) = (0.16, [-16.0, 16.0], [-8.0, 16.0]);
    file.metadata.insert("config".into(), cfg.to_json());
    let fine = tmp("fine_grid_bev.safetensors");
    topodiffuser::weights::write_f32(&fine, &[("bev".into(), vec![5, 150, 200], bev.clone())], file.metadata.clone()).unwrap();
    let out = run(&["predict", "--weights", w, "--bev", fine.to_str().unwrap()]);
    fails_naming((out.0, out.2), &["fine_grid_bev.safetensors", "grid differs", "bev.resolution 0.32 vs 0.16", "bev.x_range"]);
    // A raster without its route channel: the model would predict blind to the route.
    let mut blank = bev;
    blank[3 * 150 * 200..4 * 150 * 200].fill(0.0);
    let path = tmp("no_route_bev.safetensors");
    topodiffuser::weights::write_f32(&path, &[("bev".into(), vec![5, 150, 200], blank)], Default::default()).unwrap();
    let out = run(&["predict", "--weights", w, "--bev", path.to_str().unwrap()]);
    fails_naming((out.0, out.2), &["no_route_bev.safetensors", "route channel (3) is blank"]);
}

#[test]
fn a_scan_off_the_grid_or_a_one_point_history_is_refused() {
    let real = std::fs::read(good().scan).unwrap();
    let mut mm = Vec::with_capacity(real.len());
    for p in real.chunks_exact(16) {
        let v: Vec<f32> = p.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect();
        for x in [v[0] * 1000.0, v[1] * 1000.0, v[2] * 1000.0, v[3]] {
            mm.extend(x.to_le_bytes());
        }
    }
    let scan = write("millimetres.bin", &mm);
    fails_naming(predict(&Inputs { scan, ..good() }, weights(), &[]), &["millimetres.bin", "falls on the grid", "metres"]);
    let one = write("one_point_history.csv", b"x,y\n4000.0,9000.0\n");
    fails_naming(predict(&Inputs { history: one, ..good() }, weights(), &[]), &["one_point_history.csv", "one point draws no line"]);
}

#[test]
fn a_history_file_without_rows_is_no_history_as_in_memory() {
    // The first frame of a drive has no past keyframes; `Scene::new` takes an empty history, and
    // so does its file.
    let none = write("no_history.csv", b"x,y\n");
    let (ok, err) = predict(&Inputs { history: none, ..good() }, weights(), &["--samples", "2", "--steps", "2"]);
    assert!(ok, "{err}");
}

/// The untrained checkpoint with its safetensors header (parsed) changed by `edit`, written as
/// `name`.
fn with_header(name: &str, edit: impl FnOnce(&mut serde_json::Value)) -> PathBuf {
    let bytes = std::fs::read(weights()).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    edit(&mut header);
    let mut h = serde_json::to_vec(&header).unwrap();
    h.resize(h.len().div_ceil(8) * 8, b' ');
    let mut out = (h.len() as u64).to_le_bytes().to_vec();
    out.extend(h);
    out.extend(&bytes[8 + n..]);
    write(name, &out)
}

/// [`with_header`] with the metadata map changed by `edit`.
fn with_metadata(name: &str, edit: impl FnOnce(&mut serde_json::Map<String, serde_json::Value>)) -> PathBuf {
    with_header(name, |h| edit(h["__metadata__"].as_object_mut().unwrap()))
}

/// [`with_metadata`] with one field of the config (a JSON pointer) set to `value`.
fn with_config(name: &str, pointer: &str, value: serde_json::Value) -> PathBuf {
    with_metadata(name, |m| {
        let mut cfg: serde_json::Value = serde_json::from_str(m["config"].as_str().unwrap()).unwrap();
        *cfg.pointer_mut(pointer).unwrap() = value;
        m.insert("config".into(), cfg.to_string().into());
    })
}

#[test]
fn config_metadata_out_of_range_is_refused_before_it_runs() {
    use serde_json::json;
    // Every size within its own limit, but the stem's map at 2048 × 2048 × 128 is 2 GiB.
    let mut big = topodiffuser::ModelConfig::compact();
    (big.bev.height, big.bev.width, big.bev.resolution, big.bev.y_range) = (2048, 2048, 0.03125, [-16.0, 48.0]);
    big.encoder.stem_channels = 128;
    let schedule_with = |extra: (&str, serde_json::Value)| {
        let mut s = json!({"num_train_timesteps": 100, "beta_schedule": "squaredcos_cap_v2", "clip_sample_range": 1.0});
        s[extra.0] = extra.1;
        s
    };
    for (name, pointer, value, needles) in [
        ("wide_lines.safetensors", "/bev/line_width_m", json!(1e9), &["bev.line_width_m"][..]),
        ("huge_norm.safetensors", "/traj_norm/max", json!([1e38, 1e38]), &["traj_norm"]),
        ("reversed_x.safetensors", "/bev/x_range", json!([32.0, -32.0]), &["bev.x_range"]),
        ("flat_density.safetensors", "/bev/density_saturation", json!(0.0), &["bev.density_saturation"]),
        // Sizes that would wrap around or ask for gigabytes, refused before anything is allocated.
        ("tall.safetensors", "/bev/height", json!(1u64 << 33), &["bev.height", "at most 8192", "8589934592"]),
        ("long_future.safetensors", "/waypoints", json!(1u64 << 30), &["waypoints", "at most 1024"]),
        ("wide_stem.safetensors", "/encoder/stem_channels", json!(1u64 << 40), &["encoder.stem_channels", "at most 4096"]),
        ("big_maps.safetensors", "", serde_json::to_value(&big).unwrap(), &["encoder.stem_channels", "feature map", "2048 × 2048 × 128"]),
        // A grid that does not cover its extent at its resolution (compact: 200 columns of 0.32 m).
        ("fine_grid.safetensors", "/bev/resolution", json!(0.16), &["bev.width", "400", "got 200"]),
        ("wide_x.safetensors", "/bev/x_range", json!([-100.0, 100.0]), &["bev.width", "bev.x_range", "625"]),
        // A field of the wrong type, or one the config does not have (a typo), is named.
        ("float_height.safetensors", "/bev/height", json!(150.5), &["config field `bev.height`", "expected usize"]),
        (
            "typo.safetensors",
            "/schedule",
            schedule_with(("prediction_typ", json!("epsilon"))),
            &["schedule.prediction_typ", "unknown field"],
        ),
    ] {
        let out = predict_command(&good(), &with_config(name, pointer, value), &[]).output().unwrap();
        let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr).to_string());
        assert!(stdout.is_empty(), "{name}: ran before refusing: {stdout}");
        fails_naming((out.status.success(), stderr), &[&[name, "metadata `config`"][..], needles].concat());
    }
    let maybe = with_metadata("maybe_trained.safetensors", |m| {
        m.insert("trained".into(), "maybe".into());
    });
    fails_naming(predict(&good(), &maybe, &[]), &["maybe_trained.safetensors", "trained", "\"maybe\""]);
    let not_json = with_metadata("config_not_json.safetensors", |m| {
        m.insert("config".into(), "{1: 2}".into());
    });
    let (ok, err) = predict(&good(), &not_json, &[]);
    fails_naming((ok, err.clone()), &["config_not_json.safetensors", "metadata `config`: not a valid ModelConfig"]);
    assert!(!err.contains("config: config"), "the prefix is repeated: {err}");
}

#[test]
fn eval_refuses_its_arguments_before_it_runs() {
    let w = weights().to_str().unwrap().to_string();
    let data = root().join("data/examples/kitti-sim");
    let mtp = root().join("weights/mtp-baseline-compact.safetensors");
    let eval = |weights: &str, extra: &[&str]| {
        let mut args = vec!["eval", "--weights", weights, "--data", data.to_str().unwrap(), "--backend", "cpu"];
        args.extend(extra);
        run(&args)
    };
    for (weights, extra, needles) in [
        (w.as_str(), &["--ablate-steps", "5,0"][..], &["argument ablate-steps", "1..=100", "got 0"][..]),
        (&w, &["--ablate-samples", "0"], &["argument ablate-samples", "got 0"]),
        (&w, &["--ablate-samples", "5,5000"], &["argument ablate-samples", "got 5000"]),
        (&w, &["--steps", "0"], &["argument steps", "got 0"]),
        (&w, &["--max-scenes", "0"], &["argument max-scenes"]),
        (&w, &["--sequences", ","], &["argument sequences", "list"]),
        (&w, &["--sequences", "08,9"], &["argument sequences", "`9` is not in the dataset", "has 08, 09, 10"]),
        (mtp.to_str().unwrap(), &["--ablate-steps", "5"], &["argument ablate-steps", "MTP"]),
        // The MTP baseline beside the model predicts 5 modes.
        (&w, &["--mtp", mtp.to_str().unwrap(), "--samples", "6"], &["argument mtp", "5 samples", "K = 6"]),
    ] {
        let (ok, stdout, stderr) = eval(weights, extra);
        assert!(stdout.is_empty(), "{extra:?}: ran before refusing: {stdout}");
        fails_naming((ok, stderr), needles);
    }
    // A model whose raster settings are not the dataset's: demo names the field that differs.
    let wide = with_config("wide_corridor.safetensors", "/bev/line_width_m", serde_json::json!(3.0));
    let (ok, stdout, stderr) =
        run(&["demo", "--weights", wide.to_str().unwrap(), "--backend", "cpu", "--out", tmp("demo").to_str().unwrap()]);
    assert!(stdout.is_empty(), "demo ran before refusing: {stdout}");
    fails_naming((ok, stderr), &["wide_corridor.safetensors", "line_width_m 3.0 vs 2.0"]);
}

#[test]
fn bench_and_dataset_refuse_empty_or_meaningless_settings() {
    for (args, needles) in [
        (&["bench", "--samples", ""][..], &["samples", "list"][..]),
        (&["bench", "--backends", ","], &["backends", "list"]),
        (&["bench", "--iters", "0"], &["iters", "at least 1"]),
        (&["bench", "--presets", "compact", "--samples", "1,0", "--steps", "2"], &["argument samples", "got 0"]),
        (&["bench", "--presets", "compact", "--samples", "1", "--steps", "2,0"], &["argument steps", "got 0"]),
        (&["bench", "--peer-compile"], &["argument peer-compile:", "--peer"]),
        (&["bench", "--peer-compile-samples", "5"], &["argument peer-compile-samples", "--peer-compile"]),
        (&["bench", "--peer-device", "cuda"], &["argument peer-device:", "--peer"]),
        (&["bench", "--peer", "python3", "--peer-device", "tpu"], &["argument peer-device:", "cpu or cuda", "`tpu`"]),
        (&["bench", "--samples", "1,,5"], &["argument samples", "no empty entry", "`1,,5`"]),
        (&["bench", "--presets", "compact,"], &["argument presets", "no empty entry"]),
        // Named after the list's flag, not the one value's.
        (&["bench", "--presets", "compact,huge"], &["argument presets", "`huge`"]),
        (&["bench", "--backends", "cpu,tpu"], &["argument backends", "`tpu`"]),
        (&["dataset", "--out", "/nonexistent-dir/never", "--stride", "0"], &["stride", "at least 1"]),
    ] {
        let (ok, stdout, stderr) = run(args);
        assert!(stdout.is_empty(), "{args:?}: ran before refusing: {stdout}");
        fails_naming((ok, stderr), needles);
    }
}

/// An executable shell script at `tmp(name)`: a stand-in for a Python the peer is run with.
fn stand_in(name: &str, script: &str) -> PathBuf {
    let path = tmp(name);
    std::fs::write(&path, format!("#!/bin/sh\n{script}\n")).unwrap();
    let mut perms = std::fs::metadata(&path).unwrap().permissions();
    std::os::unix::fs::PermissionsExt::set_mode(&mut perms, 0o755);
    std::fs::set_permissions(&path, perms).unwrap();
    path
}

const SMALL_BENCH: [&str; 11] = ["bench", "--presets", "compact", "--samples", "1", "--steps", "1", "--iters", "1", "--warmup", "0"];

/// What `bench` cannot finish with is refused before its first configuration runs: an output
/// that cannot be written (a directory), and a PyTorch peer that cannot run (no such program,
/// or one whose `bench_peer.py --check` answers with an error, as one without diffusers does).
/// `predict` too checks its outputs before it writes the first of them.
#[test]
fn bench_refuses_an_unwritable_output_or_a_broken_peer_before_timing() {
    let dir = tmp("bench-output-dir");
    std::fs::create_dir_all(&dir).unwrap();
    let broken = stand_in("python-without-diffusers", r#"echo '{"error": "No module named diffusers (a test stand-in)"}'"#);
    let dir_s = dir.to_str().unwrap();
    let md = tmp("never-written.md");
    for (extra, needles) in [
        (vec!["--json", dir_s], vec!["bench-output-dir", "is a directory"]),
        (
            vec!["--markdown", md.to_str().unwrap(), "--peer", "/nonexistent-dir/python"],
            vec!["argument peer", "/nonexistent-dir/python", "cannot run"],
        ),
        (
            vec!["--peer", broken.to_str().unwrap()],
            vec!["argument peer", "python-without-diffusers", "No module named diffusers (a test stand-in)"],
        ),
    ] {
        let args: Vec<&str> = SMALL_BENCH.iter().copied().chain(extra.iter().copied()).collect();
        let (ok, stdout, stderr) = run(&args);
        assert!(stdout.is_empty(), "{extra:?}: timed before refusing: {stdout}");
        fails_naming((ok, stderr), &needles);
    }
    assert!(!md.exists(), "the refused run left its markdown file behind");
    // The JSON is written before the figure: a figure path that is a directory is refused
    // before either, and before the prediction's printout.
    let (figure_dir, json) = (tmp("a-directory.png"), tmp("never-written.json"));
    std::fs::create_dir_all(&figure_dir).unwrap();
    let out =
        predict_command(&good(), weights(), &["--json", json.to_str().unwrap(), "--png", figure_dir.to_str().unwrap()]).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.is_empty(), "predicted before refusing: {stdout}");
    fails_naming((out.status.success(), String::from_utf8_lossy(&out.stderr).to_string()), &["a-directory.png", "is a directory"]);
    assert!(!json.exists(), "the refused prediction wrote its JSON");
}

/// A peer that can run is timed with as many threads as our rows (here one, by
/// `RAYON_NUM_THREADS`), and the table gains its columns: its p50 and our time over it.
#[test]
fn bench_gives_the_peer_our_thread_count_and_shows_its_columns() {
    let args_file = tmp("peer-args.txt");
    std::fs::remove_file(&args_file).ok();
    let peer = stand_in(
        "python-stand-in",
        &format!(
            r#"case "$*" in
  *--check*) echo 'torch 0.0 prints a line first'; echo '{{"torch": "0.0", "device": "cpu"}}' ;;
  *) echo "$*" >> '{}'; echo '{{"mode": "eager", "device": "cpu", "p50_s": 0.5, "p99_s": 0.5, "max_s": 0.5}}' ;;
esac"#,
            args_file.display()
        ),
    );
    let out = Command::new(BIN).args(SMALL_BENCH).arg("--peer").arg(&peer).env("RAYON_NUM_THREADS", "1").output().unwrap();
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{stderr}");
    let peer_args = std::fs::read_to_string(&args_file).unwrap();
    assert_eq!(peer_args.lines().count(), 1, "one peer run (eager) for one configuration: {peer_args}");
    assert!(peer_args.contains("--threads 1 ") || peer_args.trim_end().ends_with("--threads 1"), "{peer_args}");
    assert!(peer_args.contains("--samples 1 --steps 1"), "{peer_args}");
    let header = stdout.lines().find(|l| l.starts_with("| backend")).expect("a table");
    assert!(header.contains("PyTorch eager p50 (ms) | ours / eager"), "{header}");
    let row = stdout.lines().find(|l| l.starts_with("| cpu (1 thread)")).unwrap_or_else(|| panic!("no one-thread row: {stdout}"));
    let cells: Vec<&str> = row.split('|').map(str::trim).collect();
    let (ours_ms, peer_ms, ratio): (f64, f64, f64) = (cells[5].parse().unwrap(), cells[13].parse().unwrap(), cells[14].parse().unwrap());
    assert_eq!(peer_ms, 500.0, "{row}");
    assert!((ratio - ours_ms / peer_ms).abs() < 0.006, "ours / eager is {ratio}, ours {ours_ms} ms: {row}");
}

#[test]
fn figures_must_be_png() {
    let jpg = tmp("figure.jpg");
    fails_naming(predict(&good(), weights(), &["--png", jpg.to_str().unwrap()]), &["figure.jpg", ".png"]);
    assert!(!jpg.exists());
}
