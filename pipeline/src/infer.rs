//! `kigan infer`: serves forecasts. It takes every window waiting (up to the batch
//! limit), checks each before reading it, hands the batch to a [`Forecaster`] that
//! writes straight into loaned [`Prediction`] payloads, and publishes one prediction
//! per window (ids, classes, K × pred_len absolute positions, stamps).
//!
//! The forecaster is a trait object: the constant-velocity baseline
//! ([`ConstantVelocity`], model version 0) serves until a checkpoint exists, then the
//! KI-GAN model ([`model::ModelForecaster`]). With `--checkpoint DIR` the stage loads the
//! newest checkpoint before it announces itself ready, and a loader thread
//! ([`reload::Reloader`]) takes newer ones into service while the stage runs: loaded,
//! validated and warmed up off the hot path, swapped in between two batches, stamped on
//! every prediction as `model_version`. A broken checkpoint is logged and counted and
//! the old model keeps serving. By default a newer checkpoint is promoted only when
//! its validation minADE is no worse than the serving model's; one that is not is
//! logged and counted as `reload_skipped` ([`reload::promotes`], `--promote`).
//!
//! Under live (lossy) delivery a stage that falls behind forecasts only the newest
//! frame of each recording among the windows waiting and releases the older ones unread
//! (counted as `superseded`): a forecast that arrives after newer data is of no use to a
//! live consumer, and forecasting the backlog would make every later one late too.
//! `InferConfig::serve_stale` turns that off; lossless delivery never skips.
//!
//! A window that fails [`Window::validate`] (wrong layout version, an agent count or
//! `obs_len` beyond capacity, a non-finite number, a phase or class code outside its
//! table) or whose observation length the forecaster does not take is rejected before
//! it reaches the forecaster ([`check_window`]), counted by reason and logged once per
//! reason ([`crate::reject`]); the stage goes on with the next window. So does a batch
//! the forecaster fails on anyway: its windows are counted as `forecast_failed`.

pub mod model;
pub mod reload;

use kigan_model::baseline::constant_velocity_step;
use kigan_model::{BatchError, MatmulPrecision, PredictError};
use std::path::PathBuf;
use std::time::Duration;

use kigan_data::dataset::SIND_DT_S;
use kigan_wire::msg::{LAYOUT_VERSION, MAX_K, MAX_PRED, MsgError, Prediction, Window, now_ns};

use iceoryx2::prelude::CallbackProgression;

use crate::ipc::{
    self, ChannelSpec, Delivery, Ending, FORECASTS, Inlet, IpcError, LINGER, MAX_BATCH, Names,
    Outlet, PREDICTIONS, STATS, Stage, StageReport, WINDOWS, Wake,
};
use crate::reject::{Reason, Rejecter};

/// Why infer does not forecast a window it received.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WindowRejection {
    #[error(transparent)]
    Payload(#[from] MsgError),
    #[error(
        "observation length {found}, the stage serves windows of {expected} (the first window's or the model's)"
    )]
    ObsLen { found: u16, expected: usize },
    #[error("observation length {0}: fewer than 2 observed steps")]
    TooShort(u16),
}

impl WindowRejection {
    /// The counter it goes to.
    pub fn reason(&self) -> Reason {
        match self {
            WindowRejection::Payload(e) => e.reason(),
            WindowRejection::ObsLen { .. } | WindowRejection::TooShort(_) => {
                Reason::ObservationLength
            }
        }
    }
}

/// The checks a window passes before it is batched: [`Window::validate`], then an
/// observation length of at least 2 steps that the forecaster takes (`want`, `None`:
/// any).
pub fn check_window(w: &Window, want: Option<usize>) -> Result<(), WindowRejection> {
    w.validate()?;
    if let Some(expected) = want
        && expected != w.obs_len as usize
    {
        return Err(WindowRejection::ObsLen {
            found: w.obs_len,
            expected,
        });
    }
    if w.obs_len < 2 {
        return Err(WindowRejection::TooShort(w.obs_len));
    }
    Ok(())
}

/// Why a forecaster failed on a batch.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ForecastError {
    /// The outputs do not match the windows one to one.
    #[error("forecaster {name}: {windows} windows but {outputs} outputs")]
    Outputs {
        name: &'static str,
        windows: usize,
        outputs: usize,
    },
    /// `k` or `pred_len` beyond what a [`Prediction`] holds.
    #[error("forecaster {name}: k {k} / pred_len {pred_len} out of range")]
    Range {
        name: &'static str,
        k: usize,
        pred_len: usize,
    },
    /// The model forecasts another horizon than the stage asks for.
    #[error("forecaster {name}: the model forecasts {model} steps, the stage asks for {asked}")]
    Horizon {
        name: &'static str,
        model: usize,
        asked: usize,
    },
    /// A window without an observed frame.
    #[error("forecaster {name}: window with obs_len 0")]
    NoObservation { name: &'static str },
    /// A window's payload does not read.
    #[error("forecaster {name}: {source}")]
    Window {
        name: &'static str,
        #[source]
        source: MsgError,
    },
    /// A window's agent has a class code no [`kigan_data::AgentClass`] has.
    #[error("forecaster {name}: agent {id} has unknown class code {code}")]
    Class {
        name: &'static str,
        id: u32,
        code: u8,
    },
    /// The windows do not make a model batch.
    #[error("forecaster {name}: {source}")]
    Batch {
        name: &'static str,
        #[source]
        source: BatchError,
    },
    /// The model's forward pass failed.
    #[error("forecaster {name}: {source}")]
    Predict {
        name: &'static str,
        #[source]
        source: PredictError,
    },
}

