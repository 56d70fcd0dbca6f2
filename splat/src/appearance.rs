//! Per-view appearance (`matchgs datagen run --appearance`, docs/datagen.md): the same geometry
//! seen under different light and through different cameras.
//!
//! * **Lighting**: K lighting states per dataset, drawn from the seed ([`draw_lights`]): a sun
//!   (a direction in the upper hemisphere) or a point light inside the scene's bounds, each with
//!   an ambient term. A Gaussian's colour is multiplied by
//!   `ambient + (1 − ambient)·max(0, n·l)·visibility`, n its plane normal (smallest-scale axis)
//!   turned towards the camera of the view, l the unit vector towards the light. Turning n towards
//!   the viewer (as the renderer does for plane depth) makes a one-layer surface dark when seen
//!   from the side the light does not reach, which two-sided shading would light.
//! * **Shadows**: `visibility` comes from a shadow map per state, rendered with our renderer
//!   ([`Renderer`]) from the light (a far, narrow perspective camera for a sun, a cube of six
//!   cameras for a point light) as its dominant depth; a Gaussian whose centre lies behind that
//!   depth by more than a bias is in shadow (3x3 percentage-closer filtering).
//! * **Photometric**, on the rendered image only ([`photometric`]): exposure gain (log-uniform),
//!   white-balance gains, Gaussian blur, signal-dependent and read noise, clipping, a gamma curve;
//!   the caller quantises to 8 bits.
//!
//! Every view draws its state and its camera response from its own stream
//! (`Rng::derive(seed, VIEW_STREAM, index)`), so shards and thread counts agree. Only the colour
//! changes: the geometry (alpha, depth, normals, contributing Gaussians) is the unlit render's.
//! Memory: one relit copy of the SH coefficients (rebuilt per view) and K visibilities per Gaussian.

use glam::DVec3;
use serde::{Deserialize, Serialize};

use crate::camera::Camera;
use crate::ply::SH_C0;
use crate::render::{RenderOptions, Renderer};
use crate::rng::Rng;
use crate::scene::Scene;
use crate::{serr, Result};

/// Stream purpose of the lighting states.
const LIGHT_STREAM: u64 = 0x4c49_4748;
/// Stream purpose of the per-view draws.
const VIEW_STREAM: u64 = 0x4150_5045;
/// Distance of a sun's shadow camera from the scene centre, in scene radii.
const SUN_DISTANCE: f64 = 20.0;
/// Sun elevation above the horizon, degrees.
const SUN_ELEVATION: [f64; 2] = [20.0, 70.0];

/// What `--appearance` draws, and how strongly. Off by default; a configuration equal to the
/// default is left out of `config.json`, so datasets made without it keep their bytes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct AppearanceConfig {
    pub enabled: bool,
    /// Lighting states per dataset (`--light-states`).
    pub light_states: usize,
    /// Share of the states lit by a point light (the others by a sun).
    pub point_light_fraction: f64,
    /// Range of the ambient term (`--ambient-range`).
    pub ambient: [f64; 2],
    /// Shadows from shadow maps (`--no-shadows` turns them off).
    pub shadows: bool,
    /// Side of a shadow map in pixels (cube faces of point lights: half of it).
    pub shadow_map_size: u32,
    /// Constant part of the shadow bias, as a fraction of the scene radius.
    pub shadow_bias: f64,
    /// Exposure gain range, drawn log-uniformly (`--exposure-range`).
    pub exposure: [f64; 2],
    /// Red and blue gains are exp(U(−w, w)) relative to green (`--white-balance`).
    pub white_balance: f64,
    /// Gamma exponent range, drawn log-uniformly (`--gamma-range`); the image becomes c^γ.
    pub gamma: [f64; 2],
    /// Largest Gaussian blur σ in pixels, drawn uniformly from [0, max] (`--blur-max`).
    pub blur_max: f64,
    /// Largest shot-noise level (`--noise-max`): σ(c) = sqrt(shot²·c + read²), shot ~ U(0, max),
    /// read ~ U(0, max/4).
    pub noise_max: f64,
}

