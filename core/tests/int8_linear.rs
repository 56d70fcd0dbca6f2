//! The int8 linear product (per-token activations): every backend gives the bits of an
//! independent integer reference of the documented arithmetic, for both input layouts, and the
//! result stays within the quantization error of the f32 product.

use matchgs_convert::quantize::to_i8_per_channel;
use matchgs_core::kernels::activation::Act;
use matchgs_core::kernels::conv3x3_int8::supported;
use matchgs_core::kernels::linear_int8::{pack, packed_len, tile, tile_len, PackedLinear, QuantLinear, Tokens};
use matchgs_core::kernels::{Backend, Kernels};

struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

/// The documented arithmetic, written out: per token (s, z) from its range, `u = clamp(x / s... )`
/// as `x * (1/s) + z + 0.5` truncated, exact integer sums, then the f32 epilogue.
#[allow(clippy::too_many_arguments)]
fn reference(
    values: &[i8],
    scales: &[f32],
    n: usize,
    k: usize,
    x: &[f32],
    nt: usize,
    bias: &[f32],
    act: Act,
) -> Vec<f32> {
    let mut y = vec![0.0f32; nt * n];
    for t in 0..nt {
        let row = &x[t * k..(t + 1) * k];
        let mn = row.iter().fold(0.0f32, |m, &v| m.min(v));
        let mx = row.iter().fold(0.0f32, |m, &v| m.max(v));
        let s = (mx - mn) / 255.0;
        let (s, z, inv) =
            if s > 0.0 { (s, ((-mn / s + 0.5).clamp(0.0, 255.0) as u8) as f32, 1.0 / s) } else { (0.0, 0.0, 0.0) };
        let u: Vec<i64> = row.iter().map(|&v| (v * inv + z + 0.5).clamp(0.0, 255.0) as u8 as i64).collect();
        for o in 0..n {
            let w = &values[o * k..(o + 1) * k];
            let acc: i64 = w.iter().zip(&u).map(|(&a, &b)| a as i64 * b).sum();
            let ws: i64 = w.iter().map(|&a| a as i64).sum();
            y[t * n + o] = act.apply((acc as f32 - z * ws as f32) * (s * scales[o]) + bias[o]);
        }
    }
    y
}

/// Every supported backend with an integer kernel, and AVX2's plain (no AVX-VNNI) kernel, which
/// the AVX2 backend selects only when forced (`Kernels::with_plain_avx2_int8`).
fn backends() -> Vec<Kernels> {
    let all: Vec<Kernels> = Backend::ALL.into_iter().filter(|b| b.is_supported()).map(Kernels::new).collect();
    let mut v: Vec<Kernels> = all.iter().copied().filter(|&k| supported(k)).collect();
    let plain = all.into_iter().map(Kernels::with_plain_avx2_int8).filter(|&k| supported(k) && !v.contains(&k));
    v.extend(plain.collect::<Vec<_>>());
    v
}

#[test]
fn every_backend_gives_the_reference_bits_and_stays_near_f32() {
    let mut rng = Lcg(11);
    eprintln!("int8 linear backends: {:?}", backends());
    // (n, k, tokens): k not a multiple of 12 or 4, n not a multiple of the panel, ragged tokens.
    for &(n, k, nt) in &[(8, 12, 16), (11, 5, 3), (40, 100, 37), (64, 512, 96), (256, 130, 20)] {
        let wf: Vec<f32> = (0..n * k).map(|_| rng.next() * 0.2).collect();
        let (values, scales) = to_i8_per_channel(&wf, n, 127).unwrap();
        let bias: Vec<f32> = (0..n).map(|_| rng.next()).collect();
        // Tokens of very different ranges (one all zero, one skewed positive), so the per-token
        // scales matter.
        let mut x: Vec<f32> = Vec::new();
        for t in 0..nt {
            let amp = [0.01f32, 1.0, 40.0][t % 3];
            for _ in 0..k {
                x.push(if t == 1 {
                    0.0
                } else if t % 4 == 2 {
                    (rng.next() + 1.0) * amp
                } else {
                    rng.next() * amp
                });
            }
        }
        let xt: Vec<f32> = (0..k * nt).map(|i| x[(i % nt) * k + i / nt]).collect(); // [k][nt]
        let q = QuantLinear { values: &values, scales: &scales, n, k };
        let mut words = vec![f32::NAN; packed_len(n, k)];
        pack(&q, &mut words).unwrap();
        {
            let p = PackedLinear::view(&words, n, k).unwrap();
            for act in [Act::None, Act::LeakyRelu(0.01)] {
                let want = reference(&values, &scales, n, k, &x, nt, &bias, act);
                for be in backends() {
                    for cols in [false, true] {
                        let mut scratch = vec![f32::NAN; tile_len(n, k, nt) + 5];
                        let input = if cols { Tokens::Columns(&xt, nt) } else { Tokens::Rows(&x) };
                        let (out, owp) = tile(be, &p, input, nt, Some(&bias), act, &mut scratch).unwrap();
                        for t in 0..nt {
                            for o in 0..n {
                                let (g, w) = (out[o * owp + t], want[t * n + o]);
                                assert_eq!(
                                    g.to_bits(),
                                    w.to_bits(),
                                    "{be:?} n {n} k {k} t {t} o {o} cols {cols}: {g} vs {w}"
                                );
                            }
                        }
                    }
                }
                // Near the f32 product of the original weights: within a few quantization steps of
                // the token's activations and the channel's weights.
                for t in 0..nt {
                    let row = &x[t * k..(t + 1) * k];
                    let amax = row.iter().fold(0.0f32, |m, &v| m.max(v.abs()));
                    for o in 0..n {
                        let exact: f32 =
                            act.apply(row.iter().zip(&wf[o * k..]).map(|(a, b)| a * b).sum::<f32>() + bias[o]);
                        let wmax = wf[o * k..(o + 1) * k].iter().fold(0.0f32, |m, &v| m.max(v.abs()));
                        let tol = (k as f32).sqrt() * amax * wmax * 0.02 + 1e-5;
                        let got = want[t * n + o];
                        assert!(
                            (got - exact).abs() <= tol,
                            "n {n} k {k} t {t} o {o}: {got} vs f32 {exact} (tol {tol})"
                        );
                    }
                }
            }
        }
    }
}

