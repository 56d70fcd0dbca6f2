//! Winograd F(4x4, 3x3) (`Algo::Winograd4`) on every SIMD path this CPU supports: against the
//! scalar reference (odd channel counts, widths that are not multiples of 4 or of the lanes,
//! 1-row and tiny maps, bias and every activation), bit-identical for any task count, task order
//! and row ranges, row windows of the input (tile rows the slab lacks fall back, never read
//! outside it), scratch errors, and the scalar backend / stride 2 falling back as documented.
//! Tolerance: max |simd - scalar| / max |scalar| <= 2e-5 ([`TOL`]).

use matchgs_core::kernels::activation::Act;
use matchgs_core::kernels::conv3x3::{conv3x3_rows, conv3x3_rows_algo, scratch_len, scratch_len_algo, Algo, Conv3x3};
use matchgs_core::kernels::{Backend, Kernels};
use matchgs_core::tensor::{Slab, SlabMut};
use matchgs_core::{Parallel, Sequential};

mod common;
use common::{Reversed, Rng, Threads};

/// F(4x4) rounds worse than the other kernels (about 8e-6 at 196-256 channels, against 2e-6
/// for the direct kernel): twice that leaves a margin for other backends and data.
const TOL: f64 = 2e-5;

/// The SIMD paths this CPU runs (each is tested), after reporting the others.
fn simd_paths() -> Vec<Kernels> {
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

/// (max |got - want|, that over max |want|).
fn errs(got: &[f32], want: &[f32]) -> (f64, f64) {
    assert_eq!(got.len(), want.len());
    assert!(got.iter().all(|v| v.is_finite()), "non-finite output");
    let max_ref = want.iter().fold(0.0f64, |m, &v| m.max(v.abs() as f64));
    let max_err = got.iter().zip(want).fold(0.0f64, |m, (&a, &b)| m.max((a as f64 - b as f64).abs()));
    (max_err, max_err / max_ref.max(1e-30))
}

const ACTS: [Act; 3] = [Act::None, Act::Relu, Act::LeakyRelu(0.01)];

struct Case {
    x: Vec<f32>,
    wt: Vec<f32>,
    b: Vec<f32>,
    cin: usize,
    cout: usize,
    h: usize,
    w: usize,
}

impl Case {
    fn new(r: &mut Rng, cin: usize, cout: usize, h: usize, w: usize) -> Case {
        let scale = 1.0 / ((9 * cin) as f32).sqrt();
        let wt = r.vec(cout * cin * 9).into_iter().map(|v| v * scale).collect();
        Case { x: r.vec(cin * h * w), wt, b: r.vec(cout), cin, cout, h, w }
    }
    fn conv(&self, bias: bool, stride: usize) -> Conv3x3<'_> {
        Conv3x3 { weight: &self.wt, bias: bias.then_some(&self.b[..]), cin: self.cin, cout: self.cout, stride }
    }
    fn scalar(&self, conv: &Conv3x3, act: Act) -> Vec<f32> {
        let (oh, ow) = (conv.out_size(self.h), conv.out_size(self.w));
        let input = Slab::full(&self.x, self.cin, self.h, self.w).unwrap();
        let mut want = vec![0.0; self.cout * oh * ow];
        conv3x3_rows(conv, &input, &mut SlabMut::full(&mut want, self.cout, oh, ow).unwrap(), act, 0, oh).unwrap();
        want
    }
    /// Rows `ranges` (each `[a, b)`) of the whole-map convolution with `be`, `algo`, `par`.
    fn run(
        &self,
        be: Kernels,
        algo: Algo,
        par: &dyn Parallel,
        conv: &Conv3x3,
        act: Act,
        ranges: &[(usize, usize)],
    ) -> Vec<f32> {
        let (oh, ow) = (conv.out_size(self.h), conv.out_size(self.w));
        let input = Slab::full(&self.x, self.cin, self.h, self.w).unwrap();
        let mut scratch = vec![f32::NAN; scratch_len_algo(algo, self.cin, self.cout, self.w, conv.stride, par.tasks())];
        let mut got = vec![f32::NAN; self.cout * oh * ow];
        let mut out = SlabMut::full(&mut got, self.cout, oh, ow).unwrap();
        for &(a, b) in ranges {
            conv3x3_rows_algo(be, algo, par, conv, &input, &mut out, act, a, b, &mut scratch).unwrap();
        }
        got
    }
}

