//! `matchgs datagen mesh2splat` end to end: an OBJ with its MTL and texture to a PLY that the
//! splat reader takes back, and bad arguments refused before any work.

mod common;

use std::path::PathBuf;

use common::{assert_refused, bounded, os};

fn tmp() -> PathBuf {
    let d = std::env::temp_dir().join(format!("matchgs_mesh2splat_cli_{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn an_obj_becomes_a_ply_of_plane_gaussians() {
    let d = tmp();
    let tex = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../splat/assets/coffee.jpg");
    std::fs::write(d.join("q.mtl"), format!("newmtl m\nmap_Kd {}\n", tex.display())).unwrap();
    std::fs::write(
        d.join("q.obj"),
        "mtllib q.mtl\nusemtl m\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nf 1/1 2/2 3/3\nf 1/1 3/3 4/4\n",
    )
    .unwrap();
    let (obj, out) = (d.join("q.obj"), d.join("q.ply"));
    let (o, p) = (obj.to_str().unwrap(), out.to_str().unwrap());
    let r =
        bounded(&os(&["datagen", "mesh2splat", "--mesh", o, "--out", p, "--distance", "2", "--focal-px", "100"]), 60);
    assert!(r.ok, "{} {}", r.stdout, r.stderr);
    assert!(r.stdout.contains("2 triangles"), "{}", r.stdout);
    let g = matchgs_splat::ply::read(&out).unwrap();
    // Spacing 1.5 * 2 / 100 = 0.03: the longest edge (the diagonal, 1.41) is cut 48 times, so
    // each triangle holds 48^2 Gaussians.
    assert_eq!(g.len(), 2 * 48 * 48);
    assert!(g.positions.iter().all(|p| p[2] == 0.0 && (0.0..=1.0).contains(&p[0]) && (0.0..=1.0).contains(&p[1])));
    for (args, needle) in [
        (vec!["--footprint-px", "0"], "footprint"),
        (vec!["--opacity", "1"], "opacity"),
        (vec!["--distance", "nan"], "distance"),
        (vec!["--max-gaussians", "10"], "limit"),
    ] {
        let mut all = vec!["datagen", "mesh2splat", "--mesh", o, "--out", p];
        all.extend(args);
        assert_refused(&bounded(&os(&all), 60), &[needle]);
    }
}
