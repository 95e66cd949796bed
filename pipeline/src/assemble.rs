//! `kigan assemble`: turns the live frame stream into observation windows. It runs the
//! very [`Assembler`] that training and evaluation use (live mode: no future, a window
//! is emitted at its anchor), so that the windows the model sees live are exactly the
//! windows it was trained and scored on.
//!
//! Each [`Frame`] is checked ([`Frame::validate`]: layout version, agent capacity, phase
//! and class codes, finite numbers) before it is read, converted to a [`FrameData`] and
//! pushed; a frame that fails, or that the assembler refuses (out of order, an agent
//! twice), is counted by reason, logged once per reason ([`crate::reject`]) and
//! skipped. Every window part the assembler emits
//! is written straight into a loaned [`Window`] and published. A change of the
//! `recording` id (a new `--loop` pass) restarts the assembler, since frame numbers
//! start over. The end of stream is forwarded after the stage report.
//!
//! Under resending delivery ([`AssembleConfig::resend`]: a lossless run whose infer
//! stage may be restarted) every window is also kept in [`Unanswered`] until metrics
//! acknowledges it on `<prefix>/acks`; when a new infer process announces itself on
//! `<prefix>/ready`, assemble sends it every window not yet acknowledged, end of stream
//! included, and it exits only once all of them are.
//!
//! With credits ([`AssembleConfig::credits`]: at most N windows out that metrics has not
//! acknowledged) the same acknowledgements are flow control alone: assemble waits before
//! it publishes more, so that every queue between it and metrics holds at most N
//! windows or predictions. That is what keeps a lossless run lossless across a tunnel,
//! whose far side drops what arrives beyond its inbox (64 samples a service) instead of
//! holding the publisher back.

use std::cell::{Cell, RefCell};
use std::time::{Duration, Instant};

use kigan_data::AgentClass;
use kigan_data::window::{
    AgentState, Assembler, FrameData, MAX_AGENTS, SceneWindow, WindowConfig, WindowError,
};
use kigan_wire::msg::{
    Ack, Frame, LAYOUT_VERSION, MAX_OBS, MsgError, Window, WindowAgentRecord, now_ns,
};

use iceoryx2::prelude::CallbackProgression;

use crate::ipc::{
    self, ACKS, Delivery, Ending, FRAMES, Inlet, IpcError, LINGER, Names, Outlet, ReadyListener,
    STATS, Stage, StageReport, WINDOWS, Wake,
};
use crate::reject::{Reason, Rejecter};
use crate::resend::{self, Unanswered};

/// Settings of the assemble stage.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AssembleConfig {
    /// Observed frames per window (at most [`MAX_OBS`]).
    pub obs_len: usize,
    /// Emit windows at anchors `t % stride == 0`.
    pub stride: u32,
    pub prefix: String,
    pub delivery: Delivery,
    /// Keep every window until metrics acknowledges it, and send the unacknowledged
    /// ones again to a restarted infer (lossless delivery only; metrics must
    /// acknowledge, `MetricsConfig::acks`).
    #[serde(default)]
    pub resend: bool,
    /// At most this many windows out that metrics has not acknowledged (lossless
    /// delivery only; metrics must acknowledge). Under resending delivery the bound of
    /// the windows kept (default [`resend::DEFAULT_CAPACITY`]); without it, flow control
    /// alone.
    #[serde(default)]
    pub credits: Option<usize>,
}

impl Default for AssembleConfig {
    fn default() -> Self {
        AssembleConfig {
            obs_len: 12,
            stride: 1,
            prefix: ipc::default_prefix(),
            delivery: Delivery::Lossy,
            resend: false,
            credits: None,
        }
    }
}

