//! `kigan-bench e2e`: the whole live pipeline, measured the way a user runs it.
//!
//! Why it exists: the IPC bench times one hop in isolation; what a user of the edge box
//! needs to know is whether the real pipeline (`kigan run --lossless`: replay → assemble →
//! infer → metrics as four processes over iceoryx2) keeps up with the recording's frame
//! rate, how the cost grows with traffic density (agents per frame), what the latency
//! looks like under real pacing, and which process burns the CPU — on 2 pinned cores, the
//! headless throughput test the edge box needs.
//!
//! It drives the real `kigan` binary as a subprocess (nothing is re-implemented here):
//!
//! * recordings: `--data DIR`, or `--density X[,Y..]` generated once by the main job's
//!   cache into `cache/bench/synth/synth-s<seed>-m<M>-d<X>/` (reused afterwards);
//! * model: `--model cv` (the infer stage's constant-velocity baseline, version 0),
//!   `untrained-full` / `untrained-small` (a one-step KI-GAN checkpoint made here with
//!   `kigan-train --max-steps 1`, cached in `cache/bench/ckpt-{full,small}`: random-ish
//!   weights cost what trained weights cost), or a checkpoint directory, passed through as
//!   `kigan run --checkpoint DIR`;
//! * each run: `kigan run --data D --lossless --speed S --k K --report R --prefix
//!   kigan-bench/<pid>/<n>`, optionally pinned to `--cores` (CPU affinity set in the child
//!   before exec; the stages inherit it);
//! * output: rates (frames/s, windows/s, agent predictions/s, over the time metrics saw
//!   data), end-to-end and per-stage latency percentiles, drops, CPU seconds per process
//!   (the report's `processes`, when the launcher provides it) and for the whole process
//!   tree (`getrusage(RUSAGE_CHILDREN)` around the run), agents per frame of the recording
//!   (`kigan inspect --json`: rows / frames), to `bench/results/e2e.{json,md}`.
//!
//! At `--speed max` with `--lossless`, latencies include queueing behind backpressure by
//! design (replay outruns inference); the latency target is therefore judged on runs at
//! real pacing (`--speed 1`), throughput on runs at max speed.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::fs::File;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail, ensure};
use clap::Args;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use kigan_pipeline::cache::{self, Recipe};
use kigan_pipeline::launcher::RunReport;
use kigan_pipeline::replay::Speed;

/// The latency target at SinD density on 2 cores with K = 20 (end to end, p99).
const TARGET_P99_MS: f64 = 50.0;
/// The K of the stated target.
const TARGET_K: usize = 20;
/// Cores of the stated target.
const TARGET_CORES: usize = 2;
/// The GPU end-to-end target (for a later GPU run).
const GPU_TARGET_P99_MS: f64 = 10.0;
/// Grace between SIGTERM and SIGKILL when a run overstays `--timeout-s`.
const KILL_GRACE: Duration = Duration::from_secs(10);

/// Arguments of `kigan-bench e2e`.
#[derive(Debug, Args)]
pub struct E2eArgs {
    /// A recording to replay (SinD folder or ETH/UCY file/folder) instead of generated ones.
    #[arg(long, conflicts_with = "density")]
    data: Option<PathBuf>,
    /// Generate SinD-format recordings at these multiples of SinD density (comma
    /// separated) and run each [default: 1,3,10 unless --data is given].
    #[arg(long, value_delimiter = ',', value_parser = parse_density)]
    density: Option<Vec<f64>>,
    /// Length in minutes of generated recordings replayed at max speed.
    #[arg(long, default_value_t = 2.0)]
    minutes: f64,
    /// Length in minutes of generated recordings replayed at a finite speed (1× takes
    /// that long in real time).
    #[arg(long, default_value_t = 1.0)]
    paced_minutes: f64,
    /// Generator seed of generated recordings.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Replay speed(s), comma separated: "max" and/or a factor (1 = real time); every
    /// recording is run at each.
    #[arg(long, value_delimiter = ',', value_parser = |s: &str| s.parse::<Speed>(), default_value = "max")]
    speed: Vec<Speed>,
    /// Samples per agent.
    #[arg(long, default_value_t = 20)]
    k: usize,
    /// Pin every process of a run to these CPUs ("0,1", "0-3"); recorded in the output.
    #[arg(long, value_parser = parse_cores)]
    cores: Option<Cores>,
    /// The model(s) the infer stage serves, comma separated; every recording and speed is
    /// run with each: cv (constant velocity, version 0), untrained-full / untrained-small
    /// (a one-step KI-GAN checkpoint made by this bench, paper / test size), or a
    /// checkpoint directory [default: cv, or only --checkpoint when given].
    #[arg(long, value_delimiter = ',', value_parser = parse_model)]
    model: Option<Vec<Model>>,
    /// A KI-GAN checkpoint directory to serve (same as adding DIR to --model).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Where the model runs, passed to kigan run --device (cpu, cuda) [default: kigan run's].
    #[arg(long)]
    device: Option<String>,
    /// Keep the runs already in <out>/e2e.json and add this invocation's (the markdown then
    /// shows every invocation's command).
    #[arg(long)]
    append: bool,
    /// Most windows per inference batch (kigan run's default when not given).
    #[arg(long)]
    max_batch: Option<usize>,
    /// The kigan binary [default: next to this executable].
    #[arg(long)]
    kigan: Option<PathBuf>,
    /// The kigan-train binary, for --model untrained-* [default: next to this executable].
    #[arg(long)]
    kigan_train: Option<PathBuf>,
    /// Where generated recordings, checkpoints, reports and logs are kept
    /// [default: <workspace>/cache/bench].
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Fail a run that takes longer than this (seconds).
    #[arg(long, default_value_t = 1800.0)]
    timeout_s: f64,
    /// A free-text note on the conditions of the runs, written into e2e.md and e2e.json
    /// (kept by --append and --render-only).
    #[arg(long)]
    note: Option<String>,
    /// Run nothing: rewrite e2e.md and e2e.json from the runs already in e2e.json (to add
    /// a --note, or after a change to the table).
    #[arg(long, conflicts_with = "append")]
    render_only: bool,
    /// Print the JSON report on stdout too.
    #[arg(long)]
    json: bool,
    /// Where to write e2e.md and e2e.json [default: bench/results].
    #[arg(long)]
    out: Option<PathBuf>,
}

fn parse_density(s: &str) -> Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(x) if x.is_finite() && x > 0.0 => Ok(x),
        _ => Err(format!(
            "invalid density {s:?}: expected a positive multiple of SinD density"
        )),
    }
}

/// A CPU list as `taskset -c` takes it: sorted, without duplicates.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Cores(Vec<usize>);

impl std::fmt::Display for Cores {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let s: Vec<String> = self.0.iter().map(|c| c.to_string()).collect();
        f.write_str(&s.join(","))
    }
}

fn parse_cores(s: &str) -> Result<Cores, String> {
    let bad = |why: &str| format!("invalid CPU list {s:?}: {why} (expected e.g. 0,1 or 0-3,6)");
    let mut v = Vec::new();
    for part in s.split(',') {
        let part = part.trim();
        if part.is_empty() {
            return Err(bad("empty item"));
        }
        let num = |x: &str| {
            x.trim()
                .parse::<usize>()
                .map_err(|_| bad("not a CPU number"))
        };
        match part.split_once('-') {
            Some((a, b)) => {
                let (a, b) = (num(a)?, num(b)?);
                if a > b {
                    return Err(bad("descending range"));
                }
                v.extend(a..=b);
            }
            None => v.push(num(part)?),
        }
    }
    if let Some(&c) = v.iter().find(|&&c| c >= libc::CPU_SETSIZE as usize) {
        return Err(bad(&format!("CPU {c} is beyond CPU_SETSIZE")));
    }
    v.sort_unstable();
    v.dedup();
    Ok(Cores(v))
}

/// What the infer stage serves.
#[derive(Debug, Clone, PartialEq)]
enum Model {
    /// The constant-velocity baseline (model version 0).
    Cv,
    /// A one-step KI-GAN checkpoint of the paper's size, made by this bench.
    UntrainedFull,
    /// A one-step KI-GAN checkpoint of the small test size, made by this bench.
    UntrainedSmall,
    /// A checkpoint directory (or one checkpoint folder).
    Checkpoint(PathBuf),
}

