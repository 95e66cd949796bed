//! kigan-pipeline: the serving side — the iceoryx2 pipeline stages (replay, assemble,
//! infer, metrics), the launcher that runs them as processes, and the offline jobs
//! (inspect, evaluate, plot), each a library type that the `kigan` binary's thin
//! subcommands drive. It links no trainer: the launcher starts the trainer as a process.

pub mod assemble;
pub mod cache;
pub mod evaluate;
pub mod guard;
pub mod host;
pub mod infer;
pub mod inspect;
pub mod ipc;
pub mod launcher;
pub mod metrics;
pub mod plan;
pub mod plot;
pub mod process;
pub mod reject;
pub mod replay;
pub mod resend;
pub mod stdout;
pub mod view;
