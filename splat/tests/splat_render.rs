//! The fast renderer against the scalar reference, thread-count invariance, and INRIA semantics on
//! hand-computable cases.

use matchgs_splat::camera::Camera;
use matchgs_splat::render::{reference, Features, Frame, RenderOptions, Renderer};
use matchgs_splat::scene::Scene;
use matchgs_splat::synth::random_gaussians;

fn test_camera(w: u32, h: u32) -> Camera {
    Camera::look_at("t", w, h, 0.9 * w as f64, [0.1, -0.2, 0.0], [0.0, 0.0, 3.0], [0.0, 1.0, 0.0])
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

fn compare(fast: &Frame, slow: &Frame) -> f32 {
    let mut m: f32 = 0.0;
    for (a, b) in [
        (&fast.color, &slow.color),
        (&fast.alpha, &slow.alpha),
        (&fast.depth_alpha, &slow.depth_alpha),
        (&fast.depth_dominant, &slow.depth_dominant),
        (&fast.depth_plane, &slow.depth_plane),
        (&fast.normal_sum, &slow.normal_sum),
        (&fast.dist_sum, &slow.dist_sum),
        (&fast.features, &slow.features),
    ] {
        m = m.max(max_diff(a, b));
    }
    m
}

#[test]
fn fast_renderer_equals_reference() {
    for (seed, degree, n, w, h) in
        [(1u64, 0u32, 400usize, 61u32, 47u32), (2, 1, 900, 80, 64), (3, 2, 700, 97, 33), (4, 3, 1500, 128, 96)]
    {
        let scene = Scene::from_gaussians(random_gaussians(n, degree, 1.2, seed));
        let cam = test_camera(w, h);
        let fdim = 5;
        let feats: Vec<f32> = (0..n * fdim).map(|i| ((i * 7919) % 101) as f32 / 50.0 - 1.0).collect();
        let f = Some(Features { data: &feats, dim: fdim });
        let opts = RenderOptions { background: [0.2, 0.5, 0.9], threads: 2, ..Default::default() };
        let slow = reference::render(&scene, &cam, &opts, f);
        let mut r = Renderer::new();
        for scalar_kernel in [false, true] {
            let o = RenderOptions { scalar_kernel, ..opts.clone() };
            let fast = r.render(&scene, &cam, &o, f).clone();
            let d = compare(&fast, &slow);
            eprintln!(
                "seed {seed} scalar {scalar_kernel}: max |fast - reference| = {d:e}, blended {}",
                fast.stats.blended
            );
            assert!(d <= 1e-4, "seed {seed}: max diff {d}");
            assert_eq!(fast.contributed, slow.contributed);
            assert_eq!(fast.stats, slow.stats);
            assert!(fast.stats.blended > 1000);
        }
    }
}

#[test]
fn output_is_identical_for_any_thread_count_and_buffer_reuse() {
    let scene = Scene::from_gaussians(random_gaussians(3000, 3, 1.5, 42));
    let cam = test_camera(150, 110);
    let mut r = Renderer::new();
    let base = r.render(&scene, &cam, &RenderOptions { threads: 1, ..Default::default() }, None).clone();
    for threads in [2, 3, 4, 7] {
        // Render a different size in between: reused buffers must not leak into the next frame.
        r.render(&scene, &test_camera(33, 71), &RenderOptions { threads, ..Default::default() }, None);
        let f = r.render(&scene, &cam, &RenderOptions { threads, ..Default::default() }, None);
        assert_eq!(f.color, base.color, "threads {threads}");
        assert_eq!(f.depth_plane, base.depth_plane);
        assert_eq!(f.depth_alpha, base.depth_alpha);
        assert_eq!(f.depth_dominant, base.depth_dominant);
        assert_eq!(f.normal_sum, base.normal_sum);
        assert_eq!(f.contributed, base.contributed);
        assert_eq!(f.stats, base.stats);
    }
}

fn one_gaussian(pos: [f32; 3], scales: [f32; 3], opacity: f32, rgb: [f32; 3]) -> Scene {
    use matchgs_splat::ply::{Gaussians, SH_C0};
    let g = Gaussians {
        sh_degree: 0,
        positions: vec![pos],
        opacity_logits: vec![(opacity / (1.0 - opacity)).ln()],
        log_scales: vec![scales.map(f32::ln)],
        rotations: vec![[1.0, 0.0, 0.0, 0.0]],
        sh: rgb.iter().map(|c| (c - 0.5) / SH_C0).collect(),
    };
    Scene::from_gaussians(g)
}

#[test]
fn single_gaussian_matches_the_inria_formulas() {
    let (w, h, f) = (64u32, 32u32, 100.0);
    let cam = Camera::centered("c", w, h, f, f, glam::DMat3::IDENTITY.to_cols_array_2d(), [0.0; 3]);
    let z = 5.0f32;
    let mx = 3.0f32;
    let s = (15.7f32).sqrt() * z / f as f32;
    let eps = 1e-3f32;
    let xw = (mx - 31.5) / f as f32 * z;
    let scene = one_gaussian([xw, 0.0, z], [s, s, eps], 0.99, [0.8, 0.4, 0.1]);
    let bg = [0.1, 0.2, 0.3];
    let opts = RenderOptions { background: bg, threads: 1, ..Default::default() };
    let frame = Renderer::new().render(&scene, &cam, &opts, None).clone();
    // Expected 2D covariance: J Σ Jᵀ + 0.3 I with J at the mean.
    let (fx, tx) = (f as f32, xw);
    let j00 = fx / z;
    let j02 = -fx * tx / (z * z);
    let a = j00 * j00 * s * s + j02 * j02 * eps * eps + 0.3;
    let c = (fx / z) * (fx / z) * s * s + 0.3;
    // λmax with INRIA's 0.1 floor under the square root (a ≈ c here, so the floor decides).
    let mid = 0.5 * (a + c);
    let radius = (3.0 * (mid + (mid * mid - a * c).max(0.1).sqrt()).sqrt()).ceil();
    assert_eq!(radius, 13.0);
    assert_eq!(((mx + radius + 15.0) / 16.0) as i32, 1, "the tile rectangle ends at tile 0");
    let row = 15usize; // v = 15, mean at 15.5
    for x in [0usize, 3, 8, 15, 16, 20] {
        let (dx, dy) = (mx - x as f32, 15.5 - row as f32);
        let power = -0.5 * (dx * dx / a + dy * dy / c);
        let alpha = (0.99 * power.exp()).min(0.99);
        let p = row * w as usize + x;
        let got = &frame.color[p * 3..p * 3 + 3];
        // Pixel 16 is in tile 1, outside INRIA's 3σ tile rectangle: no contribution although
        // its alpha (≈ 0.005) is above 1/255.
        let blended = x < 16 && alpha >= 1.0 / 255.0;
        if x == 16 {
            assert!(alpha > 1.0 / 255.0);
        }
        for k in 0..3 {
            let rgb = [0.8, 0.4, 0.1][k];
            let want = if blended { rgb * alpha + (1.0 - alpha) * bg[k] } else { bg[k] };
            assert!((got[k] - want).abs() < 2e-5, "x {x} channel {k}: {} vs {want}", got[k]);
        }
        if blended {
            assert!((frame.alpha[p] - alpha).abs() < 1e-5);
            assert!((frame.depth_alpha[p] - z * alpha).abs() < 1e-4);
            // A fronto-parallel plane Gaussian gives the exact plane depth whatever its alpha.
            assert!((frame.depth_plane[p] - z).abs() < 1e-5, "{}", frame.depth_plane[p]);
            assert_eq!(frame.depth_dominant[p], if alpha >= 0.5 { z } else { 0.0 });
            let n = frame.normal(p);
            assert!((n[2] + 1.0).abs() < 1e-6, "normal faces the camera");
        } else {
            assert_eq!(frame.alpha[p], 0.0);
            assert_eq!(frame.depth_plane[p], 0.0);
        }
    }
    // Near cull at z = 0.2.
    let near = one_gaussian([0.0, 0.0, 0.19], [0.1, 0.1, 0.1], 0.9, [1.0; 3]);
    assert_eq!(Renderer::new().render(&near, &cam, &opts, None).stats.projected, 0);
}

#[test]
fn saturation_stops_before_the_gaussian_that_would_cross_1e_4() {
    // Ten opaque (α = 0.99 after the cap) fronto-parallel Gaussians in a row: T goes 1, 0.01, 1e-4...
    use matchgs_splat::ply::Gaussians;
    let cam = Camera::centered("c", 16, 16, 50.0, 50.0, glam::DMat3::IDENTITY.to_cols_array_2d(), [0.0; 3]);
    let mut g = Gaussians { sh_degree: 0, ..Default::default() };
    for k in 0..10 {
        g.positions.push([0.0, 0.0, 1.0 + k as f32 * 0.1]);
        g.opacity_logits.push(10.0);
        g.log_scales.push([1.0f32.ln(), 1.0f32.ln(), 0.001f32.ln()]);
        g.rotations.push([1.0, 0.0, 0.0, 0.0]);
        g.sh.extend([1.0, 1.0, 1.0]);
    }
    let scene = Scene::from_gaussians(g);
    let f = Renderer::new().render(&scene, &cam, &RenderOptions::default(), None).clone();
    let p = 7 * 16 + 7;
    // First blend: T = 1 - 0.99 (f32); the second would give T·(1-α) ≈ 9.99998e-5 < 1e-4, so the
    // loop stops before blending it.
    let t = 1.0 - f.alpha[p];
    assert_eq!(t, 1.0 - 0.99f32, "only the first Gaussian is blended");
    assert!(f.stats.blended <= 2 * 256);
    let r = reference::render(&scene, &cam, &RenderOptions::default(), None);
    assert_eq!(r.alpha, f.alpha);
}

#[test]
fn procedural_scene_fast_equals_reference() {
    use matchgs_splat::synth::{room, SynthConfig};
    let cfg = SynthConfig {
        gaussians: 6000,
        views: 3,
        width: 72,
        height: 56,
        sh_degree: 2,
        sh_noise: 0.2,
        ..Default::default()
    };
    let s = room(&cfg, None).unwrap();
    let scene = Scene::from_gaussians(s.gaussians);
    let opts = RenderOptions { threads: 2, ..Default::default() };
    let mut r = Renderer::new();
    for cam in &s.cameras {
        let fast = r.render(&scene, cam, &opts, None).clone();
        let slow = reference::render(&scene, cam, &opts, None);
        assert!(compare(&fast, &slow) <= 1e-4);
        assert!(fast.alpha.iter().sum::<f32>() > 0.9 * fast.alpha.len() as f32);
    }
}

#[test]
fn sh_evaluation_matches_direct_formulas() {
    use matchgs_splat::render::eval_sh;
    let dir = [0.48f32, -0.6, 0.64];
    let mut sh = vec![0f32; 16 * 3];
    // Coefficient k of channel c = k + 0.1 c.
    for k in 0..16 {
        for c in 0..3 {
            sh[k * 3 + c] = (k as f32 + 0.1 * c as f32) * 0.05;
        }
    }
    let [x, y, z] = dir.map(|v| v as f64);
    let c0 = 0.28209479177387814;
    let c1 = 0.4886025119029199;
    for c in 0..3 {
        let s = |k: usize| sh[k * 3 + c] as f64;
        let d0 = c0 * s(0);
        let d1 = d0 - c1 * y * s(1) + c1 * z * s(2) - c1 * x * s(3);
        let d2 = d1 + 1.0925484305920792 * x * y * s(4) - 1.0925484305920792 * y * z * s(5)
            + 0.31539156525252005 * (2.0 * z * z - x * x - y * y) * s(6)
            - 1.0925484305920792 * x * z * s(7)
            + 0.5462742152960396 * (x * x - y * y) * s(8);
        let d3 = d2 - 0.5900435899266435 * y * (3.0 * x * x - y * y) * s(9) + 2.890611442640554 * x * y * z * s(10)
            - 0.4570457994644658 * y * (4.0 * z * z - x * x - y * y) * s(11)
            + 0.3731763325901154 * z * (2.0 * z * z - 3.0 * x * x - 3.0 * y * y) * s(12)
            - 0.4570457994644658 * x * (4.0 * z * z - x * x - y * y) * s(13)
            + 1.445305721320277 * z * (x * x - y * y) * s(14)
            - 0.5900435899266435 * x * (x * x - 3.0 * y * y) * s(15);
        for (deg, want) in [(0, d0), (1, d1), (2, d2), (3, d3)] {
            let got = eval_sh(deg, &sh, dir)[c] as f64;
            assert!((got - (want + 0.5).max(0.0)).abs() < 1e-6, "degree {deg} channel {c}");
        }
    }
    // Clamped at 0 from below only.
    let neg = vec![-10.0f32; 3];
    assert_eq!(eval_sh(0, &neg, dir), [0.0; 3]);
    let big = vec![10.0f32; 3];
    assert!(eval_sh(0, &big, dir)[0] > 2.0);
}
