//! Camera trajectories through a composed scene: a robot drive (low, looking along its path,
//! slowly panning) and a handheld scan (eye height, looking at things, with a little roll), each
//! over half the views along a smooth closed path through the free floor.
//!
//! Each camera is checked against the scene's own mesh by ray casting a grid of its pixels: every
//! hit must be at least `min_clearance` away (the camera is not inside or against an object) and
//! at least `min_hit_fraction` of the rays must hit something (it looks at the scene, not at the
//! sky). A camera that fails is drawn again (new jitter), up to 24 times.

use glam::DVec3;

use super::ComposeConfig;
use crate::camera::{look_rotation, to_rows};
use crate::mesh::Raycaster;
use crate::rng::Rng;
use crate::{serr, Camera, Result};

/// Where cameras may go and what they look at.
pub struct Walk {
    /// The free box cameras stay in (x, z; y is given by `heights`).
    pub lo: DVec3,
    pub hi: DVec3,
    /// Camera-height ranges: the robot's, then the handheld one's.
    pub heights: [(f64, f64); 2],
    /// Points worth looking at.
    pub targets: Vec<DVec3>,
    pub min_clearance: f64,
    pub min_hit_fraction: f64,
    /// Floor rectangles (x0, z0, x1, z1) no camera stands in.
    pub occupied: Vec<[f64; 4]>,
    /// The ground height at (x, z) that camera heights are above (0 when `None`).
    pub ground: Option<Box<dyn Fn(f64, f64) -> f64>>,
}

/// `cfg.views` cameras: the first half a robot drive, the second a handheld scan.
pub(super) fn cameras(walk: &Walk, caster: &Raycaster, cfg: &ComposeConfig, rng: &mut Rng) -> Result<Vec<Camera>> {
    let mut out = Vec::with_capacity(cfg.views);
    let halves = [cfg.views / 2, cfg.views - cfg.views / 2];
    for (mode, &n) in halves.iter().enumerate() {
        let path = loop_path(walk, rng);
        let (h_lo, h_hi) = walk.heights[mode];
        let height = rng.range(h_lo, h_hi.max(h_lo));
        let phase = rng.f64();
        for i in 0..n {
            let s = (phase + i as f64 / n as f64).fract();
            let mut cam = None;
            for _ in 0..24 {
                let c = candidate(walk, &path, s, height, mode, cfg, rng, out.len());
                if clear(&c, caster, walk) {
                    cam = Some(c);
                    break;
                }
            }
            out.extend(cam);
        }
    }
    if out.len() < cfg.views / 2 {
        return Err(serr!(
            "compose: only {} of {} cameras found a clear view (the scene is too cluttered for its trajectory); try another --seed",
            out.len(),
            cfg.views
        ));
    }
    for (i, c) in out.iter_mut().enumerate() {
        c.name = format!("{i:06}");
    }
    Ok(out)
}

/// A closed path: an ellipse inside the free box, its radius wobbling, as control points.
fn loop_path(walk: &Walk, rng: &mut Rng) -> Vec<DVec3> {
    let c = 0.5 * (walk.lo + walk.hi);
    let r = 0.5 * (walk.hi - walk.lo);
    let k = 8;
    let phase = rng.range(0.0, std::f64::consts::TAU);
    (0..k)
        .map(|i| {
            let a = phase + std::f64::consts::TAU * i as f64 / k as f64;
            let f = rng.range(0.35, 0.95);
            DVec3::new(c.x + r.x * f * a.cos(), 0.0, c.z + r.z * f * a.sin())
        })
        .collect()
}

/// The closed Catmull-Rom curve through `p` at `s` in [0, 1), and its tangent.
fn along(p: &[DVec3], s: f64) -> (DVec3, DVec3) {
    let n = p.len();
    let f = s * n as f64;
    let i = f.floor() as usize % n;
    let t = f - f.floor();
    let (p0, p1, p2, p3) = (p[(i + n - 1) % n], p[i], p[(i + 1) % n], p[(i + 2) % n]);
    let pos = 0.5
        * ((2.0 * p1)
            + (p2 - p0) * t
            + (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3) * t * t
            + (3.0 * p1 - p0 - 3.0 * p2 + p3) * t * t * t);
    let tan = 0.5
        * ((p2 - p0) + 2.0 * (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3) * t + 3.0 * (3.0 * p1 - p0 - 3.0 * p2 + p3) * t * t);
    (pos, tan.normalize_or(DVec3::X))
}

#[allow(clippy::too_many_arguments)]
fn candidate(
    walk: &Walk,
    path: &[DVec3],
    s: f64,
    height: f64,
    mode: usize,
    cfg: &ComposeConfig,
    rng: &mut Rng,
    index: usize,
) -> Camera {
    let (mut pos, tan) = along(path, s);
    pos += DVec3::new(rng.range(-0.15, 0.15), 0.0, rng.range(-0.15, 0.15));
    pos = pos.clamp(DVec3::new(walk.lo.x, 0.0, walk.lo.z), DVec3::new(walk.hi.x, 0.0, walk.hi.z));
    pos.y =
        walk.ground.as_ref().map_or(0.0, |g| g(pos.x, pos.z)) + (height + rng.range(-0.05, 0.05)).min(walk.hi.y - 0.1);
    let forward = if mode == 0 || walk.targets.is_empty() {
        // The robot looks ahead, panning by up to ±60°, pitched a little.
        let pan = 1.05 * (std::f64::consts::TAU * (2.0 * s + rng.range(-0.05, 0.05))).sin();
        let dir = glam::DMat3::from_rotation_y(pan) * tan;
        (dir + DVec3::Y * rng.range(-0.15, 0.1)).normalize()
    } else {
        let t = walk.targets[rng.below(walk.targets.len() as u64) as usize];
        let jitter = DVec3::new(rng.range(-0.3, 0.3), rng.range(-0.3, 0.3), rng.range(-0.3, 0.3));
        (t + jitter - pos).normalize_or(tan)
    };
    // Image "down" is world -y, rolled by up to ±8° for the handheld camera.
    let roll = if mode == 1 { rng.range(-0.14, 0.14) } else { rng.range(-0.02, 0.02) };
    let right = forward.cross(DVec3::Y).normalize_or(DVec3::X);
    let down = (-DVec3::Y * roll.cos() + right * roll.sin()).normalize();
    let r = look_rotation(forward, down);
    Camera::centered(
        &format!("{index:06}"),
        cfg.width,
        cfg.height,
        cfg.focal,
        cfg.focal,
        to_rows(r),
        (-(r * pos)).into(),
    )
}

/// The clearance check (see the module documentation).
fn clear(cam: &Camera, caster: &Raycaster, walk: &Walk) -> bool {
    let c = cam.c();
    if walk.occupied.iter().any(|o| c.x > o[0] - 0.1 && c.x < o[2] + 0.1 && c.z > o[1] - 0.1 && c.z < o[3] + 0.1) {
        return false;
    }
    let (nx, ny) = (9, 7);
    let mut hits = 0;
    for j in 0..ny {
        for i in 0..nx {
            let u = (i as f64 + 0.5) / nx as f64 * cam.width as f64 - 0.5;
            let v = (j as f64 + 0.5) / ny as f64 * cam.height as f64 - 0.5;
            let d = cam.cam_to_world(cam.unproject(u, v, 1.0)) - c;
            if let Some(h) = caster.hit(c, d) {
                // `d` has unit z in the camera frame, so t is the depth.
                if h.t < walk.min_clearance {
                    return false;
                }
                hits += 1;
            }
        }
    }
    hits as f64 >= walk.min_hit_fraction * (nx * ny) as f64
}
