//! `kigan run`: starts the four stages as separate processes of this very binary and
//! supervises them, so that one command runs the whole live pipeline and the processes
//! still share nothing but iceoryx2 shared memory.
//!
//! Start-up is ordered so that nothing is lost in lossless mode: the consumers
//! (metrics, infer, assemble) start first, each announces on `<prefix>/ready` once its
//! subscribers exist, and only then does replay start publishing. The launcher waits
//! for children with a waitset on two self-pipes (SIGCHLD, SIGINT/SIGTERM), never by
//! polling. A stage that dies or exits non-zero before the run is over is named; what
//! happens next is the [`Restart`] policy. Under [`Restart::Never`] the others get
//! SIGTERM (SIGKILL after a grace period) and the run fails. Under
//! [`Restart::OnFailure`] (live delivery only) the stage is started again after a
//! backoff, within a restart budget per stage, while the other stages keep running (a
//! replay resumes after the last frame it published); see [`Restart`] for what a restart
//! cannot bring back. Ctrl-C / SIGTERM to the launcher is forwarded to every child (a
//! second one escalates to SIGKILL); metrics still writes its partial report, which is
//! printed. Children get
//! `PR_SET_PDEATHSIG` so that they do not outlive a killed launcher. Stale shared
//! memory of dead nodes is removed before and after the run.
//!
//! With a trainer, how it starts is the caller's choice ([`TrainStart`]): continue a
//! checkpoint folder that already holds a model (`--resume`), fine-tune a given model
//! (`--init-from`), or train from scratch; [`train_start`] picks the first that applies.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use iceoryx2::prelude::CallbackProgression;

use std::cell::Cell;
use std::rc::Rc;

use kigan_wire::msg::Frame;

use crate::assemble::AssembleConfig;
use crate::infer::InferConfig;
use crate::ipc::{self, Delivery, FRAMES, Inlet, IpcError, Names, ReadyListener, Stage, stop};
use crate::metrics::{MetricsConfig, MetricsReport, StageEntry};
use crate::plan::{PLAN_VERSION, PlanError, RunPlan};
use crate::replay::{self, ReplayConfig, ReplayError, ResumePoint, Speed};

/// What the launcher does with a stage that dies (or exits non-zero) before the run is
/// over.
///
/// Under [`Restart::OnFailure`] the stage is started again with the same arguments
/// (replay: see below), after `restart_backoff` doubled for each earlier restart of that
/// stage (at most [`MAX_BACKOFF`]), while the other stages keep running; the run fails
/// as under [`Restart::Never`] once a stage has used up its `restart_budget`. The
/// restarted process removes the dead one's iceoryx2 resources when it creates its node
/// (dead-node cleanup), so its ports fit in the services' limits again, and it
/// subscribes to the producers that are still publishing. What it cannot get back, and
/// where it is not restarted:
///
/// * what the dead process held or had queued (infer: the windows in its queue and
///   batch; metrics: every score so far, as the restarted metrics writes the report; the
///   report then says what it joined after, `joined_after`);
/// * a stage is restarted only while the stages it reads from still run (assemble:
///   replay; infer: assemble; metrics: replay and infer): once they ended, their end of
///   stream is gone and a new process would wait for it forever, so the run fails;
/// * replay is restarted after the last frame the launcher saw it publish (the launcher
///   subscribes to `<prefix>/frames` for that under this policy, `FrameWatch`; the new
///   replay gets `--resume-after PASS:FRAME` and is paced from there), so nothing is sent
///   twice; frames the dead replay would have published during the gap are published
///   late, not lost. Once replay has sent its end of stream it is not restarted;
/// * under lossless delivery (`--lossless`) only infer is restarted, and it loses
///   nothing: assemble keeps every window metrics has not acknowledged and sends them
///   again to the new infer, and metrics scores each window once (resending delivery,
///   [`crate::resend`]). Replay, assemble and metrics hold what a new process cannot get
///   back (the frames queued, the windows not yet answered, the scores), so their death
///   fails a lossless run as under [`Restart::Never`].
///
/// A stage that dies before replay has started (while the consumers subscribe) or after a
/// stop was requested fails the run under either policy; so does the trainer, as before
/// (the pipeline keeps serving the last model).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Restart {
    /// Stop every stage and fail the run.
    #[default]
    Never,
    /// Start the stage again, within the budget.
    OnFailure,
}

/// Why a `--restart` value was not understood.
#[derive(Debug, thiserror::Error)]
#[error("unknown restart policy {0:?} (never, on-failure)")]
pub struct RestartParseError(String);

impl std::str::FromStr for Restart {
    type Err = RestartParseError;
    fn from_str(s: &str) -> Result<Restart, RestartParseError> {
        match s.to_ascii_lowercase().as_str() {
            "never" | "no" => Ok(Restart::Never),
            "on-failure" | "on_failure" => Ok(Restart::OnFailure),
            _ => Err(RestartParseError(s.to_string())),
        }
    }
}

impl std::fmt::Display for Restart {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Restart::Never => "never",
            Restart::OnFailure => "on-failure",
        })
    }
}

/// The launcher's own subscription to `<prefix>/frames` under [`Restart::OnFailure`]:
/// the last frame replay published, so that a restarted replay resumes after it.
struct FrameWatch {
    inlet: Inlet<Frame>,
    last: Cell<Option<ResumePoint>>,
    ended: Cell<bool>,
    /// Draining failed; the frames are no longer followed.
    broken: Cell<bool>,
}

impl FrameWatch {
    /// Answers replay's connection handshake and takes every frame waiting; keeps the
    /// newest frame's place. Releases the channel at the end of stream.
    fn drain(&self) {
        if self.ended.get() || self.broken.get() {
            return;
        }
        let r = (|| -> Result<(), IpcError> {
            self.inlet.clear_wakeups()?;
            while let Some(s) = self.inlet.receive()? {
                let f = s.payload();
                if f.end_of_stream != 0 {
                    self.ended.set(true);
                    break;
                }
                self.last.set(Some(ResumePoint {
                    pass: f.header.recording,
                    frame: f.header.frame,
                }));
            }
            if self.ended.get() {
                self.inlet.finish()?;
            }
            Ok(())
        })();
        if let Err(e) = r {
            eprintln!(
                "kigan run: cannot follow the frames any more ({e}); a replay that dies now is not restarted"
            );
            self.broken.set(true);
        }
    }
}

/// The longest wait before a restart.
pub const MAX_BACKOFF: Duration = Duration::from_secs(10);

/// One restart of a stage, as the run report lists it (`restarts`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RestartEvent {
    pub stage: Stage,
    /// The process that died, how it ended and what it used.
    pub pid: i32,
    pub status: String,
    pub usage: Option<Usage>,
    /// Seconds since the launcher started the pipeline when it died.
    pub died_at_s: f64,
    /// The process started in its place (`None`: the run ended before the backoff ran
    /// out).
    pub restarted_pid: Option<i32>,
    /// Seconds from the death to the new process's start.
    pub down_s: Option<f64>,
}

