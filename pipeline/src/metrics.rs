//! `kigan metrics`: the pipeline's sink and referee. It subscribes to the ground-truth
//! frames and to the predictions, joins each prediction with the future positions of
//! its agents as those frames arrive, and reports forecast accuracy (minADE / minFDE,
//! best of K per agent, per model version and per class, rolling and final), latency
//! per stage and end to end, throughput and losses — so that a live run yields the same
//! kind of numbers as an offline evaluation, plus the serving costs.
//!
//! Join rule: an agent-prediction anchored at frame `a` is scored once frames
//! `a+1 ..= a+pred_len` (of the same recording id) have all arrived and all contain the
//! agent; if one of them lacks the agent, was lost, or will never come (end of stream),
//! the agent-prediction is `unscorable`. Ground truth is kept in a bounded buffer of the
//! most recent frames (`--frame-buffer`).
//!
//! Shadow constant velocity: every scored agent-prediction is also scored as the
//! constant-velocity baseline would have forecast it, from the agent's state in the
//! anchor frame of the ground truth (position and velocity: the last observed step of
//! its window), with the very function model version 0 of the infer stage serves
//! ([`constant_velocity_step`]). Every model version is thus compared with CV on the
//! same agent-windows (`cv_ade`, `cv_fde`; the rolling lines and the closing summary
//! print the difference), and version 0 matches its shadow exactly. An agent-prediction
//! whose anchor frame metrics did not receive has no shadow (counted apart as
//! `scored - cv_scored`), and the printed comparison leaves it out on both sides.
//!
//! Bad input: a frame that fails [`Frame::validate`] or a prediction that fails
//! [`Prediction::validate`] (a NaN position would make every mean after it NaN) is
//! rejected, counted by reason (`rejected`, `rejected_by`) and logged once per reason
//! ([`crate::reject`]); metrics goes on with the next one.
//!
//! Latency: the stages stamp wall-clock nanoseconds (`msg::now_ns`, one clock for every
//! process on the box); metrics adds its receive time. With `--lossless` at `--speed
//! max` these include queueing behind backpressure, by design.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use iceoryx2::prelude::CallbackProgression;

use kigan_data::AgentClass;
use kigan_data::dataset::SIND_DT_S;
use kigan_model::baseline::constant_velocity_step;
use kigan_wire::msg::{Ack, AgentRecord, Frame, LAYOUT_VERSION, Prediction, now_ns};

use crate::ipc::{
    self, ACKS, Delivery, Ending, FRAMES, Inlet, IpcError, LINGER, Names, Outlet, PREDICTIONS,
    Rejections, STATS, Stage, StageReport, Wake,
};
use crate::reject::Rejecter;
use crate::resend::Answers;
use crate::view::{SharedView, ViewServer, ViewState};

/// After the ends of stream, how long metrics keeps reading the stage reports that come
/// through a tunnel once none has come ([`TUNNEL_REPORTS_QUIET`]), and at most
/// ([`TUNNEL_REPORTS_WAIT`]). Polled: across a tunnel a report's wake-up may come before
/// the report itself.
const TUNNEL_REPORTS_QUIET: Duration = Duration::from_millis(300);
const TUNNEL_REPORTS_WAIT: Duration = Duration::from_secs(2);

/// The live view's state, whoever held the lock last (a panic in the view's thread
/// leaves a picture, never a poisoned run).
fn lock(v: &SharedView) -> std::sync::MutexGuard<'_, ViewState> {
    v.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// Settings of the metrics stage.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MetricsConfig {
    pub prefix: String,
    /// Where to write the final report (JSON); printed to stdout when `None`.
    pub report: Option<PathBuf>,
    /// Ground-truth frames kept for the join.
    pub frame_buffer: usize,
    /// Seconds between rolling lines on stderr (0 = none).
    pub rolling_s: f64,
    /// Seconds per data frame (the shadow constant-velocity forecast's step; the same
    /// value the infer stage gets).
    pub dt_s: f64,
    /// Acknowledge the windows answered on `<prefix>/acks` and score each window once
    /// (resending delivery: a lossless run whose infer may be restarted; assemble
    /// resends, `AssembleConfig::resend`).
    #[serde(default)]
    pub acks: bool,
    /// Serve the live view on this address (`127.0.0.1:8080`; port 0: any free one),
    /// [`crate::view`].
    #[serde(default)]
    pub view: Option<String>,
    /// The intersection's lanelet2 map, drawn under the live view's agents.
    #[serde(default)]
    pub map: Option<PathBuf>,
}

impl Default for MetricsConfig {
    fn default() -> Self {
        MetricsConfig {
            prefix: ipc::default_prefix(),
            report: None,
            frame_buffer: 4096,
            rolling_s: 5.0,
            dt_s: SIND_DT_S,
            acks: false,
            view: None,
            map: None,
        }
    }
}

/// Why metrics failed.
#[derive(Debug, thiserror::Error)]
pub enum MetricsError {
    #[error("metrics: --frame-buffer must be at least 1")]
    FrameBuffer,
    #[error("metrics: --dt-s {0} must be positive")]
    Dt(f64),
    #[error("metrics: cannot write the report {path}: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("metrics: {0}")]
    View(#[from] crate::view::ViewError),
    #[error("metrics: --map: {0}")]
    Map(#[from] kigan_data::lanelet::LaneletError),
    #[error("metrics: --map draws on the live view: give --view too")]
    MapWithoutView,
    #[error("metrics: cannot serialise the report: {0}")]
    Json(#[from] serde_json::Error),
    #[error("metrics: cannot print the report")]
    Print(#[from] crate::stdout::PrintError),
    #[error("metrics: {0}")]
    Ipc(#[from] IpcError),
}

/// Mean minADE / minFDE over scored agent-predictions.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Acc {
    n: u64,
    ade: f64,
    fde: f64,
}

impl Acc {
    fn add(&mut self, ade: f64, fde: f64) {
        self.n += 1;
        self.ade += ade;
        self.fde += fde;
    }
    fn ade(&self) -> Option<f64> {
        (self.n > 0).then(|| self.ade / self.n as f64)
    }
    fn fde(&self) -> Option<f64> {
        (self.n > 0).then(|| self.fde / self.n as f64)
    }
}

/// A model's errors next to its shadow constant-velocity forecast's, over the
/// agent-predictions that have a shadow.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Paired {
    model: Acc,
    cv: Acc,
}

impl Paired {
    fn add(&mut self, model: (f64, f64), cv: (f64, f64)) {
        self.model.add(model.0, model.1);
        self.cv.add(cv.0, cv.1);
    }

    /// `0.061 vs CV 0.112 (−45 %)` for minADE (`fde`: minFDE); `None` before the first.
    fn line(&self, fde: bool) -> Option<String> {
        let (m, c) = if fde {
            (self.model.fde()?, self.cv.fde()?)
        } else {
            (self.model.ade()?, self.cv.ade()?)
        };
        Some(format!("{m:.3} vs CV {c:.3} ({})", vs_cv(m, c)))
    }
}

/// The change of `model` against `cv` in percent, `−45 %`, `+12 %`, `±0 %`.
pub fn vs_cv(model: f64, cv: f64) -> String {
    if !(cv > 0.0 && model.is_finite() && cv.is_finite()) {
        return if model == cv {
            "±0 %".into()
        } else {
            "n/a".into()
        };
    }
    let pct = ((model / cv - 1.0) * 100.0).round();
    if pct == 0.0 {
        "±0 %".into()
    } else if pct < 0.0 {
        format!("\u{2212}{:.0} %", -pct)
    } else {
        format!("+{pct:.0} %")
    }
}

/// Accuracy of one group (all, one class).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Accuracy {
    pub scored: u64,
    pub ade: Option<f64>,
    pub fde: Option<f64>,
}

impl From<&Acc> for Accuracy {
    fn from(a: &Acc) -> Accuracy {
        Accuracy {
            scored: a.n,
            ade: a.ade(),
            fde: a.fde(),
        }
    }
}

#[derive(Debug, Default)]
struct VersionAcc {
    predictions: u64,
    agent_predictions: u64,
    unscorable: u64,
    all: Acc,
    paired: Paired,
    by_class: BTreeMap<u8, Acc>,
}

/// Per model version.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct VersionReport {
    pub predictions: u64,
    pub agent_predictions: u64,
    pub scored: u64,
    pub unscorable: u64,
    pub ade: Option<f64>,
    pub fde: Option<f64>,
    /// The shadow constant-velocity forecast of the same agent-predictions: how many
    /// had one (the anchor frame was received; normally all `scored`) and its
    /// minADE / minFDE over them.
    pub cv_scored: u64,
    pub cv_ade: Option<f64>,
    pub cv_fde: Option<f64>,
    pub by_class: BTreeMap<String, Accuracy>,
}

/// Percentiles of one latency, milliseconds.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Latency {
    pub count: u64,
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub max: f64,
    pub mean: f64,
}

