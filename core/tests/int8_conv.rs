//! The int8 3x3 convolution: the vector kernels give the scalar twin's bits; the result stays
//! within the quantization error of the f32 convolution of the dequantized weights.

use matchgs_convert::quantize::{dequantize_i8, to_i8_per_channel};
use matchgs_core::kernels::activation::Act;
use matchgs_core::kernels::conv3x3::{reference, Conv3x3};
use matchgs_core::kernels::conv3x3_int8::{conv3x3_int8_rows, scratch_len, supported, QuantConv3x3};
use matchgs_core::kernels::{Backend, Kernels};
use matchgs_core::tensor::{Slab, SlabMut};
use matchgs_core::Sequential;

struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

/// Every supported backend with an integer kernel, and AVX2's plain (no AVX-VNNI) kernel, which
/// the AVX2 backend selects only when forced (`Kernels::with_plain_avx2_int8`).
fn integer_kernels() -> Vec<Kernels> {
    let all: Vec<Kernels> = Backend::ALL.into_iter().filter(|b| b.is_supported()).map(Kernels::new).collect();
    let mut v: Vec<Kernels> = all.iter().copied().filter(|&k| supported(k)).collect();
    let plain = all.into_iter().map(Kernels::with_plain_avx2_int8).filter(|&k| supported(k) && !v.contains(&k));
    v.extend(plain.collect::<Vec<_>>());
    v
}

#[allow(clippy::too_many_arguments)]
fn run(be: Kernels, q: &QuantConv3x3, x: &[f32], h: usize, w: usize, act: Act, a: usize, b: usize) -> Vec<f32> {
    let c = &q.conv;
    let (oh, ow) = (c.out_size(h), c.out_size(w));
    let mut out = vec![f32::NAN; c.cout * oh * ow];
    let input = Slab::full(x, c.cin, h, w).unwrap();
    let mut o = SlabMut::full(&mut out, c.cout, oh, ow).unwrap();
    let mut scratch = vec![f32::NAN; scratch_len(c.cin, c.cout, w, c.stride, 1)];
    conv3x3_int8_rows(be, &Sequential, q, &input, &mut o, act, a, b, &mut scratch).unwrap();
    out
}

#[test]
fn vector_kernels_match_the_scalar_twin_and_stay_near_f32() {
    let mut rng = Lcg(3);
    let backends: Vec<Kernels> = integer_kernels().into_iter().filter(|&k| k != Kernels::SCALAR).collect();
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
        for act in [Act::None, Act::Relu] {
            let scalar = run(Kernels::SCALAR, &q, &x, h, w, act, 0, oh);
            assert!(scalar.iter().all(|v| v.is_finite()));
            for &be in &backends {
                let got = run(be, &q, &x, h, w, act, 0, oh);
                let same = got.iter().zip(&scalar).all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "{be:?} differs from the scalar twin ({cin}x{cout} {h}x{w} s{stride})");
            }
            // Against f32 on the dequantized weights: the activation step is max|x| / 127 (or 255);
            // each output sums cin * 9 terms with independent rounding errors of at most half a step.
            let mut deq = dequantize_i8(&values, &scales);
            for (co, d) in diag.iter().flatten().enumerate() {
                deq[(co * cin + co) * 9 + 4] += d;
            }
            let dconv = Conv3x3 { weight: &deq, ..conv };
            let mut want = vec![0.0f32; cout * oh * ow];
            reference(&dconv, &x, h, w, &mut want, act).unwrap();
            let step = if signed { 2.0 / 127.0 } else { 3.0 / 255.0 };
            let wmax = dequantize_i8(&values, &scales).iter().fold(0.0f32, |m, v| m.max(v.abs()));
            let bound = 0.5 * step * wmax * (cin as f32 * 9.0).sqrt() * 4.0 + 1e-5;
            let err = want.iter().zip(&scalar).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
            assert!(err <= bound, "{cin}x{cout}: int8 error {err} above {bound}");
        }
    }
}

#[test]
fn full_range_weights_give_exact_sums_on_every_kernel() {
    // 127 and -128 against activations at 255: a u8 x s8 pair sum of 2 * 255 * 127 would
    // saturate the 16-bit lanes of `vpmaddubsw` if the plain AVX2 kernel multiplied the weights
    // unsplit.
    let (cin, cout, h, w) = (12, 5, 4, 19);
    let values: Vec<i8> = (0..cout * cin * 9).map(|i| [127i8, 127, -128, -128, 127, -1][(i / 9 + i / 7) % 6]).collect();
    let scales: Vec<f32> = (0..cout).map(|o| 0.01 + 0.001 * o as f32).collect();
    let x: Vec<f32> = (0..cin * h * w).map(|i| if i % 11 == 5 { 0.0 } else { 2.5 }).collect();
    let conv = Conv3x3 { weight: &[], bias: None, cin, cout, stride: 1 };
    let q = QuantConv3x3 { conv, values: &values, scales: &scales, diag: None };
    let (oh, ow) = (conv.out_size(h), conv.out_size(w));
    // With a zero point of 0 the outputs are the integer sums times one scale: check them exactly.
    let step = 2.5f32 / 255.0;
    let scalar = run(Kernels::SCALAR, &q, &x, h, w, Act::None, 0, oh);
    for co in 0..cout {
        for y in 0..oh {
            for xo in 0..ow {
                let mut acc = 0i64;
                for ci in 0..cin {
                    for (ky, kx) in (0..3).flat_map(|ky| (0..3).map(move |kx| (ky, kx))) {
                        let (iy, ix) = (y as isize + ky - 1, xo as isize + kx - 1);
                        if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w {
                            let u = if x[(ci * h + iy as usize) * w + ix as usize] > 0.0 { 255 } else { 0 };
                            acc += u * values[((co * cin + ci) * 3 + ky as usize) * 3 + kx as usize] as i64;
                        }
                    }
                }
                let want = acc as f32 * (step * scales[co]);
                assert_eq!(scalar[(co * oh + y) * ow + xo].to_bits(), want.to_bits(), "scalar twin at {co} {y} {xo}");
            }
        }
    }
    for be in integer_kernels() {
        let got = run(be, &q, &x, h, w, Act::None, 0, oh);
        assert!(got.iter().zip(&scalar).all(|(a, b)| a.to_bits() == b.to_bits()), "{be:?}");
    }
}