/// Settings of a whole run.
#[derive(Debug, Clone)]
pub struct RunConfig {
    pub data: PathBuf,
    pub lossless: bool,
    /// Live delivery: infer also forecasts windows overtaken by a newer one
    /// (`kigan infer --serve-stale`).
    pub serve_stale: bool,
    pub speed: Speed,
    pub looped: bool,
    pub report: Option<PathBuf>,
    pub k: usize,
    /// Predicted frames (default: the checkpoint's, else the dataset's: 12).
    pub pred_len: Option<usize>,
    pub max_batch: usize,
    /// Observed frames (default: the checkpoint's, else the dataset's: 12 for SinD, 8
    /// for ETH/UCY).
    pub obs_len: Option<usize>,
    pub stride: u32,
    /// Service prefix (default `$KIGAN_PREFIX`, else `kigan/<launcher pid>`).
    pub prefix: Option<String>,
    /// Seconds between metrics' rolling lines (0 = none).
    pub rolling_s: f64,
    /// Where metrics serves the live view ([`MetricsConfig::view`]).
    pub view: Option<String>,
    /// The map it draws ([`MetricsConfig::map`]).
    pub map: Option<PathBuf>,
    /// How long the consumers may take to subscribe.
    pub startup_timeout: Duration,
    /// How long stages get between SIGTERM and SIGKILL.
    pub grace: Duration,
    /// The binary to start (default: this executable).
    pub exe: Option<PathBuf>,
    /// Checkpoint root (or one checkpoint) the infer stage serves and watches.
    pub checkpoint: Option<PathBuf>,
    /// Where the model runs: `cpu` or `cuda`.
    pub device: String,
    /// Matrix-product precision of the infer stage on the GPU.
    pub gpu_matmul: kigan_model::MatmulPrecision,
    /// The infer stage's models pool over each agent's this many nearest agents.
    pub neighbours: Option<usize>,
    /// Noise seed of the model's samples.
    pub seed: u64,
    /// Which newer checkpoints the infer stage takes into service.
    pub promote: crate::infer::reload::Promote,
    /// Also run the trainer (writing into `checkpoint`).
    pub train: Option<TrainSpec>,
    /// What to do with a stage that dies mid-run.
    pub restart: Restart,
    /// Restarts allowed per stage over the run.
    pub restart_budget: u32,
    /// Wait before a stage's first restart; doubled for each later one.
    pub restart_backoff: Duration,
}

/// How the trainer of a run starts.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub enum TrainStart {
    /// A fresh model (the trainer's configuration arguments apply).
    #[default]
    Fresh,
    /// Continue the checkpoint folder's `latest` (`--resume`).
    Resume,
    /// Fine-tune this checkpoint folder's weights with fresh optimizers
    /// (`--init-from DIR`).
    InitFrom(PathBuf),
}

/// How a trainer writing into the checkpoint root `root` starts. A root that already
/// has a `latest` checkpoint is continued, never replaced: [`TrainStart::Resume`] when
/// that checkpoint holds optimizer state, else [`TrainStart::InitFrom`] it (its weights,
/// fresh optimizers; e.g. an installed model shipped without them). Otherwise
/// [`TrainStart::InitFrom`] `model` when one is given, else [`TrainStart::Fresh`].
pub fn train_start(root: &Path, model: Option<&Path>) -> TrainStart {
    use kigan_model::store::{CheckpointDir, LATEST};
    if root.join(LATEST).is_file() {
        return match CheckpointDir::open(root).and_then(|d| d.pointer(LATEST)) {
            Ok(Some((_, dir)))
                if !["optim_g.mpk", "optim_d.mpk"]
                    .iter()
                    .all(|f| dir.join(f).is_file()) =>
            {
                TrainStart::InitFrom(dir)
            }
            // With optimizer state, or a broken pointer the trainer will name.
            _ => TrainStart::Resume,
        };
    }
    match model {
        Some(m) => TrainStart::InitFrom(m.to_path_buf()),
        None => TrainStart::Fresh,
    }
}

/// The trainer process of a run (`kigan run --train`).
#[derive(Debug, Clone, Default)]
pub struct TrainSpec {
    /// A `kigan-train` binary to start; default: this executable's `train`
    /// subcommand (the same trainer, in its own process).
    pub exe: Option<PathBuf>,
    /// Training recordings.
    pub data: Vec<PathBuf>,
    /// Validation recordings (`--val`; none: the trainer's own split of `data`).
    pub val: Vec<PathBuf>,
    /// Extra arguments, appended last (e.g. `--small --checkpoint-every 20`).
    pub args: Vec<String>,
    /// Resume, fine-tune or start fresh.
    pub start: TrainStart,
    /// How long the trainer may take to write its final checkpoint after the
    /// pipeline ended (SIGINT), before it is killed.
    pub grace: Duration,
}

/// The stages' own defaults ([`InferConfig`], [`AssembleConfig`], [`MetricsConfig`]),
/// where a setting is theirs.
impl Default for RunConfig {
    fn default() -> Self {
        let infer = InferConfig::default();
        let assemble = AssembleConfig::default();
        RunConfig {
            data: PathBuf::new(),
            lossless: false,
            serve_stale: infer.serve_stale,
            speed: Speed::default(),
            looped: false,
            report: None,
            k: infer.k,
            pred_len: None,
            max_batch: infer.max_batch,
            obs_len: None,
            stride: assemble.stride,
            prefix: None,
            rolling_s: MetricsConfig::default().rolling_s,
            view: None,
            map: None,
            startup_timeout: Duration::from_secs(60),
            grace: Duration::from_secs(5),
            exe: None,
            checkpoint: None,
            device: infer.device,
            gpu_matmul: infer.matmul,
            neighbours: infer.neighbours,
            seed: infer.seed,
            promote: infer.promote,
            train: None,
            restart: Restart::Never,
            restart_budget: 5,
            restart_backoff: Duration::from_millis(200),
        }
    }
}

/// Why a run could not be carried out.
#[derive(Debug, thiserror::Error)]
pub enum LaunchError {
    #[error("run: {0}")]
    Data(#[from] ReplayError),
    #[error(
        "run: prefix {prefix} is in use by live processes (services {services:?}); pick another --prefix"
    )]
    PrefixInUse {
        prefix: String,
        services: Vec<String>,
    },
    #[error("run: cannot find this executable to start the stages: {0}")]
    Exe(std::io::Error),
    #[error("run: cannot start {process} ({exe}): {source}")]
    Spawn {
        process: String,
        exe: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("run: {0}")]
    Ipc(#[from] IpcError),
    #[error(transparent)]
    Plan(#[from] PlanError),
    #[error(
        "run: --{flag} {given}, but the checkpoint {checkpoint} was trained with {model} (leave --{flag} out to take the checkpoint's)"
    )]
    Geometry {
        checkpoint: PathBuf,
        flag: &'static str,
        given: usize,
        model: usize,
    },
    #[error("run: cannot read the metrics report {path}: {source}")]
    Report {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// A stage that ended badly.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StageFailure {
    /// The stage, or `None` for the trainer.
    pub stage: Option<Stage>,
    pub pid: i32,
    /// "exited with status 1", "was killed by signal 9 (SIGKILL)", ...
    pub status: String,
}

