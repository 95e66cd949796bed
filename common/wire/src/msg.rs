//! The IPC payloads of the live pipeline: `#[repr(C)]`, `bytemuck::Pod` (no padding, no
//! pointers, any bit pattern valid) and iceoryx2 `ZeroCopySend`, so that a publisher
//! loans one in shared memory, writes it in place and a subscriber reads it in place —
//! no serialization, no copies.
//!
//! Every payload starts with a [`Header`] carrying [`LAYOUT_VERSION`]; readers check it
//! and the agent count against the fixed capacity before touching the agent array, so a
//! payload from a different build or a corrupt count is rejected, never read out of
//! bounds. Any bit pattern is a valid payload, so the values are checked too
//! ([`Frame::validate`], [`Window::validate`], [`Prediction::validate`]): a NaN position
//! or a phase or class code outside its table would otherwise reach the model or the
//! scores. Each failure has a [`Reason`], what the stages count rejections by.
//!
//! | payload | capacity | size |
//! | --- | --- | --- |
//! | [`Frame`] | [`MAX_AGENTS`] agents | 10,312 B |
//! | [`Window`] | [`MAX_AGENTS`] agents × [`MAX_OBS`] steps | 77,912 B |
//! | [`Prediction`] | [`MAX_K`] × [`MAX_PRED`] × [`MAX_AGENTS`] positions | 738,648 B |
//! | [`Ack`] | one cumulative acknowledgement | 24 B |

use bytemuck::{Pod, Zeroable};
use iceoryx2::prelude::ZeroCopySend;

use kigan_data::agent::AgentClass;
use kigan_data::signal::phase;

pub use kigan_data::window::MAX_AGENTS;

/// Bumped whenever a payload layout changes.
pub const LAYOUT_VERSION: u32 = 2;
/// Observed steps a [`Window`] can carry (the paper's 12).
pub const MAX_OBS: usize = 12;
/// Predicted steps a [`Prediction`] can carry (the paper's longest horizon, 18).
pub const MAX_PRED: usize = 18;
/// Samples per agent a [`Prediction`] can carry (the paper's K = 20).
pub const MAX_K: usize = 20;

/// Why a received payload was rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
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
    #[error("agent {id} (slot {slot}): {field} is {value} (not finite)")]
    NonFinite {
        slot: usize,
        id: u32,
        field: &'static str,
        value: f32,
    },
    #[error(
        "phase code {code} at step {step} is not a phase (0..{})",
        phase::COUNT
    )]
    Phase { step: usize, code: u8 },
    #[error(
        "agent {id} (slot {slot}): class code {code} is not a class (0..{})",
        AgentClass::COUNT
    )]
    Class { slot: usize, id: u32, code: u8 },
}

/// What a rejected payload was rejected for: the counter it goes to in a stage's
/// report. The first five are what [`MsgError`] finds in a payload; the others are
/// found by the stages (an observation length the model does not take, frames out of
/// order or listing an agent twice, a batch the forecaster failed on).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Reason {
    /// The payload's layout version is not this build's.
    LayoutVersion,
    /// A count (agents, steps, samples) beyond the payload's capacity.
    OverCapacity,
    /// A NaN or infinite value.
    NonFinite,
    /// A phase code outside KI-GAN's table.
    PhaseCode,
    /// An agent class code outside the class table.
    ClassCode,
    /// A window whose observation length the forecaster does not take.
    ObservationLength,
    /// A frame not after the previous one of its recording.
    OutOfOrder,
    /// A frame listing one agent twice.
    DuplicateAgent,
    /// A batch the forecaster failed on after every check passed.
    ForecastFailed,
    /// Under resending delivery: a window from a publisher other than the stage's
    /// producer (whose sequence numbers would be taken for the producer's).
    ForeignPublisher,
}

impl Reason {
    /// Every reason, in counter order.
    pub const ALL: [Reason; 10] = [
        Reason::LayoutVersion,
        Reason::OverCapacity,
        Reason::NonFinite,
        Reason::PhaseCode,
        Reason::ClassCode,
        Reason::ObservationLength,
        Reason::OutOfOrder,
        Reason::DuplicateAgent,
        Reason::ForecastFailed,
        Reason::ForeignPublisher,
    ];

