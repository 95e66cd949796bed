//! `kigan-bench soak`: the pipeline left running live for a long time, as on an edge
//! box, with a trainer hot-reloading checkpoints and stages killed on a schedule. Every
//! second it samples each process of the run (resident memory, CPU time, open files)
//! and the entries of `/dev/shm`, so a leak, a growing file table or shared memory
//! left behind by a killed stage shows as a slope; at the end it writes the samples, a
//! PNG and a markdown table with the verdicts.
//!
//! The sampling and the judging are pure functions over `/proc` text and samples
//! ([`parse_stat`], [`role_of`], [`summarise`]); [`run`] is the thin loop around them.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::fs::File;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail, ensure};
use serde::Serialize;

use crate::e2e::{command_line, default_cache, show_command, sibling_exe};
use crate::soak_faults as inject;
use kigan_pipeline::cache::{self, Recipe};
use kigan_pipeline::launcher::RunReport;
use kigan_pipeline::plot::{SeriesPanel, plot_time_series};
use kigan_pipeline::process::send_signal;

/// `kigan-bench soak`.
#[derive(Debug, clap::Args)]
pub struct SoakArgs {
    /// Minutes the pipeline runs.
    #[arg(long, default_value_t = 30.0)]
    pub minutes: f64,
    /// Traffic density of the generated recording (multiple of SinD Tianjin's).
    #[arg(long, default_value_t = 3.0)]
    pub density: f64,
    /// One fault every this many seconds, in the turn of [`SCHEDULE`]: a SIGKILL of
    /// infer, a truncated checkpoint, a SIGKILL of assemble, a rogue publisher, of
    /// metrics, the checkpoint folder read-only for `--read-only-s`, of replay (0: no
    /// faults). None starts in the last 3 minutes, so the run ends on settled processes.
    #[arg(long, alias = "kill-every-s", default_value_t = 200.0)]
    pub fault_every_s: f64,
    /// Seconds the checkpoint folder stays read-only.
    #[arg(long, default_value_t = 90.0)]
    pub read_only_s: f64,
    /// After the live run, a lossless one (`--lossless --restart on-failure`) over the
    /// recording at this speed, its infer SIGKILLed twice: nothing may be lost (0: none).
    #[arg(long, default_value_t = 2.0)]
    pub lossless_speed: f64,
    /// Seconds of warm-up: the memory reference is the minute after it. The default
    /// covers the metrics stage's ground-truth buffer filling (4,096 frames, 410 s at
    /// SinD's 10 Hz).
    #[arg(long, default_value_t = 480.0)]
    pub warmup_s: f64,
    /// Run nothing: judge and render again the samples, faults and report that an
    /// earlier soak left in --out (e.g. with another --warmup-s).
    #[arg(long)]
    pub render_only: bool,
    /// Where the samples, the PNG and the markdown go.
    #[arg(long, default_value = "bench/results/soak")]
    pub out: PathBuf,
    /// The `kigan` binary (default: next to this one).
    #[arg(long)]
    pub kigan: Option<PathBuf>,
    /// Cache for the recording and the run's checkpoints (default: <workspace>/cache/bench).
    #[arg(long)]
    pub cache: Option<PathBuf>,
}

/// The roles a soak tells apart: the four stages, the trainer and the launcher.
pub const ROLES: [&str; 6] = [
    "replay", "assemble", "infer", "metrics", "trainer", "launcher",
];
/// The stages killed in turn.
const KILLED: [&str; 4] = ["infer", "assemble", "metrics", "replay"];
/// The faults in turn: every kill, with the other faults between them.
pub const SCHEDULE: [&str; 7] = [
    "infer",
    inject::TRUNCATED,
    "assemble",
    inject::ROGUE,
    "metrics",
    inject::READ_ONLY,
    "replay",
];

/// What `/proc/<pid>/stat` says that a soak needs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stat {
    pub ppid: i32,
    /// utime + stime, clock ticks.
    pub ticks: u64,
}

/// Parses `/proc/<pid>/stat`: the command name is in parentheses and may itself hold
/// spaces and parentheses, so the fields are counted from the last `)`.
pub fn parse_stat(text: &str) -> Option<Stat> {
    let rest = &text[text.rfind(')')? + 1..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    // After the name: state(0) ppid(1) … utime(11) stime(12).
    Some(Stat {
        ppid: f.get(1)?.parse().ok()?,
        ticks: f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?,
    })
}

/// The role of a process of the run from its argv (`/proc/<pid>/cmdline`, NUL-separated).
pub fn role_of(cmdline: &[u8]) -> Option<&'static str> {
    let args: Vec<&[u8]> = cmdline.split(|&b| b == 0).collect();
    let exe = args.first()?;
    let base = exe.rsplit(|&b| b == b'/').next()?;
    if base == b"kigan-train" {
        return Some("trainer");
    }
    if base != b"kigan" {
        return None;
    }
    let sub = args.get(1).copied().unwrap_or_default();
    if sub == b"train" {
        return Some("trainer");
    }
    ["replay", "assemble", "infer", "metrics"]
        .into_iter()
        .find(|s| s.as_bytes() == sub)
        .or(if sub == b"run" {
            Some("launcher")
        } else {
            None
        })
}