impl std::fmt::Display for StageFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.stage {
            Some(s) => write!(f, "stage {s} (pid {}) {}", self.pid, self.status),
            None => write!(f, "trainer (pid {}) {}", self.pid, self.status),
        }
    }
}

/// How the run ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RunStatus {
    /// Every stage exited 0.
    Ok,
    /// Stopped on request (the signal).
    Interrupted(i32),
    /// A stage failed (the first is the cause; later ones are listed too).
    Failed(Vec<StageFailure>),
    /// The consumers did not all announce readiness in time.
    NotReady(Vec<Stage>),
}

/// The result of a run.
#[derive(Debug, Clone)]
pub struct RunOutcome {
    pub prefix: String,
    pub status: RunStatus,
    /// The metrics report (JSON text), when metrics wrote one.
    pub report: Option<String>,
}

/// Name of a signal, for messages.
pub fn signal_name(s: i32) -> &'static str {
    match s {
        libc::SIGHUP => "SIGHUP",
        libc::SIGINT => "SIGINT",
        libc::SIGQUIT => "SIGQUIT",
        libc::SIGILL => "SIGILL",
        libc::SIGABRT => "SIGABRT",
        libc::SIGBUS => "SIGBUS",
        libc::SIGFPE => "SIGFPE",
        libc::SIGKILL => "SIGKILL",
        libc::SIGSEGV => "SIGSEGV",
        libc::SIGPIPE => "SIGPIPE",
        libc::SIGTERM => "SIGTERM",
        _ => "signal",
    }
}

pub(crate) fn describe(status: libc::c_int) -> (bool, String) {
    if libc::WIFEXITED(status) {
        let code = libc::WEXITSTATUS(status);
        (code == 0, format!("exited with status {code}"))
    } else if libc::WIFSIGNALED(status) {
        let s = libc::WTERMSIG(status);
        (
            false,
            format!("was killed by signal {s} ({})", signal_name(s)),
        )
    } else {
        (false, format!("ended with wait status {status:#x}"))
    }
}

struct Child {
    /// `None`: the trainer.
    stage: Option<Stage>,
    pid: i32,
    exited: Option<(bool, String)>,
    /// The trainer was asked to stop (SIGINT) because the pipeline ended, or a restarted
    /// stage was stopped because it waited for an end of stream that no longer comes.
    asked_to_stop: bool,
    usage: Option<Usage>,
    /// Started by a restart.
    restarted: bool,
    /// Since when every stage it reads from has ended (a restarted stage only).
    orphaned_since: Option<Instant>,
}

impl Child {
    fn name(&self) -> String {
        match self.stage {
            Some(s) => format!("stage {s}"),
            None => "trainer".into(),
        }
    }
}

pub use crate::process::Usage;
use crate::process::{send_signal, try_reap};

/// A file of this run in the temporary folder: `kigan-<what>-<pid>-<ns>.json`.
fn run_temp_file(what: &str) -> PathBuf {
    std::env::temp_dir().join(format!(
        "kigan-{what}-{}-{}.json",
        std::process::id(),
        kigan_wire::msg::now_ns()
    ))
}

/// The run's plan file, removed when the run is over.
struct PlanFile(PathBuf);

impl PlanFile {
    fn write(plan: &RunPlan) -> Result<PlanFile, PlanError> {
        let path = run_temp_file("plan");
        plan.write(&path)?;
        Ok(PlanFile(path))
    }
}

impl Drop for PlanFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// The launcher.
#[derive(Debug)]
pub struct Launcher {
    cfg: RunConfig,
}

/// Starts `exe` (a stage subcommand of it when `stage` is given, else the trainer).
fn spawn(exe: &Path, stage: Option<Stage>, args: &[String]) -> Result<Child, LaunchError> {
    let mut cmd = Command::new(exe);
    if let Some(s) = stage {
        cmd.arg(s.name());
    }
    cmd.args(args).stdin(Stdio::null());
    crate::process::die_with_parent(&mut cmd);
    let mut c = Child {
        stage,
        pid: 0,
        exited: None,
        asked_to_stop: false,
        usage: None,
        restarted: false,
        orphaned_since: None,
    };
    let child = cmd.spawn().map_err(|source| LaunchError::Spawn {
        process: c.name(),
        exe: exe.to_path_buf(),
        source,
    })?;
    c.pid = child.id() as i32;
    // The child is reaped with wait4 below; std's handle is not needed (dropping it
    // neither waits nor kills).
    drop(child);
    eprintln!(
        "kigan run: started {} (pid {})",
        c.stage.map_or("trainer", |s| s.name()),
        c.pid
    );
    Ok(c)
}

/// The observed and predicted frames of a run's windows: the flags where given, else
/// the geometry of the checkpoint the run serves (its `latest`, read from its
/// `config.json`), else the dataset's `defaults`. A flag that contradicts a readable
/// checkpoint is an error before anything starts; an unreadable checkpoint leaves it
/// to the infer stage, which reports it and serves the baseline.
fn window_geometry(
    cfg: &RunConfig,
    defaults: (usize, usize),
) -> Result<(usize, usize), LaunchError> {
    use kigan_model::store::{LATEST, resolve};
    let Some((dir, model)) = cfg
        .checkpoint
        .as_deref()
        .and_then(|src| resolve(src, &[LATEST]).ok().flatten())
        .and_then(|(_, dir)| {
            let c = kigan_model::read_config(&dir).ok()?;
            Some((dir, (c.obs_len, c.pred_len)))
        })
    else {
        return Ok((
            cfg.obs_len.unwrap_or(defaults.0),
            cfg.pred_len.unwrap_or(defaults.1),
        ));
    };
    let pick = |flag: &'static str, given: Option<usize>, model: usize| match given {
        Some(given) if given != model => Err(LaunchError::Geometry {
            checkpoint: dir.clone(),
            flag,
            given,
            model,
        }),
        _ => Ok(model),
    };
    let obs = pick("obs", cfg.obs_len, model.0)?;
    let pred = pick("pred", cfg.pred_len, model.1)?;
    Ok((obs, pred))
}

impl Launcher {
    pub fn new(cfg: RunConfig) -> Launcher {
        Launcher { cfg }
    }

