//! The command line on arbitrary arguments: clap's parse, then the checks every command makes
//! before any work (`matchgs::cli::check`), one argument per line of the input. Never a panic;
//! whatever the checks accept holds finite, in-range values. Nothing is read or written besides
//! `/proc/meminfo` (the default `--memory-limit`) and existence tests of output paths.
#![no_main]

use libfuzzer_sys::fuzz_target;
use matchgs::cli::datagen::{self, DatagenCommand};
use matchgs::cli::{self, limits, Command};

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    if text.len() > 4096 {
        return;
    }
    let mut argv = vec!["matchgs".to_string()];
    argv.extend(text.split('\n').map(String::from));
    let _ = limits::parse_bytes(argv.last().map_or("", |s| s.as_str()));
    let Ok(cmd) = cli::parse(&argv) else { return };
    if cli::check(&cmd).is_err() {
        return;
    }
    match &cmd {
        Command::Datagen(DatagenCommand::Run(a)) => {
            let (cfg, ro) = datagen::run_config(a).expect("checked");
            assert!(cfg.validate().is_ok());
            assert!(cfg.image_scale.is_finite() && cfg.image_scale > 0.0);
            assert!(cfg.sampling.max_rotation_deg.is_finite() && cfg.sampling.focal_min <= cfg.sampling.focal_max);
            assert!(cfg.render.background.iter().all(|b| b.is_finite()));
            assert!(ro.shard.is_none_or(|(i, n)| i < n));
            assert!(ro.views.as_ref().is_none_or(|r| r.start <= r.end));
        }
        Command::Datagen(DatagenCommand::Synth(a)) => {
            let c = datagen::synth_config(a).expect("checked");
            assert!(c.width > 0 && c.height > 0 && c.views > 0 && c.gaussians > 0);
            assert!(c.focal.is_finite() && c.opacity > 0.0 && c.opacity < 1.0);
        }
        Command::Match(a) => {
            let r = cli::match_cmd::check_args(a).expect("checked");
            if let matchgs::image_io::Resize::Exact(w, h) = r {
                assert!(w % 32 == 0 && h % 32 == 0 && w <= 32768 && h <= 32768);
            }
            assert!(a.threshold.is_none_or(|t| t.is_finite()));
            assert!(a.viz_threshold.is_finite() && a.viz_threshold > 0.0);
        }
        _ => {}
    }
});
