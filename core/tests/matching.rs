//! Coarse and fine matching against direct, materialising implementations of the reference
//! semantics.
#![allow(clippy::needless_range_loop)]

use matchgs_core::coarse_matching::{
    cols_len, find_matches, groups_len, row_ids_len, rows_len, task_len, MatchSetup, Scratch, SimInputs,
};
use matchgs_core::fine_matching::{refine, stats_len, FineInputs, FineScratch};
use matchgs_core::kernels::activation::Act;
use matchgs_core::kernels::gemm::linear;
use matchgs_core::kernels::upsample::{pixel_nested, taps};
use matchgs_core::kernels::Kernels;
use matchgs_core::workspace::ImageDims;
use matchgs_core::{CoarseMatch, Inspector, MatchMode};
use matchgs_core::{Parallel, Sequential};

mod common;
use common::Reversed;

const BE: Kernels = Kernels::SCALAR;

struct Rng(u64);
impl Rng {
    fn f(&mut self) -> f32 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
    /// Values on a coarse lattice, so that many similarities tie exactly.
    fn coarse(&mut self) -> f32 {
        (self.f() * 2.0).round() / 4.0
    }
}

#[derive(Default)]
struct ConfRows(Vec<f32>);
impl Inspector for ConfRows {
    fn wants_conf_matrix(&self) -> bool {
        true
    }
    fn conf_rows(&mut self, first: usize, rows: &[f32], l1: usize) {
        assert_eq!(first * l1, self.0.len(), "rows arrive in order");
        self.0.extend_from_slice(rows);
    }
}

/// The reference: materialise S, conf, mask; MNN with exact equality; first index per row.
fn reference(s: &SimInputs, setup: &MatchSetup) -> (Vec<CoarseMatch>, Vec<f32>) {
    let (l0, l1) = (s.l0, s.l1);
    let mut sim = vec![0.0f32; l0 * l1];
    linear(BE, s.f0, l0, s.c, s.f1, l1, None, Act::None, &mut sim, l1).unwrap();
    if let Some((q0, q1, qd, lam2)) = s.q {
        let mut qs = vec![0.0f32; l0 * l1];
        linear(BE, q0, l0, qd, q1, l1, None, Act::None, &mut qs, l1).unwrap();
        for (v, q) in sim.iter_mut().zip(&qs) {
            *v = (*v + lam2 * q) / s.temperature;
        }
    } else {
        sim.iter_mut().for_each(|v| *v /= s.temperature);
    }
    let conf: Vec<f32> = match setup.mode {
        MatchMode::Opt => sim.clone(),
        MatchMode::Full => {
            let mut cmax = vec![f32::NEG_INFINITY; l1];
            let mut csum = vec![0.0f32; l1];
            for i in 0..l0 {
                for j in 0..l1 {
                    cmax[j] = cmax[j].max(sim[i * l1 + j]);
                }
            }
            for i in 0..l0 {
                for j in 0..l1 {
                    csum[j] += libm::expf(sim[i * l1 + j] - cmax[j]);
                }
            }
            let mut out = vec![0.0f32; l0 * l1];
            for i in 0..l0 {
                let row = &sim[i * l1..(i + 1) * l1];
                let m = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let mut sum = 0.0f32;
                for &v in row {
                    sum += libm::expf(v - m);
                }
                let inv = 1.0 / sum;
                for j in 0..l1 {
                    let v = row[j];
                    out[i * l1 + j] = (libm::expf(v - cmax[j]) / csum[j]) * (libm::expf(v - m) * inv);
                }
            }
            out
        }
    };
    let border = |cell: usize, (h, w): (usize, usize)| {
        let b = setup.border;
        let (y, x) = (cell / w, cell % w);
        b > 0 && (y < b || y + b >= h || x < b || x + b >= w)
    };
    let rmax: Vec<f32> =
        (0..l0).map(|i| conf[i * l1..(i + 1) * l1].iter().copied().fold(f32::NEG_INFINITY, f32::max)).collect();
    let cmax: Vec<f32> = (0..l1).map(|j| (0..l0).map(|i| conf[i * l1 + j]).fold(f32::NEG_INFINITY, f32::max)).collect();
    let mut matches = Vec::new();
    for i in 0..l0 {
        for j in 0..l1 {
            let v = conf[i * l1 + j];
            if v > setup.threshold && !border(i, setup.grid0) && !border(j, setup.grid1) && v == rmax[i] && v == cmax[j]
            {
                matches.push(CoarseMatch { i: i as u32, j: j as u32, conf: v });
                break;
            }
        }
    }
    (matches, conf)
}