    /// Runs the pipeline to the end (or until it fails or is stopped).
    pub fn run(&self) -> Result<RunOutcome, LaunchError> {
        let cfg = &self.cfg;
        stop::install_child_notices().map_err(IpcError::from)?;
        let ds = replay::load(&cfg.data)?;
        let (obs, pred_len) = window_geometry(cfg, ds.default_obs_pred())?;
        let dt_s = ds.dt_s;
        drop(ds);
        let exe = match &cfg.exe {
            Some(p) => p.clone(),
            None => std::env::current_exe().map_err(LaunchError::Exe)?,
        };
        let prefix = cfg.prefix.clone().unwrap_or_else(ipc::default_prefix);
        let names = Names::new(&prefix);

        // Leftovers of a crashed run under this prefix go; a live run's do not.
        let cleaned = ipc::cleanup(&prefix)?;
        if cleaned.dead_nodes_removed > 0 {
            eprintln!(
                "kigan run: removed the stale resources of {} dead iceoryx2 node(s)",
                cleaned.dead_nodes_removed
            );
        }
        if !cleaned.services_left.is_empty() {
            return Err(LaunchError::PrefixInUse {
                prefix,
                services: cleaned.services_left,
            });
        }
        let node = ipc::node("kigan-run")?;
        let ready = ReadyListener::open(&node, &names)?;

        let (report_path, temp_report) = match &cfg.report {
            Some(p) => (p.clone(), false),
            None => (run_temp_file("report"), true),
        };
        let _ = std::fs::remove_file(&report_path);

        // Every stage's settings, decided here once and read by each child from one file.
        let delivery = Delivery::from_flag(cfg.lossless);
        // Lossless with restarts: a restarted infer gets every unanswered window again.
        let resend = cfg.lossless && cfg.restart == Restart::OnFailure;
        let plan = RunPlan {
            version: PLAN_VERSION,
            replay: ReplayConfig {
                data: cfg.data.clone(),
                speed: cfg.speed,
                looped: cfg.looped,
                prefix: prefix.clone(),
                delivery,
                resume_after: None,
            },
            assemble: AssembleConfig {
                obs_len: obs,
                stride: cfg.stride,
                prefix: prefix.clone(),
                delivery,
                resend,
                credits: None,
            },
            infer: InferConfig {
                k: cfg.k,
                pred_len,
                max_batch: cfg.max_batch,
                device: cfg.device.clone(),
                dt_s,
                prefix: prefix.clone(),
                delivery,
                checkpoint: cfg.checkpoint.clone(),
                seed: cfg.seed,
                matmul: cfg.gpu_matmul,
                neighbours: cfg.neighbours,
                serve_stale: cfg.serve_stale,
                promote: cfg.promote,
                resend,
                ..InferConfig::default()
            },
            metrics: MetricsConfig {
                prefix: prefix.clone(),
                report: Some(report_path.clone()),
                rolling_s: cfg.rolling_s,
                dt_s,
                acks: resend,
                view: cfg.view.clone(),
                map: cfg.map.clone(),
                ..MetricsConfig::default()
            },
        };
        let plan_file = PlanFile::write(&plan)?;
        let plan_args = vec!["--plan".to_string(), plan_file.0.display().to_string()];
        let mut children: Vec<Child> = Vec::new();
        let start_order = [
            (Stage::Metrics, plan_args.clone()),
            (Stage::Infer, plan_args.clone()),
            (Stage::Assemble, plan_args.clone()),
        ];

        let mut sup = Supervisor {
            children: &mut children,
            teardown_since: None,
            failures: Vec::new(),
            interrupted: None,
            stops_handled: 0,
            grace: cfg.grace,
            trainer_stop_since: None,
            trainer_grace: cfg.train.as_ref().map(|t| t.grace).unwrap_or_default(),
            exe: exe.clone(),
            stage_args: start_order.to_vec(),
            restart: cfg.restart,
            lossless: cfg.lossless,
            restart_budget: cfg.restart_budget,
            restart_backoff: cfg.restart_backoff,
            started: None,
            pending: Vec::new(),
            restarts: Vec::new(),
            frames: None,
        };
        // One consumer at a time: each must have subscribed (and so be ready to attach
        // to its producer's connection handshake) before its producer starts.
        let mut status_override = None;
        {
            let ws = ipc::waitset()?;
            let stop_waker = stop::waker().map_err(IpcError::from)?;
            let child_waker = stop::child_waker().map_err(IpcError::from)?;
            let att = |e: iceoryx2::waitset::WaitSetAttachmentError| IpcError::WaitSet(e.into());
            let _g1 = ws.attach_notification(ready.listener()).map_err(att)?;
            let _g2 = ws.attach_notification(&stop_waker).map_err(att)?;
            let _g3 = ws.attach_notification(&child_waker).map_err(att)?;
            let mut announced: Vec<Stage> = Vec::new();
            for (stage, args) in &start_order {
                let c = spawn(&exe, Some(*stage), args)?;
                sup.children.push(c);
                let deadline = Instant::now() + cfg.startup_timeout;
                loop {
                    announced.extend(ready.take()?);
                    if announced.contains(stage) || sup.busy() {
                        break;
                    }
                    let now = Instant::now();
                    if now >= deadline {
                        eprintln!(
                            "kigan run: {stage} did not announce readiness within {:?}; stopping",
                            cfg.startup_timeout
                        );
                        status_override = Some(RunStatus::NotReady(vec![*stage]));
                        sup.begin_teardown(libc::SIGTERM);
                        break;
                    }
                    ws.wait_and_process_once_with_timeout(
                        |_| CallbackProgression::Continue,
                        deadline - now,
                    )
                    .map_err(|e| IpcError::WaitSet(e.into()))?;
                    sup.react();
                }
                if sup.busy() {
                    break;
                }
            }
        }
        if !sup.busy() {
            let args = plan_args.clone();
            if let Some(t) = &cfg.train {
                let (texe, mut targs) = match &t.exe {
                    Some(p) => (p.clone(), vec![]),
                    None => (exe.clone(), vec!["train".to_string()]),
                };
                targs.push("--data".to_string());
                targs.extend(t.data.iter().map(|d| d.display().to_string()));
                if !t.val.is_empty() {
                    targs.push("--val".to_string());
                    targs.extend(t.val.iter().map(|d| d.display().to_string()));
                }
                let out = cfg
                    .checkpoint
                    .clone()
                    .unwrap_or_else(|| PathBuf::from("checkpoints"));
                targs.extend([
                    "--out".into(),
                    out.display().to_string(),
                    "--announce".into(),
                    prefix.clone(),
                    "--obs".into(),
                    obs.to_string(),
                    "--pred".into(),
                    pred_len.to_string(),
                    "--device".into(),
                    cfg.device.clone(),
                    "--no-progress".into(),
                    // Beside a live pipeline a full or read-only folder should not end
                    // training: the checkpoint is skipped and the next one tries again.
                    "--on-write-error".into(),
                    "skip".into(),
                ]);
                match &t.start {
                    TrainStart::Fresh => {}
                    TrainStart::Resume if t.args.iter().any(|a| a == "--resume") => {}
                    TrainStart::Resume => targs.push("--resume".into()),
                    TrainStart::InitFrom(m) => {
                        targs.extend(["--init-from".into(), m.display().to_string()])
                    }
                }
                targs.extend(t.args.iter().cloned());
                let c = spawn(&texe, None, &targs)?;
                sup.children.push(c);
            }
            // Replay is restarted only under live delivery (below: `NoRestart::Lossless`).
            if cfg.restart == Restart::OnFailure && !cfg.lossless {
                sup.frames = Some(Rc::new(FrameWatch {
                    inlet: Inlet::open(&node, &names, &FRAMES)?,
                    last: Cell::new(None),
                    ended: Cell::new(false),
                    broken: Cell::new(false),
                }));
            }
            let c = spawn(&exe, Some(Stage::Replay), &args)?;
            sup.children.push(c);
            sup.stage_args.push((Stage::Replay, args));
            // From here on a stage that dies may be restarted.
            sup.started = Some(Instant::now());
        }

        sup.supervise()?;
        sup.frames = None;
        let status = if let Some(s) = status_override {
            s
        } else if !sup.failures.is_empty() {
            RunStatus::Failed(sup.failures.clone())
        } else if let Some(s) = sup.interrupted {
            RunStatus::Interrupted(s)
        } else {
            RunStatus::Ok
        };
        drop(ready);
        drop(node);
        match ipc::cleanup(&prefix) {
            Ok(c) => {
                if c.dead_nodes_removed > 0 {
                    eprintln!(
                        "kigan run: removed the stale resources of {} dead iceoryx2 node(s)",
                        c.dead_nodes_removed
                    );
                }
                if !c.services_left.is_empty() {
                    eprintln!(
                        "kigan run: services left under {prefix}: {:?}",
                        c.services_left
                    );
                }
            }
            Err(e) => eprintln!("kigan run: cleanup after the run failed: {e}"),
        }
        let usages: Vec<(String, Usage)> = sup
            .children
            .iter()
            .filter_map(|c| {
                let key = c
                    .stage
                    .map(|s| s.name().to_string())
                    .unwrap_or("trainer".into());
                c.usage.map(|u| (key, u))
            })
            .collect();
        let restarts = sup.restarts.clone();
        let report = match std::fs::read_to_string(&report_path) {
            Ok(s) => Some(run_report(&s, &usages, &restarts)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(source) => {
                return Err(LaunchError::Report {
                    path: report_path,
                    source,
                });
            }
        };
        if temp_report {
            let _ = std::fs::remove_file(&report_path);
        } else if let Some(r) = &report
            && let Err(source) = std::fs::write(&report_path, r)
        {
            return Err(LaunchError::Report {
                path: report_path,
                source,
            });
        }
        Ok(RunOutcome {
            prefix,
            status,
            report,
        })
    }
}

/// Why a stage that ended is not started again (the supervisor then stops the others).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum NoRestart {
    /// `--restart never`.
    Never,
    /// It failed before every stage was up.
    BeforeStart,
    /// A stop (Ctrl-C, SIGTERM) was requested.
    StopRequested,
    /// The launcher does not follow replay's frames, so it cannot resume it.
    ReplayUnfollowed,
    /// The launcher lost track of replay's frames.
    ReplayLost,
    /// Replay had sent its end of stream.
    ReplayEnded,
    /// The stage was restarted this many times already.
    BudgetUsed(u32),
    /// A stage it reads from has ended, and with it the end of stream.
    UpstreamEnded(Stage),
    /// Under lossless delivery only infer is restarted.
    Lossless(Stage),
}

