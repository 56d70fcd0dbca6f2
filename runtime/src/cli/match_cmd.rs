//! `matchgs match` (owned by the inference work; placeholder until it lands).
use super::{CliError, CliResult};

#[derive(clap::Args)]
pub struct MatchArgs {}

pub fn run(_args: MatchArgs) -> CliResult {
    Err(CliError::new("match: being written"))
}