fn run_tiled(s: &SimInputs, setup: &MatchSetup, par: &dyn Parallel) -> (Vec<CoarseMatch>, Vec<f32>) {
    let (l0, l1) = (s.l0, s.l1);
    let heads = 1 + s.q.is_some() as usize;
    let mut tile = vec![0.0f32; 8 * task_len(l0, l1, heads, 0)];
    let mut rows = vec![0.0f32; rows_len(l0)];
    let mut ids = vec![0u32; row_ids_len(l0)];
    let mut cols = vec![0.0f32; cols_len(l1)];
    let mut groups = vec![0.0f32; groups_len(l0, l1)];
    let mut out = vec![CoarseMatch { i: 0, j: 0, conf: 0.0 }; l0];
    let mut insp = ConfRows::default();
    let sc =
        Scratch { tasks: &mut tile, pack: 0, rows: &mut rows, row_ids: &mut ids, cols: &mut cols, groups: &mut groups };
    let n = find_matches(BE, par, s, setup, sc, &mut out, &mut insp).unwrap();
    out.truncate(n);
    (out, insp.0)
}

#[test]
fn tiled_coarse_matching_equals_materialised() {
    let mut r = Rng(11);
    // Grids of 9x11 and 7x13 cells (L0 = 99 > SIM_ROWS, several blocks, a partial last block).
    let (g0, g1, c) = ((9usize, 11usize), (7usize, 13usize), 16usize);
    let (l0, l1) = (g0.0 * g0.1, g1.0 * g1.1);
    for case in 0..6 {
        let lattice = case % 2 == 1;
        let mut gen = |n: usize| -> Vec<f32> { (0..n).map(|_| if lattice { r.coarse() } else { r.f() }).collect() };
        let mut f0 = gen(l0 * c);
        let mut f1 = gen(l1 * c);
        // Duplicated features: tied rows and tied columns.
        let (a, b) = (f1[5 * c..6 * c].to_vec(), f0[30 * c..31 * c].to_vec());
        f1[40 * c..41 * c].copy_from_slice(&a);
        f0[60 * c..61 * c].copy_from_slice(&b);
        let q0: Vec<f32> = gen(l0 * 8);
        let q1: Vec<f32> = gen(l1 * 8);
        let with_head = case >= 4;
        let s = SimInputs {
            f0: &f0,
            f1: &f1,
            c,
            l0,
            l1,
            q: with_head.then_some((&q0[..], &q1[..], 8, 0.7f32 * 0.7)),
            temperature: 0.1,
        };
        for (mode, thr) in [
            (MatchMode::Full, 0.2f32),
            (MatchMode::Full, 0.5),
            // Rows with more candidates than kept: the second pass.
            (MatchMode::Full, 0.02),
            (MatchMode::Full, 0.0),
            (MatchMode::Opt, 5.0),
            (MatchMode::Opt, -1e9),
        ] {
            for border in [0usize, 1, 2] {
                let setup = MatchSetup { grid0: g0, grid1: g1, mode, threshold: thr, border };
                let what = format!("case {case} {mode:?} thr {thr} border {border}");
                let (want, conf) = reference(&s, &setup);
                let (got, rows) = run_tiled(&s, &setup, &Sequential);
                // The column sums accumulate in another order than the reference's (row groups,
                // module docs), so confidences agree to rounding and the decisions exactly.
                let close = |a: f32, b: f32| (a - b).abs() <= 1e-6 + 1e-5 * b.abs();
                let pairs = |m: &[CoarseMatch]| m.iter().map(|m| (m.i, m.j)).collect::<Vec<_>>();
                assert_eq!(pairs(&got), pairs(&want), "{what}");
                assert!(got.iter().zip(&want).all(|(a, b)| close(a.conf, b.conf)), "{what}");
                assert_eq!(rows.len(), conf.len());
                assert!(rows.iter().zip(&conf).all(|(&a, &b)| close(a, b)), "conf rows are the materialised matrix");
                // Each match's confidence is its inspected entry, bit for bit.
                assert!(got.iter().all(|m| rows[m.i as usize * l1 + m.j as usize].to_bits() == m.conf.to_bits()));
                // The same result for any task count and order.
                let (again, rows_again) = run_tiled(&s, &setup, &Reversed(5));
                assert_eq!(again, got, "{what}: 5 tasks in reverse");
                assert!(rows_again.iter().zip(&rows).all(|(a, b)| a.to_bits() == b.to_bits()));
            }
        }
    }
}