/// `VmRSS` of `/proc/<pid>/status`, kB.
pub fn rss_kb(status: &str) -> Option<u64> {
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

/// One process at one sample.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct ProcSample {
    pub role: String,
    pub pid: i32,
    pub rss_kb: u64,
    pub cpu_s: f64,
    pub fds: u64,
}

/// One second's sample of the run.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct Sample {
    /// Seconds since the run started.
    pub t: f64,
    /// Entries of `/dev/shm`.
    pub shm: u64,
    /// The entries that appeared since the previous sample, and those that went.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub shm_added: Vec<String>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub shm_removed: Vec<String>,
    pub procs: Vec<ProcSample>,
}

/// Every process that descends from `root` (itself included), with its stat.
fn descendants(root: i32) -> BTreeMap<i32, Stat> {
    let mut all = BTreeMap::new();
    if let Ok(rd) = std::fs::read_dir("/proc") {
        for e in rd.flatten() {
            let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<i32>().ok()) else {
                continue;
            };
            if let Some(st) = std::fs::read_to_string(e.path().join("stat"))
                .ok()
                .and_then(|t| parse_stat(&t))
            {
                all.insert(pid, st);
            }
        }
    }
    let mut keep = BTreeMap::new();
    for (&pid, &st) in &all {
        let mut p = pid;
        // Walk up to the root (or to init); bounded by the table's size.
        for _ in 0..all.len() {
            if p == root {
                keep.insert(pid, st);
                break;
            }
            match all.get(&p) {
                Some(s) if s.ppid > 1 => p = s.ppid,
                _ => break,
            }
        }
    }
    keep
}

fn shm_names() -> std::collections::BTreeSet<String> {
    std::fs::read_dir("/dev/shm").map_or_else(
        |_| Default::default(),
        |d| {
            d.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        },
    )
}

/// The role of process `pid` from its argv (`None`: not one of the run's).
fn role_of_pid(pid: i32) -> Option<&'static str> {
    std::fs::read(format!("/proc/{pid}/cmdline"))
        .ok()
        .and_then(|c| role_of(&c))
}

/// The first process descending from `root` in `role`.
fn pid_in_role(root: i32, role: &str) -> Option<i32> {
    descendants(root)
        .into_keys()
        .find(|&pid| role_of_pid(pid) == Some(role))
}

fn sample(
    root: i32,
    t: f64,
    tick_hz: f64,
    shm_before: &mut std::collections::BTreeSet<String>,
) -> Sample {
    let mut procs = Vec::new();
    for (pid, st) in descendants(root) {
        let Some(role) = role_of_pid(pid) else {
            continue;
        };
        let dir = PathBuf::from(format!("/proc/{pid}"));
        let rss = std::fs::read_to_string(dir.join("status"))
            .ok()
            .and_then(|s| rss_kb(&s))
            .unwrap_or(0);
        let fds = std::fs::read_dir(dir.join("fd")).map_or(0, |d| d.count() as u64);
        procs.push(ProcSample {
            role: role.to_string(),
            pid,
            rss_kb: rss,
            cpu_s: st.ticks as f64 / tick_hz,
            fds,
        });
    }
    let now = shm_names();
    let shm_added = now.difference(shm_before).cloned().collect();
    let shm_removed = shm_before.difference(&now).cloned().collect();
    let shm = now.len() as u64;
    *shm_before = now;
    Sample {
        t,
        shm,
        shm_added,
        shm_removed,
        procs,
    }
}

/// One role over the run, from the samples.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RoleSummary {
    pub role: String,
    /// Distinct processes seen (1 + restarts).
    pub processes: usize,
    /// Mean RSS over the minute after the warm-up, MB.
    pub rss_ref_mb: f64,
    /// Mean RSS over the last minute, MB.
    pub rss_end_mb: f64,
    /// Largest RSS after the warm-up, MB.
    pub rss_max_mb: f64,
    /// (end − ref) / ref.
    pub rss_change: f64,
    /// Open files after the warm-up: fewest, most.
    pub fds: (u64, u64),
    /// CPU over the run, in cores (CPU seconds of all its processes / wall seconds).
    pub cpu_cores: f64,
}

