//! The `volpaint` command line. Each subcommand lives in `volpaint::cli`.

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let cli = volpaint::cli::Cli::parse();
    volpaint::cli::init_logging(cli.verbose);
    match volpaint::cli::run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // One clear message: the error and its causes on one line each.
            eprintln!("error: {e}");
            for cause in e.chain().skip(1) {
                eprintln!("  caused by: {cause}");
            }
            ExitCode::FAILURE
        }
    }
}