impl Default for AppearanceConfig {
    fn default() -> Self {
        AppearanceConfig {
            enabled: false,
            light_states: 4,
            point_light_fraction: 0.5,
            ambient: [0.25, 0.5],
            shadows: true,
            shadow_map_size: 1024,
            shadow_bias: 0.003,
            exposure: [0.7, 1.8],
            white_balance: 0.15,
            gamma: [0.8, 1.25],
            blur_max: 1.0,
            noise_max: 0.03,
        }
    }
}

fn in_range(flag: &str, v: f64, lo: f64, hi: f64) -> Result<()> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(serr!("{flag} {v}: must be a finite number in [{lo}, {hi}]"))
    }
}

fn range_in(flag: &str, r: [f64; 2], lo: f64, hi: f64, positive: bool) -> Result<()> {
    let ok = r.iter().all(|v| v.is_finite() && *v >= lo && *v <= hi && (!positive || *v > 0.0));
    if !ok {
        let lo_s = if positive { format!("({lo}") } else { format!("[{lo}") };
        return Err(serr!("{flag} {},{}: both ends must be finite numbers in {lo_s}, {hi}]", r[0], r[1]));
    }
    if r[0] > r[1] {
        return Err(serr!("{flag} {},{}: the first value is above the second", r[0], r[1]));
    }
    Ok(())
}

impl AppearanceConfig {
    /// The default strengths, switched on (`--appearance`).
    pub fn on() -> AppearanceConfig {
        AppearanceConfig { enabled: true, ..AppearanceConfig::default() }
    }

    /// Whether this is the default (then `config.json` leaves it out).
    pub fn is_default(&self) -> bool {
        *self == AppearanceConfig::default()
    }

    /// Checks every value; messages name the `datagen run` option (or the field).
    pub fn validate(&self) -> Result<()> {
        if !(1..=64).contains(&self.light_states) {
            return Err(serr!("--light-states {}: must be in 1..=64", self.light_states));
        }
        in_range("appearance.point_light_fraction", self.point_light_fraction, 0.0, 1.0)?;
        range_in("--ambient-range", self.ambient, 0.0, 1.0, false)?;
        if !(16..=8192).contains(&self.shadow_map_size) {
            return Err(serr!("--shadow-map-size {}: must be in 16..=8192", self.shadow_map_size));
        }
        in_range("appearance.shadow_bias", self.shadow_bias, 0.0, 1.0)?;
        range_in("--exposure-range", self.exposure, 0.0, 64.0, true)?;
        in_range("--white-balance", self.white_balance, 0.0, 2.0)?;
        range_in("--gamma-range", self.gamma, 0.0, 10.0, true)?;
        in_range("--blur-max", self.blur_max, 0.0, 10.0)?;
        in_range("--noise-max", self.noise_max, 0.0, 1.0)?;
        Ok(())
    }

    /// Bytes a run needs besides the unlit one: the relit SH copy, the visibilities and the shadow
    /// map renders (the renderer's ~60 bytes per pixel).
    pub fn memory_estimate(&self, gaussians: u64) -> u64 {
        if !self.enabled {
            return 0;
        }
        let side = self.shadow_map_size as u64;
        gaussians.saturating_mul(48 * 4 + 4 * self.light_states as u64 + 16).saturating_add(side * side * 64 * 2)
    }
}

/// A light source.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Light {
    /// At infinity; `direction` is the unit vector towards it.
    Sun { direction: [f64; 3] },
    /// At `position`.
    Point { position: [f64; 3] },
}

impl Light {
    pub fn kind(&self) -> &'static str {
        match self {
            Light::Sun { .. } => "sun",
            Light::Point { .. } => "point",
        }
    }

    /// Unit vector from `p` towards the light.
    pub fn towards(&self, p: DVec3) -> DVec3 {
        match self {
            Light::Sun { direction } => DVec3::from(*direction),
            Light::Point { position } => (DVec3::from(*position) - p).normalize_or(DVec3::Z),
        }
    }
}

