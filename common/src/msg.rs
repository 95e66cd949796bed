//! The IPC payloads of the live pipeline: `#[repr(C)]`, `bytemuck::Pod` (no padding, no
//! pointers, any bit pattern valid) and iceoryx2 `ZeroCopySend`, so that a publisher
//! loans one in shared memory, writes it in place and a subscriber reads it in place —
//! no serialization, no copies.
//!
//! Every payload starts with a [`Header`] carrying [`LAYOUT_VERSION`]; readers check it
//! and the agent count against the fixed capacity before touching the agent array, so a
//! payload from a different build or a corrupt count is rejected, never read out of
//! bounds.
//!
//! | payload | capacity | size |
//! | --- | --- | --- |
//! | [`Frame`] | [`MAX_AGENTS`] agents | 10,312 B |
//! | [`Window`] | [`MAX_AGENTS`] agents × [`MAX_OBS`] steps | 77,912 B |
//! | [`Prediction`] | [`MAX_K`] × [`MAX_PRED`] × [`MAX_AGENTS`] positions | 738,640 B |

use bytemuck::{Pod, Zeroable};
use iceoryx2::prelude::ZeroCopySend;

pub use crate::window::MAX_AGENTS;

/// Bumped whenever a payload layout changes.
pub const LAYOUT_VERSION: u32 = 1;
/// Observed steps a [`Window`] can carry (the paper's 12).
pub const MAX_OBS: usize = 12;
/// Predicted steps a [`Prediction`] can carry (the paper's longest horizon, 18).
pub const MAX_PRED: usize = 18;
/// Samples per agent a [`Prediction`] can carry (the paper's K = 20).
pub const MAX_K: usize = 20;

/// Why a received payload was rejected.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum MsgError {
    #[error(
        "payload layout version {found}, expected {expected} (peer built from another version?)"
    )]
    Layout { found: u32, expected: u32 },
    #[error("payload claims {count} {what}, capacity is {capacity}")]
    Capacity {
        what: &'static str,
        count: u32,
        capacity: usize,
    },
    #[error("too many agents for a payload: {count} > {capacity}")]
    TooMany { count: usize, capacity: usize },
}

/// Common header of every payload.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Pod, Zeroable, ZeroCopySend)]
#[type_name("kigan::Header")]
pub struct Header {
    pub layout_version: u32,
    /// Recording (or stream) id, so that a looped replay's frames stay distinct.
    pub recording: u32,
    /// Monotonic sequence number of the payload on its service.
    pub seq: u64,
    /// The data frame (for windows and predictions: the anchor frame).
    pub frame: u32,
    /// Number of valid agents in the agent array.
    pub agent_count: u32,
    /// Data timestamp of the frame, ms.
    pub timestamp_ms: f64,
}

impl Header {
    /// A header for the current layout.
    pub fn new(
        recording: u32,
        seq: u64,
        frame: u32,
        agent_count: u32,
        timestamp_ms: f64,
    ) -> Header {
        Header {
            layout_version: LAYOUT_VERSION,
            recording,
            seq,
            frame,
            agent_count,
            timestamp_ms,
        }
    }

    fn check(&self, capacity: usize, what: &'static str) -> Result<usize, MsgError> {
        if self.layout_version != LAYOUT_VERSION {
            return Err(MsgError::Layout {
                found: self.layout_version,
                expected: LAYOUT_VERSION,
            });
        }
        if self.agent_count as usize > capacity {
            return Err(MsgError::Capacity {
                what,
                count: self.agent_count,
                capacity,
            });
        }
        Ok(self.agent_count as usize)
    }
}

/// Wall-clock stamps (ns since the Unix epoch) of each stage, for latency.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Pod, Zeroable, ZeroCopySend)]
#[type_name("kigan::Stamps")]
pub struct Stamps {
    /// Replay published the frame that completed the window.
    pub replay_ns: u64,
    /// Assembler published the window.
    pub assemble_ns: u64,
    /// Inference took the window.
    pub infer_start_ns: u64,
    /// Inference published the prediction.
    pub infer_end_ns: u64,
}

/// One agent in a [`Frame`].
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Pod, Zeroable, ZeroCopySend)]
#[type_name("kigan::AgentRecord")]
pub struct AgentRecord {
    pub id: u32,
    /// [`crate::AgentClass`] code.
    pub class: u8,
    pub _pad: [u8; 3],
    pub x: f32,
    pub y: f32,
    pub vx: f32,
    pub vy: f32,
    pub ax: f32,
    pub ay: f32,
    pub length: f32,
    pub width: f32,
}