const SHAPES: &[(usize, usize, usize, usize)] = &[
    (1, 3, 1, 1),
    (2, 3, 1, 5),
    (9, 11, 1, 37),
    (7, 5, 2, 3),
    (3, 4, 7, 9),
    (10, 6, 6, 6),
    (5, 17, 9, 33),
    (6, 7, 12, 70),
    (16, 16, 5, 16),
    (12, 12, 17, 15),
    (3, 1, 4, 95),
    (24, 40, 5, 81),
    (33, 12, 13, 161),
    (64, 64, 9, 40),
    (128, 96, 6, 80),
    (128, 64, 5, 31),
    (256, 256, 3, 20),
];

#[test]
fn winograd4_matches_scalar() {
    let mut r = Rng(41);
    for (n, &(cin, cout, h, w)) in SHAPES.iter().enumerate() {
        let case = Case::new(&mut r, cin, cout, h, w);
        for (k, &act) in ACTS.iter().enumerate() {
            let conv = case.conv((n + k) % 2 == 0, 1);
            let want = case.scalar(&conv, act);
            for be in simd_paths() {
                let got = case.run(be, Algo::Winograd4, &Sequential, &conv, act, &[(0, h)]);
                let (abs, rel) = errs(&got, &want);
                assert!(rel <= TOL, "{} {cin}->{cout} {h}x{w} {act:?}: abs {abs:e} rel {rel:e}", be.name());
            }
        }
    }
}

#[test]
fn winograd4_bits_do_not_depend_on_tasks_or_row_ranges() {
    let mut r = Rng(42);
    for &(cin, cout, h, w) in &[(5, 17, 9, 33), (12, 12, 17, 15), (24, 40, 23, 81), (64, 64, 10, 40), (9, 11, 1, 37)] {
        let case = Case::new(&mut r, cin, cout, h, w);
        let conv = case.conv(true, 1);
        let act = Act::LeakyRelu(0.1);
        for be in simd_paths() {
            let whole = case.run(be, Algo::Winograd4, &Sequential, &conv, act, &[(0, h)]);
            for tasks in [2, 3, 5, 64] {
                let got = case.run(be, Algo::Winograd4, &Reversed(tasks), &conv, act, &[(0, h)]);
                assert_eq!(got, whole, "{} {cin}->{cout} {h}x{w}: {tasks} tasks", be.name());
            }
            for threads in [2, 3] {
                let got = case.run(be, Algo::Winograd4, &Threads(threads), &conv, act, &[(0, h)]);
                assert_eq!(got, whole, "{} {cin}->{cout} {h}x{w}: {threads} threads", be.name());
            }
            for step in [1, 2, 3, 5, 7] {
                let ranges: Vec<_> = (0..h).step_by(step).map(|a| (a, (a + step).min(h))).collect();
                let got = case.run(be, Algo::Winograd4, &Sequential, &conv, act, &ranges);
                assert_eq!(got, whole, "{} {cin}->{cout} {h}x{w}: ranges of {step}", be.name());
                let got = case.run(be, Algo::Winograd4, &Reversed(3), &conv, act, &ranges);
                assert_eq!(got, whole, "{} {cin}->{cout} {h}x{w}: ranges of {step}, 3 tasks", be.name());
            }
        }
    }
}

/// Output rows `[a, b)` from an input slab holding rows `[lo, hi)` only.
fn window(case: &Case, be: Kernels, conv: &Conv3x3, lo: usize, hi: usize, a: usize, b: usize) -> Result<Vec<f32>, ()> {
    let (c, h, w) = (case.cin, case.h, case.w);
    let mut slab = vec![0.0; c * (hi - lo) * w];
    for ch in 0..c {
        for y in lo..hi {
            slab[(ch * (hi - lo) + y - lo) * w..(ch * (hi - lo) + y - lo + 1) * w]
                .copy_from_slice(&case.x[(ch * h + y) * w..(ch * h + y + 1) * w]);
        }
    }
    let input = Slab::rows(&slab, c, h, w, lo, hi - lo).unwrap();
    let mut scratch = vec![f32::NAN; scratch_len_algo(Algo::Winograd4, c, case.cout, w, 1, 1)];
    let mut o = vec![f32::NAN; case.cout * (b - a) * w];
    let mut out = SlabMut::rows(&mut o, case.cout, h, w, a, b - a).unwrap();
    conv3x3_rows_algo(be, Algo::Winograd4, &Sequential, conv, &input, &mut out, Act::None, a, b, &mut scratch)
        .map_err(|_| ())?;
    Ok(o)
}