/// Something that forecasts K futures for every agent of a batch of windows.
///
/// The stage's side of a forecast: it reads the loaned `Window` payloads and writes
/// the loaned `Prediction`s in place. The computation behind it lives once in
/// `kigan_model`: the KI-GAN forecaster hands a `HostBatch` to
/// [`kigan_model::Predictor`], and [`ConstantVelocity`] writes
/// [`kigan_model::baseline::constant_velocity_step`] straight into the payload (the
/// function behind `kigan eval --baseline cv` and the metrics stage's shadow score),
/// so the v0 path copies no scene.
///
/// `windows[i]` has passed [`Window::agents`]; `out[i]` is the prediction for it, with
/// header, ids, classes, `k` and `pred_len` already set by the stage and every field
/// before the positions zeroed; the positions hold what the shared-memory slot last
/// carried. The forecaster writes every `out[i].positions[s][a][t]` for `s < k`,
/// `a <` the window's agent count, `t < pred_len`: absolute (x, y) metres (readers
/// read no other entry).
pub trait Forecaster: Send {
    /// Model version (0 = constant-velocity baseline; checkpoints count up).
    fn version(&self) -> u64;
    /// Name for logs.
    fn name(&self) -> &'static str;
    /// Forecasts a batch in place.
    fn predict(
        &mut self,
        windows: &[&Window],
        k: usize,
        pred_len: usize,
        out: &mut [&mut Prediction],
    ) -> Result<(), ForecastError>;
}

/// The argument checks every [`Forecaster::predict`] makes: one output per window, `k`
/// and `pred_len` within the payload's capacity.
pub fn check_args(
    name: &'static str,
    windows: usize,
    outputs: usize,
    k: usize,
    pred_len: usize,
) -> Result<(), ForecastError> {
    if windows != outputs {
        return Err(ForecastError::Outputs {
            name,
            windows,
            outputs,
        });
    }
    if k == 0 || k > MAX_K || pred_len == 0 || pred_len > MAX_PRED {
        return Err(ForecastError::Range { name, k, pred_len });
    }
    Ok(())
}

/// The constant-velocity baseline: last observed position + last observed (vx, vy) ×
/// elapsed time, the same for all K samples.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConstantVelocity {
    /// Seconds per data frame.
    pub dt_s: f64,
}

impl ConstantVelocity {
    /// The forecast of one agent at step `t` (0-based) from its last observed state
    /// `[x, y, vx, vy, ..]`: [`constant_velocity_step`], the formula of `kigan eval
    /// --baseline cv` and of the metrics stage's shadow score.
    pub fn at(last: &[f32; 6], t: usize, dt_s: f64) -> [f32; 2] {
        constant_velocity_step([last[0], last[1]], [last[2], last[3]], t, dt_s as f32)
    }
}

impl Forecaster for ConstantVelocity {
    fn version(&self) -> u64 {
        0
    }

    fn name(&self) -> &'static str {
        "constant-velocity"
    }

    fn predict(
        &mut self,
        windows: &[&Window],
        k: usize,
        pred_len: usize,
        out: &mut [&mut Prediction],
    ) -> Result<(), ForecastError> {
        let name = "constant-velocity";
        check_args(name, windows.len(), out.len(), k, pred_len)?;
        for (w, p) in windows.iter().zip(out.iter_mut()) {
            let agents = w
                .agents()
                .map_err(|source| ForecastError::Window { name, source })?;
            let obs = w.obs_len as usize;
            if obs == 0 {
                return Err(ForecastError::NoObservation { name });
            }
            for (a, agent) in agents.iter().enumerate() {
                let last = &agent.obs[obs - 1];
                for t in 0..pred_len {
                    let xy = ConstantVelocity::at(last, t, self.dt_s);
                    for s in 0..k {
                        p.positions[s][a][t] = xy;
                    }
                }
            }
        }
        Ok(())
    }
}

