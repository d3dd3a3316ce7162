//! KITTI odometry I/O and the geometry that turns poses into ego-frame tracks (SPEC §1, §6).
//!
//! * `velodyne/NN/XXXXXX.bin`: little-endian f32 `(x, y, z, reflectance)` per point.
//! * `poses/NN.txt`: one camera-0 pose per line, 12 floats (row-major 3x4).
//! * `times/NN.txt`: one timestamp (seconds) per line.
//!
//! Velodyne poses are `T_w_velo(i) = Tr^-1 · P_i · Tr` with `Tr` the velodyne→camera-0
//! calibration ([`tr_velo_to_cam`]); ego coordinates are velodyne `x_e = -y_v`, `y_e = x_v`.

use std::path::Path;

use nalgebra::{Matrix4, Vector3, Vector4};

use crate::error::{Error, Result};
use crate::input_file;

/// Reads a KITTI velodyne scan. Errors (naming the file): unreadable, empty, a size that is not a
/// multiple of 16 bytes, or any non-finite value (naming the point index).
pub fn read_velodyne(path: &Path) -> Result<Vec<[f32; 4]>> {
    let bytes = input_file::read_bytes(path)?;
    if bytes.is_empty() {
        return Err(Error::input(path, "empty velodyne file: expected at least one point of 16 bytes (4 x f32 LE)"));
    }
    if bytes.len() % 16 != 0 {
        return Err(Error::input(
            path,
            format!(
                "velodyne file size {} bytes is not a multiple of 16 (4 x f32 LE per point): truncated or not a KITTI scan",
                bytes.len()
            ),
        ));
    }
    let mut pts = Vec::with_capacity(bytes.len() / 16);
    for (i, chunk) in bytes.chunks_exact(16).enumerate() {
        let mut p = [0.0f32; 4];
        for (k, v) in p.iter_mut().enumerate() {
            *v = f32::from_le_bytes(chunk[4 * k..4 * k + 4].try_into().expect("4 bytes"));
        }
        if let Some(what) = point_problem(&p) {
            return Err(Error::input(path, format!("point {i} (byte offset {}) {what}", i * 16)));
        }
        pts.push(p);
    }
    Ok(pts)
}

/// What is wrong with a scan point `(x, y, z, reflectance)`, if anything: every value must be
/// finite and the reflectance on KITTI's scale, 0 to 1 (a 0–255 scale would put the raster's
/// intensity channel outside the range the network was trained on).
pub fn point_problem(p: &[f32; 4]) -> Option<String> {
    if !p.iter().all(|v| v.is_finite()) {
        return Some(format!("has a non-finite value {p:?}: expected finite x, y, z, reflectance"));
    }
    if !(0.0..=1.0).contains(&p[3]) {
        return Some(format!("has reflectance {}: expected KITTI's scale, 0 to 1", p[3]));
    }
    None
}

/// A scan as KITTI velodyne bytes (little-endian f32 x, y, z, reflectance; 16 bytes a point).
pub fn velodyne_bytes(points: &[[f32; 4]]) -> Vec<u8> {
    points.iter().flatten().flat_map(|v| v.to_le_bytes()).collect()
}

/// Writes a KITTI velodyne scan.
pub fn write_velodyne(path: &Path, points: &[[f32; 4]]) -> Result<()> {
    std::fs::write(path, velodyne_bytes(points)).map_err(|e| Error::io(path, e))
}

/// How far a pose's rotation may be from orthonormal, max |RᵀR − I|: the published poses of
/// sequences 00–10 (7 significant digits) are within 3e-7 of it.
const ROTATION_TOLERANCE: f64 = 1e-4;

