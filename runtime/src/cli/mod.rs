//! Subcommands of the `matchgs` binary. Each returns `Err(CliError)` with a one-line message.

pub mod convert;
pub mod datagen;
pub mod inspect;
pub mod match_cmd;

/// A one-line, user-facing error.
#[derive(Debug)]
pub struct CliError(pub String);

impl std::fmt::Display for CliError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for CliError {}

impl CliError {
    pub fn new(msg: impl Into<String>) -> CliError {
        CliError(msg.into())
    }
}

/// Builds a `CliError` from a format string.
#[macro_export]
macro_rules! cli_err {
    ($($t:tt)*) => { $crate::cli::CliError(format!($($t)*)) };
}

pub type CliResult = Result<(), CliError>;
