//! Subcommands of the `matchgs` binary. Each returns `Err(CliError)` with a one-line message.

pub mod compose;
pub mod convert;
pub mod datagen;
pub mod dataset_report;
pub mod inspect;
pub mod limits;
pub mod match_cmd;
pub mod mesh2splat;
pub mod track;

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

/// The `matchgs` command line.
#[derive(clap::Parser)]
#[command(name = "matchgs", version, about = "MatchGS: semi-dense image matching and 3DGS training-data generation")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(clap::Subcommand)]
pub enum Command {
    /// Convert an upstream EfficientLoFTR state dict (safetensors) into a .mgw weights file.
    Convert(convert::ConvertArgs),
    /// Print the header, config and tensor table of a .mgw file.
    Inspect(inspect::InspectArgs),
    /// Match two images.
    Match(match_cmd::MatchArgs),
    /// Match a frame sequence: each frame against the previous one and the keyframes, every
    /// frame's backbone computed once.
    Track(track::TrackArgs),
    /// Generate training data from 3D Gaussian Splatting scenes.
    #[command(subcommand)]
    Datagen(datagen::DatagenCommand),
}

/// Parses a command line (`argv[0]` is the program name); the error is clap's message (usage,
/// help and version requests included).
pub fn parse(argv: &[String]) -> Result<Command, String> {
    <Cli as clap::Parser>::try_parse_from(argv).map(|c| c.command).map_err(|e| e.to_string())
}

/// The checks every command makes before it reads an input or writes anything: every numeric
/// argument finite and in range, consistent options (the checks that need an input's size follow
/// once it is read). The commands call the same functions first.
pub fn check(cmd: &Command) -> CliResult {
    match cmd {
        Command::Convert(a) => convert::check_args(a),
        Command::Inspect(_) => Ok(()),
        Command::Match(a) => match_cmd::check_args(a).map(|_| ()),
        Command::Track(a) => track::check_args(a),
        Command::Datagen(d) => datagen::check(d),
    }
}

/// Runs a parsed command.
pub fn run(cmd: Command) -> CliResult {
    match cmd {
        Command::Convert(a) => convert::run(a),
        Command::Inspect(a) => inspect::run(a),
        Command::Match(a) => match_cmd::run(a),
        Command::Track(a) => track::run(a),
        Command::Datagen(a) => datagen::run(a),
    }
}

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