/// Settings of the infer stage.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct InferConfig {
    pub k: usize,
    pub pred_len: usize,
    pub max_batch: usize,
    /// Where the model runs: `cpu` (ndarray) or `cuda` (builds with `--features
    /// cuda`). The baseline always runs on the host.
    pub device: String,
    /// Seconds per data frame.
    pub dt_s: f64,
    pub prefix: String,
    pub delivery: Delivery,
    /// Checkpoint root to watch (or one checkpoint folder); `None`: baseline only.
    pub checkpoint: Option<PathBuf>,
    /// Noise seed of the model's samples.
    pub seed: u64,
    /// How often the checkpoint folder is rescanned without an announcement.
    pub rescan: Duration,
    /// Matrix-product precision on the GPU (exact f32 by default).
    pub matmul: MatmulPrecision,
    /// Live delivery only: also forecast windows that a newer window of the same
    /// recording has already overtaken. By default (`false`) a stage that falls behind
    /// forecasts only the newest frame of each recording among the windows waiting and
    /// releases the older ones unread (counted as `superseded`), so that its latency
    /// stays about one forward pass instead of growing with the queue. Lossless
    /// delivery always forecasts every window.
    pub serve_stale: bool,
    /// Which newer checkpoints replace the serving model.
    pub promote: reload::Promote,
    /// Checkpoints pool over each agent's this many nearest agents (`None`: as each
    /// checkpoint says).
    #[serde(default)]
    pub neighbours: Option<usize>,
    /// Under resending delivery (a lossless run with restarts): every window gets an
    /// answer, one with no agents for a window passed over (rejected, or in a batch the
    /// forecaster failed on), so that metrics can acknowledge each one.
    #[serde(default)]
    pub resend: bool,
    /// More runs (intersections) this stage serves beside `prefix`, by their service
    /// prefixes: the windows of every prefix go into the same batches, one forward over
    /// all, and each prediction goes back on its own prefix's channel.
    #[serde(default)]
    pub more_prefixes: Vec<String>,
    /// Publish on `<prefix>/forecasts`, where an edge box's guard (`crate::guard`)
    /// takes them and answers with constant velocity what does not come back in time,
    /// instead of on `<prefix>/predictions`.
    #[serde(default)]
    pub publish_forecasts: bool,
}

impl Default for InferConfig {
    fn default() -> Self {
        InferConfig {
            k: 20,
            pred_len: 12,
            max_batch: 16,
            device: "cpu".into(),
            dt_s: SIND_DT_S,
            prefix: ipc::default_prefix(),
            delivery: Delivery::Lossy,
            checkpoint: None,
            seed: 0,
            rescan: Duration::from_secs(2),
            matmul: MatmulPrecision::Exact,
            serve_stale: false,
            promote: reload::Promote::BestVal,
            neighbours: None,
            resend: false,
            more_prefixes: Vec::new(),
            publish_forecasts: false,
        }
    }
}

impl InferConfig {
    /// Whether windows overtaken by a newer one of their recording are skipped.
    pub fn skips_stale(&self) -> bool {
        !self.serve_stale && self.delivery == Delivery::Lossy
    }

    /// Every service prefix served: `prefix`, then `more_prefixes`.
    pub fn prefixes(&self) -> impl Iterator<Item = &str> {
        std::iter::once(self.prefix.as_str()).chain(self.more_prefixes.iter().map(String::as_str))
    }
}

/// Most windows one drain of the input takes while skipping stale ones, so that a
/// producer faster than the drain cannot keep the stage from forecasting.
const MAX_DRAIN: usize = 4 * MAX_BATCH;

/// After `batch.push(new)`: removes what the new window makes stale, or the new window
/// itself when the batch already holds a newer frame of its stream. `key` gives a
/// window's `(stream, frame)` (the stream: its prefix and recording); the parts of one
/// frame share it and stay together. Returns how many windows were removed (dropped,
/// which releases a borrowed sample).
fn supersede<T, S: PartialEq>(batch: &mut Vec<T>, key: impl Fn(&T) -> (S, u32)) -> u64 {
    let Some(new) = batch.last() else {
        return 0;
    };
    let (rec, frame) = key(new);
    let newest = batch
        .iter()
        .filter(|w| key(w).0 == rec)
        .map(|w| key(w).1)
        .max()
        .unwrap_or(frame);
    let before = batch.len();
    batch.retain(|w| {
        let (r, f) = key(w);
        r != rec || f == newest
    });
    (before - batch.len()) as u64
}

