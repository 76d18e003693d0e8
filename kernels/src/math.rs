//! Element-wise math written so that loops over it vectorise (no calls into libm).

/// `e^x` to within 2 ulp for `x` in [-87, 88] (the result saturates outside: about 1.6e-38
/// below, 1.7e38 above); NaN stays NaN. Cody-Waite range reduction `x = n ln 2 + r` with
/// `|r| <= ln 2 / 2`, then Cephes' degree-6 polynomial for `e^r`, then `2^n` built in the
/// exponent bits. Plain arithmetic, so that a loop of it vectorises on every kernel path.
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Adding and subtracting 1.5 * 2^23 rounds to the nearest integer in f32 arithmetic.
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let n = (x * LOG2E + ROUND) - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let mut p = 1.987_569_1e-4_f32;
    for c in [1.398_2e-3, 8.333_452e-3, 4.166_579_6e-2, 0.166_666_65, 0.5] {
        p = p * r + c;
    }
    let e_r = (p * (r * r) + r) + 1.0;
    // n is an integer in [-126, 127] for finite x, so n + 127 + 1.5 * 2^23 is exact and its
    // low 22 mantissa bits are n + 127: the exponent bits of 2^n, with no conversion to an
    // integer (which would not vectorise). For NaN, e_r is NaN and so is the product.
    let biased = (n + (127.0 + ROUND)).to_bits() & 0x003f_ffff;
    e_r * f32::from_bits(biased << 23)
}

#[cfg(test)]
mod tests {
    use super::exp;

    #[test]
    fn exp_is_within_two_ulp_of_std() {
        let mut worst = 0f64;
        for i in -86_999..=87_999 {
            let x = i as f32 * 1e-3;
            let (got, want) = (exp(x) as f64, (x as f64).exp());
            let ulp = (want as f32).to_bits().abs_diff((got as f32).to_bits()) as f64;
            worst = worst.max(ulp);
        }
        assert!(worst <= 2.0, "worst error {worst} ulp");
        assert!(exp(f32::NAN).is_nan());
        assert_eq!(exp(0.0), 1.0);
        assert!(exp(-1e9) < 2e-38 && exp(-1e9) >= 0.0);
    }
}