/// One lighting state.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LightState {
    pub light: Light,
    pub ambient: f64,
}

/// The lighting states of a dataset (`lights.json`) and the frame they were drawn in.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Lights {
    /// "Up": the mean of the training cameras' up vectors (−y of each camera).
    pub up: [f64; 3],
    /// Centre and radius of the scene: the box of the 2nd..98th percentiles of the Gaussian
    /// centres (floaters left out), its half diagonal.
    pub center: [f64; 3],
    pub radius: f64,
    pub states: Vec<LightState>,
}

/// Robust bounds of the Gaussian centres: the 2nd and 98th percentile per axis.
fn robust_bounds(scene: &Scene) -> (DVec3, DVec3) {
    let mut lo = [0.0; 3];
    let mut hi = [0.0; 3];
    let step = (scene.len() / 200_000).max(1);
    for k in 0..3 {
        let mut v: Vec<f32> = scene.positions.iter().step_by(step).map(|p| p[k]).filter(|x| x.is_finite()).collect();
        if v.is_empty() {
            continue;
        }
        v.sort_by(f32::total_cmp);
        lo[k] = v[v.len() * 2 / 100] as f64;
        hi[k] = v[(v.len() * 98 / 100).min(v.len() - 1)] as f64;
    }
    (DVec3::from(lo), DVec3::from(hi))
}

/// Two unit vectors completing `up` to an orthonormal frame.
fn tangents(up: DVec3) -> (DVec3, DVec3) {
    let a = if up.x.abs() < 0.9 { DVec3::X } else { DVec3::Y };
    let e1 = up.cross(a).normalize();
    (e1, up.cross(e1))
}

/// Draws the lighting states of a dataset from `seed` (state k from its own stream).
pub fn draw_lights(cfg: &AppearanceConfig, seed: u64, scene: &Scene, train: &[Camera]) -> Lights {
    let up = train.iter().fold(DVec3::ZERO, |s, c| s - DVec3::from(c.rotation[1])).normalize_or(DVec3::Z);
    let (lo, hi) = robust_bounds(scene);
    let center = 0.5 * (lo + hi);
    let radius = (0.5 * (hi - lo).length()).max(1e-3);
    let (e1, e2) = tangents(up);
    let states = (0..cfg.light_states)
        .map(|k| {
            let mut rng = Rng::derive(seed, LIGHT_STREAM, k as u64);
            let point = rng.f64() < cfg.point_light_fraction;
            let ambient = rng.range(cfg.ambient[0], cfg.ambient[1]);
            let light = if point {
                // Inside the central half of the bounds, so it lights the scene from within.
                let f = DVec3::new(rng.range(0.25, 0.75), rng.range(0.25, 0.75), rng.range(0.25, 0.75));
                Light::Point { position: (lo + f * (hi - lo)).into() }
            } else {
                let az = rng.range(0.0, std::f64::consts::TAU);
                let el = rng.range(SUN_ELEVATION[0], SUN_ELEVATION[1]).to_radians();
                let d = el.cos() * (az.cos() * e1 + az.sin() * e2) + el.sin() * up;
                Light::Sun { direction: d.normalize().into() }
            };
            LightState { light, ambient }
        })
        .collect();
    Lights { up: up.into(), center: center.into(), radius, states }
}

