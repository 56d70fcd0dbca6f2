//! Kernels against naive references and hand-computed cases.

use matchgs_core::backbone::conv3x3_in_place;
use matchgs_core::kernels::activation::Act;
use matchgs_core::kernels::batchnorm::{batchnorm_rows, BatchNorm};
use matchgs_core::kernels::conv1x1::conv1x1_rows;
use matchgs_core::kernels::conv3x3::{conv3x3, reference, Conv3x3};
use matchgs_core::kernels::depthwise::aggregate;
use matchgs_core::kernels::gemm::linear;
use matchgs_core::kernels::layernorm::layernorm;
use matchgs_core::kernels::maxpool::maxpool;
use matchgs_core::kernels::softmax::softmax_inplace;
use matchgs_core::kernels::upsample::{pixel_nested, row_nested, taps, token_channels_last, Taps};
use matchgs_core::kernels::Kernels;
use matchgs_core::rope;
use matchgs_core::tensor::{Slab, SlabMut};

mod common;
use common::{Reversed, Rng};

const BE: Kernels = Kernels::SCALAR;

#[test]
fn conv3x3_matches_reference_bit_for_bit() {
    let mut r = Rng(1);
    for &(cin, cout, h, w, stride) in
        &[(1, 5, 8, 10, 2), (3, 4, 7, 9, 1), (6, 7, 12, 70, 1), (4, 9, 10, 130, 2), (2, 3, 1, 1, 1)]
    {
        let x = r.vec(cin * h * w);
        let wt = r.vec(cout * cin * 9);
        let b = r.vec(cout);
        let conv = Conv3x3 { weight: &wt, bias: Some(&b), cin, cout, stride };
        let (oh, ow) = (conv.out_size(h), conv.out_size(w));
        let mut want = vec![0.0; cout * oh * ow];
        reference(&conv, &x, h, w, &mut want, Act::Relu).unwrap();
        let mut got = vec![0.0; cout * oh * ow];
        let input = Slab::full(&x, cin, h, w).unwrap();
        let mut out = SlabMut::full(&mut got, cout, oh, ow).unwrap();
        conv3x3(&conv, &input, &mut out, Act::Relu).unwrap();
        assert_eq!(got, want, "cin {cin} cout {cout} {h}x{w} stride {stride}");
    }
}

#[test]
fn conv3x3_row_windows_and_missing_rows() {
    let mut r = Rng(2);
    let (c, h, w) = (3, 9, 11);
    let x = r.vec(c * h * w);
    let wt = r.vec(c * c * 9);
    let conv = Conv3x3 { weight: &wt, bias: None, cin: c, cout: c, stride: 1 };
    let mut full = vec![0.0; c * h * w];
    reference(&conv, &x, h, w, &mut full, Act::None).unwrap();
    // Input slab of rows [2, 7) computes output rows [3, 6).
    let mut slab = vec![0.0; c * 5 * w];
    for ch in 0..c {
        for y in 2..7 {
            slab[(ch * 5 + y - 2) * w..(ch * 5 + y - 1) * w]
                .copy_from_slice(&x[(ch * h + y) * w..(ch * h + y + 1) * w]);
        }
    }
    let input = Slab::rows(&slab, c, h, w, 2, 5).unwrap();
    let mut o = vec![0.0; c * 3 * w];
    let mut out = SlabMut::rows(&mut o, c, h, w, 3, 3).unwrap();
    conv3x3(&conv, &input, &mut out, Act::None).unwrap();
    for ch in 0..c {
        for y in 3..6 {
            assert_eq!(&o[(ch * 3 + y - 3) * w..(ch * 3 + y - 2) * w], &full[(ch * h + y) * w..(ch * h + y + 1) * w]);
        }
    }
    // Asking for an output row whose input is not held is an error, not a panic.
    let mut o2 = vec![0.0; c * h * w];
    let mut out2 = SlabMut::full(&mut o2, c, h, w).unwrap();
    assert!(conv3x3(&conv, &input, &mut out2, Act::None).is_err());
}

