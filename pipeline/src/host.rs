//! `kigan host edge|gpu|fleet`: one host's part of a fleet of intersections — its stages
//! and its tunnel process (`kigan-link`) — started in order, supervised, stopped together.
//!
//! Why it exists: a fleet is several iceoryx2 domains (hosts) joined over Zenoh, and each
//! host runs a different part of the pipeline for several intersections (one service
//! prefix each). Starting those processes by hand in the right order on every host is
//! what an operator should not have to do. The roles:
//!
//! * **edge** — per intersection: replay, assemble and the guard (`crate::guard`). Windows
//!   go out to the GPU host, forecasts come back, and the guard answers with constant
//!   velocity what does not come back in time; frames, predictions and the stages'
//!   reports go on to the fleet host.
//! * **gpu** — one infer process for every intersection (`--also-prefix`, `--forecasts`):
//!   the windows of all of them in the same batches.
//! * **fleet** — one metrics process per intersection, each writing its report (and
//!   optionally serving the live view).
//!
//! Order: the tunnel first (its first stdout line says its services are held), then the
//! host's consumers, each announced ready on its prefix, then (edge only) the replays
//! once the remote stages the edge waits for are heard. A ready announcement is a moment
//! and a host that comes up later never hears one from another domain, so the gpu and
//! fleet hosts repeat their stages' *presence* every [`PRESENCE_EVERY`] while they run
//! ([`crate::ipc::ReadyNotifier::present`]); an edge waits for them at most
//! [`EdgeRole::wait`] and then starts anyway (the guard covers a missing GPU host; what
//! was not heard is in its summary). The host ends when its stages have: the edge when
//! every one of its stages has, the gpu host when infer has, the fleet host when every
//! metrics process has; the tunnel is then stopped after [`DRAIN`] (the last notices
//! cross). A stage that fails stops the host (the others get SIGTERM, SIGKILL after the
//! grace) and the error names it and its log. SIGINT/SIGTERM to the host are passed on.
//! Children get `PR_SET_PDEATHSIG`: a killed host leaves nothing running.
//!
//! The plan ([`plan`]) is pure: which processes, with which arguments, in which order;
//! [`run`] carries it out.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use iceoryx2::prelude::CallbackProgression;

use crate::infer::InferConfig;
use crate::ipc::{
    self, Channel, Delivery, Heard, IpcError, Names, ReadyListener, ReadyNotifier, Stage, stop,
};
use crate::launcher::describe;
use crate::process::{die_with_parent, read_line, send_signal, try_reap};
use crate::replay::{self, ReplayError, Speed};
use crate::view::{OverviewServer, Tile, ViewError};

/// How often the gpu and fleet hosts repeat their stages' presence.
pub const PRESENCE_EVERY: Duration = Duration::from_secs(1);

/// How long the tunnel stays up after the host's stages ended.
pub const DRAIN: Duration = Duration::from_secs(1);

/// Which part of the pipeline a host runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    Edge,
    Gpu,
    Fleet,
}

impl Role {
    pub fn name(self) -> &'static str {
        match self {
            Role::Edge => "edge",
            Role::Gpu => "gpu",
            Role::Fleet => "fleet",
        }
    }

    /// The channels whose services cross this host's tunnel: the ones with a publisher
    /// here and a subscriber on another host, or the other way round.
    pub fn channels(self) -> &'static [Channel] {
        match self {
            Role::Edge => &[
                Channel::Frames,
                Channel::Windows,
                Channel::Forecasts,
                Channel::Predictions,
                Channel::Stats,
                Channel::Acks,
            ],
            Role::Gpu => &[Channel::Windows, Channel::Forecasts, Channel::Stats],
            Role::Fleet => &[
                Channel::Frames,
                Channel::Predictions,
                Channel::Stats,
                Channel::Acks,
            ],
        }
    }
}

/// One intersection of an edge host: its service prefix and the recording replayed.
#[derive(Debug, Clone, PartialEq)]
pub struct Intersection {
    pub prefix: String,
    pub data: PathBuf,
}

/// An edge host's settings.
#[derive(Debug, Clone, PartialEq)]
pub struct EdgeRole {
    pub intersections: Vec<Intersection>,
    pub speed: Speed,
    pub delivery: Delivery,
    /// Observed and predicted frames, samples per agent: those of the GPU host's model.
    pub obs_len: usize,
    pub pred_len: usize,
    pub k: usize,
    pub stride: u32,
    /// The guard's deadline and misses in a row (`crate::guard::GuardConfig`).
    pub deadline: Duration,
    pub misses: u32,
    /// Remote stages every intersection waits for before its replay starts.
    pub wait_for: Vec<Stage>,
    /// How long they are waited for; then replay starts without them.
    pub wait: Duration,
    /// Under lossless delivery: the windows an intersection's assemble may have out
    /// that the fleet host's metrics has not acknowledged ([`DEFAULT_CREDITS`]).
    pub credits: usize,
}

/// Windows out per intersection under lossless delivery, unacknowledged: at most half of
/// what the far side of a tunnel keeps per service (the Zenoh carrier's inbox of 64),
/// so that no queue between an edge's assemble and the fleet host's metrics overflows
/// however slow the GPU host is, and more than the GPU host needs in flight to batch.
pub const DEFAULT_CREDITS: usize = 32;

