//! `kigan-bench fleet`: what a hop across hosts costs against a hop inside one.
//!
//! Why it exists: an edge box that sends its windows to a GPU host and gets predictions
//! back pays for the network on every window, and the design only holds if that cost
//! stays small against a 100 ms frame. This bench runs the same recording, lossless,
//! twice at each speed: once in one iceoryx2 domain (`kigan run`: every hop shared
//! memory), once split over two domains of this machine joined by two `kigan-link`
//! tunnels over Zenoh on 127.0.0.1 (`kigan_fleet::split`, infer alone in the far
//! domain: the windows cross out, the predictions and infer's report cross back). Both
//! runs' metrics give the same per-hop latencies from the payloads' stamps, on one
//! clock: assemble → infer carries a `Window` (78 KB), infer → metrics a `Prediction`
//! (739 KB). At real time (`--speed 1`) the hops are the transport plus the wake-up; at
//! `--speed max` they include queueing behind backpressure, and the rates say how fast
//! each setup goes. Written to `bench/results/fleet.{json,md}`.
//!
//! With `--intersections N,…` it runs simulated fleets of `kigan host` processes
//! instead: one GPU host serving N intersections (`crate::fleet_hosts`).

use std::fmt::Write as _;
use std::path::PathBuf;
use std::process::Command;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, ensure};
use clap::Args;
use serde::Serialize;

use kigan_bench::machine;
use kigan_fleet::split::{Placement, SplitRun, SplitSpec, free_loopback_port};
use kigan_pipeline::cache::{self, Recipe};
use kigan_pipeline::host::DEFAULT_CREDITS;
use kigan_pipeline::metrics::MetricsReport;

use crate::e2e::{command_line, default_cache, sibling_exe};

/// Arguments of `kigan-bench fleet`.
#[derive(Debug, Args)]
pub struct FleetArgs {
    /// Length of the generated recording, minutes.
    #[arg(long, default_value_t = 1.0)]
    pub(crate) minutes: f64,
    /// Traffic density of the generated recording (1 = SinD's).
    #[arg(long, default_value_t = 1.0)]
    pub(crate) density: f64,
    /// Replay speeds, comma separated (a factor of real time, or max).
    #[arg(long, value_delimiter = ',', default_value = "1,max")]
    pub(crate) speed: Vec<String>,
    /// Checkpoint infer serves in both setups (default: constant velocity, so that the
    /// model's cost does not hide the hops).
    #[arg(long)]
    pub(crate) checkpoint: Option<PathBuf>,
    /// Where to write fleet.md and fleet.json.
    #[arg(long, default_value = "bench/results")]
    pub(crate) out: PathBuf,
    /// Cache of generated recordings and run folders [default: cache/bench].
    #[arg(long)]
    pub(crate) cache: Option<PathBuf>,
    /// Instead of the hop comparison: fleets of `kigan host` processes, one GPU host
    /// serving this many intersections (comma separated), written to fleet-hosts.md.
    #[arg(long, value_delimiter = ',')]
    pub(crate) intersections: Vec<usize>,
    /// Most edge hosts of a fleet (the intersections spread over them).
    #[arg(long, default_value_t = 4)]
    pub(crate) edges: usize,
    /// Where the GPU host's model runs: cpu or cuda.
    #[arg(long, default_value = "cpu")]
    pub(crate) device: String,
    /// With --intersections: every host lossless (the edges spend credits, the GPU host
    /// forecasts every window, the fleet host acknowledges) instead of live delivery.
    #[arg(long)]
    pub(crate) lossless: bool,
    /// With --lossless: the windows each edge's assemble may have out unacknowledged.
    #[arg(long, default_value_t = kigan_pipeline::host::DEFAULT_CREDITS, requires = "lossless")]
    pub(crate) credits: usize,
}

/// One hop's latency, ms.
#[derive(Debug, Clone, Serialize)]
struct Hop {
    p50: f64,
    p90: f64,
    p99: f64,
    max: f64,
}

