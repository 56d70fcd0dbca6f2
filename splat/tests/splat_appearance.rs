//! `--appearance`: relit colours in SH form, shading by the normal, shadows from shadow maps, and
//! the photometric camera response, on small hand-made scenes.

use matchgs_splat::appearance::{self, AppearanceConfig, Light, LightState, Lights, Shader, ViewAppearance};
use matchgs_splat::ply::{Gaussians, SH_C0};
use matchgs_splat::render::{eval_sh, RenderOptions, Renderer};
use matchgs_splat::rng::Rng;
use matchgs_splat::{Camera, Frame, Scene};

const GREY: f32 = 0.6;

/// A rectangle of flat Gaussians (grey) with `n` = +z or +x as its normal: centre `c`, half sides
/// `hu`, `hv` along the two in-plane axes, spacing `s`.
fn plane(g: &mut Gaussians, c: [f32; 3], normal_x: bool, hu: f32, hv: f32, s: f32) {
    let (nu, nv) = ((2.0 * hu / s).round() as i32, (2.0 * hv / s).round() as i32);
    // Rotation taking the smallest axis (z) to +x: 90° about y.
    let q = if normal_x {
        [std::f32::consts::FRAC_1_SQRT_2, 0.0, std::f32::consts::FRAC_1_SQRT_2, 0.0]
    } else {
        [1.0, 0.0, 0.0, 0.0]
    };
    for i in 0..=nu {
        for j in 0..=nv {
            let (a, b) = (-hu + i as f32 * s, -hv + j as f32 * s);
            let p = if normal_x { [c[0], c[1] + a, c[2] + b] } else { [c[0] + a, c[1] + b, c[2]] };
            g.positions.push(p);
            g.opacity_logits.push((0.99f32 / 0.01).ln());
            g.log_scales.push([(0.8 * s).ln(), (0.8 * s).ln(), (0.02 * s).ln()]);
            g.rotations.push(q);
            g.sh.extend([(GREY - 0.5) / SH_C0; 3]);
        }
    }
}

fn scene_of(build: impl FnOnce(&mut Gaussians)) -> Scene {
    let mut g = Gaussians { sh_degree: 0, ..Default::default() };
    build(&mut g);
    Scene::from_gaussians(g)
}

fn sun(direction: [f64; 3], ambient: f64) -> LightState {
    let l = glam::DVec3::from(direction).normalize();
    LightState { light: Light::Sun { direction: l.into() }, ambient }
}

fn lights(states: Vec<LightState>) -> Lights {
    Lights { up: [0.0, 0.0, 1.0], center: [0.0, 0.0, 0.4], radius: 1.6, states }
}

fn opts(threads: usize) -> RenderOptions {
    RenderOptions { threads, ..RenderOptions::default() }
}

/// Mean red value of the pixels of `f` where `pick(world normal)` holds (alpha ≥ 0.9).
fn mean_where(cam: &Camera, unlit: &Frame, lit: &Frame, pick: impl Fn([f64; 3]) -> bool) -> (f64, usize) {
    let r = cam.r().transpose();
    let (mut s, mut n) = (0.0, 0);
    for p in 0..unlit.width * unlit.height {
        if unlit.alpha[p] < 0.9 {
            continue;
        }
        let nc = unlit.normal(p);
        let nw = r * glam::DVec3::new(nc[0] as f64, nc[1] as f64, nc[2] as f64);
        if pick(nw.into()) {
            s += lit.color[p * 3] as f64;
            n += 1;
        }
    }
    (s / n.max(1) as f64, n)
}