impl std::fmt::Display for NoRestart {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            NoRestart::Never => write!(f, "restarts are off"),
            NoRestart::BeforeStart => write!(f, "it failed before the pipeline started"),
            NoRestart::StopRequested => write!(f, "a stop was requested"),
            NoRestart::ReplayUnfollowed => write!(
                f,
                "replay is not restarted (the launcher does not follow its frames)"
            ),
            NoRestart::ReplayLost => write!(
                f,
                "replay is not restarted (the launcher lost track of its frames)"
            ),
            NoRestart::ReplayEnded => write!(
                f,
                "replay is not restarted (it had sent its end of stream already)"
            ),
            NoRestart::BudgetUsed(n) => write!(f, "its restart budget ({n}) is used up"),
            NoRestart::Lossless(stage) => write!(
                f,
                "under --lossless only infer is restarted ({stage} holds {} a new process cannot get back)",
                match stage {
                    Stage::Replay => "the frames queued for assemble and metrics",
                    Stage::Assemble => "the windows not yet answered",
                    Stage::Metrics => "the scores so far",
                    Stage::Infer => "nothing",
                    Stage::Guard => "the forecasts not yet passed on",
                }
            ),
            NoRestart::UpstreamEnded(up) => write!(
                f,
                "it is not restarted because {up} has ended (its end of stream is gone)"
            ),
        }
    }
}

struct Supervisor<'a> {
    children: &'a mut Vec<Child>,
    teardown_since: Option<Instant>,
    failures: Vec<StageFailure>,
    interrupted: Option<i32>,
    stops_handled: i32,
    grace: Duration,
    /// When the trainer was asked to stop because the pipeline ended.
    trainer_stop_since: Option<Instant>,
    trainer_grace: Duration,
    /// What a restart starts: the executable and each stage's arguments.
    exe: PathBuf,
    stage_args: Vec<(Stage, Vec<String>)>,
    restart: Restart,
    /// Lossless delivery: only infer may restart.
    lossless: bool,
    restart_budget: u32,
    restart_backoff: Duration,
    /// When replay was started (restarts are possible from then on).
    started: Option<Instant>,
    /// Restarts waiting for their backoff: the stage, when it is due, and its entry in
    /// `restarts`.
    pending: Vec<(Stage, Instant, usize)>,
    restarts: Vec<RestartEvent>,
    /// The frames as replay publishes them (under [`Restart::OnFailure`]).
    frames: Option<Rc<FrameWatch>>,
}