/// One run of the bench.
#[derive(Debug, Clone, Serialize)]
struct Row {
    setup: &'static str,
    speed: String,
    wall_s: f64,
    windows: u64,
    predictions: u64,
    dropped: u64,
    windows_per_s: f64,
    window_hop: Hop,
    prediction_hop: Hop,
    end_to_end: Hop,
    ade: Option<f64>,
}

fn hop(r: &MetricsReport, stage: &str) -> Result<Hop> {
    let l = r
        .latency_ms
        .stages
        .get(stage)
        .with_context(|| format!("no {stage} latency in the report"))?;
    Ok(Hop {
        p50: l.p50,
        p90: l.p90,
        p99: l.p99,
        max: l.max,
    })
}

fn row(setup: &'static str, speed: &str, wall: Duration, r: &MetricsReport) -> Result<Row> {
    ensure!(
        r.complete,
        "{setup} at speed {speed}: the run did not complete"
    );
    let e = &r.latency_ms;
    Ok(Row {
        setup,
        speed: speed.to_string(),
        wall_s: wall.as_secs_f64(),
        windows: r.windows.unwrap_or(0),
        predictions: r.predictions,
        dropped: r.dropped.total,
        windows_per_s: r.throughput.predictions_per_s,
        window_hop: hop(r, "assemble_to_infer")?,
        prediction_hop: hop(r, "infer_to_metrics")?,
        end_to_end: Hop {
            p50: e.p50,
            p90: e.p90,
            p99: e.p99,
            max: e.max,
        },
        ade: r.ade,
    })
}

fn read_report(path: &std::path::Path) -> Result<MetricsReport> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("no report {}", path.display()))?;
    serde_json::from_str(&text)
        .with_context(|| format!("{} is not a metrics report", path.display()))
}

/// Runs the bench (module docs).
pub fn run(a: &FleetArgs) -> Result<()> {
    ensure!(
        a.minutes > 0.0 && a.minutes.is_finite(),
        "--minutes must be positive"
    );
    let kigan = sibling_exe("kigan", &None)?;
    let bin = kigan.parent().context("kigan's folder")?.to_path_buf();
    sibling_exe("kigan-link", &None)?;
    let cache_root = a.cache.clone().unwrap_or_else(default_cache);
    let recipe = Recipe {
        seed: 2,
        minutes: a.minutes,
        density: a.density,
        drone: true,
    };
    if !a.intersections.is_empty() {
        let work = cache_root
            .join("fleet-hosts")
            .join(std::process::id().to_string());
        std::fs::create_dir_all(&work)
            .with_context(|| format!("cannot create {}", work.display()))?;
        return crate::fleet_hosts::run(a, &kigan, &work);
    }
    let (rec, _) = cache::recording(&cache_root, recipe)
        .with_context(|| format!("cannot generate the recording {}", recipe.folder()))?;
    let pid = std::process::id();
    let work = cache_root.join("fleet").join(pid.to_string());
    std::fs::create_dir_all(&work).with_context(|| format!("cannot create {}", work.display()))?;
    let checkpoint: Vec<String> = a
        .checkpoint
        .iter()
        .flat_map(|c| ["--checkpoint".to_string(), c.display().to_string()])
        .collect();
    let mut rows = Vec::new();
    for (n, speed) in a.speed.iter().enumerate() {
        // One domain: kigan run, every hop shared memory.
        let report = work.join(format!("one-{n}.json"));
        let t0 = Instant::now();
        let out = Command::new(&kigan)
            .arg("run")
            .arg("--data")
            .arg(&rec)
            .args(["--lossless", "--speed", speed, "--report"])
            .arg(&report)
            .args(["--prefix", &format!("kigan-bench/fleet/{pid}/one{n}")])
            .args(&checkpoint)
            .output()
            .context("cannot run kigan run")?;
        ensure!(
            out.status.success(),
            "kigan run at speed {speed} failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        rows.push(row(
            "one domain",
            speed,
            t0.elapsed(),
            &read_report(&report)?,
        )?);

        // Two domains: infer on the far side of the tunnel.
        let report = work.join(format!("split-{n}.json"));
        let logs = work.join(format!("split-{n}"));
        std::fs::create_dir_all(&logs)?;
        let lossless = vec!["--lossless".to_string()];
        let spec = SplitSpec {
            bin: bin.clone(),
            prefix: format!("kigan-bench/fleet/{pid}/split{n}"),
            far_domain: format!("kb{pid}"),
            endpoint: format!("tcp/127.0.0.1:{}", free_loopback_port()?),
            placement: Placement::INFER_FAR,
            replay: [
                lossless.clone(),
                vec![
                    "--speed".into(),
                    speed.clone(),
                    "--data".into(),
                    rec.display().to_string(),
                ],
            ]
            .concat(),
            // Credits as a fleet's edges spend them (`kigan host edge --lossless`): no
            // more windows out than the far side of the tunnel keeps.
            assemble: [
                lossless.clone(),
                vec!["--credits".into(), DEFAULT_CREDITS.to_string()],
            ]
            .concat(),
            infer: [lossless.clone(), checkpoint.clone()].concat(),
            metrics: vec![
                "--report".into(),
                report.display().to_string(),
                "--rolling-s".into(),
                "0".into(),
                "--acks".into(),
            ],
            logs: logs.clone(),
            timeout: Duration::from_secs_f64(a.minutes * 60.0 + 120.0),
        };
        let outcome = SplitRun::run(spec).with_context(|| format!("split run at speed {speed}"))?;
        rows.push(row(
            "two domains, tunnel",
            speed,
            outcome.wall,
            &read_report(&report)?,
        )?);
    }
    write(a, &rows, &rec)
}

