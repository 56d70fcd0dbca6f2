//! `matchgs datagen` (owned by the splat data generator work; placeholder until it lands).
use super::{CliError, CliResult};

#[derive(clap::Subcommand)]
pub enum DatagenCommand {
    /// Placeholder.
    Synth,
}

pub fn run(_cmd: DatagenCommand) -> CliResult {
    Err(CliError::new("datagen: being written"))
}