/// Shared memory and the roles, judged.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    pub seconds: f64,
    pub roles: Vec<RoleSummary>,
    /// `/dev/shm` entries after the warm-up: fewest, most (excluding the seconds
    /// around a kill, when a stage's ports are being torn down and rebuilt).
    pub shm: (u64, u64),
    /// Every role's RSS within 10 % of its reference at the end.
    pub rss_flat: bool,
}

/// Summarises the samples: the reference minute is [warmup, warmup + 60 s), the end
/// minute the last 60 s. `quiet(t)` says whether a sample counts for the shared-memory
/// range (not right after a kill).
pub fn summarise(samples: &[Sample], warmup_s: f64, quiet: &dyn Fn(f64) -> bool) -> Summary {
    let end = samples.last().map_or(0.0, |s| s.t);
    let mut roles = Vec::new();
    for role in ROLES {
        let rows: Vec<(f64, &ProcSample)> = samples
            .iter()
            .flat_map(|s| {
                s.procs
                    .iter()
                    .filter(|p| p.role == role)
                    .map(move |p| (s.t, p))
            })
            .collect();
        if rows.is_empty() {
            continue;
        }
        // RSS of the role at one sample: the sum over its processes (one, except for
        // a moment during a restart).
        let mut per_t: BTreeMap<u64, f64> = BTreeMap::new();
        for (t, p) in &rows {
            *per_t.entry(t.to_bits()).or_default() += p.rss_kb as f64 / 1024.0;
        }
        let series: Vec<(f64, f64)> = per_t
            .iter()
            .map(|(t, v)| (f64::from_bits(*t), *v))
            .collect();
        let mean_in = |a: f64, b: f64| {
            let v: Vec<f64> = series
                .iter()
                .filter(|(t, _)| *t >= a && *t < b)
                .map(|x| x.1)
                .collect();
            if v.is_empty() {
                f64::NAN
            } else {
                v.iter().sum::<f64>() / v.len() as f64
            }
        };
        let rss_ref = mean_in(warmup_s, warmup_s + 60.0);
        let rss_end = mean_in(end - 60.0, end + 1.0);
        let after: Vec<&(f64, &ProcSample)> = rows.iter().filter(|(t, _)| *t >= warmup_s).collect();
        let rss_max = series
            .iter()
            .filter(|(t, _)| *t >= warmup_s)
            .map(|x| x.1)
            .fold(0.0, f64::max);
        let fds = after.iter().fold((u64::MAX, 0), |(lo, hi), (_, p)| {
            (lo.min(p.fds), hi.max(p.fds))
        });
        // CPU: per process, its last reading less its first.
        let mut span: BTreeMap<i32, (f64, f64)> = BTreeMap::new();
        for (_, p) in &rows {
            let e = span.entry(p.pid).or_insert((p.cpu_s, p.cpu_s));
            e.1 = p.cpu_s;
        }
        let cpu: f64 = span.values().map(|(a, b)| b - a).sum();
        roles.push(RoleSummary {
            role: role.to_string(),
            processes: span.len(),
            rss_ref_mb: rss_ref,
            rss_end_mb: rss_end,
            rss_max_mb: rss_max,
            rss_change: (rss_end - rss_ref) / rss_ref,
            fds: if after.is_empty() { (0, 0) } else { fds },
            cpu_cores: if end > 0.0 { cpu / end } else { 0.0 },
        });
    }
    let shm = samples
        .iter()
        .filter(|s| s.t >= warmup_s && quiet(s.t))
        .fold((u64::MAX, 0), |(lo, hi), s| (lo.min(s.shm), hi.max(s.shm)));
    let rss_flat = !roles.is_empty() && roles.iter().all(|r| r.rss_change.abs() <= 0.10);
    Summary {
        seconds: end,
        roles,
        shm: if shm.0 == u64::MAX { (0, 0) } else { shm },
        rss_flat,
    }
}

/// A fault of the schedule: a kill (`stage` names the stage) or one of
/// [`inject`]'s (`stage` names the fault).
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
struct Fault {
    t: f64,
    stage: String,
    /// The killed process; for the other faults the process that must survive it.
    pid: i32,
    /// What was done (the truncated checkpoint's version, ...) or why it could not be.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    detail: Option<String>,
    /// For the other faults: the log lines that show the pipeline saw it, and whether
    /// the process that had to survive it was the same 20 s later.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    logged: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    survived: Option<bool>,
}

impl Fault {
    /// A fault at `t` s, not yet judged.
    fn new(t: f64, stage: &str, pid: i32) -> Fault {
        Fault {
            t,
            stage: stage.to_string(),
            pid,
            detail: None,
            logged: None,
            survived: None,
        }
    }
}