fn parse_model(s: &str) -> Result<Model, String> {
    Ok(match s.trim() {
        "" => return Err("empty --model".into()),
        "cv" => Model::Cv,
        "untrained-full" => Model::UntrainedFull,
        "untrained-small" => Model::UntrainedSmall,
        p => Model::Checkpoint(PathBuf::from(p)),
    })
}

impl Model {
    fn is_cv(&self) -> bool {
        *self == Model::Cv
    }

    /// Short name for run labels.
    fn tag(&self) -> String {
        match self {
            Model::Cv => "cv".into(),
            Model::UntrainedFull => "full".into(),
            Model::UntrainedSmall => "small".into(),
            Model::Checkpoint(p) => p
                .file_name()
                .map(|f| f.to_string_lossy().into_owned())
                .unwrap_or_else(|| "ckpt".into()),
        }
    }

    fn name(&self) -> String {
        match self {
            Model::Cv => "cv".into(),
            Model::UntrainedFull => "untrained-full".into(),
            Model::UntrainedSmall => "untrained-small".into(),
            Model::Checkpoint(p) => format!("checkpoint {}", p.display()),
        }
    }
}

/// One planned run.
#[derive(Debug, Clone)]
struct Plan {
    recording: PathBuf,
    density: Option<f64>,
    minutes: Option<f64>,
    speed: Speed,
    model: Model,
}

/// What `kigan inspect --json` says of a recording.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct RecordingInfo {
    frames: u64,
    duration_s: f64,
    /// Track rows (agent-frames).
    rows: u64,
    tracks: u64,
    /// rows / frames.
    agents_per_frame: f64,
    /// frames / duration_s.
    frame_hz: f64,
}

/// One latency, milliseconds (from the report's `latency_ms`).
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
struct Lat {
    #[serde(default)]
    count: Option<u64>,
    p50: f64,
    #[serde(default)]
    p90: f64,
    p99: f64,
    #[serde(default)]
    max: f64,
    #[serde(default)]
    mean: f64,
}

/// End to end plus per stage.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
struct LatencyMs {
    p50: f64,
    p90: f64,
    p99: f64,
    max: f64,
    mean: f64,
    stages: BTreeMap<String, Lat>,
}

/// CPU time of one stage process, as the launcher's wait4 rusage reports it.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
struct ProcCpu {
    #[serde(default)]
    pid: Option<u64>,
    #[serde(default)]
    user_s: Option<f64>,
    #[serde(default)]
    sys_s: Option<f64>,
    #[serde(default)]
    max_rss_kib: Option<u64>,
}

impl ProcCpu {
    fn cpu_s(&self) -> Option<f64> {
        match (self.user_s, self.sys_s) {
            (None, None) => None,
            (u, s) => Some(u.unwrap_or(0.0) + s.unwrap_or(0.0)),
        }
    }
}

/// The numbers this bench takes from one `kigan run` report.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
struct Rates {
    complete: bool,
    /// Data frames metrics received.
    frames: u64,
    /// Window parts assemble published (the report's `windows`; predictions when absent).
    windows: u64,
    /// Scene windows (assemble's `groups`; a split scene counts once).
    scene_windows: Option<u64>,
    /// Prediction messages metrics received.
    predictions: u64,
    /// Agent-predictions metrics received (one per agent per window, K samples each).
    agent_predictions: u64,
    scored: u64,
    dropped: u64,
    ade: Option<f64>,
    fde: Option<f64>,
    /// Seconds from the first to the last data metrics received (the rates' denominator).
    data_wall_s: f64,
    frames_per_s: f64,
    windows_per_s: f64,
    /// Agent predictions per second.
    predictions_per_s: f64,
    /// Agent-windows per window sent to infer (assemble's agents / groups).
    agents_per_window: Option<f64>,
    latency_ms: LatencyMs,
    /// Model versions the predictions carried (0 = constant velocity).
    model_versions: Vec<String>,
    /// Per-stage wall time from the stages' own accounts.
    stage_wall_s: BTreeMap<String, f64>,
    /// CPU per stage process (the report's `processes`; None until the launcher has it).
    processes: Option<BTreeMap<String, ProcCpu>>,
}

/// Takes the rates and latencies out of a `kigan run` report (JSON text): the
/// launcher's [`RunReport`], read as that type.
fn rates_from_report(text: &str) -> Result<Rates> {
    let r: RunReport = serde_json::from_str(text).context("not a kigan run report")?;
    let m = &r.metrics;
    let windows = m.windows.unwrap_or(m.predictions);
    let data_wall_s = m.throughput.wall_s;
    let rate = |n: u64| {
        if data_wall_s > 0.0 {
            n as f64 / data_wall_s
        } else {
            0.0
        }
    };
    let lat = |l: &kigan_pipeline::metrics::Latency| Lat {
        count: Some(l.count),
        p50: l.p50,
        p90: l.p90,
        p99: l.p99,
        max: l.max,
        mean: l.mean,
    };
    let l = &m.latency_ms;
    let latency_ms = LatencyMs {
        p50: l.p50,
        p90: l.p90,
        p99: l.p99,
        max: l.max,
        mean: l.mean,
        stages: l.stages.iter().map(|(k, v)| (k.clone(), lat(v))).collect(),
    };
    let account = |stage: &str| m.stages.get(stage).and_then(|e| e.account.as_ref());
    let assemble = account("assemble");
    let scene_windows = assemble.map(|a| a.groups);
    let agents_per_window = match assemble {
        Some(a) if a.groups > 0 => Some(a.agents as f64 / a.groups as f64),
        _ => None,
    };
    let stage_wall_s = m
        .stages
        .iter()
        .filter_map(|(k, e)| e.account.as_ref().map(|a| (k.clone(), a.wall_s)))
        .collect();
    let processes = (!r.processes.is_empty()).then(|| {
        r.processes
            .iter()
            .map(|(k, u)| {
                let cpu = ProcCpu {
                    pid: u64::try_from(u.pid).ok(),
                    user_s: Some(u.user_s),
                    sys_s: Some(u.sys_s),
                    max_rss_kib: u64::try_from(u.max_rss_kib).ok(),
                };
                (k.clone(), cpu)
            })
            .collect()
    });
    Ok(Rates {
        complete: m.complete,
        frames: m.frames,
        windows,
        scene_windows,
        predictions: m.predictions,
        agent_predictions: m.agent_predictions,
        scored: m.scored,
        dropped: m.dropped.total,
        ade: m.ade,
        fde: m.fde,
        data_wall_s,
        frames_per_s: rate(m.frames),
        windows_per_s: rate(windows),
        predictions_per_s: rate(m.agent_predictions),
        agents_per_window,
        latency_ms,
        model_versions: m.model_versions.keys().cloned().collect(),
        stage_wall_s,
        processes,
    })
}

/// CPU of the whole process tree of one run (launcher + stages), from
/// `getrusage(RUSAGE_CHILDREN)` before and after waiting for the launcher (which reaps
/// its stages, so their time is folded into its own children's).
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq)]
struct TreeCpu {
    user_s: f64,
    sys_s: f64,
    /// (user + sys) / run wall time: cores kept busy on average.
    cores_busy: f64,
}

fn children_cpu() -> (f64, f64) {
    // SAFETY: `rusage` is plain old data, valid when zeroed.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: a valid `who` and a valid out-pointer; getrusage only writes `ru`.
    let r = unsafe { libc::getrusage(libc::RUSAGE_CHILDREN, &mut ru) };
    if r != 0 {
        return (0.0, 0.0);
    }
    let s = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    (s(ru.ru_utime), s(ru.ru_stime))
}

/// One measured run.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct RunEntry {
    label: String,
    recording: String,
    /// Multiple of SinD density (generated recordings only).
    density: Option<f64>,
    /// Length of a generated recording.
    minutes: Option<f64>,
    recording_info: RecordingInfo,
    /// Mean agents per frame of the recording.
    agents_per_frame: f64,
    speed: String,
    k: usize,
    model: String,
    checkpoint: Option<String>,
    cores: Option<Vec<usize>>,
    /// Where the model ran (kigan run --device; cpu unless given).
    device: String,
    /// The `kigan run` command (pinning shown as `taskset -c`; the bench sets the same
    /// affinity with sched_setaffinity before exec).
    command: String,
    /// The kigan-bench command line that made this run.
    invocation: String,
    commit: Option<String>,
    /// /proc/loadavg right before and after the run.
    loadavg_before: String,
    loadavg_after: String,
    #[serde(flatten)]
    rates: Rates,
    /// frames_per_s / the recording's frame rate (≥ 1: keeps up with real time).
    realtime_factor: f64,
    cpu_tree: TreeCpu,
    /// Wall time of the `kigan run` process (start-up and teardown included).
    wall_s: f64,
    report: String,
    log: String,
    warnings: Vec<String>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct MachineInfo {
    cpu_model: String,
    nproc: usize,
    kernel: String,
    loadavg_start: String,
    loadavg_end: String,
}

