//! Subcommands of the `matchgs` binary. Each returns `Err(CliError)` with a one-line message.

pub mod convert;
pub mod datagen;
pub mod inspect;
pub mod limits;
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

/// Writes one line to stdout. A closed pipe (`matchgs inspect M.mgw | head`) ends the program
/// quietly with status 0, as Unix tools do, instead of a panic; other write errors are reported.
pub fn print_line(args: std::fmt::Arguments) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    if let Err(e) = out.write_fmt(args).and_then(|_| out.write_all(b"\n")) {
        if e.kind() == std::io::ErrorKind::BrokenPipe {
            std::process::exit(0);
        }
        eprintln!("error: cannot write to stdout: {e}");
        std::process::exit(1);
    }
}

/// `println!` for the CLI: see [`print_line`].
#[macro_export]
macro_rules! outln {
    () => { $crate::cli::print_line(format_args!("")) };
    ($($t:tt)*) => { $crate::cli::print_line(format_args!($($t)*)) };
}