    /// The counter's name in the report.
    pub fn name(self) -> &'static str {
        match self {
            Reason::LayoutVersion => "layout_version",
            Reason::OverCapacity => "over_capacity",
            Reason::NonFinite => "non_finite",
            Reason::PhaseCode => "phase_code",
            Reason::ClassCode => "class_code",
            Reason::ObservationLength => "observation_length",
            Reason::OutOfOrder => "out_of_order",
            Reason::DuplicateAgent => "duplicate_agent",
            Reason::ForecastFailed => "forecast_failed",
            Reason::ForeignPublisher => "foreign_publisher",
        }
    }
}

impl MsgError {
    /// The counter this rejection goes to.
    pub fn reason(&self) -> Reason {
        match self {
            MsgError::Layout { .. } => Reason::LayoutVersion,
            MsgError::Capacity { .. } | MsgError::TooMany { .. } => Reason::OverCapacity,
            MsgError::NonFinite { .. } => Reason::NonFinite,
            MsgError::Phase { .. } => Reason::PhaseCode,
            MsgError::Class { .. } => Reason::ClassCode,
        }
    }
}

fn check_phase(step: usize, code: u8) -> Result<(), MsgError> {
    if (code as usize) < phase::COUNT {
        Ok(())
    } else {
        Err(MsgError::Phase { step, code })
    }
}

fn check_class(slot: usize, id: u32, code: u8) -> Result<(), MsgError> {
    if AgentClass::from_code(code).is_some() {
        Ok(())
    } else {
        Err(MsgError::Class { slot, id, code })
    }
}

/// The first non-finite value of `fields` (name, value), as an error for agent `id`.
fn check_finite<'a>(
    slot: usize,
    id: u32,
    fields: impl IntoIterator<Item = (&'static str, &'a f32)>,
) -> Result<(), MsgError> {
    match fields.into_iter().find(|(_, v)| !v.is_finite()) {
        Some((field, &value)) => Err(MsgError::NonFinite {
            slot,
            id,
            field,
            value,
        }),
        None => Ok(()),
    }
}

