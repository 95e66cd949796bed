//! kigan-pipeline: the `kigan` command — data inspection, the SinD-format generator,
//! evaluation, and the iceoryx2 pipeline stages (replay, assemble, infer, metrics) each
//! as a library type driven by a thin subcommand.

pub mod inspect;
