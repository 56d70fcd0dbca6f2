//! Procedural scenes: flat Gaussians on analytic surfaces (rectangles, boxes, spheres) textured with
//! photographs, plus their exact geometry (for analytic depth and correspondences), and random
//! Gaussian clouds for renderer tests.
//!
//! Every Gaussian sits exactly on its surface with the surface normal as its smallest axis (scale
//! `flatness` × the tangential scale), so the PGSR plane of a Gaussian on a plane *is* that plane.
//!
//! On a curved surface the tangent planes only approximate it: a surface point at tangential
//! distance r from a Gaussian's centre lies r²κ/2 behind that Gaussian's plane (κ = 1/R on a sphere),
//! and blending the plane equations with footprint weights (`E[r²] = 2σ²` for a 2-D Gaussian
//! footprint) moves PGSR's depth towards the camera by about δ = σ²κ. So curved surfaces get smaller
//! Gaussians, sized from their curvature: σ² ≤ b·z / (f·κ) keeps δ, seen from the nearest training
//! camera (distance z, focal f px), below b pixels ([`SynthConfig::curvature_bias_px`]). The planar
//! surfaces share what is left of the Gaussian budget.

use serde::{Deserialize, Serialize};

use super::camera::Camera;
use super::image_io::Texture;
use glam::{DMat3, DVec3};

use super::camera::mat_to_quat;
use super::ply::{sh_coeffs, Gaussians, SH_C0};
use super::rng::Rng;
use super::{serr, Result};

/// An analytic surface.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Surface {
    /// A rectangle `center + a·u + b·v`, `|a| ≤ half[0]`, `|b| ≤ half[1]`; u ⟂ v unit vectors.
    Rect {
        center: DVec3,
        u: DVec3,
        v: DVec3,
        half: [f64; 2],
        texture: usize,
    },
    Sphere {
        center: DVec3,
        radius: f64,
        texture: usize,
    },
}

impl Surface {
    fn area(&self) -> f64 {
        match self {
            Surface::Rect { half, .. } => 4.0 * half[0] * half[1],
            Surface::Sphere { radius, .. } => 4.0 * std::f64::consts::PI * radius * radius,
        }
    }

    /// Largest principal curvature (0 on a plane).
    pub fn curvature(&self) -> f64 {
        match self {
            Surface::Rect { .. } => 0.0,
            Surface::Sphere { radius, .. } => 1.0 / radius,
        }
    }

    /// Distance from `p` to the nearest point of the surface.
    fn distance(&self, p: DVec3) -> f64 {
        match self {
            Surface::Rect { center, u, v, half, .. } => {
                let d = p - *center;
                let a = d.dot(*u).clamp(-half[0], half[0]);
                let b = d.dot(*v).clamp(-half[1], half[1]);
                (d - (*u * a + *v * b)).length()
            }
            Surface::Sphere { center, radius, .. } => ((p - *center).length() - radius).abs(),
        }
    }

    /// Nearest hit `t > tmin` of the ray `o + t·d`.
    fn intersect(&self, o: DVec3, d: DVec3, tmin: f64) -> Option<f64> {
        match self {
            Surface::Rect { center, u, v, half, .. } => {
                let n = u.cross(*v);
                let den = n.dot(d);
                if den.abs() < 1e-15 {
                    return None;
                }
                let t = n.dot(*center - o) / den;
                if t <= tmin {
                    return None;
                }
                let p = o + d * t - *center;
                (p.dot(*u).abs() <= half[0] && p.dot(*v).abs() <= half[1]).then_some(t)
            }
            Surface::Sphere { center, radius, .. } => {
                let oc = o - *center;
                let a = d.dot(d);
                let b = oc.dot(d);
                let c = oc.dot(oc) - radius * radius;
                let disc = b * b - a * c;
                if disc < 0.0 {
                    return None;
                }
                let s = disc.sqrt();
                let t0 = (-b - s) / a;
                let t1 = (-b + s) / a;
                if t0 > tmin {
                    Some(t0)
                } else if t1 > tmin {
                    Some(t1)
                } else {
                    None
                }
            }
        }
    }
}