/// Starts `kigan run` on `rec` serving (and training into) `ckpt` under `prefix` with
/// `extra` flags, its report to `report` and its output to `log`. Returns the child and
/// its command line.
fn start_run(
    kigan: &Path,
    rec: &Path,
    ckpt: &Path,
    prefix: &str,
    extra: &[&str],
    report: &Path,
    log: &Path,
) -> Result<(std::process::Child, String)> {
    let out = File::create(log).with_context(|| format!("cannot create {}", log.display()))?;
    let mut cmd = Command::new(kigan);
    cmd.arg("run")
        .arg("--data")
        .arg(rec)
        .arg("--checkpoint")
        .arg(ckpt)
        .args(["--prefix", prefix])
        .args(extra)
        .arg("--report")
        .arg(report)
        .stdin(Stdio::null())
        .stdout(out.try_clone()?)
        .stderr(out);
    let shown = show_command(&cmd);
    let child = cmd
        .spawn()
        .with_context(|| format!("cannot start `{shown}`"))?;
    Ok((child, shown))
}

/// The soak: generate (or reuse) the recording, start `kigan run` live with a trainer,
/// sample every second, kill on the schedule, stop with SIGINT, write the results.
pub fn run(a: &SoakArgs) -> Result<()> {
    if a.render_only {
        return render_again(a);
    }
    ensure!(
        a.minutes > 0.0 && a.minutes.is_finite(),
        "--minutes must be positive"
    );
    ensure!(
        a.fault_every_s >= 0.0,
        "--fault-every-s must be 0 or positive"
    );
    let kigan = sibling_exe("kigan", &a.kigan)?;
    let cache_root = a.cache.clone().unwrap_or_else(default_cache);
    let recipe = Recipe {
        seed: 2,
        minutes: 5.0,
        density: a.density,
        drone: true,
    };
    let (rec, _) = cache::recording(&cache_root, recipe)
        .with_context(|| format!("cannot generate the recording {}", recipe.folder()))?;
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    let ckpt = cache_root.join("soak-checkpoints");
    if ckpt.exists() {
        std::fs::remove_dir_all(&ckpt)
            .with_context(|| format!("cannot empty {}", ckpt.display()))?;
    }
    let report_path = a.out.join("report.json");
    let _ = std::fs::remove_file(&report_path);
    let log_path = a.out.join("run.log");
    let prefix = format!("kigan-soak/{}", std::process::id());
    let live = [
        "--train",
        "--promote",
        "latest",
        "--loop",
        "--speed",
        "1",
        "--restart",
        "on-failure",
        "--restart-budget",
        "20",
    ];
    let (mut child, shown) =
        start_run(&kigan, &rec, &ckpt, &prefix, &live, &report_path, &log_path)?;
    eprintln!("soak: {shown}");
    let root = child.id() as i32;
    // SAFETY: sysconf has no preconditions; it only reads a system constant.
    let tick_hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
    let t0 = Instant::now();
    let total = a.minutes * 60.0;
    let mut samples_file = File::create(a.out.join("samples.jsonl"))?;
    let mut samples = Vec::new();
    let mut faults: Vec<Fault> = Vec::new();
    let mut next_fault = if a.fault_every_s > 0.0 {
        a.fault_every_s
    } else {
        f64::INFINITY
    };
    let mut read_only: Option<(inject::ReadOnly, f64)> = None;
    let mut exited_early = None;
    let mut shm_before = shm_names();
    while t0.elapsed().as_secs_f64() < total {
        std::thread::sleep(Duration::from_secs(1));
        if let Some(status) = child.try_wait()? {
            exited_early = Some(status);
            break;
        }
        let t = t0.elapsed().as_secs_f64();
        let s = sample(root, t, tick_hz, &mut shm_before);
        if read_only.as_ref().is_some_and(|(_, until)| t >= *until) {
            read_only = None;
            eprintln!("soak: {t:.0} s: {} writable again", ckpt.display());
        }
        if t >= next_fault && t < total - 180.0 {
            let stage = SCHEDULE[faults.len() % SCHEDULE.len()];
            let pid_of = |role: &str| s.procs.iter().find(|p| p.role == role).map(|p| p.pid);
            let mut fault = Fault::new(t, stage, 0);
            if let Some((role, _)) = inject::expected(stage) {
                fault.pid = pid_of(role).unwrap_or(0);
                let done = match stage {
                    inject::TRUNCATED => {
                        inject::truncated_checkpoint(&ckpt).map(|v| format!("v{v}"))
                    }
                    inject::ROGUE => inject::rogue_windows(&prefix, 12).map(|n| {
                        format!("2 windows (a NaN position, phase code 9) to {n} subscriber(s)")
                    }),
                    _ => inject::ReadOnly::set(&ckpt).map(|g| {
                        read_only = Some((g, t + a.read_only_s));
                        format!("{} read-only for {:.0} s", ckpt.display(), a.read_only_s)
                    }),
                };
                let detail = done.unwrap_or_else(|e| format!("not injected: {e:#}"));
                eprintln!("soak: {t:.0} s: {stage}: {detail}");
                fault.detail = Some(detail);
                faults.push(fault);
            } else if let Some(pid) = pid_of(stage) {
                send_signal(pid, libc::SIGKILL);
                eprintln!("soak: {t:.0} s: SIGKILL {stage} (pid {pid})");
                fault.pid = pid;
                faults.push(fault);
            }
            next_fault += a.fault_every_s;
        }
        writeln!(samples_file, "{}", serde_json::to_string(&s)?)?;
        samples.push(s);
    }
    drop(read_only);
    if let Some(status) = exited_early {
        bail!(
            "soak: kigan run ended by itself after {:.0} s ({status}); see {}",
            t0.elapsed().as_secs_f64(),
            log_path.display()
        );
    }
    send_signal(root, libc::SIGINT);
    let stop = Instant::now();
    let status = loop {
        if let Some(st) = child.try_wait()? {
            break st;
        }
        if stop.elapsed() > Duration::from_secs(90) {
            send_signal(root, libc::SIGKILL);
            bail!("soak: kigan run did not stop within 90 s of SIGINT");
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    // Stopped by the SIGINT sent above: `kigan run` exits 128 + 2 after a clean stop.
    let exit_ok = status.success() || status.code() == Some(128 + libc::SIGINT);
    let log = std::fs::read_to_string(&log_path).unwrap_or_default();
    for f in &mut faults {
        if let Some((role, needle)) = inject::expected(&f.stage) {
            f.logged = Some(inject::evidence(&log, needle));
            // The same process 20 s later (or at the last sample before the end).
            let later = samples
                .iter()
                .find(|s| s.t >= f.t + 20.0)
                .or(samples.last())
                .and_then(|s| s.procs.iter().find(|p| p.role == role));
            f.survived = Some(f.pid != 0 && later.is_some_and(|p| p.pid == f.pid));
        }
    }
    let lossless = if a.lossless_speed > 0.0 {
        Some(lossless_segment(a, &kigan, &rec, &ckpt)?)
    } else {
        None
    };
    let run = RunRecord {
        command: command_line(),
        run: shown,
        faults,
        exit_ok,
        lossless,
    };
    std::fs::write(a.out.join("run.json"), serde_json::to_string_pretty(&run)?)?;
    judge(a, &run, &samples)
}

/// What a soak ran and how it ended, kept beside the samples (`run.json`).
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
struct RunRecord {
    /// This bench's command line.
    command: String,
    /// The `kigan run` command line.
    run: String,
    faults: Vec<Fault>,
    exit_ok: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    lossless: Option<LosslessRecord>,
}

/// The lossless segment: its command, the kills and how it ended.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
struct LosslessRecord {
    run: String,
    kills: Vec<Fault>,
    exit_ok: bool,
    seconds: f64,
}

/// Seconds into the lossless segment at which its infer is SIGKILLed.
const LOSSLESS_KILLS_S: [f64; 2] = [40.0, 90.0];

/// `kigan run --lossless --restart on-failure` over the recording at
/// `--lossless-speed`, serving the live run's last checkpoint, its infer SIGKILLed at
/// [`LOSSLESS_KILLS_S`]; it runs to the recording's end. Its report is
/// `lossless-report.json`, its log `lossless.log` in --out.
fn lossless_segment(a: &SoakArgs, kigan: &Path, rec: &Path, ckpt: &Path) -> Result<LosslessRecord> {
    let report_path = a.out.join("lossless-report.json");
    let _ = std::fs::remove_file(&report_path);
    let log_path = a.out.join("lossless.log");
    let prefix = format!("kigan-soak-lossless/{}", std::process::id());
    let speed = a.lossless_speed.to_string();
    let lossless = ["--lossless", "--restart", "on-failure", "--speed", &speed];
    let (mut child, shown) = start_run(
        kigan,
        rec,
        ckpt,
        &prefix,
        &lossless,
        &report_path,
        &log_path,
    )?;
    eprintln!("soak: lossless segment: {shown}");
    let root = child.id() as i32;
    let t0 = Instant::now();
    let mut kills = Vec::new();
    let status = loop {
        std::thread::sleep(Duration::from_millis(500));
        if let Some(st) = child.try_wait()? {
            break st;
        }
        let t = t0.elapsed().as_secs_f64();
        if t > 1200.0 {
            send_signal(root, libc::SIGKILL);
            bail!(
                "soak: the lossless segment did not end within 20 minutes; see {}",
                log_path.display()
            );
        }
        if let Some(&at) = LOSSLESS_KILLS_S.get(kills.len())
            && t >= at
            && let Some(pid) = pid_in_role(root, "infer")
        {
            send_signal(pid, libc::SIGKILL);
            eprintln!("soak: lossless segment, {t:.0} s: SIGKILL infer (pid {pid})");
            kills.push(Fault::new(t, "infer", pid));
        }
    };
    Ok(LosslessRecord {
        run: shown,
        kills,
        exit_ok: status.success(),
        seconds: t0.elapsed().as_secs_f64(),
    })
}

fn render_again(a: &SoakArgs) -> Result<()> {
    let path = a.out.join("run.json");
    let run: RunRecord = serde_json::from_str(
        &std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {}", path.display()))?,
    )
    .with_context(|| format!("{}: not a soak record", path.display()))?;
    let sp = a.out.join("samples.jsonl");
    let text =
        std::fs::read_to_string(&sp).with_context(|| format!("cannot read {}", sp.display()))?;
    let samples = text
        .lines()
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str::<Sample>(l)
                .with_context(|| format!("{}:{}: not a sample", sp.display(), i + 1))
        })
        .collect::<Result<Vec<_>>>()?;
    judge(a, &run, &samples)
}