impl Supervisor<'_> {
    /// True once the run is being torn down (a failure or a stop).
    fn busy(&self) -> bool {
        self.teardown_since.is_some()
    }

    fn live(&self) -> impl Iterator<Item = &Child> {
        self.children.iter().filter(|c| c.exited.is_none())
    }

    fn begin_teardown(&mut self, sig: i32) {
        if self.teardown_since.is_none() {
            self.teardown_since = Some(Instant::now());
        }
        self.pending.clear();
        for c in self.children.iter().filter(|c| c.exited.is_none()) {
            send_signal(c.pid, sig);
        }
    }

    /// Once every stage is done, the trainer gets SIGINT (it writes a final checkpoint
    /// and exits 130).
    fn stop_trainer_when_stages_done(&mut self) {
        if self.trainer_stop_since.is_some()
            || !self.pending.is_empty()
            || self
                .children
                .iter()
                .any(|c| c.stage.is_some() && c.exited.is_none())
        {
            return;
        }
        for c in self.children.iter_mut() {
            if c.stage.is_none() && c.exited.is_none() {
                eprintln!(
                    "kigan run: the pipeline is done; asking the trainer (pid {}) to write its final checkpoint and stop",
                    c.pid
                );
                c.asked_to_stop = true;
                send_signal(c.pid, libc::SIGINT);
                self.trainer_stop_since = Some(Instant::now());
            }
        }
    }

    /// Handles child exits and stop requests.
    fn react(&mut self) {
        stop::drain_child_notices();
        // Before any exit is handled: a dead replay's last frames are still queued here.
        if let Some(f) = &self.frames {
            f.drain();
        }
        for i in 0..self.children.len() {
            if self.children[i].exited.is_some() {
                continue;
            }
            if let Some((st, usage)) = try_reap(self.children[i].pid) {
                let (mut ok, what) = describe(st);
                let c = &mut self.children[i];
                c.usage = Some(usage);
                // A restarted stage stopped for waiting in vain ended on our request.
                ok = ok || (c.stage.is_some() && c.asked_to_stop);
                if c.stage.is_none() && (c.asked_to_stop || self.teardown_since.is_some()) {
                    // Interrupted on our request: 130 (Ctrl-C handled), or the signal.
                    ok = ok
                        || (libc::WIFEXITED(st) && libc::WEXITSTATUS(st) == 130)
                        || libc::WIFSIGNALED(st);
                }
                c.exited = Some((ok, what.clone()));
                if ok {
                    continue;
                }
                let f = StageFailure {
                    stage: c.stage,
                    pid: c.pid,
                    status: what.clone(),
                };
                if c.stage.is_none() {
                    // The pipeline keeps serving without the trainer; the run fails at
                    // the end.
                    eprintln!("kigan run: {f}; the pipeline keeps serving the last model");
                    self.failures.push(f);
                } else if let (Some(stage), None) = (c.stage, self.teardown_since) {
                    match self.may_restart(stage) {
                        Ok(delay) => self.schedule_restart(f, usage, delay),
                        Err(why) => {
                            // With restarts off there is nothing to explain.
                            let why = match why {
                                NoRestart::Never => String::new(),
                                why => format!("{why}; "),
                            };
                            eprintln!("kigan run: {f}; {why}stopping the other stages");
                            self.failures.push(f);
                            self.begin_teardown(libc::SIGTERM);
                        }
                    }
                } else {
                    tracing::info!(process = %c.name(), status = %what, "ended during teardown");
                }
            }
        }
        let n = stop::count();
        if n > self.stops_handled {
            stop::drain_stop_notices();
            self.stops_handled = n;
            let sig = stop::requested().unwrap_or(libc::SIGTERM);
            if self.interrupted.is_none() && self.failures.is_empty() {
                self.interrupted = Some(sig);
                eprintln!(
                    "kigan run: {} received; stopping the stages",
                    signal_name(sig)
                );
            }
            if n >= 2 {
                eprintln!("kigan run: second stop request; killing the stages");
                self.begin_teardown(libc::SIGKILL);
            } else {
                // Forward the signal itself so that stages see what the user sent.
                self.begin_teardown(sig);
            }
        }
        if self.teardown_since.is_none() {
            self.start_due_restarts();
        }
        if self.teardown_since.is_none() {
            self.stop_trainer_when_stages_done();
        }
    }

    /// Whether `stage` may be started again now, and after what wait; else why not.
    fn may_restart(&self, stage: Stage) -> Result<Duration, NoRestart> {
        if self.restart == Restart::Never {
            return Err(NoRestart::Never);
        }
        if self.started.is_none() {
            return Err(NoRestart::BeforeStart);
        }
        // Ctrl-C reaches the stages too (one process group), maybe before the launcher
        // has seen it: a stage that ends then is not restarted.
        if stop::requested().is_some() {
            return Err(NoRestart::StopRequested);
        }
        if self.lossless && stage != Stage::Infer {
            return Err(NoRestart::Lossless(stage));
        }
        if stage == Stage::Replay {
            match &self.frames {
                None => return Err(NoRestart::ReplayUnfollowed),
                Some(f) if f.broken.get() => return Err(NoRestart::ReplayLost),
                Some(f) if f.ended.get() => return Err(NoRestart::ReplayEnded),
                Some(_) => {}
            }
        }
        let done = self.restarts.iter().filter(|r| r.stage == stage).count() as u32;
        if done >= self.restart_budget {
            return Err(NoRestart::BudgetUsed(self.restart_budget));
        }
        self.upstream_running(stage)?;
        let factor = 1u32.checked_shl(done).unwrap_or(u32::MAX);
        Ok(self
            .restart_backoff
            .checked_mul(factor)
            .unwrap_or(MAX_BACKOFF)
            .min(MAX_BACKOFF))
    }

    /// Whether every stage `stage` reads from still runs (or is about to restart); else
    /// which one has ended.
    fn upstream_running(&self, stage: Stage) -> Result<(), NoRestart> {
        match upstream(stage).iter().find(|up| !self.stage_running(**up)) {
            Some(up) => Err(NoRestart::UpstreamEnded(*up)),
            None => Ok(()),
        }
    }

    fn stage_running(&self, stage: Stage) -> bool {
        self.children
            .iter()
            .any(|c| c.stage == Some(stage) && c.exited.is_none())
            || self.pending.iter().any(|(s, _, _)| *s == stage)
    }

    /// A restarted stage may have subscribed just after its upstream sent the end of
    /// stream and left: it would wait for it forever, and so would the stages after it.
    /// Once every stage it reads from has ended and the grace period has passed, it gets
    /// SIGTERM (a stopped stage forwards its report and an end of stream); that ending
    /// is not a failure. Returns the next such deadline.
    fn stop_orphans(&mut self) -> Option<Instant> {
        let mut next = None;
        for i in 0..self.children.len() {
            let c = &self.children[i];
            let Some(stage) = c.stage else { continue };
            if !c.restarted || c.exited.is_some() || c.asked_to_stop {
                continue;
            }
            // Replay reads from no stage: it is never waiting for anyone.
            let ups = upstream(stage);
            let orphaned = !ups.is_empty() && ups.iter().all(|up| !self.stage_running(*up));
            let grace = self.grace;
            let c = &mut self.children[i];
            if !orphaned {
                c.orphaned_since = None;
                continue;
            }
            let since = *c.orphaned_since.get_or_insert_with(Instant::now);
            if since.elapsed() >= grace {
                eprintln!(
                    "kigan run: the restarted {stage} (pid {}) still runs {grace:?} after the stages it reads from ended; stopping it",
                    c.pid
                );
                c.asked_to_stop = true;
                send_signal(c.pid, libc::SIGTERM);
            } else {
                let at = since + grace;
                next = Some(next.map_or(at, |n: Instant| n.min(at)));
            }
        }
        next
    }

    fn schedule_restart(&mut self, f: StageFailure, usage: Usage, delay: Duration) {
        let Some(stage) = f.stage else { return };
        let n = self.restarts.iter().filter(|r| r.stage == stage).count() + 1;
        eprintln!(
            "kigan run: {f}; restarting it in {delay:?} (restart {n} of at most {}); the other stages keep running",
            self.restart_budget
        );
        let died_at_s = self.started.map_or(0.0, |t| t.elapsed().as_secs_f64());
        self.restarts.push(RestartEvent {
            stage,
            pid: f.pid,
            status: f.status,
            usage: Some(usage),
            died_at_s,
            restarted_pid: None,
            down_s: None,
        });
        self.pending
            .push((stage, Instant::now() + delay, self.restarts.len() - 1));
    }

    /// Starts the restarts whose backoff has run out.
    fn start_due_restarts(&mut self) {
        let now = Instant::now();
        let (due, later): (Vec<_>, Vec<_>) =
            self.pending.drain(..).partition(|(_, at, _)| *at <= now);
        self.pending = later;
        for (stage, _, event) in due {
            let mut args = self
                .stage_args
                .iter()
                .find(|(s, _)| *s == stage)
                .map(|(_, a)| a.clone())
                .unwrap_or_default();
            if stage == Stage::Replay
                && let Some(at) = self.frames.as_ref().and_then(|f| f.last.get())
            {
                args.extend(["--resume-after".to_string(), at.to_string()]);
                eprintln!(
                    "kigan run: replay resumes after frame {} of pass {}",
                    at.frame, at.pass
                );
            }
            let spawned = match self.upstream_running(stage) {
                Ok(()) => spawn(&self.exe, Some(stage), &args).map_err(|e| e.to_string()),
                Err(why) => Err(why.to_string()),
            };
            match spawned {
                Ok(mut c) => {
                    c.restarted = true;
                    let started = self.started.map_or(0.0, |t| t.elapsed().as_secs_f64());
                    let e = &mut self.restarts[event];
                    e.restarted_pid = Some(c.pid);
                    e.down_s = Some(started - e.died_at_s);
                    self.children.push(c);
                }
                Err(err) => {
                    eprintln!(
                        "kigan run: cannot restart {stage}: {err}; stopping the other stages"
                    );
                    let e = &self.restarts[event];
                    self.failures.push(StageFailure {
                        stage: Some(stage),
                        pid: e.pid,
                        status: e.status.clone(),
                    });
                    self.begin_teardown(libc::SIGTERM);
                    return;
                }
            }
        }
    }

    /// Waits until every child has exited.
    fn supervise(&mut self) -> Result<(), LaunchError> {
        let ws = ipc::waitset()?;
        let stop_waker = stop::waker().map_err(IpcError::from)?;
        let child_waker = stop::child_waker().map_err(IpcError::from)?;
        let att = |e: iceoryx2::waitset::WaitSetAttachmentError| IpcError::WaitSet(e.into());
        let _g1 = ws.attach_notification(&stop_waker).map_err(att)?;
        let _g2 = ws.attach_notification(&child_waker).map_err(att)?;
        let frames = self.frames.clone();
        let _g3 = match &frames {
            Some(f) => Some(ws.attach_notification(f.inlet.listener()).map_err(att)?),
            None => None,
        };
        let mut killed = false;
        loop {
            self.react();
            if self.live().next().is_none() && self.pending.is_empty() {
                return Ok(());
            }
            // One deadline at a time: the teardown's grace, else the trainer's time to
            // write its final checkpoint; past it, everything left is killed (once).
            let deadline = match (self.teardown_since, self.trainer_stop_since) {
                _ if killed => None,
                (Some(t), _) => Some((t, self.grace)),
                (None, Some(t)) => Some((t, self.trainer_grace)),
                (None, None) => None,
            };
            let timeout = match deadline {
                Some((since, grace)) => {
                    let left = grace.saturating_sub(since.elapsed());
                    if left.is_zero() {
                        for c in self.live() {
                            eprintln!(
                                "kigan run: {} (pid {}) did not stop within {grace:?}; killing it",
                                c.name(),
                                c.pid
                            );
                        }
                        self.begin_teardown(libc::SIGKILL);
                        killed = true;
                        continue;
                    }
                    left
                }
                None => Duration::MAX,
            };
            // A restart waiting for its backoff, or a restarted stage waiting in vain,
            // wakes the loop when it is due.
            let orphans = if self.teardown_since.is_none() {
                self.stop_orphans()
            } else {
                None
            };
            let timeout = self
                .pending
                .iter()
                .map(|(_, at, _)| *at)
                .chain(orphans)
                .map(|at| at.saturating_duration_since(Instant::now()))
                .fold(timeout, Duration::min);
            ws.wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, timeout)
                .map_err(|e| IpcError::WaitSet(e.into()))?;
        }
    }
}

