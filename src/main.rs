//! `suncal` binary: everything happens in [`suncal::cli::main`].

fn main() -> std::process::ExitCode {
    suncal::cli::main()
}
