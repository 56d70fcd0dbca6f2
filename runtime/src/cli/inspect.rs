//! `matchgs inspect`.
use super::{CliError, CliResult};

#[derive(clap::Args)]
pub struct InspectArgs {}

pub fn run(_args: InspectArgs) -> CliResult {
    Err(CliError::new("inspect: being written"))
}
