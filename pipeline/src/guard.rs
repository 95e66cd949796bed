//! `kigan guard`: an edge box's stand-in for an infer stage on another host.
//!
//! Why it exists: when inference runs on a GPU host across the network, the link or
//! that host can go away, and an intersection must not go without forecasts meanwhile.
//! The edge's windows go to the remote infer stage (through the tunnel) as before; its
//! forecasts come back on `<prefix>/forecasts` (`kigan infer --forecasts`), and the
//! guard passes each one on as the run's prediction on `<prefix>/predictions`. A window
//! whose forecast has not come back within the deadline is answered here with constant
//! velocity (model version 0) and counted. After a few such misses in a row the remote
//! side counts as gone and every window is answered with CV at once, without waiting;
//! the first forecast that comes back, even a late one, switches the guard back to
//! waiting for forecasts. Nothing upstream waits on any of this: replay and assemble
//! never see the remote side.
//!
//! The decisions are the pure [`Arbiter`]; [`Guard`] is the thin stage around it (ports,
//! waits, copies). The guard is the one publisher of the run's predictions, so every
//! window is answered once: a forecast that arrives after CV answered its window is
//! dropped and counted as late.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use iceoryx2::prelude::CallbackProgression;
use kigan_data::dataset::SIND_DT_S;
use kigan_wire::msg::{
    Header, LAYOUT_VERSION, MAX_K, MAX_PRED, Prediction, Stamps, Window, now_ns,
};

use crate::infer::{ConstantVelocity, check_window};
use crate::ipc::{
    self, Delivery, Ending, FORECASTS, Inlet, IpcError, LINGER, Names, Outlet, PREDICTIONS, STATS,
    Stage, StageReport, WINDOWS, Wake,
};
use crate::reject::Rejecter;

/// Settings of the guard stage.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct GuardConfig {
    pub prefix: String,
    /// Samples per agent of the CV answers (all K the same).
    pub k: usize,
    /// Predicted frames of the CV answers.
    pub pred_len: usize,
    /// Seconds per data frame.
    pub dt_s: f64,
    /// How long a window waits for its remote forecast before CV answers it.
    pub deadline: Duration,
    /// Missed deadlines in a row after which the remote side counts as gone: windows
    /// are answered with CV at once until a forecast comes back.
    pub misses_to_fall_back: u32,
    pub delivery: Delivery,
}

impl Default for GuardConfig {
    fn default() -> Self {
        GuardConfig {
            prefix: ipc::default_prefix(),
            k: 20,
            pred_len: 12,
            dt_s: SIND_DT_S,
            deadline: Duration::from_millis(250),
            misses_to_fall_back: 3,
            delivery: Delivery::Lossy,
        }
    }
}

/// A window waiting for its forecast: its key, when it stops waiting, and what CV
/// needs to answer it.
#[derive(Debug, Clone, PartialEq)]
pub struct Pending<T> {
    /// `(recording, window sequence number, part)`: what a forecast names.
    pub key: (u32, u64, u16),
    pub deadline: Instant,
    pub data: T,
}

/// What the guard has done, counted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct GuardCounts {
    /// Forecasts passed on as predictions.
    pub forwarded: u64,
    /// Windows answered with constant velocity here.
    pub fallbacks: u64,
    /// Forecasts that came after CV had answered their window (dropped).
    pub late: u64,
    /// Times the remote side was taken for gone (answering with CV at once).
    pub outages: u64,
    /// Times forecasts came back after that.
    pub recoveries: u64,
}

/// The guard's decisions, without ports: which window waits, which is answered with
/// CV and when, which forecast is passed on.
#[derive(Debug)]
pub struct Arbiter<T> {
    deadline: Duration,
    misses_to_fall_back: u32,
    /// In arrival order, so deadlines are in order too.
    pending: VecDeque<Pending<T>>,
    /// Whether forecasts are expected (false: the remote side counts as gone).
    remote: bool,
    misses: u32,
    pub counts: GuardCounts,
}

