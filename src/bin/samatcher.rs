//! The `samatcher` command line.

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use samatcher::convert::cli::{ConvertArgs, InspectArgs};

#[derive(Debug, Parser)]
#[command(
    name = "samatcher",
    version,
    about = "SAMatcher co-visibility model on the GPU"
)]
struct Cli {
    #[command(subcommand)]
    command: Commands,
}

#[derive(Debug, Subcommand)]
enum Commands {
    /// Convert the PyTorch checkpoints (SAM 2.1-HQ + SAMatcher) into one safetensors model file.
    Convert(ConvertArgs),
    /// List the tensors and metadata of a checkpoint or model file.
    Inspect(InspectArgs),
}

fn main() -> ExitCode {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    let cli = Cli::parse();
    let result = match &cli.command {
        Commands::Convert(a) => a.run(),
        Commands::Inspect(a) => a.run(),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
