//! Outdoor scenes, one of two layouts:
//! - a street: a road with pavements between two rows of buildings (boxes with facade textures,
//!   windows and roofs), with trees, vehicles and street objects from the catalogue;
//! - a park: rolling ground (a height field) with grass, earth and rock textures, paths, and
//!   trees, plants, rocks and garden objects.
//!
//! Both are closed off far away by the buildings or by a ring of trees and hills, so that most of
//! what a camera sees has depth (the sky is the background colour).

use glam::{DMat3, DVec3};

use super::trajectory::Walk;
use super::{yaw, AssetCache, AssetKind, Builder, Composition};
use crate::rng::Rng;
use crate::Result;

pub(super) fn scene(assets: &AssetCache, rng: &mut Rng) -> Result<Composition> {
    if rng.f64() < 0.55 {
        street(assets, rng)
    } else {
        park(assets, rng)
    }
}

/// Places up to `n` catalogue objects of `categories` at the ground points and headings drawn by
/// `at`, skipping those larger than `max_size`; returns their centres.
fn scatter(
    b: &mut Builder,
    assets: &AssetCache,
    rng: &mut Rng,
    n: usize,
    categories: &[&str],
    max_size: f64,
    mut at: impl FnMut(&mut Rng) -> (DVec3, f64),
) -> Vec<DVec3> {
    let mut centres = Vec::new();
    for _ in 0..n * 3 {
        if centres.len() == n {
            break;
        }
        let Some(a) = assets.pick(rng, AssetKind::Furniture, categories) else { break };
        let [sx, sy, sz] = a.size.unwrap_or([1.0; 3]);
        if sx.max(sz).max(sy) > max_size || a.door_or_window {
            continue;
        }
        let Ok(m) = assets.furniture(a) else { continue };
        let (p, theta) = at(rng);
        let rot = yaw(theta);
        b.add_mesh(m, super::source_of(a), |q| p + rot * q);
        centres.push(p + DVec3::Y * (sy / 2.0));
    }
    centres
}

fn street(assets: &AssetCache, rng: &mut Rng) -> Result<Composition> {
    let len = rng.range(30.0, 50.0);
    let road = rng.range(6.0, 10.0); // road width
    let walk_w = rng.range(2.0, 4.0); // pavement width
    let half = road / 2.0 + walk_w; // from the axis to the facades
    let mut b = Builder::default();
    let (m, src) = assets.surface(rng, &["street", "ground"], 0.0)?;
    let p = b.part(m, src);
    b.quad(
        p,
        [
            DVec3::new(-road / 2.0, 0.0, 0.0),
            DVec3::new(road / 2.0, 0.0, 0.0),
            DVec3::new(road / 2.0, 0.0, len),
            DVec3::new(-road / 2.0, 0.0, len),
        ],
        Some(rng.range(3.0, 6.0)),
    );
    let (m, src) = assets.surface(rng, &["floor", "tile", "wall"], 0.1)?;
    let p = b.part(m, src);
    let rep = Some(rng.range(1.0, 3.0));
    for side in [-1.0, 1.0] {
        let (x0, x1) = (side * road / 2.0, side * half);
        let (a, c) = (x0.min(x1), x0.max(x1));
        b.quad(
            p,
            [DVec3::new(a, 0.12, 0.0), DVec3::new(c, 0.12, 0.0), DVec3::new(c, 0.12, len), DVec3::new(a, 0.12, len)],
            rep,
        );
        // the kerb
        b.quad(
            p,
            [DVec3::new(x0, 0.0, 0.0), DVec3::new(x0, 0.0, len), DVec3::new(x0, 0.12, len), DVec3::new(x0, 0.12, 0.0)],
            rep,
        );
    }
    // Buildings: blocks of random width along both sides, and one across each end.
    for side in [-1.0f64, 1.0] {
        let mut z = -2.0;
        while z < len + 2.0 {
            let bw = rng.range(6.0, 16.0);
            let bh = rng.range(6.0, 22.0);
            let depth = rng.range(8.0, 14.0);
            let (m, src) = assets.surface(rng, &["wall", "window", "wood", "tile"], 0.15)?;
            let p = b.part(m, src);
            let c = DVec3::new(side * (half + depth / 2.0), bh / 2.0, z + bw / 2.0);
            // the facade towards the street, the two ends and the roof
            // (no roof: it is above every camera)
            let facade = [true, true, side < 0.0, side > 0.0, false, false];
            b.cuboid(
                p,
                c,
                DMat3::IDENTITY,
                DVec3::new(depth / 2.0, bh / 2.0, bw / 2.0),
                Some(rng.range(2.5, 6.0)),
                facade,
            );
            z += bw + rng.range(0.0, 1.5);
        }
    }
    for (end, facing) in
        [(-6.0, [true, false, false, false, false, false]), (len + 6.0, [false, true, false, false, false, false])]
    {
        let (m, src) = assets.surface(rng, &["wall", "window"], 0.1)?;
        let p = b.part(m, src);
        let bh = rng.range(8.0, 20.0);
        b.cuboid(
            p,
            DVec3::new(0.0, bh / 2.0, end),
            DMat3::IDENTITY,
            DVec3::new(half + 14.0, bh / 2.0, 4.0),
            Some(rng.range(3.0, 6.0)),
            facing,
        );
    }
    // Street furniture on the pavements, vehicles on the road.
    let n = 6 + rng.below(8) as usize;
    let mut targets = scatter(&mut b, assets, rng, n, &["exterior"], 12.0, |r| {
        let side = if r.f64() < 0.5 { -1.0 } else { 1.0 };
        (
            DVec3::new(side * r.range(road / 2.0 + 0.8, half - 0.5), 0.1, r.range(1.0, len - 1.0)),
            r.range(0.0, std::f64::consts::TAU),
        )
    });
    let n = 2 + rng.below(4) as usize;
    targets.extend(scatter(&mut b, assets, rng, n, &["vehicles"], 6.0, |r| {
        let side = if r.f64() < 0.5 { -1.0 } else { 1.0 };
        (
            DVec3::new(side * road / 4.0, 0.0, r.range(2.0, len - 2.0)),
            if r.f64() < 0.5 { 0.0 } else { std::f64::consts::PI },
        )
    }));
    for z in [len * 0.2, len * 0.5, len * 0.8] {
        for side in [-1.0, 1.0] {
            targets.push(DVec3::new(side * half, rng.range(2.0, 6.0), z));
        }
    }
    let walk = Walk {
        lo: DVec3::new(-road / 2.0 + 0.8, 0.0, 3.0),
        hi: DVec3::new(road / 2.0 - 0.8, 30.0, len - 3.0),
        heights: [(0.6, 1.2), (1.4, 1.9)],
        targets,
        min_clearance: 1.0,
        min_hit_fraction: 0.6,
        occupied: Vec::new(),
        ground: None,
    };
    Ok(Composition { parts: b.parts, walk })
}

