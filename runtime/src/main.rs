//! The `matchgs` command-line tool.

use clap::{Parser, Subcommand};

use matchgs::cli;

#[derive(Parser)]
#[command(name = "matchgs", version, about = "MatchGS: semi-dense image matching and 3DGS training-data generation")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Convert an upstream EfficientLoFTR state dict (safetensors) into a .mgw weights file.
    Convert(cli::convert::ConvertArgs),
    /// Print the header, config and tensor table of a .mgw file.
    Inspect(cli::inspect::InspectArgs),
    /// Match two images.
    Match(cli::match_cmd::MatchArgs),
    /// Generate training data from 3D Gaussian Splatting scenes.
    #[command(subcommand)]
    Datagen(cli::datagen::DatagenCommand),
}

fn main() {
    let args = Cli::parse();
    let result = match args.command {
        Command::Convert(a) => cli::convert::run(a),
        Command::Inspect(a) => cli::inspect::run(a),
        Command::Match(a) => cli::match_cmd::run(a),
        Command::Datagen(a) => cli::datagen::run(a),
    };
    if let Err(e) = result {
        // One line, no backtrace: the message says what was wrong.
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