/// The exact geometry of a procedural scene.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Geometry {
    pub surfaces: Vec<Surface>,
    /// The largest tangential standard deviation of the Gaussians placed on the surfaces (world
    /// units): their soft edges extend about this far past the analytic silhouettes.
    #[serde(default)]
    pub sigma: Option<f64>,
    /// Per surface (same order as `surfaces`), when they differ (curved surfaces get smaller ones).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub sigmas: Vec<f64>,
}

impl Geometry {
    /// Adds an oriented box as six rectangles: `rotation` columns are the box axes.
    pub fn add_box(&mut self, center: DVec3, rotation: DMat3, half: DVec3, texture: usize) {
        let axis = |k: usize| rotation.col(k);
        for k in 0..3 {
            let (a, b) = ((k + 1) % 3, (k + 2) % 3);
            for sgn in [-1.0, 1.0] {
                self.surfaces.push(Surface::Rect {
                    center: center + axis(k) * (sgn * half[k]),
                    u: axis(a),
                    v: axis(b),
                    half: [half[a], half[b]],
                    texture,
                });
            }
        }
    }

    /// Distance along `d` (not necessarily unit) to the nearest surface.
    pub fn raycast(&self, o: DVec3, d: DVec3) -> Option<f64> {
        self.hit(o, d).map(|h| h.0)
    }

    /// Nearest hit: distance along `d` and the surface index.
    pub fn hit(&self, o: DVec3, d: DVec3) -> Option<(f64, usize)> {
        let mut best: Option<(f64, usize)> = None;
        for (k, s) in self.surfaces.iter().enumerate() {
            if let Some(t) = s.intersect(o, d, 1e-9) {
                if best.is_none_or(|b| t < b.0) {
                    best = Some((t, k));
                }
            }
        }
        best
    }

    /// Whether surface `k` is curved (a sphere), where plane Gaussians only approximate the surface.
    pub fn is_curved(&self, k: usize) -> bool {
        matches!(self.surfaces.get(k), Some(Surface::Sphere { .. }))
    }

    /// Tangential σ of the Gaussians on surface `k` (0 if unknown).
    pub fn sigma_of_surface(&self, k: usize) -> f64 {
        self.sigmas.get(k).copied().or(self.sigma).unwrap_or(0.0)
    }

    /// Surface index seen at index coordinates (u, v) of `cam`.
    pub fn surface_at(&self, cam: &Camera, u: f64, v: f64) -> Option<usize> {
        self.hit(cam.c(), cam.r().transpose() * cam.ray(u, v)).map(|h| h.1)
    }

    /// Exact z-depth at index coordinates (u, v) of `cam` (None: no surface).
    pub fn depth_at(&self, cam: &Camera, u: f64, v: f64) -> Option<f64> {
        // With d = Rᵀ dc the ray parameter equals the camera z.
        self.raycast(cam.c(), cam.r().transpose() * cam.ray(u, v))
    }

    /// Exact z-depth map (H x W, 0 where the ray hits nothing).
    pub fn depth_map(&self, cam: &Camera) -> Vec<f32> {
        let (w, h) = (cam.width as usize, cam.height as usize);
        let mut out = vec![0f32; w * h];
        for i in 0..h {
            for j in 0..w {
                out[i * w + j] = self.depth_at(cam, j as f64, i as f64).unwrap_or(0.0) as f32;
            }
        }
        out
    }

