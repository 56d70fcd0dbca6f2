//! The 3DGS PLY reader: round trips, layout variants, and a clear error (never a panic) on bad input.

use matchgs_splat::ply::{self, Gaussians};
use matchgs_splat::rng::Rng;
use matchgs_splat::synth::random_gaussians;

fn header(props: &[(&str, &str)], n: usize) -> String {
    let mut h = format!("ply\nformat binary_little_endian 1.0\nelement vertex {n}\n");
    for (t, p) in props {
        h += &format!("property {t} {p}\n");
    }
    h + "end_header\n"
}

fn inria_props(rest: usize) -> Vec<String> {
    let mut v: Vec<String> =
        ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"].iter().map(|s| s.to_string()).collect();
    for i in 0..rest {
        v.push(format!("f_rest_{i}"));
    }
    for p in ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"] {
        v.push(p.to_string());
    }
    v
}

#[test]
fn round_trip_every_sh_degree() {
    for degree in 0..=3 {
        let g = random_gaussians(37, degree, 1.0, degree as u64 + 10);
        let bytes = ply::to_bytes(&g).unwrap();
        assert_eq!(
            bytes.len() - bytes.windows(11).position(|w| w == b"end_header\n").unwrap() - 11,
            37 * 4 * (17 + 3 * ((degree as usize + 1).pow(2) - 1))
        );
        let back = ply::parse(&bytes).unwrap();
        assert_eq!(back.sh_degree, degree);
        assert_eq!(back, g);
    }
}

#[test]
fn inria_layout_and_sh_interleaving() {
    // One degree-1 Gaussian written by hand in the INRIA order: f_rest is channel-major.
    let props = inria_props(9);
    let h = header(&props.iter().map(|p| ("float", p.as_str())).collect::<Vec<_>>(), 1);
    let vals: Vec<f32> = (0..props.len()).map(|i| i as f32).collect();
    let mut b = h.into_bytes();
    for v in &vals {
        b.extend_from_slice(&v.to_le_bytes());
    }
    let g = ply::parse(&b).unwrap();
    assert_eq!(g.sh_degree, 1);
    assert_eq!(g.positions[0], [0.0, 1.0, 2.0]);
    let sh = g.sh_of(0);
    assert_eq!(&sh[0..3], &[6.0, 7.0, 8.0]); // f_dc
                                             // Coefficient 1 of R, G, B = f_rest_0, f_rest_3, f_rest_6 (file indices 9, 12, 15).
    assert_eq!(&sh[3..6], &[9.0, 12.0, 15.0]);
    assert_eq!(&sh[9..12], &[11.0, 14.0, 17.0]);
    assert_eq!(g.opacity_logits[0], 18.0);
    assert_eq!(g.log_scales[0], [19.0, 20.0, 21.0]);
    assert_eq!(g.rotations[0], [22.0, 23.0, 24.0, 25.0]);
}

#[test]
fn other_orders_types_and_colours() {
    // Shuffled order, doubles, an extra element before vertex, uchar colours instead of f_dc.
    let h = "ply\nformat binary_little_endian 1.0\ncomment made by hand\nelement camera 2\nproperty float k\n\
             element vertex 2\nproperty double rot_3\nproperty uchar red\nproperty double z\nproperty float opacity\n\
             property uchar green\nproperty float scale_0\nproperty float scale_1\nproperty float scale_2\n\
             property double x\nproperty float y\nproperty uchar blue\nproperty float rot_0\nproperty float rot_1\n\
             property float rot_2\nend_header\n";
    let mut b = h.as_bytes().to_vec();
    b.extend_from_slice(&[0u8; 8]); // camera element: 2 floats
    for v in 0..2 {
        let f = v as f64;
        b.extend_from_slice(&(4.0 + f).to_le_bytes());
        b.push(255);
        b.extend_from_slice(&(3.0 + f).to_le_bytes());
        b.extend_from_slice(&(0.5f32).to_le_bytes());
        b.push(0);
        for s in [-1.0f32, -2.0, -3.0] {
            b.extend_from_slice(&s.to_le_bytes());
        }
        b.extend_from_slice(&(1.0 + f).to_le_bytes());
        b.extend_from_slice(&(2.0f32).to_le_bytes());
        b.push(51);
        for r in [1.0f32, 2.0, 3.0] {
            b.extend_from_slice(&r.to_le_bytes());
        }
    }
    let g = ply::parse(&b).unwrap();
    assert_eq!(g.len(), 2);
    assert_eq!(g.positions[1], [2.0, 2.0, 4.0]);
    assert_eq!(g.rotations[1], [1.0, 2.0, 3.0, 5.0]);
    let c0 = ply::SH_C0;
    let sh = g.sh_of(0);
    assert!(
        (sh[0] - 0.5 / c0).abs() < 1e-5 && (sh[1] + 0.5 / c0).abs() < 1e-5 && (sh[2] - (0.2 - 0.5) / c0).abs() < 1e-5
    );
}

