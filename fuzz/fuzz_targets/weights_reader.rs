//! Any bytes into the `.mgw` reader: it must return `Ok` or `Err`, never panic, hang or allocate
//! without bound. A parsed file's tensors are all read and checksummed, and the error message of
//! a rejection is formatted (the `Display` paths are reachable from the CLI).
#![no_main]

use core::fmt::Write;

use libfuzzer_sys::fuzz_target;
use matchgs_weights::{AlignedVec, WeightsFile};

struct Sink(usize);
impl Write for Sink {
    fn write_str(&mut self, s: &str) -> core::fmt::Result {
        self.0 += s.len();
        Ok(())
    }
}

fuzz_target!(|data: &[u8]| {
    // libFuzzer's buffer has no alignment guarantee: copy into an aligned one. Misalignment
    // itself is covered by feeding the unaligned slice too.
    let aligned = AlignedVec::from_bytes(data);
    let bytes: &[u8] = &aligned;
    if let Some(shifted) = data.get(1..) {
        let _ = WeightsFile::parse(shifted);
    }
    match WeightsFile::parse(bytes) {
        Ok(file) => {
            let _ = file.verify_checksums();
            for t in file.tensors() {
                if let Ok(t) = t {
                    let _ = file.tensor(t.name);
                    let _ = t.shape.numel();
                }
            }
            let _ = file.tensor("backbone.layer0.rbr_reparam.weight");
            // The matcher's own validation of a parsed file (shapes against the config), and the
            // workspace arithmetic for a few sizes, must not panic either.
            if let Ok(model) = matchgs_core::Model::from_weights(&file) {
                for (h, w) in [(32, 32), (480, 640), (8192, 8192), (usize::MAX / 2, 64)] {
                    let _ = matchgs_core::workspace_len(model.config(), h, w);
                }
            }
        }
        Err(e) => {
            let _ = write!(Sink(0), "{e}");
        }
    }
});
