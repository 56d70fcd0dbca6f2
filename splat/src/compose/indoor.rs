//! A furnished room: textured or painted walls, floor and ceiling; windows (a photograph of a
//! view in a frame) and framed pictures; a door; furniture along the walls and in the room,
//! with small objects on the furniture that has a top.

use glam::{DMat3, DVec3};

use super::trajectory::Walk;
use super::{yaw, AssetCache, AssetKind, Builder, Composition};
use crate::mesh::Material;
use crate::rng::Rng;
use crate::Result;

/// Room types and the catalogue categories they furnish from.
const ROOMS: [(&str, &[&str]); 5] = [
    ("living room", &["living room", "miscellaneous", "lights"]),
    ("bedroom", &["bedroom", "living room", "miscellaneous"]),
    ("kitchen", &["kitchen", "miscellaneous"]),
    ("office", &["office", "living room", "miscellaneous"]),
    ("bathroom", &["bathroom", "miscellaneous"]),
];

/// An occupied floor rectangle (x0, z0, x1, z1).
type Rect = [f64; 4];

fn overlaps(a: &Rect, b: &Rect, margin: f64) -> bool {
    a[0] < b[2] + margin && b[0] < a[2] + margin && a[1] < b[3] + margin && b[1] < a[3] + margin
}