fn err_of(b: &[u8]) -> String {
    match ply::parse(b) {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.0,
    }
}

#[test]
fn bad_inputs_give_precise_errors() {
    let good = ply::to_bytes(&random_gaussians(5, 3, 1.0, 3)).unwrap();
    assert!(err_of(b"").contains("not a PLY"));
    assert!(err_of(b"solid cube\n").contains("not a PLY"));
    assert!(err_of(b"ply\nformat ascii 1.0\nelement vertex 0\nend_header\n").contains("ascii is not supported"));
    assert!(err_of(b"ply\nformat binary_big_endian 1.0\nend_header\n").contains("binary_big_endian"));
    assert!(
        err_of(b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\n").contains("no end_header")
    );
    // Missing property, named.
    let props = inria_props(45);
    let without: Vec<(&str, &str)> = props.iter().filter(|p| *p != "scale_1").map(|p| ("float", p.as_str())).collect();
    assert!(err_of(header(&without, 0).as_bytes()).contains("`scale_1`"));
    // A gap in f_rest.
    let gap: Vec<(&str, &str)> = props.iter().filter(|p| *p != "f_rest_7").map(|p| ("float", p.as_str())).collect();
    assert!(err_of(header(&gap, 0).as_bytes()).contains("f_rest_"));
    // A wrong f_rest count.
    let few: Vec<String> = inria_props(12);
    assert!(err_of(header(&few.iter().map(|p| ("float", p.as_str())).collect::<Vec<_>>(), 0).as_bytes())
        .contains("12 f_rest_"));
    // Unknown type, list property in vertex, duplicate.
    assert!(err_of(b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty half x\nend_header\n")
        .contains("unknown type"));
    assert!(err_of(b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty list uchar int x\nend_header\n")
        .contains("list property"));
    assert!(err_of(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nproperty float x\nend_header\n"
    )
    .contains("twice"));
    // Truncated data: names the vertex and the byte.
    let cut = &good[..good.len() - 10];
    let e = err_of(cut);
    assert!(e.contains("truncated") && e.contains("vertex 4 of 5"), "{e}");
    // A huge vertex count does not allocate or overflow.
    let s = String::from_utf8_lossy(&good).replacen("element vertex 5", "element vertex 18446744073709551615", 1);
    let huge = s.as_bytes();
    assert!(err_of(huge).contains("truncated") || err_of(huge).contains("past"));
    // Non-finite value: names property, vertex and byte.
    let mut nan = good.clone();
    let body = good.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
    let stride = 62 * 4;
    let off = body + 3 * stride + 54 * 4; // vertex 3, property index 54 = opacity
    nan[off..off + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    let e = err_of(&nan);
    assert!(e.contains("`opacity`") && e.contains("vertex 3") && e.contains(&format!("byte {off}")), "{e}");
}

#[test]
fn random_mutations_never_panic() {
    let base = ply::to_bytes(&random_gaussians(4, 2, 1.0, 9)).unwrap();
    let mut rng = Rng::new(77);
    let mut ok = 0;
    for round in 0..3000 {
        let mut b = base.clone();
        match round % 4 {
            0 => {
                for _ in 0..1 + rng.below(8) {
                    let i = rng.below(b.len() as u64) as usize;
                    b[i] = rng.next_u64() as u8;
                }
            }
            1 => {
                let i = rng.below(b.len() as u64) as usize;
                b.truncate(i);
            }
            2 => {
                // Mutate inside the header only.
                let end = b.windows(10).position(|w| w == b"end_header").unwrap();
                let i = rng.below(end as u64) as usize;
                b[i] = b" \n0123456789abcdefghijklmnopqrstuvwxyz_"[rng.below(39) as usize];
            }
            _ => {
                let i = rng.below(b.len() as u64) as usize;
                let j = rng.below(b.len() as u64) as usize;
                let chunk: Vec<u8> = b[i.min(j)..i.max(j)].to_vec();
                b.splice(i..i, chunk);
            }
        }
        if let Ok(g) = ply::parse(&b) {
            let g: Gaussians = g;
            g.check_consistent().unwrap();
            ok += 1;
        }
    }
    assert!(ok > 0, "some mutations keep the file valid");
}
