//! kigan-data: road-user tracks as the files hold them — the SinD and ETH/UCY readers
//! (and SinD's lanelet2 maps, as lines to draw),
//! the signal-phase coder, datasets (a path → frames and the window lengths it
//! implies), the manoeuvre of a track and the observation-window assembler. No model
//! and no IPC: the trainer, the evaluation and the live stages all read data through
//! this crate, so they see the same windows.

pub mod agent;
pub mod dataset;
pub mod ethucy;
pub mod lanelet;
pub mod manoeuvre;
pub mod report;
pub mod signal;
pub mod sind;
pub mod table;
pub mod window;

pub use agent::AgentClass;
pub use dataset::{Dataset, DatasetKind};
pub use window::{AgentState, Assembler, FrameData, MAX_AGENTS, SceneWindow, WindowConfig};