#[test]
fn a_surface_facing_the_light_is_brighter() {
    let scene = scene_of(|g| {
        plane(g, [0.0, 0.0, 0.0], false, 1.0, 1.0, 0.02);
        plane(g, [1.0, 0.0, 0.5], true, 1.0, 0.5, 0.02);
    });
    let cam = Camera::look_at("c", 96, 72, 60.0, [-1.0, 0.0, 1.5], [0.6, 0.0, 0.2], [0.0, 0.0, -1.0]);
    let mut r = Renderer::new();
    let unlit = r.render(&scene, &cam, &opts(2), None).clone();
    // State 0: the sun overhead lights the floor; state 1: low, from the camera's side, the wall.
    let cfg = AppearanceConfig { shadows: false, ..AppearanceConfig::on() };
    let (a, low) = (0.3, [-1.0, 0.0, 0.2]);
    let mut sh = Shader::new(&scene, lights(vec![sun([0.0, 0.0, 1.0], a), sun(low, a)]), &cfg, &opts(2));
    let mut means = Vec::new();
    for state in 0..2 {
        let shaded = sh.shaded_sh(&scene, state, cam.c()).to_vec();
        let lit = r.render_sh(&scene, &shaded, &cam, &opts(2), None).clone();
        assert_eq!(lit.depth_plane, unlit.depth_plane, "relighting changes the colours only");
        assert_eq!(lit.alpha, unlit.alpha);
        let (floor, nf) = mean_where(&cam, &unlit, &lit, |n| n[2].abs() > 0.9);
        let (wall, nw) = mean_where(&cam, &unlit, &lit, |n| n[0].abs() > 0.9);
        assert!(nf > 300 && nw > 300, "both surfaces in view: {nf} {nw}");
        means.push((floor, wall));
    }
    let cos_floor = 0.2 / (1.04f64).sqrt();
    let cos_wall = 1.0 / (1.04f64).sqrt();
    let expect = [(1.0, a), (a + (1.0 - a) * cos_floor, a + (1.0 - a) * cos_wall)];
    for (k, ((floor, wall), (ef, ew))) in means.iter().zip(expect).enumerate() {
        eprintln!("state {k}: floor {floor:.4} (expected {:.4}), wall {wall:.4} (expected {:.4})", ef * 0.6, ew * 0.6);
        assert!((floor / (GREY as f64 * ef) - 1.0).abs() < 0.05, "state {k}: floor {floor}");
        assert!((wall / (GREY as f64 * ew) - 1.0).abs() < 0.05, "state {k}: wall {wall}");
    }
    assert!(means[0].0 > 2.0 * means[0].1, "overhead sun: the floor is the brighter surface");
    assert!(means[1].1 > 1.5 * means[1].0, "low sun facing the wall: the wall is the brighter surface");
}

#[test]
fn a_region_behind_an_occluder_is_in_shadow() {
    let scene = scene_of(|g| {
        plane(g, [0.0, 0.0, 0.0], false, 1.0, 1.0, 0.02);
        plane(g, [0.0, 0.0, 0.5], false, 0.3, 0.3, 0.02);
    });
    let floor_n = 101 * 101;
    let a = 0.3;
    let cfg = AppearanceConfig { shadow_map_size: 256, ..AppearanceConfig::on() };
    let shadowed = Shader::new(&scene, lights(vec![sun([0.0, 0.0, 1.0], a)]), &cfg, &opts(2));
    let vis = &shadowed.visibility[0];
    let (mut under, mut open) = (Vec::new(), Vec::new());
    for (g, p) in scene.positions.iter().enumerate() {
        let m = p[0].abs().max(p[1].abs());
        if g < floor_n && m < 0.2 {
            under.push(vis[g]);
        } else if g >= floor_n || m > 0.5 {
            open.push(vis[g]);
        }
    }
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
    eprintln!("visibility under the occluder {:.3}, elsewhere {:.3}", mean(&under), mean(&open));
    assert!(under.iter().all(|&v| v == 0.0), "the floor under the occluder is in shadow");
    assert!(open.iter().all(|&v| v == 1.0), "the occluder and the open floor are lit");

    // The same thread-independence as the renderer.
    let one = Shader::new(&scene, lights(vec![sun([0.0, 0.0, 1.0], a)]), &cfg, &opts(1));
    assert_eq!(one.visibility, shadowed.visibility);

    // Rendered from low at the side: the floor below the occluder is darker with shadows on, the
    // open floor is the same, and the geometry is identical.
    let cam = Camera::look_at("c", 96, 72, 80.0, [2.0, 0.0, 0.4], [0.0, 0.0, 0.0], [0.0, 0.0, -1.0]);
    let off = AppearanceConfig { shadows: false, ..cfg.clone() };
    let mut unshadowed = Shader::new(&scene, lights(vec![sun([0.0, 0.0, 1.0], a)]), &off, &opts(2));
    let mut shadowed = shadowed;
    let mut r = Renderer::new();
    let sh_on = shadowed.shaded_sh(&scene, 0, cam.c()).to_vec();
    let on = r.render_sh(&scene, &sh_on, &cam, &opts(2), None).clone();
    let sh_off = unshadowed.shaded_sh(&scene, 0, cam.c()).to_vec();
    let no = r.render_sh(&scene, &sh_off, &cam, &opts(2), None).clone();
    assert_eq!(on.depth_plane, no.depth_plane);
    let px = |x: [f64; 3], f: &Frame| {
        let (u, v) = cam.project_cam(cam.world_to_cam(x.into()));
        let (u, v) = (u.round() as usize, v.round() as usize);
        f.color[(v * f.width + u) * 3] as f64
    };
    let (below_on, below_off) = (px([0.0, 0.0, 0.0], &on), px([0.0, 0.0, 0.0], &no));
    let (open_on, open_off) = (px([0.8, 0.0, 0.0], &on), px([0.8, 0.0, 0.0], &no));
    eprintln!("below the occluder {below_on:.3} (no shadows {below_off:.3}); open floor {open_on:.3} ({open_off:.3})");
    assert!((below_on - GREY as f64 * a).abs() < 0.02, "shadowed floor at the ambient level: {below_on}");
    assert!((below_off - GREY as f64).abs() < 0.02 && (open_on - open_off).abs() < 1e-6);
}