#[test]
fn in_place_conv_equals_out_of_place() {
    let mut r = Rng(3);
    for &(c, h, w) in &[(4, 40, 13), (3, 17, 5), (2, 1, 3), (5, 16, 8)] {
        let x = r.vec(c * h * w);
        let wt = r.vec(c * c * 9);
        let b = r.vec(c);
        let conv = Conv3x3 { weight: &wt, bias: Some(&b), cin: c, cout: c, stride: 1 };
        let mut want = vec![0.0; c * h * w];
        reference(&conv, &x, h, w, &mut want, Act::Relu).unwrap();
        let mut y = x.clone();
        let mut line = vec![0.0; c * (matchgs_core::workspace::BAND + 2) * w];
        conv3x3_in_place(BE, &conv, &mut y, c, h, w, &mut line, Act::Relu).unwrap();
        assert_eq!(y, want, "{c}x{h}x{w}");
    }
}

#[test]
fn conv1x1_and_linear_match_naive() {
    let mut r = Rng(4);
    let (cin, cout, h, w) = (5, 6, 3, 70);
    let x = r.vec(cin * h * w);
    let wt = r.vec(cout * cin);
    let mut acc = r.vec(cout * h * w);
    let base = acc.clone();
    let input = Slab::full(&x, cin, h, w).unwrap();
    let mut out = SlabMut::full(&mut acc, cout, h, w).unwrap();
    conv1x1_rows(BE, &wt, &input, &mut out, 0, h, true).unwrap();
    for co in 0..cout {
        for p in 0..h * w {
            let mut v = 0.0f64;
            for ci in 0..cin {
                v += wt[co * cin + ci] as f64 * x[ci * h * w + p] as f64;
            }
            let want = v + base[co * h * w + p] as f64;
            assert!((acc[co * h * w + p] as f64 - want).abs() < 1e-5);
        }
    }
    let (m, k, n) = (7, 37, 70);
    let a = r.vec(m * k);
    let bw = r.vec(n * k);
    let bias = r.vec(n);
    let mut y = vec![0.0; m * n];
    linear(BE, &a, m, k, &bw, n, Some(&bias), Act::LeakyRelu(0.01), &mut y, n).unwrap();
    for i in 0..m {
        for j in 0..n {
            let mut v = bias[j] as f64;
            for t in 0..k {
                v += a[i * k + t] as f64 * bw[j * k + t] as f64;
            }
            let v = if v > 0.0 { v } else { v * 0.01 };
            assert!((y[i * n + j] as f64 - v).abs() < 1e-5, "{i},{j}");
        }
    }
}

#[test]
fn layernorm_batchnorm_softmax() {
    let mut r = Rng(5);
    let d = 20;
    let mut x = r.vec(3 * d);
    let g = r.vec(d);
    let b = r.vec(d);
    let orig = x.clone();
    layernorm(BE, &mut x, d, &g, &b).unwrap();
    for row in 0..3 {
        let xs = &orig[row * d..(row + 1) * d];
        let mean = xs.iter().map(|&v| v as f64).sum::<f64>() / d as f64;
        let var = xs.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / d as f64;
        for c in 0..d {
            let want = (xs[c] as f64 - mean) / (var + 1e-5).sqrt() * g[c] as f64 + b[c] as f64;
            assert!((x[row * d + c] as f64 - want).abs() < 1e-5);
        }
    }
    // BatchNorm then LeakyReLU on rows [1, 3) only.
    let (c, h, w) = (2, 4, 3);
    let mut m = r.vec(c * h * w);
    let orig = m.clone();
    let (wt, bi, mean, var) = (vec![1.5, -0.5], vec![0.1, 0.2], vec![0.3, -0.2], vec![2.0, 0.5]);
    let bn = BatchNorm { weight: &wt, bias: &bi, mean: &mean, var: &var };
    let mut s = SlabMut::full(&mut m, c, h, w).unwrap();
    batchnorm_rows(BE, &bn, Act::LeakyRelu(0.01), &mut s, 1, 3).unwrap();
    for ch in 0..c {
        for y in 0..h {
            for xx in 0..w {
                let at = (ch * h + y) * w + xx;
                let v = orig[at] as f64;
                let want = if (1..3).contains(&y) {
                    let t = (v - mean[ch] as f64) / (var[ch] as f64 + 1e-5).sqrt() * wt[ch] as f64 + bi[ch] as f64;
                    if t > 0.0 {
                        t
                    } else {
                        0.01 * t
                    }
                } else {
                    v
                };
                assert!((m[at] as f64 - want).abs() < 1e-6);
            }
        }
    }
    let mut p = vec![1.0, 2.0, 3.0, 3.0];
    softmax_inplace(BE, &mut p);
    let z: f64 = [1.0f64, 2.0, 3.0, 3.0].iter().map(|v| v.exp()).sum();
    for (v, x) in p.iter().zip([1.0f64, 2.0, 3.0, 3.0]) {
        assert!((*v as f64 - x.exp() / z).abs() < 1e-6);
    }
}