/// Names of the six per-step values of a [`WindowAgentRecord`].
const OBS_FIELDS: [&str; 6] = ["x", "y", "vx", "vy", "ax", "ay"];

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
    /// [`kigan_data::AgentClass`] code.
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

    /// [`Frame::agents`], after also checking every value: the phase and class codes in
    /// their tables, every number finite.
    pub fn validate(&self) -> Result<&[AgentRecord], MsgError> {
        let agents = self.agents()?;
        check_phase(0, self.phase)?;
        for (slot, a) in agents.iter().enumerate() {
            check_class(slot, a.id, a.class)?;
            check_finite(
                slot,
                a.id,
                [
                    ("x", &a.x),
                    ("y", &a.y),
                    ("vx", &a.vx),
                    ("vy", &a.vy),
                    ("ax", &a.ax),
                    ("ay", &a.ay),
                    ("length", &a.length),
                    ("width", &a.width),
                ],
            )?;
        }
        Ok(agents)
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

    /// [`Window::agents`], after also checking every value the model reads: the phase
    /// code of each observed step, each agent's class code, and every observed number
    /// and size finite.
    pub fn validate(&self) -> Result<&[WindowAgentRecord], MsgError> {
        let agents = self.agents()?;
        let obs = self.obs_len as usize;
        for (step, &code) in self.phases[..obs].iter().enumerate() {
            check_phase(step, code)?;
        }
        for (slot, a) in agents.iter().enumerate() {
            check_class(slot, a.id, a.class)?;
            check_finite(slot, a.id, [("length", &a.length), ("width", &a.width)])?;
            for step in &a.obs[..obs] {
                check_finite(slot, a.id, OBS_FIELDS.into_iter().zip(step))?;
            }
        }
        Ok(agents)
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
    /// The sequence number of the window it answers (on `<prefix>/windows`): what
    /// metrics acknowledges under resending delivery, and how it tells a window answered
    /// twice (by an infer process and by the one restarted after it) from a new one.
    pub window_seq: u64,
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

    /// [`Prediction::checked_dims`], after also checking that every valid position is
    /// finite and every class code is in the table.
    pub fn validate(&self) -> Result<(usize, usize, usize), MsgError> {
        let (n, k, pred_len) = self.checked_dims()?;
        for a in 0..n {
            check_class(a, self.ids[a], self.classes[a])?;
            for s in 0..k {
                for xy in &self.positions[s][a][..pred_len] {
                    check_finite(a, self.ids[a], [("x", &xy[0]), ("y", &xy[1])])?;
                }
            }
        }
        Ok((n, k, pred_len))
    }
}

/// Metrics → assemble, under lossless delivery with restarts: every window whose
/// sequence number is below `answered_below` has been answered (or passed over by infer:
/// rejected, or in a batch the forecaster failed on), so assemble may forget it. An
/// acknowledgement is cumulative, so a later one makes up for one lost; the one sent
/// after the windows' end of stream was answered has `end_of_stream` set.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Pod, Zeroable, ZeroCopySend)]
#[type_name("kigan::Ack")]
pub struct Ack {
    pub layout_version: u32,
    /// 1 on the acknowledgement of the windows' end of stream (the last one).
    pub end_of_stream: u32,
    /// Monotonic sequence number of the acknowledgement on its service.
    pub seq: u64,
    /// Every window with a smaller sequence number is answered.
    pub answered_below: u64,
}

impl Ack {
    /// Checks the layout version.
    pub fn check(&self) -> Result<(), MsgError> {
        if self.layout_version != LAYOUT_VERSION {
            return Err(MsgError::Layout {
                found: self.layout_version,
                expected: LAYOUT_VERSION,
            });
        }
        Ok(())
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
        assert_eq!(size_of::<Prediction>(), 738_648);
        assert_eq!(size_of::<Ack>(), 24);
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

    fn good_window() -> Box<Window> {
        let mut w: Box<Window> = bytemuck::zeroed_box();
        w.header = Header::new(0, 0, 20, 2, 0.0);
        w.obs_len = 3;
        w.parts = 1;
        w.phases[..3].copy_from_slice(&[1, 2, 3]);
        for (i, a) in w.agents[..2].iter_mut().enumerate() {
            a.id = 7 + i as u32;
            a.class = AgentClass::Pedestrian.code();
            a.length = 0.5;
            a.width = 0.5;
        }
        w
    }

    #[test]
    fn window_values_are_checked() {
        let w = good_window();
        assert_eq!(w.validate().unwrap().len(), 2);

        let mut nan = good_window();
        nan.agents[1].obs[2][3] = f32::NAN;
        let e = nan.validate().unwrap_err();
        assert_eq!(e.reason(), Reason::NonFinite);
        assert!(
            e.to_string().contains("agent 8") && e.to_string().contains("vy"),
            "{e}"
        );
        // Beyond obs_len or agent_count nothing is read.
        let mut unread = good_window();
        unread.agents[1].obs[3][0] = f32::NAN;
        unread.agents[2].length = f32::INFINITY;
        unread.phases[5] = 200;
        assert!(unread.validate().is_ok());

        let mut phase = good_window();
        phase.phases[1] = phase::COUNT as u8;
        assert_eq!(phase.validate().unwrap_err().reason(), Reason::PhaseCode);
        let mut class = good_window();
        class.agents[0].class = AgentClass::COUNT as u8;
        assert_eq!(class.validate().unwrap_err().reason(), Reason::ClassCode);
        let mut size = good_window();
        size.agents[0].width = f32::NEG_INFINITY;
        assert_eq!(size.validate().unwrap_err().reason(), Reason::NonFinite);
        let mut layout = good_window();
        layout.header.layout_version = LAYOUT_VERSION + 1;
        assert_eq!(
            layout.validate().unwrap_err().reason(),
            Reason::LayoutVersion
        );
        let mut count = good_window();
        count.header.agent_count = MAX_AGENTS as u32 + 1;
        assert_eq!(count.validate().unwrap_err().reason(), Reason::OverCapacity);
    }

    #[test]
    fn frame_and_prediction_values_are_checked() {
        let mut f: Frame = Zeroable::zeroed();
        f.header = Header::new(0, 0, 0, 1, 0.0);
        f.phase = phase::EW_YELLOW;
        assert!(f.validate().is_ok());
        f.agents[0].vx = f32::NAN;
        assert_eq!(f.validate().unwrap_err().reason(), Reason::NonFinite);
        f.agents[0].vx = 0.0;
        f.phase = 9;
        assert_eq!(f.validate().unwrap_err().reason(), Reason::PhaseCode);

        let mut p: Box<Prediction> = bytemuck::zeroed_box();
        p.header = Header::new(0, 0, 0, 1, 0.0);
        p.k = 2;
        p.pred_len = 3;
        assert!(p.validate().is_ok());
        p.positions[1][0][2][1] = f32::INFINITY;
        assert_eq!(p.validate().unwrap_err().reason(), Reason::NonFinite);
        p.positions[1][0][2][1] = 0.0;
        p.positions[2][0][0][0] = f32::NAN; // sample 2 of k = 2: not read
        assert!(p.validate().is_ok());
    }
}
