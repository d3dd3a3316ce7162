//! HDL-64E ray-casting against known geometry, and scan determinism.

use nalgebra::{Matrix4, Vector3};
use topodiffuser::kitti::velodyne_bytes as to_kitti_bytes;
use topodiffuser::sim::{frame_seed, Hdl64e, Material, Prim, Shape, World, WorldParams, SENSOR_HEIGHT};

fn pose(x: f64, y: f64, z: f64, yaw: f64) -> Matrix4<f64> {
    let (s, c) = yaw.sin_cos();
    Matrix4::new(c, -s, 0.0, x, s, c, 0.0, y, 0.0, 0.0, 1.0, z, 0.0, 0.0, 0.0, 1.0)
}

fn flat_world() -> World {
    World::custom(-SENSOR_HEIGHT, [0.0, 0.0], 150.0, vec![], Material::Asphalt)
}

#[test]
fn flat_ground_gives_the_ring_radii_of_the_beam_angles() {
    let world = flat_world();
    for sensor in [Hdl64e::kitti().ideal(), Hdl64e::datasheet().ideal()] {
        let p = pose(0.0, 0.0, 0.0, 0.0);
        let mut rings = 0;
        for (b, beam) in sensor.beams.iter().enumerate() {
            let e = beam.elevation_deg.to_radians();
            let expect = if e < 0.0 { Some(beam.ground_ring_radius(SENSOR_HEIGHT)) } else { None };
            let reachable = expect.filter(|r| r / e.cos() <= sensor.max_range);
            for c in (0..sensor.columns).step_by(37) {
                let pt = sensor.ray(&world, &p, c, b, 1);
                match (pt, reachable) {
                    (Some(q), Some(r)) => {
                        let d = (q[0] as f64).hypot(q[1] as f64);
                        assert!((d - r).abs() < 1e-4 * r.max(1.0), "beam {b} col {c}: radius {d} vs {r}");
                        assert!((q[2] as f64 + SENSOR_HEIGHT).abs() < 1e-5, "beam {b}: z {}", q[2]);
                        let az = (q[1] as f64).atan2(q[0] as f64);
                        let want = sensor.azimuth(c);
                        assert!((az - want).sin().abs() < 1e-6 && (az - want).cos() > 0.0);
                    }
                    (None, None) => {}
                    (got, want) => panic!("beam {b} col {c}: got {got:?}, expected ring {want:?}"),
                }
            }
            rings += reachable.is_some() as usize;
        }
        assert!(rings >= 50, "only {rings} rings reach the ground");
    }
}

#[test]
fn flat_ground_rings_hold_with_noise_on() {
    let world = flat_world();
    let sensor = Hdl64e::kitti();
    let p = pose(0.0, 0.0, 0.0, 0.0);
    for b in [40usize, 50, 63] {
        let beam = sensor.beams[b];
        let r = beam.ground_ring_radius(SENSOR_HEIGHT);
        let e = beam.elevation_deg.to_radians();
        let ds: Vec<f64> =
            (0..sensor.columns).filter_map(|c| sensor.ray(&world, &p, c, b, 99)).map(|q| (q[0] as f64).hypot(q[1] as f64)).collect();
        assert!(ds.len() > sensor.columns * 9 / 10, "beam {b}: {} returns", ds.len());
        let mean = ds.iter().sum::<f64>() / ds.len() as f64;
        let sd = (ds.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / ds.len() as f64).sqrt();
        // Range noise σ projects to σ·cos(e) in radius; 1 mm quantisation adds ~0.3 mm.
        let want_sd = sensor.range_sigma * e.cos();
        assert!((mean - r).abs() < 0.003, "beam {b}: mean radius {mean} vs {r}");
        assert!((sd - want_sd).abs() < 0.25 * want_sd, "beam {b}: sd {sd} vs {want_sd}");
    }
}

