//! Every SIMD kernel against its scalar twin, on every SIMD path this CPU supports (the others
//! are reported and skipped; NEON runs under emulation, see `tools/aarch64/README.md`). Shapes are
//! awkward on purpose: odd channel counts, widths that are not multiples of any vector width,
//! strides 1 and 2, one-pixel maps, row windows. Tolerance: max |simd - scalar| / max |scalar|
//! <= 1e-5 (fused multiply-adds and lane-wise summation round differently from the scalar order).

use matchgs_core::backbone::conv3x3_in_place_with;
use matchgs_core::kernels::activation::Act;
use matchgs_core::kernels::conv1x1::conv1x1_rows;
use matchgs_core::kernels::conv3x3::{
    auto_algo, conv3x3_rows, conv3x3_rows_algo, conv3x3_rows_with, reference, scratch_len, scratch_len_algo, Algo,
    Conv3x3,
};
use matchgs_core::kernels::gemm::{
    linear, linear_prepacked, linear_with, pack_weights, packed_weights_len, scratch_len as gemm_scratch_len,
};
use matchgs_core::kernels::{Backend, Kernels};
use matchgs_core::tensor::{Slab, SlabMut};
use matchgs_core::Sequential;

mod common;
use common::{Reversed, Rng};

const TOL: f64 = 1e-5;

/// The SIMD paths this CPU runs (each is tested), after reporting the others.
pub fn simd_paths() -> Vec<Kernels> {
    let mut v = Vec::new();
    for be in [Backend::Avx2Fma, Backend::Avx512, Backend::Neon] {
        if be.is_supported() {
            v.push(Kernels::new(be));
        } else {
            eprintln!("{}: not supported on this CPU, not tested here", be.name());
        }
    }
    v
}

fn rel_err(got: &[f32], want: &[f32]) -> f64 {
    assert_eq!(got.len(), want.len());
    let max_ref = want.iter().fold(0.0f64, |m, &v| m.max(v.abs() as f64));
    let max_err = got.iter().zip(want).fold(0.0f64, |m, (&a, &b)| m.max((a as f64 - b as f64).abs()));
    assert!(got.iter().all(|v| v.is_finite()), "non-finite output");
    max_err / max_ref.max(1e-30)
}

const ACTS: [Act; 3] = [Act::None, Act::Relu, Act::LeakyRelu(0.01)];

#[test]
fn conv3x3_simd_equals_scalar() {
    let mut r = Rng(11);
    let shapes: &[(usize, usize, usize, usize, usize)] = &[
        (1, 5, 8, 10, 2),
        (1, 64, 10, 64, 2),
        (3, 4, 7, 9, 1),
        (6, 7, 12, 70, 1),
        (4, 9, 10, 130, 2),
        (2, 3, 1, 1, 1),
        (2, 3, 1, 1, 2),
        (5, 17, 9, 33, 1),
        (13, 11, 6, 47, 2),
        (16, 16, 5, 16, 1),
        (8, 24, 4, 48, 1),
        (9, 8, 3, 17, 2),
        (7, 3, 2, 2, 2),
        (3, 1, 4, 95, 1),
        (24, 40, 5, 81, 1),
        (32, 16, 6, 66, 2),
    ];
    let paths = simd_paths();
    for (n, &(cin, cout, h, w, stride)) in shapes.iter().enumerate() {
        let x = r.vec(cin * h * w);
        let wt = r.vec(cout * cin * 9);
        let b = r.vec(cout);
        let bias = if n % 3 == 2 { None } else { Some(&b[..]) };
        let conv = Conv3x3 { weight: &wt, bias, cin, cout, stride };
        let act = ACTS[n % 3];
        let (oh, ow) = (conv.out_size(h), conv.out_size(w));
        let input = Slab::full(&x, cin, h, w).unwrap();
        let mut want = vec![0.0; cout * oh * ow];
        conv3x3_rows(&conv, &input, &mut SlabMut::full(&mut want, cout, oh, ow).unwrap(), act, 0, oh).unwrap();
        let mut scratch = vec![f32::NAN; scratch_len(cin, cout, w, stride, 1)];
        for &be in &paths {
            let mut got = vec![f32::NAN; cout * oh * ow];
            let mut out = SlabMut::full(&mut got, cout, oh, ow).unwrap();
            conv3x3_rows_with(be, &Sequential, &conv, &input, &mut out, act, 0, oh, &mut scratch).unwrap();
            let e = rel_err(&got, &want);
            assert!(e <= TOL, "{} cin {cin} cout {cout} {h}x{w} s{stride}: rel err {e:e}", be.name());
            // Row by row (fresh packing and staging each call) gives the same bits.
            let mut rows = vec![f32::NAN; cout * oh * ow];
            let mut out = SlabMut::full(&mut rows, cout, oh, ow).unwrap();
            for y in 0..oh {
                conv3x3_rows_with(be, &Sequential, &conv, &input, &mut out, act, y, y + 1, &mut scratch).unwrap();
            }
            assert_eq!(rows, got, "{} row by row", be.name());
        }
    }
}

