//! `matchgs convert` and `matchgs inspect` end to end, including bad input.

use std::path::{Path, PathBuf};
use std::process::Command;

use matchgs_convert::random::training_form;
use matchgs_convert::safetensors_import::export;
use matchgs_weights::ModelConfig;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_matchgs"))
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("matchgs-cli-weights-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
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

fn write_state_dict(dir: &Path) -> PathBuf {
    let p = dir.join("model.safetensors");
    std::fs::write(&p, export(&training_form(&small_config(), 5, "matcher.")).unwrap()).unwrap();
    p
}

/// Runs and returns (success, stdout, stderr).
fn run(args: &[&std::ffi::OsStr]) -> (bool, String, String) {
    let out = bin().args(args).output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}

fn assert_one_line_error(ok: bool, stderr: &str, needle: &str) {
    assert!(!ok, "expected failure");
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(stderr.trim_end().lines().count(), 1, "{stderr}");
    assert!(stderr.starts_with("error: ") && stderr.contains(needle), "{stderr}");
}

#[test]
fn convert_then_inspect_every_dtype() {
    let dir = tmpdir("ok");
    let st = write_state_dict(&dir);
    for dtype in ["f32", "f16", "int8"] {
        let out = dir.join(format!("m-{dtype}.mgw"));
        let (ok, stdout, stderr) =
            run(&["convert".as_ref(), st.as_os_str(), out.as_os_str(), "--dtype".as_ref(), dtype.as_ref()]);
        assert!(ok, "{stderr}");
        assert!(stdout.contains("training form") && stdout.contains("widths [16, 16, 32, 64]"), "{stdout}");
        let (ok, stdout, stderr) = run(&["inspect".as_ref(), out.as_os_str()]);
        assert!(ok, "{stderr}");
        assert!(stdout.contains("backbone.layer3.1.rbr_reparam.weight"), "{stdout}");
        assert!(stdout.contains("coarse.layers              self,cross"), "{stdout}");
        assert!(stdout.contains("fine.centred_window        false"), "{stdout}");
        assert!(stdout.contains("fine.mutual_pick           false"), "{stdout}");
        let mlp = stdout.lines().find(|l| l.starts_with("loftr_coarse.layers.0.mlp.0.weight")).unwrap();
        assert!(mlp.contains(dtype) && mlp.contains("[128, 128]") && mlp.ends_with("ok"), "{mlp}");
        assert!(!stdout.contains("MISMATCH"));
    }
}

#[test]
fn inspect_reports_a_corrupted_tensor() {
    let dir = tmpdir("crc");
    let st = write_state_dict(&dir);
    let out = dir.join("m.mgw");
    assert!(run(&["convert".as_ref(), st.as_os_str(), out.as_os_str()]).0);
    let mut b = std::fs::read(&out).unwrap();
    let n = b.len();
    b[n - 200] ^= 0xff; // inside the last tensor's data or padding
    std::fs::write(&out, &b).unwrap();
    let (ok, stdout, stderr) = run(&["inspect".as_ref(), out.as_os_str()]);
    assert!(!ok);
    assert!(stdout.contains("MISMATCH") || stderr.contains("padding"), "{stdout}{stderr}");
    assert!(!stderr.contains("panicked"));
}

#[test]
fn truncated_and_foreign_files_give_one_line_errors() {
    let dir = tmpdir("bad");
    let st = write_state_dict(&dir);
    let good = std::fs::read(&st).unwrap();
    let out = dir.join("out.mgw");

    let cut = dir.join("cut.safetensors");
    std::fs::write(&cut, &good[..good.len() / 3]).unwrap();
    let (ok, _, err) = run(&["convert".as_ref(), cut.as_os_str(), out.as_os_str()]);
    assert_one_line_error(ok, &err, "not a valid safetensors file");
    assert!(!out.exists(), "no partial output");

    let foreign = dir.join("foreign.bin");
    std::fs::write(&foreign, b"\x89PNG\r\n\x1a\nthis is not a model at all").unwrap();
    let (ok, _, err) = run(&["convert".as_ref(), foreign.as_os_str(), out.as_os_str()]);
    assert_one_line_error(ok, &err, "foreign.bin");
    let (ok, _, err) = run(&["inspect".as_ref(), foreign.as_os_str()]);
    assert_one_line_error(ok, &err, "bad magic");

    // A safetensors file of some other network names the missing keys.
    let other = dir.join("other.safetensors");
    let mut d = matchgs_convert::safetensors_import::StateDict::new();
    d.insert(
        "conv1.weight".into(),
        matchgs_convert::safetensors_import::ImportedTensor { shape: vec![2, 2], values: vec![0.0; 4] },
    );
    std::fs::write(&other, export(&d).unwrap()).unwrap();
    let (ok, _, err) = run(&["convert".as_ref(), other.as_os_str(), out.as_os_str()]);
    assert_one_line_error(ok, &err, "unexpected key(s): conv1.weight");

    assert!(run(&["convert".as_ref(), st.as_os_str(), out.as_os_str()]).0);
    let mgw = std::fs::read(&out).unwrap();
    for len in [10, 64, 500, mgw.len() - 64] {
        let cut = dir.join("cut.mgw");
        std::fs::write(&cut, &mgw[..len]).unwrap();
        let (ok, _, err) = run(&["inspect".as_ref(), cut.as_os_str()]);
        assert_one_line_error(ok, &err, "truncated");
    }
    let (ok, _, err) = run(&["inspect".as_ref(), dir.join("missing.mgw").as_os_str()]);
    assert_one_line_error(ok, &err, "cannot read");
}

#[test]
fn convert_options_reach_the_config() {
    let dir = tmpdir("opts");
    let st = write_state_dict(&dir);
    let out = dir.join("m.mgw");
    let (ok, _, err) = run(&[
        "convert".as_ref(),
        st.as_os_str(),
        out.as_os_str(),
        "--npe".as_ref(),
        "832,832,640,640".as_ref(),
        "--nhead".as_ref(),
        "4".as_ref(),
        "--layers".as_ref(),
        "cross,self".as_ref(),
        "--threshold".as_ref(),
        "0.3".as_ref(),
        "--fine-centred-window".as_ref(),
        "--fine-mutual-pick".as_ref(),
        "--regress-temperature".as_ref(),
        "1.5".as_ref(),
    ]);
    assert!(ok, "{err}");
    let (ok, stdout, _) = run(&["inspect".as_ref(), out.as_os_str()]);
    assert!(ok);
    for want in [
        "fine.centred_window        true",
        "fine.mutual_pick           true",
        "fine.regress_temperature   1.5",
        "coarse.npe                 [832, 832, 640, 640]",
        "coarse.nhead               4",
        "coarse.layers              cross,self",
        "match.threshold            0.3",
    ] {
        assert!(stdout.contains(want), "{want}\n{stdout}");
    }
    let (ok, _, err) =
        run(&["convert".as_ref(), st.as_os_str(), out.as_os_str(), "--npe".as_ref(), "832,640".as_ref()]);
    assert_one_line_error(ok, &err, "--npe needs 4 values");
    let (ok, _, err) =
        run(&["convert".as_ref(), st.as_os_str(), out.as_os_str(), "--layers".as_ref(), "self,bogus".as_ref()]);
    assert_one_line_error(ok, &err, "\"bogus\" is neither");
    let (ok, _, err) =
        run(&["convert".as_ref(), st.as_os_str(), out.as_os_str(), "--regress-temperature".as_ref(), "0".as_ref()]);
    assert_one_line_error(ok, &err, "temperatures must be finite and positive");
}

#[test]
fn inspect_reports_the_workspace_of_a_size() {
    let dir = tmpdir("ws");
    let st = write_state_dict(&dir);
    let out = dir.join("m.mgw");
    assert!(run(&["convert".as_ref(), st.as_os_str(), out.as_os_str()]).0);
    for threads in [1usize, 2, 3] {
        let t = threads.to_string();
        let (ok, stdout, stderr) = run(&[
            "inspect".as_ref(),
            out.as_os_str(),
            "--workspace".as_ref(),
            "96x64".as_ref(),
            "--threads".as_ref(),
            t.as_ref(),
        ]);
        assert!(ok, "{stderr}");
        let want = matchgs_core::workspace_len_tasks(&small_config(), (64, 96), (64, 96), threads).unwrap();
        assert!(stdout.contains(&format!("workspace for a 96x64 pair, {threads} task(s): {want} bytes")), "{stdout}");
        assert!(stdout.contains("fine FPN") && stdout.contains("coarse tokens"), "{stdout}");
    }
    let (ok, _, err) = run(&["inspect".as_ref(), out.as_os_str(), "--workspace".as_ref(), "96x60".as_ref()]);
    assert_one_line_error(ok, &err, "--workspace 96x60");
    let (ok, _, err) = run(&["inspect".as_ref(), out.as_os_str(), "--workspace".as_ref(), "big".as_ref()]);
    assert_one_line_error(ok, &err, "expected WxH");
}