#[test]
fn a_wall_at_known_distance_gives_known_ranges() {
    let d = 12.5;
    let wall = Prim {
        shape: Shape::aabb(Vector3::new(d, -60.0, -40.0), Vector3::new(d + 1.0, 60.0, 40.0)),
        material: Material::Building,
        albedo: 0.4,
    };
    let world = World::custom_no_ground([0.0, 0.0], 150.0, vec![wall]);
    let sensor = Hdl64e::kitti().ideal();
    let p = pose(0.0, 0.0, 0.0, 0.0);
    let mut n = 0;
    for (b, beam) in sensor.beams.iter().enumerate() {
        let e = beam.elevation_deg.to_radians();
        for c in 0..sensor.columns {
            let az = sensor.azimuth(c);
            let pt = sensor.ray(&world, &p, c, b, 5);
            if az.cos() > 0.5 {
                let q = pt.unwrap_or_else(|| panic!("beam {b} col {c} missed the wall"));
                let range = ((q[0] as f64).powi(2) + (q[1] as f64).powi(2) + (q[2] as f64 - beam.z0).powi(2)).sqrt();
                let want = d / (e.cos() * az.cos());
                assert!((range - want).abs() < 2e-5 * want, "beam {b} col {c}: range {range} vs {want}");
                assert!((q[0] as f64 - d).abs() < 1e-5 * d, "x {}", q[0]);
                n += 1;
            } else if az.cos() < 0.0 {
                assert!(pt.is_none(), "nothing behind the sensor");
            }
        }
    }
    assert!(n > 20_000);

    // With noise: points stay on the wall within the range noise.
    let noisy = Hdl64e::kitti();
    let pts = noisy.scan(&world, &p, 3);
    assert!(pts.len() > 15_000);
    let bad = pts.iter().filter(|q| (q[0] as f64 - d).abs() > 5.0 * noisy.range_sigma + 0.002).count();
    assert_eq!(bad, 0, "points off the wall");
    assert!(pts.iter().all(|q| (0.0..=1.0).contains(&q[3])));
}

#[test]
fn the_ground_under_a_tilted_pose_is_still_found() {
    // A 3 % grade, the pose pitched with it: the lowest beam still hits the ground near 4 m.
    let world = flat_world();
    let pitch: f64 = 0.03f64.atan();
    let (s, c) = pitch.sin_cos();
    let p = Matrix4::new(c, 0.0, s, 0.0, 0.0, 1.0, 0.0, 0.0, -s, 0.0, c, 0.0, 0.0, 0.0, 0.0, 1.0);
    let sensor = Hdl64e::kitti().ideal();
    let q = sensor.ray(&world, &p, 0, 63, 0).unwrap();
    let d = (q[0] as f64).hypot(q[1] as f64);
    assert!(d > 3.0 && d < 5.0, "{q:?}");
}

fn l_path() -> Vec<Matrix4<f64>> {
    let mut v = vec![];
    for i in 0..120 {
        v.push(pose(i as f64, 0.0, 0.0, 0.0));
    }
    let (cx, cy, r) = (120.0, 12.0, 12.0);
    for i in 0..19 {
        let a = -std::f64::consts::FRAC_PI_2 + i as f64 * std::f64::consts::FRAC_PI_2 / 19.0;
        v.push(pose(cx + r * a.cos(), cy + r * a.sin(), 0.0, a + std::f64::consts::FRAC_PI_2));
    }
    for i in 0..120 {
        v.push(pose(132.0, 12.0 + i as f64, 0.0, std::f64::consts::FRAC_PI_2));
    }
    v
}

#[test]
fn the_same_seed_gives_the_same_bytes_on_any_thread_count() {
    let path = l_path();
    let params = WorldParams::default();
    let w1 = World::generate(&path, 42, &params);
    let w2 = World::generate(&path, 42, &params);
    assert_eq!(w1.prims, w2.prims);
    let sensor = Hdl64e::kitti();
    let fs = frame_seed(42, 100);
    // Three threads (the work split three ways, whatever the machine's cores) against one.
    let three = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap();
    let t0 = std::time::Instant::now();
    let a = three.install(|| to_kitti_bytes(&sensor.scan(&w1, &path[100], fs)));
    let dt = t0.elapsed();
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let b = one.install(|| to_kitti_bytes(&sensor.scan(&w2, &path[100], fs)));
    assert_eq!(a, b);
    let pts = sensor.scan(&w1, &path[100], fs);
    println!("scan: {} points in {:.1} ms (3 threads)", pts.len(), dt.as_secs_f64() * 1e3);
    assert!(pts.len() > 50_000, "{} points", pts.len());

    // A different frame seed changes the noise, a different world seed the world.
    let c = to_kitti_bytes(&sensor.scan(&w1, &path[100], frame_seed(42, 101)));
    assert_ne!(a, c);
    let w3 = World::generate(&path, 43, &params);
    assert_ne!(w1.prims, w3.prims);
    let d = to_kitti_bytes(&sensor.scan(&w3, &path[100], fs));
    assert_ne!(a, d);
}

#[test]
fn write_scans_writes_one_kitti_bin_per_frame() {
    let dir = std::env::temp_dir().join(format!("sim_lidar_{}", std::process::id()));
    let path = l_path();
    let world = World::generate(&path[..60], 1, &WorldParams::default());
    let files = Hdl64e::kitti().write_scans(&world, &path[..60], &[0, 30], 1, &dir).unwrap();
    assert_eq!(files.len(), 2);
    assert!(files[1].ends_with("000030.bin"));
    let back = topodiffuser::kitti::read_velodyne(&files[1]).unwrap();
    assert!(back.len() > 10_000);
    std::fs::remove_dir_all(&dir).ok();
}