impl<T> Arbiter<T> {
    pub fn new(deadline: Duration, misses_to_fall_back: u32) -> Arbiter<T> {
        Arbiter {
            deadline,
            misses_to_fall_back: misses_to_fall_back.max(1),
            pending: VecDeque::new(),
            remote: true,
            misses: 0,
            counts: GuardCounts::default(),
        }
    }

    /// Whether forecasts are expected now.
    pub fn remote(&self) -> bool {
        self.remote
    }

    /// Windows waiting.
    pub fn waiting(&self) -> usize {
        self.pending.len()
    }

    /// A window arrived at `now`. Returns it back when it is to be answered with CV at
    /// once (the remote side counts as gone); otherwise it waits.
    pub fn window(&mut self, key: (u32, u64, u16), data: T, now: Instant) -> Option<Pending<T>> {
        let p = Pending {
            key,
            deadline: now + self.deadline,
            data,
        };
        if self.remote {
            self.pending.push_back(p);
            None
        } else {
            self.counts.fallbacks += 1;
            Some(p)
        }
    }

    /// A forecast for `key` arrived. Returns its waiting window (pass the forecast
    /// on), or `None`: it is late, CV answered that window already (drop it). Either
    /// way the remote side is back.
    pub fn forecast(&mut self, key: (u32, u64, u16)) -> Option<Pending<T>> {
        self.misses = 0;
        if !self.remote {
            self.remote = true;
            self.counts.recoveries += 1;
        }
        match self.pending.iter().position(|p| p.key == key) {
            Some(i) => {
                self.counts.forwarded += 1;
                self.pending.remove(i)
            }
            None => {
                self.counts.late += 1;
                None
            }
        }
    }

    /// The windows whose deadline has passed at `now`, to be answered with CV.
    pub fn expired(&mut self, now: Instant) -> Vec<Pending<T>> {
        let mut out = Vec::new();
        while self.pending.front().is_some_and(|p| p.deadline <= now) {
            out.push(self.pending.pop_front().expect("checked"));
            self.counts.fallbacks += 1;
            self.misses += 1;
            if self.remote && self.misses >= self.misses_to_fall_back {
                self.remote = false;
                self.counts.outages += 1;
            }
        }
        if !self.remote {
            // Gone: what still waits is answered now, not at its deadline.
            self.counts.fallbacks += self.pending.len() as u64;
            out.extend(self.pending.drain(..));
        }
        out
    }

    /// When the first waiting window's deadline passes.
    pub fn next_deadline(&self) -> Option<Instant> {
        self.pending.front().map(|p| p.deadline)
    }
}

/// What CV needs of a window: its header, stamps and parts, and each agent's id, class
/// and last observed state.
#[derive(Debug, Clone)]
struct Held {
    header: Header,
    stamps: Stamps,
    part: u16,
    parts: u16,
    agents: Vec<(u32, u8, [f32; 6])>,
}

impl Held {
    fn of(w: &Window) -> Held {
        let obs = w.obs_len as usize;
        let agents = w
            .agents()
            .map(|a| {
                a.iter()
                    .map(|r| (r.id, r.class, r.obs[obs.saturating_sub(1)]))
                    .collect()
            })
            .unwrap_or_default();
        Held {
            header: w.header,
            stamps: w.stamps,
            part: w.part,
            parts: w.parts.max(1),
            agents,
        }
    }
}

/// Why the guard failed.
#[derive(Debug, thiserror::Error)]
pub enum GuardError {
    #[error("guard: --k {0} is out of range (1..={MAX_K})")]
    K(usize),
    #[error("guard: --pred {0} is out of range (1..={MAX_PRED})")]
    PredLen(usize),
    #[error("guard: --dt-s {0} must be positive")]
    Dt(f64),
    #[error("guard: {0}")]
    Ipc(#[from] IpcError),
}

/// What the guard did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct GuardSummary {
    pub windows_received: u64,
    pub windows_rejected: u64,
    pub predictions_published: u64,
    #[serde(flatten)]
    pub counts: GuardCounts,
    /// Forecasts that did not read (bad values, no window of this run).
    pub forecasts_rejected: u64,
    #[serde(skip)]
    pub ending: Option<Ending>,
}