fn read_trim(path: &str) -> String {
    std::fs::read_to_string(path)
        .map(|s| s.trim().to_owned())
        .unwrap_or_else(|_| "unknown".into())
}

impl MachineInfo {
    fn probe() -> MachineInfo {
        let cpu_model = std::fs::read_to_string("/proc/cpuinfo")
            .ok()
            .and_then(|s| {
                s.lines()
                    .find(|l| l.starts_with("model name"))
                    .and_then(|l| l.split_once(':'))
                    .map(|(_, v)| v.trim().to_owned())
            })
            .unwrap_or_else(|| "unknown".into());
        MachineInfo {
            cpu_model,
            nproc: std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(0),
            kernel: read_trim("/proc/sys/kernel/osrelease"),
            loadavg_start: read_trim("/proc/loadavg"),
            loadavg_end: String::new(),
        }
    }
}

/// A stated target and how this run fared against it.
#[derive(Debug, Clone, Serialize)]
struct Target {
    target: String,
    /// The model whose runs are judged.
    model: Option<String>,
    /// "met", "missed" or "not evaluated".
    verdict: String,
    why: String,
}

#[derive(Debug, Clone, Serialize)]
struct Report {
    bench: &'static str,
    /// This invocation's command line.
    command: String,
    /// Every invocation whose runs are in this file (more than one with --append).
    commands: Vec<String>,
    launched_by: Option<String>,
    commit: Option<String>,
    git_worktree_dirty: Option<bool>,
    unix_time_s: u64,
    duration_s: f64,
    machine: MachineInfo,
    /// Notes on the conditions (--note; kept across --append).
    notes: Vec<String>,
    kigan: String,
    /// Whether `kigan run --help` offers `--checkpoint`.
    run_has_checkpoint: bool,
    method: &'static str,
    runs: Vec<RunEntry>,
    targets: Vec<Target>,
}

const METHOD: &str = "each run is `kigan run --lossless` (four processes over iceoryx2, nothing dropped: \
    backpressure reaches replay) on the recording named; frames/s, windows/s and agent predictions/s are \
    counts received by metrics (windows: parts published by assemble) over the time metrics saw data \
    (first to last receive); latency is the report's, replay stamp of a window's last frame -> metrics \
    receive (end to end) and per hop; at --speed max it includes queueing behind backpressure by design, \
    so the latency target is judged at real pacing (--speed 1) and throughput at max speed; CPU per \
    process is the launcher's wait4 rusage (report key `processes`), CPU of the tree is \
    getrusage(RUSAGE_CHILDREN) around the run; agents per frame = track rows / frames of the recording \
    (kigan inspect --json); --cores pins with sched_setaffinity in the child before exec (the stages \
    inherit it), shown as the equivalent `taskset -c` in the commands";

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git")
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stderr(Stdio::null())
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_owned())
}

fn quote(a: &str) -> String {
    if a.is_empty() || a.contains(|c: char| c.is_whitespace() || "'\"$\\".contains(c)) {
        format!("'{}'", a.replace('\'', r"'\''"))
    } else {
        a.to_owned()
    }
}

fn command_line() -> String {
    std::env::args()
        .map(|a| quote(&a))
        .collect::<Vec<_>>()
        .join(" ")
}

fn show_command(cmd: &Command) -> String {
    std::iter::once(cmd.get_program())
        .chain(cmd.get_args())
        .map(|a| quote(&a.to_string_lossy()))
        .collect::<Vec<_>>()
        .join(" ")
}

/// The last `lines` lines of a log file.
fn tail(path: &Path, lines: usize) -> String {
    match std::fs::read(path) {
        Ok(b) => {
            let s = String::from_utf8_lossy(&b);
            let v: Vec<&str> = s.lines().collect();
            v[v.len().saturating_sub(lines)..].join("\n")
        }
        Err(e) => format!("(cannot read {}: {e})", path.display()),
    }
}

/// `1` → "1", `2.5` → "2.5": for folder names.
fn num_name(x: f64) -> String {
    format!("{x}")
}

/// Runs a helper command to completion, its output into `log`; an error names the
/// command and the log's tail.
fn run_logged(mut cmd: Command, log: &Path) -> Result<()> {
    let shown = show_command(&cmd);
    let f = File::create(log).with_context(|| format!("cannot create {}", log.display()))?;
    let f2 = f
        .try_clone()
        .with_context(|| format!("cannot reopen {}", log.display()))?;
    let status = cmd
        .stdin(Stdio::null())
        .stdout(f)
        .stderr(f2)
        .status()
        .with_context(|| format!("cannot start `{shown}`"))?;
    if !status.success() {
        bail!(
            "`{shown}` failed ({status}); last lines of {}:\n{}",
            log.display(),
            tail(log, 30)
        );
    }
    Ok(())
}

fn sibling_exe(name: &str, given: &Option<PathBuf>) -> Result<PathBuf> {
    let p = match given {
        Some(p) => p.clone(),
        None => std::env::current_exe()
            .context("cannot find the kigan-bench executable")?
            .with_file_name(name),
    };
    ensure!(
        p.is_file(),
        "{} not found at {} (build it: cargo build --release -p {} --bin {name}, or pass --{name})",
        name,
        p.display(),
        if name == "kigan" {
            "kigan"
        } else {
            "kigan-trainer"
        }
    );
    Ok(p)
}

/// The workspace's cache folder for the bench.
fn default_cache() -> PathBuf {
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR"));
    match manifest.parent() {
        Some(root) if root.join("Cargo.toml").is_file() => root.join("cache").join("bench"),
        _ => PathBuf::from("cache").join("bench"),
    }
}

struct Ctx {
    kigan: PathBuf,
    cache: PathBuf,
    logs: PathBuf,
}

/// A generated recording in the cache, made once: the main job's cache
/// ([`kigan_pipeline::cache::recording`]), so both name and build a recipe alike.
fn synth(ctx: &Ctx, density: f64, minutes: f64, seed: u64) -> Result<PathBuf> {
    let recipe = Recipe {
        seed,
        minutes,
        density,
        drone: false,
    };
    eprintln!("e2e: recording {} …", recipe.folder());
    let (dir, made) = cache::recording(&ctx.cache, recipe)
        .with_context(|| format!("cannot generate the recording {}", recipe.folder()))?;
    eprintln!(
        "e2e: {} {}",
        if made { "generated" } else { "reusing" },
        dir.display()
    );
    Ok(dir)
}