/// End-to-end latency plus the per-stage split.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LatencyReport {
    /// End to end (replay stamp of the window's last frame → metrics receive).
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub max: f64,
    pub mean: f64,
    pub stages: BTreeMap<String, Latency>,
}

/// Losses per service and place.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Drops {
    pub total: u64,
    pub frames_at_assemble: Option<u64>,
    pub frames_at_metrics: u64,
    pub windows_at_infer: Option<u64>,
    pub predictions_at_metrics: u64,
    /// Windows infer skipped on purpose because a newer one of the same recording was
    /// waiting (live delivery under overload). Not a loss, so not in `total`.
    pub windows_superseded_at_infer: Option<u64>,
    /// Windows lost because an infer process died and the launcher restarted it: the
    /// windows assemble had published before the last infer process received its first
    /// one (its `joined_after`), less the predictions the earlier infer processes
    /// published (as metrics saw their sequence numbers, see
    /// [`MetricsReport::prediction_publishers`]). So: what was queued for or held by the
    /// dead process, and what assemble sent while no infer was subscribed. An upper bound:
    /// windows an earlier process skipped as superseded or rejected count too. 0 without
    /// a restart; `None` without infer's report, and after a restart of assemble or
    /// metrics (the launcher withdraws it: the sequence numbers no longer line up). In
    /// `total`.
    pub windows_lost_in_infer_restarts: Option<u64>,
}

/// Windows lost across infer restarts (see [`Drops::windows_lost_in_infer_restarts`]):
/// `infer` is the last infer process's report, `publishers` the predictions each infer
/// process published, in the order metrics first saw them (the last is the one that
/// reported).
pub fn windows_lost_in_infer_restarts(
    infer: Option<&StageReport>,
    publishers: &[u64],
) -> Option<u64> {
    let infer = infer?;
    let earlier: u64 = publishers
        .split_last()
        .map_or(0, |(_, rest)| rest.iter().sum());
    Some(infer.joined_after.saturating_sub(earlier))
}

/// What metrics itself joined after (non-zero only for a metrics process the launcher
/// restarted: the scores then cover only what came after).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct JoinedAfter {
    /// Frames replay had published before metrics received its first one.
    pub frames: u64,
    /// Predictions the infer process had published before metrics received its first one
    /// from it.
    pub predictions: u64,
}

/// Rates over the time metrics saw data.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Throughput {
    pub wall_s: f64,
    pub frames_per_s: f64,
    pub predictions_per_s: f64,
    pub agent_predictions_per_s: f64,
}

/// One rolling line.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Rolling {
    pub t_s: f64,
    /// Newest model version scored in this interval.
    pub model_version: Option<u64>,
    pub predictions: u64,
    pub scored: u64,
    pub ade: Option<f64>,
    pub fde: Option<f64>,
    /// The shadow constant-velocity forecast over the interval's agent-predictions.
    pub cv_ade: Option<f64>,
    pub cv_fde: Option<f64>,
    pub e2e_p50_ms: Option<f64>,
    pub e2e_p99_ms: Option<f64>,
}

/// A stage's own account, as published on `<prefix>/stats`.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StageAccount {
    pub pid: u32,
    pub complete: bool,
    pub received: u64,
    pub dropped: u64,
    pub rejected: u64,
    pub published: u64,
    pub discarded: u64,
    pub groups: u64,
    pub agents: u64,
    pub extra: u64,
    /// The rejected payloads by what was wrong with them (they add up to `rejected`).
    pub rejected_by: Rejections,
    /// Infer: checkpoints swapped in / rejected while running.
    pub reloads: u64,
    pub reload_failures: u64,
    /// Infer: checkpoints found but not promoted (validation score).
    pub reload_skipped: u64,
    /// Infer: windows skipped for a newer one of the same recording.
    pub superseded: u64,
    /// Input payloads sent before this process received its first one (non-zero for a
    /// restarted stage; see `ipc::Inlet::joined_after`).
    pub joined_after: u64,
    /// Assemble: windows sent again to a restarted infer (resending delivery).
    #[serde(default)]
    pub resent: u64,
    pub wall_s: f64,
}

/// A stage's entry in the report's `stages`: its own account (absent when metrics never
/// received one) and, in a report the launcher wrote, how often the launcher restarted
/// it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StageEntry {
    #[serde(flatten)]
    pub account: Option<StageAccount>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub restarts: Option<u64>,
}

impl From<&StageReport> for StageAccount {
    fn from(r: &StageReport) -> StageAccount {
        StageAccount {
            pid: r.pid,
            complete: r.complete != 0,
            received: r.received,
            dropped: r.dropped,
            rejected: r.rejected,
            published: r.published,
            discarded: r.discarded,
            groups: r.groups,
            agents: r.agents,
            extra: r.extra,
            rejected_by: r.rejected_by,
            reloads: r.reloads,
            reload_failures: r.reload_failures,
            reload_skipped: r.reload_skipped,
            superseded: r.superseded,
            joined_after: r.joined_after,
            resent: r.resent,
            wall_s: r.ended_ns.saturating_sub(r.started_ns) as f64 * 1e-9,
        }
    }
}

