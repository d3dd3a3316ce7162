use std::time::Instant;
use topodiffuser::ops::gemm::{sgemm, View};

fn bench(m: usize, n: usize, k: usize, transposed: bool, threads: usize) -> f64 {
    let a: Vec<f32> = (0..m * k).map(|i| (i % 7) as f32 * 0.1).collect();
    let b: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 * 0.1).collect();
    let mut c = vec![0f32; m * n];
    let mut best = f64::MAX;
    for _ in 0..15 {
        let t = Instant::now();
        if transposed {
            // C^T [n, m] = B^T [n, k] · A^T [k, m]; C stored [m, n] row-major → C^T has rs=1, cs=n
            sgemm(n, m, k, View::transposed(&b, n), View::transposed(&a, k), &mut c, 1, n, false, threads);
        } else {
            sgemm(m, n, k, View::row_major(&a, k), View::row_major(&b, n), &mut c, n, 1, false, threads);
        }
        best = best.min(t.elapsed().as_secs_f64());
    }
    2.0 * (m * n * k) as f64 / best / 1e9
}

fn main() {
    let threads: usize = std::env::args().nth(1).map(|s| s.parse().unwrap()).unwrap_or(1);
    for &(m, n, k) in &[(32, 4096, 288), (24, 4096, 216), (96, 4096, 24), (48, 2048, 432), (64, 2048, 576), (96, 1024, 864), (256, 40, 768), (128, 20, 384), (512, 10, 768), (256, 40, 1536)] {
        println!("m {m:4} n {n:5} k {k:5}: normal {:6.1} GFLOP/s  transposed {:6.1} GFLOP/s", bench(m, n, k, false, threads), bench(m, n, k, true, threads));
    }
}
