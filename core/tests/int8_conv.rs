//! The int8 3x3 convolution: the vector kernels give the scalar twin's bits; the result stays
//! within the quantization error of the f32 convolution of the dequantized weights.

use matchgs_core::kernels::activation::Act;
use matchgs_core::kernels::conv3x3::{reference, Conv3x3};
use matchgs_core::kernels::conv3x3_int8::{
    conv3x3_int8_rows_bits, halve, scratch_len, seven_bit, supported, QuantConv3x3, WeightBits,
};
use matchgs_core::kernels::Backend;
use matchgs_core::tensor::{Slab, SlabMut};
use matchgs_core::Sequential;
use matchgs_weights::quantize::{dequantize_i8, to_i8_per_channel};

struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

#[allow(clippy::too_many_arguments)]
fn run(
    be: Backend,
    bits: WeightBits,
    q: &QuantConv3x3,
    x: &[f32],
    h: usize,
    w: usize,
    act: Act,
    a: usize,
    b: usize,
) -> Vec<f32> {
    let c = &q.conv;
    let (oh, ow) = (c.out_size(h), c.out_size(w));
    let mut out = vec![f32::NAN; c.cout * oh * ow];
    let input = Slab::full(x, c.cin, h, w).unwrap();
    let mut o = SlabMut::full(&mut out, c.cout, oh, ow).unwrap();
    let mut scratch = vec![f32::NAN; scratch_len(c.cin, c.cout, w, c.stride, 1)];
    conv3x3_int8_rows_bits(be, bits, &Sequential, q, &input, &mut o, act, a, b, &mut scratch).unwrap();
    out
}

#[test]
fn vector_kernels_match_the_scalar_twin_and_stay_near_f32() {
    let mut rng = Lcg(3);
    let backends: Vec<Backend> =
        Backend::ALL.into_iter().filter(|&b| b != Backend::Scalar && b.is_supported() && supported(b)).collect();
    eprintln!("int8 backends besides scalar: {backends:?}");
    // (cin, cout, h, w, stride, signed input): odd channel counts, stride 2, narrow and wide rows.
    for &(cin, cout, h, w, stride, signed) in &[
        (1, 8, 9, 13, 2, false),
        (5, 11, 7, 21, 1, true),
        (16, 16, 6, 40, 1, false),
        (24, 40, 5, 50, 2, true),
        (64, 9, 4, 70, 1, false),
    ] {
        let mut wf: Vec<f32> = (0..cout * cin * 9).map(|_| rng.next() * 0.3).collect();
        // Square convolutions: a large identity-like diagonal centre, kept apart in f32 as the
        // converter does.
        let diag: Option<Vec<f32>> = (cin == cout).then(|| {
            (0..cout)
                .map(|co| {
                    let d = 3.0 + rng.next();
                    wf[(co * cin + co) * 9 + 4] = 0.0;
                    d
                })
                .collect()
        });
        let (values, scales) = to_i8_per_channel(&wf, cout, 127).unwrap();
        let bias: Vec<f32> = (0..cout).map(|_| rng.next()).collect();
        let x: Vec<f32> =
            (0..cin * h * w).map(|_| if signed { rng.next() * 2.0 } else { (rng.next() + 1.0) * 1.5 }).collect();
        let conv = Conv3x3 { weight: &[], bias: Some(&bias), cin, cout, stride };
        let q = QuantConv3x3 { conv, values: &values, scales: &scales, diag: diag.as_deref() };
        let (oh, ow) = (conv.out_size(h), conv.out_size(w));
        // The 7-bit weights every backend multiplies with WeightBits::Seven (AVX2 without
        // AVX-VNNI runs them through vpmaddubsw).
        let values7: Vec<i8> = values.iter().map(|&v| halve(v)).collect();
        let scales7: Vec<f32> = scales.iter().map(|&s| 2.0 * s).collect();
        for (act, bits) in
            [Act::None, Act::Relu].into_iter().flat_map(|a| [(a, WeightBits::Auto), (a, WeightBits::Seven)])
        {
            let scalar = run(Backend::Scalar, bits, &q, &x, h, w, act, 0, oh);
            assert!(scalar.iter().all(|v| v.is_finite()));
            for &be in &backends {
                let got = run(be, bits, &q, &x, h, w, act, 0, oh);
                // Auto on AVX2 without AVX-VNNI multiplies 7-bit weights: its twin is scalar Seven.
                let twin = if bits == WeightBits::Auto && seven_bit(be) {
                    run(Backend::Scalar, WeightBits::Seven, &q, &x, h, w, act, 0, oh)
                } else {
                    scalar.clone()
                };
                let same = got.iter().zip(&twin).all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "{be:?} {bits:?} differs from the scalar twin ({cin}x{cout} {h}x{w} s{stride})");
            }
            // Against f32 on the dequantized weights: the activation step is max|x| / 127 (or 255);
            // each output sums cin * 9 terms with independent rounding errors of at most half a step.
            let (values, scales) = match bits {
                WeightBits::Seven => (&values7, &scales7),
                WeightBits::Auto => (&values, &scales),
            };
            let mut deq = dequantize_i8(values, scales);
            for (co, d) in diag.iter().flatten().enumerate() {
                deq[(co * cin + co) * 9 + 4] += d;
            }
            let dconv = Conv3x3 { weight: &deq, ..conv };
            let mut want = vec![0.0f32; cout * oh * ow];
            reference(&dconv, &x, h, w, &mut want, act).unwrap();
            let step = if signed { 2.0 / 127.0 } else { 3.0 / 255.0 };
            let wmax = dequantize_i8(values, scales).iter().fold(0.0f32, |m, v| m.max(v.abs()));
            let bound = 0.5 * step * wmax * (cin as f32 * 9.0).sqrt() * 4.0 + 1e-5;
            let err = want.iter().zip(&scalar).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
            assert!(err <= bound, "{cin}x{cout}: int8 error {err} above {bound}");
        }
    }
}

#[test]
fn seven_bit_weights_round_half_away_from_zero_and_fit_vpmaddubsw() {
    assert_eq!([127, 126, 3, 2, 1, 0, -1, -2, -3, -127, -128].map(halve), [64, 63, 2, 1, 1, 0, -1, -1, -2, -64, -64]);
    assert!((i8::MIN..=i8::MAX).all(|v| (2 * 255 * (halve(v) as i32).abs()) < 32768));
    // Only plain AVX2 needs them; this host reports what it runs.
    eprintln!("7-bit weights by default: avx2 {}, avx512 {}", seven_bit(Backend::Avx2Fma), seven_bit(Backend::Avx512));
    assert!(!seven_bit(Backend::Scalar) && !seven_bit(Backend::Avx512));
}
