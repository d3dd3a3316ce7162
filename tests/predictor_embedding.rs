//! What an application that embeds the predictor relies on: it can build a [`Predictor`] on one
//! thread and move it to the one that predicts, and a loop that keeps its raster, its
//! rasteriser's scratch and its [`Prediction`] (`rasterize_checked_into`, `predict_into`)
//! allocates nothing of its own, frame after frame.
//!
//! The allocations are counted by this binary's global allocator, on every thread (the
//! executor's own rayon workers included), and each is put down to the code that asked for
//! it: the innermost frame of its backtrace outside the allocator. Dependencies allocate on
//! their own: on the CPU, the `gemm` crate (its packing buffers and bookkeeping on every call, 5
//! calls a prediction) and rayon (a block of its job queue per 63 jobs sent into a pool from
//! outside it: one a prediction); on the GPU, wgpu (command encoders, passes, tracking: about 550 a prediction).
//! The tests run one at a time (`SERIAL`, held from before the predictor is built), so no other
//! test allocates while one counts; the test harness's own allocations are told apart.

use std::alloc::{GlobalAlloc, Layout, System};
use std::backtrace::Backtrace;
use std::cell::Cell;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Mutex, PoisonError};

use topodiffuser::bev::{Bev, RasterScratch};
use topodiffuser::gpu::test_context;
use topodiffuser::scene::Scene;
use topodiffuser::weights::WeightSource;
use topodiffuser::{BackendChoice, ModelConfig, Noise, PredictOptions, Prediction, Predictor};

const _: () = {
    const fn send<T: Send>() {}
    send::<Predictor>();
};

struct Counting;

static COUNTING: AtomicBool = AtomicBool::new(false);
/// Allocations by this crate's code, by the `gemm` crate's, by rayon's (with crossbeam's
/// deque, its job queue), by wgpu's (with the crates under it) and by the test harness.
static OURS: AtomicUsize = AtomicUsize::new(0);
static GEMM: AtomicUsize = AtomicUsize::new(0);
static RAYON: AtomicUsize = AtomicUsize::new(0);
static WGPU: AtomicUsize = AtomicUsize::new(0);
static HARNESS: AtomicUsize = AtomicUsize::new(0);
/// Held by each test from before it builds its predictor to after it counts.
static SERIAL: Mutex<()> = Mutex::new(());
/// Counted allocations whose backtrace names a frame of this crate: none would mean the
/// backtraces have no symbols, and the attribution proves nothing.
static RESOLVED: AtomicUsize = AtomicUsize::new(0);
/// The backtrace of this crate's first allocation, for the failure message.
static FIRST_OURS: Mutex<String> = Mutex::new(String::new());

thread_local! {
    /// Set while this thread classifies an allocation (whose own allocations are not counted).
    static CLASSIFYING: Cell<bool> = const { Cell::new(false) };
}

