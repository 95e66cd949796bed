//! `kigan-train`: trains KI-GAN on SinD recordings (real or generated) or an ETH/UCY
//! leave-one-out scene and writes checkpoints for `kigan eval` and the live pipeline.
//! The options live in [`kigan_trainer::cli`] (shared with `kigan train`).

use std::process::ExitCode;

use clap::Parser;

use kigan_trainer::cli::{TrainArgs, train_main};

/// Train KI-GAN and write checkpoints.
#[derive(Parser, Debug)]
#[command(name = "kigan-train", version)]
struct Cli {
    #[command(flatten)]
    args: TrainArgs,
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match train_main(Cli::parse().args) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: {}", kigan_data::report::report(e.as_ref()));
            ExitCode::FAILURE
        }
    }
}