/// Stride 1 by Winograd F(2x2, 3x3) (forced, and chosen by `Algo::Auto` where it pays off) is as
/// close to the scalar reference as the direct SIMD kernel (forced with `Algo::Direct`), gives the
/// same bits row by row as for the whole map, and is a different computation (other bits).
#[test]
fn conv3x3_winograd_and_direct_both_match_scalar() {
    let mut r = Rng(14);
    let shapes: &[(usize, usize, usize, usize)] = &[
        (64, 64, 9, 40),
        (128, 96, 6, 80),
        (17, 30, 7, 23),
        (1, 3, 2, 1),
        (3, 4, 7, 9),
        (6, 7, 12, 70),
        (5, 17, 9, 33),
        (16, 16, 5, 16),
        (3, 1, 4, 95),
        (24, 40, 5, 81),
        (256, 256, 3, 20),
        (33, 12, 12, 161),
        (128, 64, 5, 31),
    ];
    for (n, &(cin, cout, h, w)) in shapes.iter().enumerate() {
        let x = r.vec(cin * h * w);
        let wt = r.vec(cout * cin * 9);
        let b = r.vec(cout);
        let conv = Conv3x3 { weight: &wt, bias: (n % 3 != 2).then_some(&b[..]), cin, cout, stride: 1 };
        let act = ACTS[n % 3];
        let input = Slab::full(&x, cin, h, w).unwrap();
        let mut want = vec![0.0; cout * h * w];
        conv3x3_rows(&conv, &input, &mut SlabMut::full(&mut want, cout, h, w).unwrap(), act, 0, h).unwrap();
        let mut scratch = vec![f32::NAN; scratch_len_algo(Algo::Winograd4, cin, cout, w, 1, 1)];
        for be in simd_paths() {
            let mut got = [(); 4].map(|_| vec![f32::NAN; cout * h * w]);
            for (algo, g) in [Algo::Winograd, Algo::Direct, Algo::Auto, Algo::Winograd4].into_iter().zip(got.iter_mut())
            {
                let mut out = SlabMut::full(g, cout, h, w).unwrap();
                conv3x3_rows_algo(be, algo, &Sequential, &conv, &input, &mut out, act, 0, h, &mut scratch).unwrap();
                let e = rel_err(g, &want);
                assert!(e <= TOL, "{} {algo:?} {cin}->{cout} {h}x{w}: rel err {e:e}", be.name());
            }
            let mut rows = vec![f32::NAN; cout * h * w];
            let mut out = SlabMut::full(&mut rows, cout, h, w).unwrap();
            for y in 0..h {
                conv3x3_rows_algo(
                    be,
                    Algo::Winograd,
                    &Sequential,
                    &conv,
                    &input,
                    &mut out,
                    act,
                    y,
                    y + 1,
                    &mut scratch,
                )
                .unwrap();
            }
            assert_eq!(rows, got[0], "{} Winograd row by row", be.name());
            if cin > 8 {
                assert_ne!(got[0], got[1], "{} {cin}->{cout}: Winograd gave the direct kernel's bits", be.name());
            }
            // Auto fits in `scratch_len` on every backend (the workspace size does not depend on
            // the host).
            let mut exact = vec![f32::NAN; scratch_len(cin, cout, w, 1, 1)];
            let mut auto = vec![f32::NAN; cout * h * w];
            let mut out = SlabMut::full(&mut auto, cout, h, w).unwrap();
            conv3x3_rows_algo(be, Algo::Auto, &Sequential, &conv, &input, &mut out, act, 0, h, &mut exact).unwrap();
            assert_eq!(auto, got[2], "{} {cin}->{cout}: Auto in scratch_len", be.name());
            let auto_is = match auto_algo(be, &conv) {
                Algo::Winograd => &got[0],
                Algo::Winograd4 => &got[3],
                _ => &got[1],
            };
            assert_eq!(&got[2], auto_is, "{} {cin}->{cout}: Auto is neither", be.name());
        }
    }
}

