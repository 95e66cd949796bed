//! The trainer's command line, shared by the standalone `kigan-train` binary and the
//! `kigan train` subcommand (which `kigan run --train` starts as its own process, so
//! that the main job needs one binary only).

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Context;
use clap::ValueEnum;

use crate::data::DataSpec;
use crate::gan::TrainConfig;
use crate::{RunOptions, run};
use kigan_common::model::{KiGanConfig, Pooling};

#[derive(Copy, Clone, Debug, ValueEnum)]
enum Device {
    Cpu,
    Cuda,
}

#[derive(Copy, Clone, Debug, ValueEnum)]
enum PoolingArg {
    Vap,
    Sgan,
    Slstm,
    None,
}

/// Train KI-GAN and write checkpoints.
#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// Training data: SinD recording folders or ETH/UCY files/folders.
    #[arg(long = "data", num_args = 1.., required_unless_present = "eth_scene")]
    data: Vec<PathBuf>,
    /// Validation recordings (split by recording). Without: the last --val-fraction
    /// of every training recording's frames.
    #[arg(long = "val", num_args = 1..)]
    val: Vec<PathBuf>,
    #[arg(long, default_value_t = 0.2)]
    val_fraction: f64,
    /// ETH/UCY leave-one-out: the held-out scene (eth, hotel, univ, zara1, zara2).
    #[arg(long)]
    eth_scene: Option<String>,
    /// ETH/UCY root holding train/ and val/ (default: $KIGAN_DATA/eth_ucy).
    #[arg(long)]
    eth_root: Option<PathBuf>,
    /// Observed frames (12 SinD, 8 ETH/UCY).
    #[arg(long)]
    obs: Option<usize>,
    /// Predicted frames (12 or 18 SinD, 12 ETH/UCY).
    #[arg(long)]
    pred: Option<usize>,
    /// Window stride of the training windows.
    #[arg(long, default_value_t = 1)]
    stride: u32,
    /// Model configuration (TOML with KiGanConfig fields); defaults are the paper's.
    #[arg(long)]
    config: Option<PathBuf>,
    /// The small test configuration instead of the paper's sizes.
    #[arg(long)]
    small: bool,
    #[arg(long, value_enum)]
    pooling: Option<PoolingArg>,
    /// Table 3 ablations.
    #[arg(long)]
    no_traffic: bool,
    #[arg(long)]
    no_motion: bool,
    #[arg(long)]
    no_physical: bool,
    /// Pool at every decoder step (the public code's default) instead of once.
    #[arg(long)]
    pool_every_step: bool,
    /// Checkpoint directory.
    #[arg(long)]
    out: PathBuf,
    #[arg(long)]
    resume: bool,
    #[arg(long, default_value_t = 50)]
    epochs: usize,
    /// Scenes per batch.
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// Samples in the variety loss.
    #[arg(long = "k", default_value_t = 20)]
    k_train: usize,
    #[arg(long, default_value_t = 1e-3)]
    lr_g: f64,
    #[arg(long, default_value_t = 5e-4)]
    lr_d: f64,
    #[arg(long, default_value_t = 1)]
    d_steps: usize,
    #[arg(long, default_value_t = 1)]
    g_steps: usize,
    /// Gradient-norm clipping (0 = off).
    #[arg(long, default_value_t = 1.5)]
    clip: f32,
    #[arg(long, default_value_t = 42)]
    seed: u64,
    /// Stop after this many steps (0 = run all epochs).
    #[arg(long, default_value_t = 0)]
    max_steps: u64,
    /// Also checkpoint every N steps.
    #[arg(long, default_value_t = 0)]
    checkpoint_every: u64,
    /// Checkpoints kept.
    #[arg(long, default_value_t = 5)]
    keep: usize,
    /// Checkpoint and validate every N epochs.
    #[arg(long, default_value_t = 1)]
    epochs_per_checkpoint: usize,
    /// Validation windows scored per checkpoint (0 = all).
    #[arg(long, default_value_t = 512)]
    val_windows: usize,
    #[arg(long, value_enum, default_value_t = Device::Cpu)]
    device: Device,
    /// Print the run summary as JSON on stdout.
    #[arg(long)]
    json: bool,
    #[arg(long)]
    no_progress: bool,
    /// After every checkpoint, notify the iceoryx2 event `<PREFIX>/model` so that a
    /// running `kigan infer --checkpoint` under that prefix loads it at once.
    #[arg(long, value_name = "PREFIX")]
    announce: Option<String>,
}

