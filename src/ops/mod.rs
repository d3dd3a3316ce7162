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