/// Why infer failed.
#[derive(Debug, thiserror::Error)]
pub enum InferError {
    #[error("infer: --k {0} is out of range (1..={MAX_K})")]
    K(usize),
    #[error("infer: --pred {0} is out of range (1..={MAX_PRED})")]
    PredLen(usize),
    #[error("infer: --max-batch {0} is out of range (1..={MAX_BATCH})")]
    MaxBatch(usize),
    #[error("infer: --dt-s {0} must be positive")]
    Dt(f64),
    #[error("infer: service prefix {0:?} (number {1} of those served) is served twice")]
    Prefix(String, usize),
    #[error("infer: device {0:?} is not available{1}")]
    Device(String, &'static str),
    #[error("infer: {0}")]
    Forecast(#[from] ForecastError),
    #[error("infer: {0}")]
    Ipc(#[from] IpcError),
}

/// What infer did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct InferSummary {
    pub windows_received: u64,
    pub windows_dropped: u64,
    pub windows_rejected: u64,
    pub predictions_published: u64,
    pub batches: u64,
    pub largest_batch: u64,
    pub model_version: u64,
    /// Checkpoints taken into service while running / rejected.
    pub reloads: u64,
    pub reload_failures: u64,
    /// Checkpoints found but not promoted (a worse validation score).
    pub reload_skipped: u64,
    /// Windows skipped because a newer one of the same recording was waiting.
    pub windows_superseded: u64,
    #[serde(skip)]
    pub ending: Option<Ending>,
}

/// One run (intersection) the stage serves: its windows in, its predictions and its
/// stage report out, under its own service prefix.
struct Lane {
    predictions: Outlet<Prediction>,
    stats: Outlet<StageReport>,
    report: StageReport,
    rejecter: Rejecter,
    /// The end of stream's recording and sequence number, once received.
    eos: Option<(u32, u64)>,
    /// Under resending delivery: the one publisher whose windows are answered.
    source: Option<iceoryx2::identifiers::UniquePublisherId>,
    /// The report and the end of stream have gone out.
    ended: bool,
    /// Nothing more waiting in this drain.
    drained: bool,
}

impl Lane {
    /// Opens the prefix's ports: its windows' inlet, and the lane with its outlets.
    fn open(
        node: &iceoryx2::prelude::Node<ipc::Ipc>,
        prefix: &str,
        delivery: Delivery,
        output: &ChannelSpec,
    ) -> Result<(Inlet<Window>, Lane), IpcError> {
        let names = Names::new(prefix);
        let windows = Inlet::<Window>::open(node, &names, &WINDOWS)?;
        let predictions = Outlet::<Prediction>::open(node, &names, output, delivery)?;
        let stats = Outlet::<StageReport>::open(node, &names, &STATS, Delivery::Lossless)?;
        predictions.connect(ipc::CONNECT_TIMEOUT)?;
        stats.connect(ipc::CONNECT_TIMEOUT)?;
        Ok((
            windows,
            Lane {
                predictions,
                stats,
                report: StageReport::new(Stage::Infer),
                rejecter: Rejecter::new("infer", "window"),
                eos: None,
                source: None,
                ended: false,
                drained: false,
            },
        ))
    }

    /// Sends the stage report and the end of stream (`version`: the serving model's).
    fn end(
        &mut self,
        windows: &Inlet<Window>,
        version: u64,
        stopped: bool,
    ) -> Result<(), IpcError> {
        self.ended = true;
        let report = &mut self.report;
        report.dropped = windows.dropped();
        report.joined_after = windows.joined_after();
        report.discarded = self.predictions.discarded();
        report.complete = u32::from(self.eos.is_some());
        report.ended_ns = now_ns();
        windows.finish()?;
        if let Err(e) = self.stats.send_value(report) {
            tracing::warn!(error = %e, "infer: cannot publish the stage report");
        }
        ipc::send_prediction_eos(&mut self.predictions, self.eos, version, stopped, "infer")
    }
}

impl StageReport {
    /// Takes the stage-wide counts of infer's `shared` report: the largest batch and the
    /// checkpoints reloaded, failed and skipped.
    fn merge_stage_counts(&mut self, shared: &StageReport) {
        self.extra = shared.extra;
        self.reloads = shared.reloads;
        self.reload_failures = shared.reload_failures;
        self.reload_skipped = shared.reload_skipped;
    }
}

/// The infer stage with its ports open.
pub struct Infer {
    cfg: InferConfig,
    forecaster: Box<dyn Forecaster>,
    reloader: Option<reload::Reloader>,
    /// A broken initial checkpoint (counted in the report).
    initial_failures: u64,
    /// The observed frames of the windows served (from the first window or
    /// checkpoint; shared with the loader thread).
    obs: model::ObsLen,
    node: iceoryx2::prelude::Node<ipc::Ipc>,
    /// The windows of each prefix served, `cfg.prefix` first.
    windows: Vec<Inlet<Window>>,
    /// The rest of each prefix's ports and counts, in the same order.
    lanes: Vec<Lane>,
}

impl std::fmt::Debug for Infer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Infer")
            .field("cfg", &self.cfg)
            .field("forecaster", &self.forecaster.name())
            .finish()
    }
}

/// What is asked of the stage after one pass over the waiting windows.
enum Pass {
    Go,
    Stop(i32),
}