/// The final report.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MetricsReport {
    /// Both inputs reached their end of stream.
    pub complete: bool,
    pub prefix: String,
    /// Data frames received by metrics.
    pub frames: u64,
    /// Frames replay published (from its stage report).
    pub frames_replayed: Option<u64>,
    /// Window parts assemble published (from its stage report).
    pub windows: Option<u64>,
    /// Predictions received.
    pub predictions: u64,
    /// Predictions with at least one scored agent / with none.
    pub windows_scored: u64,
    pub windows_unscorable: u64,
    /// Agent-predictions received, scored and unscorable.
    pub agent_predictions: u64,
    pub scored: u64,
    pub unscorable: u64,
    /// Predictions and frames rejected by metrics' checks, and by what was wrong with
    /// them (the other stages' are in `stages`).
    pub rejected: u64,
    pub rejected_by: Rejections,
    pub dropped: Drops,
    pub ade: Option<f64>,
    pub fde: Option<f64>,
    /// The shadow constant-velocity forecast of every scored agent-prediction that has
    /// one (`cv_scored` of them).
    pub cv_scored: u64,
    pub cv_ade: Option<f64>,
    pub cv_fde: Option<f64>,
    pub by_class: BTreeMap<String, Accuracy>,
    pub model_versions: BTreeMap<String, VersionReport>,
    pub latency_ms: LatencyReport,
    pub throughput: Throughput,
    pub stages: BTreeMap<String, StageEntry>,
    /// Predictions each infer process published (from the first sequence number metrics
    /// saw of it to the last), in the order metrics first saw them: one entry per infer
    /// process, so a restart shows as a second entry.
    pub prediction_publishers: Vec<u64>,
    /// What this metrics process joined after (see [`JoinedAfter`]).
    pub joined_after: JoinedAfter,
    /// Under resending delivery: predictions of windows answered before (by an infer
    /// process that died, and then again by the one restarted after it), not scored
    /// twice; and windows infer answered without a forecast (it rejected them).
    #[serde(default)]
    pub duplicates: u64,
    #[serde(default)]
    pub passed_over: u64,
    pub rolling: Vec<Rolling>,
}

struct PendingAgent {
    id: u32,
    class: u8,
    /// `k × pred_len` positions, sample-major.
    pos: Vec<[f32; 2]>,
}

struct Pending {
    recording: u32,
    anchor: u32,
    k: usize,
    pred_len: usize,
    version: u64,
    agents: Vec<PendingAgent>,
}

const HIST_MAX_US: u64 = 3_600_000_000;

fn hist() -> Histogram<u64> {
    // 1 µs .. 1 h with 3 significant digits; cannot fail for these bounds.
    Histogram::new_with_bounds(1, HIST_MAX_US, 3).expect("valid histogram bounds")
}

fn record(h: &mut Histogram<u64>, ns: u64) {
    let us = (ns / 1000).clamp(1, HIST_MAX_US);
    let _ = h.record(us);
}

fn latency(h: &Histogram<u64>) -> Latency {
    let ms = |us: u64| us as f64 / 1000.0;
    Latency {
        count: h.len(),
        p50: ms(h.value_at_quantile(0.50)),
        p90: ms(h.value_at_quantile(0.90)),
        p99: ms(h.value_at_quantile(0.99)),
        max: ms(h.max()),
        mean: h.mean() / 1000.0,
    }
}

fn class_name(code: u8) -> String {
    AgentClass::from_code(code)
        .map(|c| c.as_str().to_string())
        .unwrap_or_else(|| format!("class{code}"))
}

/// The accumulating state of metrics, independent of iceoryx2 (unit-testable).
pub struct Scorer {
    frame_cap: usize,
    /// Seconds per frame of the shadow constant-velocity forecast.
    dt_s: f64,
    /// Per frame: every agent's `[x, y, vx, vy]`.
    frames: BTreeMap<(u32, u32), HashMap<u32, [f32; 4]>>,
    newest: HashMap<u32, u32>,
    pending: Vec<Pending>,
    versions: BTreeMap<u64, VersionAcc>,
    all: Acc,
    paired: Paired,
    by_class: BTreeMap<u8, Acc>,
    /// Per class, every version together, next to the shadow CV on the same
    /// agent-windows (the live view's per-class line).
    class_paired: BTreeMap<u8, Paired>,
    roll: Acc,
    roll_paired: Paired,
    roll_version: Option<u64>,
    roll_predictions: u64,
    roll_e2e: Histogram<u64>,
    windows_scored: u64,
    windows_unscorable: u64,
    predictions: u64,
    agent_predictions: u64,
    unscorable: u64,
    frames_seen: u64,
    rejected: Rejections,
    frame_rejecter: Rejecter,
    prediction_rejecter: Rejecter,
    /// Input service names, for the log of a rejection.
    services: (String, String),
    h: BTreeMap<&'static str, Histogram<u64>>,
    first_ns: Option<u64>,
    last_ns: u64,
}

impl std::fmt::Debug for Scorer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Scorer")
            .field("frames", &self.frames.len())
            .field("pending", &self.pending.len())
            .field("scored", &self.all.n)
            .finish()
    }
}

/// Latency names, in pipeline order.
pub const LATENCIES: [&str; 6] = [
    "replay_to_assemble",
    "assemble_to_infer",
    "infer",
    "infer_to_metrics",
    "end_to_end",
    "frame_transport",
];

impl Scorer {
    /// A scorer keeping at most `frame_cap` ground-truth frames, for data of `dt_s`
    /// seconds per frame.
    pub fn new(frame_cap: usize, dt_s: f64) -> Scorer {
        Scorer {
            frame_cap: frame_cap.max(1),
            dt_s,
            frames: BTreeMap::new(),
            newest: HashMap::new(),
            pending: Vec::new(),
            versions: BTreeMap::new(),
            all: Acc::default(),
            paired: Paired::default(),
            by_class: BTreeMap::new(),
            class_paired: BTreeMap::new(),
            roll: Acc::default(),
            roll_paired: Paired::default(),
            roll_version: None,
            roll_predictions: 0,
            roll_e2e: hist(),
            windows_scored: 0,
            windows_unscorable: 0,
            predictions: 0,
            agent_predictions: 0,
            unscorable: 0,
            frames_seen: 0,
            rejected: Rejections::default(),
            frame_rejecter: Rejecter::new("metrics", "frame"),
            prediction_rejecter: Rejecter::new("metrics", "prediction"),
            services: ("frames".into(), "predictions".into()),
            h: LATENCIES.iter().map(|&n| (n, hist())).collect(),
            first_ns: None,
            last_ns: 0,
        }
    }

    /// Names the frames and predictions services in the log of a rejection.
    pub fn with_services(mut self, frames: &str, predictions: &str) -> Scorer {
        self.services = (frames.to_string(), predictions.to_string());
        self
    }

    fn seen_at(&mut self, t: u64) {
        self.first_ns.get_or_insert(t);
        self.last_ns = self.last_ns.max(t);
    }

