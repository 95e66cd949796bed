//! The integration tests, one binary of modules (one link, one process start-up): real
//! files from `../shared/data` (or `$KIGAN_DATA`), real `kigan` processes over real
//! iceoryx2 services, real checkpoints. Each module says what it covers.

mod bad_input;
mod data;
mod fleet;
mod fuzz;
mod inspect;
mod models;
mod pipeline;
mod plot;
mod synth;
mod trainer;
mod view;
