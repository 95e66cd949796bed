//! `kigan replay`: the head of the live pipeline. It turns a recording on disk into the
//! stream of [`Frame`](kigan_wire::msg::Frame)s a camera-side tracker would publish —
//! every data frame, empty ones included, paced by the data timestamps at N× real time
//! or as fast as the pipeline takes them — so that the whole chain can be exercised and
//! measured offline on real or generated data.
//!
//! Pacing uses timed waits on a waitset (a stop request cuts them short). With
//! `--lossless` the frames publisher retries until every subscriber has room, so a slow
//! stage slows replay down instead of losing frames; by default a full subscriber loses
//! the frame (and counts the gap). `--loop` replays the recording again and again, each
//! pass with the next `recording` id so that downstream keeps the passes apart.
//! `--resume-after PASS:FRAME` starts right after that frame of that pass, paced from
//! there: how the launcher restarts a replay that died mid-run without sending the
//! recording again from its first frame.

use std::path::PathBuf;
use std::str::FromStr;
use std::time::{Duration, Instant};

use kigan_data::dataset::{Dataset, DatasetError};
use kigan_data::window::FrameData;
use kigan_wire::msg::{AgentRecord, Frame, Header, LAYOUT_VERSION, MAX_AGENTS, now_ns};

use crate::ipc::{
    self, CONNECT_TIMEOUT, Delivery, Ending, FRAMES, IpcError, LINGER, Names, Outlet, STATS, Stage,
    StageReport, Wake,
};

/// Replay speed: a factor of real time, or as fast as possible.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Speed {
    /// `N`× the data timestamps (1 = real time).
    Factor(f64),
    /// No pacing.
    Max,
}

/// Real time.
impl Default for Speed {
    fn default() -> Self {
        Speed::Factor(1.0)
    }
}

/// Why a speed was not understood.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("invalid speed {0:?}: expected a positive factor (1, 2.5, 10x) or \"max\"")]
pub struct SpeedParseError(String);

impl FromStr for Speed {
    type Err = SpeedParseError;
    fn from_str(s: &str) -> Result<Speed, SpeedParseError> {
        if s.trim().eq_ignore_ascii_case("max") {
            return Ok(Speed::Max);
        }
        let t = s.trim().trim_end_matches(['x', 'X']);
        match t.parse::<f64>() {
            Ok(v) if v.is_finite() && v > 0.0 => Ok(Speed::Factor(v)),
            _ => Err(SpeedParseError(s.to_string())),
        }
    }
}

impl std::fmt::Display for Speed {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Speed::Factor(v) => write!(f, "{v}"),
            Speed::Max => f.write_str("max"),
        }
    }
}

/// Settings of the replay stage.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ReplayConfig {
    pub data: PathBuf,
    pub speed: Speed,
    pub looped: bool,
    pub prefix: String,
    pub delivery: Delivery,
    /// Start after this frame of this pass (the `recording` id of a frame) instead of at
    /// the first frame.
    pub resume_after: Option<ResumePoint>,
}

/// Where a resumed replay starts: after frame `frame` of pass `pass` (the `recording`
/// id and frame id of the last frame a previous replay published). Written and parsed
/// as `PASS:FRAME`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ResumePoint {
    pub pass: u32,
    pub frame: u32,
}

/// Why a `--resume-after` value was not understood.
#[derive(Debug, thiserror::Error)]
#[error("resume point {0:?} is not PASS:FRAME (two whole numbers)")]
pub struct ResumeParseError(String);

impl FromStr for ResumePoint {
    type Err = ResumeParseError;
    fn from_str(s: &str) -> Result<ResumePoint, ResumeParseError> {
        let bad = || ResumeParseError(s.to_string());
        let (p, f) = s.split_once(':').ok_or_else(bad)?;
        Ok(ResumePoint {
            pass: p.trim().parse().map_err(|_| bad())?,
            frame: f.trim().parse().map_err(|_| bad())?,
        })
    }
}

impl std::fmt::Display for ResumePoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}:{}", self.pass, self.frame)
    }
}

/// Why replay failed.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error("replay: cannot load {path}: {source}")]
    Load {
        path: PathBuf,
        #[source]
        source: Box<DatasetError>,
    },
    #[error("replay: {path} has no frames")]
    Empty { path: PathBuf },
    #[error(
        "replay: cannot resume after frame {frame} of pass {pass}: {path} has no such frame{}",
        if *looped { "" } else { " (or that pass needs --loop)" }
    )]
    ResumePoint {
        path: PathBuf,
        pass: u32,
        frame: u32,
        looped: bool,
    },
    #[error(
        "replay: frame {frame} of {path} has {agents} agents, a Frame payload holds {MAX_AGENTS}"
    )]
    TooManyAgents {
        path: PathBuf,
        frame: u32,
        agents: usize,
    },
    #[error("replay: {0}")]
    Ipc(#[from] IpcError),
}

