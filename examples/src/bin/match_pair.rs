//! The Rust twin of `examples/c/match_pair.c`: matches two images with the library API and
//! prints the match count, so CI can check that the C ABI and the Rust API agree.
//!
//! ```sh
//! cargo run --release -p matchgs-examples --bin match_pair -- MODEL.mgw IMG0 IMG1 [--save-pgm DIR]
//! ```
//! PNG/JPEG inputs are converted to gray and resized like `matchgs match` does (floor each side to
//! a multiple of 32); binary PGM (P5) inputs are used as they are. `--save-pgm DIR` writes the
//! network inputs as `DIR/image0.pgm` and `DIR/image1.pgm` (the C example reads those).

use std::path::{Path, PathBuf};

use matchgs::image_io::{self, Gray, Resize};
use matchgs_core::{workspace_len_pair, GrayImage, Match, MatchMode, MatchOptions, Model};
use matchgs_weights::{AlignedVec, WeightsFile};

fn read_pgm(path: &Path) -> Result<Gray, String> {
    let b = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let text = String::from_utf8_lossy(&b[..b.len().min(64)]).to_string();
    let mut fields = text.split_ascii_whitespace();
    let bad = || format!("{}: not a binary 8-bit PGM", path.display());
    if fields.next() != Some("P5") {
        return Err(bad());
    }
    let mut num = || fields.next().and_then(|s| s.parse::<usize>().ok()).ok_or_else(bad);
    let (w, h, max) = (num()?, num()?, num()?);
    if max != 255 {
        return Err(bad());
    }
    // The header ends after the whitespace that follows maxval.
    let header_end = {
        let mut seen = 0;
        let mut at = 0;
        let mut in_token = false;
        for (k, &c) in b.iter().enumerate() {
            let ws = c.is_ascii_whitespace();
            if !ws && !in_token {
                in_token = true;
            } else if ws && in_token {
                in_token = false;
                seen += 1;
                if seen == 4 {
                    at = k + 1;
                    break;
                }
            }
        }
        at
    };
    let pixels = b.get(header_end..header_end + w * h).ok_or_else(bad)?.to_vec();
    Ok(Gray { width: w, height: h, pixels })
}

fn write_pgm(path: &Path, g: &Gray) -> Result<(), String> {
    let mut out = format!("P5 {} {} 255\n", g.width, g.height).into_bytes();
    out.extend_from_slice(&g.pixels);
    std::fs::write(path, out).map_err(|e| format!("{}: {e}", path.display()))
}

fn load(path: &Path) -> Result<Gray, String> {
    if path.extension().is_some_and(|e| e.eq_ignore_ascii_case("pgm")) {
        return read_pgm(path);
    }
    let g = image_io::load_gray(path)?;
    let (w, h) = image_io::target_size(g.width, g.height, Resize::Floor32)?;
    Ok(image_io::resize(&g, w, h))
}

fn run() -> Result<(), String> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (mut pos, mut save) = (Vec::new(), None);
    let mut it = args.iter();
    while let Some(a) = it.next() {
        if a == "--save-pgm" {
            save = Some(PathBuf::from(it.next().ok_or("--save-pgm needs a directory")?));
        } else {
            pos.push(PathBuf::from(a));
        }
    }
    let [model_path, p0, p1] = pos.as_slice() else {
        return Err("usage: match_pair MODEL.mgw IMAGE0 IMAGE1 [--save-pgm DIR]".into());
    };
    let bytes = AlignedVec::read_file(model_path).map_err(|e| format!("{}: {e}", model_path.display()))?;
    let file = WeightsFile::parse(&bytes).map_err(|e| e.to_string())?;
    file.verify_checksums().map_err(|e| e.to_string())?;
    let model = Model::from_weights(&file).map_err(|e| e.to_string())?;
    let (g0, g1) = (load(p0)?, load(p1)?);
    if let Some(dir) = &save {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        write_pgm(&dir.join("image0.pgm"), &g0)?;
        write_pgm(&dir.join("image1.pgm"), &g1)?;
    }
    let ws_len =
        workspace_len_pair(model.config(), (g0.height, g0.width), (g1.height, g1.width)).map_err(|e| e.to_string())?;
    let mut workspace = vec![0u8; ws_len];
    let mut out = vec![Match { x0: 0.0, y0: 0.0, x1: 0.0, y1: 0.0, confidence: 0.0, i: 0, j: 0 }; 4096];
    let opts = MatchOptions::from_config(model.config(), MatchMode::Full);
    let stats = model
        .match_pair(
            &GrayImage::new(&g0.pixels, g0.width, g0.height),
            &GrayImage::new(&g1.pixels, g1.width, g1.height),
            &opts,
            &mut workspace,
            &mut out,
        )
        .map_err(|e| e.to_string())?;
    println!("workspace {ws_len} bytes");
    println!("matches {}", stats.total);
    for m in &out[..stats.written.min(10)] {
        println!("  ({:.3}, {:.3}) -> ({:.3}, {:.3})  conf {:.4}", m.x0, m.y0, m.x1, m.y1, m.confidence);
    }
    Ok(())
}

fn main() {
    if let Err(e) = run() {
        eprintln!("match_pair: {e}");
        std::process::exit(1);
    }
}