fn inspect(ctx: &Ctx, recording: &Path) -> Result<RecordingInfo> {
    let mut cmd = Command::new(&ctx.kigan);
    cmd.arg("inspect").arg(recording).arg("--json");
    let shown = show_command(&cmd);
    let out = cmd
        .stdin(Stdio::null())
        .output()
        .with_context(|| format!("cannot start `{shown}`"))?;
    if !out.status.success() {
        bail!(
            "`{shown}` failed ({}):\n{}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
    }
    /// The part of `kigan inspect --json` this bench uses.
    #[derive(Deserialize)]
    struct Inspected {
        frames: u64,
        duration_s: f64,
        rows: u64,
        #[serde(default)]
        tracks: u64,
    }
    let Inspected {
        frames,
        duration_s,
        rows,
        tracks,
    } = serde_json::from_slice(&out.stdout)
        .with_context(|| format!("`{shown}` did not print the inspect report"))?;
    Ok(RecordingInfo {
        frames,
        duration_s,
        rows,
        tracks,
        agents_per_frame: if frames > 0 {
            rows as f64 / frames as f64
        } else {
            0.0
        },
        frame_hz: if duration_s > 0.0 {
            frames as f64 / duration_s
        } else {
            0.0
        },
    })
}

/// The checkpoint directory the model needs (made here for untrained-*), or None for cv.
fn prepare_model(
    args: &E2eArgs,
    ctx: &Ctx,
    model: &Model,
    recording: &Path,
) -> Result<Option<PathBuf>> {
    let (small, dir) = match model {
        Model::Cv => return Ok(None),
        Model::Checkpoint(p) => {
            ensure!(p.exists(), "checkpoint {} does not exist", p.display());
            return Ok(Some(p.clone()));
        }
        Model::UntrainedFull => (false, ctx.cache.join("ckpt-full")),
        Model::UntrainedSmall => (true, ctx.cache.join("ckpt-small")),
    };
    if dir.join("latest").is_file() {
        eprintln!("e2e: reusing checkpoint {}", dir.display());
        return Ok(Some(dir));
    }
    let train = sibling_exe("kigan-train", &args.kigan_train)?;
    let _ = std::fs::remove_dir_all(&dir);
    eprintln!(
        "e2e: making an untrained {} checkpoint in {} (one training step) …",
        if small { "small" } else { "full-size" },
        dir.display()
    );
    let mut cmd = Command::new(train);
    cmd.arg("--data")
        .arg(recording)
        .arg("--out")
        .arg(&dir)
        .args(["--max-steps", "1", "--val-windows", "8", "--no-progress"]);
    if small {
        cmd.arg("--small");
    }
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "ckpt".into());
    run_logged(cmd, &ctx.logs.join(format!("{name}.train.log")))?;
    ensure!(
        dir.join("latest").is_file(),
        "kigan-train finished but wrote no `latest` pointer in {}",
        dir.display()
    );
    Ok(Some(dir))
}

/// Whether `kigan run` takes `--checkpoint` (the launcher may not have it yet).
fn run_has_checkpoint(kigan: &Path) -> bool {
    Command::new(kigan)
        .args(["run", "--help"])
        .stdin(Stdio::null())
        .stderr(Stdio::null())
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).contains("--checkpoint"))
        .unwrap_or(false)
}

fn check_cores_allowed(cores: &Cores) -> Result<()> {
    // SAFETY: cpu_set_t is plain old data, valid when zeroed.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: pid 0 = this thread; the size and pointer describe `set`.
    let r = unsafe { libc::sched_getaffinity(0, size_of::<libc::cpu_set_t>(), &mut set) };
    ensure!(
        r == 0,
        "sched_getaffinity failed: {}",
        std::io::Error::last_os_error()
    );
    let allowed: Vec<usize> = (0..libc::CPU_SETSIZE as usize)
        .filter(|&c| {
            // SAFETY: c < CPU_SETSIZE; CPU_ISSET only reads the set.
            unsafe { libc::CPU_ISSET(c, &set) }
        })
        .collect();
    for c in &cores.0 {
        ensure!(
            allowed.contains(c),
            "--cores {cores}: CPU {c} is not available to this process (allowed: {})",
            Cores(allowed.clone())
        );
    }
    Ok(())
}

