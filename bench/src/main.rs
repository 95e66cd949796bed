//! kigan-bench: model, IPC and end-to-end benchmarks. One module per subcommand.

use clap::{Parser, Subcommand};

mod e2e;
mod fleet;
mod fleet_hosts;
mod fuzz_cmd;
mod infer;
mod ipc;
mod soak;
mod soak_faults;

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
    /// One-hop IPC latency/throughput: iceoryx2 zero-copy vs copy vs Unix socket.
    Ipc(ipc::IpcArgs),
    /// The whole pipeline (kigan run --lossless): rates, latency, CPU per process.
    E2e(Box<e2e::E2eArgs>),
    /// A hop inside one iceoryx2 domain against a hop through the Zenoh tunnel.
    Fleet(fleet::FleetArgs),
    /// Mutation fuzzing of the payloads, the data readers and checkpoint loading.
    Fuzz(fuzz_cmd::FuzzArgs),
    /// The pipeline live for a long time with a hot-reloading trainer and stages
    /// killed on a schedule: memory, open files and shared memory per second.
    Soak(soak::SoakArgs),
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Infer(args) => infer::run(&args),
        Command::Ipc(args) => ipc::run(&args),
        Command::E2e(args) => e2e::run(&args),
        Command::Fleet(args) => fleet::run(&args),
        Command::Fuzz(args) => fuzz_cmd::run(&args),
        Command::Soak(args) => soak::run(&args),
    }
}