#[test]
fn scaling_sh_scales_the_colour() {
    let mut rng = Rng::new(5);
    let coeffs = 16;
    let sh: Vec<f32> = (0..4 * coeffs * 3).map(|_| 0.3 * rng.normal() as f32).collect();
    let s = [0.25f32, 0.7, 1.0, 1.6];
    let mut out = Vec::new();
    appearance::scale_sh(&sh, coeffs, &s, &mut out);
    for g in 0..4 {
        let d = rng.unit_vector();
        let dir = [d[0] as f32, d[1] as f32, d[2] as f32];
        let k = coeffs * 3;
        // eval_sh clamps at 0 after adding 0.5; scaling by s > 0 commutes with that clamp.
        let (a, b) = (eval_sh(3, &sh[g * k..(g + 1) * k], dir), eval_sh(3, &out[g * k..(g + 1) * k], dir));
        for c in 0..3 {
            assert!((b[c] - s[g] * a[c]).abs() < 1e-5, "Gaussian {g} channel {c}: {} vs {}", b[c], s[g] * a[c]);
        }
    }
}

fn plain(exposure: f64) -> ViewAppearance {
    ViewAppearance {
        light_state: 0,
        light_kind: "sun".into(),
        ambient: 0.3,
        exposure,
        white_balance: [1.0; 3],
        gamma: 1.0,
        blur_sigma: 0.0,
        noise_shot: 0.0,
        noise_read: 0.0,
    }
}

#[test]
fn exposure_white_balance_blur_and_noise() {
    let (w, h) = (64, 48);
    let mut rng = Rng::new(1);
    let img: Vec<f32> = (0..w * h * 3).map(|_| rng.range(0.0, 0.4) as f32).collect();
    let mean = |v: &[f32], c: usize| v.iter().skip(c).step_by(3).map(|&x| x as f64).sum::<f64>() / (w * h) as f64;
    // Exposure gain scales the mean (nothing clips below 1).
    let out = appearance::photometric(&img, w, h, &plain(2.0), &mut Rng::new(0));
    for c in 0..3 {
        assert!((mean(&out, c) / mean(&img, c) - 2.0).abs() < 1e-5);
    }
    // White balance: per-channel gains.
    let wb = ViewAppearance { white_balance: [1.2, 1.0, 0.8], ..plain(1.0) };
    let out = appearance::photometric(&img, w, h, &wb, &mut Rng::new(0));
    assert!((mean(&out, 0) / mean(&img, 0) - 1.2).abs() < 1e-5 && (mean(&out, 2) / mean(&img, 2) - 0.8).abs() < 1e-5);
    // Gamma: c^γ.
    let g = ViewAppearance { gamma: 0.5, ..plain(1.0) };
    let out = appearance::photometric(&img, w, h, &g, &mut Rng::new(0));
    assert!((out[7] - img[7].sqrt()).abs() < 1e-6);
    // Blur keeps the mean of a checkerboard and lowers its contrast.
    let check: Vec<f32> =
        (0..w * h * 3).map(|i| if ((i / 3) % w + (i / 3) / w) % 2 == 0 { 0.2 } else { 0.6 }).collect();
    let b = ViewAppearance { blur_sigma: 1.0, ..plain(1.0) };
    let out = appearance::photometric(&check, w, h, &b, &mut Rng::new(0));
    assert!((mean(&out, 0) - mean(&check, 0)).abs() < 2e-3);
    let p = (20 * w + 20) * 3;
    assert!((out[p] - 0.4).abs() < 0.05, "a blurred checkerboard is nearly flat: {}", out[p]);
    // Noise: σ² = shot²·c + read² around a flat 0.5.
    let flat = vec![0.5f32; w * h * 3];
    let n = ViewAppearance { noise_shot: 0.04, noise_read: 0.01, ..plain(1.0) };
    let out = appearance::photometric(&flat, w, h, &n, &mut Rng::new(3));
    let var = out.iter().map(|&x| (x as f64 - 0.5).powi(2)).sum::<f64>() / out.len() as f64;
    let expect = 0.04f64.powi(2) * 0.5 + 0.01f64.powi(2);
    assert!((var / expect - 1.0).abs() < 0.1, "noise variance {var} vs {expect}");
    // The same stream gives the same image.
    assert_eq!(out, appearance::photometric(&flat, w, h, &n, &mut Rng::new(3)));
}