/// The guard stage with its ports open.
pub struct Guard {
    cfg: GuardConfig,
    node: iceoryx2::prelude::Node<ipc::Ipc>,
    windows: Inlet<Window>,
    forecasts: Inlet<Prediction>,
    predictions: Outlet<Prediction>,
    stats: Outlet<StageReport>,
}

impl std::fmt::Debug for Guard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Guard").field("cfg", &self.cfg).finish()
    }
}

impl Guard {
    /// Validates the settings, opens the ports and announces readiness.
    pub fn new(cfg: GuardConfig) -> Result<Guard, GuardError> {
        if cfg.k == 0 || cfg.k > MAX_K {
            return Err(GuardError::K(cfg.k));
        }
        if cfg.pred_len == 0 || cfg.pred_len > MAX_PRED {
            return Err(GuardError::PredLen(cfg.pred_len));
        }
        if !(cfg.dt_s.is_finite() && cfg.dt_s > 0.0) {
            return Err(GuardError::Dt(cfg.dt_s));
        }
        ipc::stop::install().map_err(IpcError::from)?;
        let names = Names::new(&cfg.prefix);
        let node = ipc::node("kigan-guard")?;
        let windows = Inlet::<Window>::open(&node, &names, &WINDOWS)?;
        let forecasts = Inlet::<Prediction>::open(&node, &names, &FORECASTS)?;
        let predictions = Outlet::<Prediction>::open(&node, &names, &PREDICTIONS, cfg.delivery)?;
        let stats = Outlet::<StageReport>::open(&node, &names, &STATS, Delivery::Lossless)?;
        predictions.connect(ipc::CONNECT_TIMEOUT)?;
        stats.connect(ipc::CONNECT_TIMEOUT)?;
        ipc::announce_ready(&node, &names, Stage::Guard)?;
        Ok(Guard {
            cfg,
            node,
            windows,
            forecasts,
            predictions,
            stats,
        })
    }

