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
