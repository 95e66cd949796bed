//! kigan-bench: model, IPC and end-to-end benchmarks. One module per subcommand.

use clap::{Parser, Subcommand};

mod infer;

/// Benchmarks of the KI-GAN stack.
#[derive(Debug, Parser)]
#[command(name = "kigan-bench", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Generator forward latency per scene.
    Infer(infer::InferArgs),
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Infer(args) => infer::run(&args),
    }
}
