//! `kigan-bench fleet --intersections N,…`: how one GPU host fares as the intersections it
//! serves grow in number.
//!
//! Why it exists: the point of a GPU host is that one forward serves many edge boxes, so
//! what matters is how its batches grow with the number of intersections, whether it
//! keeps up (windows forecast per second against those offered, windows it passed over
//! for newer ones, windows the edges' guards had to answer with constant velocity) and
//! what the round trip costs. Each run is a simulated fleet of `kigan host` processes on
//! this machine, each host an iceoryx2 domain of its own, their tunnels over Zenoh on
//! 127.0.0.1: the intersections spread over at most `--edges` edge hosts, one GPU host
//! serving all of them (`--device`, `--checkpoint`), one fleet host scoring all of them.
//! Live delivery, as deployed, or lossless (`--lossless`: the edges' credits hold
//! replay back to what the GPU host forecasts). Each intersection replays its own generated recording
//! (seed 100 + its index). Written to `fleet-hosts.{json,md}` beside `fleet.md`.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, ensure};
use serde::Serialize;

use kigan_bench::machine;
use kigan_fleet::split::free_loopback_port;
use kigan_pipeline::cache::{self, Recipe};
use kigan_pipeline::host::file_name_of;
use kigan_pipeline::metrics::MetricsReport;

use crate::e2e::{command_line, default_cache};
use crate::fleet::FleetArgs;

/// One fleet run.
#[derive(Debug, Clone, Serialize)]
struct Row {
    intersections: usize,
    edges: usize,
    speed: String,
    /// `live` or `lossless`.
    delivery: &'static str,
    device: String,
    /// The GPU host's model: `cv` (no checkpoint, the baseline) or the checkpoint's path.
    model: String,
    wall_s: f64,
    /// Windows assembled (all intersections), and answered by the model (forwarded by
    /// the guards) or by the guards' constant velocity.
    windows: u64,
    forwarded: u64,
    fallbacks: u64,
    /// Windows the GPU host's infer received, forecast in batches, and passed over for
    /// a newer one of the same recording.
    infer_received: u64,
    batches: u64,
    mean_batch: f64,
    largest_batch: u64,
    superseded: u64,
    /// Forecasts per second the GPU host sent (all intersections).
    forecasts_per_s: f64,
    /// Over the intersections: the worst p50 / p99 of assemble → infer (the window's
    /// trip to the GPU host) and of the whole way (frame to scored prediction), ms.
    window_hop_p50: f64,
    window_hop_p99: f64,
    e2e_p50: f64,
    e2e_p99: f64,
    /// Mean over the intersections of minADE (model and CV answers as served).
    ade: Option<f64>,
    dropped: u64,
}