#[test]
fn knobs_are_checked_with_the_flag_named() {
    let on = AppearanceConfig::on();
    assert!(on.validate().is_ok() && AppearanceConfig::default().is_default() && !on.is_default());
    let cases: Vec<(AppearanceConfig, &str)> = vec![
        (AppearanceConfig { light_states: 0, ..on.clone() }, "--light-states"),
        (AppearanceConfig { exposure: [0.0, 2.0], ..on.clone() }, "--exposure-range"),
        (AppearanceConfig { exposure: [2.0, 1.0], ..on.clone() }, "--exposure-range"),
        (AppearanceConfig { noise_max: f64::NAN, ..on.clone() }, "--noise-max"),
        (AppearanceConfig { blur_max: 100.0, ..on.clone() }, "--blur-max"),
        (AppearanceConfig { ambient: [0.5, 1.5], ..on.clone() }, "--ambient-range"),
        (AppearanceConfig { gamma: [f64::INFINITY, 1.0], ..on.clone() }, "--gamma-range"),
        (AppearanceConfig { shadow_map_size: 4, ..on.clone() }, "--shadow-map-size"),
    ];
    for (c, flag) in cases {
        let e = c.validate().unwrap_err().0;
        assert!(e.starts_with(flag), "{e}");
    }
}

/// Writes `docs/img/appearance.png` (run with `--ignored`): one view of the procedural room unlit
/// and under four lighting states with their camera responses.
#[test]
#[ignore]
fn docs_picture() {
    use matchgs_splat::image_io::Rgb8;
    use matchgs_splat::synth::{self, SynthConfig};
    let (tw, th) = (160u32, 120u32);
    let cfg = SynthConfig { gaussians: 200_000, views: 12, width: tw, height: th, sh_degree: 1, ..Default::default() };
    let s = synth::room(&cfg, None).unwrap();
    let scene = Scene::from_gaussians(s.gaussians);
    let ap = AppearanceConfig::on();
    let lights = appearance::draw_lights(&ap, 0, &scene, &s.cameras);
    let mut sh = Shader::new(&scene, lights.clone(), &ap, &opts(0));
    let cam = &s.cameras[3];
    let mut r = Renderer::new();
    let (tw, th) = (tw as usize, th as usize);
    let mut sheet = Rgb8::new(3 * tw, 2 * th, [0; 3]);
    let f = r.render(&scene, cam, &opts(0), None);
    let mut tile = Rgb8::from_f32(f.width, f.height, &f.color);
    tile.text(4, 4, "unlit", [255, 255, 0]);
    sheet.blit(&tile, 0, 0);
    for k in 0..5 {
        // Views 0.. of a dataset draw their own states; show the first view drawing each state.
        let (va, mut rng) = (0..200)
            .map(|v| appearance::draw_view(&ap, &lights, 0, v))
            .filter(|(va, _)| va.light_state == k % lights.states.len())
            .nth(k / lights.states.len())
            .unwrap();
        let shaded = sh.shaded_sh(&scene, va.light_state, cam.c()).to_vec();
        let f = r.render_sh(&scene, &shaded, cam, &opts(0), None);
        let mut tile =
            Rgb8::from_f32(f.width, f.height, &appearance::photometric(&f.color, f.width, f.height, &va, &mut rng));
        let label = format!("{} {} x{:.2} s{:.2}", va.light_state, va.light_kind, va.exposure, va.blur_sigma);
        tile.text(4, 4, &label, [255, 255, 0]);
        sheet.blit(&tile, ((k + 1) % 3) * tw, ((k + 1) / 3) * th);
    }
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/img/appearance.png");
    sheet.write_png(&p).unwrap();
}
