//! Ray-triangle intersection over a bounding-volume hierarchy: the mesh's own depth and
//! colour, against which its Gaussians are checked.

use glam::DVec3;

use super::TriMesh;
use crate::camera::Camera;

/// The nearest intersection of a ray: distance along the (unnormalised) ray, triangle and the
/// barycentric weights of its corners 1 and 2.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    pub t: f64,
    pub triangle: usize,
    pub b1: f64,
    pub b2: f64,
}

struct Node {
    lo: DVec3,
    hi: DVec3,
    /// Leaf: `count > 0` triangles from `first` in `order`; inner: children `first`, `first + 1`.
    first: usize,
    count: usize,
}

/// A median-split BVH over a mesh's triangles.
pub struct Raycaster<'m> {
    mesh: &'m TriMesh,
    order: Vec<usize>,
    nodes: Vec<Node>,
}

const LEAF: usize = 4;

impl<'m> Raycaster<'m> {
    /// Builds the hierarchy (the mesh must be [`TriMesh::validate`]d).
    pub fn new(mesh: &'m TriMesh) -> Raycaster<'m> {
        let mut r = Raycaster { mesh, order: (0..mesh.triangles.len()).collect(), nodes: Vec::new() };
        let centroids: Vec<DVec3> = mesh
            .triangles
            .iter()
            .map(|t| {
                let [a, b, c] = mesh.corners(t);
                (a + b + c) / 3.0
            })
            .collect();
        r.nodes.push(Node { lo: DVec3::ZERO, hi: DVec3::ZERO, first: 0, count: 0 });
        let mut stack = vec![(0usize, 0usize, mesh.triangles.len())];
        while let Some((node, start, end)) = stack.pop() {
            let (lo, hi) = r.order[start..end].iter().fold(
                (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY)),
                |(lo, hi), &t| {
                    let [a, b, c] = mesh.corners(&mesh.triangles[t]);
                    (lo.min(a).min(b).min(c), hi.max(a).max(b).max(c))
                },
            );
            r.nodes[node].lo = lo;
            r.nodes[node].hi = hi;
            if end - start <= LEAF {
                r.nodes[node].first = start;
                r.nodes[node].count = end - start;
                continue;
            }
            let ext = hi - lo;
            let axis = if ext.x >= ext.y && ext.x >= ext.z {
                0
            } else if ext.y >= ext.z {
                1
            } else {
                2
            };
            let mid = (start + end) / 2;
            r.order[start..end]
                .select_nth_unstable_by(mid - start, |&a, &b| centroids[a][axis].total_cmp(&centroids[b][axis]));
            let left = r.nodes.len();
            r.nodes.push(Node { lo: DVec3::ZERO, hi: DVec3::ZERO, first: 0, count: 0 });
            r.nodes.push(Node { lo: DVec3::ZERO, hi: DVec3::ZERO, first: 0, count: 0 });
            r.nodes[node].first = left;
            stack.push((left, start, mid));
            stack.push((left + 1, mid, end));
        }
        r
    }

    /// The nearest hit of the ray `o + t d`, `t > 1e-9`.
    pub fn hit(&self, o: DVec3, d: DVec3) -> Option<Hit> {
        let inv = d.recip();
        let mut best: Option<Hit> = None;
        let mut stack = vec![0usize];
        while let Some(k) = stack.pop() {
            let n = &self.nodes[k];
            let (t0, t1) = ((n.lo - o) * inv, (n.hi - o) * inv);
            let near = t0.min(t1).max_element().max(0.0);
            let far = t0.max(t1).min_element();
            if near > far || best.is_some_and(|b| near > b.t) {
                continue;
            }
            if n.count == 0 {
                stack.push(n.first);
                stack.push(n.first + 1);
                continue;
            }
            for &t in &self.order[n.first..n.first + n.count] {
                let [a, b, c] = self.mesh.corners(&self.mesh.triangles[t]);
                if let Some((dist, b1, b2)) = intersect(o, d, a, b, c) {
                    if best.is_none_or(|h| dist < h.t) {
                        best = Some(Hit { t: dist, triangle: t, b1, b2 });
                    }
                }
            }
        }
        best
    }

    /// The z-depth map of `cam` (row-major, 0 where the ray misses), at pixel centres.
    pub fn depth_map(&self, cam: &Camera) -> Vec<f32> {
        self.map(cam, |h, _| h.t as f32).into_iter().map(|z| z.unwrap_or(0.0)).collect()
    }

    /// The colour the textured mesh shows `cam` (row-major RGB, `background` where it misses):
    /// each pixel centre's nearest surface point, its texture bilinearly sampled.
    pub fn color_map(&self, cam: &Camera, background: [f32; 3]) -> Vec<f32> {
        let mesh = self.mesh;
        let img = self.map(cam, |h, _| {
            let tri = &mesh.triangles[h.triangle];
            let uv = mesh.corner_uvs(tri);
            let b0 = 1.0 - h.b1 - h.b2;
            let w = [0, 1].map(|i| b0 * uv[0][i] + h.b1 * uv[1][i] + h.b2 * uv[2][i]);
            mesh.color(tri.material, w)
        });
        let (w, h) = (cam.width as usize, cam.height as usize);
        let mut out = Vec::with_capacity(w * h * 3);
        for p in img {
            out.extend_from_slice(&p.unwrap_or(background));
        }
        out
    }

    /// `f` at each pixel centre's hit (`None` on a miss); `t` of the hit is the z-depth, since
    /// the ray is `cam.ray(u, v)` with unit z in the camera frame.
    fn map<T>(&self, cam: &Camera, f: impl Fn(&Hit, (usize, usize)) -> T) -> Vec<Option<T>> {
        let (w, h) = (cam.width as usize, cam.height as usize);
        let (o, to_world) = (cam.c(), cam.r().transpose());
        let mut out = Vec::with_capacity(w * h);
        for y in 0..h {
            for x in 0..w {
                let d = to_world * cam.ray(x as f64, y as f64);
                out.push(self.hit(o, d).map(|hit| f(&hit, (x, y))));
            }
        }
        out
    }
}

/// Möller-Trumbore: `(t, b1, b2)` of the ray `o + t d` and triangle `abc`.
fn intersect(o: DVec3, d: DVec3, a: DVec3, b: DVec3, c: DVec3) -> Option<(f64, f64, f64)> {
    let (e1, e2) = (b - a, c - a);
    let p = d.cross(e2);
    let det = e1.dot(p);
    if det.abs() < 1e-15 {
        return None;
    }
    let inv = 1.0 / det;
    let s = o - a;
    let b1 = s.dot(p) * inv;
    if !(0.0..=1.0).contains(&b1) {
        return None;
    }
    let q = s.cross(e1);
    let b2 = d.dot(q) * inv;
    if b2 < 0.0 || b1 + b2 > 1.0 {
        return None;
    }
    let t = e2.dot(q) * inv;
    (t > 1e-9).then_some((t, b1, b2))
}
