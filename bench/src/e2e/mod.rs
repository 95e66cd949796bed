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
//!
//! By role: this module holds the arguments, the plan of runs and the loop over it;
//! [`run`] starts the processes, [`report`] is what a run measured and how the bench
//! report is written, [`targets`] judges the runs, [`render`] writes the markdown.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail, ensure};
use clap::Args;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use kigan_bench::machine::{self, read_trim};
use kigan_pipeline::cache::{self, Recipe};
use kigan_pipeline::launcher::RunReport;
use kigan_pipeline::replay::Speed;

mod render;
mod report;
mod run;
pub(crate) use run::{command_line, default_cache, show_command, sibling_exe};
mod targets;

use render::*;
use report::*;
use run::*;
use targets::*;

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

/// A command-line value the e2e bench cannot use (what clap prints after the flag).
#[derive(Debug, thiserror::Error)]
enum ArgError {
    #[error("invalid density {0:?}: expected a positive multiple of SinD density")]
    Density(String),
    #[error("invalid CPU list {list:?}: {why} (expected e.g. 0,1 or 0-3,6)")]
    Cores { list: String, why: String },
    #[error("empty --model")]
    EmptyModel,
}

fn parse_density(s: &str) -> Result<f64, ArgError> {
    match s.trim().parse::<f64>() {
        Ok(x) if x.is_finite() && x > 0.0 => Ok(x),
        _ => Err(ArgError::Density(s.to_string())),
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

fn parse_cores(s: &str) -> Result<Cores, ArgError> {
    let bad = |why: &str| ArgError::Cores {
        list: s.to_string(),
        why: why.to_string(),
    };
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

fn parse_model(s: &str) -> Result<Model, ArgError> {
    Ok(match s.trim() {
        "" => return Err(ArgError::EmptyModel),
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
            kigan_pipeline::process::Usage {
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
