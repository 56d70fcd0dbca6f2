//! The camera readers (3DGS cameras.json, COLMAP cameras/images .bin and .txt) on arbitrary bytes:
//! an error or valid cameras, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use matchgs_splat::camera;

fuzz_target!(|data: &[u8]| {
    // The first byte picks how the rest is read, so one corpus covers every reader.
    let Some((&sel, rest)) = data.split_first() else { return };
    match sel % 4 {
        0 => {
            if let Ok(cams) = camera::parse_cameras_json(rest) {
                for c in &cams {
                    assert!(c.fx > 0.0 && c.width > 0 && c.height > 0);
                }
            }
        }
        1 => {
            let _ = camera::parse_cameras_bin(rest);
        }
        2 => {
            let _ = camera::parse_images_bin(rest);
        }
        _ => {
            if let Ok(text) = std::str::from_utf8(rest) {
                // cameras.txt and images.txt from the two halves, then the combination.
                let mut mid = text.len() / 2;
                while !text.is_char_boundary(mid) {
                    mid += 1;
                }
                let (a, b) = text.split_at(mid);
                let cams = camera::parse_cameras_txt(a);
                let ims = camera::parse_images_txt(b);
                if let (Ok(c), Ok(i)) = (cams, ims) {
                    let _ = camera::colmap_to_cameras(&c, &i);
                }
            }
        }
    }
});