fn rows_of(full: &[f32], cout: usize, h: usize, w: usize, a: usize, b: usize) -> Vec<f32> {
    (0..cout).flat_map(|ch| full[(ch * h + a) * w..(ch * h + b) * w].iter().copied()).collect()
}

#[test]
fn winograd4_row_windows_fall_back_or_fail_and_scratch_errors() {
    let mut r = Rng(43);
    let case = Case::new(&mut r, 20, 13, 19, 37);
    let (cout, h, w) = (case.cout, case.h, case.w);
    let conv = case.conv(true, 1);
    let want = case.scalar(&conv, Act::None);
    for be in simd_paths() {
        let whole = case.run(be, Algo::Winograd4, &Sequential, &conv, Act::None, &[(0, h)]);
        for &(a, b) in &[(0usize, 4usize), (4, 12), (5, 10), (3, 6), (17, 19), (6, 7), (0, 19)] {
            // The slab holds every row of the tiles of [a, b): the whole-map bits.
            let (lo, hi) = ((4 * (a / 4)).saturating_sub(1), (4 * b.div_ceil(4) + 1).min(h));
            let got = window(&case, be, &conv, lo, hi, a, b).unwrap();
            assert_eq!(got, rows_of(&whole, cout, h, w, a, b), "{} rows [{a}, {b}) tiles held", be.name());
            // Only the rows [a, b) reads: correct (tiles the slab lacks fall back).
            let (lo, hi) = conv.input_rows(a, b, h);
            let got = window(&case, be, &conv, lo, hi, a, b).unwrap();
            let (abs, rel) = errs(&got, &rows_of(&want, cout, h, w, a, b));
            assert!(rel <= TOL, "{} rows [{a}, {b}) from [{lo}, {hi}): abs {abs:e} rel {rel:e}", be.name());
            // A row fewer than [a, b) reads: an error.
            if hi - lo > 1 && lo > 0 {
                assert!(window(&case, be, &conv, lo + 1, hi, a, b).is_err());
            }
            if hi < h {
                assert!(window(&case, be, &conv, lo, hi - 1, a, b).is_err());
            }
        }
        // Short scratch is an error, not a panic.
        let input = Slab::full(&case.x, case.cin, h, w).unwrap();
        let mut o = vec![0.0; cout * h * w];
        let mut out = SlabMut::full(&mut o, cout, h, w).unwrap();
        for len in [0, 8, scratch_len_algo(Algo::Winograd4, case.cin, cout, w, 1, 1) / 2] {
            let mut short = vec![0.0; len];
            let res = conv3x3_rows_algo(
                be,
                Algo::Winograd4,
                &Sequential,
                &conv,
                &input,
                &mut out,
                Act::None,
                0,
                h,
                &mut short,
            );
            assert!(res.is_err(), "{} scratch of {len}", be.name());
        }
    }
    // Winograd4 needs at least the other algorithms' scratch.
    for &(ci, co, w, s) in &[(1, 1, 1, 1), (196, 196, 320, 1), (128, 128, 80, 1), (64, 128, 40, 2)] {
        assert!(scratch_len_algo(Algo::Winograd4, ci, co, w, s, 2) >= scratch_len(ci, co, w, s, 2));
        assert_eq!(scratch_len_algo(Algo::Auto, ci, co, w, s, 2), scratch_len(ci, co, w, s, 2));
    }
}

