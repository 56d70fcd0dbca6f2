//! `matchgs convert`.
use super::{CliError, CliResult};

#[derive(clap::Args)]
pub struct ConvertArgs {}

pub fn run(_args: ConvertArgs) -> CliResult {
    Err(CliError::new("convert: being written"))
}
