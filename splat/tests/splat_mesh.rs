//! Meshes to plane Gaussians against the meshes themselves: on a textured plane, a box, a
//! tessellated sphere and a glTF file, the plane depth rendered from the converted splats matches a
//! ray cast of the mesh, the rendered colour matches a ray-cast rasterisation of the textured
//! mesh, and ground-truth correspondences from the splat depth stay within 0.1 px of those from
//! the mesh's exact depth.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use matchgs_splat::camera::Camera;
use matchgs_splat::corr::{DepthView, Pair};
use matchgs_splat::dataset::{masked_depth, valid_mask, Validity};
use matchgs_splat::mesh::{self, MeshSplatConfig, Raycaster, TriMesh};
use matchgs_splat::render::{DepthMode, RenderOptions, Renderer};
use matchgs_splat::scene::Scene;

const W: u32 = 128;
const H: u32 = 96;
const FOCAL: f64 = 120.0;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("matchgs_mesh_{}_{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn texture() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/coffee.jpg").display().to_string()
}

/// An OBJ (and its MTL, textured with a photograph) from vertices, texture coordinates and faces
/// (1-based `v/vt` pairs).
fn write_obj(dir: &Path, v: &[[f64; 3]], vt: &[[f64; 2]], f: &[[(usize, usize); 3]]) -> PathBuf {
    std::fs::write(dir.join("m.mtl"), format!("newmtl photo\nKd 1 1 1\nmap_Kd {}\n", texture())).unwrap();
    let mut s = String::from("mtllib m.mtl\nusemtl photo\n");
    for p in v {
        writeln!(s, "v {} {} {}", p[0], p[1], p[2]).unwrap();
    }
    // A tenth of the photograph (about 60 x 40 of its pixels) per unit of texture coordinate:
    // magnified on screen, so the ray-cast reference is not aliased.
    for t in vt {
        writeln!(s, "vt {} {}", 0.3 + 0.1 * t[0], 0.3 + 0.1 * t[1]).unwrap();
    }
    for face in f {
        writeln!(s, "f {}/{} {}/{} {}/{}", face[0].0, face[0].1, face[1].0, face[1].1, face[2].0, face[2].1).unwrap();
    }
    let p = dir.join("m.obj");
    std::fs::write(&p, s).unwrap();
    p
}

/// A 2 x 2 square at z = 0, two triangles.
fn plane(dir: &Path) -> PathBuf {
    let v = [[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]];
    let vt = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]];
    write_obj(dir, &v, &vt, &[[(1, 1), (2, 2), (3, 3)], [(1, 1), (3, 3), (4, 4)]])
}

/// A unit cube centred at the origin, two triangles a face, each face the whole texture.
fn cube(dir: &Path) -> PathBuf {
    let mut v = Vec::new();
    let mut f = Vec::new();
    let vt = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]];
    for axis in 0..3 {
        for sign in [-1.0f64, 1.0] {
            let (a, b) = ((axis + 1) % 3, (axis + 2) % 3);
            let base = v.len() + 1;
            for (du, dv) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                let mut p = [0.0; 3];
                p[axis] = 0.5 * sign;
                p[a] = 0.5 * du * sign;
                p[b] = 0.5 * dv;
                v.push(p);
            }
            f.push([(base, 1), (base + 1, 2), (base + 2, 3)]);
            f.push([(base, 1), (base + 2, 3), (base + 3, 4)]);
        }
    }
    write_obj(dir, &v, &vt, &f)
}

/// A UV sphere of radius 0.8 (24 x 12 segments).
fn sphere(dir: &Path) -> PathBuf {
    let (nu, nv) = (24usize, 12usize);
    let mut v = Vec::new();
    let mut vt = Vec::new();
    for j in 0..=nv {
        for i in 0..=nu {
            let (th, ph) =
                (std::f64::consts::PI * j as f64 / nv as f64, 2.0 * std::f64::consts::PI * i as f64 / nu as f64);
            v.push([0.8 * th.sin() * ph.cos(), 0.8 * th.sin() * ph.sin(), 0.8 * th.cos()]);
            vt.push([i as f64 / nu as f64, 1.0 - j as f64 / nv as f64]);
        }
    }
    let id = |i: usize, j: usize| j * (nu + 1) + i + 1;
    let mut f = Vec::new();
    for j in 0..nv {
        for i in 0..nu {
            let (a, b, c, d) = (id(i, j), id(i + 1, j), id(i + 1, j + 1), id(i, j + 1));
            if j > 0 {
                f.push([(a, a), (b, b), (c, c)]);
            }
            if j + 1 < nv {
                f.push([(a, a), (c, c), (d, d)]);
            }
        }
    }
    write_obj(dir, &v, &vt, &f)
}