    /// A ground-truth frame (data, not end of stream) received at `recv_ns`.
    pub fn frame<'f>(&mut self, f: &'f Frame, recv_ns: u64) -> Option<&'f [AgentRecord]> {
        let agents = match f.validate() {
            Ok(a) => a,
            Err(e) => {
                self.frame_rejecter.reject_into(
                    &mut self.rejected,
                    e.reason(),
                    &self.services.0,
                    &f.header,
                    &e,
                );
                return None;
            }
        };
        self.frames_seen += 1;
        self.seen_at(recv_ns);
        if let Some(h) = self.h.get_mut("frame_transport") {
            record(h, recv_ns.saturating_sub(f.stamps.replay_ns));
        }
        let key = (f.header.recording, f.header.frame);
        let map: HashMap<u32, [f32; 4]> = agents
            .iter()
            .map(|a| (a.id, [a.x, a.y, a.vx, a.vy]))
            .collect();
        self.frames.insert(key, map);
        let n = self.newest.entry(key.0).or_insert(key.1);
        *n = (*n).max(key.1);
        while self.frames.len() > self.frame_cap {
            self.frames.pop_first();
        }
        Some(agents)
    }

    /// A prediction (data, not end of stream) received at `recv_ns`.
    pub fn prediction(&mut self, p: &Prediction, recv_ns: u64) -> Option<(usize, usize, usize)> {
        let (n, k, pred_len) = match p.validate() {
            Ok(d) => d,
            Err(e) => {
                self.prediction_rejecter.reject_into(
                    &mut self.rejected,
                    e.reason(),
                    &self.services.1,
                    &p.header,
                    &e,
                );
                return None;
            }
        };
        self.seen_at(recv_ns);
        let s = &p.stamps;
        let pairs = [
            (
                "replay_to_assemble",
                s.assemble_ns.saturating_sub(s.replay_ns),
            ),
            (
                "assemble_to_infer",
                s.infer_start_ns.saturating_sub(s.assemble_ns),
            ),
            ("infer", s.infer_end_ns.saturating_sub(s.infer_start_ns)),
            ("infer_to_metrics", recv_ns.saturating_sub(s.infer_end_ns)),
            ("end_to_end", recv_ns.saturating_sub(s.replay_ns)),
        ];
        for (name, v) in pairs {
            if let Some(h) = self.h.get_mut(name) {
                record(h, v);
            }
        }
        record(&mut self.roll_e2e, recv_ns.saturating_sub(s.replay_ns));
        self.predictions += 1;
        self.roll_predictions += 1;
        self.agent_predictions += n as u64;
        let v = self.versions.entry(p.model_version).or_default();
        v.predictions += 1;
        v.agent_predictions += n as u64;
        let agents = (0..n)
            .map(|a| PendingAgent {
                id: p.ids[a],
                class: p.classes[a],
                pos: (0..k)
                    .flat_map(|s| p.positions[s][a][..pred_len].iter().copied())
                    .collect(),
            })
            .collect();
        self.pending.push(Pending {
            recording: p.header.recording,
            anchor: p.header.frame,
            k,
            pred_len,
            version: p.model_version,
            agents,
        });
        Some((n, k, pred_len))
    }

    /// Scores every pending prediction whose future is complete (or, with `ended`,
    /// will never be). A recording (a replay pass) is over once a frame of a later one
    /// has arrived (`kigan run --loop` numbers its passes up): the frames its pending
    /// predictions still wait for will not come, so they are resolved then, not kept
    /// until the end of the stream.
    pub fn resolve(&mut self, ended: bool) {
        let pending = std::mem::take(&mut self.pending);
        let latest_recording = self.newest.keys().copied().max();
        for p in pending {
            let ended = ended || latest_recording.is_some_and(|r| r > p.recording);
            let newest = self.newest.get(&p.recording).copied();
            let mut future: Vec<Option<&HashMap<u32, [f32; 4]>>> = Vec::with_capacity(p.pred_len);
            let mut ready = true;
            for t in 1..=p.pred_len as u32 {
                let f = p.anchor.saturating_add(t);
                match self.frames.get(&(p.recording, f)) {
                    Some(m) => future.push(Some(m)),
                    None if ended || newest.is_some_and(|n| n >= f) => future.push(None),
                    None => {
                        ready = false;
                        break;
                    }
                }
            }
            if !ready {
                self.pending.push(p);
                continue;
            }
            let mut scored_any = false;
            self.roll_version = self.roll_version.max(Some(p.version));
            let v = self.versions.entry(p.version).or_default();
            let anchor = self.frames.get(&(p.recording, p.anchor));
            let dt = self.dt_s as f32;
            let mut cv = Vec::with_capacity(p.pred_len);
            for a in &p.agents {
                let gt: Option<Vec<[f32; 2]>> = future
                    .iter()
                    .map(|m| m.and_then(|m| m.get(&a.id).map(|s| [s[0], s[1]])))
                    .collect();
                let Some(gt) = gt else {
                    v.unscorable += 1;
                    self.unscorable += 1;
                    continue;
                };
                let (ade, fde) = min_ade_fde(&a.pos, &gt, p.k, p.pred_len);
                scored_any = true;
                v.all.add(ade, fde);
                v.by_class.entry(a.class).or_default().add(ade, fde);
                self.all.add(ade, fde);
                self.by_class.entry(a.class).or_default().add(ade, fde);
                self.roll.add(ade, fde);
                // The shadow: what version 0 would have forecast for this agent-window.
                if let Some(&[x, y, vx, vy]) = anchor.and_then(|m| m.get(&a.id)) {
                    cv.clear();
                    cv.extend(
                        (0..p.pred_len).map(|t| constant_velocity_step([x, y], [vx, vy], t, dt)),
                    );
                    let shadow = min_ade_fde(&cv, &gt, 1, p.pred_len);
                    v.paired.add((ade, fde), shadow);
                    self.paired.add((ade, fde), shadow);
                    self.class_paired
                        .entry(a.class)
                        .or_default()
                        .add((ade, fde), shadow);
                    self.roll_paired.add((ade, fde), shadow);
                }
            }
            if scored_any {
                self.windows_scored += 1;
            } else {
                self.windows_unscorable += 1;
            }
        }
    }

    /// Predictions still waiting for their future.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    /// Cumulative minADE of every model version scored so far next to the shadow
    /// constant-velocity forecast's on the same agent-windows,
    /// `v0 0.092 vs CV 0.092 (±0 %) · v3 0.061 vs CV 0.112 (−45 %)`.
    pub fn versions_line(&self) -> String {
        self.versions
            .iter()
            .filter_map(|(v, a)| match a.paired.line(false) {
                Some(l) => Some(format!("v{v} {l}")),
                None => a.all.ade().map(|ade| format!("v{v} {ade:.3}")),
            })
            .collect::<Vec<_>>()
            .join(" · ")
    }

    /// Cumulative minADE per agent class (every version together) next to the shadow
    /// constant-velocity forecast's on the same agent-windows,
    /// `car 0.021 vs CV 0.150 (−86 %) · pedestrian 0.090 vs CV 0.101 (−11 %)`.
    pub fn classes_line(&self) -> String {
        self.class_paired
            .iter()
            .filter_map(|(c, p)| {
                let name = AgentClass::from_code(*c).map_or("unknown", AgentClass::as_str);
                p.line(false).map(|l| format!("{name} {l}"))
            })
            .collect::<Vec<_>>()
            .join(" · ")
    }

    /// The closing summary: per model version and over all, minADE and minFDE next to
    /// the shadow constant-velocity forecast's on the same agent-windows.
    pub fn summary_lines(&self) -> Vec<String> {
        let row = |name: String, scored: u64, p: &Paired| {
            let ade = p.line(false).unwrap_or_else(|| "-".into());
            let fde = p.line(true).unwrap_or_else(|| "-".into());
            format!("  {name:<5} scored {scored:>8}  minADE {ade}  minFDE {fde}")
        };
        let mut lines =
            vec!["metrics: accuracy by model version against constant velocity (CV) on the same agent-windows:".to_string()];
        for (v, a) in &self.versions {
            lines.push(row(format!("v{v}"), a.all.n, &a.paired));
        }
        lines.push(row("all".into(), self.all.n, &self.paired));
        let missing = self.all.n - self.paired.model.n;
        if missing > 0 {
            lines.push(format!(
                "  ({missing} scored agent-predictions have no CV shadow: their anchor frame was not received)"
            ));
        }
        lines
    }

    /// The rolling line since the last call (and resets it).
    pub fn roll(&mut self, t_s: f64) -> Rolling {
        let e2e = &self.roll_e2e;
        let has = !e2e.is_empty();
        let r = Rolling {
            t_s,
            model_version: self.roll_version,
            predictions: self.roll_predictions,
            scored: self.roll.n,
            ade: self.roll.ade(),
            fde: self.roll.fde(),
            cv_ade: self.roll_paired.cv.ade(),
            cv_fde: self.roll_paired.cv.fde(),
            e2e_p50_ms: has.then(|| e2e.value_at_quantile(0.5) as f64 / 1000.0),
            e2e_p99_ms: has.then(|| e2e.value_at_quantile(0.99) as f64 / 1000.0),
        };
        self.roll = Acc::default();
        self.roll_paired = Paired::default();
        self.roll_version = None;
        self.roll_predictions = 0;
        self.roll_e2e.reset();
        r
    }

    /// The report so far.
    pub fn report(
        &self,
        complete: bool,
        prefix: &str,
        drops_at_metrics: (u64, u64),
        stages: &BTreeMap<Stage, StageReport>,
        rolling: &[Rolling],
    ) -> MetricsReport {
        let classes = |m: &BTreeMap<u8, Acc>| {
            m.iter()
                .map(|(c, a)| (class_name(*c), Accuracy::from(a)))
                .collect::<BTreeMap<_, _>>()
        };
        let model_versions = self
            .versions
            .iter()
            .map(|(v, a)| {
                (
                    v.to_string(),
                    VersionReport {
                        predictions: a.predictions,
                        agent_predictions: a.agent_predictions,
                        scored: a.all.n,
                        unscorable: a.unscorable,
                        ade: a.all.ade(),
                        fde: a.all.fde(),
                        cv_scored: a.paired.cv.n,
                        cv_ade: a.paired.cv.ade(),
                        cv_fde: a.paired.cv.fde(),
                        by_class: classes(&a.by_class),
                    },
                )
            })
            .collect();
        let lat: BTreeMap<&'static str, Latency> =
            self.h.iter().map(|(n, h)| (*n, latency(h))).collect();
        let e2e = lat["end_to_end"].clone();
        let wall_s = self
            .first_ns
            .map(|f| self.last_ns.saturating_sub(f) as f64 * 1e-9)
            .unwrap_or(0.0);
        let rate = |n: u64| if wall_s > 0.0 { n as f64 / wall_s } else { 0.0 };
        let get = |s: Stage| stages.get(&s);
        let mut drops = Drops {
            total: 0,
            frames_at_assemble: get(Stage::Assemble).map(|r| r.dropped),
            frames_at_metrics: drops_at_metrics.0,
            windows_at_infer: get(Stage::Infer).map(|r| r.dropped),
            predictions_at_metrics: drops_at_metrics.1,
            windows_superseded_at_infer: get(Stage::Infer).map(|r| r.superseded),
            windows_lost_in_infer_restarts: None,
        };
        drops.total = drops.frames_at_assemble.unwrap_or(0)
            + drops.frames_at_metrics
            + drops.windows_at_infer.unwrap_or(0)
            + drops.predictions_at_metrics;
        MetricsReport {
            complete,
            prefix: prefix.to_string(),
            frames: self.frames_seen,
            frames_replayed: get(Stage::Replay).map(|r| r.published),
            windows: get(Stage::Assemble).map(|r| r.published),
            predictions: self.predictions,
            windows_scored: self.windows_scored,
            windows_unscorable: self.windows_unscorable,
            agent_predictions: self.agent_predictions,
            scored: self.all.n,
            unscorable: self.unscorable,
            rejected: self.rejected.total(),
            rejected_by: self.rejected,
            dropped: drops,
            ade: self.all.ade(),
            fde: self.all.fde(),
            cv_scored: self.paired.cv.n,
            cv_ade: self.paired.cv.ade(),
            cv_fde: self.paired.cv.fde(),
            by_class: classes(&self.by_class),
            model_versions,
            latency_ms: LatencyReport {
                p50: e2e.p50,
                p90: e2e.p90,
                p99: e2e.p99,
                max: e2e.max,
                mean: e2e.mean,
                stages: lat.into_iter().map(|(k, v)| (k.to_string(), v)).collect(),
            },
            throughput: Throughput {
                wall_s,
                frames_per_s: rate(self.frames_seen),
                predictions_per_s: rate(self.predictions),
                agent_predictions_per_s: rate(self.agent_predictions),
            },
            stages: stages
                .iter()
                .map(|(s, r)| {
                    let entry = StageEntry {
                        account: Some(StageAccount::from(r)),
                        restarts: None,
                    };
                    (s.name().to_string(), entry)
                })
                .collect(),
            prediction_publishers: Vec::new(),
            joined_after: JoinedAfter::default(),
            duplicates: 0,
            passed_over: 0,
            rolling: rolling.to_vec(),
        }
    }
}