#[test]
fn identical_features_tie_like_upstream() {
    // All features equal: every confidence ties; upstream picks for each non-border row the first
    // non-border column (every column max ties too).
    let (g, c) = ((6usize, 6usize), 4usize);
    let l = 36;
    let f = vec![0.5f32; l * c];
    let s = SimInputs { f0: &f, f1: &f, c, l0: l, l1: l, q: None, temperature: 0.1 };
    let setup = MatchSetup { grid0: g, grid1: g, mode: MatchMode::Full, threshold: 0.0, border: 1 };
    let (want, _) = reference(&s, &setup);
    let (got, _) = run_tiled(&s, &setup, &Sequential);
    assert_eq!(got, want);
    assert_eq!(got.len(), 16);
    assert!(got.iter().all(|m| m.j == 7));
}

/// Naive fine matching: materialise the full-resolution maps, unfold, full Cf/Cff, PyTorch
/// negative indexing for the stage-2 gather (`wrap = false` clamps instead, to show the test
/// tells the two apart).
/// Stage-2 window of [`naive_fine`].
#[derive(Clone, Copy, PartialEq)]
enum Stage2 {
    /// Upstream: the 3x3 at (W+2)-window position (r, c), -1 wrapping to 9.
    Upstream,
    /// Upstream's window with -1 clamped to 0 (to show the wrap matters).
    UpstreamClamped,
    /// The 3x3 around the stage-1 pixel, (W+2)-window position (r + 1, c + 1).
    Centred,
}

fn naive_fine(half: [&[f32]; 2], dims: [ImageDims; 2], c: usize, s: usize, m: &CoarseMatch, mode: Stage2) -> [f32; 4] {
    naive_fine_pick(half, dims, c, s, m, mode, false).expect("upstream's pick never drops")
}