fn judge(a: &SoakArgs, run: &RunRecord, samples: &[Sample]) -> Result<()> {
    let report = RunReport::read(&a.out.join("report.json")).ok();
    let quiet = |t: f64| run.faults.iter().all(|f| t < f.t || t > f.t + 20.0);
    let summary = summarise(samples, a.warmup_s, &quiet);
    let md = render(a, run, &summary, report.as_ref());
    std::fs::write(a.out.join("soak.md"), &md)?;
    std::fs::write(
        a.out.join("summary.json"),
        serde_json::to_string_pretty(&serde_json::json!({
            "warmup_s": a.warmup_s, "summary": summary,
        }))?,
    )?;
    draw(samples, &a.out.join("soak.png"))?;
    print!("{md}");
    Ok(())
}

fn draw(samples: &[Sample], out: &Path) -> Result<()> {
    let per_role =
        |roles: &[&str], f: &dyn Fn(&ProcSample) -> f64| -> Vec<(String, Vec<(f64, f64)>)> {
            roles
                .iter()
                .filter_map(|role| {
                    let pts: Vec<(f64, f64)> = samples
                        .iter()
                        .filter_map(|s| {
                            let v: Vec<f64> =
                                s.procs.iter().filter(|p| p.role == *role).map(f).collect();
                            (!v.is_empty()).then(|| (s.t / 60.0, v.iter().sum()))
                        })
                        .collect();
                    (!pts.is_empty()).then(|| (role.to_string(), pts))
                })
                .collect()
        };
    let rss = |p: &ProcSample| p.rss_kb as f64 / 1024.0;
    // The trainer's memory is ten times a stage's: a panel of its own.
    let stages: Vec<&str> = ROLES.iter().copied().filter(|r| *r != "trainer").collect();
    let panels = [
        SeriesPanel {
            title: "resident memory (MB): the stages and the launcher".into(),
            series: per_role(&stages, &rss),
        },
        SeriesPanel {
            title: "resident memory (MB): the trainer".into(),
            series: per_role(&["trainer"], &rss),
        },
        SeriesPanel {
            title: "open files per process".into(),
            series: per_role(&ROLES, &|p| p.fds as f64),
        },
        SeriesPanel {
            title: "/dev/shm entries".into(),
            series: vec![(
                "/dev/shm".into(),
                samples.iter().map(|s| (s.t / 60.0, s.shm as f64)).collect(),
            )],
        },
    ];
    plot_time_series(&panels, out, 1000, 1200).context("cannot draw the soak plot")?;
    Ok(())
}