/// The stages `stage` reads from: their end of stream ends its input.
fn upstream(stage: Stage) -> &'static [Stage] {
    match stage {
        Stage::Replay => &[],
        Stage::Assemble => &[Stage::Replay],
        Stage::Infer => &[Stage::Assemble],
        Stage::Metrics => &[Stage::Replay, Stage::Infer],
        Stage::Guard => &[Stage::Assemble],
    }
}

/// The run report `kigan run --report` writes: the metrics stage's report with what
/// only the launcher knows added — each process's CPU time and peak memory
/// (`processes`) and every restart, listed in `restarts` ([`RestartEvent`]) and
/// counted per stage in `stages.<stage>.restarts` (0 for a stage that never restarted;
/// a stage without an account of its own gets an entry with the count only). The one
/// type the launcher writes and the bench and the tests read.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RunReport {
    #[serde(flatten)]
    pub metrics: MetricsReport,
    #[serde(default)]
    pub processes: BTreeMap<String, Usage>,
    #[serde(default)]
    pub restarts: Vec<RestartEvent>,
}

impl RunReport {
    /// The metrics report with the launcher's accounts added.
    pub fn new(
        mut metrics: MetricsReport,
        usages: &[(String, Usage)],
        restarts: &[RestartEvent],
    ) -> RunReport {
        // The windows lost in infer restarts are counted from sequence numbers that
        // assume the assemble publisher and the metrics subscriber lived through the
        // run; after a restart of either the figure means nothing, so it is withdrawn
        // (`None`, and out of the total) rather than reported wrong.
        if restarts
            .iter()
            .any(|r| matches!(r.stage, Stage::Assemble | Stage::Metrics))
        {
            let d = &mut metrics.dropped;
            if let Some(lost) = d.windows_lost_in_infer_restarts.take() {
                d.total = d.total.saturating_sub(lost);
            }
        }
        for stage in Stage::ALL {
            let n = restarts.iter().filter(|r| r.stage == stage).count() as u64;
            metrics
                .stages
                .entry(stage.name().to_string())
                .or_insert(StageEntry {
                    account: None,
                    restarts: None,
                })
                .restarts = Some(n);
        }
        RunReport {
            metrics,
            processes: usages.iter().cloned().collect(),
            restarts: restarts.to_vec(),
        }
    }

    /// Reads a report file.
    pub fn read(path: &Path) -> Result<RunReport, ReportReadError> {
        let text = std::fs::read_to_string(path).map_err(|source| ReportReadError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        serde_json::from_str(&text).map_err(|source| ReportReadError::Json {
            path: path.to_path_buf(),
            source,
        })
    }
}

/// Why a run report could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ReportReadError {
    #[error("run report {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("run report {path} is not a run report: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
}