/// A smooth random height field: a few sinusoids.
struct Hills {
    waves: Vec<(f64, f64, f64, f64)>, // (kx, kz, phase, amplitude)
}

impl Hills {
    fn new(rng: &mut Rng, amplitude: f64) -> Hills {
        let waves = (0..5)
            .map(|_| {
                let a = rng.range(0.0, std::f64::consts::TAU);
                let k = rng.range(0.05, 0.3);
                (k * a.cos(), k * a.sin(), rng.range(0.0, std::f64::consts::TAU), amplitude * rng.range(0.2, 1.0) / 3.0)
            })
            .collect();
        Hills { waves }
    }

    fn height(&self, x: f64, z: f64) -> f64 {
        self.waves.iter().map(|&(kx, kz, ph, a)| a * (kx * x + kz * z + ph).sin()).sum()
    }
}

fn park(assets: &AssetCache, rng: &mut Rng) -> Result<Composition> {
    let size = rng.range(40.0, 60.0);
    let amplitude = rng.range(0.5, 2.5);
    let hills = Hills::new(rng, amplitude);
    // Flatter near the middle, where the cameras walk; rising towards the edges.
    let ground = move |x: f64, z: f64| {
        let r = (x * x + z * z).sqrt() / (size / 2.0);
        hills.height(x, z) * (0.3 + r) + 8.0 * (r.min(1.0) - 0.7).max(0.0).powi(2)
    };
    let mut b = Builder::default();
    // The ground: a grid, in patches of two or three textures.
    let n = 48;
    let cell = size / n as f64;
    // Each texture twice: near the walk at the scene's density, far from it three times coarser.
    let r_walk = size * 0.25;
    let mut textures: Vec<[usize; 2]> = Vec::new();
    for _ in 0..2 + rng.below(2) {
        let (m, src) = assets.surface(rng, &["grass", "ground"], 0.0)?;
        let near = b.part(m.clone(), src.clone());
        let far = b.part(m, src);
        b.parts[far].coarseness = 3.0;
        textures.push([near, far]);
    }
    let patch = Hills::new(rng, 1.0);
    let repeat = Some(rng.range(2.0, 5.0));
    for i in 0..n {
        for j in 0..n {
            let (x0, z0) = (-size / 2.0 + i as f64 * cell, -size / 2.0 + j as f64 * cell);
            let corner = |x: f64, z: f64| DVec3::new(x, ground(x, z), z);
            let t = ((patch.height(x0, z0) + 1.0) * textures.len() as f64 / 2.0).clamp(0.0, textures.len() as f64 - 1.0)
                as usize;
            let (xc, zc) = (x0 + cell / 2.0, z0 + cell / 2.0);
            let far = (xc * xc + zc * zc).sqrt() > r_walk + 8.0;
            b.quad(
                textures[t][far as usize],
                [corner(x0, z0 + cell), corner(x0 + cell, z0 + cell), corner(x0 + cell, z0), corner(x0, z0)],
                repeat,
            );
        }
    }
    let n = 14 + rng.below(12) as usize;
    let mut targets = scatter(&mut b, assets, rng, n, &["exterior"], 15.0, |r| {
        // outside the walking ring, or well inside it
        let a = r.range(0.0, std::f64::consts::TAU);
        let rad = if r.f64() < 0.7 { r.range(r_walk + 3.0, size * 0.45) } else { r.range(0.0, r_walk - 3.0) };
        let (x, z) = (rad * a.cos(), rad * a.sin());
        // a little into the ground, so that a slope leaves no gap under the object
        (DVec3::new(x, ground(x, z) - 0.05, z), r.range(0.0, std::f64::consts::TAU))
    });
    targets.push(DVec3::new(0.0, ground(0.0, 0.0) + 1.0, 0.0));
    let walk = Walk {
        lo: DVec3::new(-r_walk, 0.0, -r_walk),
        hi: DVec3::new(r_walk, 40.0, r_walk),
        heights: [(0.6, 1.2), (1.4, 1.9)],
        targets,
        min_clearance: 1.0,
        min_hit_fraction: 0.5,
        occupied: Vec::new(),
        ground: Some(Box::new(ground)),
    };
    Ok(Composition { parts: b.parts, walk })
}