/// Which code asked for an allocation: the crate of the innermost frame of `trace` that is in
/// this crate, in the `gemm` crate, in rayon's job queue (crossbeam's deque), in wgpu's stack or
/// in the test harness; frames of the standard library, `alloc`, `core`, rayon's scheduler and
/// this test's allocator are passed over, so what rayon itself allocates, or a closure of ours
/// that debuginfo-less inlining put inside rayon's frames, counts as ours. None of them: ours
/// too.
fn owner(trace: &str) -> &'static AtomicUsize {
    let frames = trace.lines().filter_map(|l| l.trim_start().split_once(": ").filter(|(n, _)| n.parse::<usize>().is_ok()).map(|(_, f)| f));
    // Only crates this one does not call: a HashMap of ours has hashbrown frames too.
    let wgpu: &[&str] = &["wgpu", "naga", "ash", "gpu_alloc", "gpu_descriptor"];
    let crates: [(&[&str], &'static AtomicUsize); 5] =
        [(&["topodiffuser"], &OURS), (&["gemm", "dyn_stack"], &GEMM), (&["crossbeam"], &RAYON), (wgpu, &WGPU), (&["test::"], &HARNESS)];
    frames
        .map(|f| f.trim_start_matches('<'))
        .find_map(|f| crates.iter().find(|(names, _)| names.iter().any(|n| f.starts_with(n))).map(|&(_, counter)| counter))
        .unwrap_or(&OURS)
}

/// Counts one allocation, unless this thread is classifying one already, or panicking: a panic
/// hook holds std's backtrace lock while it allocates, and capturing here would wait for it.
fn count() {
    if COUNTING.load(Ordering::Relaxed) && !std::thread::panicking() && !CLASSIFYING.with(|c| c.replace(true)) {
        let trace = Backtrace::force_capture().to_string();
        let counter = owner(&trace);
        if trace.contains("topodiffuser::") {
            RESOLVED.fetch_add(1, Ordering::Relaxed);
        }
        if counter.fetch_add(1, Ordering::Relaxed) == 0 && std::ptr::eq(counter, &OURS) {
            *FIRST_OURS.lock().unwrap_or_else(PoisonError::into_inner) = trace;
        }
        CLASSIFYING.with(|c| c.set(false));
    }
}

// SAFETY: every call is passed on to `System` unchanged; the counters are atomics.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        // SAFETY: passed on.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count();
        // SAFETY: passed on.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        // SAFETY: passed on.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: passed on.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// Counting is on while one lives: it stops when dropped, also when a panic unwinds the loop.
struct CountingOn;

impl CountingOn {
    fn start() -> Self {
        COUNTING.store(true, Ordering::SeqCst);
        CountingOn
    }
}

impl Drop for CountingOn {
    fn drop(&mut self) {
        COUNTING.store(false, Ordering::SeqCst);
    }
}

/// What a counted prediction loop allocated, by owner.
struct Counts {
    predictions: usize,
    ours: usize,
    gemm: usize,
    rayon: usize,
    wgpu: usize,
}

/// Builds a predictor on `backend` here, moves it to a thread of its own and runs a warm-up
/// round and then `rounds` counted rounds of frames (rasterise, predict), each round K = 1, 5
/// and 3 with supplied noise, as a real-time loop would: its raster, scratch and [`Prediction`]
/// kept from frame to frame.
fn counted_loop(backend: BackendChoice, rounds: u64) -> Counts {
    for counter in [&OURS, &GEMM, &RAYON, &WGPU, &HARNESS, &RESOLVED] {
        counter.store(0, Ordering::SeqCst);
    }
    let cfg = ModelConfig::compact();
    let grid = cfg.bev.clone();
    // A scene in memory: points over the grid, a history and a route up the middle.
    let points: Vec<[f32; 4]> = (0..2000).map(|i| [(i % 40) as f32 - 8.0, (i / 40) as f32 * 0.5 - 12.0, -1.5, 0.3]).collect();
    let scene = Scene::new(points, vec![[0.0, -6.0], [0.0, -3.0]], (0..20).map(|i| [0.0, i as f64]).collect()).unwrap();
    let predictor = Predictor::from_source(cfg, &WeightSource::init(3), false, backend, 5).unwrap();
    // Built here, predicting on a thread of its own (what `Send` is for).
    std::thread::spawn(move || {
        let mut predictor = predictor;
        let mut out = Prediction::default();
        let (mut raster, mut scratch) = (Bev::zeros(0, 0), RasterScratch::default());
        // On the CPU K = 1 and 3 denoise as a team on two or more threads, K = 5 by rows; seeds
        // vary, and the last frame of each round brings noise of its own (kept by the caller,
        // as a `PredictOptions` owns its noise).
        let opts = |samples: usize, seed: u64| PredictOptions { samples, steps: 10, noise: Noise::Seeded(seed) };
        let t = predictor.config().waypoints;
        let (x_t, z) = (vec![0.5f32; 3 * t * 2], vec![-0.25f32; 10 * 3 * t * 2]);
        let supplied = PredictOptions { samples: 3, steps: 10, noise: Noise::Supplied { samples: 3, steps: 10, waypoints: t, x_t, z } };
        let mut frame = |predictor: &mut Predictor, opts: &PredictOptions| {
            scene.rasterize_checked_into(&grid, &mut raster, &mut scratch).unwrap();
            predictor.predict_into(&raster.data, opts, &mut out).unwrap();
        };
        for k in [5, 1, 3] {
            frame(&mut predictor, &opts(k, 0));
        }
        frame(&mut predictor, &supplied);
        let mut predictions = 0;
        let counting = CountingOn::start();
        for seed in 1..=rounds {
            for opts in [&opts(1, seed), &opts(5, seed), &supplied] {
                frame(&mut predictor, opts);
                predictions += 1;
            }
        }
        drop(counting);
        // The loop's results are what it asked for.
        assert_eq!(out.trajectories.len(), 3);
        assert!(out.trajectories.iter().all(|t| t.len() == predictor.config().waypoints));
        let [ours, gemm, rayon, wgpu] = [&OURS, &GEMM, &RAYON, &WGPU].map(|c| c.load(Ordering::SeqCst));
        Counts { predictions, ours, gemm, rayon, wgpu }
    })
    .join()
    .unwrap()
}

/// Fails on any allocation of this crate's in `c` (and on backtraces without symbols).
fn assert_none_of_ours(c: &Counts) {
    assert!(RESOLVED.load(Ordering::SeqCst) > 0, "no backtrace names this crate: without symbols the count proves nothing");
    let first = FIRST_OURS.lock().unwrap_or_else(PoisonError::into_inner).clone();
    assert_eq!(c.ours, 0, "{} predictions allocated {} times in this crate; the first:\n{first}", c.predictions, c.ours);
}

#[test]
fn a_prediction_loop_allocates_nothing_of_its_own_on_a_thread_of_its_own() {
    let _serial = SERIAL.lock().unwrap_or_else(PoisonError::into_inner);
    let c = counted_loop(BackendChoice::Cpu, 3);
    println!(
        "cpu: {} predictions allocated: {} times in this crate, {} in the gemm crate, {} in rayon",
        c.predictions, c.ours, c.gemm, c.rayon
    );
    if rayon::current_num_threads() < 2 {
        println!("one thread: the denoising team did not run (K = 1 and 3 denoised on one thread)");
    }
    assert_none_of_ours(&c);
}

/// The GPU executor's side of a prediction (uniforms, submission, readback) allocates nothing of
/// its own either; wgpu's allocations are its own (encoders and passes are made per submission).
#[test]
fn a_gpu_prediction_loop_allocates_nothing_of_its_own() {
    let _serial = SERIAL.lock().unwrap_or_else(PoisonError::into_inner);
    // Fails under TOPODIFFUSER_REQUIRE_GPU=1 without an adapter, skips loudly otherwise.
    if test_context().is_none() {
        return;
    }
    let c = counted_loop(BackendChoice::Gpu, 1);
    println!("gpu: {} predictions allocated: {} times in this crate, {} in wgpu", c.predictions, c.ours, c.wgpu);
    assert!(c.wgpu > 0, "no allocation was put down to wgpu: the attribution does not see its frames");
    assert_none_of_ours(&c);
}
