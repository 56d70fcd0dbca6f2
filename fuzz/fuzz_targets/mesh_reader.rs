//! The mesh readers on arbitrary bytes: an error or a valid mesh, never a panic, and a valid
//! mesh converts to plane Gaussians (under a budget) without panicking either. The first byte
//! picks the format: even, OBJ (the rest split at the first NUL into the OBJ and MTL texts);
//! odd, glTF / GLB.
#![no_main]

use libfuzzer_sys::fuzz_target;
use matchgs_splat::mesh::{self, MeshFormat, MeshSplatConfig};

fuzz_target!(|data: &[u8]| {
    let Some((&pick, rest)) = data.split_first() else { return };
    let parsed = if pick % 2 == 0 {
        let (obj, mtl) = match rest.iter().position(|&b| b == 0) {
            Some(k) => (&rest[..k], &rest[k + 1..]),
            None => (rest, &[][..]),
        };
        mesh::parse(MeshFormat::Obj, obj, mtl)
    } else {
        mesh::parse(MeshFormat::Gltf, rest, &[])
    };
    if let Ok(m) = parsed {
        let (lo, hi) = m.bounds();
        let cfg = MeshSplatConfig { distance: (hi - lo).length().max(1e-3), max_gaussians: 100_000, ..Default::default() };
        if let Ok(g) = mesh::to_gaussians(&m, &cfg) {
            g.check_consistent().expect("consistent arrays");
        }
    }
});