fn model_config(a: &TrainArgs) -> anyhow::Result<KiGanConfig> {
    let mut c = match &a.config {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            let v: toml::Value =
                toml::from_str(&text).with_context(|| format!("parsing {}", p.display()))?;
            KiGanConfig::from_value_with_defaults(
                serde_json::to_value(v).with_context(|| format!("reading {}", p.display()))?,
            )
            .with_context(|| format!("{}: not a KI-GAN model configuration", p.display()))?
        }
        None if a.small => KiGanConfig::small(),
        None => KiGanConfig::new(),
    };
    if let Some(p) = a.pooling {
        c.pooling = match p {
            PoolingArg::Vap => Pooling::Vap,
            PoolingArg::Sgan => Pooling::SocialGan,
            PoolingArg::Slstm => Pooling::SocialLstm,
            PoolingArg::None => Pooling::None,
        };
    }
    if a.no_traffic {
        c.use_traffic = false;
    }
    if a.no_motion {
        c.use_motion = false;
    }
    if a.no_physical {
        c.use_physical = false;
    }
    if a.pool_every_step {
        c.pool_every_step = true;
    }
    Ok(c)
}

/// Runs a training job; exit code 130 when interrupted (after the final checkpoint).
pub fn train_main(a: TrainArgs) -> anyhow::Result<ExitCode> {
    let eth = match &a.eth_scene {
        Some(scene) => {
            let root = match &a.eth_root {
                Some(r) => r.clone(),
                None => kigan_common::dataset::data_root()
                    .map(|d| d.join("eth_ucy"))
                    .context("--eth-scene needs --eth-root or KIGAN_DATA")?,
            };
            Some((root, scene.clone()))
        }
        None => None,
    };
    let (obs_d, pred_d) = if eth.is_some() { (8, 12) } else { (12, 12) };
    let opts = RunOptions {
        data: DataSpec {
            train: a.data.clone(),
            val: a.val.clone(),
            eth,
            obs_len: a.obs.unwrap_or(obs_d),
            pred_len: a.pred.unwrap_or(pred_d),
            stride: a.stride,
            val_fraction: a.val_fraction,
        },
        model: model_config(&a)?,
        train: TrainConfig {
            epochs: a.epochs,
            batch: a.batch,
            k_train: a.k_train,
            lr_g: a.lr_g,
            lr_d: a.lr_d,
            d_steps: a.d_steps,
            g_steps: a.g_steps,
            clip: a.clip,
            seed: a.seed,
            val_windows: a.val_windows,
            checkpoint_every: a.checkpoint_every,
            keep: a.keep,
            epochs_per_checkpoint: a.epochs_per_checkpoint,
            ..TrainConfig::default()
        },
        out: a.out.clone(),
        resume: a.resume,
        max_steps: a.max_steps,
        progress: !a.no_progress && !a.json,
    };
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        // A Ctrl-C in a terminal reaches the whole process group, and `kigan run` (or
        // `timeout`) forwards it too: one keypress can arrive twice within
        // microseconds. Only a second signal at least a second after the first aborts.
        let first = std::sync::OnceLock::<std::time::Instant>::new();
        ctrlc::set_handler(move || {
            if stop.swap(true, Ordering::SeqCst) {
                if first
                    .get()
                    .is_some_and(|t| t.elapsed() >= std::time::Duration::from_secs(1))
                {
                    std::process::exit(130);
                }
                return;
            }
            let _ = first.set(std::time::Instant::now());
            eprintln!(
                "kigan-train: interrupted, writing a final checkpoint (Ctrl-C again to abort)"
            );
        })
        .context("kigan-train: installing the Ctrl-C handler")?;
    }
    let announcer = match &a.announce {
        Some(prefix) => Some(
            kigan_common::announce::Announcer::open(prefix).context("kigan-train: --announce")?,
        ),
        None => None,
    };
    let mut announce = |v: u64, p: &std::path::Path| {
        eprintln!("kigan-train: checkpoint v{v} at {}", p.display());
        if let Some(an) = &announcer {
            match an.announce() {
                Ok(n) => tracing::debug!(
                    version = v,
                    listeners = n,
                    service = an.service(),
                    "announced"
                ),
                Err(e) => {
                    tracing::warn!(error = %e, "kigan-train: announcing checkpoint v{v} failed")
                }
            }
        }
    };
    let summary = match a.device {
        Device::Cpu => run::<crate::CpuBackend>(&opts, Default::default(), stop, &mut announce)?,
        Device::Cuda => {
            #[cfg(feature = "cuda")]
            {
                run::<crate::CudaBackend>(&opts, Default::default(), stop, &mut announce)?
            }
            #[cfg(not(feature = "cuda"))]
            anyhow::bail!("kigan-train: --device cuda needs a build with --features cuda")
        }
    };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        eprintln!(
            "kigan-train: {} steps, {} epochs, {:.0} samples/s, val minADE {:?} minFDE {:?}, checkpoints {:?}",
            summary.steps,
            summary.epochs,
            summary.samples_per_s,
            summary.val_ade,
            summary.val_fde,
            summary.checkpoints
        );
    }
    Ok(if summary.interrupted {
        ExitCode::from(130)
    } else {
        ExitCode::SUCCESS
    })
}