/// What replay did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ReplaySummary {
    pub frames_published: u64,
    pub passes: u32,
    pub discarded: u64,
    pub wall_s: f64,
    #[serde(skip)]
    pub ending: Option<Ending>,
}

/// Loads the recording and checks it fits the Frame payload.
pub fn load(path: &std::path::Path) -> Result<Dataset, ReplayError> {
    let ds = Dataset::load(path).map_err(|source| ReplayError::Load {
        path: path.to_path_buf(),
        source: Box::new(source),
    })?;
    if ds.frames.is_empty() {
        return Err(ReplayError::Empty {
            path: path.to_path_buf(),
        });
    }
    if let Some(f) = ds.frames.iter().find(|f| f.agents.len() > MAX_AGENTS) {
        return Err(ReplayError::TooManyAgents {
            path: path.to_path_buf(),
            frame: f.frame,
            agents: f.agents.len(),
        });
    }
    Ok(ds)
}

fn fill(frame: &mut Frame, f: &FrameData, recording: u32) {
    let seq = frame.header.seq;
    frame.header = Header::new(
        recording,
        seq,
        f.frame,
        f.agents.len() as u32,
        f.timestamp_ms,
    );
    frame.phase = f.phase;
    frame.end_of_stream = 0;
    for (slot, a) in frame.agents.iter_mut().zip(&f.agents) {
        *slot = AgentRecord {
            id: a.id,
            class: a.class.code(),
            _pad: [0; 3],
            x: a.x,
            y: a.y,
            vx: a.vx,
            vy: a.vy,
            ax: a.ax,
            ay: a.ay,
            length: a.length,
            width: a.width,
        };
    }
}

/// The replay stage: opened ports and the loaded recording.
#[derive(Debug)]
pub struct Replay {
    cfg: ReplayConfig,
    ds: Dataset,
    node: iceoryx2::prelude::Node<ipc::Ipc>,
    frames: Outlet<Frame>,
    stats: Outlet<StageReport>,
}

impl Replay {
    /// Loads the data and opens the frames and stats publishers.
    pub fn new(cfg: ReplayConfig) -> Result<Replay, ReplayError> {
        let ds = load(&cfg.data)?;
        Self::with_dataset(cfg, ds)
    }

    /// As [`Replay::new`] with an already loaded recording.
    pub fn with_dataset(cfg: ReplayConfig, ds: Dataset) -> Result<Replay, ReplayError> {
        ipc::stop::install().map_err(IpcError::from)?;
        let names = Names::new(&cfg.prefix);
        let node = ipc::node("kigan-replay")?;
        let frames = Outlet::<Frame>::open(&node, &names, &FRAMES, cfg.delivery)?;
        let stats = Outlet::<StageReport>::open(&node, &names, &STATS, Delivery::Lossless)?;
        Ok(Replay {
            cfg,
            ds,
            node,
            frames,
            stats,
        })
    }

