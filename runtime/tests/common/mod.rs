//! Helpers of the reliability tests: the binary under a time and address-space limit.
#![allow(dead_code)]

use std::ffi::OsStr;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// What a bounded run gave.
pub struct Run {
    pub ok: bool,
    pub timed_out: bool,
    pub stdout: String,
    pub stderr: String,
    pub secs: f64,
}

/// The bounded command: `matchgs ARGS` under `ulimit -v` (6 GB of address space), in `cwd`.
pub fn command(args: &[&OsStr], cwd: Option<&Path>) -> Command {
    let mut c = Command::new("sh");
    c.arg("-c").arg("ulimit -v 6000000 2>/dev/null; exec \"$0\" \"$@\"").arg(env!("CARGO_BIN_EXE_matchgs"));
    c.args(args).stdout(Stdio::piped()).stderr(Stdio::piped());
    if let Some(d) = cwd {
        c.current_dir(d);
    }
    c
}

/// Waits for `child` at most `secs` seconds (killed beyond).
pub fn finish(mut child: std::process::Child, t0: Instant, secs: u64) -> Run {
    let mut timed_out = false;
    loop {
        if child.try_wait().expect("wait").is_some() {
            break;
        }
        if t0.elapsed() > Duration::from_secs(secs) {
            child.kill().ok();
            timed_out = true;
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let out = child.wait_with_output().expect("output");
    Run {
        ok: out.status.success() && !timed_out,
        timed_out,
        stdout: String::from_utf8_lossy(&out.stdout).into(),
        stderr: String::from_utf8_lossy(&out.stderr).into(),
        secs: t0.elapsed().as_secs_f64(),
    }
}

/// Runs `matchgs ARGS` with at most `secs` seconds and 6 GB of address space (killed beyond).
pub fn bounded(args: &[&OsStr], secs: u64) -> Run {
    bounded_in(args, None, secs)
}

/// [`bounded`] in the working directory `cwd`.
pub fn bounded_in(args: &[&OsStr], cwd: Option<&Path>, secs: u64) -> Run {
    let t0 = Instant::now();
    finish(command(args, cwd).spawn().expect("spawn matchgs"), t0, secs)
}

/// A refusal: exit 1 within the time, one line, no panic, mentioning every needle.
pub fn assert_refused(r: &Run, needles: &[&str]) {
    assert!(!r.timed_out, "ran past its time limit (the check must come before the work)");
    assert!(!r.ok, "expected a refusal; stdout {} stderr {}", r.stdout, r.stderr);
    assert!(!r.stderr.contains("panicked"), "{}", r.stderr);
    let err = r.stderr.trim_end();
    assert!(err.lines().last().unwrap_or("").starts_with("error: "), "{err}");
    for n in needles {
        assert!(err.contains(n), "message {err:?} should mention {n:?}");
    }
}

/// Every argument as an `OsStr`.
pub fn os<'a>(v: &[&'a str]) -> Vec<&'a OsStr> {
    v.iter().map(|x| OsStr::new(*x)).collect()
}

/// A dataset folder's files (relative path, bytes), sorted, except those that hold timings or
/// depend on them: per-view `meta/`, `report.json`, `manifest.json` (their checksums), `eval.json`,
/// and the `.lock`. In `config.json` files the folder's own path is replaced by `ROOT` (they record
/// absolute input paths, which may lie below it).
pub fn dataset_files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
                continue;
            }
            let rel = p.strip_prefix(dir).unwrap().to_string_lossy().to_string();
            let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
            let in_meta = rel.split('/').rev().skip(1).any(|c| c == "meta");
            if in_meta || ["report.json", "manifest.json", ".lock", "eval.json"].contains(&name) {
                continue;
            }
            let mut bytes = std::fs::read(&p).unwrap();
            if name == "config.json" {
                bytes = String::from_utf8(bytes).unwrap().replace(&dir.display().to_string(), "ROOT").into_bytes();
            }
            out.push((rel, bytes));
        }
    }
    out.sort();
    out
}

/// Asserts two [`dataset_files`] lists are equal, naming the files that differ (not their bytes).
pub fn assert_same_files(a: &[(String, Vec<u8>)], b: &[(String, Vec<u8>)], what: &str) {
    let names = |v: &[(String, Vec<u8>)]| v.iter().map(|f| f.0.clone()).collect::<Vec<_>>();
    assert_eq!(names(a), names(b), "{what}: the file lists differ");
    let differ: Vec<&str> = a.iter().zip(b).filter(|(x, y)| x.1 != y.1).map(|(x, _)| x.0.as_str()).collect();
    assert!(differ.is_empty(), "{what}: these files differ: {differ:?}");
}