#[test]
fn aggregation_and_maxpool_match_naive() {
    let mut r = Rng(6);
    let (h, w, c, a) = (8, 12, 5, 4);
    let x = r.vec(h * w * c);
    let wt = r.vec(c * a * a);
    let mut y = vec![0.0; (h / a) * (w / a) * c];
    aggregate(BE, &x, h, w, c, &wt, a, &mut y).unwrap();
    let mut mp = vec![0.0; (h / a) * (w / a) * c];
    maxpool(BE, &x, h, w, c, a, &mut mp).unwrap();
    for i in 0..h / a {
        for j in 0..w / a {
            for ch in 0..c {
                let (mut s, mut m) = (0.0f64, f32::NEG_INFINITY);
                for ky in 0..a {
                    for kx in 0..a {
                        let v = x[((a * i + ky) * w + a * j + kx) * c + ch];
                        s += wt[ch * a * a + ky * a + kx] as f64 * v as f64;
                        m = m.max(v);
                    }
                }
                let at = (i * (w / a) + j) * c + ch;
                assert!((y[at] as f64 - s).abs() < 1e-5);
                assert_eq!(mp[at], m);
            }
        }
    }
}

#[test]
fn bilinear_weights_align_corners_false() {
    // x2: dst 0 is clamped to exactly in[0]; dst 2k = 0.25 in[k-1] + 0.75 in[k];
    // dst 2k+1 = 0.75 in[k] + 0.25 in[k+1]; the last dst applies 0.75 + 0.25 to in[n-1] twice.
    assert_eq!(taps(0, 5, 2), Taps { i0: 0, i1: 1, l0: 1.0, l1: 0.0 });
    assert_eq!(taps(1, 5, 2), Taps { i0: 0, i1: 1, l0: 0.75, l1: 0.25 });
    assert_eq!(taps(4, 5, 2), Taps { i0: 1, i1: 2, l0: 0.25, l1: 0.75 });
    assert_eq!(taps(9, 5, 2), Taps { i0: 4, i1: 4, l0: 0.75, l1: 0.25 });
    // x4: lambda 0.625, 0.875, 0.125, 0.375 for r = 0..3 (i0 = k-1 for r < 2, k otherwise).
    assert_eq!(taps(8, 5, 4), Taps { i0: 1, i1: 2, l0: 0.375, l1: 0.625 });
    assert_eq!(taps(9, 5, 4), Taps { i0: 1, i1: 2, l0: 0.125, l1: 0.875 });
    assert_eq!(taps(10, 5, 4), Taps { i0: 2, i1: 3, l0: 0.875, l1: 0.125 });
    assert_eq!(taps(11, 5, 4), Taps { i0: 2, i1: 3, l0: 0.625, l1: 0.375 });
    assert_eq!(taps(1, 5, 4), Taps { i0: 0, i1: 1, l0: 1.0, l1: 0.0 });
    assert_eq!(taps(19, 5, 4), Taps { i0: 4, i1: 4, l0: 0.625, l1: 0.375 });
    // Nested order on a plane.
    let r0 = [1.0f32, 2.0, 4.0];
    let r1 = [8.0f32, 16.0, 32.0];
    let mut out = [0.0f32; 6];
    row_nested(BE, &r0, &r1, 0.75, 0.25, 2, &mut out).unwrap();
    let lerp = |a: f32, b: f32, wa: f32, wb: f32| a * wa + b * wb;
    let want = [
        lerp(1.0, 2.0, 1.0, 0.0) * 0.75 + lerp(8.0, 16.0, 1.0, 0.0) * 0.25,
        lerp(1.0, 2.0, 0.75, 0.25) * 0.75 + lerp(8.0, 16.0, 0.75, 0.25) * 0.25,
        lerp(1.0, 2.0, 0.25, 0.75) * 0.75 + lerp(8.0, 16.0, 0.25, 0.75) * 0.25,
        lerp(2.0, 4.0, 0.75, 0.25) * 0.75 + lerp(16.0, 32.0, 0.75, 0.25) * 0.25,
        lerp(2.0, 4.0, 0.25, 0.75) * 0.75 + lerp(16.0, 32.0, 0.25, 0.75) * 0.25,
        lerp(4.0, 4.0, 0.75, 0.25) * 0.75 + lerp(32.0, 32.0, 0.75, 0.25) * 0.25,
    ];
    assert_eq!(out, want);
    let plane = [r0, r1].concat();
    assert_eq!(pixel_nested(&plane, 3, taps(1, 2, 2), taps(3, 3, 2)), out[3]);
    // Channels-last token: combined weights, summed left to right.
    let grid = [1.0f32, 10.0, 2.0, 20.0, 3.0, 30.0, 4.0, 40.0]; // 2x2 cells, 2 channels
    let mut tok = [0.0f32; 2];
    token_channels_last(BE, &grid, 2, 2, taps(1, 2, 2), taps(2, 2, 2), &mut tok).unwrap();
    let (w00, w01, w10, w11) = (0.75f32 * 0.25, 0.75f32 * 0.75, 0.25f32 * 0.25, 0.25f32 * 0.75);
    assert_eq!(tok[0], 1.0 * w00 + 2.0 * w01 + 3.0 * w10 + 4.0 * w11);
}