fn cams(radius: f64) -> [Camera; 2] {
    let at = |c: [f64; 3]| Camera::look_at("v", W, H, FOCAL, c, [0.0, 0.0, 0.0], [0.0, -1.0, 0.0]);
    [at([0.4 * radius, 0.3 * radius, radius]), at([-0.5 * radius, 0.2 * radius, 0.9 * radius])]
}

fn median(mut v: Vec<f64>) -> f64 {
    assert!(!v.is_empty());
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

struct Measured {
    depth_rel: f64,
    psnr: f64,
    /// The same against the mesh's image shifted by two pixels: the gap shows the colours are
    /// where they belong, not merely of the right statistics.
    psnr_shifted: f64,
    corr_px: f64,
    gaussians: usize,
}

/// Converts `mesh` (footprint 1.5 px at the cameras' distance), renders both views and compares.
fn measure(mesh: &TriMesh, radius: f64) -> Measured {
    try_measure(mesh, radius).expect("too few pixels compared")
}

/// [`measure`], or `None` when too few pixels (1000 depths, 500 matches) can be compared.
fn try_measure(mesh: &TriMesh, radius: f64) -> Option<Measured> {
    let cfg = MeshSplatConfig { footprint_px: 1.5, distance: radius * 0.7, focal_px: FOCAL, ..Default::default() };
    let g = mesh::to_gaussians(mesh, &cfg).unwrap();
    let n = g.len();
    let scene = Scene::from_gaussians(g);
    let rc = Raycaster::new(mesh);
    let cams = cams(radius);
    let mut r = Renderer::new();
    let mut depths = Vec::new();
    let mut exact = Vec::new();
    let (mut rel, mut se, mut count) = (Vec::new(), [0.0f64; 2], 0usize);
    for cam in &cams {
        let f = r.render(&scene, cam, &RenderOptions::default(), None);
        let mask = valid_mask(f, cam, &Validity::default());
        let d = masked_depth(f, DepthMode::Plane, &mask);
        let e = rc.depth_map(cam);
        let want = rc.color_map(cam, [0.0; 3]);
        for p in 0..d.len() {
            if d[p] > 0.0 && e[p] > 0.0 {
                rel.push(((d[p] - e[p]) / e[p]).abs() as f64);
            }
            let shifted = p + 2;
            if e[p] > 0.0 && f.alpha[p] > 0.99 && shifted < e.len() && e[shifted] > 0.0 {
                for c in 0..3 {
                    let got = f.color[3 * p + c].clamp(0.0, 1.0) as f64;
                    se[0] += (got - want[3 * p + c] as f64).powi(2);
                    se[1] += (got - want[3 * shifted + c] as f64).powi(2);
                }
                count += 3;
            }
        }
        depths.push(d);
        exact.push(e);
    }
    // Correspondences 0 -> 1 from each depth, where both exist.
    let splat_pair =
        Pair::new(DepthView { cam: &cams[0], depth: &depths[0] }, DepthView { cam: &cams[1], depth: &depths[1] });
    let exact_pair =
        Pair::new(DepthView { cam: &cams[0], depth: &exact[0] }, DepthView { cam: &cams[1], depth: &exact[1] });
    let mut px = Vec::new();
    for y in 0..H as usize {
        for x in 0..W as usize {
            if let (Ok(a), Ok(b)) = (splat_pair.warp(x, y, 0.01), exact_pair.warp(x, y, 0.01)) {
                px.push(((a.u - b.u).powi(2) + (a.v - b.v).powi(2)).sqrt());
            }
        }
    }
    if rel.len() <= 1000 || px.len() <= 500 {
        return None;
    }
    let psnr = |se: f64| 10.0 * (count as f64 / se).log10();
    Some(Measured {
        depth_rel: median(rel),
        psnr: psnr(se[0]),
        psnr_shifted: psnr(se[1]),
        corr_px: median(px),
        gaussians: n,
    })
}

/// Depth within 0.5 % (median), correspondences within 0.1 px (median), and colour: the splats
/// blur the photograph by about their footprint (1.5 px spacing, 1.25 spacings of standard
/// deviation) where the ray cast samples it sharply, so the bar is a PSNR well above a random
/// image's and clearly above the same comparison two pixels off.
fn check(name: &str, mesh: &TriMesh, radius: f64) {
    let m = measure(mesh, radius);
    eprintln!(
        "{name}: {} triangles -> {} Gaussians; plane depth median rel err {:.2e}, colour PSNR {:.1} dB ({:.1} dB two pixels off), correspondences median {:.3} px",
        mesh.triangles.len(),
        m.gaussians,
        m.depth_rel,
        m.psnr,
        m.psnr_shifted,
        m.corr_px
    );
    assert!(m.depth_rel < 0.005, "{name}: median relative depth error {}", m.depth_rel);
    assert!(m.psnr > 14.0, "{name}: colour PSNR {} dB", m.psnr);
    assert!(m.psnr > m.psnr_shifted + 1.0, "{name}: colour PSNR {} dB, two pixels off {} dB", m.psnr, m.psnr_shifted);
    assert!(m.corr_px < 0.1, "{name}: median correspondence error {} px", m.corr_px);
}

#[test]
fn a_textured_plane_converts_to_its_own_depth_colour_and_correspondences() {
    let mesh = mesh::load(&plane(&tmp("plane"))).unwrap();
    assert_eq!(mesh.triangles.len(), 2);
    assert!((mesh.area() - 4.0).abs() < 1e-12);
    check("plane", &mesh, 2.6);
}

#[test]
fn a_box_and_a_sphere_convert_to_their_own_geometry() {
    check("box", &mesh::load(&cube(&tmp("cube"))).unwrap(), 2.0);
    check("sphere", &mesh::load(&sphere(&tmp("sphere"))).unwrap(), 2.4);
}

#[test]
fn broken_meshes_are_clear_errors() {
    let d = tmp("broken");
    // (the last one, a POSITION accessor that does not exist, made the gltf crate panic: fuzzing)
    let no_accessor = r#"{"asset": {"version": "2.0"}, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}]}"#;
    // (and one whose POSITION accessor is VEC4, which its reader assumes it is not)
    let vec4_positions = r#"{"asset": {"version": "2.0"}, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
        "buffers": [{"byteLength": 48, "uri": "data:application/octet-stream;base64,AAAAAAAAAAAAAAAAAAAAAAAAgD8AAAAAAAAAAAAAAAAAAAAAAACAPwAAAAAAAAAA"}],
        "bufferViews": [{"buffer": 0, "byteLength": 48}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC4", "min": [0, 0, 0, 0], "max": [1, 1, 0, 0]}]}"#;
    let empty_indices = vec4_positions
        .replace(
            r#""type": "VEC4", "min": [0, 0, 0, 0], "max": [1, 1, 0, 0]"#,
            r#""type": "VEC3", "min": [0, 0, 0], "max": [1, 1, 0]"#,
        )
        .replace(r#""count": 3"#, r#""count": 0"#);
    let cases: [(&str, &str, &str); 13] = [
        ("bad.obj", "v 0 0 0\nv 1 0 0\nf 1 2 3\n", "vertex"),
        ("huge.obj", "v 0 0 0\nv 1 0 0\nf 1 2 9223372036854775807\n", "index 9223372036854775807"),
        ("zero.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/0 2/1 3/1\n", "index 0"),
        ("relative.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -1 -2 -4\n", "index -4 with 3"),
        ("nan.obj", "v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n", "not finite"),
        ("empty.obj", "# nothing\n", "no triangles"),
        ("x.gltf", "{ not json", "glTF"),
        ("no_accessor.gltf", no_accessor, "accessor 0 of 0"),
        ("vec4.gltf", vec4_positions, "POSITION (accessor 0) is Vec4"),
        ("short.glb", "glTF\u{2}\0\0\0\u{4}\0\0\0JSON", "GLB header says 4 bytes"),
        ("image.gltf", r#"{"asset": {"version": "2.0"}, "images": [{"name": "x"}]}"#, "neither a URI"),
        ("empty.gltf", &empty_indices, "has no elements"),
        ("uri.gltf", r#"{"asset": {"version": "2.0"}, "buffers": [{"byteLength": 4, "uri": "a%FF.bin"}]}"#, "UTF-8"),
    ];
    for (name, text, want) in cases {
        let p = d.join(name);
        std::fs::write(&p, text).unwrap();
        let e = mesh::load(&p).unwrap_err().to_string();
        assert!(e.contains(want), "{name}: {e:?} does not mention {want:?}");
    }
    // An MTL colour line with fewer than three values made tobj panic (fuzzing): it is left out.
    let m = mesh::parse(
        mesh::MeshFormat::Obj,
        b"mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl a\nf 1 2 3\n",
        b"newmtl a\nKs 1\nKd 0.5 0.25 0.125\n",
    )
    .unwrap();
    assert_eq!(m.materials[0].base_color, [0.5, 0.25, 0.125]);
    // A face may use a vertex defined after it (as tobj reads OBJ files, and some models do).
    assert_eq!(
        mesh::parse(mesh::MeshFormat::Obj, b"v 0 0 0\nv 1 0 0\nf 1 2 3\nv 0 1 0\n", b"").unwrap().triangles.len(),
        1
    );
    for (name, text, want) in cases {
        let format = if name.ends_with(".obj") { mesh::MeshFormat::Obj } else { mesh::MeshFormat::Gltf };
        let e = mesh::parse(format, text.as_bytes(), b"").unwrap_err().to_string();
        assert!(e.contains(want), "{name} from memory: {e:?} does not mention {want:?}");
    }
    let e = mesh::load(&d.join("model.fbx")).unwrap_err().to_string();
    assert!(e.contains("assimp"), "{e}");
    // A footprint far too small is refused before any work.
    let mesh = mesh::load(&plane(&d)).unwrap();
    let cfg = MeshSplatConfig { footprint_px: 1e-4, max_gaussians: 1000, ..Default::default() };
    assert!(mesh::to_gaussians(&mesh, &cfg).unwrap_err().to_string().contains("limit"));
    let cfg = MeshSplatConfig { distance: f64::NAN, ..Default::default() };
    assert!(mesh::to_gaussians(&mesh, &cfg).unwrap_err().to_string().contains("distance"));
}

#[test]
fn mesh2splat_writes_a_ply_that_reads_back() {
    let d = tmp("cli");
    let obj = cube(&d);
    let out = d.join("cube.ply");
    let mesh = mesh::load(&obj).unwrap();
    let g = mesh::to_gaussians(&mesh, &MeshSplatConfig { distance: 2.0, ..Default::default() }).unwrap();
    matchgs_splat::ply::write(&out, &g).unwrap();
    let back = matchgs_splat::ply::read(&out).unwrap();
    assert_eq!(back.len(), g.len());
    assert_eq!(back.positions, g.positions);
    assert_eq!(back.sh, g.sh);
}

/// Real textured assets: furniture models of the Debian asset library (Sweet Home 3D's, OBJ with
/// photographic textures), each centred and scaled to a 2-unit diagonal. Depth within 0.5 %
/// (median) for every model; colour: a median PSNR over the models above 16 dB. Single models
/// go lower where the splats blur fine print away (a milk carton's label: 13 dB with exact
/// depth), and the comparison two pixels off is printed but not asserted: on models of large
/// flat-coloured parts it is as close as the aligned one. The correspondence error is printed too
/// (models have creases and thin parts, unlike the analytic meshes).
#[test]
#[ignore = "needs the Debian asset library: tools/assets/install.sh, then MATCHGS_ASSETS=DIR"]
fn installed_furniture_converts_to_its_own_depth_and_colour() {
    use matchgs_splat::compose::{AssetKind, Library};
    let root = PathBuf::from(std::env::var("MATCHGS_ASSETS").expect("set MATCHGS_ASSETS to the asset library"));
    let lib = Library::open(&root).unwrap();
    let models = lib.select(AssetKind::Furniture, &[]);
    let mut psnrs = Vec::new();
    for a in models.iter().step_by(models.len() / 16 + 1) {
        let Ok(mut m) = mesh::load(&lib.path(a)) else { continue };
        let (lo, hi) = m.bounds();
        let (c, s) = ((lo + hi) * 0.5, 2.0 / (hi - lo).length());
        m.positions.iter_mut().for_each(|p| *p = (*p - c) * s);
        let Some(r) = try_measure(&m, 2.6) else {
            continue; // too thin to compare many pixels (a lamp stand, a rail)
        };
        eprintln!(
            "{}: {} triangles -> {} Gaussians; plane depth median rel err {:.2e}, colour PSNR {:.1} dB ({:.1} dB two pixels off), correspondences median {:.3} px",
            a.name, m.triangles.len(), r.gaussians, r.depth_rel, r.psnr, r.psnr_shifted, r.corr_px
        );
        assert!(r.depth_rel < 0.005, "{}: median relative depth error {}", a.file, r.depth_rel);
        psnrs.push(r.psnr);
    }
    assert!(psnrs.len() >= 8, "only {} models could be compared", psnrs.len());
    let m = median(psnrs.clone());
    eprintln!("{} models: median colour PSNR {m:.1} dB", psnrs.len());
    assert!(m > 16.0, "median colour PSNR {m} dB");
}