/// Why assemble failed.
#[derive(Debug, thiserror::Error)]
pub enum AssembleError {
    #[error("assemble: --obs {0} is out of range (2..={MAX_OBS})")]
    ObsLen(usize),
    #[error("assemble: resending needs lossless delivery (--lossless)")]
    ResendLossy,
    #[error("assemble: credits need lossless delivery (--lossless)")]
    CreditsLossy,
    #[error("assemble: --credits must be at least 1")]
    NoCredits,
    #[error("assemble: {0}")]
    Config(#[from] WindowError),
    #[error("assemble: {0}")]
    Ipc(#[from] IpcError),
}

/// What assemble did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct AssembleSummary {
    pub frames_received: u64,
    pub frames_dropped: u64,
    pub frames_rejected: u64,
    pub windows_published: u64,
    pub scene_windows: u64,
    pub agent_windows: u64,
    #[serde(skip)]
    pub ending: Option<Ending>,
}

/// The assemble stage with its ports open.
#[derive(Debug)]
pub struct Assemble {
    cfg: AssembleConfig,
    wcfg: WindowConfig,
    node: iceoryx2::prelude::Node<ipc::Ipc>,
    frames: Inlet<Frame>,
    windows: Outlet<Window>,
    stats: Outlet<StageReport>,
    acked: Option<Acked>,
}

/// Assemble's side of acknowledged delivery: resending, or credits alone.
#[derive(Debug)]
struct Acked {
    acks: Inlet<Ack>,
    /// Resending: announcements of stages on `<prefix>/ready` (a new infer process is
    /// one). None under credits alone.
    ready: Option<ReadyListener>,
    // Behind cells: the waitset borrows the listeners above for the whole run.
    unanswered: RefCell<Unanswered<Window>>,
    /// Acknowledgements with another layout version (logged once).
    bad_acks: Cell<u64>,
    /// Whether a wait for acknowledgements was reported as stalled (once a run).
    stall_warned: Cell<bool>,
}

/// How long assemble waits at its bound before it says that no acknowledgement comes.
const STALL_WARNING: Duration = Duration::from_secs(10);

impl Acked {
    /// Says once, after [`STALL_WARNING`] at the bound since `since`, that nothing is
    /// acknowledged: the usual cause is a metrics stage that does not acknowledge.
    fn warn_if_stalled(&self, since: Instant) {
        if self.stall_warned.get() || since.elapsed() < STALL_WARNING {
            return;
        }
        self.stall_warned.set(true);
        tracing::warn!(
            service = self.acks.name(),
            waiting_s = since.elapsed().as_secs(),
            unanswered = self.unanswered.borrow().len(),
            "assemble: every credit is spent and no acknowledgement came; is metrics \
             acknowledging (kigan metrics --acks or --resend; kigan host fleet --lossless)?"
        );
    }

    /// Gives `w` the sequence number it is about to be sent with and keeps it (a copy
    /// under resending, its sequence number alone under credits).
    fn keep(&self, windows: &Outlet<Window>, w: &mut Window) {
        w.header.seq = windows.next_seq();
        self.unanswered.borrow_mut().keep(w);
    }