    /// Per pixel: true when the pixel sees a surface and is farther than `k_sigma` projected Gaussian
    /// standard deviations (`k_sigma · sigma · fx / z`, at least 1 px) from every silhouette and
    /// crease of the exact geometry: the splats' soft edges extend about that far past them.
    pub fn interior_mask(&self, cam: &Camera, k_sigma: f64) -> Vec<bool> {
        let (w, h) = (cam.width as usize, cam.height as usize);
        let mut ids = vec![usize::MAX; w * h];
        let mut z = vec![0f64; w * h];
        for p in 0..w * h {
            let (u, v) = ((p % w) as f64, (p / w) as f64);
            if let Some((t, k)) = self.hit(cam.c(), cam.r().transpose() * cam.ray(u, v)) {
                ids[p] = k;
                z[p] = t;
            }
        }
        // Every pixel whose 8-neighbourhood sees another surface (or nothing) clears a square of
        // radius k·σ·fx / z around it, z the nearer of the depths involved (the occluder's skirt) and
        // σ the larger of the surfaces' σ.
        let sigma_of = |id: usize| if id == usize::MAX { 0.0 } else { self.sigma_of_surface(id) };
        let mut out: Vec<bool> = ids.iter().map(|&i| i != usize::MAX).collect();
        for y in 0..h {
            for x in 0..w {
                let p = y * w + x;
                let id = ids[p];
                let mut edge = false;
                let mut sigma = sigma_of(id);
                let mut zmin = if id == usize::MAX { f64::INFINITY } else { z[p] };
                for dy in -1i64..=1 {
                    for dx in -1i64..=1 {
                        let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                        if xx >= 0 && yy >= 0 && (xx as usize) < w && (yy as usize) < h {
                            let q = yy as usize * w + xx as usize;
                            if ids[q] != id {
                                edge = true;
                                sigma = sigma.max(sigma_of(ids[q]));
                                if ids[q] != usize::MAX {
                                    zmin = zmin.min(z[q]);
                                }
                            }
                        }
                    }
                }
                if !edge {
                    continue;
                }
                let r = if zmin.is_finite() { (k_sigma * sigma * cam.fx / zmin).ceil().max(1.0) as i64 } else { 1 };
                for yy in (y as i64 - r).max(0)..=(y as i64 + r).min(h as i64 - 1) {
                    for xx in (x as i64 - r).max(0)..=(x as i64 + r).min(w as i64 - 1) {
                        out[yy as usize * w + xx as usize] = false;
                    }
                }
            }
        }
        out
    }
}

/// Settings of the procedural scene generator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SynthConfig {
    /// Approximate number of Gaussians.
    pub gaussians: usize,
    /// Number of training cameras (a ring around the scene).
    pub views: usize,
    pub width: u32,
    pub height: u32,
    /// Focal length as a fraction of the width.
    pub focal: f64,
    /// SH degree of the written PLY (higher bands are small seeded noise, `sh_noise`).
    pub sh_degree: u32,
    pub sh_noise: f64,
    /// Tangential standard deviation in units of the point spacing.
    pub overlap: f64,
    /// Normal-axis scale / tangential scale.
    pub flatness: f64,
    pub opacity: f64,
    /// World size of one texture repeat.
    pub texture_size: f64,
    /// Include the sphere (a curved surface: plane Gaussians only approximate it).
    pub sphere: bool,
    /// Largest plane-depth curvature bias σ²κ on curved surfaces, in pixels as seen from the nearest
    /// training camera; sets the size of their Gaussians (0: the same size on every surface).
    pub curvature_bias_px: f64,
    pub seed: u64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            gaussians: 200_000,
            views: 24,
            width: 640,
            height: 480,
            focal: 0.8,
            sh_degree: 3,
            sh_noise: 0.0,
            overlap: 1.25,
            flatness: 0.02,
            opacity: 0.99,
            texture_size: 4.0,
            sphere: true,
            curvature_bias_px: 0.05,
            seed: 0,
        }
    }
}

/// Most Gaussians `synth` makes (each costs about [`SynthConfig::BYTES_PER_GAUSSIAN`] while it is built).
pub const MAX_SYNTH_GAUSSIANS: usize = 200_000_000;
/// Most training cameras `synth` makes.
pub const MAX_SYNTH_VIEWS: usize = 10_000;

