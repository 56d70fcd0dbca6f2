//! The photometric refinement (`matchgs_core::refine`) on arbitrary images, settings and match
//! coordinates (NaN, infinities, far outside the image included): it returns, never panics, and
//! every point it moves is finite and within `max_shift` of where it was.
#![no_main]

use libfuzzer_sys::fuzz_target;
use matchgs_core::refine::refine_matches;
use matchgs_core::{GrayImage, Match, Refinement, Sequential};

fn f32_at(d: &[u8], at: usize) -> f32 {
    d.get(at..at + 4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).unwrap_or(0.0)
}

fuzz_target!(|data: &[u8]| {
    if data.len() < 8 {
        return;
    }
    let (w, h) = (data[0] as usize % 48 + 1, data[1] as usize % 48 + 1);
    let stride = w + data[2] as usize % 4;
    let how = Refinement { radius: data[3] % 10, iterations: data[4] % 12, max_shift: f32_at(data, 4) };
    let rest = &data[8..];
    // Matches from the first bytes (16 per match), pixels from what follows (repeated to fill).
    let n = (rest.len() / 16).min(8);
    let mut ms: Vec<Match> = (0..n)
        .map(|k| {
            let v = |i: usize| f32_at(rest, 16 * k + 4 * i);
            Match { x0: v(0), y0: v(1), x1: v(2), y1: v(3), confidence: 1.0, i: 0, j: 0 }
        })
        .collect();
    let src = &rest[16 * n..];
    let len = stride * (h - 1) + w;
    let pixels: Vec<u8> = (0..len).map(|i| if src.is_empty() { 0 } else { src[i % src.len()] }).collect();
    let img = GrayImage { pixels: &pixels, width: w, height: h, stride };
    let before = ms.clone();
    let bits = |m: &Match| [m.x0, m.y0, m.x1, m.y1].map(f32::to_bits);
    if refine_matches(&Sequential, &img, &img, &mut ms, &how).is_ok() {
        for (a, b) in before.iter().zip(&ms) {
            assert_eq!(bits(a)[..2], bits(b)[..2], "image-0 points never move");
            if bits(a)[2..] != bits(b)[2..] {
                assert!(b.x1.is_finite() && b.y1.is_finite());
                let d = ((b.x1 - a.x1).powi(2) + (b.y1 - a.y1).powi(2)).sqrt();
                assert!(d < how.max_shift * 1.0001, "moved {d} > {}", how.max_shift);
            }
        }
    } else {
        let same = before.iter().zip(&ms).all(|(a, b)| bits(a) == bits(b));
        assert!(same, "a refused call changes nothing");
    }
});
