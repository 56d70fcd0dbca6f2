//! The scalar per-pixel reference renderer: the INRIA loop written the obvious way, for tests.
//!
//! For each pixel it walks *all* projected Gaussians in global (depth, index) order and keeps those
//! whose INRIA tile rectangle contains the pixel's tile, which is what the per-tile lists of the fast
//! renderer must reproduce. No tiling, no lanes, no threads, no block skipping.

use super::{exp_f32, project, Features, Frame, FrameStats, RenderOptions, View, TILE};
use crate::camera::Camera;
use crate::scene::Scene;

pub fn render(scene: &Scene, cam: &Camera, opts: &RenderOptions, features: Option<Features>) -> Frame {
    let view = View::new(cam);
    let (w, h) = (view.width, view.height);
    let n = scene.len();
    let fdim = features.map(|f| f.dim).unwrap_or(0);
    let mut proj = Vec::new();
    for i in 0..n {
        if let Some((s, r)) = project(scene, i, &view, opts) {
            proj.push((i, s, r));
        }
    }
    proj.sort_by(|a, b| a.1.z.total_cmp(&b.1.z).then(a.0.cmp(&b.0)));
    let mut f = Frame {
        width: w,
        height: h,
        color: vec![0.0; w * h * 3],
        alpha: vec![0.0; w * h],
        depth_alpha: vec![0.0; w * h],
        depth_dominant: vec![0.0; w * h],
        normal_sum: vec![0.0; w * h * 3],
        dist_sum: vec![0.0; w * h],
        depth_plane: vec![0.0; w * h],
        features: vec![0.0; w * h * fdim],
        feature_dim: fdim,
        contributed: vec![0; n.div_ceil(64)],
        stats: FrameStats::default(),
        timings: [0.0; 5],
    };
    f.stats.projected = proj.len() as u64;
    f.stats.intersections = proj.iter().map(|p| ((p.2[2] - p.2[0]) * (p.2[3] - p.2[1])) as u64).sum();
    for i in 0..h {
        for j in 0..w {
            let (tx, ty) = ((j / TILE) as u32, (i / TILE) as u32);
            let (pxf, pyf) = (j as f32, i as f32);
            let mut t = 1.0f32;
            let mut c = [0.0f32; 3];
            let mut z = 0.0f32;
            let mut dom = 0.0f32;
            let mut found = false;
            let mut nn = [0.0f32; 3];
            let mut d = 0.0f32;
            let mut fe = vec![0.0f32; fdim];
            for (g, s, r) in &proj {
                if tx < r[0] || tx >= r[2] || ty < r[1] || ty >= r[3] {
                    continue;
                }
                let dx = s.mx - pxf;
                let dy = s.my - pyf;
                let power = -0.5 * (s.ca * dx * dx + s.cc * dy * dy) - s.cb * dx * dy;
                if power > 0.0 {
                    continue;
                }
                let a = (s.opacity * exp_f32(power)).min(0.99);
                if a < 1.0 / 255.0 {
                    continue;
                }
                let test_t = t * (1.0 - a);
                if test_t < 1e-4 {
                    break;
                }
                let wgt = a * t;
                for k in 0..3 {
                    c[k] += s.color[k] * wgt;
                    nn[k] += s.normal[k] * wgt;
                }
                z += s.z * wgt;
                d += s.dist * wgt;
                if a >= opts.tau_dominant && !found {
                    dom = s.z;
                    found = true;
                }
                if let Some(ft) = features {
                    for (k, v) in fe.iter_mut().enumerate() {
                        *v += ft.data[g * ft.dim + k] * wgt;
                    }
                }
                t = test_t;
                f.stats.blended += 1;
                f.contributed[g >> 6] |= 1u64 << (g & 63);
            }
            let p = i * w + j;
            for k in 0..3 {
                f.color[p * 3 + k] = c[k] + t * opts.background[k];
                f.normal_sum[p * 3 + k] = nn[k];
            }
            f.alpha[p] = 1.0 - t;
            f.depth_alpha[p] = z;
            f.depth_dominant[p] = dom;
            f.dist_sum[p] = d;
            let ux = (pxf - view.cx) / view.fx;
            let vy = (pyf - view.cy) / view.fy;
            let den = -(nn[0] * ux + nn[1] * vy + nn[2]);
            f.depth_plane[p] = if den > 1e-12 { d / den } else { 0.0 };
            f.features[p * fdim..(p + 1) * fdim].copy_from_slice(&fe);
        }
    }
    f.stats.contributing = f.contributed.iter().map(|w| w.count_ones() as u64).sum();
    f
}