impl Infer {
    /// Validates the settings, opens the ports and announces readiness.
    pub fn new(cfg: InferConfig, forecaster: Box<dyn Forecaster>) -> Result<Infer, InferError> {
        if cfg.k == 0 || cfg.k > MAX_K {
            return Err(InferError::K(cfg.k));
        }
        if cfg.pred_len == 0 || cfg.pred_len > MAX_PRED {
            return Err(InferError::PredLen(cfg.pred_len));
        }
        if cfg.max_batch == 0 || cfg.max_batch > MAX_BATCH {
            return Err(InferError::MaxBatch(cfg.max_batch));
        }
        if !(cfg.dt_s.is_finite() && cfg.dt_s > 0.0) {
            return Err(InferError::Dt(cfg.dt_s));
        }
        let prefixes: Vec<&str> = cfg.prefixes().collect();
        if let Some((i, p)) = prefixes.iter().enumerate().find(|(i, p)| {
            prefixes[..*i]
                .iter()
                .any(|q| Names::new(q).prefix() == Names::new(p).prefix())
        }) {
            return Err(InferError::Prefix(p.to_string(), i));
        }
        let cuda = cfg.device.eq_ignore_ascii_case("cuda");
        if !cfg.device.eq_ignore_ascii_case("cpu") && !cuda {
            return Err(InferError::Device(cfg.device.clone(), " (cpu or cuda)"));
        }
        if cuda && !cfg!(feature = "cuda") {
            return Err(InferError::Device(
                cfg.device.clone(),
                ": this build has no CUDA backend (build with --features cuda)",
            ));
        }
        let mut forecaster = forecaster;
        let mut reloader = None;
        let mut initial_failures = 0;
        let obs = model::ObsLen::unknown();
        if let Some(source) = &cfg.checkpoint {
            let spec = model::ModelSpec {
                source: source.clone(),
                device: cfg.device.clone(),
                seed: cfg.seed,
                obs_len: obs.clone(),
                pred_len: cfg.pred_len,
                dt_s: cfg.dt_s,
                k: cfg.k,
                matmul: cfg.matmul,
                neighbours: cfg.neighbours,
                max_batch: cfg.max_batch,
            };
            let mut failed = None;
            let mut serving = reload::Serving::BASELINE;
            match reload::initial(&spec) {
                Ok(Some((m, val_ade))) => {
                    tracing::info!(
                        version = m.version(),
                        dir = %source.display(),
                        device = cfg.device,
                        val_ade = ?val_ade,
                        "infer: serving a checkpoint from the start"
                    );
                    serving = reload::Serving {
                        version: m.version(),
                        val_ade,
                    };
                    forecaster = m;
                }
                Ok(None) => tracing::info!(
                    dir = %source.display(),
                    "infer: no checkpoint yet; serving {} (version {}) until one arrives",
                    forecaster.name(),
                    forecaster.version()
                ),
                Err((version, e)) => {
                    tracing::warn!(error = %e, "infer: the initial checkpoint is not usable; serving the baseline");
                    initial_failures = 1;
                    failed = Some(version);
                }
            }
            reloader = Some(reload::Reloader::spawn(
                spec,
                reload::Watch {
                    prefix: Some(cfg.prefix.clone()),
                    serving,
                    failed,
                    rescan: cfg.rescan,
                    promote: cfg.promote,
                },
            ));
        }
        ipc::stop::install().map_err(IpcError::from)?;
        let node = ipc::node("kigan-infer")?;
        let (mut windows, mut lanes) = (Vec::new(), Vec::new());
        for prefix in cfg.prefixes() {
            let output = if cfg.publish_forecasts {
                &FORECASTS
            } else {
                &PREDICTIONS
            };
            let (w, lane) = Lane::open(&node, prefix, cfg.delivery, output)?;
            windows.push(w);
            lanes.push(lane);
        }
        for prefix in cfg.prefixes() {
            ipc::announce_ready(&node, &Names::new(prefix), Stage::Infer)?;
        }
        Ok(Infer {
            cfg,
            forecaster,
            reloader,
            initial_failures,
            obs,
            node,
            windows,
            lanes,
        })
    }

    /// Runs until the end of stream of every prefix served (or a stop request).
    pub fn run(mut self) -> Result<InferSummary, InferError> {
        // Stage-wide counts (batches, the largest, reloads): each prefix's report carries
        // them beside its own.
        let mut shared = StageReport::new(Stage::Infer);
        shared.reload_failures = self.initial_failures;
        let ws = ipc::waitset()?;
        let stop_waker = ipc::stop::waker().map_err(IpcError::from)?;
        // Out of `self`: the wait set borrows their listeners while the stage runs.
        let windows = std::mem::take(&mut self.windows);
        let mut _guards = Vec::with_capacity(windows.len() + 1);
        for w in &windows {
            _guards.push(
                ws.attach_notification(w.listener())
                    .map_err(|e| IpcError::WaitSet(e.into()))?,
            );
        }
        _guards.push(
            ws.attach_notification(&stop_waker)
                .map_err(|e| IpcError::WaitSet(e.into()))?,
        );
        tracing::info!(
            input = windows[0].name(),
            output = self.lanes[0].predictions.name(),
            more_prefixes = ?self.cfg.more_prefixes,
            forecaster = self.forecaster.name(),
            version = self.forecaster.version(),
            k = self.cfg.k,
            pred_len = self.cfg.pred_len,
            max_batch = self.cfg.max_batch,
            "infer starting"
        );
        let mut stopped = None;
        let mut batch = Vec::with_capacity(self.cfg.max_batch);
        while self.lanes.iter().any(|l| !l.ended) {
            if let Wake::Stop(s) = ipc::wait_once(&ws, None, |_| CallbackProgression::Continue)? {
                stopped = Some(s);
                break;
            }
            for (w, lane) in windows.iter().zip(&self.lanes) {
                w.clear_wakeups()?;
                lane.stats.drop_stale_connections();
            }
            if let Pass::Stop(s) = self.pass(&windows, &mut batch, &mut shared)? {
                stopped = Some(s);
                break;
            }
        }
        drop(batch);
        if self.lanes.iter().any(|l| !l.ended) {
            // Stopped: checkpoints judged after the last batch still count.
            take_reloads(
                self.reloader.as_ref(),
                &mut self.forecaster,
                &mut shared,
                true,
            );
        }
        let version = self.forecaster.version();
        for (w, lane) in windows.iter().zip(&mut self.lanes) {
            if !lane.ended {
                lane.report.merge_stage_counts(&shared);
                lane.end(w, version, stopped.is_some())?;
            }
        }
        if stopped.is_none() {
            for lane in &self.lanes {
                lane.predictions.finish(&self.node, LINGER)?;
                lane.stats.finish(&self.node, LINGER)?;
            }
        }
        let sum = |f: fn(&StageReport) -> u64| self.lanes.iter().map(|l| f(&l.report)).sum::<u64>();
        let complete = self.lanes.iter().all(|l| l.eos.is_some());
        let summary = InferSummary {
            windows_received: sum(|r| r.received),
            windows_dropped: sum(|r| r.dropped),
            windows_rejected: sum(|r| r.rejected),
            predictions_published: sum(|r| r.published),
            batches: shared.groups,
            largest_batch: shared.extra,
            model_version: version,
            reloads: shared.reloads,
            reload_failures: shared.reload_failures,
            reload_skipped: shared.reload_skipped,
            windows_superseded: sum(|r| r.superseded),
            ending: Some(match stopped {
                None if complete => Ending::Complete,
                None => Ending::Stopped(0),
                Some(s) => Ending::Stopped(s),
            }),
        };
        tracing::info!(?summary, "infer done");
        Ok(summary)
    }

