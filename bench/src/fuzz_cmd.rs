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
    /// Cases per target.
    #[arg(long, default_value_t = 10_000)]
    cases: usize,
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
    let cfg = FuzzConfig {
        cases: a.cases,
        seed: a.seed,
        data,
        models,
        hang: Duration::from_secs_f64(a.hang_s),
    };
    let targets = if a.target.is_empty() {
        Target::ALL.to_vec()
    } else {
        a.target.clone()
    };
    let mut reports = Vec::new();
    for t in targets {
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
    let json = out.join("fuzz.json");
    std::fs::write(&json, serde_json::to_string_pretty(&reports)? + "\n")
        .with_context(|| format!("cannot write {}", json.display()))?;
    let md = out.join("fuzz.md");
    std::fs::write(&md, fuzz::markdown(&reports, &command))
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