impl SynthConfig {
    /// Peak bytes per Gaussian while a scene is built and written (its arrays, their PLY bytes).
    pub const BYTES_PER_GAUSSIAN: u64 = 640;

    /// Checks every value (finite, in range); messages name the `matchgs datagen synth` option.
    pub fn validate(&self) -> Result<()> {
        let max_side = crate::camera::MAX_SIDE as u32;
        if !(1..=MAX_SYNTH_GAUSSIANS).contains(&self.gaussians) {
            return Err(serr!("--gaussians {}: must be in 1..={MAX_SYNTH_GAUSSIANS}", self.gaussians));
        }
        if !(1..=MAX_SYNTH_VIEWS).contains(&self.views) {
            return Err(serr!("--views {}: must be in 1..={MAX_SYNTH_VIEWS}", self.views));
        }
        for (flag, v) in [("--width", self.width), ("--height", self.height)] {
            if !(8..=max_side).contains(&v) {
                return Err(serr!("{flag} {v}: must be in 8..={max_side} pixels"));
            }
        }
        if self.sh_degree > 3 {
            return Err(serr!("--sh-degree {}: must be 0..=3", self.sh_degree));
        }
        let ranges: [(&str, f64, f64, f64, bool); 7] = [
            ("--focal", self.focal, 0.0, 100.0, false),
            ("--sh-noise", self.sh_noise, 0.0, 10.0, true),
            ("--overlap", self.overlap, 0.0, 100.0, false),
            ("--flatness", self.flatness, 0.0, 1.0, false),
            ("--opacity", self.opacity, 0.0, 1.0, false),
            ("--texture-size", self.texture_size, 0.0, 1e6, false),
            ("--curvature-bias-px", self.curvature_bias_px, 0.0, 1e6, true),
        ];
        for (flag, v, lo, hi, lo_ok) in ranges {
            let ok = v.is_finite() && (v > lo || (lo_ok && v == lo)) && v <= hi;
            if !ok {
                let open = if lo_ok { "[" } else { "(" };
                return Err(serr!("{flag} {v}: must be a finite number in {open}{lo}, {hi}]"));
            }
        }
        if self.opacity >= 1.0 {
            return Err(serr!("--opacity {}: must be below 1 (a PLY stores its logit)", self.opacity));
        }
        Ok(())
    }

    /// The estimated peak memory of building this scene.
    pub fn memory_estimate(&self) -> u64 {
        (self.gaussians as u64).saturating_mul(Self::BYTES_PER_GAUSSIAN).saturating_add(64 << 20)
    }
}

/// A procedural scene: Gaussians, training cameras and the exact geometry.
pub struct SynthScene {
    pub gaussians: Gaussians,
    pub cameras: Vec<Camera>,
    pub geometry: Geometry,
    pub sizing: Sizing,
}

/// The default "room": floor and four walls, two boxes and a sphere, cameras on a ring inside.
pub fn room_geometry(with_sphere: bool) -> Geometry {
    let mut g = Geometry::default();
    let (hx, hy, hz) = (4.0, 4.0, 1.5);
    g.surfaces.push(Surface::Rect { center: DVec3::ZERO, u: DVec3::X, v: DVec3::Y, half: [hx, hy], texture: 1 });
    for (c, u) in [
        (DVec3::new(hx, 0.0, hz), DVec3::Y),
        (DVec3::new(-hx, 0.0, hz), DVec3::NEG_Y),
        (DVec3::new(0.0, hy, hz), DVec3::NEG_X),
        (DVec3::new(0.0, -hy, hz), DVec3::X),
    ] {
        g.surfaces.push(Surface::Rect { center: c, u, v: DVec3::Z, half: [hx, hz], texture: 0 });
    }
    let rz = |deg: f64| DMat3::from_axis_angle(DVec3::Z, deg.to_radians());
    g.add_box(DVec3::new(-1.0, 0.6, 0.5), rz(30.0), DVec3::splat(0.5), 1);
    g.add_box(DVec3::new(0.3, -1.2, 0.7), rz(-15.0), DVec3::new(0.3, 0.4, 0.7), 0);
    if with_sphere {
        g.surfaces.push(Surface::Sphere { center: DVec3::new(1.2, 0.6, 0.6), radius: 0.6, texture: 1 });
    }
    g
}