#[test]
fn conv3x3_simd_row_windows_and_scratch_errors() {
    let mut r = Rng(12);
    let (c, h, w) = (5, 11, 37);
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
    for be in simd_paths() {
        let mut scratch = vec![0.0; scratch_len(c, c, w, 1, 1)];
        let mut o = vec![0.0; c * 3 * w];
        let mut out = SlabMut::rows(&mut o, c, h, w, 3, 3).unwrap();
        conv3x3_rows_with(be, &Sequential, &conv, &input, &mut out, Act::None, 3, 6, &mut scratch).unwrap();
        for ch in 0..c {
            for y in 3..6 {
                let e = rel_err(
                    &o[(ch * 3 + y - 3) * w..(ch * 3 + y - 2) * w],
                    &full[(ch * h + y) * w..(ch * h + y + 1) * w],
                );
                assert!(e <= TOL, "{} ch {ch} row {y}: {e:e}", be.name());
            }
        }
        // Missing input rows and short scratch are errors, not panics.
        let mut o2 = vec![0.0; c * h * w];
        let mut out2 = SlabMut::full(&mut o2, c, h, w).unwrap();
        assert!(conv3x3_rows_with(be, &Sequential, &conv, &input, &mut out2, Act::None, 0, h, &mut scratch).is_err());
        let mut short = vec![0.0; 8];
        let mut out = SlabMut::rows(&mut o, c, h, w, 3, 3).unwrap();
        assert!(conv3x3_rows_with(be, &Sequential, &conv, &input, &mut out, Act::None, 3, 6, &mut short).is_err());
    }
}

#[test]
fn conv3x3_simd_in_place_equals_out_of_place_bit_for_bit() {
    let mut r = Rng(13);
    for &(c, h, w) in &[(4, 40, 13), (3, 17, 5), (2, 1, 3), (9, 16, 8), (16, 35, 33)] {
        let x = r.vec(c * h * w);
        let wt = r.vec(c * c * 9);
        let b = r.vec(c);
        let conv = Conv3x3 { weight: &wt, bias: Some(&b), cin: c, cout: c, stride: 1 };
        let mut scratch = vec![0.0; scratch_len(c, c, w, 1, 1)];
        for be in simd_paths() {
            let mut want = vec![0.0; c * h * w];
            let input = Slab::full(&x, c, h, w).unwrap();
            let mut out = SlabMut::full(&mut want, c, h, w).unwrap();
            conv3x3_rows_with(be, &Sequential, &conv, &input, &mut out, Act::Relu, 0, h, &mut scratch).unwrap();
            let mut y = x.clone();
            let mut line = vec![0.0; c * (matchgs_core::workspace::BAND + 2) * w];
            conv3x3_in_place_with(be, &Sequential, &conv, &mut y, c, h, w, &mut line, &mut scratch, Act::Relu).unwrap();
            assert_eq!(y, want, "{} {c}x{h}x{w}", be.name());
        }
    }
}

#[test]
fn conv1x1_simd_equals_scalar() {
    let mut r = Rng(14);
    for &(cin, cout, h, w) in
        &[(5, 6, 3, 70), (1, 1, 1, 1), (7, 13, 2, 33), (16, 9, 4, 17), (33, 8, 2, 100), (4, 20, 1, 8)]
    {
        let x = r.vec(cin * h * w);
        let wt = r.vec(cout * cin);
        let base = r.vec(cout * h * w);
        let input = Slab::full(&x, cin, h, w).unwrap();
        for accumulate in [false, true] {
            let mut want = base.clone();
            conv1x1_rows(
                Kernels::SCALAR,
                &wt,
                &input,
                &mut SlabMut::full(&mut want, cout, h, w).unwrap(),
                0,
                h,
                accumulate,
            )
            .unwrap();
            for be in simd_paths() {
                let mut got = base.clone();
                let mut out = SlabMut::full(&mut got, cout, h, w).unwrap();
                conv1x1_rows(be, &wt, &input, &mut out, 0, h, accumulate).unwrap();
                let e = rel_err(&got, &want);
                assert!(e <= TOL, "{} {cin}->{cout} {h}x{w} acc {accumulate}: {e:e}", be.name());
            }
        }
    }
    // A window of rows of a larger map.
    let (cin, cout, h, w) = (6, 5, 9, 23);
    let x = r.vec(cin * h * w);
    let wt = r.vec(cout * cin);
    let input = Slab::full(&x, cin, h, w).unwrap();
    let mut want = vec![0.0; cout * 4 * w];
    conv1x1_rows(Kernels::SCALAR, &wt, &input, &mut SlabMut::rows(&mut want, cout, h, w, 3, 4).unwrap(), 3, 7, false)
        .unwrap();
    for be in simd_paths() {
        let mut got = vec![0.0; cout * 4 * w];
        conv1x1_rows(be, &wt, &input, &mut SlabMut::rows(&mut got, cout, h, w, 3, 4).unwrap(), 3, 7, false).unwrap();
        assert!(rel_err(&got, &want) <= TOL, "{} window", be.name());
    }
}