#[test]
fn winograd4_scalar_backend_and_stride_2_fall_back() {
    let mut r = Rng(44);
    let case = Case::new(&mut r, 17, 9, 11, 23);
    for stride in [1, 2] {
        let conv = case.conv(true, stride);
        let want = case.scalar(&conv, Act::Relu);
        let oh = conv.out_size(case.h);
        let got = case.run(Kernels::SCALAR, Algo::Winograd4, &Sequential, &conv, Act::Relu, &[(0, oh)]);
        assert_eq!(got, want, "scalar backend, stride {stride}");
        if stride == 2 {
            for be in simd_paths() {
                let direct = case.run(be, Algo::Direct, &Sequential, &conv, Act::Relu, &[(0, oh)]);
                let got = case.run(be, Algo::Winograd4, &Sequential, &conv, Act::Relu, &[(0, oh)]);
                assert_eq!(got, direct, "{} stride 2 runs the direct kernel", be.name());
            }
        }
    }
}

/// The error of F(4x4) on LoFTR-sized layers (196 channels as asked for; 128 and 256 too), next
/// to F(2x2) and the direct kernel, against the scalar kernel and an f64 reference.
#[test]
fn winograd4_error_report_196_channels() {
    let mut r = Rng(45);
    for &(cin, cout, h, w) in &[(196, 196, 16, 40), (128, 128, 16, 40), (256, 256, 12, 40)] {
        let case = Case::new(&mut r, cin, cout, h, w);
        let conv = case.conv(true, 1);
        let want = case.scalar(&conv, Act::None);
        let exact = reference_f64(&case, &conv);
        let max_ref = want.iter().fold(0.0f32, |m, &v| m.max(v.abs()));
        let (abs, rel) = errs_f64(&want, &exact);
        eprintln!(
            "scalar f32 {cin}->{cout} {h}x{w} vs f64: max abs err {abs:.3e}, rel {rel:.3e} (max |ref| {max_ref:.2})"
        );
        for be in simd_paths() {
            let mut bits = Vec::new();
            for algo in [Algo::Direct, Algo::Winograd, Algo::Winograd4] {
                let got = case.run(be, algo, &Sequential, &conv, Act::None, &[(0, h)]);
                let (abs, rel) = errs(&got, &want);
                let (abs64, rel64) = errs_f64(&got, &exact);
                eprintln!(
                    "{} {algo:?} {cin}->{cout} {h}x{w}: vs scalar max abs err {abs:.3e}, rel {rel:.3e}; \
                     vs f64 max abs err {abs64:.3e}, rel {rel64:.3e}",
                    be.name()
                );
                assert!(rel <= TOL, "{} {algo:?}: rel err {rel:e}", be.name());
                bits.push(got);
            }
            assert_ne!(bits[1], bits[2], "{}: Winograd4 gave F(2x2)'s bits", be.name());
        }
    }
}

/// The stride-1 convolution of `case` in f64.
fn reference_f64(case: &Case, conv: &Conv3x3) -> Vec<f64> {
    let (cin, h, w) = (case.cin, case.h, case.w);
    let mut out = vec![0.0f64; case.cout * h * w];
    for co in 0..case.cout {
        for y in 0..h {
            for x in 0..w {
                let mut v = conv.bias.map_or(0.0, |b| b[co] as f64);
                for ci in 0..cin {
                    for ky in 0..3 {
                        for kx in 0..3 {
                            let (iy, ix) = ((y + ky) as isize - 1, (x + kx) as isize - 1);
                            if iy < 0 || ix < 0 || iy as usize >= h || ix as usize >= w {
                                continue;
                            }
                            let wv = case.wt[((co * cin + ci) * 3 + ky) * 3 + kx] as f64;
                            v += wv * case.x[(ci * h + iy as usize) * w + ix as usize] as f64;
                        }
                    }
                }
                out[(co * h + y) * w + x] = v;
            }
        }
    }
    out
}

/// (max |got - want|, that over max |want|) against an f64 result.
fn errs_f64(got: &[f32], want: &[f64]) -> (f64, f64) {
    let max_ref = want.iter().fold(0.0f64, |m, &v| m.max(v.abs()));
    let max_err = got.iter().zip(want).fold(0.0f64, |m, (&a, &b)| m.max((a as f64 - b).abs()));
    (max_err, max_err / max_ref.max(1e-30))
}