/// The metrics stage's report (JSON) as the [`RunReport`] (JSON) of the run; a report
/// that does not parse as this build's metrics report is kept as it is, with a warning.
fn run_report(metrics: &str, usages: &[(String, Usage)], restarts: &[RestartEvent]) -> String {
    let parsed: Result<MetricsReport, _> = serde_json::from_str(metrics);
    match parsed.and_then(|m| serde_json::to_string_pretty(&RunReport::new(m, usages, restarts))) {
        Ok(mut s) => {
            s.push('\n');
            s
        }
        Err(e) => {
            eprintln!("kigan run: the metrics report does not parse ({e}); written as it is");
            metrics.to_string()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::StageAccount;

    /// Window lengths come from the flags, else the served checkpoint's configuration,
    /// else the dataset; a flag against a readable checkpoint is refused, an unreadable
    /// checkpoint is left to the infer stage.
    #[test]
    fn window_geometry_comes_from_the_checkpoint_unless_a_flag_gives_it() {
        use kigan_model::{KiGanConfig, save_model};
        let tmp = tempfile::tempdir().expect("tempdir");
        let ckpt = tmp.path().join("p18");
        let mcfg = KiGanConfig::small().with_obs_len(10).with_pred_len(18);
        let model = {
            let _init = kigan_model::init_lock();
            mcfg.init::<burn::backend::NdArray>(&Default::default())
        }
        .expect("config");
        save_model(&ckpt, &model, &mcfg).expect("save");
        let run = |checkpoint: Option<&Path>, obs, pred| RunConfig {
            checkpoint: checkpoint.map(Path::to_path_buf),
            obs_len: obs,
            pred_len: pred,
            ..RunConfig::default()
        };
        let sind = (12, 12);
        assert_eq!(
            window_geometry(&run(None, None, None), sind).unwrap(),
            (12, 12)
        );
        assert_eq!(
            window_geometry(&run(None, Some(8), Some(6)), sind).unwrap(),
            (8, 6)
        );
        assert_eq!(
            window_geometry(&run(Some(&ckpt), None, None), sind).unwrap(),
            (10, 18)
        );
        assert_eq!(
            window_geometry(&run(Some(&ckpt), Some(10), Some(18)), sind).unwrap(),
            (10, 18)
        );
        let e = window_geometry(&run(Some(&ckpt), None, Some(12)), sind).unwrap_err();
        assert!(
            matches!(
                e,
                LaunchError::Geometry {
                    flag: "pred",
                    given: 12,
                    model: 18,
                    ..
                }
            ),
            "{e}"
        );
        assert!(e.to_string().contains("--pred 12"), "{e}");
        // A root whose `latest` does not exist yet (a trainer's first run), and a folder
        // that is no checkpoint: the flags and the dataset decide.
        let empty = tmp.path().join("empty");
        std::fs::create_dir(&empty).unwrap();
        assert_eq!(
            window_geometry(&run(Some(&empty), None, None), sind).unwrap(),
            (12, 12)
        );
        assert_eq!(
            window_geometry(&run(Some(&empty), Some(8), None), (8, 12)).unwrap(),
            (8, 12)
        );
    }

    #[test]
    fn restart_policy_parses_and_prints() {
        for r in [Restart::Never, Restart::OnFailure] {
            assert_eq!(r.to_string().parse::<Restart>().unwrap(), r);
        }
        assert!("always".parse::<Restart>().is_err());
    }

    /// Pid 6 of `stage`, SIGKILLed at 1 s and restarted as pid 7 after 0.2 s.
    fn killed(stage: Stage) -> RestartEvent {
        RestartEvent {
            stage,
            pid: 6,
            status: "was killed by signal 9 (SIGKILL)".into(),
            usage: None,
            died_at_s: 1.0,
            restarted_pid: Some(7),
            down_s: Some(0.2),
        }
    }

    /// After a restart of assemble or metrics the lost-windows estimate is withdrawn
    /// (its sequence-number arithmetic assumes both lived through the run); after an
    /// infer restart alone it stays.
    #[test]
    fn the_lost_window_estimate_needs_assemble_and_metrics_alive() {
        let mut m = MetricsReport::default();
        m.dropped.total = 2_400;
        m.dropped.windows_lost_in_infer_restarts = Some(2_381);
        let ev = killed;
        let kept = RunReport::new(m.clone(), &[], &[ev(Stage::Infer)]);
        assert_eq!(
            kept.metrics.dropped.windows_lost_in_infer_restarts,
            Some(2_381)
        );
        assert_eq!(kept.metrics.dropped.total, 2_400);
        for other in [Stage::Assemble, Stage::Metrics] {
            let r = RunReport::new(m.clone(), &[], &[ev(Stage::Infer), ev(other)]);
            assert_eq!(r.metrics.dropped.windows_lost_in_infer_restarts, None);
            assert_eq!(r.metrics.dropped.total, 19);
        }
    }

    #[test]
    fn restarts_are_counted_per_stage_in_the_report() {
        let mut m = MetricsReport::default();
        for (stage, pid) in [("infer", 7), ("replay", 5)] {
            let account = StageAccount {
                pid,
                ..StageAccount::default()
            };
            let entry = StageEntry {
                account: Some(account),
                restarts: None,
            };
            m.stages.insert(stage.into(), entry);
        }
        let metrics = &serde_json::to_string(&m).unwrap();
        let ev = killed(Stage::Infer);
        let usage = Usage {
            pid: 7,
            user_s: 1.5,
            sys_s: 0.5,
            max_rss_kib: 1024,
        };
        let written = run_report(metrics, &[("infer".into(), usage)], &[ev.clone(), ev]);
        let v: serde_json::Value = serde_json::from_str(&written).unwrap();
        assert_eq!(v["stages"]["infer"]["restarts"], 2);
        assert_eq!(v["stages"]["infer"]["pid"], 7);
        assert_eq!(v["stages"]["replay"]["restarts"], 0);
        // A stage without an account of its own still shows its count, and only that.
        assert_eq!(v["stages"]["metrics"], serde_json::json!({"restarts": 0}));
        assert_eq!(v["restarts"].as_array().unwrap().len(), 2);
        assert_eq!(v["restarts"][0]["restarted_pid"], 7);
        assert_eq!(v["processes"]["infer"]["max_rss_kib"], 1024);
        // Read back as the type it was written from.
        let back: RunReport = serde_json::from_str(&written).unwrap();
        assert_eq!(back.restarts.len(), 2);
        assert_eq!(back.processes["infer"], usage);
        assert_eq!(back.metrics.stages["metrics"].account, None);
        assert_eq!(back.metrics.stages["infer"].restarts, Some(2));
        assert_eq!(
            back.metrics.stages["infer"].account.as_ref().unwrap().pid,
            7
        );
        // Not a metrics report: kept as it is.
        assert_eq!(run_report("oops", &[], &[]), "oops");
    }

    #[test]
    fn a_trained_folder_is_continued_never_replaced() {
        use kigan_model::store::LATEST;
        let tmp = tempfile::tempdir().unwrap();
        let root = tmp.path().join("ckpt");
        let model = tmp.path().join("model");
        // Nothing there yet: fresh, or the model given.
        assert_eq!(train_start(&root, None), TrainStart::Fresh);
        assert_eq!(
            train_start(&root, Some(&model)),
            TrainStart::InitFrom(model.clone())
        );
        // A trained folder: continued, whatever model is offered.
        let v = root.join("v000003");
        std::fs::create_dir_all(&v).unwrap();
        std::fs::write(v.join("meta.json"), b"{}").unwrap();
        std::fs::write(root.join(LATEST), b"v000003\n").unwrap();
        assert_eq!(
            train_start(&root, Some(&model)),
            TrainStart::InitFrom(v.clone())
        );
        for f in ["optim_g.mpk", "optim_d.mpk"] {
            std::fs::write(v.join(f), b"state").unwrap();
        }
        assert_eq!(train_start(&root, Some(&model)), TrainStart::Resume);
        assert_eq!(train_start(&root, None), TrainStart::Resume);
    }
}
