//! `kigan host edge|gpu|fleet`: the flags of one host's part of a fleet; the work is
//! [`kigan_pipeline::host`]'s.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::{Args, Subcommand};

use kigan_pipeline::assemble::AssembleConfig;
use kigan_pipeline::guard::GuardConfig;
use kigan_pipeline::host::{
    self, EdgeRole, FleetRole, GpuRole, HostConfig, HostStatus, Intersection, RoleConfig,
};
use kigan_pipeline::infer::InferConfig;
use kigan_pipeline::ipc::{Delivery, Ending, Stage};
use kigan_pipeline::metrics::MetricsConfig;
use kigan_pipeline::replay::Speed;
use kigan_pipeline::stdout;

#[derive(Args, Debug)]
pub struct HostArgs {
    #[command(subcommand)]
    role: HostCmd,
}

#[derive(Subcommand, Debug)]
enum HostCmd {
    /// An edge box: per intersection replay, assemble and the guard (constant velocity
    /// for what the GPU host does not answer in time); windows to the GPU host,
    /// predictions and frames to the fleet host.
    Edge(EdgeArgs),
    /// A GPU host: one infer process for every intersection, their windows batched
    /// together.
    Gpu(GpuArgs),
    /// A fleet host: one metrics process per intersection, each writing its report.
    Fleet(FleetArgs),
}

/// The tunnel and the processes, for every role.
#[derive(Args, Debug)]
struct HostFlags {
    /// Zenoh endpoint this host's tunnel listens on, e.g. tcp/127.0.0.1:7447 (repeatable).
    #[arg(long)]
    listen: Vec<String>,
    /// Zenoh endpoint of another host's tunnel (repeatable).
    #[arg(long)]
    connect: Vec<String>,
    /// Folder of every process's log (<name>.log) and stdout (<name>.out) (default: a
    /// new folder in the temporary directory).
    #[arg(long)]
    logs: Option<PathBuf>,
    /// The kigan-link binary (default: beside this one).
    #[arg(long)]
    link_exe: Option<PathBuf>,
    /// Seconds the tunnel and each stage may take to come up.
    #[arg(long, default_value_t = 60.0)]
    startup_timeout_s: f64,
    /// Seconds between SIGTERM and SIGKILL when stopping the stages.
    #[arg(long, default_value_t = 5.0)]
    grace_s: f64,
}

#[derive(Args, Debug)]
struct EdgeArgs {
    /// An intersection: its service prefix and the recording replayed, as
    /// PREFIX=RECORDING (repeatable).
    #[arg(long = "intersection", value_name = "PREFIX=RECORDING", required = true, value_parser = parse_intersection)]
    intersections: Vec<Intersection>,
    /// N× real time (1 = real time) or "max".
    #[arg(long, default_value_t = Speed::default())]
    speed: Speed,
    /// Block on full subscriber buffers instead of dropping.
    #[arg(long)]
    lossless: bool,
    /// Observed frames per window (the GPU host's model's).
    #[arg(long, default_value_t = AssembleConfig::default().obs_len)]
    obs: usize,
    /// Predicted frames (the GPU host's model's).
    #[arg(long, default_value_t = GuardConfig::default().pred_len)]
    pred: usize,
    /// Samples per agent (the GPU host's).
    #[arg(long, default_value_t = GuardConfig::default().k)]
    k: usize,
    /// Window stride.
    #[arg(long, default_value_t = AssembleConfig::default().stride)]
    stride: u32,
    /// Milliseconds a window waits for its forecast before constant velocity answers it.
    #[arg(long, default_value_t = GuardConfig::default().deadline.as_secs_f64() * 1e3)]
    deadline_ms: f64,
    /// Missed deadlines in a row after which every window is answered with constant
    /// velocity at once, until a forecast comes back.
    #[arg(long, default_value_t = GuardConfig::default().misses_to_fall_back)]
    misses: u32,
    /// Remote stages each intersection waits for before its replay starts,
    /// comma-separated (metrics, infer).
    #[arg(long, value_delimiter = ',', default_value = "metrics,infer", value_parser = parse_stage)]
    wait_for: Vec<Stage>,
    /// Seconds they are waited for; then replay starts without them.
    #[arg(long, default_value_t = 60.0)]
    wait_s: f64,
    /// With --lossless: windows each intersection may have out that the fleet host
    /// (kigan host fleet --lossless) has not acknowledged.
    #[arg(long, default_value_t = kigan_pipeline::host::DEFAULT_CREDITS, requires = "lossless")]
    credits: usize,
    #[command(flatten)]
    host: HostFlags,
}

#[derive(Args, Debug)]
struct GpuArgs {
    /// Service prefix of an intersection served (repeatable).
    #[arg(long, required = true)]
    prefix: Vec<String>,
    /// A checkpoint folder (hot-reloaded) or one checkpoint; without: constant velocity.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Where the model runs: cpu or cuda.
    #[arg(long, default_value_t = InferConfig::default().device)]
    device: String,
    /// Samples per agent.
    #[arg(long, default_value_t = InferConfig::default().k)]
    k: usize,
    /// Predicted frames.
    #[arg(long, default_value_t = InferConfig::default().pred_len)]
    pred: usize,
    /// Most windows per batch (of every intersection together).
    #[arg(long, default_value_t = InferConfig::default().max_batch)]
    max_batch: usize,
    /// Seconds per data frame (default: SinD's 0.1001 s).
    #[arg(long, default_value_t = InferConfig::default().dt_s)]
    dt_s: f64,
    /// Noise seed of the model's samples.
    #[arg(long, default_value_t = InferConfig::default().seed)]
    seed: u64,
    /// Forecast every window, also those a newer one has overtaken.
    #[arg(long)]
    serve_stale: bool,
    /// Block on full subscriber buffers instead of dropping.
    #[arg(long)]
    lossless: bool,
    #[command(flatten)]
    host: HostFlags,
}