/// Sets the CPU affinity of the child before exec, so that the launcher and every stage
/// it starts run on `cores` only.
fn pin(cmd: &mut Command, cores: &Cores) {
    // SAFETY: cpu_set_t is plain old data, valid when zeroed.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    for &c in &cores.0 {
        // SAFETY: c < CPU_SETSIZE (checked when parsed); CPU_SET only writes the set.
        unsafe { libc::CPU_SET(c, &mut set) };
    }
    // The closure runs in the forked child before exec; it only calls
    // sched_setaffinity(2) (a plain syscall, async-signal-safe) on a set built before the
    // fork, and builds an io::Error from errno without allocating.
    // SAFETY: only async-signal-safe work between fork and exec, as said above.
    unsafe {
        cmd.pre_exec(move || {
            if libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
}

/// Waits for the child, killing it (SIGTERM, then SIGKILL) past `timeout`.
fn wait_with_timeout(child: &mut std::process::Child, timeout: Duration) -> Result<ExitStatus> {
    let start = Instant::now();
    let mut termed: Option<Instant> = None;
    loop {
        if let Some(st) = child.try_wait().context("cannot wait for kigan run")? {
            if termed.is_some() {
                bail!(
                    "kigan run exceeded --timeout-s {:.0} and was stopped ({st})",
                    timeout.as_secs_f64()
                );
            }
            return Ok(st);
        }
        match termed {
            None if start.elapsed() > timeout => {
                eprintln!("e2e: run exceeded {timeout:?}; sending SIGTERM");
                // SAFETY: kill(2) on our own unreaped child (its pid cannot be reused).
                unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
                termed = Some(Instant::now());
            }
            Some(t) if t.elapsed() > KILL_GRACE => {
                let _ = child.kill();
            }
            _ => {}
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn one_run(
    args: &E2eArgs,
    ctx: &Ctx,
    n: usize,
    plan: &Plan,
    info: &RecordingInfo,
    checkpoint: Option<&Path>,
) -> Result<RunEntry> {
    let pid = std::process::id();
    let model = &plan.model;
    let label = format!(
        "{}-{}-k{}-{}",
        match plan.density {
            Some(d) => format!("d{}", num_name(d)),
            None => plan
                .recording
                .file_name()
                .map(|f| f.to_string_lossy().into_owned())
                .unwrap_or_else(|| "data".into()),
        },
        match plan.speed {
            Speed::Max => "max".to_owned(),
            Speed::Factor(x) => format!("{x}x"),
        },
        args.k,
        model.tag()
    );
    let runs = ctx.cache.join("runs");
    std::fs::create_dir_all(&runs).with_context(|| format!("cannot create {}", runs.display()))?;
    let report = runs.join(format!("{pid}-{n}-{label}.json"));
    let log = ctx.logs.join(format!("{pid}-{n}-{label}.run.log"));
    let _ = std::fs::remove_file(&report);

    let mut cmd = Command::new(&ctx.kigan);
    cmd.arg("run")
        .arg("--data")
        .arg(&plan.recording)
        .arg("--lossless")
        .args(["--speed", &plan.speed.to_string()])
        .args(["--k", &args.k.to_string()])
        .arg("--report")
        .arg(&report)
        .args(["--prefix", &format!("kigan-bench/{pid}/{n}")]);
    if let Some(b) = args.max_batch {
        cmd.args(["--max-batch", &b.to_string()]);
    }
    if let Some(c) = checkpoint {
        cmd.arg("--checkpoint").arg(c);
    }
    if let Some(d) = &args.device {
        cmd.args(["--device", d]);
    }
    if let Some(cores) = &args.cores {
        pin(&mut cmd, cores);
    }
    let shown = format!(
        "{}{}",
        match &args.cores {
            Some(c) => format!("taskset -c {c} "),
            None => String::new(),
        },
        show_command(&cmd)
    );
    eprintln!("e2e: [{n}] {shown}");
    let out = File::create(&log).with_context(|| format!("cannot create {}", log.display()))?;
    let loadavg_before = read_trim("/proc/loadavg");
    let (u0, s0) = children_cpu();
    let t = Instant::now();
    let mut child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(out)
        .spawn()
        .with_context(|| format!("cannot start `{shown}`"))?;
    let status = wait_with_timeout(&mut child, Duration::from_secs_f64(args.timeout_s.max(1.0)))
        .with_context(|| format!("`{shown}`; log tail:\n{}", tail(&log, 30)))?;
    let wall_s = t.elapsed().as_secs_f64();
    let (u1, s1) = children_cpu();
    let loadavg_after = read_trim("/proc/loadavg");
    if !status.success() {
        bail!(
            "`{shown}` failed ({status}); last lines of its stderr ({}):\n{}",
            log.display(),
            tail(&log, 30)
        );
    }
    let text = std::fs::read_to_string(&report).with_context(|| {
        format!(
            "`{shown}` exited 0 but its report {} cannot be read",
            report.display()
        )
    })?;
    let rates = rates_from_report(&text).with_context(|| format!("report {}", report.display()))?;
    let mut warnings = Vec::new();
    if !rates.complete {
        warnings.push("the run did not complete (an input did not reach its end)".to_owned());
    }
    if rates.dropped > 0 {
        warnings.push(format!(
            "{} payloads dropped in a lossless run",
            rates.dropped
        ));
    }
    let cv_only = !rates.model_versions.is_empty() && rates.model_versions.iter().all(|v| v == "0");
    if !model.is_cv() && cv_only {
        warnings.push(
            "only model version 0 (constant velocity) was served although a checkpoint was asked for"
                .to_owned(),
        );
    }
    let (user_s, sys_s) = ((u1 - u0).max(0.0), (s1 - s0).max(0.0));
    Ok(RunEntry {
        label,
        recording: plan.recording.display().to_string(),
        density: plan.density,
        minutes: plan.minutes,
        recording_info: info.clone(),
        agents_per_frame: info.agents_per_frame,
        speed: plan.speed.to_string(),
        k: args.k,
        model: model.name(),
        checkpoint: checkpoint.map(|c| c.display().to_string()),
        cores: args.cores.as_ref().map(|c| c.0.clone()),
        device: args.device.clone().unwrap_or_else(|| "cpu".into()),
        command: shown,
        invocation: command_line(),
        commit: git(&["rev-parse", "--short", "HEAD"]),
        loadavg_before,
        loadavg_after,
        realtime_factor: if info.frame_hz > 0.0 {
            rates.frames_per_s / info.frame_hz
        } else {
            0.0
        },
        rates,
        cpu_tree: TreeCpu {
            user_s,
            sys_s,
            cores_busy: if wall_s > 0.0 {
                (user_s + sys_s) / wall_s
            } else {
                0.0
            },
        },
        wall_s,
        report: report.display().to_string(),
        log: log.display().to_string(),
        warnings,
    })
}

fn plans(args: &E2eArgs, ctx: &Ctx, models: &[Model]) -> Result<Vec<Plan>> {
    ensure!(
        args.minutes > 0.0 && args.paced_minutes > 0.0,
        "--minutes and --paced-minutes must be positive"
    );
    ensure!(args.k >= 1, "--k must be at least 1");
    let mut v = Vec::new();
    match &args.data {
        Some(d) => {
            ensure!(d.exists(), "--data {} does not exist", d.display());
            for &speed in &args.speed {
                for model in models {
                    v.push(Plan {
                        recording: d.clone(),
                        density: None,
                        minutes: None,
                        speed,
                        model: model.clone(),
                    });
                }
            }
        }
        None => {
            let densities = args.density.clone().unwrap_or_else(|| vec![1.0, 3.0, 10.0]);
            for &density in &densities {
                for &speed in &args.speed {
                    let minutes = match speed {
                        Speed::Max => args.minutes,
                        Speed::Factor(_) => args.paced_minutes,
                    };
                    let recording = synth(ctx, density, minutes, args.seed)?;
                    for model in models {
                        v.push(Plan {
                            recording: recording.clone(),
                            density: Some(density),
                            minutes: Some(minutes),
                            speed,
                            model: model.clone(),
                        });
                    }
                }
            }
        }
    }
    Ok(v)
}

/// What an earlier e2e.json holds.
#[derive(Debug, Default)]
struct Prev {
    runs: Vec<RunEntry>,
    commands: Vec<String>,
    notes: Vec<String>,
    machine: Option<MachineInfo>,
    duration_s: Option<f64>,
    kigan: Option<String>,
    run_has_checkpoint: Option<bool>,
    commit: Option<String>,
    git_worktree_dirty: Option<bool>,
}

/// The runs, invocations and notes already in `path` (for --append / --render-only;
/// nothing when it is missing).
fn previous(path: &Path) -> Result<Prev> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Prev::default()),
        Err(e) => return Err(e).with_context(|| format!("cannot read {}", path.display())),
    };
    let v: Value =
        serde_json::from_str(&text).with_context(|| format!("{} is not JSON", path.display()))?;
    let runs: Vec<RunEntry> = serde_json::from_value(v.get("runs").cloned().unwrap_or(Value::Null))
        .with_context(|| {
            format!(
                "the runs in {} are not in this version's format (rerun without --append)",
                path.display()
            )
        })?;
    let strings = |key: &str| -> Vec<String> {
        v.get(key)
            .and_then(Value::as_array)
            .map(|a| {
                a.iter()
                    .filter_map(|c| c.as_str().map(str::to_owned))
                    .collect()
            })
            .unwrap_or_default()
    };
    let mut commands = strings("commands");
    if commands.is_empty()
        && let Some(c) = v.get("command").and_then(Value::as_str)
    {
        commands.push(c.to_owned());
    }
    let mut notes = strings("notes");
    if let Some(n) = v.get("note").and_then(Value::as_str) {
        notes.push(n.to_owned());
    }
    Ok(Prev {
        runs,
        commands,
        notes,
        machine: v
            .get("machine")
            .cloned()
            .and_then(|m| serde_json::from_value(m).ok()),
        duration_s: v.get("duration_s").and_then(Value::as_f64),
        kigan: v.get("kigan").and_then(Value::as_str).map(str::to_owned),
        run_has_checkpoint: v.get("run_has_checkpoint").and_then(Value::as_bool),
        commit: v.get("commit").and_then(Value::as_str).map(str::to_owned),
        git_worktree_dirty: v.get("git_worktree_dirty").and_then(Value::as_bool),
    })
}

/// The models to run, in order, without duplicates.
fn models_of(args: &E2eArgs) -> Vec<Model> {
    let mut v: Vec<Model> = match (&args.model, &args.checkpoint) {
        (Some(m), _) => m.clone(),
        (None, Some(_)) => Vec::new(),
        (None, None) => vec![Model::Cv],
    };
    if let Some(c) = &args.checkpoint {
        v.push(Model::Checkpoint(c.clone()));
    }
    let mut out: Vec<Model> = Vec::new();
    for m in v {
        if !out.contains(&m) {
            out.push(m);
        }
    }
    out
}

/// Entry point of `kigan-bench e2e`.
pub fn run(args: &E2eArgs) -> Result<()> {
    let started = Instant::now();
    let mut machine = MachineInfo::probe();
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("results"));
    let jp = out.join("e2e.json");
    if args.render_only {
        let prev = previous(&jp)?;
        ensure!(
            !prev.runs.is_empty(),
            "--render-only: no runs in {}",
            jp.display()
        );
        let machine = prev.machine.unwrap_or(machine);
        let report = Report {
            command: prev.commands.last().cloned().unwrap_or_default(),
            commands: prev.commands,
            duration_s: prev.duration_s.unwrap_or(0.0),
            notes: with_note(prev.notes, &args.note),
            kigan: prev.kigan.unwrap_or_default(),
            run_has_checkpoint: prev.run_has_checkpoint.unwrap_or(false),
            commit: prev.commit,
            git_worktree_dirty: prev.git_worktree_dirty,
            targets: evaluate(&prev.runs, &machine),
            machine,
            runs: prev.runs,
            ..report_base(args)
        };
        return write_report(args, &out, &report);
    }
    let kigan = sibling_exe("kigan", &args.kigan)?;
    let cache = args.cache.clone().unwrap_or_else(default_cache);
    let logs = cache.join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("cannot create {}", logs.display()))?;
    if let Some(c) = &args.cores {
        check_cores_allowed(c)?;
    }
    let models = models_of(args);
    let has_ckpt = run_has_checkpoint(&kigan);
    if let Some(m) = models.iter().find(|m| !m.is_cv())
        && !has_ckpt
    {
        bail!(
            "--model {}: `{} run --help` has no --checkpoint yet, so the pipeline can only serve the \
             constant-velocity baseline; run with --model cv",
            m.name(),
            kigan.display()
        );
    }
    let ctx = Ctx {
        kigan: kigan.clone(),
        cache,
        logs,
    };
    let plans = plans(args, &ctx, &models)?;
    let mut infos: BTreeMap<PathBuf, RecordingInfo> = BTreeMap::new();
    for p in &plans {
        if !infos.contains_key(&p.recording) {
            let i = inspect(&ctx, &p.recording)?;
            infos.insert(p.recording.clone(), i);
        }
    }
    let first = plans
        .first()
        .ok_or_else(|| anyhow!("nothing to run (no --speed?)"))?;
    let mut checkpoints: Vec<(Model, Option<PathBuf>)> = Vec::new();
    for m in &models {
        let c = prepare_model(args, &ctx, m, &first.recording)?;
        checkpoints.push((m.clone(), c));
    }
    let prev = if args.append {
        previous(&jp)?
    } else {
        Prev::default()
    };
    let (mut runs, mut commands) = (prev.runs, prev.commands);
    commands.push(command_line());
    for (n, p) in plans.iter().enumerate() {
        let info = &infos[&p.recording];
        let checkpoint = checkpoints
            .iter()
            .find(|(m, _)| *m == p.model)
            .and_then(|(_, c)| c.as_deref());
        let r = one_run(args, &ctx, n, p, info, checkpoint)
            .with_context(|| format!("run {} of {}", n + 1, plans.len()))?;
        eprintln!(
            "e2e: [{n}] {}: {:.1} frames/s ({:.1}× real time), {:.0} agent predictions/s, e2e p50 {:.1} ms p99 {:.1} ms, dropped {}",
            r.label,
            r.rates.frames_per_s,
            r.realtime_factor,
            r.rates.predictions_per_s,
            r.rates.latency_ms.p50,
            r.rates.latency_ms.p99,
            r.rates.dropped
        );
        runs.push(r);
    }
    machine.loadavg_end = read_trim("/proc/loadavg");
    let report = Report {
        commands,
        duration_s: started.elapsed().as_secs_f64(),
        notes: with_note(prev.notes, &args.note),
        kigan: kigan.display().to_string(),
        run_has_checkpoint: has_ckpt,
        targets: evaluate(&runs, &machine),
        machine,
        runs,
        ..report_base(args)
    };
    write_report(args, &out, &report)
}