    /// Takes the acknowledgements received, and sends every unacknowledged window again
    /// if a new infer process announced itself. Returns the windows sent again.
    fn serve(&self, windows: &Outlet<Window>) -> Result<u64, IpcError> {
        self.acks.clear_wakeups()?;
        let mut unanswered = self.unanswered.borrow_mut();
        let mut below = unanswered.answered_below();
        while let Some(s) = self.acks.receive()? {
            let a = s.payload();
            if let Err(e) = a.check() {
                if self.bad_acks.get() == 0 {
                    tracing::warn!(service = self.acks.name(), error = %e, "assemble: acknowledgement ignored");
                }
                self.bad_acks.set(self.bad_acks.get() + 1);
                continue;
            }
            below = below.max(a.answered_below);
        }
        unanswered.acknowledge(below);
        let Some(ready) = &self.ready else {
            return Ok(0);
        };
        if !ready.take()?.contains(&Stage::Infer) || unanswered.is_empty() {
            return Ok(0);
        }
        // The new process has subscribed; make sure it has attached before the burst.
        windows.connect(ipc::CONNECT_TIMEOUT)?;
        let mut n = 0;
        for w in unanswered.iter() {
            windows.resend(w)?;
            n += 1;
        }
        tracing::info!(
            windows = n,
            first_seq = unanswered.iter().next().map(|w| w.header.seq),
            "assemble: a new infer process joined; sent it every window not yet answered"
        );
        Ok(n)
    }
}

/// Converts a frame payload to the assembler's input (reusing `out`'s buffer) after
/// [`Frame::validate`].
pub fn frame_data(frame: &Frame, out: &mut FrameData) -> Result<(), MsgError> {
    let agents = frame.validate()?;
    out.frame = frame.header.frame;
    out.timestamp_ms = frame.header.timestamp_ms;
    out.phase = frame.phase;
    out.agents.clear();
    for (slot, a) in agents.iter().enumerate() {
        let class = AgentClass::from_code(a.class).ok_or(MsgError::Class {
            slot,
            id: a.id,
            code: a.class,
        })?;
        out.agents.push(AgentState {
            id: a.id,
            class,
            x: a.x,
            y: a.y,
            vx: a.vx,
            vy: a.vy,
            ax: a.ax,
            ay: a.ay,
            length: a.length,
            width: a.width,
        });
    }
    Ok(())
}

/// Writes a scene window into a (zeroed) window payload.
pub fn fill_window(w: &mut Window, sw: &SceneWindow, recording: u32, replay_ns: u64) {
    let seq = w.header.seq;
    w.header = kigan_wire::msg::Header::new(
        recording,
        seq,
        sw.frame,
        sw.agents.len().min(MAX_AGENTS) as u32,
        sw.timestamp_ms,
    );
    w.stamps.replay_ns = replay_ns;
    let obs = sw.phases.len().min(MAX_OBS);
    w.obs_len = obs as u16;
    w.part = sw.part;
    w.parts = sw.parts;
    w.end_of_stream = 0;
    w.phases[..obs].copy_from_slice(&sw.phases[..obs]);
    for (slot, a) in w.agents.iter_mut().zip(&sw.agents) {
        *slot = WindowAgentRecord {
            id: a.id,
            class: a.class.code(),
            _pad: [0; 3],
            length: a.length,
            width: a.width,
            obs: [[0.0; 6]; MAX_OBS],
        };
        for (dst, src) in slot.obs.iter_mut().zip(a.obs.iter().take(obs)) {
            *dst = *src;
        }
    }
}

/// Waits for the next wake-up (an acknowledgement, a new infer, frames, a stop; at most
/// a quarter of [`STALL_WARNING`]) and serves the acknowledgements and resends; frames
/// that arrive meanwhile stay queued.
fn wait_for_acks(
    ws: &iceoryx2::prelude::WaitSet<ipc::Ipc>,
    r: &Acked,
    windows: &Outlet<Window>,
    frames: &Inlet<Frame>,
) -> Result<u64, IpcError> {
    let check = Some(STALL_WARNING / 4);
    if let Wake::Stop(s) = ipc::wait_once(ws, check, |_| CallbackProgression::Continue)? {
        return Err(IpcError::Stopped(s, windows.name().to_string()));
    }
    // Consumed so that the wait blocks again; the frames themselves are read later.
    frames.clear_wakeups()?;
    r.serve(windows)
}

/// Serves acknowledgements and resends until every kept window is answered; returns
/// the stop signal if a stop came first.
fn drain_unanswered(
    ws: &iceoryx2::prelude::WaitSet<ipc::Ipc>,
    r: &Acked,
    windows: &Outlet<Window>,
    frames: &Inlet<Frame>,
    report: &mut StageReport,
) -> Result<Option<i32>, IpcError> {
    if let Some(s) = ipc::stop::requested() {
        return Ok(Some(s));
    }
    report.resent += r.serve(windows)?;
    let since = Instant::now();
    while !r.unanswered.borrow().is_empty() {
        match wait_for_acks(ws, r, windows, frames) {
            Ok(n) => report.resent += n,
            Err(IpcError::Stopped(s, _)) => return Ok(Some(s)),
            Err(e) => return Err(e),
        }
        r.warn_if_stalled(since);
    }
    Ok(None)
}

impl Assemble {
    /// Opens the frames subscriber and the windows and stats publishers, then announces
    /// readiness.
    pub fn new(cfg: AssembleConfig) -> Result<Assemble, AssembleError> {
        if cfg.obs_len < 2 || cfg.obs_len > MAX_OBS {
            return Err(AssembleError::ObsLen(cfg.obs_len));
        }
        if cfg.resend && cfg.delivery != Delivery::Lossless {
            return Err(AssembleError::ResendLossy);
        }
        if cfg.credits.is_some() && cfg.delivery != Delivery::Lossless {
            return Err(AssembleError::CreditsLossy);
        }
        if cfg.credits == Some(0) {
            return Err(AssembleError::NoCredits);
        }
        let wcfg = WindowConfig {
            obs_len: cfg.obs_len,
            pred_len: 0,
            stride: cfg.stride,
            max_agents: MAX_AGENTS,
            with_future: false,
        };
        Assembler::new(wcfg)?;
        ipc::stop::install().map_err(IpcError::from)?;
        let names = Names::new(&cfg.prefix);
        let node = ipc::node("kigan-assemble")?;
        let frames = Inlet::<Frame>::open(&node, &names, &FRAMES)?;
        let windows = Outlet::<Window>::open(&node, &names, &WINDOWS, cfg.delivery)?;
        let stats = Outlet::<StageReport>::open(&node, &names, &STATS, Delivery::Lossless)?;
        let acked = if cfg.resend || cfg.credits.is_some() {
            let ready = if cfg.resend {
                Some(ReadyListener::open(&node, &names)?)
            } else {
                None
            };
            Some(Acked {
                acks: Inlet::<Ack>::open(&node, &names, &ACKS)?,
                ready,
                // Copies only where they may be sent again.
                unanswered: RefCell::new(if cfg.resend {
                    Unanswered::new(cfg.credits.unwrap_or(resend::DEFAULT_CAPACITY))
                } else {
                    Unanswered::counting(cfg.credits.unwrap_or(resend::DEFAULT_CAPACITY))
                }),
                bad_acks: Cell::new(0),
                stall_warned: Cell::new(false),
            })
        } else {
            None
        };
        windows.connect(ipc::CONNECT_TIMEOUT)?;
        stats.connect(ipc::CONNECT_TIMEOUT)?;
        ipc::announce_ready(&node, &names, Stage::Assemble)?;
        Ok(Assemble {
            cfg,
            wcfg,
            node,
            frames,
            windows,
            stats,
            acked,
        })
    }

