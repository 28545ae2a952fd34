//! Element-wise loops, written as plain branch-free Rust and compiled twice:
//! for the baseline x86-64 target and with AVX2 + FMA, picked at run time
//! ([`dispatch!`]). The ELU uses its own exponential ([`exp_nonpositive`]),
//! a polynomial the compiler vectorises, where libm's `expf` is a call per
//! element.

use std::cell::Cell;

thread_local! {
    /// This thread runs the baseline loops even where the CPU has AVX2 +
    /// FMA ([`force_baseline`]).
    static BASELINE: Cell<bool> = const { Cell::new(false) };
}

/// Runs the element-wise loops called on this thread on the baseline target
/// (`true`) or on the best the CPU has (`false`, the default), so a test can
/// compare the two builds without changing any other thread's.
pub fn force_baseline(on: bool) {
    BASELINE.with(|b| b.set(on));
}

/// Whether the element-wise loops called on this thread run their AVX2 +
/// FMA build.
pub fn uses_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        !BASELINE.with(Cell::get)
            && std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Defines `pub fn $name(args)` that runs `$body` compiled with AVX2 + FMA
/// when the CPU has them (checked once per call, cached atomic reads) and
/// for the baseline target otherwise or when [`force_baseline`] says so.
macro_rules! dispatch {
    ($(#[$doc:meta])* fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$doc])*
        pub fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn generic($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                fn avx2($($arg: $ty),*) {
                    generic($($arg),*)
                }
                if $crate::cpu::simd::uses_avx2_fma() {
                    // SAFETY: the CPU supports AVX2 and FMA (checked just above).
                    return unsafe { avx2($($arg),*) };
                }
            }
            generic($($arg),*)
        }
    };
}