/// minADE and minFDE (best of K, chosen independently) of one agent: `pos` is
/// `k × pred_len` sample-major, `gt` has `pred_len` positions. The offline
/// evaluation's metric ([`kigan_model::min_ade_fde`]) on the stage's layout.
pub fn min_ade_fde(pos: &[[f32; 2]], gt: &[[f32; 2]], k: usize, pred_len: usize) -> (f64, f64) {
    kigan_model::min_ade_fde(k, pred_len, |s, t| pos[s * pred_len + t], |t| gt[t])
}

/// The metrics stage with its ports open.
pub struct Metrics {
    cfg: MetricsConfig,
    frames: Inlet<Frame>,
    predictions: Inlet<Prediction>,
    stats: Inlet<StageReport>,
    acks: Option<Outlet<Ack>>,
    view: Option<SharedView>,
    node: iceoryx2::prelude::Node<ipc::Ipc>,
}

impl std::fmt::Debug for Metrics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Metrics").field("cfg", &self.cfg).finish()
    }
}

impl Metrics {
    /// Opens the three subscribers and announces readiness.
    pub fn new(cfg: MetricsConfig) -> Result<Metrics, MetricsError> {
        if cfg.frame_buffer == 0 {
            return Err(MetricsError::FrameBuffer);
        }
        if !(cfg.dt_s.is_finite() && cfg.dt_s > 0.0) {
            return Err(MetricsError::Dt(cfg.dt_s));
        }
        ipc::stop::install().map_err(IpcError::from)?;
        let names = Names::new(&cfg.prefix);
        let node = ipc::node("kigan-metrics")?;
        let frames = Inlet::<Frame>::open(&node, &names, &FRAMES)?;
        let predictions = Inlet::<Prediction>::open(&node, &names, &PREDICTIONS)?;
        let stats = Inlet::<StageReport>::open(&node, &names, &STATS)?;
        // The channel overflows (a full buffer gives up its oldest acknowledgement), so
        // the delivery setting never comes into play: metrics never waits on assemble.
        let acks = if cfg.acks {
            let a = Outlet::<Ack>::open(&node, &names, &ACKS, Delivery::Lossy)?;
            a.connect(ipc::CONNECT_TIMEOUT)?;
            Some(a)
        } else {
            None
        };
        // Listening before the run starts: a taken port fails the stage, not the page.
        let map = match (&cfg.map, &cfg.view) {
            (Some(_), None) => return Err(MetricsError::MapWithoutView),
            (Some(path), Some(_)) => Some(kigan_data::lanelet::LaneletMap::read(path)?),
            (None, _) => None,
        };
        let view = match &cfg.view {
            Some(addr) => {
                let server = ViewServer::start(addr, map)?;
                tracing::info!(url = %format!("http://{}/", server.addr()), "live view");
                eprintln!("{{\"view\":\"http://{}/\"}}", server.addr());
                Some(server.state())
            }
            None => None,
        };
        ipc::announce_ready(&node, &names, Stage::Metrics)?;
        Ok(Metrics {
            cfg,
            frames,
            predictions,
            stats,
            acks,
            view,
            node,
        })
    }