#[test]
fn rope_tables_are_fp16_rounded() {
    // Frequency 0 is exactly 1; position 1 with npe 832/832 is exactly 1.
    assert_eq!(rope::frequency(0, 256), 1.0);
    assert_eq!(rope::position(0, 832, 832), 1.0);
    let (c, s) = rope::table_entry(1.0, 1.0, 0, 256);
    assert_eq!(c, half::f16::from_f32(1.0f32.cos()).to_f32());
    assert_eq!(s, half::f16::from_f32(1.0f32.sin()).to_f32());
    assert_ne!(c, 1.0f32.cos(), "the table value must be the f16-rounded cosine");
    // npe rescaling: position (i+1) * 832 / 640.
    assert_eq!(rope::position(4, 832, 640), (5.0f32 * 832.0) / 640.0);
    // Pair 1 uses the column position, pair 2 the row position with frequency 1.
    let (c1, _) = rope::table_entry(2.0, 3.0, 1, 256);
    assert_eq!(c1, half::f16::from_f32(3.0f32.cos()).to_f32());
    let (c2, _) = rope::table_entry(2.0, 3.0, 2, 256);
    assert_eq!(c2, half::f16::from_f32((2.0f32 * rope::frequency(1, 256)).cos()).to_f32());
    // Rotation of a token: (1, 0) -> (cos, sin), (0, 1) -> (-sin, cos).
    let mut x = vec![1.0f32, 0.0, 0.0, 1.0];
    let mut f = vec![0.0; 2];
    rope::apply(&mut x, 1, 1, 4, [832; 4], &mut f).unwrap();
    let (c0, s0) = rope::table_entry(1.0, 1.0, 0, 4);
    assert_eq!((x[0], x[1]), (c0, s0));
    let (c1, s1) = rope::table_entry(1.0, 1.0, 1, 4);
    assert_eq!((x[2], x[3]), (-s1, c1));
}

