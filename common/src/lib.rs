//! kigan-common: everything the trainer, the evaluation and the live pipeline share —
//! the SinD and ETH/UCY readers, the signal-phase coder, the observation-window
//! assembler, the SinD-format generator, the KI-GAN model and the IPC message types.
//! One code path for all consumers, so that offline numbers and live numbers agree.

pub mod agent;
pub mod announce;
pub mod dataset;
pub mod ethucy;
pub mod eval;
pub mod iox;
pub mod manoeuvre;
pub mod model;
pub mod msg;
pub mod signal;
pub mod sind;
pub mod synth;
pub mod table;
pub mod window;

pub use agent::AgentClass;
pub use dataset::{Dataset, DatasetKind};
pub use window::{AgentState, Assembler, FrameData, MAX_AGENTS, SceneWindow, WindowConfig};
