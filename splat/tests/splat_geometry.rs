//! Depth, correspondences and the Table I metrics against the exact geometry of procedural scenes;
//! novel-view sampling, the pre-rendering check and the Gaussian feature export.

use matchgs_splat::camera::Camera;
use matchgs_splat::corr::{self, DepthView, Pair};
use matchgs_splat::dataset::{masked_depth, valid_mask, Validity};
use matchgs_splat::features;
use matchgs_splat::render::{DepthMode, RenderOptions, Renderer};
use matchgs_splat::rng::Rng;
use matchgs_splat::scene::Scene;
use matchgs_splat::synth::{room, SynthConfig, SynthScene};
use matchgs_splat::views::{self, CheckStats, SamplingConfig};

/// The identity rotation, row-major.
const I3: [[f64; 3]; 3] = glam::DMat3::IDENTITY.to_cols_array_2d();

fn scene(gaussians: usize, sphere: bool, w: u32, h: u32, views: usize) -> (SynthScene, Scene) {
    let cfg = SynthConfig { gaussians, views, width: w, height: h, sphere, sh_degree: 0, ..Default::default() };
    let s = room(&cfg, None).unwrap();
    let sc = Scene::from_gaussians(s.gaussians.clone());
    (s, sc)
}

fn depths(s: &SynthScene, sc: &Scene, cams: &[Camera]) -> Vec<[Vec<f32>; 3]> {
    let mut r = Renderer::new();
    cams.iter()
        .map(|c| {
            let f = r.render(sc, c, &RenderOptions::default(), None);
            let m = valid_mask(f, c, &Validity::default());
            let _ = s;
            [
                masked_depth(f, DepthMode::Alpha, &m),
                masked_depth(f, DepthMode::Dominant, &m),
                masked_depth(f, DepthMode::Plane, &m),
            ]
        })
        .collect()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

#[test]
fn plane_depth_matches_exact_geometry() {
    let (s, sc) = scene(150_000, true, 200, 150, 6);
    let d = depths(&s, &sc, &s.cameras);
    let mut errs: [Vec<f64>; 3] = Default::default();
    for (k, cam) in s.cameras.iter().enumerate() {
        let exact = s.geometry.depth_map(cam);
        for m in 0..3 {
            for (p, &z) in d[k][m].iter().enumerate() {
                if z > 0.0 && exact[p] > 0.0 {
                    errs[m].push(((z - exact[p]) / exact[p]).abs() as f64);
                }
            }
        }
        let valid = d[k][2].iter().filter(|&&z| z > 0.0).count() as f64 / d[k][2].len() as f64;
        assert!(valid > 0.6, "view {k}: only {valid} of the pixels have depth");
    }
    let med: Vec<f64> = errs.iter().map(|e| median(e.clone())).collect();
    eprintln!("median relative depth error: alpha {:.3e}, dominant {:.3e}, plane {:.3e}", med[0], med[1], med[2]);
    assert!(med[2] <= 0.005, "plane depth median error {}", med[2]);
    assert!(med[2] < med[1] && med[1] < med[0], "plane < dominant < alpha-blended");
}

#[test]
fn correspondences_match_the_analytic_ones() {
    // Planes, boxes and a sphere: plane Gaussians represent the planes exactly; on the sphere the
    // synthesizer sizes them from the curvature so that PGSR's bias stays well below 0.1 px.
    let (s, sc) = scene(200_000, true, 320, 240, 8);
    let curved = s.geometry.surfaces.len() - 1;
    assert!(s.geometry.is_curved(curved));
    assert!(s.sizing.bias_px[curved] <= 0.05 + 1e-12 && !s.sizing.capped, "{:?}", s.sizing);
    let d = depths(&s, &sc, &s.cameras);
    let interior: Vec<Vec<bool>> = s.cameras.iter().map(|c| s.geometry.interior_mask(c, 2.5)).collect();
    let exact: Vec<Vec<f32>> = s.cameras.iter().map(|c| s.geometry.depth_map(c)).collect();
    // Per surface kind: [planar, curved].
    let mut errs: [Vec<f64>; 2] = Default::default();
    let mut table = [corr::TableISum::default(); 3];
    let mut table_no_eps = [corr::TableISum::default(); 3];
    for a in 0..s.cameras.len() {
        for b in [(a + 1) % 8, (a + 2) % 8] {
            let (ca, cb) = (&s.cameras[a], &s.cameras[b]);
            for m in 0..3 {
                let pair = Pair::new(DepthView { cam: ca, depth: &d[a][m] }, DepthView { cam: cb, depth: &d[b][m] });
                table[m].add(corr::table_i_pair(&pair, 0.2, 2));
                let no_eps = corr::LoftrWarp::with_constants(&pair, 0.0, 0.2);
                table_no_eps[m].add(corr::table_i_pair_with(&pair, 0.2, 2, &no_eps));
            }
            let pair = Pair::new(DepthView { cam: ca, depth: &d[a][2] }, DepthView { cam: cb, depth: &d[b][2] });
            let ex = Pair::new(DepthView { cam: ca, depth: &exact[a] }, DepthView { cam: cb, depth: &exact[b] });
            let w = ca.width as usize;
            for y in 0..ca.height as usize {
                for x in 0..w {
                    if !interior[a][y * w + x] {
                        continue;
                    }
                    let Ok(m) = pair.warp(x, y, 0.05) else { continue };
                    let Ok(e) = ex.warp_with_depth(x as f64, y as f64, exact[a][y * w + x] as f64) else { continue };
                    let visible = s.geometry.depth_at(cb, e.u, e.v).is_some_and(|z| (z - e.z).abs() < 1e-4 * e.z);
                    if visible && interior[b][e.v.round() as usize * w + e.u.round() as usize] {
                        let k = s.geometry.surface_at(ca, x as f64, y as f64).is_some_and(|k| k == curved);
                        errs[k as usize].push(((m.u - e.u).powi(2) + (m.v - e.v).powi(2)).sqrt());
                    }
                }
            }
        }
    }
    let within = |v: &[f64]| v.iter().filter(|&&e| e <= 0.1).count() as f64 / v.len() as f64;
    let all: Vec<f64> = errs.concat();
    for (name, v) in [("all", &all), ("planar", &errs[0]), ("curved", &errs[1])] {
        eprintln!(
            "{name}: {} matches, {:.3} % within 0.1 px, median {:.2e} px",
            v.len(),
            100.0 * within(v),
            median(v.to_vec())
        );
    }
    assert!(errs[0].len() > 20_000 && errs[1].len() > 2_000, "{} planar, {} curved", errs[0].len(), errs[1].len());
    for (name, v) in [("all", &all), ("planar", &errs[0]), ("curved", &errs[1])] {
        assert!(within(v) >= 0.99, "{name}: only {} within 0.1 px", within(v));
    }
    let t: Vec<_> = table.iter().map(|s| s.finish()).collect();
    let t0: Vec<_> = table_no_eps.iter().map(|s| s.finish()).collect();
    eprintln!("Table I: {t:?}\nwithout LoFTR's +1e-4: {t0:?}");
    for (row, row0) in t.iter().zip(&t0) {
        // Exact poses: every ground-truth match lies on its epipolar line up to rounding.
        assert!(row.epipolar < 1e-12, "{row:?}");
        assert!(row.matches > 10_000 && row.loftr_matches > 10_000);
        // LoFTR's f32 warp leaves them off the line by about 1e-4 / z (normalised): the division by
        // z + 1e-4 shrinks the projection towards pixel (0, 0). f32 rounding alone is far below.
        assert!(row.loftr_epipolar > 3e-6 && row.loftr_epipolar < 1e-4, "{row:?}");
        assert!(row0.loftr_epipolar < 0.1 * row.loftr_epipolar, "{row0:?}");
    }
    assert!(t[2].relative < t[0].relative, "plane depth is more consistent across views than alpha-blending");
}

#[test]
fn loftr_warp_follows_warp_kpts() {
    // Two cameras side by side (baseline 1 along x), a fronto-parallel plane at z = 4.
    let a = Camera::centered("a", 100, 80, 50.0, 50.0, I3, [0.0; 3]);
    let b = Camera::centered("b", 100, 80, 50.0, 50.0, I3, [-1.0, 0.0, 0.0]);
    let depth = vec![4.0f32; 100 * 80];
    let pair = Pair::new(DepthView { cam: &a, depth: &depth }, DepthView { cam: &b, depth: &depth });
    let e = pair.essential();
    // Without the +1e-4 it is the exact warp up to f32 rounding, on the epipolar line.
    let exact = corr::LoftrWarp::with_constants(&pair, 0.0, 0.2);
    let (u, v) = pair.warp_loftr(&exact, 30.0, 20.0).unwrap();
    assert!((u - 17.5).abs() < 1e-4 && (v - 20.0).abs() < 1e-4, "{u} {v}");
    // With it, (u, v) shrinks by z / (z + 1e-4) towards pixel (0, 0): v moves off its row by
    // 20 · 1e-4 / 4.0001 px, an epipolar error of that over fy (normalised).
    let lw = corr::LoftrWarp::new(&pair);
    let (u, v) = pair.warp_loftr(&lw, 30.0, 20.0).unwrap();
    let s = 4.0 / 4.0001;
    assert!((u as f64 - 17.5 * s).abs() < 2e-5 && (v as f64 - 20.0 * s).abs() < 2e-5, "{u} {v}");
    let epi = corr::symmetric_epipolar(&e, &a, &b, (30.0, 20.0), (u as f64, v as f64));
    let predicted = 20.0 * 1e-4 / 4.0001 / 50.0;
    assert!((epi - predicted).abs() < 0.05 * predicted, "{epi} vs {predicted}");
    // The same scene 10 times larger (depth and baseline): 10 times smaller error.
    let far = vec![40.0f32; 100 * 80];
    let b10 = Camera::centered("b", 100, 80, 50.0, 50.0, I3, [-10.0, 0.0, 0.0]);
    let p10 = Pair::new(DepthView { cam: &a, depth: &far }, DepthView { cam: &b10, depth: &far });
    let (u, v) = p10.warp_loftr(&corr::LoftrWarp::new(&p10), 30.0, 20.0).unwrap();
    let epi10 = corr::symmetric_epipolar(&p10.essential(), &a, &b10, (30.0, 20.0), (u as f64, v as f64));
    assert!((epi10 * 10.0 - predicted).abs() < 0.1 * predicted, "{epi10}");
    // The target depth is read at the truncated coordinates (17, not 17.5 rounded to 18) ...
    let mut hole = depth.clone();
    for y in 0..80 {
        hole[y * 100 + 17] = 0.0;
    }
    let ph = Pair::new(DepthView { cam: &a, depth: &depth }, DepthView { cam: &b, depth: &hole });
    assert_eq!(ph.warp_loftr(&lw, 30.0, 20.0), None);
    assert!(ph.warp(30, 20, 0.2).is_ok(), "our warp rounds");
    // ... consistency is relative to it (ε = 0.2), and keypoints must land strictly inside
    // (0 < u < w − 1: u = 0 is out).
    let near = vec![4.9f32; 100 * 80];
    let pn = Pair::new(DepthView { cam: &a, depth: &depth }, DepthView { cam: &b, depth: &near });
    assert!(pn.warp_loftr(&lw, 30.0, 20.0).is_some());
    let nearer = vec![5.1f32; 100 * 80];
    let pn = Pair::new(DepthView { cam: &a, depth: &depth }, DepthView { cam: &b, depth: &nearer });
    assert_eq!(pn.warp_loftr(&lw, 30.0, 20.0), None);
    let exact_edge = corr::LoftrWarp::with_constants(&pair, 0.0, 0.2);
    assert_eq!(pair.warp_loftr(&exact_edge, 12.5, 20.0), None, "12.5 rounds to 12, u = 0");
    assert!(pair.warp_loftr(&exact_edge, 13.0, 20.0).is_some());
    assert_eq!(pair.warp_loftr(&lw, 200.0, 20.0), None, "outside view a");
}

#[test]
fn curved_surfaces_get_gaussians_sized_from_their_curvature() {
    use matchgs_splat::synth::{ring_cameras, room_geometry, sizing};
    let cfg = SynthConfig { gaussians: 300_000, views: 12, ..Default::default() };
    let g = room_geometry(true);
    let cams = ring_cameras(&cfg);
    let sz = sizing(&g, &cams, &cfg).unwrap();
    let k = g.surfaces.len() - 1;
    assert!(g.is_curved(k) && !sz.capped);
    assert!((sz.bias_px[k] - 0.05).abs() < 1e-9, "{:?}", sz.bias_px);
    assert!(sz.sigmas[k] < 0.5 * sz.sigmas[0], "{:?}", sz.sigmas);
    assert!(sz.bias_px[..k].iter().all(|&b| b == 0.0));
    // The budget is kept.
    let s = room(&SynthConfig { sh_degree: 0, ..cfg.clone() }, None).unwrap();
    let n = s.gaussians.len() as f64;
    assert!((n / 300_000.0 - 1.0).abs() < 0.01, "{n}");
    // With a small budget the curved share is capped, and says so.
    let small = SynthConfig { gaussians: 50_000, ..cfg.clone() };
    let sz2 = sizing(&g, &cams, &small).unwrap();
    assert!(sz2.capped && sz2.bias_px[k] > 0.05);
    // 0 switches it off (one size everywhere, as without curved surfaces); bad targets are refused.
    let uniform = sizing(&g, &cams, &SynthConfig { curvature_bias_px: 0.0, ..cfg.clone() }).unwrap();
    assert!(uniform.sigmas.iter().all(|&x| (x - uniform.sigmas[0]).abs() < 1e-12));
    assert!(sizing(&g, &cams, &SynthConfig { curvature_bias_px: f64::NAN, ..cfg.clone() }).is_err());
    assert!(sizing(&g, &cams, &SynthConfig { curvature_bias_px: -1.0, ..cfg }).is_err());
}

#[test]
fn epipolar_error_measures_distance_to_the_epipolar_line() {
    // Two cameras side by side (baseline along x): epipolar lines are rows.
    let a = Camera::centered("a", 100, 80, 50.0, 50.0, I3, [0.0; 3]);
    let b = Camera::centered("b", 100, 80, 50.0, 50.0, I3, [-1.0, 0.0, 0.0]);
    let depth = vec![4.0f32; 100 * 80];
    let pair = Pair::new(DepthView { cam: &a, depth: &depth }, DepthView { cam: &b, depth: &depth });
    let m = pair.warp(30, 20, 0.01).unwrap();
    assert!((m.u - (30.0 - 50.0 / 4.0)).abs() < 1e-12 && (m.v - 20.0).abs() < 1e-12);
    let e = pair.essential();
    assert!(corr::symmetric_epipolar(&e, &a, &b, (30.0, 20.0), (m.u, m.v)) < 1e-15);
    // One pixel off the row = 1/fy in normalised coordinates.
    let off = corr::symmetric_epipolar(&e, &a, &b, (30.0, 20.0), (m.u, m.v + 1.0));
    assert!((off - 1.0 / 50.0).abs() < 1e-12, "{off}");
    // Depth consistency: a wrong target depth fails, occluded/outside pixels are reported.
    let near = vec![3.0f32; 100 * 80];
    let p2 = Pair::new(DepthView { cam: &a, depth: &depth }, DepthView { cam: &b, depth: &near });
    assert_eq!(p2.warp(30, 20, 0.05), Err(corr::Miss::Inconsistent));
    assert!(p2.warp(30, 20, 0.5).is_ok());
    assert_eq!(pair.warp(5, 20, 0.05), Err(corr::Miss::OutOfView));
    // u = x − 12.5 stays in view (u ≥ −0.5) from x = 12 on.
    assert_eq!(pair.overlap(0.05, 1), 88.0 / 100.0);
}

#[test]
fn novel_views_respect_the_bounds_and_the_seed() {
    let base = Camera::look_at("b", 320, 240, 250.0, [2.0, 0.0, 1.0], [0.0, 0.0, 0.5], [0.0, 0.0, -1.0]);
    let cfg = SamplingConfig::default();
    let mean_t = base.t().length();
    let mut rng = Rng::derive(7, 1, 2);
    let mut max_angle: f64 = 0.0;
    for _ in 0..500 {
        let n = views::sample_novel(&base, &cfg, mean_t, &mut rng, "n");
        let rel = n.r() * base.r().transpose();
        let angle = ((rel.x_axis.x + rel.y_axis.y + rel.z_axis.z - 1.0) * 0.5).clamp(-1.0, 1.0).acos().to_degrees();
        max_angle = max_angle.max(angle);
        assert!(angle <= 45.0 + 1e-9);
        assert!((n.c() - base.c()).length() <= 0.3 * mean_t + 1e-9);
        let s = n.fx / base.fx;
        assert!((0.85..=1.25).contains(&s) && (n.fy / base.fy - s).abs() < 1e-12);
        assert_eq!((n.cx, n.cy, n.width, n.height), (base.cx, base.cy, base.width, base.height));
        assert!(matchgs_splat::camera::orthonormality_error(&n.r()) < 1e-12);
    }
    assert!(max_angle > 40.0, "the whole range is used");
    let a = views::sample_novel(&base, &cfg, mean_t, &mut Rng::derive(7, 1, 3), "n");
    let b = views::sample_novel(&base, &cfg, mean_t, &mut Rng::derive(7, 1, 3), "n");
    let c = views::sample_novel(&base, &cfg, mean_t, &mut Rng::derive(8, 1, 3), "n");
    assert_eq!(a, b);
    assert_ne!(a, c);
}

#[test]
fn pre_rendering_check_rejects_outliers() {
    let (s, sc) = scene(40_000, true, 96, 72, 12);
    let mut r = Renderer::new();
    let extent = matchgs_splat::scene::camera_extent(&s.cameras);
    let mut stats = |c: &Camera| {
        let f = r.render(&sc, c, &RenderOptions::default(), None);
        views::check_stats(f, DepthMode::Plane, 0.5, 0.15 * extent)
    };
    let train: Vec<CheckStats> = s.cameras.iter().map(&mut stats).collect();
    let (mean, sd) = views::reference_stats(&train);
    for t in &train {
        assert!(views::rejected_on(t, &mean, &sd, 2.5).is_empty(), "{t:?}");
    }
    // Outside the room looking away: nothing to see.
    let away = Camera::look_at("x", 96, 72, 80.0, [0.0, 9.0, 1.0], [0.0, 20.0, 1.0], [0.0, 0.0, -1.0]);
    let sa = stats(&away);
    assert!(sa.valid_fraction < 0.01);
    assert!(views::rejected_on(&sa, &mean, &sd, 2.0).contains(&"valid_fraction"));
    // Nose against a wall (0.3 from it; near means closer than 0.15 × extent ≈ 0.5): every pixel near.
    let wall = Camera::look_at("w", 96, 72, 80.0, [3.7, 0.0, 1.0], [5.0, 0.0, 1.0], [0.0, 0.0, -1.0]);
    let sw = stats(&wall);
    assert!(sw.near_fraction > 0.9, "{sw:?}");
    assert!(views::rejected_on(&sw, &mean, &sd, 2.0).contains(&"near_fraction"));
}

#[test]
fn gaussian_features_layout() {
    use matchgs_splat::ply::Gaussians;
    let q = [-2.0f32, 0.0, 0.0, 2.0]; // unnormalised, w < 0
    let mut sh = [0f32; 4 * 3];
    for (k, v) in sh.iter_mut().enumerate() {
        *v = k as f32;
    }
    let g = Gaussians {
        sh_degree: 1,
        positions: vec![[1.0, 2.0, 3.0], [9.0, -1.0, 0.5]],
        opacity_logits: vec![0.0, 2.0],
        log_scales: vec![[0.0, 1.0f32.ln(), 0.5f32.ln()], [0.0; 3]],
        rotations: vec![q, [1.0, 0.0, 0.0, 0.0]],
        sh: sh.iter().chain(sh.iter()).copied().collect(),
    };
    let sc = Scene::from_gaussians(g);
    let f = features::gaussian_features(&sc, 2.0);
    assert_eq!(f.len(), 2 * features::FEATURE_DIM);
    let r = &f[..59];
    assert_eq!(&r[0..3], &[1.0, 2.0, 3.0]);
    assert_eq!(r[3], 0.5);
    assert_eq!(&r[4..16], &sh[..]);
    assert!(r[16..52].iter().all(|&v| v == 0.0), "bands above degree 1 are zero");
    assert_eq!(&r[52..55], &[0.5, 0.5, 0.25]);
    let s = std::f32::consts::FRAC_1_SQRT_2;
    assert!((r[55] - s).abs() < 1e-6 && r[56] == 0.0 && (r[58] + s).abs() < 1e-6, "unit quaternion with w >= 0");
    assert!((f[59 + 3] - 1.0 / (1.0 + (-2.0f32).exp())).abs() < 1e-7);
    let (vox, origin) = features::voxel_indices(&sc, 0.5);
    assert_eq!(origin, [1.0, -1.0, 0.5]);
    // Second Gaussian: (8, 0, 0) from the origin -> 16, 8, 4, 2 voxels along x.
    assert_eq!(&vox[12..24], &[16, 0, 0, 8, 0, 0, 4, 0, 0, 2, 0, 0]);
    assert_eq!(&vox[..3], &[0, 6, 5]);
}
