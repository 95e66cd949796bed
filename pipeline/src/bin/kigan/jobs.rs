//! Offline jobs of the `kigan` command: evaluation (and, as they land, the generator
//! and the plot). Kept apart from the pipeline stages' argument structs.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::bail;
use clap::Args;

use kigan_common::eval::EvalReport;
use kigan_pipeline::evaluate::{EvalData, Subject, run_eval};

/// `kigan eval`.
#[derive(Args, Debug)]
pub struct EvalArgs {
    /// A checkpoint folder or checkpoint directory (its `best`, else `latest`); repeat
    /// to compare variants (Table 3 ablations, Table 4 poolings).
    #[arg(long = "checkpoint")]
    pub checkpoints: Vec<PathBuf>,
    /// Baselines to score: cv, ca (repeatable).
    #[arg(long = "baseline", value_parser = ["cv", "ca"])]
    pub baselines: Vec<String>,
    /// Recordings: SinD folders or ETH/UCY files/folders (windows are pooled).
    #[arg(long = "data", num_args = 1..)]
    pub data: Vec<PathBuf>,
    /// ETH/UCY leave-one-out scene to evaluate on (its held-out files).
    #[arg(long)]
    pub eth_scene: Option<String>,
    /// ETH/UCY root (default $KIGAN_DATA/eth_ucy).
    #[arg(long)]
    pub eth_root: Option<PathBuf>,
    #[arg(long, default_value_t = 20)]
    pub k: usize,
    /// Observed frames (default 12 SinD, 8 ETH/UCY).
    #[arg(long)]
    pub obs: Option<usize>,
    #[arg(long)]
    pub pred: Option<usize>,
    /// Window stride: 1 = every frame at which an agent has obs + pred frames.
    #[arg(long, default_value_t = 1)]
    pub stride: u32,
    /// Scenes per forward pass.
    #[arg(long, default_value_t = 64)]
    pub batch: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// JSON on stdout (one object per subject; a single object for one subject).
    #[arg(long)]
    pub json: bool,
    /// Also print the per-class and per-phase breakdown.
    #[arg(long)]
    pub breakdown: bool,
}

pub fn eval(a: EvalArgs) -> anyhow::Result<ExitCode> {
    let data = match &a.eth_scene {
        Some(scene) => {
            let root = match &a.eth_root {
                Some(r) => r.clone(),
                None => match kigan_common::dataset::data_root() {
                    Some(d) => d.join("eth_ucy"),
                    None => bail!("kigan eval: --eth-scene needs --eth-root or KIGAN_DATA"),
                },
            };
            EvalData::EthScene {
                root,
                scene: scene.clone(),
            }
        }
        None if a.data.is_empty() => bail!("kigan eval: give --data PATH… or --eth-scene SCENE"),
        None => EvalData::Paths(a.data.clone()),
    };
    let (obs_d, pred_d) = if a.eth_scene.is_some() || is_eth(&a.data) {
        (8, 12)
    } else {
        (12, 12)
    };
    let mut subjects: Vec<Subject> = a.baselines.iter().cloned().map(Subject::Baseline).collect();
    subjects.extend(a.checkpoints.iter().cloned().map(Subject::Checkpoint));
    if subjects.is_empty() {
        bail!("kigan eval: give --checkpoint DIR and/or --baseline cv|ca");
    }
    let reports = run_eval(
        &subjects,
        &data,
        a.obs.unwrap_or(obs_d),
        a.pred.unwrap_or(pred_d),
        a.stride,
        a.k,
        a.batch,
        a.seed,
    )?;
    if a.json {
        if reports.len() == 1 {
            println!("{}", serde_json::to_string_pretty(&reports[0])?);
        } else {
            println!("{}", serde_json::to_string_pretty(&reports)?);
        }
    } else {
        print!("{}", EvalReport::markdown_table(&reports));
        if a.breakdown {
            for r in &reports {
                println!();
                print!("{}", r.breakdown_markdown());
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn is_eth(paths: &[PathBuf]) -> bool {
    !paths.is_empty()
        && paths.iter().all(|p| {
            p.extension().is_some_and(|e| e == "txt")
                || (p.is_dir()
                    && !p.join("recording_metas.csv").exists()
                    && std::fs::read_dir(p)
                        .map(|rd| {
                            rd.flatten()
                                .any(|e| e.path().extension().is_some_and(|x| x == "txt"))
                        })
                        .unwrap_or(false))
        })
}