#[test]
fn conv1x1_packed_product_gives_the_row_kernels_bits_for_any_task_count() {
    use matchgs_core::kernels::conv1x1::{conv1x1_rows_with, scratch_len, PIXELS};
    let mut r = Rng(41);
    for &(cin, cout, h, w) in &[(5, 6, 3, 70), (1, 1, 1, 1), (7, 13, 2, 33), (33, 8, 5, PIXELS + 17), (64, 40, 2, 300)]
    {
        let x = r.vec(cin * h * w);
        let wt = r.vec(cout * cin);
        let base = r.vec(cout * h * w);
        let input = Slab::full(&x, cin, h, w).unwrap();
        for accumulate in [false, true] {
            for be in simd_paths().into_iter().chain([Kernels::SCALAR]) {
                let mut want = base.clone();
                conv1x1_rows(be, &wt, &input, &mut SlabMut::full(&mut want, cout, h, w).unwrap(), 0, h, accumulate)
                    .unwrap();
                for tasks in [1usize, 2, 3] {
                    let mut got = base.clone();
                    let mut scratch = vec![0.0; scratch_len(cin, cout, tasks)];
                    let mut out = SlabMut::full(&mut got, cout, h, w).unwrap();
                    let par = Reversed(tasks);
                    conv1x1_rows_with(be, &par, &wt, &input, &mut out, 0, h, accumulate, &mut scratch).unwrap();
                    let same = got.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits());
                    assert!(same, "{} {cin}->{cout} {h}x{w} acc {accumulate} tasks {tasks}", be.name());
                }
            }
        }
        // Too little scratch is an error on the SIMD paths.
        for be in simd_paths() {
            let mut got = base.clone();
            let mut short = vec![0.0; scratch_len(cin, cout, 1) - 1];
            let mut out = SlabMut::full(&mut got, cout, h, w).unwrap();
            assert!(conv1x1_rows_with(be, &Reversed(1), &wt, &input, &mut out, 0, h, false, &mut short).is_err());
        }
    }
}

#[test]
fn conv7x7_stem_simd_equals_scalar_for_any_task_count() {
    use matchgs_core::kernels::activation::Act;
    use matchgs_core::kernels::conv7x7::conv7x7_s2;
    let mut r = Rng(42);
    for &(cout, h, w) in &[(1usize, 2usize, 2usize), (5, 8, 10), (8, 9, 131), (6, 16, 200), (3, 6, 258)] {
        let x: Vec<f32> = r.vec(h * w).iter().map(|v| v.abs()).collect();
        let wt = r.vec(cout * 49);
        let b = r.vec(cout);
        let n = cout * (h / 2) * (w / 2);
        for act in [Act::Relu, Act::None] {
            let mut want = vec![0.0; n];
            conv7x7_s2(Kernels::SCALAR, &Sequential, &wt, &b, cout, &x, h, w, act, &mut want).unwrap();
            for be in simd_paths() {
                let mut first: Option<Vec<f32>> = None;
                for tasks in [1usize, 2, 3] {
                    let mut got = vec![f32::NAN; n];
                    conv7x7_s2(be, &Reversed(tasks), &wt, &b, cout, &x, h, w, act, &mut got).unwrap();
                    let e = rel_err(&got, &want);
                    assert!(e <= TOL, "{} {cout} {h}x{w}: {e:e}", be.name());
                    match &first {
                        None => first = Some(got),
                        Some(f) => assert!(f.iter().zip(&got).all(|(a, b)| a.to_bits() == b.to_bits())),
                    }
                }
            }
        }
    }
}