#[derive(Args, Debug)]
struct FleetArgs {
    /// Service prefix of an intersection scored (repeatable).
    #[arg(long, required = true)]
    prefix: Vec<String>,
    /// Folder of the reports, <prefix as a file name>.json each (default: the logs
    /// folder).
    #[arg(long)]
    reports: Option<PathBuf>,
    /// Seconds between metrics' rolling lines (0 = none).
    #[arg(long, default_value_t = MetricsConfig::default().rolling_s)]
    rolling_s: f64,
    /// Seconds per data frame of the recordings (default: SinD's 0.1001 s).
    #[arg(long, default_value_t = MetricsConfig::default().dt_s)]
    dt_s: f64,
    /// Serve the live view: an overview of every intersection on this address, the
    /// i-th intersection's own page on its port + 1 + i.
    #[arg(long, value_name = "ADDR")]
    view: Option<std::net::SocketAddr>,
    /// An intersection's lanelet2 map, drawn under its view (repeatable).
    #[arg(long, value_name = "PREFIX=FILE", value_parser = parse_map, requires = "view")]
    map: Vec<(String, PathBuf)>,
    /// The edges deliver losslessly (kigan host edge --lossless): acknowledge every
    /// window scored, which is what lets their assemble stages send more.
    #[arg(long)]
    lossless: bool,
    #[command(flatten)]
    host: HostFlags,
}

fn parse_map(s: &str) -> Result<(String, PathBuf), String> {
    match s.split_once('=') {
        Some((p, f)) if !p.is_empty() && !f.is_empty() => Ok((p.to_string(), PathBuf::from(f))),
        _ => Err(format!("{s:?} is not PREFIX=FILE")),
    }
}

fn parse_intersection(s: &str) -> Result<Intersection, String> {
    match s.split_once('=') {
        Some((p, d)) if !p.is_empty() && !d.is_empty() => Ok(Intersection {
            prefix: p.to_string(),
            data: PathBuf::from(d),
        }),
        _ => Err(format!("{s:?} is not PREFIX=RECORDING")),
    }
}

fn parse_stage(s: &str) -> Result<Stage, String> {
    match s {
        "metrics" => Ok(Stage::Metrics),
        "infer" => Ok(Stage::Infer),
        _ => Err(format!("{s:?}: an edge waits for metrics or infer")),
    }
}

fn seconds(flag: &str, s: f64) -> anyhow::Result<Duration> {
    Duration::try_from_secs_f64(s).map_err(|_| anyhow::anyhow!("--{flag} {s}: not a duration"))
}

fn config(role: RoleConfig, h: HostFlags) -> anyhow::Result<HostConfig> {
    let logs = h.logs.unwrap_or_else(|| {
        std::env::temp_dir().join(format!(
            "kigan-host-{}-{}",
            role.role().name(),
            std::process::id()
        ))
    });
    Ok(HostConfig {
        role,
        listen: h.listen,
        connect: h.connect,
        exe: None,
        link_exe: h.link_exe,
        logs,
        startup_timeout: seconds("startup-timeout-s", h.startup_timeout_s)?,
        grace: seconds("grace-s", h.grace_s)?,
    })
}

pub fn host(a: HostArgs) -> anyhow::Result<ExitCode> {
    let cfg = match a.role {
        HostCmd::Edge(e) => {
            let mut r = EdgeRole::new(e.intersections);
            r.speed = e.speed;
            r.delivery = Delivery::from_flag(e.lossless);
            r.obs_len = e.obs;
            r.pred_len = e.pred;
            r.k = e.k;
            r.stride = e.stride;
            r.deadline = seconds("deadline-ms", e.deadline_ms / 1e3)?;
            r.misses = e.misses;
            r.wait_for = e.wait_for;
            r.wait = seconds("wait-s", e.wait_s)?;
            anyhow::ensure!(e.credits >= 1, "host: --credits must be at least 1");
            r.credits = e.credits;
            config(RoleConfig::Edge(r), e.host)?
        }
        HostCmd::Gpu(g) => {
            let mut r = GpuRole::new(g.prefix);
            r.checkpoint = g.checkpoint;
            r.device = g.device;
            r.k = g.k;
            r.pred_len = g.pred;
            r.max_batch = g.max_batch;
            r.dt_s = g.dt_s;
            r.seed = g.seed;
            r.serve_stale = g.serve_stale;
            r.delivery = Delivery::from_flag(g.lossless);
            config(RoleConfig::Gpu(r), g.host)?
        }
        HostCmd::Fleet(f) => {
            let mut cfg = config(
                RoleConfig::Fleet(FleetRole {
                    prefixes: f.prefix,
                    reports: PathBuf::new(),
                    rolling_s: f.rolling_s,
                    dt_s: f.dt_s,
                    view: f.view,
                    maps: f.map,
                    acks: f.lossless,
                }),
                f.host,
            )?;
            // Default: the logs folder, as decided once in `config`.
            if let RoleConfig::Fleet(r) = &mut cfg.role {
                r.reports = f.reports.unwrap_or_else(|| cfg.logs.clone());
            }
            cfg
        }
    };
    let outcome = host::run(cfg)?;
    stdout::println(&serde_json::to_string_pretty(&outcome)?)?;
    Ok(match outcome.status {
        HostStatus::Ok => ExitCode::SUCCESS,
        HostStatus::Interrupted(s) => ExitCode::from(Ending::Stopped(s).exit_code()),
    })
}