fn verdict(ok: bool) -> &'static str {
    if ok { "met" } else { "**not met**" }
}

fn render(a: &SoakArgs, run: &RunRecord, s: &Summary, report: Option<&RunReport>) -> String {
    let (cmd, faults, exit_ok) = (&run.run, &run.faults, run.exit_ok);
    let mut o = String::new();
    let _ = writeln!(
        o,
        "# Soak: {:.0} minutes of `kigan run` live\n",
        s.seconds / 60.0
    );
    let _ = writeln!(
        o,
        "`{}`\n\nrunning `{cmd}` (density {}×, a trainer hot-reloading every checkpoint, \
         a fault every {:.0} s in the turn {}). \
         Samples every second: `samples.jsonl`; picture: `soak.png`.\n",
        run.command,
        a.density,
        a.fault_every_s,
        SCHEDULE.join(", ")
    );
    let _ = writeln!(
        o,
        "| process | processes (1 + restarts) | RSS after warm-up (MB) | RSS last minute | max | change | open files | CPU (cores) |"
    );
    let _ = writeln!(o, "| --- | ---: | ---: | ---: | ---: | ---: | --- | ---: |");
    for r in &s.roles {
        let _ = writeln!(
            o,
            "| {} | {} | {:.1} | {:.1} | {:.1} | {:+.1} % | {}–{} | {:.3} |",
            r.role,
            r.processes,
            r.rss_ref_mb,
            r.rss_end_mb,
            r.rss_max_mb,
            100.0 * r.rss_change,
            r.fds.0,
            r.fds.1,
            r.cpu_cores
        );
    }
    let _ = writeln!(o);
    let restarts: BTreeMap<String, usize> = report.map_or_else(BTreeMap::new, |r| {
        let mut m = BTreeMap::new();
        for e in &r.restarts {
            *m.entry(e.stage.name().to_string()).or_default() += 1;
        }
        m
    });
    let mut survived = exit_ok && report.is_some();
    let _ = writeln!(o, "Faults:");
    for st in KILLED {
        let killed = faults.iter().filter(|f| f.stage == st).count();
        let back = restarts.get(st).copied().unwrap_or(0);
        survived &= back >= killed;
        let _ = writeln!(o, "- {st}: killed {killed}×, restarted {back}×");
    }
    for (f, (role, needle)) in faults
        .iter()
        .filter_map(|f| inject::expected(&f.stage).map(|e| (f, e)))
    {
        let ok = f.logged.unwrap_or(0) > 0 && f.survived == Some(true);
        survived &= ok;
        let _ = writeln!(
            o,
            "- {} at {:.0} s: {}; `{needle}` in the log {}×; {role} (pid {}) {} 20 s later",
            f.stage,
            f.t,
            f.detail.as_deref().unwrap_or("–"),
            f.logged.unwrap_or(0),
            f.pid,
            if f.survived == Some(true) {
                "still serving"
            } else {
                "**gone**"
            },
        );
    }
    if let Some(r) = report {
        let m = &r.metrics;
        let _ = writeln!(
            o,
            "\nThe run's report: {} frames, {} windows, {} predictions, {} scored agent \
             forecasts; dropped {} (of which lost in infer restarts: {}); {} model \
             versions served; e2e latency p50 / p99 {:.1} / {:.1} ms; minADE {} (CV {}).",
            m.frames,
            m.windows
                .map_or("– (no stage report from assemble)".into(), |w| w
                    .to_string()),
            m.predictions,
            m.scored,
            m.dropped.total,
            m.dropped.windows_lost_in_infer_restarts.map_or(
                "withdrawn after an assemble or metrics restart".into(),
                |v| v.to_string()
            ),
            m.model_versions.len(),
            m.latency_ms.p50,
            m.latency_ms.p99,
            m.ade.map_or("–".into(), |v| format!("{v:.3}")),
            m.cv_ade.map_or("–".into(), |v| format!("{v:.3}")),
        );
    } else {
        let _ = writeln!(o, "\nNo report was written (see run.log).");
    }
    let lossless_ok = run.lossless.as_ref().map(|l| {
        let r = RunReport::read(&a.out.join("lossless-report.json")).ok();
        let restarts = r.as_ref().map_or(0, |r| {
            r.restarts.iter().filter(|e| e.stage.name() == "infer").count()
        });
        let _ = writeln!(o, "\nLossless segment: `{}`, {:.0} s, infer SIGKILLed {}× (at {}), restarted {restarts}×.", l.run, l.seconds, l.kills.len(),
            l.kills.iter().map(|k| format!("{:.0} s", k.t)).collect::<Vec<_>>().join(", "));
        match &r {
            Some(r) => {
                let m = &r.metrics;
                let windows = m.windows.unwrap_or(0);
                let lost = m.dropped.windows_lost_in_infer_restarts;
                let _ = writeln!(
                    o,
                    "Its report: {windows} windows, {} predictions, dropped {}, lost in infer restarts {}.",
                    m.predictions,
                    m.dropped.total,
                    lost.map_or("–".into(), |v| v.to_string())
                );
                l.exit_ok
                    && restarts >= l.kills.len()
                    && !l.kills.is_empty()
                    && windows > 0
                    && windows == m.predictions
                    && m.dropped.total == 0
                    && lost == Some(0)
            }
            None => {
                let _ = writeln!(o, "No report was written (see lossless.log).");
                false
            }
        }
    });
    let _ = writeln!(o, "\nVerdicts:");
    let _ = writeln!(
        o,
        "- RSS of every process flat within 10 % after warm-up: {}",
        verdict(s.rss_flat)
    );
    let _ = writeln!(
        o,
        "- `/dev/shm` entries constant after warm-up (outside 20 s after a kill): {} ({}–{})",
        verdict(s.shm.0 == s.shm.1),
        s.shm.0,
        s.shm.1
    );
    let _ = writeln!(
        o,
        "- every fault survived (each killed stage restarted, each other fault seen in the log \
         by a process that went on serving, the run ended cleanly): {}",
        verdict(survived)
    );
    if let Some(ok) = lossless_ok {
        let _ = writeln!(
            o,
            "- 0 windows lost in the lossless segment (windows = predictions, nothing dropped, \
             every kill restarted): {}",
            verdict(ok)
        );
    }
    o
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stat_fields_count_from_the_last_parenthesis() {
        let t = "4242 (kigan (x) y) S 17 4242 17 0 -1 4194560 100 0 0 0 250 31 0 0 20 0 5 0 1 2 3";
        assert_eq!(
            parse_stat(t),
            Some(Stat {
                ppid: 17,
                ticks: 281
            })
        );
        assert_eq!(parse_stat("4242 (kigan) S"), None);
    }

    #[test]
    fn roles_come_from_argv() {
        assert_eq!(role_of(b"/x/kigan\0infer\0--plan\0p.json\0"), Some("infer"));
        assert_eq!(role_of(b"kigan\0run\0--loop\0"), Some("launcher"));
        assert_eq!(role_of(b"/y/kigan-train\0--data\0d\0"), Some("trainer"));
        assert_eq!(role_of(b"/y/kigan\0train\0--data\0d\0"), Some("trainer"));
        assert_eq!(role_of(b"kigan\0eval\0"), None);
        assert_eq!(role_of(b"/bin/sh\0-c\0kigan infer\0"), None);
        assert_eq!(rss_kb("Name:\tkigan\nVmRSS:\t  12345 kB\n"), Some(12345));
    }

    fn proc(role: &str, pid: i32, rss_mb: u64, cpu_s: f64) -> ProcSample {
        ProcSample {
            role: role.into(),
            pid,
            rss_kb: rss_mb * 1024,
            cpu_s,
            fds: 10,
        }
    }

    /// Infer grows from 100 to 120 MB (+20 %: not flat), metrics stays at 50; a
    /// restart of metrics at t = 150 counts as a second process, and CPU adds over both.
    #[test]
    fn summary_by_hand() {
        let samples: Vec<Sample> = (0..=240)
            .map(|t| {
                let t = f64::from(t);
                let infer = if t < 180.0 { 100 } else { 120 };
                let pid = if t < 150.0 { 2 } else { 3 };
                Sample {
                    t,
                    shm: if t == 200.0 { 9 } else { 7 },
                    shm_added: Vec::new(),
                    shm_removed: Vec::new(),
                    procs: vec![
                        proc("infer", 1, infer, t * 0.5),
                        proc(
                            "metrics",
                            pid,
                            50,
                            if pid == 2 { t * 0.1 } else { (t - 150.0) * 0.1 },
                        ),
                    ],
                }
            })
            .collect();
        let s = summarise(&samples, 60.0, &|t| !(195.0..=205.0).contains(&t));
        let infer = &s.roles[s.roles.iter().position(|r| r.role == "infer").unwrap()];
        assert!((infer.rss_ref_mb - 100.0).abs() < 1e-9);
        assert!((infer.rss_end_mb - 120.0).abs() < 1e-9);
        assert!((infer.rss_change - 0.2).abs() < 1e-9);
        assert!((infer.cpu_cores - 0.5).abs() < 1e-9);
        let m = &s.roles[s.roles.iter().position(|r| r.role == "metrics").unwrap()];
        assert_eq!(m.processes, 2);
        assert!(m.rss_change.abs() < 1e-9);
        // 149·0.1 + 90·0.1 CPU seconds over 240 s.
        assert!(
            (m.cpu_cores - (14.9 + 9.0) / 240.0).abs() < 1e-9,
            "{}",
            m.cpu_cores
        );
        assert!(!s.rss_flat, "infer grew by 20 %");
        assert_eq!(s.shm, (7, 7), "the sample right after the kill is left out");
    }
}
