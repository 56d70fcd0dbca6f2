//! Resource limits the CLI checks before starting work: `--memory-limit` (bytes, with a default
//! tied to the machine's memory) and how an estimate above it is reported.

use super::CliError;
use crate::cli_err;

/// Used when the machine's memory cannot be read.
pub const FALLBACK_LIMIT: u64 = 8 << 30;

/// Parses a byte count: a plain number, or one with a suffix K, M, G, T (powers of 1024; `KiB`,
/// `MB`, `g` and the like are accepted too), or `none` for no limit.
pub fn parse_bytes(s: &str) -> Result<u64, String> {
    let t = s.trim();
    if t.eq_ignore_ascii_case("none") || t.eq_ignore_ascii_case("unlimited") {
        return Ok(u64::MAX);
    }
    let split = t.find(|c: char| !(c.is_ascii_digit() || c == '.')).unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    let v: f64 = num.parse().map_err(|_| format!("{s:?} is not a size (e.g. 16G, 512M, 1000000, none)"))?;
    let unit = unit.trim().to_ascii_lowercase();
    let unit = unit.trim_end_matches('b').trim_end_matches('i');
    let mul: f64 = match unit {
        "" => 1.0,
        "k" => 1024.0,
        "m" => 1024.0 * 1024.0,
        "g" => 1024.0 * 1024.0 * 1024.0,
        "t" => 1024.0 * 1024.0 * 1024.0 * 1024.0,
        _ => return Err(format!("{s:?}: unknown unit (use K, M, G or T)")),
    };
    let b = v * mul;
    if !(b.is_finite() && b >= 1.0) {
        return Err(format!("{s:?}: must be at least 1 byte"));
    }
    Ok(if b >= u64::MAX as f64 { u64::MAX } else { b as u64 })
}

/// The machine's physical memory (`MemTotal` of `/proc/meminfo`), if known.
pub fn total_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemTotal:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    kb.checked_mul(1024)
}

/// The default `--memory-limit`: half the machine's memory ([`FALLBACK_LIMIT`] when unknown).
pub fn default_limit() -> u64 {
    total_memory().map_or(FALLBACK_LIMIT, |m| m / 2)
}

/// `--memory-limit` as given, or the default.
pub fn limit(given: Option<u64>) -> u64 {
    given.unwrap_or_else(default_limit)
}

/// Decimal units, as the estimates are printed.
pub fn human(b: u64) -> String {
    matchgs_splat::dataset::validate::human_bytes(b)
}

/// Refuses an estimate above the limit, with both numbers and what to change.
pub fn check(what: &str, needed: u64, detail: &str, limit: u64, advice: &str) -> Result<(), CliError> {
    if needed > limit {
        return Err(cli_err!(
            "{what} needs about {} of memory{detail}, above the limit of {} (--memory-limit; default: half of this \
             machine's memory): {advice}",
            human(needed),
            human(limit)
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes() {
        assert_eq!(parse_bytes("1000"), Ok(1000));
        assert_eq!(parse_bytes("2K"), Ok(2048));
        assert_eq!(parse_bytes("1.5GiB"), Ok(3 << 29));
        assert_eq!(parse_bytes("512mb"), Ok(512 << 20));
        assert_eq!(parse_bytes("none"), Ok(u64::MAX));
        for bad in ["", "G", "-1", "0", "1Q", "nan", "1e400"] {
            assert!(parse_bytes(bad).is_err(), "{bad:?}");
        }
    }
}