    /// Runs until the end of stream (or a stop request).
    pub fn run(mut self) -> Result<AssembleSummary, AssembleError> {
        let mut report = StageReport::new(Stage::Assemble);
        let ws = ipc::waitset()?;
        let stop_waker = ipc::stop::waker().map_err(IpcError::from)?;
        let _g1 = ws
            .attach_notification(self.frames.listener())
            .map_err(|e| IpcError::WaitSet(e.into()))?;
        let _g2 = ws
            .attach_notification(&stop_waker)
            .map_err(|e| IpcError::WaitSet(e.into()))?;
        let mut _g3 = Vec::new();
        if let Some(r) = &self.acked {
            let ready = r.ready.as_ref().map(|l| l.listener());
            for l in std::iter::once(r.acks.listener()).chain(ready) {
                _g3.push(
                    ws.attach_notification(l)
                        .map_err(|e| IpcError::WaitSet(e.into()))?,
                );
            }
        }
        let mut assembler = Assembler::new(self.wcfg)?;
        let mut recording: Option<u32> = None;
        let mut fd = FrameData::default();
        let mut out: Vec<SceneWindow> = Vec::new();
        let mut eos = false;
        let mut stopped = None;
        let mut rejecter = Rejecter::new("assemble", "frame");
        tracing::info!(
            input = self.frames.name(),
            output = self.windows.name(),
            obs = self.cfg.obs_len,
            stride = self.cfg.stride,
            "assemble starting"
        );
        'outer: while !eos {
            if let Wake::Stop(s) = ipc::wait_once(&ws, None, |_| CallbackProgression::Continue)? {
                stopped = Some(s);
                break;
            }
            self.frames.clear_wakeups()?;
            self.stats.drop_stale_connections();
            if let Some(r) = &self.acked {
                match r.serve(&self.windows) {
                    Ok(n) => report.resent += n,
                    Err(IpcError::Stopped(s, _)) => {
                        stopped = Some(s);
                        break;
                    }
                    Err(e) => return Err(e.into()),
                }
            }
            while let Some(sample) = self.frames.receive()? {
                let frame = sample.payload();
                if frame.end_of_stream != 0 {
                    eos = true;
                    break;
                }
                report.received += 1;
                if let Err(e) = frame_data(frame, &mut fd) {
                    rejecter.reject(
                        &mut report,
                        e.reason(),
                        1,
                        self.frames.name(),
                        &frame.header,
                        &e,
                    );
                    continue;
                }
                if recording != Some(frame.header.recording) {
                    if recording.is_some() {
                        tracing::info!(
                            recording = frame.header.recording,
                            "new recording id: restarting the assembler"
                        );
                    }
                    recording = Some(frame.header.recording);
                    assembler = Assembler::new(self.wcfg)?;
                }
                let replay_ns = frame.stamps.replay_ns;
                let rec = frame.header.recording;
                let header = frame.header;
                drop(sample);
                out.clear();
                if let Err(e) = assembler.push(&fd, &mut out) {
                    let reason = match &e {
                        WindowError::OutOfOrder { .. } => Reason::OutOfOrder,
                        WindowError::DuplicateAgent { .. } => Reason::DuplicateAgent,
                        WindowError::NonFinite { .. } => Reason::NonFinite,
                        WindowError::Config(_) => return Err(e.into()),
                    };
                    rejecter.reject(&mut report, reason, 1, self.frames.name(), &header, &e);
                    continue;
                }
                for sw in &out {
                    if let Some(r) = &self.acked {
                        // Backpressure: no more windows out than can be sent again, or
                        // than the credits allow.
                        let since = Instant::now();
                        while r.unanswered.borrow().is_full() {
                            match wait_for_acks(&ws, r, &self.windows, &self.frames) {
                                Ok(n) => report.resent += n,
                                Err(IpcError::Stopped(s, _)) => {
                                    stopped = Some(s);
                                    break 'outer;
                                }
                                Err(e) => return Err(e.into()),
                            }
                            r.warn_if_stalled(since);
                        }
                    }
                    let mut w = self.windows.loan()?;
                    fill_window(w.payload_mut(), sw, rec, replay_ns);
                    w.payload_mut().stamps.assemble_ns = now_ns();
                    if let Some(r) = &self.acked {
                        r.keep(&self.windows, w.payload_mut());
                    }
                    match self.windows.send(w) {
                        Ok(_) => report.published += 1,
                        Err(IpcError::Stopped(s, _)) => {
                            stopped = Some(s);
                            break 'outer;
                        }
                        Err(e) => return Err(e.into()),
                    }
                }
            }
        }
        self.frames.finish()?;
        if let Some(r) = &self.acked
            && stopped.is_none()
        {
            // The end of stream goes out only once every window is answered, so that it
            // can never overtake one sent again to a restarted infer (which would then
            // stop before answering it).
            let w = drain_unanswered(&ws, r, &self.windows, &self.frames, &mut report);
            stopped = stopped.or(w?);
        }
        let st = assembler.stats();
        report.dropped = self.frames.dropped();
        report.joined_after = self.frames.joined_after();
        report.discarded = self.windows.discarded();
        report.groups = st.windows;
        report.agents = st.agent_windows;
        report.extra = st.overflow_windows;
        report.complete = u32::from(eos);
        report.ended_ns = now_ns();
        if let Err(e) = self.stats.send_value(&report) {
            tracing::warn!(error = %e, "assemble: cannot publish the stage report");
        }
        let mut w = self.windows.loan()?;
        {
            let p = w.payload_mut();
            p.header.layout_version = LAYOUT_VERSION;
            p.header.recording = recording.unwrap_or(0);
            p.end_of_stream = 1;
            p.stamps.assemble_ns = now_ns();
            if let Some(r) = &self.acked
                && stopped.is_none()
            {
                r.keep(&self.windows, p);
            }
        }
        match self.windows.send(w) {
            Ok(_) => {}
            Err(e) if stopped.is_some() => {
                tracing::debug!(error = %e, "assemble: end of stream not delivered after stop")
            }
            Err(e) => return Err(e.into()),
        }
        if let Some(r) = &self.acked
            && stopped.is_none()
        {
            // The end of stream too must be answered before the data segment may go:
            // a restarted infer may still need it.
            let w = drain_unanswered(&ws, r, &self.windows, &self.frames, &mut report);
            stopped = stopped.or(w?);
            r.acks.finish()?;
        }
        if stopped.is_none() {
            self.windows.finish(&self.node, LINGER)?;
            self.stats.finish(&self.node, LINGER)?;
        }
        let summary = AssembleSummary {
            frames_received: report.received,
            frames_dropped: report.dropped,
            frames_rejected: report.rejected,
            windows_published: report.published,
            scene_windows: st.windows,
            agent_windows: st.agent_windows,
            ending: Some(match stopped {
                None if eos => Ending::Complete,
                None => Ending::Stopped(0),
                Some(s) => Ending::Stopped(s),
            }),
        };
        tracing::info!(?summary, "assemble done");
        Ok(summary)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Refused before any port is opened.
    fn refused(cfg: AssembleConfig) -> AssembleError {
        Assemble::new(cfg).expect_err("refused")
    }

    #[test]
    fn credits_and_resending_need_lossless_delivery_and_a_credit() {
        let lossy = AssembleConfig {
            credits: Some(8),
            ..AssembleConfig::default()
        };
        assert!(matches!(refused(lossy), AssembleError::CreditsLossy));
        let none = AssembleConfig {
            credits: Some(0),
            delivery: Delivery::Lossless,
            ..AssembleConfig::default()
        };
        assert!(matches!(refused(none), AssembleError::NoCredits));
        let resend = AssembleConfig {
            resend: true,
            ..AssembleConfig::default()
        };
        assert!(matches!(refused(resend), AssembleError::ResendLossy));
    }
}