    /// Forecasts what waits, batch by batch (each batch takes one window of each prefix
    /// in turn), until nothing does; ends each prefix whose end of stream came.
    fn pass(
        &mut self,
        windows: &[Inlet<Window>],
        batch: &mut Vec<(usize, iceoryx2::sample::Sample<ipc::Ipc, Window, ()>)>,
        shared: &mut StageReport,
    ) -> Result<Pass, InferError> {
        let skip_stale = self.cfg.skips_stale();
        let max_drain = MAX_DRAIN * self.lanes.len();
        loop {
            batch.clear();
            for lane in &mut self.lanes {
                lane.drained = lane.eos.is_some();
            }
            let mut drained = 0;
            'fill: while batch.len() < self.cfg.max_batch && drained < max_drain {
                let mut took = false;
                for (li, inlet) in windows.iter().enumerate() {
                    if batch.len() >= self.cfg.max_batch || drained >= max_drain {
                        break 'fill;
                    }
                    let lane = &mut self.lanes[li];
                    if lane.drained {
                        continue;
                    }
                    drained += 1;
                    let Some(sample) = inlet.receive()? else {
                        lane.drained = true;
                        continue;
                    };
                    took = true;
                    let w = sample.payload();
                    if self.cfg.resend {
                        // Acknowledgements go by sequence number: only the producer's
                        // windows may be answered (the first publisher heard from).
                        let from = sample.header().publisher_id();
                        match &lane.source {
                            None => lane.source = Some(from),
                            Some(s) if *s != from => {
                                lane.report.received += 1;
                                lane.rejecter.reject(
                                    &mut lane.report,
                                    Reason::ForeignPublisher,
                                    1,
                                    inlet.name(),
                                    &w.header,
                                    &"a window from a second publisher under resending delivery",
                                );
                                continue;
                            }
                            Some(_) => {}
                        }
                    }
                    if w.end_of_stream != 0 {
                        lane.eos = Some((w.header.recording, w.header.seq));
                        lane.drained = true;
                        continue;
                    }
                    lane.report.received += 1;
                    // Every model taken into service has set it (or refused to load).
                    let expected = self.obs.get();
                    match check_window(w, expected) {
                        Ok(()) => {
                            if expected.is_none() {
                                self.obs.pin(w.obs_len as usize);
                            }
                            batch.push((li, sample));
                            if skip_stale {
                                lane.report.superseded += supersede(batch, |(l, s)| {
                                    let h = &s.payload().header;
                                    ((*l, h.recording), h.frame)
                                });
                            }
                        }
                        Err(e) => {
                            lane.rejecter.reject(
                                &mut lane.report,
                                e.reason(),
                                1,
                                inlet.name(),
                                &w.header,
                                &e,
                            );
                            if self.cfg.resend {
                                let v = self.forecaster.version();
                                match pass_over(&mut lane.predictions, w, v) {
                                    Ok(()) => lane.predictions.wake()?,
                                    Err(IpcError::Stopped(s, _)) => return Ok(Pass::Stop(s)),
                                    Err(e) => return Err(e.into()),
                                }
                            }
                        }
                    }
                }
                if !took {
                    break;
                }
            }
            if !batch.is_empty() {
                take_reloads(self.reloader.as_ref(), &mut self.forecaster, shared, false);
                match serve(self.forecaster.as_mut(), &mut self.lanes, &self.cfg, batch) {
                    Ok(()) => {
                        shared.groups += 1;
                        shared.extra = shared.extra.max(batch.len() as u64);
                    }
                    Err(InferError::Ipc(IpcError::Stopped(s, _))) => return Ok(Pass::Stop(s)),
                    // Every window passed its checks, yet the forecaster failed: the
                    // batch is not answered, the stage goes on with the next one.
                    Err(InferError::Forecast(e)) => {
                        let v = self.forecaster.version();
                        for (li, lane) in self.lanes.iter_mut().enumerate() {
                            let mine: Vec<&Window> = batch
                                .iter()
                                .filter(|(l, _)| *l == li)
                                .map(|(_, s)| s.payload())
                                .collect();
                            let Some(first) = mine.first() else { continue };
                            lane.rejecter.reject(
                                &mut lane.report,
                                Reason::ForecastFailed,
                                mine.len() as u64,
                                windows[li].name(),
                                &first.header,
                                &e,
                            );
                            if self.cfg.resend {
                                for w in &mine {
                                    match pass_over(&mut lane.predictions, w, v) {
                                        Ok(()) => {}
                                        Err(IpcError::Stopped(s, _)) => return Ok(Pass::Stop(s)),
                                        Err(e) => return Err(e.into()),
                                    }
                                }
                                lane.predictions.wake()?;
                            }
                        }
                    }
                    Err(e) => return Err(e),
                }
            }
            // A prefix whose end of stream came is done once its last windows are served.
            let ending: Vec<usize> = (0..self.lanes.len())
                .filter(|&i| self.lanes[i].eos.is_some() && !self.lanes[i].ended)
                .collect();
            if !ending.is_empty() {
                let last = self.lanes.iter().filter(|l| !l.ended).count() == ending.len();
                // Checkpoints judged after the last batch still count (none is swapped in
                // then).
                take_reloads(self.reloader.as_ref(), &mut self.forecaster, shared, last);
                let version = self.forecaster.version();
                for i in ending {
                    let lane = &mut self.lanes[i];
                    lane.report.merge_stage_counts(shared);
                    match lane.end(&windows[i], version, false) {
                        Ok(()) => {}
                        Err(IpcError::Stopped(s, _)) => return Ok(Pass::Stop(s)),
                        Err(e) => return Err(e.into()),
                    }
                }
            }
            if batch.is_empty() {
                return Ok(Pass::Go);
            }
        }
    }
}

