//! CPU kernels, one file per op family: the reference every GPU kernel is tested against.
//!
//! Each kernel takes plain slices in the layouts [`crate::plan`] fixes (the denoiser's 1-D
//! convolutions also take channels-last ones, [`conv1d::SeqLayout`]), plus caller-owned scratch,
//! so the executor can run a prediction without allocating.

pub mod act;
pub mod conv1d;
pub mod conv2d;
pub mod conv2d_direct;
pub mod conv2d_winograd;
pub mod conv_transpose;
pub mod gemm;
pub mod linear;
pub mod skinny_gemm;
pub mod trajectory;

/// Environment variable that makes the tests of the AVX-512 kernels fail, instead of skipping
/// them with a note, on a CPU without AVX-512F (CI sets it, as it sets `TOPODIFFUSER_REQUIRE_GPU`).
pub const REQUIRE_AVX512_ENV: &str = "TOPODIFFUSER_REQUIRE_AVX512";

/// For the tests: whether the AVX-512 kernels run on this CPU. Without AVX-512F, panics when
/// [`REQUIRE_AVX512_ENV`] is `1` (as `TOPODIFFUSER_REQUIRE_GPU`), and otherwise says on stderr
/// that `what` is not tested.
#[cfg(test)]
pub(crate) fn avx512_testable(what: &str) -> bool {
    if skinny_gemm::available() {
        return true;
    }
    let required = std::env::var(REQUIRE_AVX512_ENV).is_ok_and(|v| v == "1");
    assert!(!required, "{REQUIRE_AVX512_ENV}=1, but this CPU has no AVX-512F ({what})");
    eprintln!("no AVX-512F: {what} not tested on this CPU");
    false
}

/// For the tests: the largest of `errors`, NaN if any is NaN (`f32::max` would pass over it, so
/// an output left NaN, unwritten, would pass a tolerance).
#[cfg(test)]
pub(crate) fn worst(errors: impl IntoIterator<Item = f64>) -> f64 {
    errors.into_iter().fold(0.0, |m, e| if e.is_nan() || e > m { e } else { m })
}

#[cfg(test)]
mod tests {
    /// The tolerance checks' fold: a NaN anywhere (first, in the middle, last) is the result.
    #[test]
    fn worst_is_nan_when_any_error_is() {
        assert_eq!(super::worst([0.1, 0.3, 0.2]), 0.3);
        for errors in [[f64::NAN, 0.3, 0.2], [0.1, f64::NAN, 0.2], [0.1, 0.3, f64::NAN]] {
            assert!(super::worst(errors).is_nan(), "{errors:?}");
        }
        // What it replaces: `f64::max` passes over the NaN.
        assert_eq!([0.1, f64::NAN, 0.2].into_iter().fold(0.0, f64::max), 0.2);
    }
}