/// One data frame from replay: every agent's state and the phase code.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable, ZeroCopySend)]
#[type_name("kigan::Frame")]
pub struct Frame {
    pub header: Header,
    pub stamps: Stamps,
    /// Phase code of KI-GAN Table 1.
    pub phase: u8,
    /// 1 on the last frame of a recording (end of stream).
    pub end_of_stream: u8,
    pub _pad: [u8; 6],
    pub agents: [AgentRecord; MAX_AGENTS],
}

impl Frame {
    /// The valid agents, after checking the layout version and the count.
    pub fn agents(&self) -> Result<&[AgentRecord], MsgError> {
        let n = self.header.check(MAX_AGENTS, "agents")?;
        Ok(&self.agents[..n])
    }
}

/// One agent of a [`Window`].
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable, ZeroCopySend)]
#[type_name("kigan::WindowAgentRecord")]
pub struct WindowAgentRecord {
    pub id: u32,
    pub class: u8,
    pub _pad: [u8; 3],
    pub length: f32,
    pub width: f32,
    /// x, y, vx, vy, ax, ay per observed step, oldest first; `obs_len` valid.
    pub obs: [[f32; 6]; MAX_OBS],
}

/// One scene window from the assembler.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable, ZeroCopySend)]
#[type_name("kigan::Window")]
pub struct Window {
    pub header: Header,
    pub stamps: Stamps,
    pub obs_len: u16,
    pub part: u16,
    pub parts: u16,
    pub end_of_stream: u8,
    pub _pad: u8,
    pub phases: [u8; MAX_OBS],
    pub _pad2: [u8; 4],
    pub agents: [WindowAgentRecord; MAX_AGENTS],
}

impl Window {
    /// The valid agents, after checking the layout version, the count and `obs_len`.
    pub fn agents(&self) -> Result<&[WindowAgentRecord], MsgError> {
        if self.obs_len as usize > MAX_OBS {
            return Err(MsgError::Capacity {
                what: "observed steps",
                count: self.obs_len as u32,
                capacity: MAX_OBS,
            });
        }
        let n = self.header.check(MAX_AGENTS, "agents")?;
        Ok(&self.agents[..n])
    }
}

/// K sampled futures of every agent of one window.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable, ZeroCopySend)]
#[type_name("kigan::Prediction")]
pub struct Prediction {
    pub header: Header,
    pub stamps: Stamps,
    /// Checkpoint version that produced it (0 = the constant-velocity baseline).
    pub model_version: u64,
    pub k: u16,
    pub pred_len: u16,
    pub part: u16,
    pub parts: u16,
    pub ids: [u32; MAX_AGENTS],
    pub classes: [u8; MAX_AGENTS],
    /// `positions[s][a][t]` = absolute (x, y) of sample `s`, agent `a`, step `t`.
    pub positions: [[[[f32; 2]; MAX_PRED]; MAX_AGENTS]; MAX_K],
}

impl Prediction {
    /// Valid agent count, after checking layout, count, `k` and `pred_len`.
    pub fn checked_dims(&self) -> Result<(usize, usize, usize), MsgError> {
        if self.k as usize > MAX_K || self.k == 0 {
            return Err(MsgError::Capacity {
                what: "samples",
                count: self.k as u32,
                capacity: MAX_K,
            });
        }
        if self.pred_len as usize > MAX_PRED || self.pred_len == 0 {
            return Err(MsgError::Capacity {
                what: "predicted steps",
                count: self.pred_len as u32,
                capacity: MAX_PRED,
            });
        }
        let n = self.header.check(MAX_AGENTS, "agents")?;
        Ok((n, self.k as usize, self.pred_len as usize))
    }
}

/// Nanoseconds since the Unix epoch (the clock of [`Stamps`]; shared by every process
/// on the box).
pub fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_are_as_documented() {
        assert_eq!(size_of::<AgentRecord>(), 40);
        assert_eq!(size_of::<Frame>(), 10_312);
        assert_eq!(size_of::<Window>(), 77_912);
        assert_eq!(size_of::<Prediction>(), 738_640);
    }

    #[test]
    fn oversized_counts_are_rejected() {
        let mut f: Frame = Zeroable::zeroed();
        f.header = Header::new(0, 0, 0, MAX_AGENTS as u32 + 1, 0.0);
        assert!(matches!(f.agents(), Err(MsgError::Capacity { .. })));
        f.header.agent_count = 3;
        assert_eq!(f.agents().unwrap().len(), 3);
        f.header.layout_version = 99;
        assert!(matches!(f.agents(), Err(MsgError::Layout { .. })));
        let mut p: Box<Prediction> = bytemuck::zeroed_box();
        p.header = Header::new(0, 0, 0, 2, 0.0);
        assert!(p.checked_dims().is_err(), "k = 0");
        p.k = 20;
        p.pred_len = 12;
        assert_eq!(p.checked_dims().unwrap(), (2, 20, 12));
        p.pred_len = 19;
        assert!(p.checked_dims().is_err());
    }
}