    /// Runs until the windows' end of stream has come and every window is answered (or
    /// a stop request).
    pub fn run(mut self) -> Result<GuardSummary, GuardError> {
        let mut report = StageReport::new(Stage::Guard);
        let mut arbiter: Arbiter<Held> =
            Arbiter::new(self.cfg.deadline, self.cfg.misses_to_fall_back);
        let mut window_rejects = Rejecter::new("guard", "window");
        let mut forecast_rejects = Rejecter::new("guard", "forecast");
        let mut forecasts_rejected = 0;
        let ws = ipc::waitset()?;
        let stop_waker = ipc::stop::waker().map_err(IpcError::from)?;
        let _g1 = ws
            .attach_notification(self.windows.listener())
            .map_err(|e| IpcError::WaitSet(e.into()))?;
        let _g2 = ws
            .attach_notification(self.forecasts.listener())
            .map_err(|e| IpcError::WaitSet(e.into()))?;
        let _g3 = ws
            .attach_notification(&stop_waker)
            .map_err(|e| IpcError::WaitSet(e.into()))?;
        tracing::info!(
            windows = self.windows.name(),
            forecasts = self.forecasts.name(),
            output = self.predictions.name(),
            deadline_ms = self.cfg.deadline.as_secs_f64() * 1e3,
            "guard starting"
        );
        let mut eos: Option<(u32, u64)> = None;
        let mut stopped = None;
        'outer: while eos.is_none() || arbiter.waiting() > 0 {
            let timeout = arbiter
                .next_deadline()
                .map(|d| d.saturating_duration_since(Instant::now()));
            if let Wake::Stop(s) = ipc::wait_once(&ws, timeout, |_| CallbackProgression::Continue)?
            {
                stopped = Some(s);
                break;
            }
            self.windows.clear_wakeups()?;
            self.forecasts.clear_wakeups()?;
            self.stats.drop_stale_connections();
            let mut woke = false;
            // Forecasts first: a window whose forecast is here is not answered with CV.
            while let Some(sample) = self.forecasts.receive()? {
                let f = sample.payload();
                if ipc::Sequenced::is_eos(f) {
                    tracing::info!("guard: the remote infer stage ended its stream");
                    continue;
                }
                if let Err(e) = f.validate() {
                    forecasts_rejected += 1;
                    forecast_rejects.reject(
                        &mut report,
                        e.reason(),
                        1,
                        self.forecasts.name(),
                        &f.header,
                        &e,
                    );
                    continue;
                }
                let was_remote = arbiter.remote();
                let key = (f.header.recording, f.window_seq, f.part);
                if let Some(p) = arbiter.forecast(key) {
                    if let Some(s) = stop_of(forward(&mut self.predictions, f, &p.data))? {
                        stopped = Some(s);
                        break 'outer;
                    }
                    report.published += 1;
                    woke = true;
                }
                if !was_remote {
                    tracing::info!(
                        prefix = self.cfg.prefix,
                        "guard: forecasts are coming back; windows wait for them again"
                    );
                }
            }
            while eos.is_none() {
                let Some(sample) = self.windows.receive()? else {
                    break;
                };
                let w = sample.payload();
                if w.end_of_stream != 0 {
                    eos = Some((w.header.recording, w.header.seq));
                    break;
                }
                report.received += 1;
                if let Err(e) = check_window(w, None) {
                    window_rejects.reject(
                        &mut report,
                        e.reason(),
                        1,
                        self.windows.name(),
                        &w.header,
                        &e,
                    );
                    continue;
                }
                let key = (w.header.recording, w.header.seq, w.part);
                if let Some(p) = arbiter.window(key, Held::of(w), Instant::now()) {
                    if let Some(s) = stop_of(answer_cv(&mut self.predictions, &self.cfg, &p.data))?
                    {
                        stopped = Some(s);
                        break 'outer;
                    }
                    report.published += 1;
                    woke = true;
                }
            }
            let was_remote = arbiter.remote();
            for p in arbiter.expired(Instant::now()) {
                if let Some(s) = stop_of(answer_cv(&mut self.predictions, &self.cfg, &p.data))? {
                    stopped = Some(s);
                    break 'outer;
                }
                report.published += 1;
                woke = true;
            }
            if was_remote && !arbiter.remote() {
                tracing::warn!(
                    prefix = self.cfg.prefix,
                    misses = self.cfg.misses_to_fall_back,
                    "guard: no forecasts come back; answering every window with constant velocity until they do"
                );
            }
            if woke {
                self.predictions.wake()?;
            }
        }
        let c = arbiter.counts;
        report.groups = c.forwarded;
        report.extra = c.fallbacks;
        report.superseded = c.late;
        report.reloads = c.outages;
        report.reload_skipped = c.recoveries;
        report.dropped = self.windows.dropped();
        report.joined_after = self.windows.joined_after();
        report.discarded = self.predictions.discarded();
        report.complete = u32::from(eos.is_some());
        report.ended_ns = now_ns();
        self.windows.finish()?;
        self.forecasts.finish()?;
        if let Err(e) = self.stats.send_value(&report) {
            tracing::warn!(error = %e, "guard: cannot publish the stage report");
        }
        ipc::send_prediction_eos(&mut self.predictions, eos, 0, stopped.is_some(), "guard")?;
        if stopped.is_none() {
            self.predictions.finish(&self.node, LINGER)?;
            self.stats.finish(&self.node, LINGER)?;
        }
        let summary = GuardSummary {
            windows_received: report.received,
            windows_rejected: report.rejected - forecasts_rejected,
            predictions_published: report.published,
            counts: c,
            forecasts_rejected,
            ending: Some(match stopped {
                None if eos.is_some() => Ending::Complete,
                None => Ending::Stopped(0),
                Some(s) => Ending::Stopped(s),
            }),
        };
        tracing::info!(?summary, "guard done");
        Ok(summary)
    }
}

