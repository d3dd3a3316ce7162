//! Element-wise activations, with PyTorch's numerics.

use crate::plan::Act;

/// `x · tanh(softplus(x))`, with one `exp`: for `n = eˣ`, `tanh(ln(1 + n)) = n(n + 2) / (n(n + 2) + 2)`.
/// Above 20 it is `x` to f32 precision, as torch's softplus threshold has it.
#[inline]
pub fn mish(x: f32) -> f32 {
    if x > 20.0 {
        return x;
    }
    let n = x.exp();
    let q = n * (n + 2.0);
    x * q / (q + 2.0)
}

/// `eˣ` for `x ≤ 88`, branch-free so that loops over slices vectorise (Cephes' `expf` scheme):
/// `x = k ln 2 + r` with `|r| ≤ ln 2 / 2` (ln 2 split in two so `k ln 2` is exact), a degree-7
/// minimax polynomial for `eʳ`, and `2ᵏ` built in the exponent bits. Within 2 ulp of libm
/// (tested); inputs below −87 flush towards 0, where `eˣ` leaves f32's normal range anyway.
#[inline(always)]
pub fn exp_fast(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const C1: f32 = 0.693_359_4;
    const C2: f32 = -2.121_944_4e-4;
    // Adding 1.5·2²³ rounds to the nearest integer and leaves it in the low mantissa bits.
    const ROUND: f32 = 12_582_912.0;
    let x = x.max(-87.0);
    let shifted = x * LOG2E + ROUND;
    let k = shifted - ROUND;
    let r = x - k * C1 - k * C2;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r + 1.666_666_5e-1) * r + 0.5;
    let two_k = f32::from_bits((shifted.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127)) << 23);
    (p * r * r + r + 1.0) * two_k
}

/// [`mish`], branch-free so that loops over it vectorise: the same formula with [`exp_fast`].
#[inline(always)]
pub fn mish_fast(x: f32) -> f32 {
    let n = exp_fast(x.min(20.0));
    let q = n * (n + 2.0);
    let m = x * q / (q + 2.0);
    if x > 20.0 {
        x
    } else {
        m
    }
}

/// [`mish_fast`] over a slice in place.
#[inline]
pub fn mish_slice(v: &mut [f32]) {
    v.iter_mut().for_each(|x| *x = mish_fast(*x));
}

/// `dst[i] = act(src[i] + bias + res[i])` over slices (`src = None`: in place, from `dst`), with
/// the activation chosen once outside the loop so each variant vectorises (the sigmoid through
/// [`exp_fast`], within 2 ulp of libm).
#[inline]
pub fn bias_act(act: Act, dst: &mut [f32], src: Option<&[f32]>, bias: f32, res: Option<&[f32]>) {
    #[inline(always)]
    fn go(dst: &mut [f32], src: Option<&[f32]>, bias: f32, res: Option<&[f32]>, f: impl Fn(f32) -> f32) {
        let n = dst.len();
        match (src, res) {
            (Some(s), Some(r)) => dst.iter_mut().zip(&s[..n]).zip(&r[..n]).for_each(|((d, &s), &r)| *d = f(s + bias + r)),
            (Some(s), None) => dst.iter_mut().zip(&s[..n]).for_each(|(d, &s)| *d = f(s + bias)),
            (None, Some(r)) => dst.iter_mut().zip(&r[..n]).for_each(|(d, &r)| *d = f(*d + bias + r)),
            (None, None) => dst.iter_mut().for_each(|d| *d = f(*d + bias)),
        }
    }
    match act {
        Act::None => go(dst, src, bias, res, |x| x),
        Act::Relu => go(dst, src, bias, res, |x| x.max(0.0)),
        Act::Sigmoid => go(dst, src, bias, res, |x| 1.0 / (1.0 + exp_fast(-x))),
        Act::Mish => {
            go(dst, src, bias, res, |x| x);
            mish_slice(dst);
        }
    }
}

#[inline]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

#[inline]
pub fn apply(act: Act, x: f32) -> f32 {
    match act {
        Act::None => x,
        Act::Relu => x.max(0.0),
        Act::Sigmoid => sigmoid(x),
        Act::Mish => mish(x),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mish_matches_its_definition_and_limits() {
        for &x in &[-30.0f32, -5.0, -1.0, 0.0, 0.5, 3.0, 19.9, 20.1, 50.0] {
            let want = (x as f64) * ((x as f64).exp().ln_1p()).tanh();
            assert!((mish(x) as f64 - want).abs() <= 1e-6 * want.abs().max(1.0), "mish({x})");
        }
        assert_eq!(mish(0.0), 0.0);
    }

    #[test]
    fn exp_fast_is_within_2_ulp_of_libm_and_mish_slice_matches_mish() {
        let mut worst_ulp = 0i32;
        let mut x = -87.0f32;
        while x <= 20.0 {
            let (a, b) = (exp_fast(x), x.exp());
            worst_ulp = worst_ulp.max((a.to_bits() as i32 - b.to_bits() as i32).abs());
            x += 0.000_731;
        }
        assert!(worst_ulp <= 2, "exp_fast: {worst_ulp} ulp from libm");
        let xs: Vec<f32> = (0..4000).map(|i| -40.0 + i as f32 * 0.017).collect();
        let mut sig = vec![0f32; xs.len()];
        bias_act(Act::Sigmoid, &mut sig, Some(&xs), 0.25, None);
        for (&x, &s) in xs.iter().zip(&sig) {
            let want = sigmoid(x + 0.25);
            assert!((s - want).abs() <= 4.0 * f32::EPSILON * want, "sigmoid({x} + 0.25) = {s}, want {want}");
        }
        let mut v = xs.clone();
        mish_slice(&mut v);
        for (&x, &m) in xs.iter().zip(&v) {
            let want = mish(x);
            assert!((m - want).abs() <= 4.0 * f32::EPSILON * want.abs().max(1e-30) + 1e-37, "mish_slice({x}) = {m}, mish = {want}");
        }
    }
}