/// [`naive_fine`] with the mutual stage-1 pick when `mutual` (`None`: dropped), written from its
/// definition: the full P matrix, rows whose first argmax over all 100 pixels is on the ring
/// left out, the joint first argmax, then the nearest neighbour of l in Cf over the inner pixels
/// and the mutual check.
fn naive_fine_pick(
    half: [&[f32]; 2],
    dims: [ImageDims; 2],
    c: usize,
    s: usize,
    m: &CoarseMatch,
    mode: Stage2,
    mutual: bool,
) -> Option<[f32; 4]> {
    let full = |k: usize| -> Vec<f32> {
        let d = dims[k];
        let mut out = vec![0.0f32; c * d.h * d.w];
        for ch in 0..c {
            let plane = &half[k][ch * d.h2 * d.w2..(ch + 1) * d.h2 * d.w2];
            for y in 0..d.h {
                for x in 0..d.w {
                    out[(ch * d.h + y) * d.w + x] = pixel_nested(plane, d.w2, taps(y, d.h2, 2), taps(x, d.w2, 2));
                }
            }
        }
        out
    };
    let (m0, m1) = (full(0), full(1));
    let (i, j) = (m.i as usize, m.j as usize);
    let (yc0, xc0, yc1, xc1) = (i / dims[0].wc, i % dims[0].wc, j / dims[1].wc, j % dims[1].wc);
    let get = |map: &[f32], d: ImageDims, ch: usize, y: isize, x: isize| -> f32 {
        if y < 0 || x < 0 || y as usize >= d.h || x as usize >= d.w {
            0.0
        } else {
            map[(ch * d.h + y as usize) * d.w + x as usize]
        }
    };
    let w0: Vec<Vec<f32>> = (0..64)
        .map(|k| {
            (0..c).map(|ch| get(&m0, dims[0], ch, (8 * yc0 + k / 8) as isize, (8 * xc0 + k % 8) as isize)).collect()
        })
        .collect();
    let w1: Vec<Vec<f32>> = (0..100)
        .map(|k| {
            (0..c)
                .map(|ch| get(&m1, dims[1], ch, (8 * yc1 + k / 10) as isize - 1, (8 * xc1 + k % 10) as isize - 1))
                .collect()
        })
        .collect();
    let cf = c - s;
    let sq = (c as f64).sqrt() as f32;
    let dotf = |a: &[f32], b: &[f32]| matchgs_core_dot(a, b);
    let f0: Vec<Vec<f32>> = w0.iter().map(|p| p[..cf].iter().map(|v| v / sq).collect()).collect();
    let f1: Vec<Vec<f32>> = w1.iter().map(|p| p[..cf].iter().map(|v| v / sq).collect()).collect();
    let mut sim = vec![[0.0f32; 100]; 64];
    for l in 0..64 {
        for r in 0..100 {
            sim[l][r] = dotf(&f0[l], &f1[r]);
        }
    }
    let mut cmax = [f32::NEG_INFINITY; 100];
    let mut csum = [0.0f32; 100];
    for l in 0..64 {
        for r in 0..100 {
            cmax[r] = cmax[r].max(sim[l][r]);
        }
    }
    for l in 0..64 {
        for r in 0..100 {
            csum[r] += libm::expf(sim[l][r] - cmax[r]);
        }
    }
    let ring = |r: usize| r / 10 == 0 || r.is_multiple_of(10) || r / 10 == 9 || r % 10 == 9;
    let first_max = |v: &mut dyn Iterator<Item = f32>| {
        let (mut b, mut a) = (f32::NEG_INFINITY, 0);
        for (k, x) in v.enumerate() {
            if x > b {
                (b, a) = (x, k);
            }
        }
        a
    };
    let (mut best, mut bl, mut bq) = (f32::NEG_INFINITY, 0, 0);
    for l in 0..64 {
        let rm = sim[l].iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut rs = 0.0f32;
        for r in 0..100 {
            rs += libm::expf(sim[l][r] - rm);
        }
        let inv = 1.0 / rs;
        let p = |r: usize| (libm::expf(sim[l][r] - cmax[r]) / csum[r]) * (libm::expf(sim[l][r] - rm) * inv);
        if mutual && ring(first_max(&mut (0..100).map(p))) {
            continue;
        }
        for q in 0..64 {
            let r = (q / 8 + 1) * 10 + q % 8 + 1;
            if p(r) > best {
                best = p(r);
                bl = l;
                bq = q;
            }
        }
    }
    if mutual {
        if best == f32::NEG_INFINITY {
            return None;
        }
        let inner = |q: usize| (q / 8 + 1) * 10 + q % 8 + 1;
        bq = first_max(&mut (0..64).map(|q| sim[bl][inner(q)]));
        if first_max(&mut (0..64).map(|l| sim[l][inner(bq)])) != bl {
            return None;
        }
    }
    let ss = (s as f64).sqrt() as f32;
    let ff1: Vec<Vec<f32>> = w1.iter().map(|p| p[cf..].iter().map(|v| v / ss).collect()).collect();
    let off = (mode == Stage2::Centred) as isize;
    let (r, cc) = ((bq / 8) as isize + off, (bq % 8) as isize + off);
    let idx = |v: isize| -> usize {
        if v < 0 {
            if mode == Stage2::Upstream {
                (v + 10) as usize
            } else {
                0
            }
        } else {
            v as usize
        }
    };
    let mut lg = [0.0f32; 9];
    for dy in -1..=1isize {
        for dx in -1..=1isize {
            let p = idx(r + dy) * 10 + idx(cc + dx);
            lg[((dy + 1) * 3 + dx + 1) as usize] = dotf(&w0[bl][cf..], &ff1[p]) / 10.0;
        }
    }
    let mx = lg.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0f32;
    for v in lg.iter_mut() {
        *v = libm::expf(*v - mx);
        sum += *v;
    }
    let inv = 1.0 / sum;
    let (mut ex, mut ey) = (0.0f32, 0.0f32);
    for (k, &v) in lg.iter().enumerate() {
        ex += ((k % 3) as f32 - 1.0) * (v * inv);
        ey += ((k / 3) as f32 - 1.0) * (v * inv);
    }
    Some([
        xc0 as f32 * 8.0 + ((bl % 8) as f32 - 4.0 + 0.5),
        yc0 as f32 * 8.0 + ((bl / 8) as f32 - 4.0 + 0.5),
        (xc1 as f32 * 8.0 + ((bq % 8) as f32 - 4.0 + 0.5)) + ex,
        (yc1 as f32 * 8.0 + ((bq / 8) as f32 - 4.0 + 0.5)) + ey,
    ])
}