fn write(a: &FleetArgs, rows: &[Row], rec: &std::path::Path) -> Result<()> {
    std::fs::create_dir_all(&a.out)?;
    let machine = format!("{} × {}", machine::cores(), machine::cpu_model());
    let json = serde_json::json!({
        "command": command_line(),
        "machine": machine,
        "recording": rec.display().to_string(),
        "rows": rows,
    });
    std::fs::write(a.out.join("fleet.json"), serde_json::to_vec_pretty(&json)?)?;
    let mut md = String::new();
    writeln!(
        md,
        "# kigan-bench fleet: a hop inside one domain against a hop through the tunnel\n"
    )?;
    writeln!(md, "Command: `{}`  ", command_line())?;
    writeln!(md, "Machine: {machine}  ")?;
    writeln!(
        md,
        "Recording: {} (generated, drone realism)\n",
        rec.display()
    )?;
    writeln!(
        md,
        "Each speed runs the recording twice, lossless: in one iceoryx2 domain (`kigan run`), and split \
         over two domains of this machine with infer alone in the far one, joined by two `kigan-link` \
         tunnels over Zenoh on 127.0.0.1. Latencies (ms) from the payloads' stamps, one clock: the window \
         hop is assemble → infer (a `Window`, 78 KB), the prediction hop infer → metrics (a `Prediction`, \
         739 KB); at `max` they include queueing behind backpressure.\n"
    )?;
    writeln!(
        md,
        "| setup | speed | windows | dropped | windows/s | window hop p50 / p90 / p99 / max | prediction hop p50 / p90 / p99 / max | end to end p50 / p99 | minADE | wall s |"
    )?;
    writeln!(
        md,
        "| --- | --- | ---: | ---: | ---: | --- | --- | --- | ---: | ---: |"
    )?;
    let h = |h: &Hop| format!("{:.2} / {:.2} / {:.2} / {:.2}", h.p50, h.p90, h.p99, h.max);
    for r in rows {
        writeln!(
            md,
            "| {} | {} | {} | {} | {:.1} | {} | {} | {:.2} / {:.2} | {} | {:.1} |",
            r.setup,
            r.speed,
            r.windows,
            r.dropped,
            r.windows_per_s,
            h(&r.window_hop),
            h(&r.prediction_hop),
            r.end_to_end.p50,
            r.end_to_end.p99,
            r.ade.map_or("–".into(), |x| format!("{x:.4}")),
            r.wall_s
        )?;
    }
    std::fs::write(a.out.join("fleet.md"), md)?;
    println!("wrote {}", a.out.join("fleet.md").display());
    Ok(())
}
