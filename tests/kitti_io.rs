//! KITTI odometry I/O, pose geometry and the ego-frame CSV reader.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix4, Vector3, Vector4};
use topodiffuser::kitti::{self, EgoTracks};
use topodiffuser::xy_csv::{read_xy_csv, write_xy_csv};
use topodiffuser::Error;

fn data(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("data/kitti").join(rel)
}

/// A fresh scratch directory for one test.
fn scratch(test: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("topodiffuser-kitti-io-{}-{test}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Asserts `r` is an `Error::Input` whose message names `path`'s file and contains every `needle`.
fn assert_input_err<T: std::fmt::Debug>(r: topodiffuser::Result<T>, path: &Path, needles: &[&str]) {
    let e = r.expect_err("expected an error");
    assert!(matches!(e, Error::Input { .. }), "not an Input error: {e:?}");
    let msg = e.to_string();
    let name = path.file_name().unwrap().to_str().unwrap();
    assert!(msg.contains(name), "message `{msg}` does not name `{name}`");
    for n in needles {
        assert!(msg.contains(n), "message `{msg}` lacks `{n}`");
    }
}

fn pos(m: &Matrix4<f64>) -> Vector3<f64> {
    Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)])
}

fn velo07() -> Vec<Matrix4<f64>> {
    let cam = kitti::read_poses(&data("poses/07.txt")).unwrap();
    kitti::velo_poses(&cam, &kitti::tr_velo_to_cam(7).unwrap())
}

// ------------------------------------------------------------------------------ velodyne

#[test]
fn real_scans_have_the_documented_sizes() {
    // data/SOURCES.md §3: 122,626 / 122,619 / 122,662 / 122,581 / 122,504 points
    let expect = [122_626, 122_619, 122_662, 122_581, 122_504];
    for (f, n) in expect.iter().enumerate() {
        let pts = kitti::read_velodyne(&data(&format!("velodyne/07/{f:06}.bin"))).unwrap();
        assert_eq!(pts.len(), *n);
        let max_range = pts.iter().map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt()).fold(0.0f32, f32::max);
        assert!(max_range > 50.0 && max_range < 80.0, "range {max_range}");
        assert!(pts.iter().all(|p| (0.0..=1.0).contains(&p[3])), "reflectance in [0, 1]");
    }
}

#[test]
fn velodyne_round_trips() {
    let d = scratch("roundtrip");
    let pts = vec![[1.5f32, -2.25, 0.125, 0.5], [f32::MIN_POSITIVE, -0.0, 1e30, 0.0]];
    let p = d.join("scan.bin");
    kitti::write_velodyne(&p, &pts).unwrap();
    assert_eq!(std::fs::metadata(&p).unwrap().len(), 32);
    let back = kitti::read_velodyne(&p).unwrap();
    assert_eq!(back.len(), 2);
    for (a, b) in pts.iter().zip(&back) {
        for k in 0..4 {
            assert_eq!(a[k].to_bits(), b[k].to_bits());
        }
    }
}

#[test]
fn bad_velodyne_files_give_typed_errors() {
    let d = scratch("badbin");
    let real = std::fs::read(data("velodyne/07/000000.bin")).unwrap();
    let p = d.join("truncated.bin");
    std::fs::write(&p, &real[..real.len() - 5]).unwrap();
    assert_input_err(kitti::read_velodyne(&p), &p, &["1962011", "multiple of 16"]);
    let p = d.join("odd.bin");
    std::fs::write(&p, [0u8; 17]).unwrap();
    assert_input_err(kitti::read_velodyne(&p), &p, &["17", "multiple of 16"]);
    let p = d.join("empty.bin");
    std::fs::write(&p, []).unwrap();
    assert_input_err(kitti::read_velodyne(&p), &p, &["empty"]);
    let p = d.join("nan.bin");
    let mut pts = vec![[1.0f32, 2.0, 3.0, 0.5]; 5];
    pts[3][2] = f32::NAN;
    kitti::write_velodyne(&p, &pts).unwrap();
    assert_input_err(kitti::read_velodyne(&p), &p, &["point 3", "non-finite"]);
    pts[3][2] = 0.0;
    pts[4][3] = f32::INFINITY;
    kitti::write_velodyne(&p, &pts).unwrap();
    assert_input_err(kitti::read_velodyne(&p), &p, &["point 4"]);
    let p = d.join("missing.bin");
    let e = kitti::read_velodyne(&p).unwrap_err();
    assert!(matches!(e, Error::Io { .. }) && e.to_string().contains("missing.bin"));
}