fn with_note(mut notes: Vec<String>, note: &Option<String>) -> Vec<String> {
    if let Some(n) = note
        && !notes.contains(n)
    {
        notes.push(n.clone());
    }
    notes
}

/// The parts of a report that describe this invocation.
fn report_base(args: &E2eArgs) -> Report {
    Report {
        bench: "e2e",
        command: command_line(),
        commands: Vec::new(),
        launched_by: (std::env::var("CARGO_PKG_NAME").as_deref() == Ok("kigan-bench"))
            .then(|| "cargo run".to_owned()),
        commit: git(&["rev-parse", "--short", "HEAD"]),
        git_worktree_dirty: git(&["status", "--porcelain"]).map(|s| !s.is_empty()),
        unix_time_s: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0),
        duration_s: 0.0,
        machine: MachineInfo::probe(),
        notes: Vec::new(),
        kigan: args
            .kigan
            .as_ref()
            .map(|k| k.display().to_string())
            .unwrap_or_default(),
        run_has_checkpoint: false,
        method: METHOD,
        runs: Vec::new(),
        targets: Vec::new(),
    }
}

fn write_report(args: &E2eArgs, out: &Path, report: &Report) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let json = serde_json::to_string_pretty(report)?;
    let jp = out.join("e2e.json");
    std::fs::write(&jp, format!("{json}\n"))
        .with_context(|| format!("cannot write {}", jp.display()))?;
    let md = markdown(report);
    let mp = out.join("e2e.md");
    std::fs::write(&mp, &md).with_context(|| format!("cannot write {}", mp.display()))?;
    if args.json {
        println!("{json}");
    } else {
        println!("{md}");
    }
    eprintln!("wrote {} and {}", mp.display(), jp.display());
    Ok(())
}

/// Whether a run is on the 2 cores of the target: pinned to 2, or unpinned on a
/// 2-CPU machine.
fn on_target_cores(r: &RunEntry, m: &MachineInfo) -> bool {
    match &r.cores {
        Some(c) => c.len() == TARGET_CORES,
        None => m.nproc == TARGET_CORES,
    }
}

/// SinD density: density 1 of the generator, or a real recording.
fn at_sind_density(r: &RunEntry) -> bool {
    r.density.is_none_or(|d| (d - 1.0).abs() < 1e-9)
}

fn evaluate(runs: &[RunEntry], m: &MachineInfo) -> Vec<Target> {
    let name = format!(
        "end to end at SinD density keeps up with 10 Hz real time on {TARGET_CORES} cores with \
         K = {TARGET_K} (p99 ≤ {TARGET_P99_MS} ms)"
    );
    let eligible: Vec<&RunEntry> = runs
        .iter()
        .filter(|r| {
            r.device == "cpu" && at_sind_density(r) && r.k == TARGET_K && on_target_cores(r, m)
        })
        .collect();
    let mut out = Vec::new();
    if eligible.is_empty() {
        out.push(Target {
            target: name.clone(),
            model: None,
            verdict: "not evaluated".into(),
            why: format!("no run at SinD density with K = {TARGET_K} on {TARGET_CORES} cores"),
        });
    }
    let mut models: Vec<&str> = Vec::new();
    for r in &eligible {
        if !models.contains(&r.model.as_str()) {
            models.push(&r.model);
        }
    }
    for model in models {
        let mine: Vec<&&RunEntry> = eligible.iter().filter(|r| r.model == model).collect();
        let max: Vec<&&&RunEntry> = mine.iter().filter(|r| r.speed == "max").collect();
        let paced: Vec<&&&RunEntry> = mine.iter().filter(|r| r.speed == "1").collect();
        let mut why = Vec::new();
        let mut verdicts = Vec::new();
        for r in &max {
            let ok = r.realtime_factor >= 1.0 && r.rates.dropped == 0;
            verdicts.push(ok);
            why.push(format!(
                "throughput ({}, max speed): {:.1} frames/s against {:.1} Hz = {:.1}× real time{} → {}",
                r.label,
                r.rates.frames_per_s,
                r.recording_info.frame_hz,
                r.realtime_factor,
                if r.rates.dropped > 0 {
                    format!(", {} dropped", r.rates.dropped)
                } else {
                    String::new()
                },
                if ok { "keeps up" } else { "falls behind" }
            ));
        }
        for r in &paced {
            let ok = r.rates.latency_ms.p99 <= TARGET_P99_MS && r.rates.dropped == 0;
            verdicts.push(ok);
            why.push(format!(
                "latency ({}, 1× real time): end-to-end p99 {:.1} ms (p50 {:.1}), dropped {} → {}",
                r.label,
                r.rates.latency_ms.p99,
                r.rates.latency_ms.p50,
                r.rates.dropped,
                if ok { "within 50 ms" } else { "over 50 ms" }
            ));
        }
        if paced.is_empty() {
            why.push("latency: no run at 1× real time, p99 under real pacing not measured".into());
        }
        if max.is_empty() {
            why.push("throughput: no run at max speed".into());
        }
        let cv = model == "cv";
        if cv {
            why.push(
                "model: constant-velocity baseline, not KI-GAN — this is the pipeline's own cost, \
                 not the target's K = 20 KI-GAN load"
                    .into(),
            );
        }
        let all_ok = verdicts.iter().all(|&v| v);
        let complete = !max.is_empty() && !paced.is_empty();
        let verdict = match (all_ok, complete, cv) {
            (false, _, _) => "missed",
            (true, true, false) => "met",
            (true, true, true) => "met with the CV baseline only",
            (true, false, _) => "partly evaluated (no failure seen)",
        };
        out.push(Target {
            target: name.clone(),
            model: Some(model.to_owned()),
            verdict: verdict.into(),
            why: why.join("; "),
        });
    }
    let gpu_name = format!("GPU end-to-end p99 ≤ {GPU_TARGET_P99_MS} ms per frame");
    let gpu: Vec<&RunEntry> = runs
        .iter()
        .filter(|r| r.device == "cuda" && r.speed == "1" && !r.model.starts_with("cv"))
        .collect();
    if gpu.is_empty() {
        out.push(Target {
            target: gpu_name.clone(),
            model: None,
            verdict: "not evaluated".into(),
            why: "no KI-GAN run on --device cuda at 1× real time here; the GPU run comes later"
                .into(),
        });
    }
    for r in gpu {
        let ok = r.rates.latency_ms.p99 <= GPU_TARGET_P99_MS && r.rates.dropped == 0;
        out.push(Target {
            target: gpu_name.clone(),
            model: Some(r.model.clone()),
            verdict: if ok { "met" } else { "missed" }.into(),
            why: format!(
                "{}: end-to-end p99 {:.2} ms (p50 {:.2}), dropped {}",
                r.label, r.rates.latency_ms.p99, r.rates.latency_ms.p50, r.rates.dropped
            ),
        });
    }
    out
}

fn opt(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(x) if x.is_finite() => format!("{x:.digits$}"),
        _ => "n/a".into(),
    }
}

const STAGE_ORDER: [&str; 4] = ["replay", "assemble", "infer", "metrics"];