/// Answers `w` with no forecast (see [`ipc::mark_prediction_passed_over`]), without
/// waking metrics.
fn pass_over(
    predictions: &mut Outlet<Prediction>,
    w: &Window,
    version: u64,
) -> Result<(), IpcError> {
    let mut p = predictions.loan_prefix_zeroed(std::mem::offset_of!(Prediction, positions))?;
    let out = p.payload_mut();
    out.header = w.header;
    out.header.layout_version = LAYOUT_VERSION;
    out.stamps = w.stamps;
    out.stamps.infer_start_ns = now_ns();
    out.stamps.infer_end_ns = out.stamps.infer_start_ns;
    out.model_version = version;
    out.window_seq = w.header.seq;
    out.part = w.part;
    ipc::mark_prediction_passed_over(out);
    predictions.send_quiet(p)?;
    Ok(())
}

/// Swaps in what the loader thread has ready (called between batches) and counts what
/// it rejected or skipped. `at_end`: after the last batch; a model ready now served
/// nothing and is neither swapped in nor counted.
fn take_reloads(
    reloader: Option<&reload::Reloader>,
    forecaster: &mut Box<dyn Forecaster>,
    report: &mut StageReport,
    at_end: bool,
) {
    let Some(r) = reloader else { return };
    while let Some(ev) = r.take() {
        match ev {
            reload::Reload::Ready(m) if at_end => {
                tracing::info!(
                    version = m.version(),
                    "infer: a checkpoint loaded after the last window is not swapped in"
                );
            }
            reload::Reload::Ready(m) => {
                report.reloads += 1;
                tracing::info!(
                    from = forecaster.name(),
                    from_version = forecaster.version(),
                    to = m.name(),
                    to_version = m.version(),
                    "infer: forecaster replaced"
                );
                *forecaster = m;
            }
            reload::Reload::Failed { version, error } => {
                report.reload_failures += 1;
                tracing::warn!(
                    version,
                    error = %error,
                    serving = forecaster.version(),
                    "infer: checkpoint ignored, the serving model stays"
                );
            }
            reload::Reload::Unreadable { error } => {
                report.reload_failures += 1;
                tracing::warn!(
                    error = %error,
                    serving = forecaster.version(),
                    "infer: checkpoint folder unreadable, the serving model stays"
                );
            }
            reload::Reload::Skipped {
                version,
                val_ade,
                serving,
            } => {
                report.reload_skipped += 1;
                let show = |v: Option<f64>| v.map_or("unknown".to_string(), |v| format!("{v:.4}"));
                tracing::warn!(
                    "infer: checkpoint v{version} not promoted: validation minADE {} against {} of the serving v{} (--promote latest takes every checkpoint)",
                    show(val_ade),
                    show(serving.val_ade),
                    serving.version
                );
            }
        }
    }
}