    /// Publishes the recording (once, or forever with `--loop`), then the end of stream.
    pub fn run(mut self) -> Result<ReplaySummary, ReplayError> {
        let mut report = StageReport::new(Stage::Replay);
        let ws = ipc::waitset()?;
        let stop_waker = ipc::stop::waker().map_err(IpcError::from)?;
        let _guard = ws
            .attach_notification(&stop_waker)
            .map_err(|e| IpcError::WaitSet(e.into()))?;
        tracing::info!(
            data = %self.cfg.data.display(),
            frames = self.ds.frames.len(),
            speed = %self.cfg.speed,
            delivery = ?self.cfg.delivery,
            service = self.frames.name(),
            "replay starting"
        );
        self.frames.connect(CONNECT_TIMEOUT)?;
        self.stats.connect(CONNECT_TIMEOUT)?;
        let t0 = self.ds.frames[0].timestamp_ms;
        let span_ms = self.ds.frames.last().map(|f| f.timestamp_ms).unwrap_or(t0) - t0
            + self.ds.dt_s * 1000.0;
        // Where to start: the first frame, or the one after the resume point (the next
        // pass when it was the last frame of one).
        let (mut pass, mut first) = (0u32, 0usize);
        if let Some(r) = self.cfg.resume_after {
            let i = self
                .ds
                .frames
                .iter()
                .position(|f| f.frame == r.frame)
                .filter(|_| r.pass == 0 || self.cfg.looped)
                .ok_or(ReplayError::ResumePoint {
                    path: self.cfg.data.clone(),
                    pass: r.pass,
                    frame: r.frame,
                    looped: self.cfg.looped,
                })?;
            (pass, first) = if i + 1 < self.ds.frames.len() {
                (r.pass, i + 1)
            } else {
                (r.pass + 1, self.ds.frames.len())
            };
            report.joined_after = r.pass as u64 * self.ds.frames.len() as u64 + first as u64;
        }
        // Pacing from the first frame published: it is due now.
        let first_ms = match self.ds.frames.get(first) {
            Some(f) => (f.timestamp_ms - t0) + pass as f64 * span_ms,
            None => (pass + 1) as f64 * span_ms,
        };
        let start = match self.cfg.speed {
            Speed::Factor(speed) => Instant::now()
                .checked_sub(Duration::from_secs_f64(
                    (first_ms / speed).max(0.0) / 1000.0,
                ))
                .unwrap_or_else(Instant::now),
            Speed::Max => Instant::now(),
        };
        let mut stopped = None;
        'outer: loop {
            if pass > 0 && !self.cfg.looped {
                break;
            }
            for f in &self.ds.frames[first.min(self.ds.frames.len())..] {
                self.stats.drop_stale_connections();
                if let Speed::Factor(speed) = self.cfg.speed {
                    let data_ms = (f.timestamp_ms - t0) + pass as f64 * span_ms;
                    let due = start + Duration::from_secs_f64((data_ms / speed).max(0.0) / 1000.0);
                    loop {
                        let now = Instant::now();
                        if now >= due {
                            break;
                        }
                        if let Wake::Stop(s) = ipc::wait_once(&ws, Some(due - now), |_| {
                            iceoryx2::prelude::CallbackProgression::Continue
                        })? {
                            stopped = Some(s);
                            break 'outer;
                        }
                    }
                } else if let Some(s) = ipc::stop::requested() {
                    stopped = Some(s);
                    break 'outer;
                }
                let mut sample = self.frames.loan()?;
                fill(sample.payload_mut(), f, pass);
                sample.payload_mut().stamps.replay_ns = now_ns();
                match self.frames.send(sample) {
                    Ok(_) => {}
                    Err(IpcError::Stopped(s, _)) => {
                        stopped = Some(s);
                        break 'outer;
                    }
                    Err(e) => return Err(e.into()),
                }
                report.received += 1;
                report.published += 1;
            }
            first = 0;
            pass += 1;
            if !self.cfg.looped {
                break;
            }
        }
        report.discarded = self.frames.discarded();
        report.complete = u32::from(stopped.is_none());
        report.ended_ns = now_ns();
        // Report first, then the end of stream: whoever sees the end of stream can rely
        // on the report being queued already.
        if let Err(e) = self.stats.send_value(&report) {
            tracing::warn!(error = %e, "replay: cannot publish the stage report");
        }
        let last = self.ds.frames.last().map(|f| f.frame).unwrap_or(0);
        match self.send_eos(pass.saturating_sub(1), last) {
            Ok(()) => {}
            Err(e) if stopped.is_some() => {
                tracing::debug!(error = %e, "replay: end of stream not delivered after stop")
            }
            Err(e) => return Err(e),
        }
        if stopped.is_none() {
            self.frames.finish(&self.node, LINGER)?;
            self.stats.finish(&self.node, LINGER)?;
        }
        let summary = ReplaySummary {
            frames_published: report.published,
            passes: pass,
            discarded: report.discarded,
            wall_s: start.elapsed().as_secs_f64(),
            ending: Some(match stopped {
                None => Ending::Complete,
                Some(s) => Ending::Stopped(s),
            }),
        };
        tracing::info!(?summary, "replay done");
        Ok(summary)
    }

    fn send_eos(&mut self, recording: u32, last_frame: u32) -> Result<(), ReplayError> {
        let mut s = self.frames.loan()?;
        let p = s.payload_mut();
        p.header.layout_version = LAYOUT_VERSION;
        p.header.recording = recording;
        p.header.frame = last_frame;
        p.header.agent_count = 0;
        p.end_of_stream = 1;
        p.stamps.replay_ns = now_ns();
        self.frames.send(s)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn speeds_parse() {
        assert_eq!("max".parse::<Speed>().unwrap(), Speed::Max);
        assert_eq!("MAX".parse::<Speed>().unwrap(), Speed::Max);
        assert_eq!("1".parse::<Speed>().unwrap(), Speed::Factor(1.0));
        assert_eq!("10x".parse::<Speed>().unwrap(), Speed::Factor(10.0));
        assert_eq!("2.5".parse::<Speed>().unwrap(), Speed::Factor(2.5));
        for bad in ["0", "-1", "fast", "nan", "inf", ""] {
            assert!(bad.parse::<Speed>().is_err(), "{bad:?}");
        }
    }

    #[test]
    fn resume_points_parse_and_print() {
        let r: ResumePoint = "2:417".parse().unwrap();
        assert_eq!(
            r,
            ResumePoint {
                pass: 2,
                frame: 417
            }
        );
        assert_eq!(r.to_string(), "2:417");
        for bad in ["417", "a:1", "1:", ":1", "-1:3"] {
            assert!(bad.parse::<ResumePoint>().is_err(), "{bad:?}");
        }
    }
}