pub(super) fn room(assets: &AssetCache, rng: &mut Rng) -> Result<Composition> {
    let (w, d, h) = (rng.range(3.5, 8.0), rng.range(3.0, 7.0), rng.range(2.4, 3.2));
    let mut b = Builder::default();

    // Floor, ceiling, walls.
    let (floor_mat, floor_src) = assets.surface(rng, &["wood", "floor", "carpet", "tile"], 0.05)?;
    let floor_repeat = if floor_src.category == "tile" { rng.range(0.3, 0.8) } else { rng.range(0.8, 2.0) };
    let p = b.part(floor_mat, floor_src);
    b.quad(
        p,
        [DVec3::new(0.0, 0.0, d), DVec3::new(w, 0.0, d), DVec3::new(w, 0.0, 0.0), DVec3::ZERO],
        Some(floor_repeat),
    );
    let (ceil_mat, ceil_src) = assets.surface(rng, &["wood", "wall"], 0.7)?;
    let p = b.part(ceil_mat, ceil_src);
    b.quad(
        p,
        [DVec3::new(0.0, h, 0.0), DVec3::new(w, h, 0.0), DVec3::new(w, h, d), DVec3::new(0.0, h, d)],
        Some(rng.range(1.0, 2.5)),
    );
    // Walls as (start, end) along the floor, seen from inside.
    let walls = [
        (DVec3::new(0.0, 0.0, 0.0), DVec3::new(w, 0.0, 0.0)),
        (DVec3::new(w, 0.0, 0.0), DVec3::new(w, 0.0, d)),
        (DVec3::new(w, 0.0, d), DVec3::new(0.0, 0.0, d)),
        (DVec3::new(0.0, 0.0, d), DVec3::new(0.0, 0.0, 0.0)),
    ];
    let main_wall = assets.surface(rng, &["wall", "wallpaper", "tile", "wood"], 0.35)?;
    let accent = rng.below(6) as usize; // 0..3: that wall differs; 4, 5: all the same
    let wall_repeat = rng.range(1.0, 2.5);
    let main_part = b.part(main_wall.0, main_wall.1);
    for (k, (s, e)) in walls.iter().enumerate() {
        let part = if k == accent {
            let (m, src) = assets.surface(rng, &["wall", "wallpaper", "tile", "wood"], 0.4)?;
            b.part(m, src)
        } else {
            main_part
        };
        b.quad(part, [*s, *e, *e + DVec3::Y * h, *s + DVec3::Y * h], Some(wall_repeat));
    }
    // The inward normal and unit direction of wall k.
    let wall_frame = |k: usize| {
        let (s, e) = walls[k];
        let dir = (e - s).normalize();
        (s, dir, DVec3::Y.cross(dir).normalize() * -1.0, (e - s).length())
    };

    // Windows (a view in a frame) and pictures: flat photographs slightly off a wall.
    let frame_mat = |rng: &mut Rng| -> Result<(Material, super::SourceUse)> { assets.surface(rng, &["wood"], 0.6) };
    let mut wall_items: Vec<(usize, f64, f64)> = Vec::new(); // (wall, start, end) along the wall
    let windows = rng.below(3) as usize + rng.below(2) as usize;
    let pictures = rng.below(4) as usize;
    for i in 0..windows + pictures {
        let Some(photo) = assets.pick(rng, AssetKind::Photo, &[]) else { break };
        let is_window = i < windows;
        let k = rng.below(4) as usize;
        let (s, dir, n, len) = wall_frame(k);
        let pw = if is_window { rng.range(0.9, 1.8) } else { rng.range(0.4, 1.2) };
        let ph = if is_window { rng.range(1.0, 1.5).min(h - 1.2) } else { pw * rng.range(0.6, 0.8) };
        if pw + 0.4 > len {
            continue;
        }
        let at = rng.range(0.2, len - pw - 0.2);
        if wall_items.iter().any(|&(wk, a, e)| wk == k && at < e + 0.2 && a < at + pw + 0.2) {
            continue;
        }
        wall_items.push((k, at, at + pw));
        let y0 = if is_window { rng.range(0.8, 1.0) } else { rng.range(1.2, 1.6) };
        let (m, src) = assets.material(photo)?;
        let p = b.part(m, src);
        let o = s + dir * at + DVec3::Y * y0 + n * 0.02;
        b.quad(p, [o, o + dir * pw, o + dir * pw + DVec3::Y * ph, o + DVec3::Y * ph], None);
        // The frame: four thin boards around it.
        let (fm, fsrc) = frame_mat(rng)?;
        let fp = b.part(fm, fsrc);
        let t = if is_window { 0.06 } else { 0.03 };
        let rot = DMat3::from_cols(dir, DVec3::Y, n);
        let c = o + dir * (pw / 2.0) + DVec3::Y * (ph / 2.0);
        for (off, half) in [
            (DVec3::Y * (ph / 2.0 + t / 2.0), DVec3::new(pw / 2.0 + t, t / 2.0, t / 2.0)),
            (-DVec3::Y * (ph / 2.0 + t / 2.0), DVec3::new(pw / 2.0 + t, t / 2.0, t / 2.0)),
            (dir * (pw / 2.0 + t / 2.0), DVec3::new(t / 2.0, ph / 2.0, t / 2.0)),
            (-dir * (pw / 2.0 + t / 2.0), DVec3::new(t / 2.0, ph / 2.0, t / 2.0)),
        ] {
            b.cuboid(fp, c + off, rot, half, Some(0.5), [true, false, true, true, true, true]);
        }
    }

    // A door: a catalogue door, else a wooden board in a frame.
    let mut occupied: Vec<Rect> = Vec::new();
    {
        let k = rng.below(4) as usize;
        let (s, dir, n, len) = wall_frame(k);
        let dw = 0.9;
        let at = rng.range(0.3, (len - dw - 0.3).max(0.31));
        let centre = s + dir * (at + dw / 2.0);
        let door = assets
            .pick(rng, AssetKind::Furniture, &["doors and windows"])
            .filter(|a| a.name.to_lowercase().contains("door"));
        if let Some(a) = door {
            let m = assets.furniture(a)?;
            let rot = DMat3::from_cols(dir, DVec3::Y, n);
            b.add_mesh(m, super::source_of(a), |p| centre + rot * p);
        } else {
            let (m, src) = assets.surface(rng, &["wood"], 0.3)?;
            let p = b.part(m, src);
            let o = s + dir * at + n * 0.03;
            b.quad(p, [o, o + dir * dw, o + dir * dw + DVec3::Y * 2.05, o + DVec3::Y * 2.05], None);
        }
        // keep the floor in front of the door free
        let f = centre + n * 0.5;
        occupied.push([f.x - 0.6, f.z - 0.6, f.x + 0.6, f.z + 0.6]);
    }

    // Furniture.
    let (_, categories) = ROOMS[rng.below(ROOMS.len() as u64) as usize];
    let want = 5 + rng.below(10) as usize;
    let mut targets = Vec::new();
    let mut tops: Vec<(DVec3, f64, f64, f64)> = Vec::new(); // (centre on top, half x, half z, yaw)
    let mut placed = 0;
    for _ in 0..want * 6 {
        if placed == want {
            break;
        }
        let Some(a) = assets.pick(rng, AssetKind::Furniture, categories) else { break };
        let [sx, sy, sz] = a.size.unwrap_or([1.0; 3]);
        if a.door_or_window || sy > h - 0.1 || sx.max(sz) > 0.45 * w.min(d) || sx.max(sz) < 0.15 {
            continue;
        }
        // Against a wall (back to it, facing in) or free in the room.
        let (centre, theta) = if rng.f64() < 0.7 {
            let k = rng.below(4) as usize;
            let (s, dir, n, len) = wall_frame(k);
            if sx + 0.1 > len {
                continue;
            }
            let along = rng.range(sx / 2.0 + 0.05, len - sx / 2.0 - 0.05);
            let theta = n.x.atan2(n.z); // the model's +z (front) along the inward normal
            (s + dir * along + n * (sz / 2.0 + 0.02), theta)
        } else {
            let theta = rng.range(0.0, std::f64::consts::TAU);
            (DVec3::new(rng.range(0.8, w - 0.8), 0.0, rng.range(0.8, d - 0.8)), theta)
        };
        let (c, s) = (theta.cos().abs(), theta.sin().abs());
        let (hx, hz) = ((sx * c + sz * s) / 2.0, (sx * s + sz * c) / 2.0);
        let rect = [centre.x - hx, centre.z - hz, centre.x + hx, centre.z + hz];
        if rect[0] < -0.01
            || rect[1] < -0.01
            || rect[2] > w + 0.01
            || rect[3] > d + 0.01
            || occupied.iter().any(|o| overlaps(o, &rect, 0.1))
        {
            continue;
        }
        let m = match assets.furniture(a) {
            Ok(m) => m,
            Err(e) => {
                eprintln!("compose: skipping {}: {e}", a.file);
                continue;
            }
        };
        let rot = yaw(theta);
        b.add_mesh(m, super::source_of(a), |p| centre + rot * p);
        occupied.push(rect);
        targets.push(centre + DVec3::Y * (sy / 2.0));
        if let Some(top) = a.top.filter(|&t| t > 0.3 && t < 1.6) {
            tops.push((centre + DVec3::Y * top, sx / 2.0, sz / 2.0, theta));
        }
        placed += 1;
    }

    // Clutter on tops: small objects.
    for (top, hx, hz, theta) in tops {
        for _ in 0..1 + rng.below(3) {
            let Some(a) =
                assets.pick(rng, AssetKind::Furniture, &["miscellaneous", "kitchen", "living room", "office"])
            else {
                break;
            };
            let [sx, sy, sz] = a.size.unwrap_or([1.0; 3]);
            if sx.max(sz) > 0.8 * hx.min(hz) * 2.0 || sy > 0.6 || a.door_or_window {
                continue;
            }
            let Ok(m) = assets.furniture(a) else { continue };
            let local =
                DVec3::new(rng.range(-hx + sx / 2.0, hx - sx / 2.0), 0.0, rng.range(-hz + sz / 2.0, hz - sz / 2.0));
            let at = top + yaw(theta) * local;
            let rot = yaw(theta + rng.range(-0.6, 0.6));
            b.add_mesh(m, super::source_of(a), |p| at + rot * p);
        }
    }

    for k in 0..4 {
        let (s, dir, _, len) = wall_frame(k);
        targets.push(s + dir * (len / 2.0) + DVec3::Y * (h / 2.0));
    }
    let walk = Walk {
        lo: DVec3::new(0.45, 0.0, 0.45),
        hi: DVec3::new(w - 0.45, h, d - 0.45),
        heights: [(0.25, 0.7), (1.2, 1.8f64.min(h - 0.4))],
        targets,
        min_clearance: 0.35,
        min_hit_fraction: 0.97,
        occupied,
        ground: None,
    };
    Ok(Composition { parts: b.parts, walk })
}
