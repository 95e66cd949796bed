//! What one run measured and how the bench writes it: the rates taken from the run
//! report, the run entries, the machine facts, the targets and the whole bench report.

use super::*;

/// What `kigan inspect --json` says of a recording.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(super) struct RecordingInfo {
    pub(super) frames: u64,
    pub(super) duration_s: f64,
    /// Track rows (agent-frames).
    pub(super) rows: u64,
    pub(super) tracks: u64,
    /// rows / frames.
    pub(super) agents_per_frame: f64,
    /// frames / duration_s.
    pub(super) frame_hz: f64,
}

/// One latency, milliseconds (from the report's `latency_ms`).
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub(super) struct Lat {
    #[serde(default)]
    pub(super) count: Option<u64>,
    pub(super) p50: f64,
    #[serde(default)]
    pub(super) p90: f64,
    pub(super) p99: f64,
    #[serde(default)]
    pub(super) max: f64,
    #[serde(default)]
    pub(super) mean: f64,
}

/// End to end plus per stage.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub(super) struct LatencyMs {
    pub(super) p50: f64,
    pub(super) p90: f64,
    pub(super) p99: f64,
    pub(super) max: f64,
    pub(super) mean: f64,
    pub(super) stages: BTreeMap<String, Lat>,
}

/// CPU time of one stage process, as the launcher's wait4 rusage reports it.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub(super) struct ProcCpu {
    #[serde(default)]
    pub(super) pid: Option<u64>,
    #[serde(default)]
    pub(super) user_s: Option<f64>,
    #[serde(default)]
    pub(super) sys_s: Option<f64>,
    #[serde(default)]
    pub(super) max_rss_kib: Option<u64>,
}

impl ProcCpu {
    pub(super) fn cpu_s(&self) -> Option<f64> {
        match (self.user_s, self.sys_s) {
            (None, None) => None,
            (u, s) => Some(u.unwrap_or(0.0) + s.unwrap_or(0.0)),
        }
    }
}

/// The numbers this bench takes from one `kigan run` report.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub(super) struct Rates {
    pub(super) complete: bool,
    /// Data frames metrics received.
    pub(super) frames: u64,
    /// Window parts assemble published (the report's `windows`; predictions when absent).
    pub(super) windows: u64,
    /// Scene windows (assemble's `groups`; a split scene counts once).
    pub(super) scene_windows: Option<u64>,
    /// Prediction messages metrics received.
    pub(super) predictions: u64,
    /// Agent-predictions metrics received (one per agent per window, K samples each).
    pub(super) agent_predictions: u64,
    pub(super) scored: u64,
    pub(super) dropped: u64,
    pub(super) ade: Option<f64>,
    pub(super) fde: Option<f64>,
    /// Seconds from the first to the last data metrics received (the rates' denominator).
    pub(super) data_wall_s: f64,
    pub(super) frames_per_s: f64,
    pub(super) windows_per_s: f64,
    /// Agent predictions per second.
    pub(super) predictions_per_s: f64,
    /// Agent-windows per window sent to infer (assemble's agents / groups).
    pub(super) agents_per_window: Option<f64>,
    pub(super) latency_ms: LatencyMs,
    /// Model versions the predictions carried (0 = constant velocity).
    pub(super) model_versions: Vec<String>,
    /// Per-stage wall time from the stages' own accounts.
    pub(super) stage_wall_s: BTreeMap<String, f64>,
    /// CPU per stage process (the report's `processes`; None until the launcher has it).
    pub(super) processes: Option<BTreeMap<String, ProcCpu>>,
}