/// Training cameras: a ring at radius 2.6, alternating heights, looking at the scene centre.
pub fn ring_cameras(cfg: &SynthConfig) -> Vec<Camera> {
    let n = cfg.views.max(1);
    (0..n)
        .map(|i| {
            let a = 2.0 * std::f64::consts::PI * i as f64 / n as f64;
            let h = if i % 2 == 0 { 1.3 } else { 1.7 };
            let r = 2.6 + 0.3 * ((i % 3) as f64 - 1.0);
            let c = [r * a.cos(), r * a.sin(), h];
            let target = [0.25 * a.cos(), 0.25 * a.sin(), 0.55];
            Camera::look_at(
                &format!("{i:06}.png"),
                cfg.width,
                cfg.height,
                cfg.focal * cfg.width as f64,
                c,
                target,
                [0.0, 0.0, -1.0],
            )
        })
        .collect()
}

fn logit(p: f64) -> f32 {
    (p / (1.0 - p)).ln() as f32
}

/// The renderer's near plane: no camera sees a surface closer than this.
const NEAR: f64 = 0.2;

/// Curved surfaces take at most this share of the Gaussian budget when there are planar ones.
const CURVED_SHARE_MAX: f64 = 0.5;

/// How `gaussians_on` sizes the Gaussians of each surface.
#[derive(Clone, Debug, PartialEq)]
pub struct Sizing {
    /// Tangential σ per surface (world units).
    pub sigmas: Vec<f64>,
    /// Per surface: the curvature bias σ²κ·f / z in pixels, z the distance of the nearest training
    /// camera (0 on planes).
    pub bias_px: Vec<f64>,
    /// Whether the curved surfaces hit their budget share, so the bias is above the target.
    pub capped: bool,
}

/// Sizes the Gaussians: σ = `overlap` × spacing, with one spacing for the planar surfaces and, on
/// each curved surface, the largest σ (at most the uniform one) that keeps its curvature bias below
/// `cfg.curvature_bias_px` from the nearest of `cameras` (see the module docs). The total stays
/// `cfg.gaussians`.
pub fn sizing(geometry: &Geometry, cameras: &[Camera], cfg: &SynthConfig) -> Result<Sizing> {
    let area: f64 = geometry.surfaces.iter().map(Surface::area).sum();
    if !(area > 0.0) || cfg.gaussians == 0 {
        return Err(serr!("empty procedural scene"));
    }
    let b = cfg.curvature_bias_px;
    if !(b >= 0.0 && b.is_finite()) {
        return Err(serr!("the curvature bias target must be a finite number >= 0 px, got {b}"));
    }
    if !(cfg.overlap > 0.0 && cfg.overlap.is_finite()) {
        return Err(serr!("overlap must be a positive number of point spacings, got {}", cfg.overlap));
    }
    let n = cfg.gaussians as f64;
    let uniform = cfg.overlap * (area / n).sqrt();
    let focal = cfg.focal * cfg.width as f64;
    // The largest σ that keeps σ²κ·f / z ≤ b, z the nearest training camera's distance.
    let z_near = |s: &Surface| cameras.iter().map(|c| s.distance(c.c())).fold(f64::INFINITY, f64::min).max(NEAR);
    let mut sigmas: Vec<f64> = geometry
        .surfaces
        .iter()
        .map(|s| {
            let k = s.curvature();
            if k > 0.0 && b > 0.0 && !cameras.is_empty() && focal > 0.0 {
                (b * z_near(s) / (focal * k)).sqrt().min(uniform)
            } else {
                uniform
            }
        })
        .collect();
    let curved = |k: usize| geometry.surfaces[k].curvature() > 0.0;
    let count = |k: usize, sigma: f64| geometry.surfaces[k].area() * (cfg.overlap / sigma).powi(2);
    let planar_area: f64 = (0..sigmas.len()).filter(|&k| !curved(k)).map(|k| geometry.surfaces[k].area()).sum();
    let mut n_curved: f64 = (0..sigmas.len()).filter(|&k| curved(k)).map(|k| count(k, sigmas[k])).sum();
    let share = if planar_area > 0.0 { CURVED_SHARE_MAX } else { 1.0 };
    let capped = n_curved > share * n;
    if capped {
        // Scaling every curved σ by s divides their count by s².
        let s = (n_curved / (share * n)).sqrt();
        for k in (0..sigmas.len()).filter(|&k| curved(k)) {
            sigmas[k] *= s;
        }
        n_curved = share * n;
    }
    if planar_area > 0.0 {
        let planar = cfg.overlap * (planar_area / (n - n_curved)).sqrt();
        for k in (0..sigmas.len()).filter(|&k| !curved(k)) {
            sigmas[k] = planar;
        }
    }
    let bias_px = geometry
        .surfaces
        .iter()
        .zip(&sigmas)
        .map(|(s, sg)| if cameras.is_empty() { 0.0 } else { sg * sg * s.curvature() * focal / z_near(s) })
        .collect();
    Ok(Sizing { sigmas, bias_px, capped })
}