#[test]
fn linear_simd_equals_scalar_and_rows_are_independent() {
    let mut r = Rng(15);
    for (t, &(m, k, n)) in
        [(7, 37, 70), (1, 1, 1), (5, 16, 6), (33, 256, 47), (4, 17, 13), (64, 512, 96), (3, 9, 25), (13, 100, 7)]
            .iter()
            .enumerate()
    {
        let x = r.vec(m * k);
        let w = r.vec(n * k);
        let b = r.vec(n);
        let bias = if t % 2 == 0 { Some(&b[..]) } else { None };
        let act = ACTS[t % 3];
        let ldy = n + t % 3;
        let mut want = vec![0.0; m * ldy];
        linear(Kernels::SCALAR, &x, m, k, &w, n, bias, act, &mut want, ldy).unwrap();
        for be in simd_paths() {
            let mut got = vec![0.0; m * ldy];
            linear(be, &x, m, k, &w, n, bias, act, &mut got, ldy).unwrap();
            let e = rel_err(&got, &want);
            assert!(e <= TOL, "{} {m}x{k}x{n}: {e:e}", be.name());
            // Any row computed alone, or any block of rows, gives the same bits (the tiled coarse
            // matching recomputes blocks and single rows and compares them exactly).
            for i in [0, m / 2, m - 1] {
                let mut one = vec![0.0; ldy];
                linear(be, &x[i * k..(i + 1) * k], 1, k, &w, n, bias, act, &mut one, ldy).unwrap();
                assert_eq!(&one[..n], &got[i * ldy..i * ldy + n], "{} row {i}", be.name());
            }
            if m > 2 {
                let mut blk = vec![0.0; 2 * ldy];
                linear(be, &x[k..3 * k], 2, k, &w, n, bias, act, &mut blk, ldy).unwrap();
                assert_eq!(&blk[..], &got[ldy..3 * ldy], "{} rows 1..3", be.name());
            }
        }
    }
}

#[test]
fn packed_linear_simd_equals_scalar_and_rows_are_independent() {
    let mut r = Rng(17);
    for (t, &(m, k, n)) in
        [(7, 37, 70), (1, 1, 1), (5, 16, 6), (33, 256, 47), (64, 512, 96), (3, 9, 25), (65, 100, 13), (300, 24, 31)]
            .iter()
            .enumerate()
    {
        let x = r.vec(m * k);
        let w = r.vec(n * k);
        let b = r.vec(n);
        let bias = if t % 2 == 1 { Some(&b[..]) } else { None };
        let act = ACTS[t % 3];
        let ldy = n + t % 2;
        let mut want = vec![0.0; m * ldy];
        linear(Kernels::SCALAR, &x, m, k, &w, n, bias, act, &mut want, ldy).unwrap();
        let mut scratch = vec![f32::NAN; gemm_scratch_len(m, k)];
        for be in simd_paths() {
            let mut got = vec![0.0; m * ldy];
            linear_with(be, &x, m, k, &w, n, bias, act, &mut got, ldy, &mut scratch).unwrap();
            let e = rel_err(&got, &want);
            assert!(e <= TOL, "{} packed {m}x{k}x{n}: {e:e}", be.name());
            for i in [0, m / 2, m - 1] {
                let mut one = vec![0.0; ldy];
                linear_with(be, &x[i * k..(i + 1) * k], 1, k, &w, n, bias, act, &mut one, ldy, &mut scratch).unwrap();
                assert_eq!(&one[..n], &got[i * ldy..i * ldy + n], "{} packed row {i}", be.name());
            }
            let short = gemm_scratch_len(m, k) - 1;
            assert!(linear_with(be, &x, m, k, &w, n, bias, act, &mut got, ldy, &mut scratch[..short]).is_err());
        }
        // Prepacked weights give the same bits as linear_with on every path, scalar included.
        for be in [Kernels::SCALAR].into_iter().chain(simd_paths()) {
            let mut want = vec![0.0; m * ldy];
            linear_with(be, &x, m, k, &w, n, bias, act, &mut want, ldy, &mut scratch).unwrap();
            let mut wp = vec![f32::NAN; packed_weights_len(n, k)];
            pack_weights(be, &w, n, k, &mut wp).unwrap();
            let mut got = vec![0.0; m * ldy];
            linear_prepacked(be, &x, m, k, &wp, n, bias, act, &mut got, ldy, &mut scratch).unwrap();
            assert!(
                got.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()),
                "{} prepacked {m}x{k}x{n} differs from linear_with",
                be.name()
            );
            assert!(pack_weights(be, &w, n, k, &mut wp[..n * k - 1]).is_err(), "{} short packing output", be.name());
        }
    }
}

#[test]
fn forcing_paths_never_faults() {
    for be in Backend::ALL {
        // An unsupported path resolves to a supported one; force() says so with an error value.
        assert!(be.resolve().is_supported());
        assert_eq!(be.force().is_ok(), be.is_supported());
        assert_eq!(Backend::from_name(be.name()), Some(be));
        // The token resolves once, to a supported backend; the plain-AVX2 integer knob keeps it.
        let k = Kernels::new(be);
        assert_eq!(k.backend(), be.resolve());
        assert!(k.backend().is_supported());
        assert_eq!(k.with_plain_avx2_int8().backend(), k.backend());
        assert_eq!(k.with_plain_avx2_int8().has_int8(), k.has_int8() || k.backend() == Backend::Avx2Fma);
        let x = [1.0f32, 2.0, 3.0];
        let w = [0.5f32, 0.25, 0.125];
        let mut y = [0.0f32];
        linear(Kernels::new(be), &x, 1, 3, &w, 1, None, Act::None, &mut y, 1).unwrap();
        assert_eq!(y[0], 1.375);
    }
    assert_eq!(Backend::from_name(" AVX512 "), Some(Backend::Avx512));
    assert_eq!(Backend::from_name("sse"), None);
    assert!(Backend::best().is_supported());
}