/// The shadow cameras of a light: one far, narrow camera looking at the centre for a sun; the six
/// faces of a cube (90° plus a margin) for a point light, in the order +x −x +y −y +z −z.
pub fn shadow_cameras(lights: &Lights, state: &LightState, size: u32) -> Vec<Camera> {
    let c = DVec3::from(lights.center);
    let up = DVec3::from(lights.up);
    let down_for = |fwd: DVec3| if fwd.cross(-up).length() > 1e-3 { -up } else { tangents(up).0 };
    match &state.light {
        Light::Sun { direction } => {
            let d = DVec3::from(*direction);
            let dist = SUN_DISTANCE * lights.radius;
            let tan = 1.05 * lights.radius / (dist * dist - lights.radius * lights.radius).sqrt();
            let f = 0.5 * size as f64 / tan;
            let eye = c + d * dist;
            vec![Camera::look_at("sun", size, size, f, eye.into(), c.into(), down_for(-d).into())]
        }
        Light::Point { position } => {
            let side = (size / 2).max(16);
            let f = 0.5 * side as f64 / 46f64.to_radians().tan();
            let p = DVec3::from(*position);
            [DVec3::X, DVec3::NEG_X, DVec3::Y, DVec3::NEG_Y, DVec3::Z, DVec3::NEG_Z]
                .iter()
                .enumerate()
                .map(|(i, &a)| {
                    Camera::look_at(&format!("cube{i}"), side, side, f, p.into(), (p + a).into(), down_for(a).into())
                })
                .collect()
        }
    }
}

/// The cube face a direction falls on (the axis of its largest component).
fn cube_face(d: DVec3) -> usize {
    let a = d.abs();
    if a.x >= a.y && a.x >= a.z {
        usize::from(d.x < 0.0)
    } else if a.y >= a.z {
        2 + usize::from(d.y < 0.0)
    } else {
        4 + usize::from(d.z < 0.0)
    }
}

/// A rendered shadow map: the light camera and its dominant depth (0 where nothing is opaque).
struct ShadowMap {
    cam: Camera,
    depth: Vec<f32>,
}

/// Per-Gaussian visibility from the light of `state` (1 lit, 0 in shadow; 3x3 PCF).
fn shadow_visibility(scene: &Scene, lights: &Lights, state: &LightState, maps: &[ShadowMap], bias: f64) -> Vec<f32> {
    let near = RenderOptions::default().near as f64;
    (0..scene.len())
        .map(|g| {
            let mu = DVec3::from(scene.positions[g].map(f64::from));
            let map = match &state.light {
                Light::Sun { .. } => &maps[0],
                Light::Point { position } => &maps[cube_face(mu - DVec3::from(*position))],
            };
            let x = map.cam.world_to_cam(mu);
            if !(x.z > near) {
                return 1.0;
            }
            let u = (map.cam.fx * x.x / x.z + map.cam.cx).round();
            let v = (map.cam.fy * x.y / x.z + map.cam.cy).round();
            let (w, h) = (map.cam.width as i64, map.cam.height as i64);
            if !(u >= 0.0 && v >= 0.0 && u < w as f64 && v < h as f64) {
                return 1.0;
            }
            // Bias: a constant, plus what a tilted surface's depth changes over a texel and over a
            // neighbour's footprint (the dominant Gaussian of a texel need not be this one).
            let n = DVec3::from(scene.normals[g].map(f64::from));
            let cos = n.dot(state.light.towards(mu)).abs().max(0.1);
            let tan = (1.0 - cos * cos).max(0.0).sqrt() / cos;
            let s = scene.scales[g];
            let (smax, smin) = (s[0].max(s[1]).max(s[2]) as f64, s[0].min(s[1]).min(s[2]) as f64);
            let texel = x.z / map.cam.fx;
            let b = bias * lights.radius + 3.0 * smin + (1.5 * texel + 1.2 * smax) * tan;
            let (u, v) = (u as i64, v as i64);
            let mut lit = 0;
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let (uu, vv) = ((u + dx).clamp(0, w - 1), (v + dy).clamp(0, h - 1));
                    let d = map.depth[(vv * w + uu) as usize] as f64;
                    if d <= 0.0 || x.z <= d + b {
                        lit += 1;
                    }
                }
            }
            lit as f32 / 9.0
        })
        .collect()
}