fn cpu_cell(r: &RunEntry) -> String {
    match &r.rates.processes {
        None => "n/a".into(),
        Some(p) => {
            let mut names: Vec<&String> = p.keys().collect();
            names.sort_by_key(|n| {
                STAGE_ORDER
                    .iter()
                    .position(|s| s == n)
                    .unwrap_or(STAGE_ORDER.len())
            });
            names
                .iter()
                .map(|n| format!("{n} {}", opt(p[*n].cpu_s(), 1)))
                .collect::<Vec<_>>()
                .join(" · ")
        }
    }
}

fn markdown(rep: &Report) -> String {
    let mut s = String::new();
    let m = &rep.machine;
    let _ = writeln!(s, "# kigan-bench e2e\n");
    if rep.commands.len() > 1 {
        let _ = writeln!(
            s,
            "Commands (runs of each, in order; `--append` adds to the file):
"
        );
        for c in &rep.commands {
            let _ = writeln!(s, "- `{c}`");
        }
        let _ = writeln!(s);
    } else {
        let _ = writeln!(
            s,
            "Command: `{}`{}  ",
            rep.command,
            match &rep.launched_by {
                Some(l) => format!(" (launched by {l})"),
                None => String::new(),
            }
        );
    }
    let _ = writeln!(
        s,
        "Commit: {}{}{}; the last invocation took {:.0} s  ",
        rep.commit.as_deref().unwrap_or("unknown"),
        if rep.git_worktree_dirty == Some(true) {
            " (work tree dirty)"
        } else {
            ""
        },
        {
            let mut c: Vec<&str> = Vec::new();
            for r in &rep.runs {
                let x = r.commit.as_deref().unwrap_or("unknown");
                if !c.contains(&x) {
                    c.push(x);
                }
            }
            if c.len() > 1 || c.first().copied() != rep.commit.as_deref() {
                format!(" (the runs: at {})", c.join(", "))
            } else {
                String::new()
            }
        },
        rep.duration_s
    );
    let _ = writeln!(
        s,
        "Machine: {} × {}, kernel {}; load average {} → {}\n",
        m.nproc, m.cpu_model, m.kernel, m.loadavg_start, m.loadavg_end
    );
    for n in &rep.notes {
        let _ = writeln!(s, "**Note:** {n}\n");
    }
    let load = |l: &str| {
        l.split_whitespace()
            .next()
            .and_then(|v| v.parse::<f64>().ok())
    };
    let busiest = [&m.loadavg_start, &m.loadavg_end]
        .into_iter()
        .chain(
            rep.runs
                .iter()
                .flat_map(|r| [&r.loadavg_before, &r.loadavg_after]),
        )
        .filter_map(|l| load(l))
        .fold(0.0, f64::max);
    if busiest > m.nproc as f64 * 0.5 {
        let _ = writeln!(
            s,
            "The 1-minute load average reached {busiest:.1} on {} CPUs around this run: other work \
             competed for the cores, so rates are lower and tail latencies higher than on an idle box.\n",
            m.nproc
        );
    }
    let _ = writeln!(s, "Method: {}\n", rep.method);
    let _ = writeln!(
        s,
        "| run | model | K | cores | speed | agents/frame | agents/window | frames/s | × real time | windows/s | agent preds/s | e2e p50 ms | e2e p99 ms | dropped | CPU s per process | CPU s tree (cores busy) | wall s | load 1m |"
    );
    let _ = writeln!(
        s,
        "|---|---|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|---|"
    );
    for r in &rep.runs {
        let _ = writeln!(
            s,
            "| {} | {}{}{} | {} | {} | {} | {:.1} | {} | {:.1} | {:.1} | {:.1} | {:.0} | {:.2} | {:.2} | {} | {} | {:.1} ({:.2}) | {:.1} | {} → {} |",
            r.label,
            r.model,
            if r.rates.model_versions.is_empty() {
                String::new()
            } else {
                format!(" (v{})", r.rates.model_versions.join(","))
            },
            if r.device == "cpu" {
                String::new()
            } else {
                format!(" on {}", r.device)
            },
            r.k,
            r.cores
                .as_ref()
                .map(|c| Cores(c.clone()).to_string())
                .unwrap_or_else(|| "unpinned".into()),
            if r.speed == "max" {
                "max".to_owned()
            } else {
                format!("{}×", r.speed)
            },
            r.agents_per_frame,
            opt(r.rates.agents_per_window, 1),
            r.rates.frames_per_s,
            r.realtime_factor,
            r.rates.windows_per_s,
            r.rates.predictions_per_s,
            r.rates.latency_ms.p50,
            r.rates.latency_ms.p99,
            r.rates.dropped,
            cpu_cell(r),
            r.cpu_tree.user_s + r.cpu_tree.sys_s,
            r.cpu_tree.cores_busy,
            r.wall_s,
            load(&r.loadavg_before)
                .map(|l| format!("{l:.1}"))
                .unwrap_or_else(|| "?".into()),
            load(&r.loadavg_after)
                .map(|l| format!("{l:.1}"))
                .unwrap_or_else(|| "?".into()),
        );
    }
    let _ = writeln!(s, "\nPer-stage latency, ms (p50 / p99):\n");
    let names: Vec<String> = {
        let mut v: Vec<String> = rep
            .runs
            .iter()
            .flat_map(|r| r.rates.latency_ms.stages.keys().cloned())
            .filter(|n| n != "end_to_end")
            .collect();
        v.sort_unstable();
        v.dedup();
        let order = [
            "replay_to_assemble",
            "assemble_to_infer",
            "infer",
            "infer_to_metrics",
            "frame_transport",
        ];
        v.sort_by_key(|n| order.iter().position(|o| o == n).unwrap_or(order.len()));
        v
    };
    let _ = writeln!(s, "| run | {} |", names.join(" | "));
    let _ = writeln!(s, "|---|{}", "---:|".repeat(names.len()));
    for r in &rep.runs {
        let cells: Vec<String> = names
            .iter()
            .map(|n| match r.rates.latency_ms.stages.get(n) {
                Some(l) => format!("{:.2} / {:.2}", l.p50, l.p99),
                None => "n/a".into(),
            })
            .collect();
        let _ = writeln!(s, "| {} | {} |", r.label, cells.join(" | "));
    }
    let _ = writeln!(
        s,
        "\nRecordings and accuracy (the model's minADE / minFDE over the scored agent-predictions):\n"
    );
    let _ = writeln!(
        s,
        "| run | recording | frames | Hz | tracks | scene windows | agent predictions | scored | minADE m | minFDE m | complete |"
    );
    let _ = writeln!(s, "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|");
    for r in &rep.runs {
        let i = &r.recording_info;
        let _ = writeln!(
            s,
            "| {} | `{}` | {} | {:.1} | {} | {} | {} | {} | {} | {} | {} |",
            r.label,
            r.recording,
            i.frames,
            i.frame_hz,
            i.tracks,
            r.rates
                .scene_windows
                .map(|w| w.to_string())
                .unwrap_or_else(|| "n/a".into()),
            r.rates.agent_predictions,
            r.rates.scored,
            opt(r.rates.ade, 3),
            opt(r.rates.fde, 3),
            if r.rates.complete { "yes" } else { "**no**" }
        );
    }
    if rep.runs.iter().any(|r| r.model.starts_with("untrained")) {
        let _ = writeln!(
            s,
            "\nuntrained-* models are KI-GAN checkpoints after one training step: their cost is a \
             trained model's, their minADE / minFDE mean nothing."
        );
    }
    let warned: Vec<&RunEntry> = rep.runs.iter().filter(|r| !r.warnings.is_empty()).collect();
    if !warned.is_empty() {
        let _ = writeln!(s, "\nWarnings:\n");
        for r in warned {
            let _ = writeln!(s, "- {}: {}", r.label, r.warnings.join("; "));
        }
    }
    if rep.runs.iter().any(|r| r.rates.processes.is_none()) {
        let _ = writeln!(
            s,
            "\nCPU s per process is n/a where the run report has no `processes` key (the launcher's \
             per-stage rusage); the tree column (launcher + all stages) is measured by this bench."
        );
    }
    let _ = writeln!(s, "\n## Targets\n");
    for t in &rep.targets {
        let _ = writeln!(
            s,
            "- {}{}: **{}** — {}",
            t.target,
            t.model
                .as_ref()
                .map(|m| format!(", model {m}"))
                .unwrap_or_default(),
            t.verdict,
            t.why
        );
    }
    let _ = writeln!(s, "\nThe exact command of each run:\n");
    for r in &rep.runs {
        let _ = writeln!(s, "- {}: `{}`", r.label, r.command);
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Debug, Parser)]
    struct T {
        #[command(flatten)]
        a: E2eArgs,
    }

    #[test]
    fn parses_core_lists() {
        assert_eq!(parse_cores("0,1").unwrap(), Cores(vec![0, 1]));
        assert_eq!(parse_cores("3, 0-2,2").unwrap(), Cores(vec![0, 1, 2, 3]));
        assert_eq!(parse_cores("0-3,6").unwrap().to_string(), "0,1,2,3,6");
        for bad in ["", "a", "1,", "3-1", "-1", "0,99999"] {
            assert!(parse_cores(bad).is_err(), "{bad:?} should be rejected");
        }
    }

    #[test]
    fn parses_density_speed_and_model_lists() {
        let t = T::try_parse_from([
            "e2e",
            "--density",
            "1,3,10",
            "--speed",
            "max,1",
            "--cores",
            "0,1",
            "--model",
            "untrained-full",
        ])
        .unwrap();
        assert_eq!(t.a.density, Some(vec![1.0, 3.0, 10.0]));
        assert_eq!(t.a.speed, vec![Speed::Max, Speed::Factor(1.0)]);
        assert_eq!(t.a.cores, Some(Cores(vec![0, 1])));
        assert_eq!(models_of(&t.a), vec![Model::UntrainedFull]);
        assert_eq!(Speed::Factor(1.0).to_string(), "1");
        let t = T::try_parse_from(["e2e", "--data", "x"]).unwrap();
        assert_eq!(t.a.density, None);
        assert_eq!(models_of(&t.a), vec![Model::Cv]);
        let t = T::try_parse_from([
            "e2e",
            "--model",
            "cv,untrained-small,cv",
            "--checkpoint",
            "/c",
        ])
        .unwrap();
        assert_eq!(
            models_of(&t.a),
            vec![
                Model::Cv,
                Model::UntrainedSmall,
                Model::Checkpoint("/c".into())
            ]
        );
        assert_eq!(t.a.speed, vec![Speed::Max]);
        assert!(T::try_parse_from(["e2e", "--data", "x", "--density", "1"]).is_err());
        assert!(T::try_parse_from(["e2e", "--density", "1,0"]).is_err());
        assert!(T::try_parse_from(["e2e", "--speed", "fast"]).is_err());
        assert_eq!(parse_model("/ck").unwrap(), Model::Checkpoint("/ck".into()));
    }

    /// A run report as the launcher writes it, built from the types it is written from.
    fn sample() -> RunReport {
        use kigan_pipeline::metrics::{
            Latency, LatencyReport, MetricsReport, StageAccount, StageEntry, Throughput,
            VersionReport,
        };
        let lat = |p50, p90, p99, max, mean| Latency {
            count: 1190,
            p50,
            p90,
            p99,
            max,
            mean,
        };
        let assemble = StageAccount {
            pid: 7,
            complete: true,
            received: 1200,
            published: 1190,
            groups: 1190,
            agents: 23800,
            wall_s: 4.2,
            ..StageAccount::default()
        };
        let m = MetricsReport {
            complete: true,
            prefix: "p".into(),
            frames: 1200,
            frames_replayed: Some(1200),
            windows: Some(1190),
            predictions: 1190,
            windows_scored: 1170,
            windows_unscorable: 20,
            agent_predictions: 23800,
            scored: 23000,
            unscorable: 800,
            ade: Some(0.9),
            fde: Some(2.1),
            model_versions: [("0".to_string(), VersionReport::default())].into(),
            latency_ms: LatencyReport {
                p50: 3.0,
                p90: 5.0,
                p99: 9.5,
                max: 20.0,
                mean: 3.4,
                stages: [
                    ("infer".to_string(), lat(1.0, 1.5, 2.0, 4.0, 1.1)),
                    ("end_to_end".to_string(), lat(3.0, 5.0, 9.5, 20.0, 3.4)),
                ]
                .into(),
            },
            throughput: Throughput {
                wall_s: 4.0,
                frames_per_s: 300.0,
                predictions_per_s: 297.5,
                agent_predictions_per_s: 5950.0,
            },
            stages: [(
                "assemble".to_string(),
                StageEntry {
                    account: Some(assemble),
                    restarts: None,
                },
            )]
            .into(),
            ..MetricsReport::default()
        };
        RunReport {
            metrics: m,
            ..RunReport::default()
        }
    }

    #[test]
    fn rates_from_a_sample_report() {
        let r = rates_from_report(&serde_json::to_string(&sample()).unwrap()).unwrap();
        assert!(r.complete);
        assert_eq!(
            (r.frames, r.windows, r.agent_predictions),
            (1200, 1190, 23800)
        );
        assert!((r.frames_per_s - 300.0).abs() < 1e-9);
        assert!((r.windows_per_s - 297.5).abs() < 1e-9);
        assert!(
            (r.predictions_per_s - 5950.0).abs() < 1e-9,
            "agent predictions / s"
        );
        assert_eq!(r.latency_ms.p99, 9.5);
        assert_eq!(r.latency_ms.stages["infer"].p99, 2.0);
        assert_eq!(r.agents_per_window, Some(20.0));
        assert_eq!(r.model_versions, vec!["0".to_string()]);
        assert_eq!(r.stage_wall_s["assemble"], 4.2);
        assert_eq!(r.processes, None, "absent before the launcher reports it");

        let mut with = sample();
        with.processes.insert(
            "infer".into(),
            kigan_pipeline::launcher::Usage {
                pid: 9,
                user_s: 3.5,
                sys_s: 0.5,
                max_rss_kib: 90000,
            },
        );
        let r = rates_from_report(&serde_json::to_string(&with).unwrap()).unwrap();
        let p = r.processes.unwrap();
        assert_eq!(p["infer"].cpu_s(), Some(4.0));
        assert_eq!(p["infer"].max_rss_kib, Some(90000));
        assert!(rates_from_report("{}").is_err());
    }

    #[test]
    fn appended_runs_read_back() {
        let rates = rates_from_report(&serde_json::to_string(&sample()).unwrap()).unwrap();
        let info = RecordingInfo {
            frames: 1200,
            duration_s: 120.0,
            rows: 14400,
            tracks: 80,
            agents_per_frame: 12.0,
            frame_hz: 10.0,
        };
        let entry = RunEntry {
            label: "d1-max-k20-cv".into(),
            recording: "r".into(),
            density: Some(1.0),
            minutes: Some(2.0),
            recording_info: info,
            agents_per_frame: 12.0,
            speed: "max".into(),
            k: 20,
            model: "cv".into(),
            checkpoint: None,
            cores: Some(vec![0, 1]),
            device: "cpu".into(),
            command: "kigan run".into(),
            invocation: "kigan-bench e2e".into(),
            commit: None,
            loadavg_before: "1.0".into(),
            loadavg_after: "2.0".into(),
            realtime_factor: rates.frames_per_s / 10.0,
            rates,
            cpu_tree: TreeCpu::default(),
            wall_s: 5.0,
            report: "x.json".into(),
            log: "x.log".into(),
            warnings: vec![],
        };
        let path =
            std::env::temp_dir().join(format!("kigan-bench-e2e-{}.json", std::process::id()));
        let json = serde_json::json!({ "command": "first", "runs": [&entry] });
        std::fs::write(&path, json.to_string()).unwrap();
        let Prev { runs, commands, .. } = previous(&path).unwrap();
        let _ = std::fs::remove_file(&path);
        assert_eq!(commands, vec!["first".to_string()]);
        assert_eq!(runs.len(), 1);
        assert_eq!(runs[0].rates, entry.rates);
        assert_eq!(runs[0].label, entry.label);
        let machine = MachineInfo {
            cpu_model: "x".into(),
            nproc: 2,
            kernel: "k".into(),
            loadavg_start: String::new(),
            loadavg_end: String::new(),
        };
        let t = evaluate(&runs, &machine);
        assert_eq!(t[0].verdict, "partly evaluated (no failure seen)");
        assert_eq!(t[0].model.as_deref(), Some("cv"));
        assert!(
            previous(Path::new("/nonexistent/e2e.json"))
                .unwrap()
                .runs
                .is_empty()
        );
    }
}