/// `Ok(None)`: done; `Ok(Some(signal))`: a stop request came first; `Err`: failed.
fn stop_of(r: Result<(), IpcError>) -> Result<Option<i32>, IpcError> {
    match r {
        Ok(()) => Ok(None),
        Err(IpcError::Stopped(s, _)) => Ok(Some(s)),
        Err(e) => Err(e),
    }
}

/// Fills the part of `out` before the positions that every answer to `w` shares.
fn answer_header(out: &mut Prediction, w: &Held) {
    out.header = w.header;
    out.header.layout_version = LAYOUT_VERSION;
    out.window_seq = w.header.seq;
    out.part = w.part;
    out.parts = w.parts;
    for (i, (id, class, _)) in w.agents.iter().enumerate() {
        out.ids[i] = *id;
        out.classes[i] = *class;
    }
}

/// Answers `w` with constant velocity (model version 0), without waking metrics.
fn answer_cv(
    predictions: &mut Outlet<Prediction>,
    cfg: &GuardConfig,
    w: &Held,
) -> Result<(), IpcError> {
    let mut p = predictions.loan_prefix_zeroed(std::mem::offset_of!(Prediction, positions))?;
    let out = p.payload_mut();
    answer_header(out, w);
    out.stamps = w.stamps;
    out.stamps.infer_start_ns = now_ns();
    out.model_version = 0;
    out.k = cfg.k as u16;
    out.pred_len = cfg.pred_len as u16;
    for (a, (_, _, last)) in w.agents.iter().enumerate() {
        for t in 0..cfg.pred_len {
            let xy = ConstantVelocity::at(last, t, cfg.dt_s);
            for s in 0..cfg.k {
                out.positions[s][a][t] = xy;
            }
        }
    }
    out.stamps.infer_end_ns = now_ns();
    predictions.send_quiet(p)?;
    Ok(())
}