/// A GPU host's settings.
#[derive(Debug, Clone, PartialEq)]
pub struct GpuRole {
    pub prefixes: Vec<String>,
    /// Checkpoint folder or checkpoint served (none: constant velocity).
    pub checkpoint: Option<PathBuf>,
    pub device: String,
    pub k: usize,
    pub pred_len: usize,
    pub max_batch: usize,
    pub dt_s: f64,
    pub seed: u64,
    pub serve_stale: bool,
    pub delivery: Delivery,
}

/// A fleet host's settings.
#[derive(Debug, Clone, PartialEq)]
pub struct FleetRole {
    pub prefixes: Vec<String>,
    /// Folder of the reports, one `<prefix as a file name>.json` per intersection.
    pub reports: PathBuf,
    pub rolling_s: f64,
    pub dt_s: f64,
    /// The live view: the overview of every intersection on this address, the i-th
    /// intersection's own page on its port + 1 + i.
    pub view: Option<std::net::SocketAddr>,
    /// Lanelet2 maps drawn under an intersection's view, by prefix.
    pub maps: Vec<(String, PathBuf)>,
    /// Acknowledge every window scored: the credits of edges under lossless delivery
    /// (`kigan host fleet --lossless`).
    pub acks: bool,
}

impl FleetRole {
    /// Where the metrics report of `prefix` is written.
    pub fn report(&self, prefix: &str) -> PathBuf {
        self.reports.join(format!("{}.json", file_name_of(prefix)))
    }
}

/// What the host runs.
#[derive(Debug, Clone, PartialEq)]
pub enum RoleConfig {
    Edge(EdgeRole),
    Gpu(GpuRole),
    Fleet(FleetRole),
}

impl RoleConfig {
    pub fn role(&self) -> Role {
        match self {
            RoleConfig::Edge(_) => Role::Edge,
            RoleConfig::Gpu(_) => Role::Gpu,
            RoleConfig::Fleet(_) => Role::Fleet,
        }
    }

    /// The intersections' service prefixes, in the order given.
    pub fn prefixes(&self) -> Vec<String> {
        match self {
            RoleConfig::Edge(e) => e.intersections.iter().map(|i| i.prefix.clone()).collect(),
            RoleConfig::Gpu(g) => g.prefixes.clone(),
            RoleConfig::Fleet(f) => f.prefixes.clone(),
        }
    }
}

/// A host's settings.
#[derive(Debug, Clone, PartialEq)]
pub struct HostConfig {
    pub role: RoleConfig,
    /// Zenoh endpoints the tunnel listens on and connects to.
    pub listen: Vec<String>,
    pub connect: Vec<String>,
    /// The `kigan` binary (default: this executable) and `kigan-link` (default: beside
    /// it).
    pub exe: Option<PathBuf>,
    pub link_exe: Option<PathBuf>,
    /// Each process's stderr as `<name>.log`, its stdout as `<name>.out`.
    pub logs: PathBuf,
    /// How long the tunnel and each consumer may take to come up.
    pub startup_timeout: Duration,
    /// How long stages get between SIGTERM and SIGKILL.
    pub grace: Duration,
}

/// The program a planned process runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Program {
    Kigan,
    Link,
}

/// One process of a host's plan.
#[derive(Debug, Clone, PartialEq)]
pub struct Proc {
    /// Log name: `<stage>-<prefix as a file name>` (`link`, `infer` for the ones of
    /// every prefix).
    pub name: String,
    pub program: Program,
    pub args: Vec<String>,
    /// The stage and the prefixes (by index) it announces itself on.
    pub stage: Option<(Stage, Vec<usize>)>,
}

/// Which processes a host starts, in order.
#[derive(Debug, Clone, PartialEq)]
pub struct HostPlan {
    pub role: Role,
    pub prefixes: Vec<String>,
    pub link: Proc,
    /// Started one after another, each waited for until it announced itself ready.
    pub consumers: Vec<Proc>,
    /// Edge: the replays, started once the remote stages were heard (or the wait is
    /// over).
    pub producers: Vec<Proc>,
    /// Stages whose presence this host repeats while they run.
    pub present: Vec<Stage>,
    /// Remote stages waited for before the producers start, and how long.
    pub wait_for: Vec<Stage>,
    pub wait: Duration,
    /// Fleet: the overview page's address and its tiles (each intersection's page).
    pub overview: Option<(std::net::SocketAddr, Vec<Tile>)>,
}

/// `prefix` as a file name: every character but ASCII letters, digits, `-` and `.`
/// becomes `_`.
pub fn file_name_of(prefix: &str) -> String {
    prefix
        .trim_matches('/')
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '.' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// Why a host's settings cannot be planned.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PlanError {
    #[error("host: no intersection given (--prefix, or --intersection for an edge)")]
    Empty,
    #[error("host: the prefix {0} is given twice")]
    Twice(String),
    #[error("host: the prefixes {0} and {1} make the same log and report file name {2}")]
    SameFile(String, String, String),
    #[error("host: the live view's port {port} + {n} intersections goes past 65535")]
    ViewPorts { port: u16, n: usize },
    #[error("host: --map {0}=…: no such intersection (--prefix)")]
    MapPrefix(String),
    #[error("host: --map draws on the live view: give --view too")]
    MapWithoutView,
}

fn flag_if(on: bool, flag: &str) -> Vec<String> {
    if on { vec![flag.to_string()] } else { vec![] }
}

fn lossless(d: Delivery) -> Vec<String> {
    flag_if(d == Delivery::Lossless, "--lossless")
}

