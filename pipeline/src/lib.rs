//! kigan-pipeline: the `kigan` command — data inspection, the SinD-format generator,
//! evaluation, and the iceoryx2 pipeline stages (replay, assemble, infer, metrics) each
//! as a library type driven by a thin subcommand.

pub mod assemble;
pub mod cache;
pub mod evaluate;
pub mod infer;
pub mod inspect;
pub mod ipc;
pub mod launcher;
pub mod metrics;
pub mod plot;
pub mod reject;
pub mod replay;
pub mod stdout;
