//! Camera readers: 3DGS cameras.json and COLMAP cameras/images in .bin and .txt.

use glam::DVec3;
use matchgs_splat::camera::{self, Camera, ColmapCamera, ColmapImage};
use matchgs_splat::rng::Rng;

fn cams() -> Vec<Camera> {
    (0..5)
        .map(|i| {
            let a = i as f64 * 0.7;
            Camera::look_at(
                &format!("img_{i:03}.jpg"),
                640,
                480,
                500.0 + i as f64,
                [3.0 * a.cos(), 3.0 * a.sin(), 1.0],
                [0.0, 0.0, 0.3],
                [0.0, 0.0, -1.0],
            )
        })
        .collect()
}

fn close(a: &Camera, b: &Camera) {
    assert_eq!((a.width, a.height, &a.name), (b.width, b.height, &b.name));
    for (x, y) in [(a.fx, b.fx), (a.fy, b.fy), (a.cx, b.cx), (a.cy, b.cy)] {
        assert!((x - y).abs() < 1e-9, "{x} vs {y}");
    }
    for r in 0..3 {
        for c in 0..3 {
            assert!((a.rotation[r][c] - b.rotation[r][c]).abs() < 1e-9);
        }
        assert!((a.translation[r] - b.translation[r]).abs() < 1e-9);
    }
}

#[test]
fn cameras_json_round_trip_and_conventions() {
    let c = cams();
    let json = camera::to_cameras_json(&c);
    let back = camera::parse_cameras_json(json.as_bytes()).unwrap();
    for (a, b) in c.iter().zip(&back) {
        close(a, b);
        // INRIA principal point: the image centre in index coordinates.
        assert_eq!((b.cx, b.cy), (319.5, 239.5));
    }
    // A hand-written entry: rotation is camera->world (rows), position the centre.
    let j = r#"[{"id": 0, "img_name": "a", "width": 100, "height": 50, "position": [1, 2, 3],
               "rotation": [[0, 0, 1], [1, 0, 0], [0, 1, 0]], "fx": 80, "fy": 81}]"#;
    let c = &camera::parse_cameras_json(j.as_bytes()).unwrap()[0];
    assert_eq!(c.center(), [1.0, 2.0, 3.0]);
    // The camera's forward axis (third column of camera->world) is world +x, its right axis +y.
    let fwd = c.r().transpose() * DVec3::Z;
    assert!((fwd[0] - 1.0).abs() < 1e-12);
    let (u, v) = c.project_cam(c.world_to_cam(DVec3::new(5.0, 2.0, 3.0)));
    assert!((u - 49.5).abs() < 1e-12 && (v - 24.5).abs() < 1e-12);
    let (u, _) = c.project_cam(c.world_to_cam(DVec3::new(5.0, 3.0, 3.0)));
    assert!((u - (49.5 + 80.0 / 4.0)).abs() < 1e-9);
    let (u, v) = c.project_cam(c.world_to_cam(DVec3::new(5.0, 2.0, 3.0)));
    assert!((u - 49.5).abs() < 1e-12 && (v - 24.5).abs() < 1e-12);
}