    /// Runs until both inputs ended (or a stop request), then writes the report.
    pub fn run(mut self) -> Result<(MetricsReport, Ending), MetricsError> {
        let ws = ipc::waitset()?;
        let stop_waker = ipc::stop::waker().map_err(IpcError::from)?;
        let attach = |e: iceoryx2::waitset::WaitSetAttachmentError| IpcError::WaitSet(e.into());
        let _g1 = ws
            .attach_notification(self.frames.listener())
            .map_err(attach)?;
        let _g2 = ws
            .attach_notification(self.predictions.listener())
            .map_err(attach)?;
        let _g3 = ws
            .attach_notification(self.stats.listener())
            .map_err(attach)?;
        let _g4 = ws.attach_notification(&stop_waker).map_err(attach)?;
        let tick = if self.cfg.rolling_s > 0.0 {
            Some(
                ws.attach_interval(Duration::from_secs_f64(self.cfg.rolling_s))
                    .map_err(attach)?,
            )
        } else {
            None
        };
        let start = Instant::now();
        let mut scorer = Scorer::new(self.cfg.frame_buffer, self.cfg.dt_s)
            .with_services(self.frames.name(), self.predictions.name());
        let mut stages: BTreeMap<Stage, StageReport> = BTreeMap::new();
        let mut rolling: Vec<Rolling> = Vec::new();
        let (mut frames_eos, mut preds_eos) = (false, false);
        let mut stopped = None;
        let (mut frames_dropped, mut preds_dropped) = (0, 0);
        let mut answers = Answers::default();
        let mut acked_below = 0;
        let (mut duplicates, mut passed_over) = (0u64, 0u64);
        let mut view_scored = Instant::now();
        tracing::info!(
            frames = self.frames.name(),
            predictions = self.predictions.name(),
            "metrics starting"
        );
        while !(frames_eos && preds_eos) {
            let mut ticked = false;
            let w = ipc::wait_once(&ws, None, |id| {
                if tick.as_ref().is_some_and(|t| id.has_event_from(t)) {
                    ticked = true;
                }
                CallbackProgression::Continue
            })?;
            if let Wake::Stop(s) = w {
                stopped = Some(s);
                break;
            }
            self.frames.clear_wakeups()?;
            self.predictions.clear_wakeups()?;
            self.stats.clear_wakeups()?;
            if !frames_eos {
                while let Some(s) = self.frames.receive()? {
                    let now = now_ns();
                    if s.payload().end_of_stream != 0 {
                        frames_eos = true;
                        break;
                    }
                    let accepted = scorer.frame(s.payload(), now);
                    if let (Some(v), Some(agents)) = (&self.view, accepted) {
                        lock(v).frame(s.payload(), agents);
                    }
                }
                if frames_eos {
                    frames_dropped = self.frames.dropped();
                    self.frames.finish()?;
                }
            }
            if !preds_eos {
                while let Some(s) = self.predictions.receive()? {
                    let now = now_ns();
                    let p = s.payload();
                    if self.acks.is_some() {
                        if !answers.record(p.window_seq) {
                            duplicates += 1;
                            continue;
                        }
                        if ipc::is_passed_over(p) {
                            passed_over += 1;
                            continue;
                        }
                    }
                    if ipc::Sequenced::is_eos(p) {
                        preds_eos = true;
                        break;
                    }
                    let accepted = scorer.prediction(p, now);
                    if let (Some(v), Some(dims)) = (&self.view, accepted) {
                        lock(v).prediction(p, dims);
                    }
                }
                if let Some(acks) = &mut self.acks
                    && (answers.answered_below() > acked_below || preds_eos)
                {
                    acked_below = answers.answered_below();
                    let ack = Ack {
                        layout_version: LAYOUT_VERSION,
                        end_of_stream: u32::from(preds_eos),
                        seq: 0,
                        answered_below: acked_below,
                    };
                    match acks.send_value(&ack) {
                        Ok(_) => {}
                        Err(IpcError::Stopped(s, _)) => {
                            stopped = Some(s);
                            break;
                        }
                        Err(e) => return Err(e.into()),
                    }
                }
                if preds_eos {
                    preds_dropped = self.predictions.dropped();
                    self.predictions.finish()?;
                }
            }
            self.drain_stats(&mut stages)?;
            scorer.resolve(frames_eos);
            if let Some(v) = &self.view
                && view_scored.elapsed() >= crate::view::PUSH_EVERY
            {
                view_scored = Instant::now();
                let mut v = lock(v);
                v.set_versions(scorer.versions_line());
                v.set_classes(scorer.classes_line());
            }
            if ticked {
                let r = scorer.roll(start.elapsed().as_secs_f64());
                eprintln!(
                    "metrics: t={:.1}s model=v{} predictions={} scored={} minADE={} (CV {}) minFDE={} (CV {}) e2e_p50={}ms e2e_p99={}ms pending={} | minADE by version: {}",
                    r.t_s,
                    r.model_version.map_or("-".to_string(), |v| v.to_string()),
                    r.predictions,
                    r.scored,
                    fmt_opt(r.ade),
                    fmt_opt(r.cv_ade),
                    fmt_opt(r.fde),
                    fmt_opt(r.cv_fde),
                    fmt_opt(r.e2e_p50_ms),
                    fmt_opt(r.e2e_p99_ms),
                    scorer.pending(),
                    scorer.versions_line()
                );
                rolling.push(r);
                if rolling.len() > 120 {
                    rolling.remove(0);
                }
            }
        }
        if !frames_eos {
            frames_dropped = self.frames.dropped();
        }
        if !preds_eos {
            preds_dropped = self.predictions.dropped();
        }
        // Everything upstream published its report before its end of stream; in this
        // domain that is the order they arrive in. Reports that cross a tunnel come on
        // another service than the ends of stream and may come after them: they are
        // waited for until none has come for a moment.
        self.drain_stats(&mut stages)?;
        if self.stats.tunnel_publishers() > 0 {
            let started = Instant::now();
            let mut last = (stages.len(), Instant::now());
            while started.elapsed() < TUNNEL_REPORTS_WAIT && last.1.elapsed() < TUNNEL_REPORTS_QUIET
            {
                std::thread::sleep(Duration::from_millis(10));
                self.drain_stats(&mut stages)?;
                if stages.len() != last.0 {
                    last = (stages.len(), Instant::now());
                }
            }
        }
        let complete = frames_eos && preds_eos;
        scorer.resolve(true);
        for l in scorer.summary_lines() {
            eprintln!("{l}");
        }
        let mut report = scorer.report(
            complete,
            &self.cfg.prefix,
            (frames_dropped, preds_dropped),
            &stages,
            &rolling,
        );
        report.prediction_publishers = self.predictions.publisher_spans();
        report.duplicates = duplicates;
        report.passed_over = passed_over;
        report.joined_after = JoinedAfter {
            frames: self.frames.joined_after(),
            predictions: self.predictions.joined_after(),
        };
        let lost = if self.acks.is_some() {
            // Exact: what assemble published that no infer process answered.
            report
                .windows
                .map(|w| w.saturating_sub(report.predictions + passed_over))
        } else {
            windows_lost_in_infer_restarts(stages.get(&Stage::Infer), &report.prediction_publishers)
        };
        report.dropped.windows_lost_in_infer_restarts = lost;
        report.dropped.total += lost.unwrap_or(0);
        let json = serde_json::to_string_pretty(&report)?;
        let written = match &self.cfg.report {
            Some(path) => {
                std::fs::write(path, format!("{json}\n")).map_err(|source| MetricsError::Write {
                    path: path.clone(),
                    source,
                })
            }
            None => crate::stdout::println(&json).map_err(MetricsError::from),
        };
        self.stats.finish()?;
        if let Some(acks) = &self.acks
            && stopped.is_none()
        {
            // Until assemble has read the last acknowledgement (it is sent again every
            // second meanwhile).
            acks.finish(&self.node, LINGER)?;
        }
        written?;
        let ending = match stopped {
            Some(s) => Ending::Stopped(s),
            None => Ending::Complete,
        };
        Ok((report, ending))
    }