#[test]
fn rope_frequencies_follow_the_reference_rounding() {
    // torch.exp of the d=256, f=22 argument is one ulp above the correctly rounded value.
    assert_eq!(rope::frequency(22, 256).to_bits(), 1026341398);
    // Elsewhere the correctly rounded exponential.
    let arg = 21.0f32 * ((-(10000.0f64.ln()) / 64.0) as f32);
    assert_eq!(rope::frequency(21, 256), (arg as f64).exp() as f32);
    assert!(rope::EXP_EXCEPTIONS.windows(2).all(|w| w[0] < w[1]));
}

/// x2 bilinear upsampling with `align_corners=True` against the formula in f64: corners copied,
/// every value within f32 rounding of the exact lerp; the same bits for any channel split.
#[test]
fn up2_align_corners_matches_the_formula_and_any_task_split() {
    use matchgs_core::kernels::resize::up2_align_corners;
    let mut r = Rng(77);
    for &(c, h, w) in &[(1usize, 1usize, 1usize), (3, 2, 5), (2, 7, 70), (5, 4, 33)] {
        let src = r.vec(c * h * w);
        let mut first = vec![0.0f32; c * 4 * h * w];
        up2_align_corners(BE, &matchgs_core::Sequential, &src, c, h, w, &mut first).unwrap();
        let (oh, ow) = (2 * h, 2 * w);
        let coord = |o: usize, n: usize| if n > 1 { o as f64 * (n - 1) as f64 / (2 * n - 1) as f64 } else { 0.0 };
        for ch in 0..c {
            for oy in 0..oh {
                for ox in 0..ow {
                    let (sy, sx) = (coord(oy, h), coord(ox, w));
                    let (y0, x0) = (sy.floor() as usize, sx.floor() as usize);
                    let (y1, x1) = ((y0 + 1).min(h - 1), (x0 + 1).min(w - 1));
                    let (fy, fx) = (sy - y0 as f64, sx - x0 as f64);
                    let v = |y: usize, x: usize| src[(ch * h + y) * w + x] as f64;
                    let want = (1.0 - fy) * ((1.0 - fx) * v(y0, x0) + fx * v(y0, x1))
                        + fy * ((1.0 - fx) * v(y1, x0) + fx * v(y1, x1));
                    let got = first[(ch * oh + oy) * ow + ox] as f64;
                    assert!((got - want).abs() <= 1e-5, "{c}x{h}x{w} at {ch},{oy},{ox}: {got} vs {want}");
                }
            }
            assert_eq!(first[ch * oh * ow], src[ch * h * w], "top-left corner");
        }
        for tasks in [2usize, 3] {
            let mut got = vec![0.0f32; c * 4 * h * w];
            up2_align_corners(BE, &Reversed(tasks), &src, c, h, w, &mut got).unwrap();
            assert!(got.iter().zip(&first).all(|(a, b)| a.to_bits() == b.to_bits()));
        }
        // A window of output rows gives the whole map's values; rows outside the slab are refused.
        let (a, b) = (oh / 3, oh - oh / 4);
        let mut band = vec![0.0f32; c * (b - a) * ow];
        let mut slab = SlabMut::rows(&mut band, c, oh, ow, a, b - a).unwrap();
        matchgs_core::kernels::resize::up2_align_corners_rows(BE, &Reversed(2), &src, c, h, w, &mut slab, a, b)
            .unwrap();
        for ch in 0..c {
            for y in a..b {
                let want = &first[(ch * oh + y) * ow..(ch * oh + y + 1) * ow];
                assert_eq!(&band[(ch * (b - a) + y - a) * ow..(ch * (b - a) + y - a + 1) * ow], want);
            }
        }
        let mut slab = SlabMut::rows(&mut band, c, oh, ow, a, b - a).unwrap();
        let outside =
            matchgs_core::kernels::resize::up2_align_corners_rows(BE, &Reversed(1), &src, c, h, w, &mut slab, a, b + 1);
        assert!(b == oh || outside.is_err());
    }
}
