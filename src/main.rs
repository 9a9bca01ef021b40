//! The `volpaint` command line. Each subcommand lives in `volpaint::cli`.

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let cli = volpaint::cli::Cli::parse();
    volpaint::cli::init_logging(cli.verbose);
    let result = volpaint::cli::run(cli);
    let messages = volpaint::gpu::context::process_validation_messages();
    if result.is_ok() && messages > 0 && volpaint::gpu::context::validation_forced() {
        eprintln!(
            "error: {messages} Vulkan validation message(s) were reported (above); {} is set",
            volpaint::gpu::context::VALIDATION_ENV
        );
        return ExitCode::FAILURE;
    }
    match result {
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