    fn drain_stats(&self, stages: &mut BTreeMap<Stage, StageReport>) -> Result<(), MetricsError> {
        while let Some(s) = self.stats.receive()? {
            let r = *s.payload();
            if r.layout_version != ipc::REPORT_VERSION {
                tracing::warn!(
                    version = r.layout_version,
                    "metrics: ignored a stage report of another layout"
                );
                continue;
            }
            match Stage::from_code(r.stage) {
                Some(stage) => {
                    stages.insert(stage, r);
                }
                None => tracing::warn!(
                    stage = r.stage,
                    "metrics: ignored a report of an unknown stage"
                ),
            }
        }
        Ok(())
    }
}

fn fmt_opt(v: Option<f64>) -> String {
    v.map(|v| format!("{v:.3}")).unwrap_or_else(|| "-".into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use kigan_wire::msg::{AgentRecord, Header};

    fn frame(f: u32, agents: &[(u32, f32, f32)]) -> Box<Frame> {
        let mut fr: Box<Frame> = bytemuck::zeroed_box();
        fr.header = Header::new(0, f as u64, f, agents.len() as u32, f as f64 * 100.0);
        for (slot, &(id, x, y)) in fr.agents.iter_mut().zip(agents) {
            *slot = AgentRecord {
                id,
                x,
                y,
                class: 6,
                ..Default::default()
            };
        }
        fr
    }

    #[test]
    fn joins_predictions_with_the_future() {
        let mut s = Scorer::new(100, 0.1);
        let mut p: Box<Prediction> = bytemuck::zeroed_box();
        p.header = Header::new(0, 0, 10, 2, 1000.0);
        p.k = 2;
        p.pred_len = 2;
        p.parts = 1;
        p.ids[0] = 1;
        p.ids[1] = 2;
        p.classes[0] = 6;
        p.classes[1] = 0;
        // Agent 1: sample 0 off by 1 m, sample 1 exact.
        p.positions[0][0][..2].copy_from_slice(&[[1.0, 0.0], [2.0, 0.0]]);
        p.positions[1][0][..2].copy_from_slice(&[[0.0, 0.0], [1.0, 0.0]]);
        s.prediction(&p, 1);
        s.frame(&frame(11, &[(1, 0.0, 0.0), (2, 5.0, 5.0)]), 2);
        s.resolve(false);
        assert_eq!(s.pending(), 1, "needs frame 12");
        // Agent 2 vanished at frame 12.
        s.frame(&frame(12, &[(1, 1.0, 0.0)]), 3);
        s.resolve(false);
        assert_eq!(s.pending(), 0);
        let r = s.report(true, "t", (0, 0), &BTreeMap::new(), &[]);
        assert_eq!(r.scored, 1);
        assert_eq!(r.unscorable, 1);
        assert_eq!(r.windows_scored, 1);
        assert!((r.ade.unwrap() - 0.0).abs() < 1e-12);
        assert_eq!(r.model_versions["0"].unscorable, 1);
        assert!(r.by_class.contains_key("pedestrian"));
    }

    /// A scorer holding one prediction of agent 0 at anchor 10 (K = 1, 3 frames ahead)
    /// of recording 0, with frame 11 received.
    fn one_pending() -> Scorer {
        let mut s = Scorer::new(100, 0.1);
        let mut p: Box<Prediction> = bytemuck::zeroed_box();
        p.header = Header::new(0, 0, 10, 1, 1000.0);
        p.k = 1;
        p.pred_len = 3;
        p.parts = 1;
        s.prediction(&p, 1);
        s.frame(&frame(11, &[(0, 0.0, 0.0)]), 2);
        s.resolve(false);
        s
    }

    #[test]
    fn end_of_stream_resolves_the_rest() {
        let mut s = one_pending();
        assert_eq!(s.pending(), 1);
        s.resolve(true);
        assert_eq!(s.pending(), 0);
        let r = s.report(true, "t", (0, 0), &BTreeMap::new(), &[]);
        assert_eq!((r.scored, r.unscorable, r.windows_unscorable), (0, 1, 1));
        assert_eq!(r.ade, None);
    }

    /// A prediction near the end of one replay pass waits for frames that never come;
    /// the first frame of the next pass (the next `recording` id) resolves it, so a
    /// looping run does not pile up predictions pass after pass.
    #[test]
    fn the_next_pass_resolves_the_last_ones() {
        let mut s = one_pending();
        assert_eq!(
            s.pending(),
            1,
            "frames 12 and 13 of this pass may still come"
        );
        let mut next = frame(0, &[(0, 0.0, 0.0)]);
        next.header.recording = 1;
        s.frame(&next, 3);
        s.resolve(false);
        assert_eq!(s.pending(), 0);
        let r = s.report(true, "t", (0, 0), &BTreeMap::new(), &[]);
        assert_eq!((r.scored, r.unscorable), (0, 1));
    }

    /// A frame whose agents move at constant velocity `(vx, vy)` from `(x0, y0)` at
    /// frame 0 (positions exact, as the shadow's input).
    fn moving(f: u32, agents: &[(u32, f32, f32, f32, f32)]) -> Box<Frame> {
        let mut fr = frame(f, &[]);
        fr.header.agent_count = agents.len() as u32;
        for (slot, &(id, x0, y0, vx, vy)) in fr.agents.iter_mut().zip(agents) {
            let h = f as f32 * 0.1;
            *slot = AgentRecord {
                id,
                x: x0 + vx * h,
                y: y0 + vy * h,
                vx,
                vy,
                class: 6,
                ..Default::default()
            };
        }
        fr
    }

    /// Every scored agent-prediction is also scored as version 0 would have served it:
    /// a prediction that is the CV forecast matches its shadow exactly, another one is
    /// compared on the same agent-windows.
    #[test]
    fn shadow_cv_scores_the_same_agent_windows() {
        let dt = 0.1;
        let mut s = Scorer::new(100, dt);
        // Agent 1 turns at frame 10: from then on it moves at (0, 1) instead of (1, 0).
        for f in 0..=10 {
            s.frame(&moving(f, &[(1, 0.0, 0.0, 1.0, 0.0)]), 1);
        }
        let pred = |version: u64, off: f32| {
            let mut p: Box<Prediction> = bytemuck::zeroed_box();
            p.header = Header::new(0, version, 10, 1, 1000.0);
            p.k = 1;
            p.pred_len = 3;
            p.parts = 1;
            p.ids[0] = 1;
            p.classes[0] = 6;
            p.model_version = version;
            let last = [1.0, 0.0, 1.0, 0.0, 0.0, 0.0];
            for t in 0..3 {
                let [x, y] = crate::infer::ConstantVelocity::at(&last, t, dt);
                p.positions[0][0][t] = [x, y + off];
            }
            p
        };
        s.prediction(&pred(0, 0.0), 2);
        s.prediction(&pred(3, 0.05), 2);
        for f in 11..=13 {
            let h = (f - 10) as f32 * dt as f32;
            let mut fr = moving(f, &[]);
            fr.header.agent_count = 1;
            fr.agents[0] = AgentRecord {
                id: 1,
                x: 1.0,
                y: h,
                vx: 0.0,
                vy: 1.0,
                class: 6,
                ..Default::default()
            };
            s.frame(&fr, 3);
        }
        s.resolve(false);
        assert_eq!(s.pending(), 0);
        let r = s.report(true, "t", (0, 0), &BTreeMap::new(), &[]);
        let (v0, v3) = (&r.model_versions["0"], &r.model_versions["3"]);
        assert_eq!(
            (v0.scored, v0.cv_scored, v3.cv_scored, r.cv_scored),
            (1, 1, 1, 2)
        );
        assert_eq!(v0.ade, v0.cv_ade, "version 0 is its own shadow");
        assert_eq!(v0.fde, v0.cv_fde);
        assert_eq!(
            v3.cv_ade, v0.cv_ade,
            "the same agent-window, the same shadow"
        );
        // CV keeps going along x: errors |(0.1t, -0.1t)| = 0.1·√2·t, t = 1..3.
        let cv_ade = 0.2 * 2f64.sqrt();
        assert!((v0.cv_ade.unwrap() - cv_ade).abs() < 1e-5, "{v0:?}");
        assert!((v0.cv_fde.unwrap() - 0.3 * 2f64.sqrt()).abs() < 1e-5);
        // Version 3 is 5 cm closer in y at every step.
        assert!(v3.ade.unwrap() < v3.cv_ade.unwrap());
        assert!((r.cv_ade.unwrap() - cv_ade).abs() < 1e-5);
        let line = s.versions_line();
        assert!(
            line.starts_with("v0 0.283 vs CV 0.283 (±0 %) · v3 "),
            "{line}"
        );
        assert!(line.contains('\u{2212}'), "version 3 beats CV: {line}");
        // Per class, both versions together against the same shadow.
        let class = AgentClass::from_code(6).unwrap().as_str();
        let classes = s.classes_line();
        assert!(
            classes.starts_with(&format!("{class} ")) && classes.contains("vs CV 0.283 (\u{2212}"),
            "{classes}"
        );
        let summary = s.summary_lines().join("\n");
        assert!(
            summary.contains("minFDE 0.424 vs CV 0.424 (±0 %)"),
            "{summary}"
        );
        let roll = s.roll(1.0);
        assert_eq!(roll.cv_ade, r.cv_ade);
    }

    #[test]
    fn a_missing_anchor_frame_leaves_no_shadow() {
        let mut s = Scorer::new(100, 0.1);
        let mut p: Box<Prediction> = bytemuck::zeroed_box();
        p.header = Header::new(0, 0, 10, 1, 1000.0);
        p.k = 1;
        p.pred_len = 1;
        p.parts = 1;
        s.prediction(&p, 1);
        s.frame(&frame(11, &[(0, 0.0, 0.0)]), 2);
        s.resolve(false);
        let r = s.report(true, "t", (0, 0), &BTreeMap::new(), &[]);
        assert_eq!((r.scored, r.cv_scored, r.cv_ade), (1, 0, None));
        assert!(s.summary_lines().iter().any(|l| l.contains("no CV shadow")));
    }

    /// A prediction with a NaN position, or a frame with a phase code outside the table,
    /// is counted by reason and leaves the scores alone; the next good one is scored.
    #[test]
    fn poison_input_is_counted_and_leaves_the_scores_alone() {
        let mut s = Scorer::new(100, 0.1);
        let pred = |seq: u64, poison: bool| {
            let mut p: Box<Prediction> = bytemuck::zeroed_box();
            p.header = Header::new(0, seq, 10, 1, 1000.0);
            p.k = 1;
            p.pred_len = 1;
            p.parts = 1;
            p.ids[0] = 1;
            p.classes[0] = 6;
            p.positions[0][0][0] = [if poison { f32::NAN } else { 0.5 }, 0.0];
            p
        };
        s.prediction(&pred(0, true), 1);
        let mut bad = frame(11, &[(1, 0.0, 0.0)]);
        bad.phase = 6;
        s.frame(&bad, 2);
        s.prediction(&pred(1, false), 3);
        s.frame(&frame(11, &[(1, 0.0, 0.0)]), 4);
        s.resolve(false);
        let r = s.report(true, "t", (0, 0), &BTreeMap::new(), &[]);
        assert_eq!((r.rejected, r.rejected_by.non_finite), (2, 1));
        assert_eq!(r.rejected_by.phase_code, 1);
        assert_eq!((r.predictions, r.frames, r.scored), (1, 1, 1));
        assert!((r.ade.unwrap() - 0.5).abs() < 1e-9, "{:?}", r.ade);
    }

    #[test]
    fn windows_lost_in_a_restart_are_what_no_infer_process_answered() {
        let mut infer = StageReport::new(Stage::Infer);
        assert_eq!(windows_lost_in_infer_restarts(None, &[]), None);
        // No restart: one publisher, joined from the start.
        assert_eq!(
            windows_lost_in_infer_restarts(Some(&infer), &[120]),
            Some(0)
        );
        // The first process answered 50 windows; the second joined after window 57.
        infer.joined_after = 57;
        assert_eq!(
            windows_lost_in_infer_restarts(Some(&infer), &[50, 70]),
            Some(7)
        );
        // Two restarts: 30 + 20 answered before the last joined after 60.
        infer.joined_after = 60;
        assert_eq!(
            windows_lost_in_infer_restarts(Some(&infer), &[30, 20, 40]),
            Some(10)
        );
    }

    #[test]
    fn percent_against_cv() {
        assert_eq!(vs_cv(0.061, 0.112), "\u{2212}46 %");
        assert_eq!(vs_cv(0.112, 0.112), "±0 %");
        assert_eq!(vs_cv(0.1121, 0.112), "±0 %");
        assert_eq!(vs_cv(0.224, 0.112), "+100 %");
        assert_eq!(vs_cv(0.0, 0.0), "±0 %");
        assert_eq!(vs_cv(0.1, 0.0), "n/a");
    }

    #[test]
    fn min_over_k_is_per_metric() {
        let gt = [[0.0, 0.0], [0.0, 0.0]];
        // Sample 0: ADE 1.5 (1, 2), FDE 2; sample 1: ADE 2 (3, 1), FDE 1.
        let pos = [[1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [1.0, 0.0]];
        let (ade, fde) = min_ade_fde(&pos, &gt, 2, 2);
        assert!((ade - 1.5).abs() < 1e-12);
        assert!((fde - 1.0).abs() < 1e-12);
    }
}
