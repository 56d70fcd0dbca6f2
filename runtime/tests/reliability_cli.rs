//! Issue 23, the `match` and `convert` rows: nothing silently wrong under bad arguments and
//! damaged files (oversized `--resize`, truncated JPEG, a flipped bit in the weights, a huge image,
//! a damaged safetensors file, `convert` onto its input, `--dump` onto a file). Each test runs the
//! binary under a time and address-space limit, so a regression fails instead of exhausting the
//! machine.

mod common;

use std::ffi::OsStr;
use std::path::{Path, PathBuf};

use common::{assert_refused, bounded};

use matchgs_convert::random::training_form;
use matchgs_convert::safetensors_import::export;
use matchgs_weights::{AlignedVec, ModelConfig, TensorData, WeightsFile};

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/data").join(name)
}

fn tmp(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("reliability_cli").join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("tmp dir");
    d
}

fn s(p: &Path) -> &OsStr {
    p.as_os_str()
}

fn match_args<'a>(a: &'a Path, b: &'a Path, w: &'a Path, extra: &[&'a str]) -> Vec<&'a OsStr> {
    let mut v: Vec<&OsStr> = vec!["match".as_ref(), s(a), s(b), "--weights".as_ref(), s(w)];
    v.extend(extra.iter().map(|x| OsStr::new(*x)));
    v
}

/// Row 5: `--resize` is checked before any image is resized (100000x100000 ran on; 16384x16384
/// took 10 s and 536 MB before the side limit was reported).
#[test]
fn row05_resize_is_checked_before_resizing() {
    let (a, b, w) = (data("pair_a.png"), data("pair_b.png"), data("small_random.mgw"));
    let r = bounded(&match_args(&a, &b, &w, &["--resize", "100000x100000"]), 20);
    assert_refused(&r, &["--resize", "not supported"]);
    let r = bounded(&match_args(&a, &b, &w, &["--resize", "16384x16384"]), 20);
    assert_refused(&r, &["not supported"]);
    assert!(r.secs < 3.0, "refused after {:.1} s: checked after resizing?", r.secs);
}

/// Row 6: a truncated JPEG is an error, never a partial image.
#[test]
fn row06_truncated_jpeg_is_an_error() {
    let dir = tmp("jpeg");
    let jpg = dir.join("b.jpg");
    image::open(data("pair_b.png")).unwrap().to_rgb8().save(&jpg).unwrap();
    let bytes = std::fs::read(&jpg).unwrap();
    let half = dir.join("half.jpg");
    std::fs::write(&half, &bytes[..bytes.len() / 2]).unwrap();
    let (a, w) = (data("pair_a.png"), data("small_random.mgw"));
    assert!(bounded(&match_args(&a, &jpg, &w, &[]), 60).ok, "the whole JPEG matches");
    let r = bounded(&match_args(&a, &half, &w, &[]), 60);
    assert_refused(&r, &["half.jpg", "truncated JPEG"]);
    // The library decoder too (used by every caller).
    let e = matchgs::image_io::decode_gray(&bytes[..bytes.len() - 100]).unwrap_err();
    assert!(e.contains("truncated"), "{e}");
}

/// The byte offset of the middle of the largest f32 tensor's data.
fn tensor_byte(file: &AlignedVec) -> usize {
    let f = WeightsFile::parse(file).unwrap();
    let base = f.bytes().as_ptr() as usize;
    let t = f
        .tensors()
        .map(|t| t.unwrap())
        .filter_map(|t| match t.data {
            TensorData::F32(v) => Some(v),
            _ => None,
        })
        .max_by_key(|v| v.len())
        .unwrap();
    t.as_ptr() as usize - base + t.len() * 2
}

/// Row 7: the CLI verifies the weights' CRCs by default; `--no-verify` opts out.
#[test]
fn row07_flipped_weight_bit_is_refused() {
    let dir = tmp("crc");
    let good = AlignedVec::read_file(&data("small_random.mgw")).unwrap();
    let mut bytes = good.to_vec();
    bytes[tensor_byte(&good)] ^= 0x10;
    let bad = dir.join("flipped.mgw");
    std::fs::write(&bad, &bytes).unwrap();
    let (a, b) = (data("pair_a.png"), data("pair_b.png"));
    let r = bounded(&match_args(&a, &b, &bad, &["--threads", "2"]), 60);
    assert_refused(&r, &["flipped.mgw", "damaged", "--no-verify"]);
    let r = bounded(&match_args(&a, &b, &bad, &["--threads", "2", "--no-verify"]), 60);
    assert!(r.ok, "--no-verify runs: {}", r.stderr);
}

/// Row 13: a huge image is sized before it is decoded and refused above `--memory-limit` with
/// the numbers; long matches report their progress.
#[test]
fn row13_memory_limit_and_progress() {
    let dir = tmp("huge");
    let big = dir.join("big.png");
    image::GrayImage::from_pixel(8000, 6000, image::Luma([90])).save(&big).unwrap();
    let (a, w) = (data("pair_a.png"), data("small_random.mgw"));
    let r = bounded(&match_args(&big, &a, &w, &["--memory-limit", "1G"]), 20);
    assert_refused(&r, &["8000x5984", "workspace", "GB", "--memory-limit"]);
    assert!(r.secs < 5.0, "refused after {:.1} s", r.secs);
    let b = data("pair_b.png");
    let r = bounded(&match_args(&a, &b, &w, &["--progress", "--threads", "2"]), 60);
    assert!(r.ok, "{}", r.stderr);
    for phase in ["backbone", "transformer", "fine_matching"] {
        assert!(r.stderr.contains(&format!("match: {phase} done")), "progress of {phase}: {}", r.stderr);
    }
    assert!(!bounded(&match_args(&a, &b, &w, &["--threads", "2"]), 60).stderr.contains("done"), "quiet by default");
}

/// Row 15: `--dump` onto an existing file says what --dump takes, before any work.
#[test]
fn row15_dump_onto_a_file() {
    let dir = tmp("dump");
    let f = dir.join("passwd");
    std::fs::write(&f, "root:x:0:0\n").unwrap();
    let (a, b, w) = (data("pair_a.png"), data("pair_b.png"), data("small_random.mgw"));
    let mut args = match_args(&a, &b, &w, &["--dump"]);
    args.push(s(&f));
    let r = bounded(&args, 60);
    assert_refused(&r, &["--dump", "existing file", "folder"]);
    assert!(!r.stderr.contains("File exists"), "{}", r.stderr);
    assert!(r.secs < 3.0);
    assert_eq!(std::fs::read_to_string(&f).unwrap(), "root:x:0:0\n");
}

fn small_config() -> ModelConfig {
    let mut c = ModelConfig::released_eloftr();
    c.backbone_blocks = [1, 1, 2, 2];
    c.backbone_widths = [16, 16, 32, 64];
    c.d_model = 64;
    c.nhead = 2;
    c.mlp_hidden = 128;
    c.layer_count = 2;
    c.layer_kinds = 0b10;
    c
}

/// Row 14: `convert` translates the safetensors errors into sentences and never overwrites its
/// input (compared as files: the same path, another spelling of it, a hard link).
#[test]
fn row14_convert_messages_and_input_guard() {
    let dir = tmp("convert");
    let st = dir.join("model.safetensors");
    let bytes = export(&training_form(&small_config(), 5, "matcher.")).unwrap();
    std::fs::write(&st, &bytes).unwrap();
    let conv = |i: &Path, o: &Path| bounded(&["convert".as_ref(), s(i), s(o)], 60);
    // Damaged files: a truncated one, one whose header length is absurd (as a foreign file's first
    // 8 bytes are), one that is not JSON.
    let cases: [(&str, Vec<u8>, &str); 3] = [
        ("truncated", bytes[..bytes.len() - 10].to_vec(), "truncated"),
        ("foreign", b"MGW\x00\x01\x02\x03\x04rest of some other file".to_vec(), "not a safetensors file"),
        ("notjson", [&8u64.to_le_bytes()[..], b"{oops!!}"].concat(), "JSON"),
    ];
    for (name, b, needle) in cases {
        let p = dir.join(format!("{name}.safetensors"));
        std::fs::write(&p, b).unwrap();
        let r = conv(&p, &dir.join("out.mgw"));
        assert_refused(&r, &[needle]);
        for raw in ["MetadataIncompleteBuffer", "HeaderTooLarge", "InvalidHeader", "HeaderTooSmall"] {
            assert!(!r.stderr.contains(raw), "raw library error name in {:?}", r.stderr);
        }
    }
    // The input as the output: refused, the input unchanged.
    let link = dir.join("link.safetensors");
    std::fs::hard_link(&st, &link).unwrap();
    let sub = dir.join("sub");
    std::fs::create_dir_all(&sub).unwrap();
    for other in [st.clone(), dir.join("sub/../model.safetensors"), link] {
        let r = conv(&st, &other);
        assert_refused(&r, &["never overwrites its input"]);
        assert_eq!(std::fs::read(&st).unwrap(), bytes, "input unchanged");
    }
    assert!(conv(&st, &dir.join("model.mgw")).ok, "a real output still converts");
}