fn ulp_diff(a: f32, b: f32) -> u32 {
    if a == b || (a.is_nan() && b.is_nan()) {
        return 0;
    }
    let (ia, ib) = (a.to_bits() as i32, b.to_bits() as i32);
    if (ia < 0) != (ib < 0) {
        return u32::MAX;
    }
    (ia - ib).unsigned_abs()
}

#[test]
fn vector_exp_is_exp_poly_and_within_2_ulp_of_libm() {
    use matchgs_core::kernels::softmax::{exp_inplace, exp_poly};
    let mut xs: Vec<f32> = (0..200_001).map(|i| -100.0 + i as f32 * 0.001).collect();
    xs.extend([0.0, -0.0, 88.29, 88.5, 88.72, 89.0, 1e9, f32::INFINITY, f32::NEG_INFINITY, f32::NAN, -87.33, -87.34]);
    xs.extend((0..1000).map(|i| -1e-3 * i as f32 * 1e-4));
    let mut worst = 0;
    for &x in &xs {
        let p = exp_poly(x);
        let l = libm::expf(x);
        if (-87.33..=88.72).contains(&x) || x.is_nan() || x > 88.72 {
            let d = ulp_diff(p, l);
            assert!(d <= 2, "exp_poly({x}) = {p}, libm {l}: {d} ulp");
            worst = worst.max(d);
        } else {
            assert!(p == 0.0 && l < 1.2e-38, "below the range: exp_poly({x}) = {p}, libm {l}");
        }
    }
    eprintln!("exp_poly: worst {worst} ulp against libm::expf");
    for be in simd_paths() {
        for len in [1usize, 3, 16, 17, 100] {
            for chunk in xs.chunks(len).step_by(7).take(4000) {
                let mut v = chunk.to_vec();
                exp_inplace(be, &mut v);
                for (&x, &got) in chunk.iter().zip(&v) {
                    let want = exp_poly(x);
                    assert!(
                        got.to_bits() == want.to_bits() || (got.is_nan() && want.is_nan()),
                        "{} exp({x}) = {got}, exp_poly {want}",
                        be.name()
                    );
                }
            }
        }
    }
}

#[test]
fn elu_plus_one_simd_matches_the_scalar_twin() {
    use matchgs_core::kernels::softmax::elu_plus_one;
    let mut xs: Vec<f32> = (0..40_001).map(|i| -20.0 + i as f32 * 0.001).collect();
    xs.extend([0.0, -0.0, 1e-8, -1e-8, -87.0, -90.0, -1e9, 1e9, f32::INFINITY, f32::NEG_INFINITY, f32::NAN]);
    let mut want = xs.clone();
    elu_plus_one(Kernels::SCALAR, &mut want);
    for be in simd_paths() {
        for len in [1usize, 7, 8, 16, 33, 256] {
            for (chunk, w) in xs.chunks(len).zip(want.chunks(len)).step_by(3) {
                let mut v = chunk.to_vec();
                elu_plus_one(be, &mut v);
                for ((&x, &got), &w) in chunk.iter().zip(&v).zip(w) {
                    // The scalar `expm1(x) + 1` rounds at the scale of 1 (0 below x = -17), the
                    // vector `e^x` does not: within 4 ulp, or one ulp of 1.0 apart.
                    let ok = (got.is_nan() && w.is_nan()) || ulp_diff(got, w) <= 4 || (got - w).abs() <= f32::EPSILON;
                    assert!(ok, "{} elu({x}) + 1 = {got}, scalar {w}", be.name());
                }
            }
        }
    }
}

