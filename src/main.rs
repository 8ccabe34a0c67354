//! `suncal` binary: parse, run, and turn any failure into one line and a non-zero exit.

use clap::Parser;

fn main() -> std::process::ExitCode {
    // A bug must still read as one line, never a backtrace.
    std::panic::set_hook(Box::new(|info| {
        let msg = info.to_string().replace('\n', " ");
        eprintln!("suncal: internal error (please report): {msg}");
    }));
    let cli = suncal::cli::Cli::parse();
    match suncal::cli::run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", format!("{e:#}").replace('\n', " "));
            std::process::ExitCode::FAILURE
        }
    }
}