/// eˣ for x ≤ 0 (larger x are the caller's business), to about 1 ulp: 2ⁿ·p(r)
/// with n = round(x·log₂e) and a degree-7 Taylor polynomial on |r| ≤ ln 2 / 2;
/// below −87 it returns e⁻⁸⁷ (≈ 1.6e-38, the caller subtracts 1). NaN
/// stays NaN.
#[inline(always)]
pub fn exp_nonpositive(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    // ln 2 split so that n·LN2_HI is exact for |n| < 2¹⁰.
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5·2²³: adding and subtracting it rounds to the nearest integer.
    const ROUND: f32 = 12_582_912.0;
    let x = if x < -87.0 { -87.0 } else { x };
    let t = x * LOG2E + ROUND;
    // The integer n sits in t's low mantissa bits: read it as an integer
    // (a float-to-int conversion would not vectorise).
    let n_int = (t.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    let n = t - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0
                    + r * (1.0 / 24.0
                        + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    // 2ⁿ for n ∈ [−126, 0]: a normal float's exponent field.
    let scale = f32::from_bits((n_int.wrapping_add(127) as u32) << 23);
    p * scale
}

dispatch! {
    /// max(x, 0) in place (a NaN stays NaN).
    fn relu(v: &mut [f32]) {
        for x in v.iter_mut() {
            *x = if *x < 0.0 { 0.0 } else { *x };
        }
    }
}

dispatch! {
    /// x for x > 0, s·x otherwise, in place.
    fn leaky_relu(v: &mut [f32], s: f32) {
        for x in v.iter_mut() {
            *x = if *x > 0.0 { *x } else { *x * s };
        }
    }
}

dispatch! {
    /// x for x > 0, eˣ − 1 otherwise, in place (a NaN stays NaN).
    fn elu(v: &mut [f32]) {
        for x in v.iter_mut() {
            let neg = if *x > 0.0 { 0.0 } else { *x };
            let e = exp_nonpositive(neg) - 1.0;
            *x = if *x > 0.0 { *x } else { e };
        }
    }
}

dispatch! {
    /// dy ← 0 where y ≤ 0.
    fn relu_backward(y: &[f32], dy: &mut [f32]) {
        for (g, &y) in dy.iter_mut().zip(y) {
            *g = if y <= 0.0 { 0.0 } else { *g };
        }
    }
}

dispatch! {
    /// dy ← s·dy where y ≤ 0.
    fn leaky_relu_backward(y: &[f32], dy: &mut [f32], s: f32) {
        for (g, &y) in dy.iter_mut().zip(y) {
            *g *= if y <= 0.0 { s } else { 1.0 };
        }
    }
}

dispatch! {
    /// dy ← (y + 1)·dy where y ≤ 0 (ELU's eᶻ).
    fn elu_backward(y: &[f32], dy: &mut [f32]) {
        for (g, &y) in dy.iter_mut().zip(y) {
            *g *= if y <= 0.0 { y + 1.0 } else { 1.0 };
        }
    }
}

dispatch! {
    /// v += b.
    fn add_scalar(v: &mut [f32], b: f32) {
        for x in v.iter_mut() {
            *x += b;
        }
    }
}

dispatch! {
    /// dst += src.
    fn add_assign(dst: &mut [f32], src: &[f32]) {
        for (d, &s) in dst.iter_mut().zip(src) {
            *d += s;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_builds_of_the_loops_agree() {
        let xs: Vec<f32> = (0..1000).map(|i| (i as f32 - 500.0) * 0.037).collect();
        let run = |baseline: bool| {
            force_baseline(baseline);
            let on = uses_avx2_fma();
            let (mut e, mut l) = (xs.clone(), xs.clone());
            elu(&mut e);
            leaky_relu(&mut l, 0.2);
            let mut dy = vec![1.5f32; xs.len()];
            elu_backward(&e, &mut dy);
            force_baseline(false);
            (on, e, l, dy)
        };
        let (fast_on, fast_e, fast_l, fast_dy) = run(false);
        let (slow_on, slow_e, slow_l, slow_dy) = run(true);
        assert!(!slow_on, "forced to the baseline");
        #[cfg(target_arch = "x86_64")]
        assert_eq!(
            fast_on,
            std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
        );
        assert_eq!(fast_l, slow_l, "no rounding in a leaky ReLU");
        // FMA may round a polynomial step once where the baseline rounds twice.
        for (a, b) in fast_e
            .iter()
            .zip(&slow_e)
            .chain(fast_dy.iter().zip(&slow_dy))
        {
            assert!(
                (a - b).abs() <= 4.0 * f32::EPSILON * a.abs().max(1.0),
                "{a} vs {b}"
            );
        }
    }

    #[test]
    fn exp_is_within_two_ulp_of_libm_on_its_range() {
        let mut worst = 0.0f32;
        let mut x = -87.0f32;
        while x <= 0.0 {
            let (got, want) = (exp_nonpositive(x), x.exp());
            worst = worst.max(((got - want) / want).abs());
            x += 0.000_7;
        }
        assert!(worst < 2.5e-7, "relative error {worst}");
        assert_eq!(exp_nonpositive(0.0), 1.0);
        assert!(exp_nonpositive(f32::NAN).is_nan());
        assert!(exp_nonpositive(-1e30) < 1e-37);
    }

    #[test]
    fn activations_match_their_definitions_and_keep_nan() {
        let xs = [-100.0f32, -3.0, -0.5, 0.0, 0.25, 7.0, f32::NAN];
        let mut e = xs;
        elu(&mut e);
        for (x, y) in xs.iter().zip(e) {
            let want = if *x > 0.0 { *x } else { x.exp() - 1.0 };
            assert!(
                (y - want).abs() <= 1e-6 * want.abs().max(1.0) || (x.is_nan() && y.is_nan()),
                "elu({x}) = {y}, want {want}"
            );
        }
        let mut r = xs;
        relu(&mut r);
        assert_eq!(&r[..6], &[0.0, 0.0, 0.0, 0.0, 0.25, 7.0]);
        assert!(r[6].is_nan());
        let mut l = xs;
        leaky_relu(&mut l, 0.2);
        assert_eq!(&l[..6], &[-20.0, -0.6, -0.1, 0.0, 0.25, 7.0]);
        assert!(l[6].is_nan());
    }
}