/// Relights a scene per view: the lighting states, their shadow visibilities and one reusable
/// buffer for the relit SH coefficients.
pub struct Shader {
    pub lights: Lights,
    /// Per state, per Gaussian (empty without shadows).
    pub visibility: Vec<Vec<f32>>,
    sh: Vec<f32>,
}

impl Shader {
    /// Renders the shadow maps of every state (with `opts`: threads, τ) and computes the
    /// visibilities; without shadows nothing is rendered.
    pub fn new(scene: &Scene, lights: Lights, cfg: &AppearanceConfig, opts: &RenderOptions) -> Shader {
        let mut visibility = Vec::new();
        if cfg.shadows {
            let opts = RenderOptions { background: [0.0; 3], ..opts.clone() };
            let mut r = Renderer::new();
            for st in &lights.states {
                let maps: Vec<ShadowMap> = shadow_cameras(&lights, st, cfg.shadow_map_size)
                    .into_iter()
                    .map(|cam| {
                        let depth = r.render(scene, &cam, &opts, None).depth_dominant.clone();
                        ShadowMap { cam, depth }
                    })
                    .collect();
                visibility.push(shadow_visibility(scene, &lights, st, &maps, cfg.shadow_bias));
            }
        }
        Shader { lights, visibility, sh: Vec::new() }
    }

    /// The colour factor of every Gaussian under `state`, seen from `eye` (see the module docs).
    pub fn factors(&self, scene: &Scene, state: usize, eye: DVec3) -> Vec<f32> {
        let st = &self.lights.states[state];
        let vis = self.visibility.get(state);
        (0..scene.len())
            .map(|g| {
                let mu = DVec3::from(scene.positions[g].map(f64::from));
                let mut n = DVec3::from(scene.normals[g].map(f64::from));
                if n.dot(eye - mu) < 0.0 {
                    n = -n;
                }
                let v = vis.map_or(1.0, |v| v[g] as f64);
                (st.ambient + (1.0 - st.ambient) * n.dot(st.light.towards(mu)).max(0.0) * v) as f32
            })
            .collect()
    }

    /// The scene's SH coefficients relit for `state` from `eye` (valid until the next call).
    pub fn shaded_sh(&mut self, scene: &Scene, state: usize, eye: DVec3) -> &[f32] {
        let f = self.factors(scene, state, eye);
        scale_sh(&scene.sh, scene.sh_coeffs(), &f, &mut self.sh);
        &self.sh
    }
}

/// Scales the colour of Gaussian g by `s[g]` in SH form: every coefficient times s, plus
/// (s − 1)·0.5/SH_C0 on the DC term (the renderer adds 0.5 to the SH colour), into `out`.
pub fn scale_sh(sh: &[f32], coeffs: usize, s: &[f32], out: &mut Vec<f32>) {
    out.clear();
    out.extend_from_slice(sh);
    let k = coeffs * 3;
    for (g, &f) in s.iter().enumerate() {
        let row = &mut out[g * k..(g + 1) * k];
        for v in row.iter_mut() {
            *v *= f;
        }
        for v in &mut row[..3] {
            *v += (f - 1.0) * 0.5 / SH_C0;
        }
    }
}

/// What a view drew (recorded in its `meta/` file).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ViewAppearance {
    /// Index into `lights.json`'s states.
    pub light_state: usize,
    /// "sun" or "point".
    pub light_kind: String,
    pub ambient: f64,
    pub exposure: f64,
    /// Per-channel gains (green 1).
    pub white_balance: [f64; 3],
    pub gamma: f64,
    /// Gaussian blur σ in pixels.
    pub blur_sigma: f64,
    /// Noise σ(c) = sqrt(shot²·c + read²) on the [0, 1] scale.
    pub noise_shot: f64,
    pub noise_read: f64,
}

fn log_uniform(rng: &mut Rng, r: [f64; 2]) -> f64 {
    rng.range(r[0].ln(), r[1].ln()).exp()
}