/// Takes the rates and latencies out of a `kigan run` report (JSON text): the
/// launcher's [`RunReport`], read as that type.
pub(super) fn rates_from_report(text: &str) -> Result<Rates> {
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
pub(super) struct TreeCpu {
    pub(super) user_s: f64,
    pub(super) sys_s: f64,
    /// (user + sys) / run wall time: cores kept busy on average.
    pub(super) cores_busy: f64,
}

/// One measured run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(super) struct RunEntry {
    pub(super) label: String,
    pub(super) recording: String,
    /// Multiple of SinD density (generated recordings only).
    pub(super) density: Option<f64>,
    /// Length of a generated recording.
    pub(super) minutes: Option<f64>,
    pub(super) recording_info: RecordingInfo,
    /// Mean agents per frame of the recording.
    pub(super) agents_per_frame: f64,
    pub(super) speed: String,
    pub(super) k: usize,
    pub(super) model: String,
    pub(super) checkpoint: Option<String>,
    pub(super) cores: Option<Vec<usize>>,
    /// Where the model ran (kigan run --device; cpu unless given).
    pub(super) device: String,
    /// The `kigan run` command (pinning shown as `taskset -c`; the bench sets the same
    /// affinity with sched_setaffinity before exec).
    pub(super) command: String,
    /// The kigan-bench command line that made this run.
    pub(super) invocation: String,
    pub(super) commit: Option<String>,
    /// /proc/loadavg right before and after the run.
    pub(super) loadavg_before: String,
    pub(super) loadavg_after: String,
    #[serde(flatten)]
    pub(super) rates: Rates,
    /// frames_per_s / the recording's frame rate (≥ 1: keeps up with real time).
    pub(super) realtime_factor: f64,
    pub(super) cpu_tree: TreeCpu,
    /// Wall time of the `kigan run` process (start-up and teardown included).
    pub(super) wall_s: f64,
    pub(super) report: String,
    pub(super) log: String,
    pub(super) warnings: Vec<String>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub(super) struct MachineInfo {
    pub(super) cpu_model: String,
    pub(super) nproc: usize,
    pub(super) kernel: String,
    pub(super) loadavg_start: String,
    pub(super) loadavg_end: String,
}

impl MachineInfo {
    pub(super) fn probe() -> MachineInfo {
        MachineInfo {
            cpu_model: machine::cpu_model(),
            nproc: machine::cores(),
            kernel: read_trim("/proc/sys/kernel/osrelease"),
            loadavg_start: read_trim("/proc/loadavg"),
            loadavg_end: String::new(),
        }
    }
}

/// A stated target and how this run fared against it.
#[derive(Debug, Clone, Serialize)]
pub(super) struct Target {
    pub(super) target: String,
    /// The model whose runs are judged.
    pub(super) model: Option<String>,
    /// "met", "missed" or "not evaluated".
    pub(super) verdict: String,
    pub(super) why: String,
}

#[derive(Debug, Clone, Serialize)]
pub(super) struct Report {
    pub(super) bench: &'static str,
    /// This invocation's command line.
    pub(super) command: String,
    /// Every invocation whose runs are in this file (more than one with --append).
    pub(super) commands: Vec<String>,
    pub(super) launched_by: Option<String>,
    pub(super) commit: Option<String>,
    pub(super) git_worktree_dirty: Option<bool>,
    pub(super) unix_time_s: u64,
    pub(super) duration_s: f64,
    pub(super) machine: MachineInfo,
    /// Notes on the conditions (--note; kept across --append).
    pub(super) notes: Vec<String>,
    pub(super) kigan: String,
    /// Whether `kigan run --help` offers `--checkpoint`.
    pub(super) run_has_checkpoint: bool,
    pub(super) method: &'static str,
    pub(super) runs: Vec<RunEntry>,
    pub(super) targets: Vec<Target>,
}

pub(super) const METHOD: &str = "each run is `kigan run --lossless` (four processes over iceoryx2, nothing dropped: \
    backpressure reaches replay) on the recording named; frames/s, windows/s and agent predictions/s are \
    counts received by metrics (windows: parts published by assemble) over the time metrics saw data \
    (first to last receive); latency is the report's, replay stamp of a window's last frame -> metrics \
    receive (end to end) and per hop; at --speed max it includes queueing behind backpressure by design, \
    so the latency target is judged at real pacing (--speed 1) and throughput at max speed; CPU per \
    process is the launcher's wait4 rusage (report key `processes`), CPU of the tree is \
    getrusage(RUSAGE_CHILDREN) around the run; agents per frame = track rows / frames of the recording \
    (kigan inspect --json); --cores pins with sched_setaffinity in the child before exec (the stages \
    inherit it), shown as the equivalent `taskset -c` in the commands";