/// Scatters Gaussians over `geometry` with the sizes of [`sizing`] (for `cameras`) and colours them
/// from `textures` (a constant grey if none).
pub fn gaussians_on(
    geometry: &Geometry,
    cameras: &[Camera],
    textures: &[Texture],
    cfg: &SynthConfig,
) -> Result<(Gaussians, Sizing)> {
    if cfg.sh_degree > 3 {
        return Err(serr!("SH degree {} is not supported (0..=3)", cfg.sh_degree));
    }
    if !(cfg.opacity > 0.0 && cfg.opacity < 1.0) {
        return Err(serr!("opacity must be in (0, 1), got {}", cfg.opacity));
    }
    let sizing = sizing(geometry, cameras, cfg)?;
    let k = sh_coeffs(cfg.sh_degree);
    let mut g = Gaussians { sh_degree: cfg.sh_degree, ..Default::default() };
    let mut rng = Rng::derive(cfg.seed, 0x5157, 0);
    let color_of = |tex: usize, u: f64, v: f64| -> [f32; 3] {
        if textures.is_empty() {
            [0.5; 3]
        } else {
            textures[tex % textures.len()].sample(u, v)
        }
    };
    let push = |g: &mut Gaussians, rng: &mut Rng, sigma_t: f64, p: DVec3, t: [DVec3; 3], rgb: [f32; 3]| {
        let [t1, t2, n] = t;
        let sigma_n = sigma_t * cfg.flatness;
        g.positions.push(p.as_vec3().to_array());
        g.opacity_logits.push(logit(cfg.opacity));
        g.log_scales.push([sigma_t.ln() as f32, sigma_t.ln() as f32, sigma_n.ln() as f32]);
        let q = mat_to_quat(&DMat3::from_cols(t1, t2, n));
        g.rotations.push([q[0] as f32, q[1] as f32, q[2] as f32, q[3] as f32]);
        for c in rgb {
            g.sh.push((c - 0.5) / SH_C0);
        }
        for _ in 1..k {
            for _ in 0..3 {
                g.sh.push((rng.normal() * cfg.sh_noise) as f32);
            }
        }
    };
    for (s, &sigma) in geometry.surfaces.iter().zip(&sizing.sigmas) {
        let spacing = sigma / cfg.overlap;
        match s {
            Surface::Rect { center, u, v, half, texture } => {
                let nu = ((2.0 * half[0] / spacing).round() as usize).max(1);
                let nv = ((2.0 * half[1] / spacing).round() as usize).max(1);
                let (du, dv) = (2.0 * half[0] / nu as f64, 2.0 * half[1] / nv as f64);
                let n = u.cross(*v);
                for a in 0..nu {
                    for b in 0..nv {
                        let ja = rng.range(-0.25, 0.25);
                        let jb = rng.range(-0.25, 0.25);
                        let x = -half[0] + (a as f64 + 0.5 + ja) * du;
                        let y = -half[1] + (b as f64 + 0.5 + jb) * dv;
                        let p = *center + (*u * x + *v * y);
                        let tc = color_of(
                            *texture,
                            (x + half[0]) / cfg.texture_size,
                            1.0 - (y + half[1]) / cfg.texture_size,
                        );
                        push(&mut g, &mut rng, sigma, p, [*u, *v, n], tc);
                    }
                }
            }
            Surface::Sphere { center, radius, texture } => {
                let count = ((s.area() / (spacing * spacing)).round() as usize).max(4);
                let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
                for i in 0..count {
                    let z = 1.0 - 2.0 * (i as f64 + 0.5) / count as f64;
                    let r = (1.0 - z * z).sqrt();
                    let phi = golden * i as f64;
                    let n = DVec3::new(r * phi.cos(), r * phi.sin(), z);
                    let p = *center + n * *radius;
                    let t1 = DVec3::Z.cross(n).normalize_or(DVec3::X);
                    let t2 = n.cross(t1);
                    let tu = (n.y.atan2(n.x) / (2.0 * std::f64::consts::PI) + 0.5) * 2.0;
                    let tv = z.acos() / std::f64::consts::PI;
                    push(&mut g, &mut rng, sigma, p, [t1, t2, n], color_of(*texture, tu, tv));
                }
            }
        }
    }
    Ok((g, sizing))
}