fn strings<const N: usize>(v: [&str; N]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

/// The processes of a host. `dt_s[i]`: seconds per frame of an edge's i-th recording
/// (unused by the other roles).
pub fn plan(cfg: &HostConfig, dt_s: &[f64]) -> Result<HostPlan, PlanError> {
    let prefixes = cfg.role.prefixes();
    if prefixes.is_empty() {
        return Err(PlanError::Empty);
    }
    let mut files: BTreeMap<String, &String> = BTreeMap::new();
    for (i, p) in prefixes.iter().enumerate() {
        if prefixes[..i].contains(p) {
            return Err(PlanError::Twice(p.clone()));
        }
        if let Some(other) = files.insert(file_name_of(p), p) {
            return Err(PlanError::SameFile(
                other.clone(),
                p.clone(),
                file_name_of(p),
            ));
        }
    }
    let role = cfg.role.role();
    let channels = role
        .channels()
        .iter()
        .map(|c| c.spec().name)
        .collect::<Vec<_>>()
        .join(",");
    let mut link_args = Vec::new();
    for p in &prefixes {
        link_args.extend(["--prefix".to_string(), p.clone()]);
    }
    for l in &cfg.listen {
        link_args.extend(["--listen".to_string(), l.clone()]);
    }
    for c in &cfg.connect {
        link_args.extend(["--connect".to_string(), c.clone()]);
    }
    link_args.extend(["--channels".to_string(), channels]);
    let link = Proc {
        name: "link".into(),
        program: Program::Link,
        args: link_args,
        stage: None,
    };
    let proc = |stage: Stage, i: usize, args: Vec<String>| Proc {
        name: format!("{}-{}", stage.name(), file_name_of(&prefixes[i])),
        program: Program::Kigan,
        args: [strings([stage.name(), "--prefix", &prefixes[i]]), args].concat(),
        stage: Some((stage, vec![i])),
    };
    let mut out = HostPlan {
        role,
        prefixes: prefixes.clone(),
        link,
        consumers: Vec::new(),
        producers: Vec::new(),
        present: Vec::new(),
        wait_for: Vec::new(),
        wait: Duration::ZERO,
        overview: None,
    };
    match &cfg.role {
        RoleConfig::Edge(e) => {
            for (i, x) in e.intersections.iter().enumerate() {
                let dt = dt_s
                    .get(i)
                    .copied()
                    .unwrap_or(kigan_data::dataset::SIND_DT_S);
                let deadline_ms = e.deadline.as_secs_f64() * 1e3;
                out.consumers.push(proc(
                    Stage::Guard,
                    i,
                    [
                        strings([
                            "--k",
                            &e.k.to_string(),
                            "--pred",
                            &e.pred_len.to_string(),
                            "--dt-s",
                            &dt.to_string(),
                            "--deadline-ms",
                            &deadline_ms.to_string(),
                            "--misses",
                            &e.misses.to_string(),
                        ]),
                        lossless(e.delivery),
                    ]
                    .concat(),
                ));
                let credits = if e.delivery == Delivery::Lossless {
                    strings(["--credits", &e.credits.to_string()])
                } else {
                    vec![]
                };
                out.consumers.push(proc(
                    Stage::Assemble,
                    i,
                    [
                        strings([
                            "--obs",
                            &e.obs_len.to_string(),
                            "--stride",
                            &e.stride.to_string(),
                        ]),
                        lossless(e.delivery),
                        credits,
                    ]
                    .concat(),
                ));
                let mut replay = strings(["--speed", &e.speed.to_string(), "--data"]);
                replay.push(x.data.display().to_string());
                out.producers.push(proc(
                    Stage::Replay,
                    i,
                    [replay, lossless(e.delivery)].concat(),
                ));
            }
            out.wait_for = e.wait_for.clone();
            out.wait = e.wait;
        }
        RoleConfig::Gpu(g) => {
            let mut args = strings(["infer", "--forecasts", "--prefix", &prefixes[0]]);
            for p in &prefixes[1..] {
                args.extend(["--also-prefix".to_string(), p.clone()]);
            }
            args.extend(strings([
                "--k",
                &g.k.to_string(),
                "--pred",
                &g.pred_len.to_string(),
                "--max-batch",
                &g.max_batch.to_string(),
                "--device",
                &g.device,
                "--dt-s",
                &g.dt_s.to_string(),
                "--seed",
                &g.seed.to_string(),
            ]));
            if let Some(c) = &g.checkpoint {
                args.extend(["--checkpoint".to_string(), c.display().to_string()]);
            }
            args.extend(flag_if(g.serve_stale, "--serve-stale"));
            args.extend(lossless(g.delivery));
            out.consumers.push(Proc {
                name: "infer".into(),
                program: Program::Kigan,
                args,
                stage: Some((Stage::Infer, (0..prefixes.len()).collect())),
            });
            out.present = vec![Stage::Infer];
        }
        RoleConfig::Fleet(f) => {
            if let Some((p, _)) = f.maps.iter().find(|(p, _)| !prefixes.contains(p)) {
                return Err(PlanError::MapPrefix(p.clone()));
            }
            if f.view.is_none() && !f.maps.is_empty() {
                return Err(PlanError::MapWithoutView);
            }
            let mut tiles = Vec::new();
            for (i, p) in prefixes.iter().enumerate() {
                let report = f.report(p);
                let mut args = strings([
                    "--rolling-s",
                    &f.rolling_s.to_string(),
                    "--dt-s",
                    &f.dt_s.to_string(),
                    "--report",
                ]);
                args.push(report.display().to_string());
                if let Some(v) = f.view {
                    let port = usize::from(v.port()) + 1 + i;
                    let port = u16::try_from(port).map_err(|_| PlanError::ViewPorts {
                        port: v.port(),
                        n: prefixes.len(),
                    })?;
                    args.extend([
                        "--view".to_string(),
                        std::net::SocketAddr::new(v.ip(), port).to_string(),
                    ]);
                    tiles.push(Tile {
                        name: p.clone(),
                        port,
                    });
                }
                if let Some((_, m)) = f.maps.iter().rev().find(|(q, _)| q == p) {
                    args.extend(["--map".to_string(), m.display().to_string()]);
                }
                args.extend(flag_if(f.acks, "--acks"));
                out.consumers.push(proc(Stage::Metrics, i, args));
            }
            out.overview = f.view.map(|v| (v, tiles));
            out.present = vec![Stage::Metrics];
        }
    }
    Ok(out)
}

/// Why a host failed; each names the process and its log.
#[derive(Debug, thiserror::Error)]
pub enum HostError {
    #[error(transparent)]
    Plan(#[from] PlanError),
    #[error("host: {0}")]
    Data(#[from] ReplayError),
    #[error("host: the overview: {0}")]
    View(#[from] ViewError),
    #[error("host: cannot find this executable to start the stages: {0}")]
    Exe(#[source] std::io::Error),
    #[error("host: cannot create the log folder {path}: {source}")]
    Logs {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("host: cannot start {name} ({exe}): {source}")]
    Spawn {
        name: String,
        exe: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "host: prefix {prefix} is in use by live processes of this domain (services {services:?})"
    )]
    PrefixInUse {
        prefix: String,
        services: Vec<String>,
    },
    #[error("host: the tunnel did not come up: it said {line:?} (log {log})")]
    Link { line: String, log: PathBuf },
    #[error("host: {name} did not announce itself within {timeout:?} (log {log})")]
    NotReady {
        name: String,
        timeout: Duration,
        log: PathBuf,
    },
    #[error("host: {name} {status} (log {log})")]
    Failed {
        name: String,
        status: String,
        log: PathBuf,
    },
    #[error("host: {0}")]
    Ipc(#[from] IpcError),
}

/// How a host ended.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum HostStatus {
    /// Every stage ended by itself, successfully.
    Ok,
    /// Stopped on request (the signal).
    Interrupted(i32),
}

/// What a finished host did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct HostOutcome {
    pub role: Role,
    pub status: HostStatus,
    pub prefixes: Vec<String>,
    /// Edge: per prefix, the remote stages not heard before its replay started.
    pub not_heard: BTreeMap<String, Vec<Stage>>,
    /// Seconds from the start to the last stage's end.
    pub wall_s: f64,
    /// Every stage process: how it ended and its stdout, as JSON where it is JSON (the
    /// guard's and infer's summaries); the fleet's metrics: the report.
    pub stages: BTreeMap<String, StageOutcome>,
    pub logs: PathBuf,
}

/// One stage process of a finished host.
#[derive(Debug, Clone, serde::Serialize)]
pub struct StageOutcome {
    pub status: String,
    pub output: Option<serde_json::Value>,
}

struct Running {
    proc: Proc,
    pid: i32,
    child: std::process::Child,
    exited: Option<(bool, String)>,
}

struct Host {
    cfg: HostConfig,
    plan: HostPlan,
    exe: PathBuf,
    link_exe: PathBuf,
    running: Vec<Running>,
}

impl Drop for Host {
    fn drop(&mut self) {
        // A failed host: whatever still runs is stopped (SIGTERM, then SIGKILL).
        if self.running.iter().any(|r| r.exited.is_none()) {
            self.stop_all();
        }
    }
}

impl Host {
    fn log(&self, name: &str) -> PathBuf {
        self.cfg.logs.join(format!("{name}.log"))
    }

    fn spawn(&mut self, proc: &Proc, piped: bool) -> Result<usize, HostError> {
        let exe = match proc.program {
            Program::Kigan => self.exe.clone(),
            Program::Link => self.link_exe.clone(),
        };
        let file = |ext: &str| {
            let path = self.cfg.logs.join(format!("{}.{ext}", proc.name));
            std::fs::File::create(&path).map_err(|source| HostError::Logs { path, source })
        };
        let mut cmd = Command::new(&exe);
        cmd.args(&proc.args)
            .stdin(Stdio::null())
            .stderr(file("log")?)
            .stdout(if piped {
                Stdio::piped()
            } else {
                file("out")?.into()
            });
        die_with_parent(&mut cmd);
        let child = cmd.spawn().map_err(|source| HostError::Spawn {
            name: proc.name.clone(),
            exe,
            source,
        })?;
        eprintln!("kigan host: started {} (pid {})", proc.name, child.id());
        self.running.push(Running {
            proc: proc.clone(),
            pid: child.id() as i32,
            child,
            exited: None,
        });
        Ok(self.running.len() - 1)
    }

    /// Reaps every child that has exited; the first failure, unless `stopping`.
    fn reap(&mut self, stopping: bool) -> Result<(), HostError> {
        let mut failed = None;
        for r in &mut self.running {
            if r.exited.is_some() {
                continue;
            }
            if let Some((status, _usage)) = try_reap(r.pid) {
                let (ok, text) = describe(status);
                eprintln!("kigan host: {} {text}", r.proc.name);
                if !ok && failed.is_none() {
                    failed = Some((r.proc.name.clone(), text.clone()));
                }
                r.exited = Some((ok, text));
            }
        }
        match failed {
            Some((name, status)) if !stopping => Err(HostError::Failed {
                log: self.log(&name),
                name,
                status,
            }),
            _ => Ok(()),
        }
    }

    /// SIGTERM to every child still running (the tunnel last), SIGKILL after the grace.
    fn stop_all(&mut self) {
        let order: Vec<usize> = (0..self.running.len())
            .filter(|&i| self.running[i].proc.program == Program::Kigan)
            .chain(
                (0..self.running.len()).filter(|&i| self.running[i].proc.program == Program::Link),
            )
            .collect();
        for i in order {
            let r = &self.running[i];
            if r.exited.is_none() {
                send_signal(r.pid, libc::SIGTERM);
            }
        }
        let deadline = Instant::now() + self.cfg.grace;
        while self.running.iter().any(|r| r.exited.is_none()) && Instant::now() < deadline {
            let _ = self.reap(true);
            std::thread::sleep(Duration::from_millis(20));
        }
        for r in &mut self.running {
            if r.exited.is_none() {
                send_signal(r.pid, libc::SIGKILL);
                let _ = r.child.wait();
                r.exited = Some((false, "was killed by signal 9 (SIGKILL)".into()));
            }
        }
    }

    /// Reads the tunnel's first stdout line and checks that its services are held.
    fn link_up(&mut self, i: usize) -> Result<(), HostError> {
        let out = self.running[i].child.stdout.as_mut().expect("piped stdout");
        let line = read_line(out);
        if line.contains("\"tunnel\":\"up\"") {
            // The later lines (bridged / unbridged, as the peers come and go) go on
            // into `link.out`, copied by a thread of their own until the tunnel ends.
            let mut rest = self.running[i].child.stdout.take().expect("piped stdout");
            let path = self.cfg.logs.join("link.out");
            let mut file =
                std::fs::File::create(&path).map_err(|source| HostError::Logs { path, source })?;
            use std::io::Write;
            let _ = writeln!(file, "{line}");
            std::thread::spawn(move || std::io::copy(&mut rest, &mut file));
            Ok(())
        } else {
            Err(HostError::Link {
                line,
                log: self.log("link"),
            })
        }
    }
}

/// Runs the host to its end (module docs).
pub fn run(cfg: HostConfig) -> Result<HostOutcome, HostError> {
    stop::install_child_notices().map_err(IpcError::from)?;
    let dt_s = match &cfg.role {
        RoleConfig::Edge(e) => e
            .intersections
            .iter()
            .map(|x| replay::load(&x.data).map(|ds| ds.dt_s))
            .collect::<Result<Vec<_>, _>>()?,
        _ => Vec::new(),
    };
    let plan = plan(&cfg, &dt_s)?;
    std::fs::create_dir_all(&cfg.logs).map_err(|source| HostError::Logs {
        path: cfg.logs.clone(),
        source,
    })?;
    if let RoleConfig::Fleet(f) = &cfg.role {
        std::fs::create_dir_all(&f.reports).map_err(|source| HostError::Logs {
            path: f.reports.clone(),
            source,
        })?;
        for p in &plan.prefixes {
            let _ = std::fs::remove_file(f.report(p));
        }
    }
    for p in &plan.prefixes {
        let cleaned = ipc::cleanup(p)?;
        if !cleaned.services_left.is_empty() {
            return Err(HostError::PrefixInUse {
                prefix: p.clone(),
                services: cleaned.services_left,
            });
        }
    }
    let exe = match &cfg.exe {
        Some(p) => p.clone(),
        None => std::env::current_exe().map_err(HostError::Exe)?,
    };
    let link_exe = cfg
        .link_exe
        .clone()
        .unwrap_or_else(|| exe.with_file_name("kigan-link"));
    let node = ipc::node("kigan-host")?;
    let names: Vec<Names> = plan.prefixes.iter().map(|p| Names::new(p)).collect();
    let listeners = names
        .iter()
        .map(|n| ReadyListener::open(&node, n))
        .collect::<Result<Vec<_>, _>>()?;
    let notifiers = names
        .iter()
        .map(|n| ReadyNotifier::open(&node, n))
        .collect::<Result<Vec<_>, _>>()?;
    // Listening before any stage starts: a taken port fails the host, not the page.
    let _overview = match &plan.overview {
        Some((addr, tiles)) => {
            let o = OverviewServer::start(&addr.to_string(), tiles.clone())?;
            tracing::info!(url = %format!("http://{}/", o.addr()), "fleet overview");
            eprintln!("{{\"overview\":\"http://{}/\"}}", o.addr());
            Some(o)
        }
        None => None,
    };
    let mut host = Host {
        cfg,
        plan: plan.clone(),
        exe,
        link_exe,
        running: Vec::new(),
    };
    let t0 = Instant::now();

    let ws = ipc::waitset()?;
    let stop_waker = stop::waker().map_err(IpcError::from)?;
    let child_waker = stop::child_waker().map_err(IpcError::from)?;
    let att = |e: iceoryx2::waitset::WaitSetAttachmentError| IpcError::WaitSet(e.into());
    let _g1 = ws.attach_notification(&stop_waker).map_err(att)?;
    let _g2 = ws.attach_notification(&child_waker).map_err(att)?;
    let _gl = listeners
        .iter()
        .map(|l| ws.attach_notification(l.listener()).map_err(att))
        .collect::<Result<Vec<_>, _>>()?;
    // Per prefix, every announcement heard on it, local or remote, once each. A local
    // consumer counts as up on its own ready announcement (another host's presence of
    // the same stage does not stand for it); a remote stage counts as either.
    let mut heard: Vec<Vec<Heard>> = vec![Vec::new(); names.len()];
    let listen = |heard: &mut Vec<Vec<Heard>>| -> Result<(), HostError> {
        for (l, h) in listeners.iter().zip(heard.iter_mut()) {
            for a in l.take_heard()? {
                if !h.contains(&a) {
                    h.push(a);
                }
            }
        }
        Ok(())
    };
    // One wait of at most `t`; `Some(signal)` when a stop was requested.
    let wait = |t: Duration| -> Result<Option<i32>, HostError> {
        let w = ipc::wait_once(&ws, Some(t), |_| CallbackProgression::Continue)?;
        stop::drain_child_notices();
        Ok(match w {
            ipc::Wake::Stop(s) => Some(s),
            ipc::Wake::Ran => None,
        })
    };
    let interrupted = |host: &mut Host, s: i32| {
        host.stop_all();
        Ok(outcome(
            host,
            HostStatus::Interrupted(s),
            BTreeMap::new(),
            t0.elapsed(),
        ))
    };

    let link = host.plan.link.clone();
    let li = host.spawn(&link, true)?;
    host.link_up(li)?;

    for c in plan.consumers.clone() {
        host.spawn(&c, false)?;
        let (stage, on) = c.stage.clone().expect("a consumer is a stage");
        let deadline = Instant::now() + host.cfg.startup_timeout;
        loop {
            listen(&mut heard)?;
            if on.iter().all(|&i| heard[i].contains(&Heard::Ready(stage))) {
                break;
            }
            host.reap(false)?;
            let now = Instant::now();
            if now >= deadline {
                return Err(HostError::NotReady {
                    log: host.log(&c.name),
                    name: c.name.clone(),
                    timeout: host.cfg.startup_timeout,
                });
            }
            if let Some(s) = wait(deadline - now)? {
                return interrupted(&mut host, s);
            }
        }
    }

    // Presence: each running stage of `plan.present` on each prefix it serves (every
    // consumer has announced itself ready by now).
    let announce = |host: &Host| -> Result<(), HostError> {
        for r in host.running.iter().filter(|r| r.exited.is_none()) {
            if let Some((stage, on)) = &r.proc.stage
                && plan.present.contains(stage)
            {
                for &i in on {
                    notifiers[i].present(*stage)?;
                }
            }
        }
        Ok(())
    };
    announce(&host)?;
    let mut last_presence = Instant::now();

    let mut not_heard = BTreeMap::new();
    if !plan.producers.is_empty() {
        let deadline = Instant::now() + plan.wait;
        loop {
            listen(&mut heard)?;
            let missing = |i: usize| -> Vec<Stage> {
                plan.wait_for
                    .iter()
                    .filter(|&&s| !heard[i].iter().any(|h| h.stage() == s))
                    .copied()
                    .collect()
            };
            let now = Instant::now();
            if (0..names.len()).all(|i| missing(i).is_empty()) || now >= deadline {
                for (i, p) in plan.prefixes.iter().enumerate() {
                    let m = missing(i);
                    if !m.is_empty() {
                        eprintln!(
                            "kigan host: {p}: {m:?} not heard within {:?}; replay starts without them",
                            plan.wait
                        );
                        not_heard.insert(p.clone(), m);
                    }
                }
                break;
            }
            host.reap(false)?;
            if let Some(s) = wait((deadline - now).min(Duration::from_millis(200)))? {
                return interrupted(&mut host, s);
            }
        }
        for p in plan.producers.clone() {
            host.spawn(&p, false)?;
        }
    }

    // Until every stage has ended: presence repeated, failures stop the host. The
    // announcements heard are taken on every wake-up (a pending one would wake the
    // wait again at once).
    loop {
        listen(&mut heard)?;
        host.reap(false)?;
        let stages_left = host
            .running
            .iter()
            .filter(|r| r.proc.program == Program::Kigan && r.exited.is_none())
            .count();
        if stages_left == 0 {
            break;
        }
        if host.running[li].exited.is_some() {
            return Err(HostError::Failed {
                name: "link".into(),
                status: "ended while the stages ran".into(),
                log: host.log("link"),
            });
        }
        if last_presence.elapsed() >= PRESENCE_EVERY {
            announce(&host)?;
            last_presence = Instant::now();
        }
        if let Some(s) = wait(PRESENCE_EVERY.saturating_sub(last_presence.elapsed()))? {
            return interrupted(&mut host, s);
        }
    }
    let wall = t0.elapsed();
    std::thread::sleep(DRAIN);
    // Only the tunnel is left: stopped as every child is, and it must end well.
    host.stop_all();
    if let Some((false, status)) = &host.running[li].exited {
        return Err(HostError::Failed {
            name: "link".into(),
            status: status.clone(),
            log: host.log("link"),
        });
    }
    Ok(outcome(&host, HostStatus::Ok, not_heard, wall))
}

fn outcome(
    host: &Host,
    status: HostStatus,
    not_heard: BTreeMap<String, Vec<Stage>>,
    wall: Duration,
) -> HostOutcome {
    let fleet = match &host.cfg.role {
        RoleConfig::Fleet(f) => Some(f),
        _ => None,
    };
    let mut stages = BTreeMap::new();
    for r in &host.running {
        if r.proc.program == Program::Link {
            continue;
        }
        let read = |path: &Path| {
            std::fs::read_to_string(path)
                .ok()
                .and_then(|t| serde_json::from_str(t.trim()).ok())
        };
        let output = match (fleet, r.proc.stage.as_ref()) {
            (Some(f), Some((Stage::Metrics, on))) => read(&f.report(&host.plan.prefixes[on[0]])),
            _ => read(&host.cfg.logs.join(format!("{}.out", r.proc.name))),
        };
        stages.insert(
            r.proc.name.clone(),
            StageOutcome {
                status: r
                    .exited
                    .as_ref()
                    .map_or("still running".into(), |e| e.1.clone()),
                output,
            },
        );
    }
    HostOutcome {
        role: host.plan.role,
        status,
        prefixes: host.plan.prefixes.clone(),
        not_heard,
        wall_s: wall.as_secs_f64(),
        stages,
        logs: host.cfg.logs.clone(),
    }
}

/// The defaults of an edge's settings that are the stages' own.
impl EdgeRole {
    pub fn new(intersections: Vec<Intersection>) -> EdgeRole {
        let guard = crate::guard::GuardConfig::default();
        let assemble = crate::assemble::AssembleConfig::default();
        EdgeRole {
            intersections,
            speed: Speed::default(),
            delivery: Delivery::Lossy,
            obs_len: assemble.obs_len,
            pred_len: guard.pred_len,
            k: guard.k,
            stride: assemble.stride,
            deadline: guard.deadline,
            misses: guard.misses_to_fall_back,
            wait_for: vec![Stage::Metrics, Stage::Infer],
            wait: Duration::from_secs(60),
            credits: DEFAULT_CREDITS,
        }
    }
}

/// The defaults of a GPU host's settings that are infer's own.
impl GpuRole {
    pub fn new(prefixes: Vec<String>) -> GpuRole {
        let infer = InferConfig::default();
        GpuRole {
            prefixes,
            checkpoint: None,
            device: infer.device,
            k: infer.k,
            pred_len: infer.pred_len,
            max_batch: infer.max_batch,
            dt_s: infer.dt_s,
            seed: infer.seed,
            serve_stale: infer.serve_stale,
            delivery: Delivery::Lossy,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn host(role: RoleConfig) -> HostConfig {
        HostConfig {
            role,
            listen: vec!["tcp/127.0.0.1:7001".into()],
            connect: vec!["tcp/127.0.0.1:7000".into()],
            exe: None,
            link_exe: None,
            logs: PathBuf::from("/tmp/logs"),
            startup_timeout: Duration::from_secs(60),
            grace: Duration::from_secs(5),
        }
    }

    fn edge() -> EdgeRole {
        EdgeRole::new(vec![
            Intersection {
                prefix: "city/a".into(),
                data: "/rec/a".into(),
            },
            Intersection {
                prefix: "city/b".into(),
                data: "/rec/b".into(),
            },
        ])
    }

    #[test]
    fn an_edge_runs_guard_and_assemble_per_intersection_then_the_replays() {
        let p = plan(&host(RoleConfig::Edge(edge())), &[0.1, 0.04]).unwrap();
        let names = |v: &[Proc]| v.iter().map(|p| p.name.clone()).collect::<Vec<_>>();
        assert_eq!(
            names(&p.consumers),
            [
                "guard-city_a",
                "assemble-city_a",
                "guard-city_b",
                "assemble-city_b"
            ]
        );
        assert_eq!(names(&p.producers), ["replay-city_a", "replay-city_b"]);
        assert_eq!(p.wait_for, [Stage::Metrics, Stage::Infer]);
        assert!(p.present.is_empty());
        // Each guard answers in its own recording's time step.
        let guard_b = &p.consumers[2].args;
        let dt = guard_b.iter().position(|a| a == "--dt-s").unwrap();
        assert_eq!(guard_b[dt + 1], "0.04");
        assert_eq!(&guard_b[..3], ["guard", "--prefix", "city/b"]);
        assert_eq!(
            p.producers[1].args,
            [
                "replay", "--prefix", "city/b", "--speed", "1", "--data", "/rec/b"
            ]
        );
        assert_eq!(
            p.link.args,
            [
                "--prefix",
                "city/a",
                "--prefix",
                "city/b",
                "--listen",
                "tcp/127.0.0.1:7001",
                "--connect",
                "tcp/127.0.0.1:7000",
                "--channels",
                "frames,windows,forecasts,predictions,stats,acks"
            ]
        );
        assert!(!p.consumers[1].args.contains(&"--credits".to_string()));
        let mut lossless = edge();
        lossless.delivery = Delivery::Lossless;
        lossless.credits = 7;
        let p = plan(&host(RoleConfig::Edge(lossless)), &[0.1, 0.1]).unwrap();
        assert!(
            p.consumers
                .iter()
                .chain(&p.producers)
                .all(|c| c.args.contains(&"--lossless".to_string()))
        );
        // Each assemble spends its credits and waits for the fleet host's
        // acknowledgements.
        for a in [&p.consumers[1], &p.consumers[3]] {
            assert!(a.args.ends_with(&["--credits".into(), "7".into()]), "{a:?}");
        }
    }

    #[test]
    fn a_gpu_host_runs_one_infer_for_every_intersection_and_repeats_its_presence() {
        let mut g = GpuRole::new(vec!["city/a".into(), "city/b".into(), "city/c".into()]);
        g.checkpoint = Some("/models/m".into());
        let p = plan(&host(RoleConfig::Gpu(g)), &[]).unwrap();
        assert_eq!(p.consumers.len(), 1);
        let infer = &p.consumers[0];
        assert_eq!(infer.stage, Some((Stage::Infer, vec![0, 1, 2])));
        assert_eq!(
            &infer.args[..8],
            [
                "infer",
                "--forecasts",
                "--prefix",
                "city/a",
                "--also-prefix",
                "city/b",
                "--also-prefix",
                "city/c"
            ]
        );
        let c = infer.args.iter().position(|a| a == "--checkpoint").unwrap();
        assert_eq!(infer.args[c + 1], "/models/m");
        assert!(p.producers.is_empty() && p.wait_for.is_empty());
        assert_eq!(p.present, [Stage::Infer]);
        assert!(
            p.link
                .args
                .ends_with(&["--channels".into(), "windows,forecasts,stats".into()])
        );
    }

    #[test]
    fn a_fleet_host_scores_each_intersection_into_its_own_report_and_view() {
        let f = FleetRole {
            prefixes: vec!["city/a".into(), "city/b".into()],
            reports: "/r".into(),
            rolling_s: 0.0,
            dt_s: 0.1,
            view: Some("127.0.0.1:8080".parse().unwrap()),
            maps: vec![("city/b".into(), "/maps/b.osm".into())],
            acks: false,
        };
        let p = plan(&host(RoleConfig::Fleet(f.clone())), &[]).unwrap();
        let arg = |i: usize, flag: &str| {
            let a = &p.consumers[i].args;
            a[a.iter().position(|x| x == flag).unwrap() + 1].clone()
        };
        assert_eq!(arg(0, "--report"), "/r/city_a.json");
        assert_eq!(arg(1, "--report"), "/r/city_b.json");
        assert_eq!(arg(0, "--view"), "127.0.0.1:8081");
        assert_eq!(arg(1, "--view"), "127.0.0.1:8082");
        assert!(!p.consumers[0].args.contains(&"--map".to_string()));
        assert_eq!(arg(1, "--map"), "/maps/b.osm");
        let (addr, tiles) = p.overview.clone().expect("an overview");
        assert_eq!(addr.to_string(), "127.0.0.1:8080");
        assert_eq!(
            tiles,
            [
                Tile {
                    name: "city/a".into(),
                    port: 8081
                },
                Tile {
                    name: "city/b".into(),
                    port: 8082
                }
            ]
        );
        assert_eq!(p.present, [Stage::Metrics]);
        assert!(
            p.link
                .args
                .ends_with(&["--channels".into(), "frames,predictions,stats,acks".into()])
        );
        assert!(!p.consumers[0].args.contains(&"--acks".to_string()));
        let mut lossless = f.clone();
        lossless.acks = true;
        let p = plan(&host(RoleConfig::Fleet(lossless)), &[]).unwrap();
        assert!(
            p.consumers
                .iter()
                .all(|c| c.args.contains(&"--acks".to_string()))
        );
        let mut high = f.clone();
        high.view = Some("127.0.0.1:65534".parse().unwrap());
        assert_eq!(
            plan(&host(RoleConfig::Fleet(high)), &[]).unwrap_err(),
            PlanError::ViewPorts { port: 65534, n: 2 }
        );
        let mut stray = f.clone();
        stray.maps.push(("city/c".into(), "/maps/c.osm".into()));
        assert_eq!(
            plan(&host(RoleConfig::Fleet(stray)), &[]).unwrap_err(),
            PlanError::MapPrefix("city/c".into())
        );
        let mut blind = f;
        blind.view = None;
        assert_eq!(
            plan(&host(RoleConfig::Fleet(blind)), &[]).unwrap_err(),
            PlanError::MapWithoutView
        );
    }

    #[test]
    fn prefixes_must_be_distinct_as_services_and_as_file_names() {
        let g = |v: &[&str]| {
            plan(
                &host(RoleConfig::Gpu(GpuRole::new(
                    v.iter().map(|s| s.to_string()).collect(),
                ))),
                &[],
            )
        };
        assert_eq!(g(&[]).unwrap_err(), PlanError::Empty);
        assert_eq!(
            g(&["a", "b", "a"]).unwrap_err(),
            PlanError::Twice("a".into())
        );
        assert_eq!(
            g(&["x/a", "x_a"]).unwrap_err(),
            PlanError::SameFile("x/a".into(), "x_a".into(), "x_a".into())
        );
        assert_eq!(file_name_of("/kigan/42/"), "kigan_42");
    }

    #[test]
    fn the_channels_of_the_roles_meet() {
        // Every channel an edge sends or receives is one a gpu or fleet host carries,
        // and the gpu and fleet hosts share only the stage reports.
        for c in Role::Edge.channels() {
            assert!(
                Role::Gpu.channels().contains(c) || Role::Fleet.channels().contains(c),
                "{c:?}"
            );
        }
        let shared: Vec<_> = Role::Gpu
            .channels()
            .iter()
            .filter(|c| Role::Fleet.channels().contains(c))
            .collect();
        assert_eq!(shared, [&Channel::Stats]);
    }
}