// ------------------------------------------------------------------------------ poses, times

#[test]
fn pose_and_time_files_parse() {
    for (s, n) in [("00", 4541), ("02", 4661), ("05", 2761), ("07", 1101), ("08", 4071), ("09", 1591), ("10", 1201)] {
        let poses = kitti::read_poses(&data(&format!("poses/{s}.txt"))).unwrap();
        assert_eq!(poses.len(), n, "poses/{s}.txt");
        let times = kitti::read_times(&data(&format!("times/{s}.txt"))).unwrap();
        assert_eq!(times.len(), n, "times/{s}.txt");
        assert_eq!(times[0], 0.0);
        assert!(times.windows(2).all(|w| w[1] > w[0]), "times strictly increasing");
        // first pose is the identity; rotations are orthonormal (SOURCES.md: <= 2.7e-7)
        assert!((poses[0] - Matrix4::identity()).abs().max() < 1e-6);
        for p in poses.iter().step_by(97) {
            let r = p.fixed_view::<3, 3>(0, 0);
            assert!((r * r.transpose() - nalgebra::Matrix3::identity()).abs().max() < 1e-6);
            assert_eq!(p.row(3), nalgebra::RowVector4::new(0.0, 0.0, 0.0, 1.0));
        }
    }
    let p7 = kitti::read_poses(&data("poses/07.txt")).unwrap();
    // line 2 of poses/07.txt: "... 9.154274e-02" is tz
    assert_eq!(p7[1][(2, 3)], 9.154274e-02);
    assert_eq!(p7[1][(0, 0)], 9.999795e-01);
    assert_eq!(p7[1][(0, 1)], 5.025123e-04);
    let t7 = kitti::read_times(&data("times/07.txt")).unwrap();
    assert_eq!(t7[1], 1.038752e-01);
}

#[test]
fn malformed_pose_and_time_files_name_the_line() {
    let d = scratch("badposes");
    let good = "1 0 0 0 0 1 0 0 0 0 1 0";
    let p = d.join("short.txt");
    std::fs::write(&p, format!("{good}\n{good}\n1 0 0 0 0 1 0 0 0 0 1\n")).unwrap();
    assert_input_err(kitti::read_poses(&p), &p, &["line 3", "12", "found 11"]);
    let p = d.join("text.txt");
    std::fs::write(&p, format!("{good}\n1 0 0 x 0 1 0 0 0 0 1 0\n")).unwrap();
    assert_input_err(kitti::read_poses(&p), &p, &["line 2", "`x`"]);
    let p = d.join("long.txt");
    std::fs::write(&p, format!("{good} 7\n")).unwrap();
    assert_input_err(kitti::read_poses(&p), &p, &["line 1", "more than 12"]);
    let p = d.join("nan.txt");
    std::fs::write(&p, format!("{good}\n\n1 0 0 nan 0 1 0 0 0 0 1 0\n")).unwrap();
    assert_input_err(kitti::read_poses(&p), &p, &["line 3", "not finite"]);
    let p = d.join("blank.txt");
    std::fs::write(&p, "\n\n").unwrap();
    assert_input_err(kitti::read_poses(&p), &p, &["no"]);
    assert_input_err(kitti::read_times(&p), &p, &["none"]);
    let p = d.join("times.txt");
    std::fs::write(&p, "0.0\n0.1\n0.2 0.3\n").unwrap();
    assert_input_err(kitti::read_times(&p), &p, &["line 3", "timestamp"]);
    // A zeroed rotation (every history, future and route would collapse to the origin), a
    // scaled one, and a reflection.
    for (name, line) in [
        ("zero_rotation.txt", "0 0 0 5 0 0 0 1 0 0 0 2"),
        ("scaled.txt", "2 0 0 0 0 2 0 0 0 0 2 0"),
        ("mirror.txt", "-1 0 0 0 0 1 0 0 0 0 1 0"),
    ] {
        let p = d.join(name);
        std::fs::write(&p, format!("{good}\n{line}\n")).unwrap();
        assert_input_err(kitti::read_poses(&p), &p, &["line 2", "not a rotation"]);
    }
    // A rotation about z by 30° is one, to 7 printed digits.
    let p = d.join("rotated.txt");
    std::fs::write(&p, "0.8660254 -0.5 0 3 0.5 0.8660254 0 4 0 0 1 0\n").unwrap();
    assert_eq!(kitti::read_poses(&p).unwrap().len(), 1);
    let p = d.join("trailing_blank.txt");
    std::fs::write(&p, format!("{good}\n{good}\n\n")).unwrap();
    assert_eq!(kitti::read_poses(&p).unwrap().len(), 2);
}