/// Same arithmetic as the crate's dot product (8 interleaved lanes, fixed tree, tail).
fn matchgs_core_dot(a: &[f32], b: &[f32]) -> f32 {
    let mut y = [0.0f32; 1];
    linear(BE, a, 1, a.len(), b, 1, None, Act::None, &mut y, 1).unwrap();
    y[0]
}

/// Random 1/2-resolution fine maps (16 channels, the last 8 for stage 2) of a 64x96 and a 96x64
/// image, and upstream's fine settings for them.
fn random_fine_maps(seed: u64) -> ([ImageDims; 2], Vec<Vec<f32>>) {
    let mut r = Rng(seed);
    let dims = [ImageDims::new(64, 96, 4), ImageDims::new(96, 64, 4)];
    let half = dims.iter().map(|d| (0..16 * d.h2 * d.w2).map(|_| r.f()).collect()).collect();
    (dims, half)
}

fn upstream_fine(half: &[Vec<f32>], dims: [ImageDims; 2]) -> FineInputs<'_> {
    FineInputs {
        half0: &half[0],
        half1: &half[1],
        dims0: dims[0],
        dims1: dims[1],
        c: 16,
        slice: 8,
        temperature: 10.0,
        window: 8,
        centred: false,
        mutual: false,
    }
}

#[test]
fn fine_matching_equals_naive_unfold_with_wrap() {
    let (dims, half) = random_fine_maps(21);
    let (c, s) = (16usize, 8usize);
    let mut win0 = vec![0.0; 64 * c];
    let mut win1 = vec![0.0; 100 * c];
    let mut sim = vec![0.0; 64 * 100];
    let mut stats = vec![0.0; stats_len(8)];
    let mut pixel = vec![0.0; c];
    let inputs = upstream_fine(&half, dims);
    let (mut wraps, mut wrap_differs) = (0, 0);
    for k in 0..60u32 {
        let m = CoarseMatch { i: (k * 7) % dims[0].l as u32, j: (k * 13 + 3) % dims[1].l as u32, conf: 0.5 };
        let mut sc =
            FineScratch { win0: &mut win0, win1: &mut win1, sim: &mut sim, stats: &mut stats, pixel: &mut pixel };
        let (got, st) = refine(BE, &inputs, &m, &mut sc).unwrap().unwrap();
        let want = naive_fine([&half[0], &half[1]], dims, c, s, &m, Stage2::Upstream);
        assert_eq!([got.x0, got.y0, got.x1, got.y1], want, "match {k}");
        if st.q / 8 == 0 || st.q % 8 == 0 {
            wraps += 1;
            let clamped = naive_fine([&half[0], &half[1]], dims, c, s, &m, Stage2::UpstreamClamped);
            if clamped != want {
                wrap_differs += 1;
            }
        }
    }
    assert!(wraps > 0 && wrap_differs > 0, "the test must exercise the -1 -> 9 wrap ({wraps}, {wrap_differs})");
}

#[test]
fn centred_stage2_window_equals_naive_and_differs_from_upstream() {
    let (dims, half) = random_fine_maps(22);
    let (c, s) = (16usize, 8usize);
    let (mut win0, mut win1, mut sim, mut stats) =
        (vec![0.0; 64 * c], vec![0.0; 100 * c], vec![0.0; 6400], vec![0.0; stats_len(8)]);
    let mut pixel = vec![0.0; c];
    let upstream = upstream_fine(&half, dims);
    let centred = FineInputs { centred: true, ..upstream };
    let mut differs = 0;
    for k in 0..60u32 {
        let m = CoarseMatch { i: (k * 7) % dims[0].l as u32, j: (k * 13 + 3) % dims[1].l as u32, conf: 0.5 };
        let mut sc =
            FineScratch { win0: &mut win0, win1: &mut win1, sim: &mut sim, stats: &mut stats, pixel: &mut pixel };
        let (got, st) = refine(BE, &centred, &m, &mut sc).unwrap().unwrap();
        let want = naive_fine([&half[0], &half[1]], dims, c, s, &m, Stage2::Centred);
        assert_eq!([got.x0, got.y0, got.x1, got.y1], want, "match {k}");
        let mut sc =
            FineScratch { win0: &mut win0, win1: &mut win1, sim: &mut sim, stats: &mut stats, pixel: &mut pixel };
        let (up, up_st) = refine(BE, &upstream, &m, &mut sc).unwrap().unwrap();
        assert_eq!(st, up_st, "stage 1 does not depend on the stage-2 window");
        assert_eq!([got.x0, got.y0], [up.x0, up.y0]);
        differs += ([got.x1, got.y1] != [up.x1, up.y1]) as usize;
    }
    assert!(differs > 50, "the centred window must change stage 2 ({differs} of 60 differ)");
}