#[test]
fn softmax_rows_simd_equal_scalar() {
    use matchgs_core::kernels::softmax::{add_exp_cols, dual_softmax_row, max, max_into, sum_exp};
    let mut r = Rng(16);
    for n in [1usize, 5, 16, 31, 33, 100, 4801] {
        let row: Vec<f32> = r.vec(n).iter().map(|v| v * 40.0).collect();
        let shift: Vec<f32> = r.vec(n).iter().map(|v| v * 40.0 + 40.0).collect();
        let base: Vec<f32> = r.vec(n).iter().map(|v| v.abs() + 0.5).collect();
        let m = max(&row);
        let want_sum = sum_exp(Kernels::SCALAR, &row, m);
        let mut want_acc = base.clone();
        add_exp_cols(Kernels::SCALAR, &mut want_acc, &row, &shift).unwrap();
        let mut want_conf = row.clone();
        dual_softmax_row(Kernels::SCALAR, &mut want_conf, m, 1.0 / want_sum, &shift, &base).unwrap();
        let mut with_nan = row.clone();
        with_nan[n / 2] = f32::NAN;
        let mut want_max = shift.clone();
        want_max[n - 1] = f32::NAN;
        let mut wm = want_max.clone();
        max_into(Kernels::SCALAR, &mut wm, &with_nan).unwrap();
        for be in simd_paths() {
            let s = sum_exp(be, &row, m);
            assert!(((s - want_sum) / want_sum).abs() <= 1e-5_f32, "{} sum_exp n {n}: {s} vs {want_sum}", be.name());
            let mut acc = base.clone();
            add_exp_cols(be, &mut acc, &row, &shift).unwrap();
            assert!(rel_err(&acc, &want_acc) <= TOL, "{} add_exp_cols n {n}", be.name());
            let mut conf = row.clone();
            dual_softmax_row(be, &mut conf, m, 1.0 / want_sum, &shift, &base).unwrap();
            assert!(rel_err(&conf, &want_conf) <= TOL, "{} dual softmax n {n}", be.name());
            // Any part of a row reproduces the same values (coarse matching recomputes rows).
            let mut part = row[n / 3..].to_vec();
            dual_softmax_row(be, &mut part, m, 1.0 / want_sum, &shift[n / 3..], &base[n / 3..]).unwrap();
            assert_eq!(&part[..], &conf[n / 3..], "{} dual softmax of a suffix", be.name());
            // The running maximum is exact, NaN handling included.
            let mut got = want_max.clone();
            max_into(be, &mut got, &with_nan).unwrap();
            assert_eq!(format!("{got:?}"), format!("{wm:?}"), "{} max_into n {n}", be.name());
        }
    }
}

#[test]
fn row_max_simd_equals_scalar_nan_handling_included() {
    use matchgs_core::kernels::softmax::row_max;
    let mut r = Rng(19);
    for n in [0usize, 1, 7, 16, 17, 33, 100, 4801] {
        let row = r.vec(n);
        let mut nan_in_body = row.clone();
        let mut nan_in_tail = row.clone();
        if n > 0 {
            nan_in_body[0] = f32::NAN;
            nan_in_tail[n - 1] = f32::NAN;
        }
        let all_nan = vec![f32::NAN; n];
        for x in [&row, &nan_in_body, &nan_in_tail, &all_nan] {
            for nan in [false, true] {
                let want = row_max(Kernels::SCALAR, x, nan);
                for be in simd_paths() {
                    let got = row_max(be, x, nan);
                    assert_eq!(got.to_bits(), want.to_bits(), "{} n {n} nan {nan}: {got} vs {want}", be.name());
                }
            }
        }
    }
}

#[test]
fn dual_softmax_above_is_exact_or_zero_and_exact_above_the_threshold() {
    use matchgs_core::coarse_matching::floor;
    use matchgs_core::kernels::softmax::{dual_softmax_row, dual_softmax_row_above, max, sum_exp};
    let mut r = Rng(17);
    for n in [1usize, 7, 16, 33, 100, 4801] {
        // Peaked rows (a few large logits), as trained similarities are.
        let row: Vec<f32> =
            r.vec(n).iter().enumerate().map(|(j, v)| v * 30.0 + if j % 37 == 5 { 60.0 } else { 0.0 }).collect();
        let cmax: Vec<f32> = row.iter().map(|v| v.max(0.0) + 1.0).collect();
        let csum: Vec<f32> = r.vec(n).iter().map(|v| 1.0 + v.abs() * 3.0).collect();
        let m = max(&row);
        for be in [Kernels::SCALAR].into_iter().chain(simd_paths()) {
            let inv = 1.0 / sum_exp(be, &row, m);
            let mut full = row.clone();
            dual_softmax_row(be, &mut full, m, inv, &cmax, &csum).unwrap();
            for thr in [0.0f32, 1e-4, 0.2] {
                let cfloor: Vec<f32> = cmax.iter().zip(&csum).map(|(&a, &b)| floor(a, b, thr)).collect();
                let rfloor = floor(m, 1.0 / inv, thr);
                let mut got = row.clone();
                dual_softmax_row_above(be, &mut got, m, inv, &cmax, &csum, &cfloor, rfloor).unwrap();
                let mut skipped = 0;
                for j in 0..n {
                    let exact = got[j].to_bits() == full[j].to_bits();
                    assert!(exact || got[j] == 0.0, "{} n {n} thr {thr} j {j}: {} vs {}", be.name(), got[j], full[j]);
                    if full[j] > thr || (row[j] >= cfloor[j] && row[j] >= rfloor) {
                        assert!(exact, "{} n {n} thr {thr} j {j}: above the floor or the threshold", be.name());
                    }
                    skipped += !exact as usize;
                }
                if thr == 0.0 {
                    assert_eq!(skipped, 0, "a zero threshold skips nothing");
                } else if n >= 100 {
                    let want = if thr >= 0.2 { n / 2 } else { 0 };
                    assert!(skipped > want, "{} n {n} thr {thr}: only {skipped} skipped", be.name());
                }
            }
        }
    }
}

