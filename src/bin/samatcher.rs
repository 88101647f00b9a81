//! `samatcher` command line. Each subcommand's logic lives in its library module.

use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(
    name = "samatcher",
    version,
    about = "SAMatcher co-visibility: guided matching and pose evaluation"
)]
struct Cli {
    #[command(subcommand)]
    command: Commands,
}

#[derive(Subcommand, Debug)]
enum Commands {
    /// Baseline and/or co-visibility-guided matching over a pair file, with the pose metrics.
    Eval(samatcher::eval::cmd::EvalArgs),
    /// Guided matching on one image pair (matches.json, matches.txt, matches.png).
    Match(samatcher::guide::cmd::MatchArgs),
}

fn main() {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("info")).init();
    let cli = Cli::parse();
    let r = match &cli.command {
        Commands::Eval(a) => samatcher::eval::cmd::run(a),
        Commands::Match(a) => samatcher::guide::cmd::run(a),
    };
    if let Err(e) = r {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