struct Proc {
    name: String,
    child: Child,
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn start(kigan: &Path, logs: &Path, name: &str, domain: &str, args: &[String]) -> Result<Proc> {
    let file = |ext: &str| -> Result<std::fs::File> {
        let p = logs.join(format!("{name}.{ext}"));
        std::fs::File::create(&p).with_context(|| format!("cannot create {}", p.display()))
    };
    let child = Command::new(kigan)
        .env(kigan_wire::iox::DOMAIN_ENV, domain)
        .arg("host")
        .args(args)
        .args(["--logs".to_string(), logs.join(name).display().to_string()])
        .stdin(Stdio::null())
        .stdout(file("json")?)
        .stderr(file("err")?)
        .spawn()
        .with_context(|| format!("cannot start kigan host ({name})"))?;
    Ok(Proc {
        name: name.into(),
        child,
    })
}

fn wait(p: &mut Proc, deadline: Instant, logs: &Path) -> Result<()> {
    loop {
        if let Some(s) = p.child.try_wait()? {
            ensure!(
                s.success(),
                "{} ended with {s} (see {})",
                p.name,
                logs.join(format!("{}.err", p.name)).display()
            );
            return Ok(());
        }
        ensure!(
            Instant::now() < deadline,
            "{} still running (see {})",
            p.name,
            logs.display()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn summary(logs: &Path, name: &str) -> Result<serde_json::Value> {
    let p = logs.join(format!("{name}.json"));
    let text = std::fs::read_to_string(&p).with_context(|| format!("no {}", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is not a host summary", p.display()))
}

fn endpoint() -> Result<String> {
    Ok(format!("tcp/127.0.0.1:{}", free_loopback_port()?))
}

/// One fleet of `n` intersections at `speed` (module docs).
fn one(
    a: &FleetArgs,
    kigan: &Path,
    work: &Path,
    n: usize,
    speed: &str,
    checkpoint: Option<&Path>,
) -> Result<Row> {
    let cache_root = a.cache.clone().unwrap_or_else(default_cache);
    let pid = std::process::id();
    let recs = (0..n)
        .map(|i| {
            let recipe = Recipe {
                seed: 100 + i as u64,
                minutes: a.minutes,
                density: a.density,
                drone: true,
            };
            cache::recording(&cache_root, recipe)
                .map(|(d, _)| d)
                .with_context(|| format!("cannot generate {}", recipe.folder()))
        })
        .collect::<Result<Vec<PathBuf>>>()?;
    let tag = format!(
        "n{n}s{}{}",
        speed.replace('.', "_"),
        if checkpoint.is_some() { "m" } else { "cv" }
    );
    let logs = work.join(&tag);
    std::fs::create_dir_all(&logs)?;
    let prefixes: Vec<String> = (0..n)
        .map(|i| format!("kigan-bench/hosts/{pid}/{tag}/x{i}"))
        .collect();
    let edges = a.edges.clamp(1, n);
    let (fleet_ep, gpu_ep) = (endpoint()?, endpoint()?);
    let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>();
    let with_prefixes = |mut v: Vec<String>| {
        for p in &prefixes {
            v.extend(["--prefix".to_string(), p.clone()]);
        }
        v
    };
    let reports = logs.join("reports");
    let mut fleet_args = with_prefixes(s(&["fleet", "--listen", &fleet_ep, "--rolling-s", "0"]));
    fleet_args.extend(["--reports".to_string(), reports.display().to_string()]);
    if a.lossless {
        fleet_args.push("--lossless".to_string());
    }
    let mut gpu_args = with_prefixes(s(&[
        "gpu",
        "--listen",
        &gpu_ep,
        "--connect",
        &fleet_ep,
        "--device",
        &a.device,
    ]));
    if let Some(c) = checkpoint {
        gpu_args.extend(["--checkpoint".to_string(), c.display().to_string()]);
    }
    if a.lossless {
        gpu_args.extend(s(&["--lossless", "--serve-stale"]));
    }
    let domain = |what: &str| format!("kb{pid}{tag}{what}").replace('_', "");
    let mut fleet = start(kigan, &logs, "fleet", &domain("f"), &fleet_args)?;
    let mut gpu = start(kigan, &logs, "gpu", &domain("g"), &gpu_args)?;
    let mut edge_procs = Vec::new();
    for j in 0..edges {
        let mut args = s(&[
            "edge",
            "--listen",
            &endpoint()?,
            "--connect",
            &fleet_ep,
            "--connect",
            &gpu_ep,
            "--speed",
            speed,
        ]);
        if a.lossless {
            args.extend(s(&["--lossless", "--credits", &a.credits.to_string()]));
        }
        for i in (j..n).step_by(edges) {
            args.extend([
                "--intersection".to_string(),
                format!("{}={}", prefixes[i], recs[i].display()),
            ]);
        }
        edge_procs.push(start(
            kigan,
            &logs,
            &format!("edge-{j}"),
            &domain(&format!("e{j}")),
            &args,
        )?);
    }
    let t0 = Instant::now();
    let factor: f64 = speed.parse().unwrap_or(1.0);
    let deadline = t0 + Duration::from_secs_f64(a.minutes * 60.0 / factor.max(0.1) + 180.0);
    for e in &mut edge_procs {
        wait(e, deadline, &logs)?;
    }
    wait(&mut fleet, deadline, &logs)?;
    wait(&mut gpu, deadline, &logs)?;
    let wall = t0.elapsed();

    let fleet_summary = summary(&logs, "fleet")?;
    let mut row = Row {
        intersections: n,
        edges,
        speed: speed.to_string(),
        delivery: if a.lossless { "lossless" } else { "live" },
        device: a.device.clone(),
        model: checkpoint.map_or("cv".into(), |c| c.display().to_string()),
        wall_s: wall.as_secs_f64(),
        windows: 0,
        forwarded: 0,
        fallbacks: 0,
        infer_received: 0,
        batches: 0,
        mean_batch: 0.0,
        largest_batch: 0,
        superseded: 0,
        forecasts_per_s: 0.0,
        window_hop_p50: 0.0,
        window_hop_p99: 0.0,
        e2e_p50: 0.0,
        e2e_p99: 0.0,
        ade: None,
        dropped: 0,
    };
    let mut ades = Vec::new();
    let mut infer_wall_s: f64 = 0.0;
    for p in &prefixes {
        let name = format!("metrics-{}", file_name_of(p));
        let r: MetricsReport =
            serde_json::from_value(fleet_summary["stages"][&name]["output"].clone())
                .with_context(|| format!("{name}'s report in {}", logs.display()))?;
        ensure!(
            r.complete,
            "{p}: the run did not complete ({})",
            logs.display()
        );
        row.windows += r.windows.unwrap_or(0);
        row.dropped += r.dropped.total;
        ades.extend(r.ade);
        let infer = r
            .stages
            .get("infer")
            .and_then(|s| s.account.as_ref())
            .with_context(|| format!("{p}: no infer report"))?;
        row.infer_received += infer.received;
        row.superseded += infer.superseded;
        // Batches and the largest batch are the stage's, over every intersection.
        row.batches = infer.groups;
        row.largest_batch = infer.extra;
        infer_wall_s = infer_wall_s.max(infer.wall_s);
        row.forecasts_per_s += infer.published as f64;
        let hop = r.latency_ms.stages.get("assemble_to_infer");
        row.window_hop_p50 = row.window_hop_p50.max(hop.map_or(0.0, |h| h.p50));
        row.window_hop_p99 = row.window_hop_p99.max(hop.map_or(0.0, |h| h.p99));
        row.e2e_p50 = row.e2e_p50.max(r.latency_ms.p50);
        row.e2e_p99 = row.e2e_p99.max(r.latency_ms.p99);
    }
    if infer_wall_s > 0.0 {
        row.forecasts_per_s /= infer_wall_s;
    }
    row.mean_batch =
        row.infer_received.saturating_sub(row.superseded) as f64 / row.batches.max(1) as f64;
    row.ade = (!ades.is_empty()).then(|| ades.iter().sum::<f64>() / ades.len() as f64);
    for j in 0..edges {
        let e = summary(&logs, &format!("edge-{j}"))?;
        for (name, st) in e["stages"].as_object().into_iter().flatten() {
            if name.starts_with("guard-") {
                row.forwarded += st["output"]["forwarded"].as_u64().unwrap_or(0);
                row.fallbacks += st["output"]["fallbacks"].as_u64().unwrap_or(0);
            }
        }
    }
    Ok(row)
}

/// Runs the bench for each number of intersections and speed.
pub fn run(a: &FleetArgs, kigan: &Path, work: &Path) -> Result<()> {
    let mut rows = Vec::new();
    for &n in &a.intersections {
        ensure!(n > 0, "--intersections: at least 1");
        for speed in &a.speed {
            // The baseline first: the same fleet with constant velocity on the GPU host
            // (the transport and the batching without the model's cost).
            let models = std::iter::once(None).chain(a.checkpoint.as_deref().map(Some));
            for m in models {
                let r = one(a, kigan, work, n, speed, m)
                    .with_context(|| format!("{n} intersections at speed {speed}"))?;
                eprintln!(
                    "kigan-bench fleet: {n} intersections at {speed}× ({}): {} windows, mean batch {:.2}, {} CV fallbacks",
                    r.model, r.windows, r.mean_batch, r.fallbacks
                );
                rows.push(r);
            }
        }
    }
    write(a, &rows)
}

fn write(a: &FleetArgs, rows: &[Row]) -> Result<()> {
    std::fs::create_dir_all(&a.out)?;
    let machine = format!("{} × {}", machine::cores(), machine::cpu_model());
    let json = serde_json::json!({
        "command": command_line(),
        "machine": machine,
        "rows": rows,
    });
    std::fs::write(
        a.out.join("fleet-hosts.json"),
        serde_json::to_vec_pretty(&json)?,
    )?;
    let mut md = String::new();
    writeln!(
        md,
        "# kigan-bench fleet --intersections: one GPU host for N intersections\n"
    )?;
    writeln!(md, "Command: `{}`  ", command_line())?;
    writeln!(md, "Machine: {machine}  ")?;
    writeln!(
        md,
        "Each row is a simulated fleet of `kigan host` processes on this machine, each host an iceoryx2 \
         domain, tunnels over Zenoh on 127.0.0.1, once with constant velocity on the GPU host (`cv`, the baseline: \
         transport and batching alone) and once with the checkpoint: the intersections spread over the edge hosts (replay, \
         assemble, guard each), one GPU host (one infer for all), one fleet host (metrics for each). {} \
         delivery, {:.1}-minute recordings (seed 100 + i). `windows` are all intersections' windows, \
         answered by the model (`forwarded`) or by the guards' CV; `superseded`: windows infer passed over \
         for a newer one of the same recording; `mean batch`: windows forecast per forward. Latencies \
         (ms): the worst intersection's.\n",
        if a.lossless {
            format!(
                "Lossless (each edge's assemble at most {} windows ahead of the fleet host's acknowledgements)",
                a.credits
            )
        } else {
            "Live".to_string()
        },
        a.minutes
    )?;
    writeln!(
        md,
        "| intersections | edges | speed | delivery | device | model | windows | forwarded | CV fallbacks | superseded | batches | mean batch | largest | forecasts/s | window hop p50 / p99 | e2e p50 / p99 | minADE | dropped | wall s |"
    )?;
    writeln!(
        md,
        "| ---: | ---: | --- | --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- | --- | ---: | ---: | ---: |"
    )?;
    for r in rows {
        writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {:.2} | {} | {:.1} | {:.1} / {:.1} | {:.1} / {:.1} | {} | {} | {:.1} |",
            r.intersections,
            r.edges,
            r.speed,
            r.delivery,
            r.device,
            r.model,
            r.windows,
            r.forwarded,
            r.fallbacks,
            r.superseded,
            r.batches,
            r.mean_batch,
            r.largest_batch,
            r.forecasts_per_s,
            r.window_hop_p50,
            r.window_hop_p99,
            r.e2e_p50,
            r.e2e_p99,
            r.ade.map_or("–".into(), |x| format!("{x:.4}")),
            r.dropped,
            r.wall_s
        )?;
    }
    std::fs::write(a.out.join("fleet-hosts.md"), md)?;
    println!("wrote {}", a.out.join("fleet-hosts.md").display());
    Ok(())
}