/// The default procedural room with `cfg` (textures: the bundled photographs unless given).
pub fn room(cfg: &SynthConfig, textures: Option<Vec<Texture>>) -> Result<SynthScene> {
    let mut geometry = room_geometry(cfg.sphere);
    let textures = textures.unwrap_or_else(super::image_io::bundled_textures);
    let cameras = ring_cameras(cfg);
    let (gaussians, sizing) = gaussians_on(&geometry, &cameras, &textures, cfg)?;
    geometry.sigma = sizing.sigmas.iter().copied().reduce(f64::max);
    geometry.sigmas = sizing.sigmas.clone();
    Ok(SynthScene { gaussians, cameras, geometry, sizing })
}

/// A random Gaussian cloud in front of `cam`-like views (for renderer tests): positions in the box
/// `[-spread, spread]² × [2, 2 + 2·spread]`, random anisotropic scales, rotations, opacities and SH.
pub fn random_gaussians(n: usize, degree: u32, spread: f64, seed: u64) -> Gaussians {
    let mut rng = Rng::derive(seed, 0x7a11, 0);
    let k = sh_coeffs(degree);
    let mut g = Gaussians { sh_degree: degree, ..Default::default() };
    for _ in 0..n {
        g.positions.push([
            rng.range(-spread, spread) as f32,
            rng.range(-spread, spread) as f32,
            rng.range(2.0, 2.0 + 2.0 * spread) as f32,
        ]);
        g.opacity_logits.push(rng.range(-4.0, 5.0) as f32);
        let base = rng.range(-4.5, -1.5);
        g.log_scales.push([
            (base + rng.range(-1.0, 1.0)) as f32,
            (base + rng.range(-1.0, 1.0)) as f32,
            (base + rng.range(-2.5, 0.5)) as f32,
        ]);
        g.rotations.push([rng.normal() as f32, rng.normal() as f32, rng.normal() as f32, rng.normal() as f32]);
        for c in 0..k * 3 {
            let s = if c < 3 { 1.2 } else { 0.3 };
            g.sh.push((rng.normal() * s) as f32);
        }
    }
    g
}
