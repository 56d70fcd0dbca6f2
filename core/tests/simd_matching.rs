//! The tiled coarse matching on every SIMD path this CPU supports: its matches equal those
//! decided from the confidence matrix it materialises (so the recomputed blocks and rows agree
//! bit for bit, ties included), with and without packing scratch, and agree with the scalar path.
#![allow(clippy::neg_cmp_op_on_partial_ord)] // `!(x > thr)` also rejects NaN, on purpose

use matchgs_core::coarse_matching::{
    cols_len, find_matches, groups_len, row_ids_len, rows_len, task_len, MatchSetup, Scratch, SimInputs,
};
use matchgs_core::kernels::gemm::scratch_len;
use matchgs_core::kernels::{Backend, Kernels};
use matchgs_core::workspace::SIM_ROWS;
use matchgs_core::Sequential;
use matchgs_core::{CoarseMatch, Inspector, MatchMode};

struct Rng(u64);
impl Rng {
    fn f(&mut self) -> f32 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

#[derive(Default)]
struct ConfRows(Vec<f32>);
impl Inspector for ConfRows {
    fn wants_conf_matrix(&self) -> bool {
        true
    }
    fn conf_rows(&mut self, _first: usize, rows: &[f32], _l1: usize) {
        self.0.extend_from_slice(rows);
    }
}

fn run(be: Kernels, s: &SimInputs, setup: &MatchSetup, packed: bool) -> (Vec<CoarseMatch>, Vec<f32>) {
    let (l0, l1) = (s.l0, s.l1);
    let heads = 1 + s.q.is_some() as usize;
    let pack = if packed { scratch_len(SIM_ROWS, s.c.max(s.q.map_or(0, |q| q.2))) } else { 0 };
    let mut tile = vec![0.0f32; task_len(l0, l1, heads, pack)];
    let (mut rows, mut ids) = (vec![0.0f32; rows_len(l0)], vec![0u32; row_ids_len(l0)]);
    let (mut cols, mut groups) = (vec![0.0f32; cols_len(l1)], vec![0.0f32; groups_len(l0, l1)]);
    let mut out = vec![CoarseMatch { i: 0, j: 0, conf: 0.0 }; l0];
    let mut insp = ConfRows::default();
    let sc =
        Scratch { tasks: &mut tile, pack, rows: &mut rows, row_ids: &mut ids, cols: &mut cols, groups: &mut groups };
    let n = find_matches(be, &Sequential, s, setup, sc, &mut out, &mut insp).unwrap();
    out.truncate(n);
    (out, insp.0)
}

/// Mutual nearest neighbours above the threshold, from a materialised matrix (first index per row).
fn decide(conf: &[f32], l1: usize, setup: &MatchSetup) -> Vec<CoarseMatch> {
    let border = |c: usize, (h, w): (usize, usize)| {
        let b = setup.border;
        b > 0 && (c / w < b || c / w + b >= h || c % w < b || c % w + b >= w)
    };
    let mut cmax = vec![f32::NEG_INFINITY; l1];
    for row in conf.chunks(l1) {
        for (c, &v) in cmax.iter_mut().zip(row) {
            if v > *c {
                *c = v;
            }
        }
    }
    let mut out = Vec::new();
    for (i, row) in conf.chunks(l1).enumerate() {
        let rmax = row.iter().fold(f32::NEG_INFINITY, |m, &v| if v > m { v } else { m });
        if border(i, setup.grid0) || !(rmax > setup.threshold) {
            continue;
        }
        if let Some(j) = (0..l1).find(|&j| row[j] == rmax && row[j] == cmax[j] && !border(j, setup.grid1)) {
            out.push(CoarseMatch { i: i as u32, j: j as u32, conf: rmax });
        }
    }
    out
}

#[test]
fn tiled_coarse_matching_on_simd_paths() {
    let mut r = Rng(21);
    let paths: Vec<Kernels> = [Backend::Avx2Fma, Backend::Avx512, Backend::Neon]
        .into_iter()
        .filter(|b| b.is_supported())
        .map(Kernels::new)
        .collect();
    // (grid0, grid1, c, head, duplicated rows for ties)
    for &(g0, g1, c, head, dup) in
        &[((6, 8), (5, 7), 24, false, false), ((9, 10), (8, 8), 33, true, true), ((4, 12), (12, 4), 16, false, true)]
    {
        let (l0, l1) = (g0.0 * g0.1, g1.0 * g1.1);
        let mut f0: Vec<f32> = (0..l0 * c).map(|_| r.f() * 0.4).collect();
        let mut f1: Vec<f32> = (0..l1 * c).map(|_| r.f() * 0.4).collect();
        if dup {
            // Image-1 cells 0 and l1/2 (both inside the border) are equal, and image-0 cell
            // `g0.1 + 1` (inside too) is their copy: its row maximum is tied.
            let (a, b) = (g1.1 + 1, l1 / 2 + 1);
            f1.copy_within(a * c..(a + 1) * c, b * c);
            // Copies of image-1 features in image 0 (strong matches) and a duplicated image-1
            // feature (a tied row maximum).
            for i in (0..l0).step_by(3) {
                let j = (i * 7) % l1;
                f0[i * c..(i + 1) * c].copy_from_slice(&f1[j * c..(j + 1) * c]);
            }
            let i = g0.1 + 1;
            f0[i * c..(i + 1) * c].copy_from_slice(&f1[a * c..(a + 1) * c]);
        }
        let qd = 7;
        let q0: Vec<f32> = (0..l0 * qd).map(|_| r.f()).collect();
        let q1: Vec<f32> = (0..l1 * qd).map(|_| r.f()).collect();
        let s = SimInputs {
            f0: &f0,
            f1: &f1,
            c,
            l0,
            l1,
            q: head.then_some((&q0[..], &q1[..], qd, 0.25)),
            temperature: 0.1,
        };
        for (mode, threshold) in [(MatchMode::Full, 0.01), (MatchMode::Full, 0.2), (MatchMode::Opt, 0.5)] {
            let setup = MatchSetup { grid0: g0, grid1: g1, mode, threshold, border: 1 };
            let (want, _) = run(Kernels::SCALAR, &s, &setup, false);
            for &be in &paths {
                for packed in [true, false] {
                    let (got, conf) = run(be, &s, &setup, packed);
                    assert_eq!(
                        got,
                        decide(&conf, l1, &setup),
                        "{} {mode:?} packed {packed}: tiled != materialised",
                        be.name()
                    );
                    let a: std::collections::BTreeSet<(u32, u32)> = want.iter().map(|m| (m.i, m.j)).collect();
                    let b: std::collections::BTreeSet<(u32, u32)> = got.iter().map(|m| (m.i, m.j)).collect();
                    let union = a.union(&b).count().max(1);
                    let jac = a.intersection(&b).count() as f64 / union as f64;
                    assert!(
                        jac >= 0.95,
                        "{} {mode:?}: Jaccard {jac} against scalar ({} vs {})",
                        be.name(),
                        got.len(),
                        want.len()
                    );
                    assert!(!got.is_empty(), "{} {mode:?}: no matches", be.name());
                }
            }
        }
    }
}