/// Reads a KITTI odometry pose file: one pose per non-blank line, 12 whitespace-separated finite
/// floats (row-major 3x4 camera-0 pose) whose 3x3 part is a rotation. Errors name the 1-based
/// line.
pub fn read_poses(path: &Path) -> Result<Vec<Matrix4<f64>>> {
    let text = input_file::read_text(path)?;
    let mut poses = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let bad = |what: String| Error::input(path, format!("line {}: expected 12 finite numbers (a row-major 3x4 pose), {what}", i + 1));
        let mut v = [0.0f64; 12];
        let mut n = 0usize;
        for tok in line.split_whitespace() {
            if n == 12 {
                return Err(bad(format!("found more than 12 fields: `{}`", line.trim())));
            }
            let x: f64 = tok.parse().map_err(|_| bad(format!("field {} `{tok}` is not a number", n + 1)))?;
            if !x.is_finite() {
                return Err(bad(format!("field {} is not finite", n + 1)));
            }
            v[n] = x;
            n += 1;
        }
        if n != 12 {
            return Err(bad(format!("found {n} field(s)")));
        }
        let pose = Matrix4::new(v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8], v[9], v[10], v[11], 0.0, 0.0, 0.0, 1.0);
        let r = pose.fixed_view::<3, 3>(0, 0);
        let off = (r.transpose() * r - nalgebra::Matrix3::identity()).abs().max();
        if off > ROTATION_TOLERANCE || r.determinant() <= 0.0 {
            return Err(bad(format!(
                "fields 1-3, 5-7 and 9-11 are not a rotation (max |RᵀR - I| = {off:.1e}, det R = {:.3}; expected an orthonormal R with det 1)",
                r.determinant()
            )));
        }
        poses.push(pose);
    }
    if poses.is_empty() {
        return Err(Error::input(path, "expected at least one pose line (12 numbers), found none"));
    }
    Ok(poses)
}

/// Reads a KITTI `times.txt`: one finite number (seconds) per non-blank line. Errors name the line.
pub fn read_times(path: &Path) -> Result<Vec<f64>> {
    let text = input_file::read_text(path)?;
    let mut times = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let t = line.trim();
        if t.is_empty() {
            continue;
        }
        let v: f64 = t
            .parse()
            .ok()
            .filter(|v: &f64| v.is_finite())
            .ok_or_else(|| Error::input(path, format!("line {}: expected one finite timestamp in seconds, found `{t}`", i + 1)))?;
        times.push(v);
    }
    if times.is_empty() {
        return Err(Error::input(path, "expected at least one timestamp line, found none"));
    }
    Ok(times)
}

/// `Tr` velodyne→camera-0 of the 2011_10_03 recordings (odometry sequences 00–02), row-major 3x4.
const TR_2011_10_03: [f64; 12] = [
    4.276802385584e-04,
    -9.999672484946e-01,
    -8.084491683471e-03,
    -1.198459927713e-02, //
    -7.210626507497e-03,
    8.081198471645e-03,
    -9.999413164504e-01,
    -5.403984729748e-02, //
    9.999738645903e-01,
    4.859485810390e-04,
    -7.206933692422e-03,
    -2.921968648686e-01,
];
/// `Tr` velodyne→camera-0 of the 2011_09_30 recordings (odometry sequences 04–10), row-major 3x4.
const TR_2011_09_30: [f64; 12] = [
    7.027555e-03,
    -9.999753e-01,
    2.599616e-05,
    -7.137748e-03, //
    -2.254837e-03,
    -4.184312e-05,
    -9.999975e-01,
    -7.482656e-02, //
    9.999728e-01,
    7.027479e-03,
    -2.255075e-03,
    -3.336324e-01,
];

fn mat34(v: &[f64; 12]) -> Matrix4<f64> {
    Matrix4::new(v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8], v[9], v[10], v[11], 0.0, 0.0, 0.0, 1.0)
}

/// The published velodyne→camera-0 calibration `Tr` of a KITTI odometry sequence: 00–02 use the
/// 2011_10_03 calibration, 04–10 the 2011_09_30 one. Sequence 03 (2011_09_26) and sequences
/// beyond 10 have no `Tr` available here and give an [`Error::Arg`].
pub fn tr_velo_to_cam(sequence: u32) -> Result<Matrix4<f64>> {
    match sequence {
        0..=2 => Ok(mat34(&TR_2011_10_03)),
        4..=10 => Ok(mat34(&TR_2011_09_30)),
        3 => Err(Error::arg("sequence", "03 (2011_09_26) has no published velodyne->camera Tr available; use 00-02 or 04-10")),
        s => Err(Error::arg("sequence", format!("{s:02} has no known velodyne->camera Tr; expected 00-02 or 04-10"))),
    }
}