#[test]
fn bad_sizes_are_errors_not_panics() {
    let values = vec![1i8; 6];
    let scales = vec![1.0f32; 2];
    let q = QuantLinear { values: &values, scales: &scales, n: 2, k: 3 };
    assert!(pack(&q, &mut vec![0.0; packed_len(2, 3) - 1]).is_err());
    let bad = QuantLinear { values: &values, scales: &scales, n: 3, k: 3 };
    assert!(pack(&bad, &mut vec![0.0; packed_len(3, 3)]).is_err());
    let mut words = vec![0.0; packed_len(2, 3)];
    pack(&q, &mut words).unwrap();
    assert!(PackedLinear::view(&words[1..], 2, 3).is_err());
    let p = PackedLinear::view(&words, 2, 3).unwrap();
    let x = vec![1.0f32; 3 * 4];
    // Scratch one word short; input shorter than its tokens.
    assert!(
        tile(Kernels::SCALAR, &p, Tokens::Rows(&x), 4, None, Act::None, &mut vec![0.0; tile_len(2, 3, 4) - 1]).is_err()
    );
    assert!(tile(Kernels::SCALAR, &p, Tokens::Rows(&x), 5, None, Act::None, &mut vec![0.0; tile_len(2, 3, 5)]).is_err());
    assert!(tile(Kernels::SCALAR, &p, Tokens::Columns(&x, 3), 4, None, Act::None, &mut vec![0.0; tile_len(2, 3, 4)])
        .is_err());
}

#[test]
fn full_range_weights_give_exact_sums_on_every_kernel() {
    // 127 and -128 against activations at 255: a u8 x s8 pair sum of 2 * 255 * 127 would
    // saturate the 16-bit lanes of `vpmaddubsw` if the plain AVX2 kernel multiplied the weights
    // unsplit.
    let (n, k, nt) = (9, 40, 5);
    let values: Vec<i8> = (0..n * k).map(|i| [127i8, 127, -128, -128, 127, -1][(i / 2 + i / k) % 6]).collect();
    let scales: Vec<f32> = (0..n).map(|o| 0.01 + 0.001 * o as f32).collect();
    let bias = vec![0.0f32; n];
    let x: Vec<f32> = (0..nt * k).map(|i| if i % 7 == 3 { 0.0 } else { 2.5 }).collect();
    let q = QuantLinear { values: &values, scales: &scales, n, k };
    let mut words = vec![f32::NAN; packed_len(n, k)];
    pack(&q, &mut words).unwrap();
    let want = reference(&values, &scales, n, k, &x, nt, &bias, Act::None);
    {
        let p = PackedLinear::view(&words, n, k).unwrap();
        for be in backends() {
            let mut scratch = vec![f32::NAN; tile_len(n, k, nt)];
            let (out, owp) = tile(be, &p, Tokens::Rows(&x), nt, Some(&bias), Act::None, &mut scratch).unwrap();
            for t in 0..nt {
                for o in 0..n {
                    let (g, w) = (out[o * owp + t], want[t * n + o]);
                    assert_eq!(g.to_bits(), w.to_bits(), "{be:?} t {t} o {o}: {g} vs {w}");
                }
            }
        }
    }
}
