//! The `matchgs match` input path on any bytes: decode (PNG/JPEG, any colour type), grayscale
//! conversion, network size, resize. Errors are fine; panics, hangs and unbounded allocation are
//! not (the decoder runs under size and allocation limits).
#![no_main]

use libfuzzer_sys::fuzz_target;
use matchgs::image_io::{decode_gray, resize, target_size, Resize};

fuzz_target!(|data: &[u8]| {
    let Ok(gray) = decode_gray(data) else { return };
    assert_eq!(gray.pixels.len(), gray.width * gray.height);
    for mode in [Resize::Floor32, Resize::None, Resize::Long(96), Resize::Exact(64, 32)] {
        if let Ok((w, h)) = target_size(gray.width, gray.height, mode) {
            // Keep the work bounded: the decoder limits sizes, the resize is linear in them.
            if w * h <= 1 << 22 {
                let out = resize(&gray, w, h);
                assert_eq!((out.width, out.height, out.pixels.len()), (w, h, w * h));
            }
        }
    }
});
