//! Triangles to plane Gaussians.
//!
//! Each triangle is subdivided `k` times along every edge (`k` from the target spacing), giving
//! `k²` similar sub-triangles; each gets one flat Gaussian at its centroid, in the triangle's
//! plane (the normal is its smallest axis, scale `flatness` times the tangential one), so the
//! plane-depth of a Gaussian on a flat face *is* that face. The tangential scale is
//! `overlap` times the sub-triangles' spacing (`sqrt(2 area)`), so neighbours blend into a closed
//! surface. The colour is the texture filtered over the sub-triangle: the mean of four samples
//! (its centroid and the midpoints between the centroid and each corner), times the material's
//! base colour.

use glam::{DMat3, DVec3};
use serde::{Deserialize, Serialize};

use super::TriMesh;
use crate::camera::mat_to_quat;
use crate::ply::{Gaussians, SH_C0};
use crate::{serr, Result};

/// How densely and how a mesh is tiled.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MeshSplatConfig {
    /// Target spacing of the Gaussians in pixels, as seen from `distance` with `focal_px`.
    pub footprint_px: f64,
    /// The viewing distance the footprint is meant for (world units).
    pub distance: f64,
    /// The focal length the footprint is meant for (pixels).
    pub focal_px: f64,
    /// Tangential standard deviation in units of the spacing.
    pub overlap: f64,
    /// Normal-axis scale / tangential scale.
    pub flatness: f64,
    pub opacity: f64,
    /// The largest number of Gaussians the conversion may make (a guard against a footprint far
    /// too small for the mesh).
    pub max_gaussians: usize,
}

impl Default for MeshSplatConfig {
    fn default() -> MeshSplatConfig {
        MeshSplatConfig {
            footprint_px: 1.5,
            distance: 3.0,
            focal_px: 512.0,
            overlap: 1.25,
            flatness: 0.02,
            opacity: 0.99,
            max_gaussians: 20_000_000,
        }
    }
}

impl MeshSplatConfig {
    /// The spacing in world units.
    pub fn spacing(&self) -> f64 {
        self.footprint_px * self.distance / self.focal_px
    }

    /// Checks every value (finite, in range).
    pub fn validate(&self) -> Result<()> {
        let positive = |v: f64| v.is_finite() && v > 0.0;
        for (name, v) in [
            ("footprint", self.footprint_px),
            ("distance", self.distance),
            ("focal length", self.focal_px),
            ("overlap", self.overlap),
            ("flatness", self.flatness),
        ] {
            if !positive(v) {
                return Err(serr!("the {name} must be a positive number, got {v}"));
            }
        }
        if !(self.opacity > 0.0 && self.opacity < 1.0) {
            return Err(serr!("the opacity must be in (0, 1), got {}", self.opacity));
        }
        Ok(())
    }
}

/// The subdivisions per edge of a triangle with corners `c` for spacing `s`.
fn subdivisions(c: &[DVec3; 3], s: f64) -> usize {
    let longest = (c[1] - c[0]).length().max((c[2] - c[1]).length()).max((c[0] - c[2]).length());
    ((longest / s).ceil() as usize).max(1)
}

/// How many Gaussians [`to_gaussians`] makes from `mesh` at spacing `spacing` (world units).
pub fn gaussian_count(mesh: &TriMesh, spacing: f64) -> usize {
    mesh.triangles.iter().fold(0usize, |n, t| {
        let k = subdivisions(&mesh.corners(t), spacing);
        n.saturating_add(k.saturating_mul(k))
    })
}

/// The plane Gaussians of `mesh` (SH degree 0), which must be [`TriMesh::validate`]d.
pub fn to_gaussians(mesh: &TriMesh, cfg: &MeshSplatConfig) -> Result<Gaussians> {
    cfg.validate()?;
    let s = cfg.spacing();
    let total = gaussian_count(mesh, s);
    if total > cfg.max_gaussians {
        return Err(serr!(
            "a {} px footprint at distance {} (spacing {s:.3e}) would make {total} Gaussians, above the limit of {}; \
             raise the footprint or the limit",
            cfg.footprint_px,
            cfg.distance,
            cfg.max_gaussians
        ));
    }
    let logit = ((cfg.opacity / (1.0 - cfg.opacity)).ln()) as f32;
    let mut g = Gaussians { sh_degree: 0, ..Default::default() };
    for t in &mesh.triangles {
        let c = mesh.corners(t);
        let uv = mesh.corner_uvs(t);
        let n = (c[1] - c[0]).cross(c[2] - c[0]);
        if n.length() < 1e-300 {
            continue; // degenerate: no surface to tile
        }
        let n = n.normalize();
        let t1 = (c[1] - c[0]).normalize();
        let rot = mat_to_quat(&DMat3::from_cols(t1, n.cross(t1), n)).map(|v| v as f32);
        let k = subdivisions(&c, s);
        let sub_area = 0.5 * (c[1] - c[0]).cross(c[2] - c[0]).length() / (k * k) as f64;
        let sigma = cfg.overlap * (2.0 * sub_area).sqrt();
        let scales = [sigma.ln() as f32, sigma.ln() as f32, (sigma * cfg.flatness).ln() as f32];
        let at = |b: [f64; 3]| {
            (
                c[0] * b[0] + c[1] * b[1] + c[2] * b[2],
                [0, 1].map(|i| b[0] * uv[0][i] + b[1] * uv[1][i] + b[2] * uv[2][i]),
            )
        };
        let kf = k as f64;
        // Sub-triangle corners on the lattice (i, j) / k; "up" ones (i, j), (i+1, j), (i, j+1) and
        // "down" ones (i+1, j), (i+1, j+1), (i, j+1).
        for i in 0..k {
            for j in 0..k - i {
                let mut subs = vec![[(i, j), (i + 1, j), (i, j + 1)]];
                if i + j + 1 < k {
                    subs.push([(i + 1, j), (i + 1, j + 1), (i, j + 1)]);
                }
                for corners in subs {
                    let bary = corners.map(|(a, b)| [1.0 - (a + b) as f64 / kf, a as f64 / kf, b as f64 / kf]);
                    let centroid = [0, 1, 2].map(|q| (bary[0][q] + bary[1][q] + bary[2][q]) / 3.0);
                    let (p, _) = at(centroid);
                    let mut rgb = [0f32; 3];
                    let samples = [centroid, mid(centroid, bary[0]), mid(centroid, bary[1]), mid(centroid, bary[2])];
                    for b in samples {
                        let col = mesh.color(t.material, at(b).1);
                        for q in 0..3 {
                            rgb[q] += col[q] / samples.len() as f32;
                        }
                    }
                    g.positions.push(p.as_vec3().to_array());
                    g.opacity_logits.push(logit);
                    g.log_scales.push(scales);
                    g.rotations.push(rot);
                    g.sh.extend(rgb.map(|v| (v - 0.5) / SH_C0));
                }
            }
        }
    }
    g.check_consistent()?;
    Ok(g)
}

fn mid(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|q| 0.5 * (a[q] + b[q]))
}
