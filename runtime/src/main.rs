//! The `matchgs` command-line tool (the commands are in `matchgs::cli`).

use clap::Parser;

use matchgs::cli;

fn main() {
    let args = cli::Cli::parse();
    if let Err(e) = cli::run(args.command) {
        // One line, no backtrace: the message says what was wrong.
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