// ------------------------------------------------------------------------------ geometry

#[test]
fn tr_is_invertible_and_known_only_for_documented_sequences() {
    for s in [0, 1, 2, 4, 5, 6, 7, 8, 9, 10] {
        let tr = kitti::tr_velo_to_cam(s).unwrap();
        let inv = tr.try_inverse().unwrap();
        assert!((tr * inv - Matrix4::identity()).abs().max() < 1e-12, "seq {s}");
        // velodyne x (forward) is camera z (forward): third row, first column ~ 1
        assert!(tr[(2, 0)] > 0.9999);
    }
    assert_eq!(kitti::tr_velo_to_cam(0).unwrap(), kitti::tr_velo_to_cam(2).unwrap());
    assert_eq!(kitti::tr_velo_to_cam(4).unwrap(), kitti::tr_velo_to_cam(10).unwrap());
    assert_ne!(kitti::tr_velo_to_cam(0).unwrap(), kitti::tr_velo_to_cam(7).unwrap());
    assert_eq!(kitti::tr_velo_to_cam(7).unwrap()[(0, 1)], -9.999753e-01);
    for s in [3, 11, 21] {
        let e = kitti::tr_velo_to_cam(s).unwrap_err();
        assert!(matches!(e, Error::Arg { name: "sequence", .. }), "{e:?}");
    }
}

#[test]
fn velo_motion_of_07_frames_0_to_4_matches_sources() {
    // data/SOURCES.md §3: ground truth 07 in the velodyne frame, steps 0->1 .. 3->4:
    // forward 0.092, 0.094, 0.098, 0.104 m; yaw 0.366, 0.403, 0.431, 0.525 deg.
    let v = velo07();
    let fwd = [0.092, 0.094, 0.098, 0.104];
    let yaw = [0.366, 0.403, 0.431, 0.525];
    for i in 0..4 {
        let rel = v[i].try_inverse().unwrap() * v[i + 1];
        let (tx, ty) = (rel[(0, 3)], rel[(1, 3)]);
        let y = rel[(1, 0)].atan2(rel[(0, 0)]).to_degrees();
        eprintln!("step {i}: t = ({tx:.4}, {ty:.4}, {:.4}) m, yaw {y:.3} deg", rel[(2, 3)]);
        assert!((0.090..=0.106).contains(&tx), "forward {tx}");
        assert!((tx - fwd[i]).abs() < 0.0015, "forward {tx} vs {}", fwd[i]);
        assert!(ty.abs() < 0.01, "lateral {ty}");
        assert!((0.36..=0.53).contains(&y.abs()), "yaw {y}");
        assert!((y.abs() - yaw[i]).abs() < 0.003, "yaw {y} vs {}", yaw[i]);
    }
}

#[test]
fn world_to_ego_axes() {
    let v = velo07();
    let t = v[300];
    // points given in the velodyne frame of pose 300, taken to the world and back
    let world = |x: f64, y: f64, z: f64| (t * Vector4::new(x, y, z, 1.0)).xyz();
    let [xe, ye] = kitti::world_to_ego(&t, world(10.0, 0.0, 0.0));
    assert!(xe.abs() < 1e-9 && (ye - 10.0).abs() < 1e-9, "ahead -> +y_e: {xe} {ye}");
    let [xe, ye] = kitti::world_to_ego(&t, world(0.0, 3.0, -1.0));
    assert!((xe + 3.0).abs() < 1e-9 && ye.abs() < 1e-9, "left -> -x_e: {xe} {ye}");
    let [xe, ye] = kitti::world_to_ego(&t, pos(&t));
    assert!(xe.abs() < 1e-12 && ye.abs() < 1e-12);
}