fn serve(
    forecaster: &mut dyn Forecaster,
    lanes: &mut [Lane],
    cfg: &InferConfig,
    batch: &[(usize, iceoryx2::sample::Sample<ipc::Ipc, Window, ()>)],
) -> Result<(), InferError> {
    let start_ns = now_ns();
    let (k, pred_len) = (cfg.k, cfg.pred_len);
    let version = forecaster.version();
    let mut loans = Vec::with_capacity(batch.len());
    for (li, s) in batch {
        let w = s.payload();
        // Everything before the positions is zeroed; of the positions, the forecaster
        // writes every entry the header declares valid and nothing else is read.
        let mut p = lanes[*li]
            .predictions
            .loan_prefix_zeroed(std::mem::offset_of!(Prediction, positions))?;
        let out = p.payload_mut();
        out.header = w.header;
        out.stamps = w.stamps;
        out.stamps.infer_start_ns = start_ns;
        out.model_version = version;
        out.window_seq = w.header.seq;
        out.k = k as u16;
        out.pred_len = pred_len as u16;
        out.part = w.part;
        out.parts = w.parts.max(1);
        // Checked when the batch was built.
        let agents = w.agents().map_err(|source| ForecastError::Window {
            name: "infer",
            source,
        })?;
        for (i, a) in agents.iter().enumerate() {
            out.ids[i] = a.id;
            out.classes[i] = a.class;
        }
        loans.push(p);
    }
    {
        let windows: Vec<&Window> = batch.iter().map(|(_, s)| s.payload()).collect();
        let mut outs: Vec<&mut Prediction> = loans.iter_mut().map(|p| p.payload_mut()).collect();
        forecaster.predict(&windows, k, pred_len, &mut outs)?;
    }
    let end_ns = now_ns();
    for ((li, s), mut p) in batch.iter().zip(loans) {
        p.payload_mut().stamps.infer_end_ns = end_ns;
        let lane = &mut lanes[*li];
        lane.predictions.send_quiet(p)?;
        lane.report.published += 1;
        lane.report.agents += s.payload().header.agent_count as u64;
    }
    for (li, lane) in lanes.iter_mut().enumerate() {
        if batch.iter().any(|(l, _)| *l == li) {
            lane.predictions.wake()?;
            lane.report.groups += 1;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Pushes `(recording, frame)` windows one by one as the drain does; returns what is
    /// left and how many were superseded.
    fn drain(windows: &[(u32, u32)]) -> (Vec<(u32, u32)>, u64) {
        let mut batch = Vec::new();
        let mut superseded = 0;
        for w in windows {
            batch.push(*w);
            superseded += supersede(&mut batch, |w| *w);
        }
        (batch, superseded)
    }

    #[test]
    fn only_the_newest_frame_of_each_recording_is_kept() {
        let (kept, n) = drain(&[(1, 10), (1, 11), (2, 5), (1, 12), (2, 6)]);
        assert_eq!(kept, vec![(1, 12), (2, 6)]);
        assert_eq!(n, 3);
    }

    #[test]
    fn parts_of_the_newest_frame_stay_together() {
        // Frame 11 of recording 1 was split into two parts; both are kept.
        let (kept, n) = drain(&[(1, 10), (1, 10), (1, 11), (1, 11)]);
        assert_eq!(kept, vec![(1, 11), (1, 11)]);
        assert_eq!(n, 2);
    }

    #[test]
    fn a_late_older_window_is_the_one_dropped() {
        let (kept, n) = drain(&[(1, 12), (1, 11)]);
        assert_eq!(kept, vec![(1, 12)]);
        assert_eq!(n, 1);
    }

    #[test]
    fn a_stage_that_keeps_up_skips_nothing() {
        // One window per drain: nothing to supersede.
        for f in 0..5 {
            assert_eq!(drain(&[(1, f)]), (vec![(1, f)], 0));
        }
    }

    #[test]
    fn windows_are_checked_before_they_are_batched() {
        use kigan_wire::msg::Header;
        let mut w: Box<Window> = bytemuck::zeroed_box();
        w.header = Header::new(0, 0, 5, 1, 0.0);
        w.obs_len = 12;
        w.parts = 1;
        assert_eq!(check_window(&w, None), Ok(()));
        assert_eq!(check_window(&w, Some(12)), Ok(()));
        let e = check_window(&w, Some(8)).unwrap_err();
        assert_eq!(e.reason(), Reason::ObservationLength);
        w.agents[0].obs[11][0] = f32::NAN;
        assert_eq!(
            check_window(&w, None).unwrap_err().reason(),
            Reason::NonFinite
        );
        w.agents[0].obs[11][0] = 0.0;
        w.phases[4] = 6;
        assert_eq!(
            check_window(&w, None).unwrap_err().reason(),
            Reason::PhaseCode
        );
        w.phases[4] = 0;
        w.obs_len = 1;
        assert_eq!(check_window(&w, None), Err(WindowRejection::TooShort(1)));
    }

    #[test]
    fn lossless_delivery_never_skips() {
        let mut cfg = InferConfig::default();
        assert!(cfg.skips_stale());
        cfg.serve_stale = true;
        assert!(!cfg.skips_stale());
        cfg.serve_stale = false;
        cfg.delivery = Delivery::Lossless;
        assert!(!cfg.skips_stale());
    }
}
