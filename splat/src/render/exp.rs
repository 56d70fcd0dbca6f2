//! `exp` for the blend loop: Cephes-style range reduction by 2ⁿ and a degree-6 polynomial, written
//! branch-free so that the compiler vectorises it across pixel lanes. Max relative error ≈ 2 ulp on
//! [-87, 0] (tested against `f32::exp`). The fast and the reference renderer both call this one
//! function, so their results agree bit for bit.

pub(crate) const LOG2E: f32 = std::f32::consts::LOG2_E;
pub(crate) const LN2_HI: f32 = 0.693_359_4;
pub(crate) const LN2_LO: f32 = -2.121_944_4e-4;
/// 1.5 · 2²³: adding and subtracting it rounds to the nearest integer for |x| < 2²².
pub(crate) const ROUND: f32 = 12_582_912.0;
/// Polynomial coefficients, highest degree first.
pub(crate) const P: [f32; 6] = [1.987_569_1e-4, 1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 1.666_666_5e-1, 0.5];

#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    // max/min rather than clamp: NaN maps to -87 exactly as `_mm256_max_ps` does in the AVX2 twin.
    #[allow(clippy::manual_clamp)]
    let x = x.max(-87.0).min(88.0);
    let shifted = x * LOG2E + ROUND;
    let n = shifted - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let mut p = P[0];
    p = p * r + P[1];
    p = p * r + P[2];
    p = p * r + P[3];
    p = p * r + P[4];
    p = p * r + P[5];
    let y = p * (r * r) + r + 1.0;
    // The low mantissa bits of `shifted` hold n (two's complement): 2ⁿ without a float→int convert.
    let bits = shifted.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127) << 23;
    y * f32::from_bits(bits)
}

#[cfg(test)]
mod tests {
    use super::exp_f32;

    #[test]
    fn exp_matches_std_within_3_ulp() {
        let mut worst: f32 = 0.0;
        let mut x = -87.0f32;
        while x <= 0.0 {
            let a = exp_f32(x);
            let b = x.exp();
            let rel = ((a - b) / b).abs() / f32::EPSILON;
            worst = worst.max(rel);
            x += 0.000_731;
        }
        assert!(worst <= 3.0, "worst error {worst} ulp");
        assert_eq!(exp_f32(0.0), 1.0);
    }
}
