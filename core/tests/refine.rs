//! The photometric refinement (`matchgs_core::refine`) on images rendered from a known texture
//! under a known affine map: it must find the true image-1 position from a perturbed one, ignore
//! gain and bias, leave what it cannot refine alone, and not depend on the executor.

mod common;

use common::{Reversed, Rng, Threads};
use matchgs_core::refine::{refine_matches, refine_one, Refinement};
use matchgs_core::{GrayImage, Match, Sequential};

/// A smooth random texture: a sum of Gaussian blobs of a few scales, in [0, 1].
struct Texture(Vec<[f32; 4]>);

impl Texture {
    fn new(seed: u64, w: f32, h: f32) -> Texture {
        let mut r = Rng(seed);
        let blobs = (0..600)
            .map(|_| {
                let s = 1.5 + 3.0 * (r.f() + 1.0);
                [(r.f() + 1.0) * 0.5 * w, (r.f() + 1.0) * 0.5 * h, s, r.f()]
            })
            .collect();
        Texture(blobs)
    }
    fn at(&self, x: f32, y: f32) -> f32 {
        let v: f32 = self
            .0
            .iter()
            .map(|b| b[3] * (-((x - b[0]).powi(2) + (y - b[1]).powi(2)) / (2.0 * b[2] * b[2])).exp())
            .sum();
        0.5 + 0.25 * v.tanh()
    }
}

/// Image 0 is the texture; image 1 shows texture point `q` at `M q + c` with `gain`, `bias`.
struct Pair {
    w: usize,
    h: usize,
    img0: Vec<u8>,
    img1: Vec<u8>,
    m: [f32; 4],
    c: [f32; 2],
}

impl Pair {
    fn new(m: [f32; 4], c: [f32; 2], gain: f32, bias: f32) -> Pair {
        let (w, h) = (96, 80);
        let tex = Texture::new(7, w as f32, h as f32);
        let det = m[0] * m[3] - m[1] * m[2];
        let inv = [m[3] / det, -m[1] / det, -m[2] / det, m[0] / det];
        let mut img0 = vec![0u8; w * h];
        let mut img1 = vec![0u8; w * h];
        for y in 0..h {
            for x in 0..w {
                img0[y * w + x] = (tex.at(x as f32, y as f32) * 255.0).round() as u8;
                let (dx, dy) = (x as f32 - c[0], y as f32 - c[1]);
                let (qx, qy) = (inv[0] * dx + inv[1] * dy, inv[2] * dx + inv[3] * dy);
                let v = gain * tex.at(qx, qy) + bias;
                img1[y * w + x] = (v.clamp(0.0, 1.0) * 255.0).round() as u8;
            }
        }
        Pair { w, h, img0, img1, m, c }
    }
    fn truth(&self, x: f32, y: f32) -> (f32, f32) {
        (self.m[0] * x + self.m[1] * y + self.c[0], self.m[2] * x + self.m[3] * y + self.c[1])
    }
    fn images(&self) -> (GrayImage<'_>, GrayImage<'_>) {
        (GrayImage::new(&self.img0, self.w, self.h), GrayImage::new(&self.img1, self.w, self.h))
    }
    /// Matches on a grid of image-0 pixels away from the borders, image-1 points perturbed by up
    /// to `noise` px in each axis.
    fn matches(&self, noise: f32, seed: u64) -> Vec<Match> {
        let mut r = Rng(seed);
        let mut out = Vec::new();
        for y in (20..self.h - 20).step_by(6) {
            for x in (20..self.w - 20).step_by(6) {
                let (tx, ty) = self.truth(x as f32, y as f32);
                let (x0, y0) = (x as f32, y as f32);
                out.push(Match { x0, y0, x1: tx + noise * r.f(), y1: ty + noise * r.f(), confidence: 1.0, i: 0, j: 0 });
            }
        }
        out
    }
    fn errors(&self, ms: &[Match]) -> Vec<f32> {
        let mut e: Vec<f32> = ms
            .iter()
            .map(|m| {
                let (tx, ty) = self.truth(m.x0, m.y0);
                ((m.x1 - tx).powi(2) + (m.y1 - ty).powi(2)).sqrt()
            })
            .collect();
        e.sort_by(f32::total_cmp);
        e
    }
}

fn median(v: &[f32]) -> f32 {
    v[v.len() / 2]
}

/// A 10 % zoom with a 6 degree rotation and a shear, a sub-pixel translation.
const AFFINE: [f32; 4] = [1.09, -0.13, 0.10, 1.07];
const SHIFT: [f32; 2] = [-3.3, 2.6];

#[test]
fn finds_the_true_position_under_an_affine_map() {
    let pair = Pair::new(AFFINE, SHIFT, 1.0, 0.0);
    let (g0, g1) = pair.images();
    let mut ms = pair.matches(0.8, 1);
    let before = median(&pair.errors(&ms));
    let moved = refine_matches(&Sequential, &g0, &g1, &mut ms, &Refinement::DEFAULT).unwrap();
    let after = pair.errors(&ms);
    assert!(before > 0.4, "the perturbation is real: {before}");
    assert!(moved * 10 >= ms.len() * 9, "{moved} of {} moved", ms.len());
    assert!(median(&after) < 0.05, "median error {} px after refinement (before {before})", median(&after));
    assert!(after[after.len() * 9 / 10] < 0.15, "90th percentile {} px", after[after.len() * 9 / 10]);
}