#[test]
fn cameras_json_errors() {
    let e = |s: &str| camera::parse_cameras_json(s.as_bytes()).unwrap_err().0;
    assert!(e("").contains("cameras.json"));
    assert!(e("[]").contains("no cameras"));
    assert!(e(r#"[{"width": 10}]"#).contains("missing field"));
    let bad_rot = r#"[{"width": 10, "height": 10, "position": [0,0,0], "rotation": [[2,0,0],[0,1,0],[0,0,1]], "fx": 5, "fy": 5}]"#;
    assert!(e(bad_rot).contains("not a rotation"));
    let bad_f = r#"[{"width": 10, "height": 10, "position": [0,0,0], "rotation": [[1,0,0],[0,1,0],[0,0,1]], "fx": -5, "fy": 5}]"#;
    assert!(e(bad_f).contains("fx"));
    let bad_size =
        r#"[{"width": 0, "height": 10, "position": [0,0,0], "rotation": [[1,0,0],[0,1,0],[0,0,1]], "fx": 5, "fy": 5}]"#;
    assert!(e(bad_size).contains("out of range"));
}

fn colmap_model() -> (Vec<ColmapCamera>, Vec<ColmapImage>, Vec<Camera>) {
    let c = cams();
    let mut cs = Vec::new();
    let mut is = Vec::new();
    for (i, cam) in c.iter().enumerate() {
        let (cc, ii) = camera::to_colmap(cam, i as i64 + 1);
        cs.push(cc);
        is.push(ii);
    }
    // One SIMPLE_PINHOLE camera shared by an extra image.
    cs.push(ColmapCamera { id: 99, model: 0, width: 320, height: 240, params: vec![250.0, 160.0, 120.0] });
    let mut extra = is[0].clone();
    extra.id = 50;
    extra.camera_id = 99;
    extra.name = "zzz.png".into();
    is.push(extra);
    let mut expect = c;
    let mut e = expect[0].clone();
    e.name = "zzz.png".into();
    (e.width, e.height, e.fx, e.fy, e.cx, e.cy) = (320, 240, 250.0, 250.0, 159.5, 119.5);
    expect.push(e);
    (cs, is, expect)
}

#[test]
fn colmap_bin_and_txt_agree() {
    let (cs, is, expect) = colmap_model();
    let cb = camera::cameras_bin_bytes(&cs);
    let ib = camera::images_bin_bytes(&is, 3);
    let from_bin =
        camera::colmap_to_cameras(&camera::parse_cameras_bin(&cb).unwrap(), &camera::parse_images_bin(&ib).unwrap())
            .unwrap();
    let mut ct = String::from("# Camera list with one line of data per camera:\n");
    for c in &cs {
        let model = ["SIMPLE_PINHOLE", "PINHOLE"][c.model];
        ct += &format!(
            "{} {model} {} {} {}\n",
            c.id,
            c.width,
            c.height,
            c.params.iter().map(|p| format!("{p:.17}")).collect::<Vec<_>>().join(" ")
        );
    }
    let mut it = String::from("# Image list with two lines of data per image:\n");
    for i in &is {
        it += &format!(
            "{} {:.17} {:.17} {:.17} {:.17} {:.17} {:.17} {:.17} {} {}\n1.0 2.0 -1 3.0 4.0 7\n",
            i.id, i.q[0], i.q[1], i.q[2], i.q[3], i.t[0], i.t[1], i.t[2], i.camera_id, i.name
        );
    }
    let from_txt =
        camera::colmap_to_cameras(&camera::parse_cameras_txt(&ct).unwrap(), &camera::parse_images_txt(&it).unwrap())
            .unwrap();
    assert_eq!(from_bin.len(), expect.len());
    // Sorted by name, as 3DGS does.
    let mut expect = expect;
    expect.sort_by(|a, b| a.name.cmp(&b.name));
    for ((a, b), e) in from_bin.iter().zip(&from_txt).zip(&expect) {
        close(a, e);
        close(b, e);
    }
    // Files on disk: a folder with the .bin pair loads the same.
    let dir = std::env::temp_dir().join(format!("matchgs_colmap_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("cameras.bin"), &cb).unwrap();
    std::fs::write(dir.join("images.bin"), &ib).unwrap();
    let loaded = camera::load_cameras(&dir).unwrap();
    close(&loaded[0], &expect[0]);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn colmap_errors() {
    let (mut cs, is, _) = colmap_model();
    // Distorted model refused with its name.
    cs[0] = ColmapCamera { id: cs[0].id, model: 4, width: 640, height: 480, params: vec![1.0; 8] };
    let cams = camera::parse_cameras_bin(&camera::cameras_bin_bytes(&cs)).unwrap();
    let e = camera::colmap_to_cameras(&cams, &is).unwrap_err().0;
    assert!(e.contains("OPENCV") && e.contains("undistort"), "{e}");
    // Unknown model id, truncation, trailing bytes, missing camera, bad txt.
    let mut b = camera::cameras_bin_bytes(&cs[1..2]);
    b[12] = 77;
    assert!(camera::parse_cameras_bin(&b).unwrap_err().0.contains("unknown model id"));
    let b = camera::cameras_bin_bytes(&cs[1..2]);
    let e = camera::parse_cameras_bin(&b[..b.len() - 3]).unwrap_err().0;
    assert!(e.contains("truncated") && e.contains("parameter 3"), "{e}");
    let mut b2 = b.clone();
    b2.push(0);
    assert!(camera::parse_cameras_bin(&b2).unwrap_err().0.contains("trailing"));
    let ib = camera::images_bin_bytes(&is[..1], 2);
    assert!(camera::parse_images_bin(&ib[..ib.len() - 1]).unwrap_err().0.contains("points2D"));
    let mut huge = camera::images_bin_bytes(&is[..1], 0);
    let n = huge.len();
    huge[n - 8..].copy_from_slice(&u64::MAX.to_le_bytes());
    assert!(camera::parse_images_bin(&huge).unwrap_err().0.contains("num_points2D"));
    let mut none = is[0].clone();
    none.camera_id = 12345;
    assert!(camera::colmap_to_cameras(&cs[1..], &[none]).unwrap_err().0.contains("does not exist"));
    assert!(camera::parse_cameras_txt("1 PINHOLE 640 480 1 2 3\n").unwrap_err().0.contains("needs 4 parameters"));
    assert!(camera::parse_cameras_txt("1 FISHEYE 640 480 1\n").unwrap_err().0.contains("unknown camera model"));
    assert!(camera::parse_images_txt("1 1 0 0 0 0 0 0 1\n\n").unwrap_err().0.contains("NAME"));
    assert!(camera::parse_images_txt("1 1 0 x 0 0 0 0 1 a.png\n\n").unwrap_err().0.contains("QY"));
}

#[test]
fn random_mutations_never_panic() {
    let (cs, is, _) = colmap_model();
    let cb = camera::cameras_bin_bytes(&cs);
    let ib = camera::images_bin_bytes(&is, 2);
    let js = camera::to_cameras_json(&cams()).into_bytes();
    let mut rng = Rng::new(5);
    for round in 0..3000 {
        for base in [&cb, &ib, &js] {
            let mut b = base.clone();
            if round % 2 == 0 {
                for _ in 0..1 + rng.below(6) {
                    let i = rng.below(b.len() as u64) as usize;
                    b[i] = rng.next_u64() as u8;
                }
            } else {
                b.truncate(rng.below(b.len() as u64) as usize);
            }
            let _ = camera::parse_cameras_bin(&b);
            let _ = camera::parse_images_bin(&b);
            let _ = camera::parse_cameras_json(&b);
            if let Ok(s) = std::str::from_utf8(&b) {
                let _ = camera::parse_cameras_txt(s);
                let _ = camera::parse_images_txt(s);
            }
        }
    }
}