/// Ground-plane position (world x, y) of a pose.
fn ground(m: &Matrix4<f64>) -> Vector3<f64> {
    Vector3::new(m[(0, 3)], m[(1, 3)], 0.0)
}

/// Ground-plane path length along the poses between frames a and b.
fn path_len(v: &[Matrix4<f64>], a: usize, b: usize) -> f64 {
    (a..b).map(|i| (ground(&v[i + 1]) - ground(&v[i])).norm()).sum()
}

#[test]
fn keyframes_of_07_are_2m_apart_in_path_length() {
    let v = velo07();
    let kf = kitti::keyframes(&v, 2.0);
    assert_eq!(kf[0], 0);
    assert!(kf.windows(2).all(|w| w[1] > w[0]));
    let total = path_len(&v, 0, v.len() - 1);
    assert!((690.0..700.0).contains(&total), "SOURCES.md: 695 m, got {total}");
    let max_step = (0..v.len() - 1).map(|i| (ground(&v[i + 1]) - ground(&v[i])).norm()).fold(0.0, f64::max);
    // every interval is in [2, 2 + max_step) m of path
    assert!(kf.len() as f64 >= total / (2.0 + max_step) && kf.len() as f64 <= total / 2.0 + 1.0, "{} keyframes", kf.len());
    eprintln!("{} keyframes over {total:.1} m, largest frame step {max_step:.3} m", kf.len());
    for w in kf.windows(2) {
        let d = path_len(&v, w[0], w[1]);
        let step = (ground(&v[w[1]]) - ground(&v[w[1] - 1])).norm();
        assert!(d >= 2.0, "keyframes {w:?}: {d} m");
        assert!(d - step < 2.0, "keyframes {w:?}: {d} m with last step {step}: the previous frame already reached 2 m");
        assert!(d < 2.0 + step + 1e-12);
    }
    // the path after the last keyframe is shorter than 2 m
    assert!(path_len(&v, *kf.last().unwrap(), v.len() - 1) < 2.0);
    assert!(kitti::keyframes(&[], 2.0).is_empty());
    assert_eq!(kitti::keyframes(&v[..1], 2.0), vec![0]);
}

#[test]
fn ego_tracks_of_07() {
    let v = velo07();
    let kf = kitti::keyframes(&v, 2.0);
    let n = kf.len();
    assert!(kitti::ego_tracks(&v, &kf, 4, 5, 8).is_none(), "not enough history");
    assert!(kitti::ego_tracks(&v, &kf, n - 7, 5, 8).is_none(), "not enough future");
    assert!(kitti::ego_tracks(&v, &kf, n - 8, 5, 8).is_some());
    assert!(kitti::ego_tracks(&v, &kf, n, 5, 8).is_none());
    let max_step = (0..v.len() - 1).map(|i| (ground(&v[i + 1]) - ground(&v[i])).norm()).fold(0.0, f64::max);
    let (mut forward, mut total) = (0, 0);
    let mut straight_checked = 0;
    for k in 5..n - 7 {
        let EgoTracks { history, future } = kitti::ego_tracks(&v, &kf, k, 5, 8).unwrap();
        assert_eq!((history.len(), future.len()), (5, 8));
        assert_eq!(future[0], [0.0, 0.0]);
        // consecutive keyframes are 2 .. 2 + one frame's step apart (chords a bit shorter)
        let mut all = history.clone();
        all.extend_from_slice(&future);
        for w in all.windows(2) {
            let d = ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt();
            assert!(d > 1.5 && d < 2.0 + max_step, "keyframe {k}: step {d}");
        }
        forward += future[1..].iter().filter(|p| p[1] > 0.0).count();
        total += 7;
        // a straight stretch: the heading barely changes over the window
        let heading = |f: usize| v[f][(1, 0)].atan2(v[f][(0, 0)]);
        let turn = (heading(kf[k + 7]) - heading(kf[k - 5])).abs().to_degrees();
        if turn < 1.0 {
            straight_checked += 1;
            assert!(future.windows(2).all(|w| w[1][1] > w[0][1] + 1.5), "keyframe {k}: {future:?}");
            assert!(future.iter().all(|p| p[0].abs() < 1.0), "keyframe {k}: {future:?}");
            // on a straight stretch the ego-frame distance is the path length (within 1 %)
            let ahead = path_len(&v, kf[k], kf[k + 7]);
            let behind = path_len(&v, kf[k - 5], kf[k]);
            assert!((future[7][1] - ahead).abs() < 0.01 * ahead, "keyframe {k}: {} vs {ahead}", future[7][1]);
            assert!((history[0][1] + behind).abs() < 0.01 * behind, "keyframe {k}: {} vs {behind}", history[0][1]);
            assert!(history.windows(2).all(|w| w[1][1] > w[0][1]) && history[4][1] < -1.5);
        }
    }
    eprintln!("{total} future waypoints, {forward} ahead (y > 0); {straight_checked} straight windows");
    assert!(straight_checked > 20);
    assert!(forward as f64 > 0.95 * total as f64);
}

