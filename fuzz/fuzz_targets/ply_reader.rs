//! The 3DGS PLY reader on arbitrary bytes: an error or a consistent scene, never a panic, and a
//! parsed scene re-serialises to a file that parses to the same values.
#![no_main]

use libfuzzer_sys::fuzz_target;
use matchgs_splat::ply;

fuzz_target!(|data: &[u8]| {
    if let Ok(g) = ply::parse(data) {
        g.check_consistent().expect("consistent arrays");
        let bytes = ply::to_bytes(&g).expect("serialise");
        let back = ply::parse(&bytes).expect("re-parse");
        assert_eq!(back, g);
        // Preparing the scene for rendering must not panic either.
        let _ = matchgs_splat::Scene::from_gaussians(back);
    }
});
