//! `kigan-train`: trains KI-GAN on SinD recordings (real or generated) or an ETH/UCY
//! leave-one-out scene and writes checkpoints for `kigan eval` and the live pipeline.
//! The options live in [`kigan_trainer::cli`] (shared with `kigan train`).

use std::process::ExitCode;

use clap::Parser;

use kigan_trainer::cli::{TrainArgs, train_main};

/// Train KI-GAN and write checkpoints. A flag given twice takes its last value (scripts
/// append a round's own rates to a recipe's).
#[derive(Parser, Debug)]
#[command(name = "kigan-train", version, args_override_self = true)]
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A flag given twice is no error (the last one wins): a finishing round appends its
    /// own rates to a recipe that names some.
    #[test]
    fn a_repeated_flag_takes_the_last_value() {
        let argv = [
            "kigan-train",
            "--data",
            "d",
            "--out",
            "x",
            "--lr-g",
            "1e-3",
            "--lr-g",
            "2e-4",
        ];
        let cli = Cli::try_parse_from(argv).expect("a repeated flag parses");
        let shown = format!("{:?}", cli.args);
        assert!(shown.contains("lr_g: 0.0002"), "{shown}");
    }
}