#[test]
fn mutual_pick_equals_naive_and_drops_or_moves_some_matches() {
    let (dims, half) = random_fine_maps(23);
    let (c, s) = (16usize, 8usize);
    let (mut win0, mut win1, mut sim, mut stats) =
        (vec![0.0; 64 * c], vec![0.0; 100 * c], vec![0.0; 6400], vec![0.0; stats_len(8)]);
    let mut pixel = vec![0.0; c];
    let upstream = FineInputs { centred: true, ..upstream_fine(&half, dims) };
    let mutual = FineInputs { mutual: true, ..upstream };
    let (mut dropped, mut moved, mut same) = (0, 0, 0);
    for k in 0..80u32 {
        let m = CoarseMatch { i: (k * 7) % dims[0].l as u32, j: (k * 13 + 3) % dims[1].l as u32, conf: 0.5 };
        let mut sc =
            FineScratch { win0: &mut win0, win1: &mut win1, sim: &mut sim, stats: &mut stats, pixel: &mut pixel };
        let got = refine(BE, &mutual, &m, &mut sc).unwrap().map(|(g, _)| [g.x0, g.y0, g.x1, g.y1]);
        let want = naive_fine_pick([&half[0], &half[1]], dims, c, s, &m, Stage2::Centred, true);
        assert_eq!(got, want, "match {k}");
        let mut sc =
            FineScratch { win0: &mut win0, win1: &mut win1, sim: &mut sim, stats: &mut stats, pixel: &mut pixel };
        let (up, _) = refine(BE, &upstream, &m, &mut sc).unwrap().unwrap();
        match got {
            None => dropped += 1,
            Some(g) if g == [up.x0, up.y0, up.x1, up.y1] => same += 1,
            Some(_) => moved += 1,
        }
    }
    assert!(dropped > 0 && moved > 0 && same > 0, "dropped {dropped}, moved {moved}, same {same} of 80");
}

/// The stage-1 similarities run on the backend's matrix product: every SIMD backend lands on the
/// scalar twin's points (up to the products' rounding), and the scalar twin on the naive ones.
#[test]
fn fine_matching_on_every_backend_matches_the_scalar_twin() {
    let (dims, half) = random_fine_maps(24);
    let c = 16usize;
    let (mut win0, mut win1, mut sim, mut stats) =
        (vec![0.0; 64 * c], vec![0.0; 100 * c], vec![0.0; 6400], vec![0.0; stats_len(8)]);
    let mut pixel = vec![0.0; c];
    let inputs = FineInputs { centred: true, mutual: true, ..upstream_fine(&half, dims) };
    let mut run = |be: Kernels, m: &CoarseMatch| {
        let mut sc =
            FineScratch { win0: &mut win0, win1: &mut win1, sim: &mut sim, stats: &mut stats, pixel: &mut pixel };
        refine(be, &inputs, m, &mut sc).unwrap().map(|(g, st)| ([g.x0, g.y0, g.x1, g.y1], st))
    };
    let backends: Vec<Kernels> =
        matchgs_core::Backend::ALL.into_iter().filter(|b| b.is_supported()).map(Kernels::new).collect();
    for be in backends {
        let (mut same_pick, mut total, mut worst) = (0, 0, 0.0f32);
        for k in 0..120u32 {
            let m = CoarseMatch { i: (k * 7) % dims[0].l as u32, j: (k * 13 + 3) % dims[1].l as u32, conf: 0.5 };
            let (want, got) = (run(Kernels::SCALAR, &m), run(be, &m));
            total += 1;
            if let (Some((w, ws)), Some((g, gs))) = (want, got) {
                if ws == gs {
                    same_pick += 1;
                    worst = w.iter().zip(&g).map(|(a, b)| (a - b).abs()).fold(worst, f32::max);
                }
            } else if want.is_none() && got.is_none() {
                same_pick += 1;
            }
        }
        assert!(same_pick * 100 >= total * 97, "{be:?}: {same_pick} of {total} stage-1 picks as the scalar twin's");
        assert!(worst < 1e-4, "{be:?}: points {worst} px from the scalar twin's");
    }
}