/// The draws of view `index` and the stream its pixel noise continues from.
pub fn draw_view(cfg: &AppearanceConfig, lights: &Lights, seed: u64, index: usize) -> (ViewAppearance, Rng) {
    let mut rng = Rng::derive(seed, VIEW_STREAM, index as u64);
    let light_state = rng.below(lights.states.len().max(1) as u64) as usize;
    let st = &lights.states[light_state.min(lights.states.len().saturating_sub(1))];
    let exposure = log_uniform(&mut rng, cfg.exposure);
    let w = cfg.white_balance;
    let white_balance = [rng.range(-w, w).exp(), 1.0, rng.range(-w, w).exp()];
    let gamma = log_uniform(&mut rng, cfg.gamma);
    let blur_sigma = rng.range(0.0, cfg.blur_max);
    let noise_shot = rng.range(0.0, cfg.noise_max);
    let noise_read = rng.range(0.0, cfg.noise_max / 4.0);
    let va = ViewAppearance {
        light_state,
        light_kind: st.light.kind().into(),
        ambient: st.ambient,
        exposure,
        white_balance,
        gamma,
        blur_sigma,
        noise_shot,
        noise_read,
    };
    (va, rng)
}

/// Separable Gaussian blur of an H x W x 3 image (clamped borders); σ below 0.05 px is a no-op.
pub fn blur(img: &mut [f32], w: usize, h: usize, sigma: f64) {
    if !(sigma >= 0.05) || w == 0 || h == 0 {
        return;
    }
    let r = (3.0 * sigma).ceil() as i64;
    let mut k: Vec<f32> = (-r..=r).map(|x| (-(x * x) as f64 / (2.0 * sigma * sigma)).exp() as f32).collect();
    let sum: f32 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= sum);
    let mut tmp = vec![0f32; img.len()];
    let pass = |src: &[f32], dst: &mut [f32], horizontal: bool| {
        for y in 0..h as i64 {
            for x in 0..w as i64 {
                let mut acc = [0f32; 3];
                for (t, &kv) in k.iter().enumerate() {
                    let o = t as i64 - r;
                    let (xx, yy) = if horizontal {
                        ((x + o).clamp(0, w as i64 - 1), y)
                    } else {
                        (x, (y + o).clamp(0, h as i64 - 1))
                    };
                    let p = (yy as usize * w + xx as usize) * 3;
                    for c in 0..3 {
                        acc[c] += kv * src[p + c];
                    }
                }
                let p = (y as usize * w + x as usize) * 3;
                dst[p..p + 3].copy_from_slice(&acc);
            }
        }
    };
    pass(img, &mut tmp, true);
    pass(&tmp, img, false);
}

/// The camera response of a view on a rendered H x W x 3 image: exposure and white-balance gains,
/// blur, noise (from `rng`), clipping to [0, 1] and the gamma curve, in the order a camera applies
/// them (optics, sensor, tone curve). The result is in [0, 1], ready to quantise.
pub fn photometric(color: &[f32], w: usize, h: usize, va: &ViewAppearance, rng: &mut Rng) -> Vec<f32> {
    let gains: Vec<f32> = va.white_balance.iter().map(|g| (g * va.exposure) as f32).collect();
    let mut img: Vec<f32> = color.iter().enumerate().map(|(i, &c)| c.max(0.0) * gains[i % 3]).collect();
    blur(&mut img, w, h, va.blur_sigma);
    let (shot2, read2) = ((va.noise_shot * va.noise_shot) as f32, (va.noise_read * va.noise_read) as f32);
    if shot2 > 0.0 || read2 > 0.0 {
        for v in img.iter_mut() {
            let sd = (shot2 * v.clamp(0.0, 1.0) + read2).sqrt();
            *v += sd * rng.normal() as f32;
        }
    }
    let gamma = va.gamma as f32;
    for v in img.iter_mut() {
        *v = v.clamp(0.0, 1.0).powf(gamma);
    }
    img
}
