//! `vdfp-gpu`: parse the command line, call the library, print errors.
use clap::Parser;

fn main() -> std::process::ExitCode {
    let cli = vdfp_gpu::cli::Cli::parse();
    match vdfp_gpu::cli::run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            vdfp_gpu::note!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