/// Passes the validated forecast `f` of `w` on, copying only the entries it declares
/// valid, without waking metrics.
fn forward(predictions: &mut Outlet<Prediction>, f: &Prediction, w: &Held) -> Result<(), IpcError> {
    let mut p = predictions.loan_prefix_zeroed(std::mem::offset_of!(Prediction, positions))?;
    let out = p.payload_mut();
    answer_header(out, w);
    let n = (f.header.agent_count as usize).min(w.agents.len());
    out.header.agent_count = n as u32;
    out.stamps = f.stamps;
    out.model_version = f.model_version;
    out.k = f.k;
    out.pred_len = f.pred_len;
    for s in 0..f.k as usize {
        out.positions[s][..n].copy_from_slice(&f.positions[s][..n]);
    }
    predictions.send_quiet(p)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: Duration = Duration::from_millis(1);

    #[test]
    fn a_forecast_in_time_is_passed_on_and_nothing_falls_back() {
        let t0 = Instant::now();
        let mut a = Arbiter::new(100 * MS, 3);
        assert!(a.window((1, 0, 0), "w0", t0).is_none());
        assert!(a.window((1, 1, 0), "w1", t0 + 10 * MS).is_none());
        assert_eq!(a.next_deadline(), Some(t0 + 100 * MS));
        // Out of order is fine: each forecast finds its window.
        assert_eq!(a.forecast((1, 1, 0)).unwrap().data, "w1");
        assert_eq!(a.forecast((1, 0, 0)).unwrap().data, "w0");
        assert!(a.expired(t0 + 500 * MS).is_empty());
        assert_eq!(a.counts.forwarded, 2);
        assert_eq!(a.counts.fallbacks, 0);
        assert!(a.remote());
    }

    #[test]
    fn a_missed_deadline_is_answered_with_cv_and_the_late_forecast_dropped() {
        let t0 = Instant::now();
        let mut a = Arbiter::new(100 * MS, 3);
        a.window((1, 0, 0), (), t0);
        a.window((1, 1, 0), (), t0 + 50 * MS);
        // At 120 ms only the first has expired.
        let gone = a.expired(t0 + 120 * MS);
        assert_eq!(gone.len(), 1);
        assert_eq!(gone[0].key, (1, 0, 0));
        assert_eq!(a.next_deadline(), Some(t0 + 150 * MS));
        assert!(a.forecast((1, 0, 0)).is_none(), "late: CV answered it");
        assert!(a.forecast((1, 1, 0)).is_some());
        assert_eq!(
            a.counts,
            GuardCounts {
                forwarded: 1,
                fallbacks: 1,
                late: 1,
                outages: 0,
                recoveries: 0
            }
        );
    }

    #[test]
    fn misses_in_a_row_fall_back_at_once_and_a_forecast_switches_back() {
        let t0 = Instant::now();
        let mut a = Arbiter::new(100 * MS, 2);
        a.window((1, 0, 0), (), t0);
        a.window((1, 1, 0), (), t0 + 10 * MS);
        a.window((1, 2, 0), (), t0 + 20 * MS);
        // Two misses: gone; the third waiting window is answered now, not at 120 ms.
        let gone = a.expired(t0 + 111 * MS);
        assert_eq!(gone.len(), 3);
        assert!(!a.remote());
        assert_eq!(a.counts.outages, 1);
        assert_eq!(a.next_deadline(), None);
        // While gone, windows are answered at once.
        assert!(a.window((1, 3, 0), (), t0 + 200 * MS).is_some());
        assert_eq!(a.waiting(), 0);
        // The remote side is back (its forecast of window 3 is late): windows wait again.
        assert!(a.forecast((1, 3, 0)).is_none());
        assert!(a.remote());
        assert_eq!(a.counts.recoveries, 1);
        assert!(a.window((1, 4, 0), (), t0 + 300 * MS).is_none());
        assert!(a.forecast((1, 4, 0)).is_some());
        assert_eq!(a.counts.fallbacks, 4);
        assert_eq!(a.counts.late, 1);
        assert_eq!(a.counts.forwarded, 1);
    }

    #[test]
    fn one_forecast_in_time_resets_the_misses() {
        let t0 = Instant::now();
        let mut a = Arbiter::new(100 * MS, 2);
        a.window((1, 0, 0), (), t0);
        assert_eq!(a.expired(t0 + 100 * MS).len(), 1);
        a.window((1, 1, 0), (), t0 + 100 * MS);
        assert!(a.forecast((1, 1, 0)).is_some());
        a.window((1, 2, 0), (), t0 + 200 * MS);
        assert_eq!(a.expired(t0 + 300 * MS).len(), 1);
        assert!(a.remote(), "one miss after a forecast is not two in a row");
    }

    #[test]
    fn parts_of_one_window_are_told_apart() {
        let t0 = Instant::now();
        let mut a = Arbiter::new(100 * MS, 3);
        a.window((1, 7, 0), 'a', t0);
        a.window((1, 7, 1), 'b', t0);
        assert_eq!(a.forecast((1, 7, 1)).unwrap().data, 'b');
        assert_eq!(a.forecast((2, 7, 0)), None, "another recording's window");
        assert_eq!(a.forecast((1, 7, 0)).unwrap().data, 'a');
    }

    #[test]
    fn a_cv_answer_extrapolates_each_agent_for_all_k() {
        let mut w: Box<Window> = bytemuck::zeroed_box();
        w.header = Header::new(3, 9, 40, 1, 4.0);
        w.obs_len = 2;
        w.parts = 1;
        w.agents[0].id = 11;
        w.agents[0].obs[1] = [1.0, 2.0, 10.0, -5.0, 0.0, 0.0];
        let held = Held::of(&w);
        assert_eq!(held.agents, vec![(11, 0, [1.0, 2.0, 10.0, -5.0, 0.0, 0.0])]);
        let mut p: Box<Prediction> = bytemuck::zeroed_box();
        answer_header(&mut p, &held);
        assert_eq!((p.ids[0], p.window_seq, p.parts), (11, 9, 1));
        let xy = ConstantVelocity::at(&held.agents[0].2, 0, 0.1);
        assert!(
            (xy[0] - 2.0).abs() < 1e-5 && (xy[1] - 1.5).abs() < 1e-5,
            "{xy:?}"
        );
    }
}