#[test]
fn bilinear_rows_simd_equal_scalar_bit_for_bit() {
    use matchgs_core::kernels::upsample::row_nested;
    let mut r = Rng(18);
    for iw in [1usize, 2, 3, 4, 5, 8, 15, 16, 17, 18, 31, 33, 40, 80, 160, 161] {
        for factor in [2usize, 4] {
            let (a, b) = (r.vec(iw), r.vec(iw));
            let (h0, h1) = (0.25f32, 0.75f32);
            let mut want = vec![0.0; iw * factor];
            row_nested(Kernels::SCALAR, &a, &b, h0, h1, factor, &mut want).unwrap();
            for be in simd_paths() {
                let mut got = vec![f32::NAN; iw * factor];
                row_nested(be, &a, &b, h0, h1, factor, &mut got).unwrap();
                assert_eq!(got, want, "{} iw {iw} x{factor}", be.name());
            }
        }
    }
}

#[test]
fn layernorm_and_softmax_simd_equal_scalar() {
    use matchgs_core::kernels::layernorm::layernorm;
    use matchgs_core::kernels::softmax::softmax_inplace;
    let mut r = Rng(19);
    for d in [1usize, 3, 8, 17, 48, 256, 300] {
        let rows = 5;
        let x: Vec<f32> = r.vec(rows * d).iter().map(|v| v * 3.0 + 0.7).collect();
        let (g, b) = (r.vec(d), r.vec(d));
        let mut want = x.clone();
        layernorm(Kernels::SCALAR, &mut want, d, &g, &b).unwrap();
        let mut want_sm = x.clone();
        for row in want_sm.chunks_mut(d) {
            softmax_inplace(Kernels::SCALAR, row);
        }
        for be in simd_paths() {
            let mut got = x.clone();
            layernorm(be, &mut got, d, &g, &b).unwrap();
            let e = rel_err(&got, &want);
            assert!(e <= TOL, "{} layernorm d {d}: {e:e}", be.name());
            let mut sm = x.clone();
            for row in sm.chunks_mut(d) {
                softmax_inplace(be, row);
            }
            let e = rel_err(&sm, &want_sm);
            assert!(e <= TOL, "{} softmax d {d}: {e:e}", be.name());
        }
    }
}

#[test]
fn maxpool_and_aggregation_simd_equal_scalar_bit_for_bit() {
    use matchgs_core::kernels::depthwise::aggregate;
    use matchgs_core::kernels::maxpool::maxpool;
    let mut r = Rng(20);
    for &(h, w, c, a) in &[(8, 12, 48, 4), (4, 4, 5, 2), (6, 9, 33, 3), (16, 8, 256, 4), (2, 2, 1, 1)] {
        let mut x = r.vec(h * w * c);
        x[c / 2] = f32::NAN;
        let wt = r.vec(c * a * a);
        let n = (h / a) * (w / a) * c;
        let (mut want_p, mut want_a) = (vec![0.0; n], vec![0.0; n]);
        maxpool(Kernels::SCALAR, &x, h, w, c, a, &mut want_p).unwrap();
        aggregate(Kernels::SCALAR, &x, h, w, c, &wt, a, &mut want_a).unwrap();
        for be in simd_paths() {
            let (mut got_p, mut got_a) = (vec![0.0; n], vec![0.0; n]);
            maxpool(be, &x, h, w, c, a, &mut got_p).unwrap();
            aggregate(be, &x, h, w, c, &wt, a, &mut got_a).unwrap();
            assert_eq!(format!("{got_p:?}"), format!("{want_p:?}"), "{} maxpool {h}x{w}x{c} a{a}", be.name());
            assert_eq!(format!("{got_a:?}"), format!("{want_a:?}"), "{} aggregate {h}x{w}x{c} a{a}", be.name());
        }
    }
}