/// Inverse of a (near-)rigid 4x4 transform. Uses the general inverse (the published `Tr` is not
/// exactly orthonormal), falling back to the rigid formula for a singular matrix.
fn invert(m: &Matrix4<f64>) -> Matrix4<f64> {
    m.try_inverse().unwrap_or_else(|| {
        let r = m.fixed_view::<3, 3>(0, 0).transpose();
        let t = -(r * m.fixed_view::<3, 1>(0, 3));
        let mut inv = Matrix4::identity();
        inv.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        inv.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
        inv
    })
}

/// Velodyne poses from camera-0 poses: `T_w_velo(i) = Tr^-1 · P_i · Tr`.
pub fn velo_poses(cam: &[Matrix4<f64>], tr: &Matrix4<f64>) -> Vec<Matrix4<f64>> {
    let tr_inv = invert(tr);
    cam.iter().map(|p| tr_inv * p * tr).collect()
}

/// Keyframe indices: frame 0 is a keyframe; walking the frames in order, a frame becomes the next
/// keyframe once the path length travelled since the previous keyframe reaches `spacing_m`.
///
/// The path length is measured in the ground plane (world x, y of the velodyne poses), not in
/// 3-D: the ground truth of sequence 08 climbs 0.19 m per frame for its first ~60 frames while
/// barely moving forward, and 3-D steps would make keyframes there only ~0.4 m apart on the
/// ground. Trajectories are 2-D, so their spacing is too. Empty input gives no keyframes.
pub fn keyframes(velo: &[Matrix4<f64>], spacing_m: f64) -> Vec<usize> {
    if velo.is_empty() {
        return Vec::new();
    }
    let pos = |m: &Matrix4<f64>| Vector3::new(m[(0, 3)], m[(1, 3)], 0.0);
    let mut out = vec![0];
    let mut travelled = 0.0;
    for i in 1..velo.len() {
        travelled += (pos(&velo[i]) - pos(&velo[i - 1])).norm();
        if travelled >= spacing_m {
            out.push(i);
            travelled = 0.0;
        }
    }
    out
}

/// A world point in the ego frame of the velodyne pose `t_w_velo`: into the velodyne frame
/// (`T_w_velo^-1 · p`), then `x_e = -y_v`, `y_e = x_v`.
pub fn world_to_ego(t_w_velo: &Matrix4<f64>, p_world: Vector3<f64>) -> [f64; 2] {
    let v = invert(t_w_velo) * Vector4::new(p_world.x, p_world.y, p_world.z, 1.0);
    [-v.y, v.x]
}

/// History and ground-truth future of one sample, in the current ego frame (metres).
#[derive(Clone, Debug, PartialEq)]
pub struct EgoTracks {
    /// The `n_history` previous keyframes, oldest → newest, without the current one.
    pub history: Vec<[f64; 2]>,
    /// `n_future` waypoints: waypoint 0 is the current position (exactly (0, 0)), then the next keyframes.
    pub future: Vec<[f64; 2]>,
}

/// The tracks of keyframe `k` (an index into `keyframes`), or `None` when there are fewer than
/// `n_history` keyframes before it or fewer than `n_future - 1` after it (or an index is out of range).
pub fn ego_tracks(velo: &[Matrix4<f64>], keyframes: &[usize], k: usize, n_history: usize, n_future: usize) -> Option<EgoTracks> {
    if k >= keyframes.len() || k < n_history || k + n_future.saturating_sub(1) >= keyframes.len() {
        return None;
    }
    let lo = k - n_history;
    let hi = k + n_future.saturating_sub(1);
    if keyframes[lo..=hi].iter().any(|&f| f >= velo.len()) {
        return None;
    }
    let cur = invert(&velo[keyframes[k]]);
    let ego = |f: usize| {
        let m = &velo[f];
        let v = cur * Vector4::new(m[(0, 3)], m[(1, 3)], m[(2, 3)], 1.0);
        [-v.y, v.x]
    };
    let history = keyframes[lo..k].iter().map(|&f| ego(f)).collect();
    let mut future = Vec::with_capacity(n_future);
    if n_future > 0 {
        future.push([0.0, 0.0]);
        future.extend(keyframes[k + 1..=hi].iter().map(|&f| ego(f)));
    }
    Some(EgoTracks { history, future })
}