#[test]
fn ignores_gain_and_bias() {
    let plain = Pair::new(AFFINE, SHIFT, 1.0, 0.0);
    let dim = Pair::new(AFFINE, SHIFT, 0.55, 0.2);
    let run = |p: &Pair| {
        let (g0, g1) = p.images();
        let mut ms = p.matches(0.8, 2);
        refine_matches(&Sequential, &g0, &g1, &mut ms, &Refinement::DEFAULT).unwrap();
        median(&p.errors(&ms))
    };
    let (a, b) = (run(&plain), run(&dim));
    assert!(b < 0.07, "median error {b} px with gain 0.55 and bias 0.2 ({a} without)");
}

#[test]
fn follows_a_shear() {
    // A shear of 0.25 moves the patch's corners by almost 2 px relative to its centre: the
    // affine terms have to follow it.
    let pair = Pair::new([1.0, 0.25, 0.0, 1.0], [0.4, -0.3], 1.0, 0.0);
    let (g0, g1) = pair.images();
    let mut ms = pair.matches(0.6, 3);
    let before = median(&pair.errors(&ms));
    refine_matches(&Sequential, &g0, &g1, &mut ms, &Refinement::DEFAULT).unwrap();
    let after = median(&pair.errors(&ms));
    assert!(before > 0.3 && after < 0.06, "median error {before} -> {after} px");
}

#[test]
fn leaves_flat_far_and_broken_matches_alone() {
    let flat = vec![90u8; 64 * 64];
    let g = GrayImage::new(&flat, 64, 64);
    assert_eq!(refine_one(&g, &g, 30.0, 30.0, 31.2, 29.7, &Refinement::DEFAULT), None, "a flat template");

    let pair = Pair::new(AFFINE, SHIFT, 1.0, 0.0);
    let (g0, g1) = pair.images();
    let cases = [
        (40.0, 40.0, f32::NAN, 40.0),
        (40.0, 40.0, f32::INFINITY, f32::NEG_INFINITY),
        (f32::NAN, 40.0, 40.0, 40.0),
        (40.0, 40.0, 1e30, -1e30),
        (-500.0, 9000.0, 40.0, 40.0),
    ];
    for (x0, y0, x1, y1) in cases {
        let r = refine_one(&g0, &g1, x0, y0, x1, y1, &Refinement::DEFAULT);
        assert!(r.is_none_or(|(x, y)| x.is_finite() && y.is_finite()), "{x0} {y0} {x1} {y1}: {r:?}");
    }
    // A start 3 px off converges (or not) beyond max_shift 1: the match stays as it was.
    let (tx, ty) = pair.truth(40.0, 40.0);
    let tight = Refinement { max_shift: 1.0, ..Refinement::DEFAULT };
    assert_eq!(refine_one(&g0, &g1, 40.0, 40.0, tx + 3.0, ty, &tight), None);
}

#[test]
fn refuses_bad_settings_and_buffers() {
    let pair = Pair::new(AFFINE, SHIFT, 1.0, 0.0);
    let (g0, g1) = pair.images();
    let mut ms = pair.matches(0.5, 4);
    let orig = ms.clone();
    for bad in [
        Refinement { radius: 0, ..Refinement::DEFAULT },
        Refinement { radius: 9, ..Refinement::DEFAULT },
        Refinement { max_shift: f32::NAN, ..Refinement::DEFAULT },
        Refinement { max_shift: 0.0, ..Refinement::DEFAULT },
    ] {
        assert!(refine_matches(&Sequential, &g0, &g1, &mut ms, &bad).is_err(), "{bad:?}");
    }
    let short = GrayImage { pixels: &pair.img1[..100], width: pair.w, height: pair.h, stride: pair.w };
    assert!(refine_matches(&Sequential, &g0, &short, &mut ms, &Refinement::DEFAULT).is_err());
    assert_eq!(ms, orig, "a refused call changes nothing");
    assert_eq!(refine_matches(&Sequential, &g0, &g1, &mut [], &Refinement::DEFAULT).unwrap(), 0);
}

#[test]
fn does_not_depend_on_the_executor() {
    let pair = Pair::new(AFFINE, SHIFT, 0.8, 0.1);
    let (g0, g1) = pair.images();
    let mut a = pair.matches(1.0, 5);
    let (mut b, mut c) = (a.clone(), a.clone());
    let na = refine_matches(&Sequential, &g0, &g1, &mut a, &Refinement::DEFAULT).unwrap();
    let nb = refine_matches(&Threads(3), &g0, &g1, &mut b, &Refinement::DEFAULT).unwrap();
    let nc = refine_matches(&Reversed(5), &g0, &g1, &mut c, &Refinement::DEFAULT).unwrap();
    assert_eq!((na, &a), (nb, &b));
    assert_eq!((na, &a), (nc, &c));
}