// ------------------------------------------------------------------------------ xy csv

#[test]
fn xy_csv_round_trips_and_accepts_header_and_blank_lines() {
    let d = scratch("csv");
    let pts = vec![[0.1, -2.0], [1e-7, 123.456789012345], [-0.0, 3.0]];
    let p = d.join("route.csv");
    write_xy_csv(&p, &pts).unwrap();
    assert_eq!(read_xy_csv(&p).unwrap(), pts);
    let p = d.join("hand.csv");
    std::fs::write(&p, "\u{feff} X , Y \r\n\r\n1,2\r\n  -3.5 ,4e1\n\n").unwrap();
    assert_eq!(read_xy_csv(&p).unwrap(), vec![[1.0, 2.0], [-3.5, 40.0]]);
    let p = d.join("noheader.csv");
    std::fs::write(&p, "1,2\n3,4").unwrap();
    assert_eq!(read_xy_csv(&p).unwrap(), vec![[1.0, 2.0], [3.0, 4.0]]);
}

#[test]
fn malformed_xy_csv_gives_typed_errors() {
    let d = scratch("badcsv");
    let case = |name: &str, text: &str, needles: &[&str]| {
        let p = d.join(name);
        std::fs::write(&p, text).unwrap();
        assert_input_err(read_xy_csv(&p), &p, needles);
    };
    case("text.csv", "x,y\n1,2\nabc,def\n", &["line 3", "`abc`", "x,y"]);
    case("onecol.csv", "1\n2\n", &["line 1", "1 field"]);
    case("threecol.csv", "x,y\n1,2,3\n", &["line 2", "3 field"]);
    case("nan.csv", "1,2\n\n3,NaN\n", &["line 3", "not finite"]);
    case("inf.csv", "1,inf\n", &["line 1", "not finite"]);
    case("late_header.csv", "1,2\nx,y\n", &["line 2", "`x`"]);
    // No rows is an empty list (a history before the first keyframe); callers count points.
    for (name, text) in [("empty.csv", ""), ("header_only.csv", "x,y\n")] {
        std::fs::write(d.join(name), text).unwrap();
        assert_eq!(read_xy_csv(&d.join(name)).unwrap(), Vec::<[f64; 2]>::new(), "{name}");
    }
    let p = d.join("missing.csv");
    assert!(matches!(read_xy_csv(&p), Err(Error::Io { .. })));
    assert!(write_xy_csv(&d.join("w.csv"), &[[f64::NAN, 0.0]]).is_err());
}

#[test]
fn keyframes_ignore_the_vertical_drift_at_the_start_of_08() {
    // The ground truth of 08 climbs ~0.19 m per frame for its first frames while the car creeps
    // forward; keyframes count ground-plane distance, so consecutive future waypoints stay ~2 m apart.
    let root = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let cam = kitti::read_poses(&root.join("data/kitti/poses/08.txt")).unwrap();
    let v = kitti::velo_poses(&cam, &kitti::tr_velo_to_cam(8).unwrap());
    let climb = v[60][(2, 3)] - v[0][(2, 3)];
    assert!(climb > 5.0, "08 frames 0..60 climb {climb} m in the ground truth");
    let kf = kitti::keyframes(&v, 2.0);
    for k in 5..20 {
        let t = kitti::ego_tracks(&v, &kf, k, 5, 8).unwrap();
        for w in t.future.windows(2) {
            let d = ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt();
            assert!(d > 1.8, "keyframe {k}: waypoints {w:?} only {d:.2} m apart");
        }
    }
}
