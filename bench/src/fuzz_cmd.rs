//! `kigan-bench fuzz`: the long fuzz campaign over every target
//! ([`kigan_bench::fuzz`]), written to `bench/results/fuzz.{json,md}`.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Args;

use kigan_bench::fuzz::{self, FuzzConfig, Target};

/// `kigan-bench fuzz`.
#[derive(Debug, Args)]
pub struct FuzzArgs {
    /// Cases per target: N for every target, or TARGET=N entries, comma separated
    /// (`payload=100000,sind=1000`; targets not named get the first plain N, else
    /// 10,000).
    #[arg(long, value_delimiter = ',', default_value = "10000")]
    cases: Vec<String>,
    /// Targets, comma separated (default: all).
    #[arg(long, value_delimiter = ',')]
    target: Vec<Target>,
    /// Seed of the first case (case i uses seed + i).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// The data root (default: $KIGAN_DATA, else ../shared/data).
    #[arg(long)]
    data: Option<PathBuf>,
    /// The shipped models (default: models/ of the workspace).
    #[arg(long)]
    models: Option<PathBuf>,
    /// Seconds after which a case counts as a hang.
    #[arg(long, default_value_t = 20.0)]
    hang_s: f64,
    /// Output folder for fuzz.json and fuzz.md (default: bench/results).
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn run(a: &FuzzArgs) -> Result<()> {
    let data = a
        .data
        .clone()
        .or_else(kigan_data::dataset::data_root)
        .context("no data root: pass --data or set KIGAN_DATA")?;
    let models = a
        .models
        .clone()
        .unwrap_or_else(kigan_pipeline::cache::models_root);
    let mut plain = None;
    let mut named = Vec::new();
    for c in &a.cases {
        match c.split_once('=') {
            Some((t, n)) => {
                let t = <Target as clap::ValueEnum>::from_str(t.trim(), true)
                    .map_err(|e| anyhow::anyhow!("--cases {c}: {e}"))?;
                named.push((
                    t,
                    n.trim()
                        .parse::<usize>()
                        .with_context(|| format!("--cases {c}"))?,
                ));
            }
            None => {
                plain = Some(
                    c.trim()
                        .parse::<usize>()
                        .with_context(|| format!("--cases {c}"))?,
                )
            }
        }
    }
    let cases_of = |t: Target| {
        named
            .iter()
            .find(|(n, _)| *n == t)
            .map(|(_, c)| *c)
            .or(plain)
            .unwrap_or(10_000)
    };
    let mut cfg = FuzzConfig {
        cases: 0,
        seed: a.seed,
        data,
        models,
        hang: Duration::from_secs_f64(a.hang_s),
    };
    let targets = match (a.target.is_empty(), named.is_empty() || plain.is_some()) {
        (false, _) => a.target.clone(),
        (true, true) => Target::ALL.to_vec(),
        // Only TARGET=N entries: those targets.
        (true, false) => named.iter().map(|(t, _)| *t).collect(),
    };
    let mut reports = Vec::new();
    for t in targets {
        cfg.cases = cases_of(t);
        eprintln!("fuzz {t:?}: {} cases …", cfg.cases);
        let r = fuzz::run(t, &cfg)?;
        eprintln!(
            "fuzz {t:?}: {} accepted, {} rejected, {} panics, {} hangs, {:.1} s",
            r.accepted,
            r.rejected,
            r.panics.len(),
            r.hangs.len(),
            r.total_s
        );
        reports.push(r);
    }
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("results"));
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let (cpu, cores) = (
        kigan_bench::machine::cpu_model(),
        kigan_bench::machine::cores(),
    );
    let profile = if cfg!(debug_assertions) {
        "debug assertions on"
    } else {
        "release build, debug assertions off"
    };
    let header = format!("# Fuzz campaign\n\n{cpu}, {cores} cores, {profile}.\n\n");
    let json = out.join("fuzz.json");
    std::fs::write(&json, serde_json::to_string_pretty(&reports)? + "\n")
        .with_context(|| format!("cannot write {}", json.display()))?;
    let md = out.join("fuzz.md");
    std::fs::write(&md, header + &fuzz::markdown(&reports, &command))
        .with_context(|| format!("cannot write {}", md.display()))?;
    print!("{}", fuzz::markdown(&reports, &command));
    let failed: usize = reports.iter().map(|r| r.panics.len() + r.hangs.len()).sum();
    anyhow::ensure!(
        failed == 0,
        "{failed} failing cases (seeds in {})",
        md.display()
    );
    Ok(())
}
