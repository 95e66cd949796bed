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
use crate::gan::{Augment, ClipMode, DiscInput, TrainConfig};
use crate::{OnWriteError, RunOptions, run};
use kigan_model::store::Selection;
use kigan_model::{KiGanConfig, LossSpace, NoiseMix, Pooling, VarietyReduction};

/// The process's command line with the program reduced to its file name (recorded in
/// checkpoint metas, so that a shipped model says how it was trained).
fn command_line() -> String {
    let mut args = std::env::args();
    let prog = args
        .next()
        .map(|p| {
            std::path::Path::new(&p)
                .file_name()
                .map(|n| n.to_string_lossy().to_string())
                .unwrap_or(p)
        })
        .unwrap_or_default();
    std::iter::once(prog)
        .chain(args)
        .collect::<Vec<_>>()
        .join(" ")
}

#[derive(Copy, Clone, Debug, ValueEnum)]
enum Device {
    Cpu,
    Cuda,
}

#[derive(Copy, Clone, Debug, ValueEnum)]
enum VarietyArg {
    Agent,
    Scene,
}

#[derive(Copy, Clone, Debug, ValueEnum)]
enum SelectArg {
    Agent,
    Scene,
    Sum,
}

#[derive(Copy, Clone, Debug, ValueEnum)]
enum SpaceArg {
    Position,
    Displacement,
}

#[derive(Copy, Clone, Debug, ValueEnum)]
enum ClipArg {
    Global,
    PerTensor,
}

#[derive(Copy, Clone, Debug, ValueEnum)]
enum DiscArg {
    Scaled,
    Raw,
}

#[derive(Copy, Clone, Debug, ValueEnum)]
enum AugmentArg {
    None,
    Rotate,
    RotateScale,
}

#[derive(Copy, Clone, Debug, ValueEnum)]
enum PoolingArg {
    Vap,
    Sgan,
    Slstm,
    None,
}

#[derive(Copy, Clone, Debug, PartialEq, Eq, ValueEnum)]
enum DecoderArg {
    /// Each step's displacement (the paper).
    Paper,
    /// A correction to constant velocity.
    CvResidual,
}

#[derive(Copy, Clone, Debug, PartialEq, Eq, ValueEnum)]
enum NoiseMixArg {
    /// One noise vector per sample and agent.
    Agent,
    /// One noise vector per sample and scene, shared by its agents (Social-GAN's
    /// "global" noise).
    Scene,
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
    /// What the decoder outputs: each step's displacement (the paper) or a correction
    /// to constant velocity (`KiGanConfig::cv_residual`). Default: a correction, unless
    /// --config sets `cv_residual` (chosen by an A/B, `bench/results/training.md`).
    #[arg(long, value_enum)]
    decoder: Option<DecoderArg>,
    /// Observed displacements the correcting decoder's constant velocity averages
    /// (`KiGanConfig::cv_anchor`; 1 = the last one). Default: the configuration's.
    #[arg(long, value_name = "FRAMES")]
    cv_anchor: Option<usize>,
    /// The last of the K samples is constant velocity (`KiGanConfig::cv_sample`), in
    /// training (the variety loss's minimum takes it in) and as served.
    #[arg(long)]
    cv_sample: bool,
    /// Who shares a noise vector (`KiGanConfig::noise_mix`). Default: per scene, unless
    /// --config sets `noise_mix` (chosen by an A/B, `bench/results/training.md`).
    #[arg(long, value_enum)]
    noise_mix: Option<NoiseMixArg>,
    /// Checkpoint directory.
    #[arg(long)]
    out: PathBuf,
    #[arg(long)]
    resume: bool,
    /// Start from the weights of this checkpoint folder (fine-tuning, fresh optimizers;
    /// its model configuration is used, with the data's horizon: a 12/12 model may start
    /// a 12/18 training). Ignored with --resume when OUT has a checkpoint.
    #[arg(long, value_name = "CKPT")]
    init_from: Option<PathBuf>,
    /// Stop after this many minutes of training (0 = no limit), with a final checkpoint.
    #[arg(long, default_value_t = 0.0)]
    max_minutes: f64,
    /// A checkpoint that cannot be written (full or read-only folder): stop with the
    /// error, or skip it, log and count it, train on and try again at the next
    /// (`kigan run --train` asks for skip). Nothing written before is touched either way.
    #[arg(long, value_enum, default_value_t = OnWriteError::Stop)]
    on_write_error: OnWriteError,
    /// Best-of-K minimum of the variety loss: per scene (Social-GAN; the default, by
    /// A/B) or per agent.
    #[arg(long, value_enum, default_value_t = VarietyArg::Scene)]
    variety: VarietyArg,
    /// Variety loss on positions or displacements (Social-GAN).
    #[arg(long, value_enum, default_value_t = SpaceArg::Position)]
    loss_space: SpaceArg,
    /// Gradient clipping by the global norm of each network or per tensor.
    #[arg(long, value_enum, default_value_t = ClipArg::Global)]
    clip_mode: ClipArg,
    /// Training-scene augmentation (rotate: each scene by a random angle; rotate-scale:
    /// also zoomed by a random factor in [0.8, 1.25]).
    #[arg(long, value_enum, default_value_t = AugmentArg::None)]
    augment: AugmentArg,
    /// The share (0–1) of standing agents (within 0.3 m over the whole window) made
    /// exactly still in training batches, as tracks without tracking jitter are (0: off).
    #[arg(long, default_value_t = 0.0)]
    still_share: f64,
    /// Validate at each of these turns of every window (degrees, comma-separated) and
    /// rank checkpoints by the mean, e.g. 0,15,30,45 for a model meant for any site.
    #[arg(
        long,
        value_delimiter = ',',
        value_name = "DEG,…",
        allow_negative_numbers = true
    )]
    val_rotate: Vec<f32>,
    /// The discriminator's input: displacements and their changes scaled by the
    /// data's means, or raw displacements in metres.
    #[arg(long, value_enum, default_value_t = DiscArg::Scaled)]
    disc_input: DiscArg,
    /// Weight of the adversarial term in the generator loss.
    #[arg(long, default_value_t = 1.0)]
    adv_weight: f32,
    /// Weight of every sample's L2 error (averaged over K) beside the variety loss of
    /// the best one: narrows the spread of the samples (0 = off).
    #[arg(long, default_value_t = 0.0)]
    mean_weight: f32,
    /// Halve the learning rates after N validations without a new best (0 = off).
    #[arg(long, default_value_t = 0)]
    lr_patience: usize,
    /// Halve the learning rates every N steps, smoothly: lr · 0.5^(step / N) (0 = off).
    #[arg(long, default_value_t = 0)]
    lr_half_life: u64,
    /// Stop after N validations without a new best (0 = off).
    #[arg(long, default_value_t = 0)]
    early_stop: usize,
    /// The validation score that picks the `best` checkpoint and drives --lr-patience
    /// and --early-stop: minADE per agent, per scene, or their sum (the default, by
    /// measurement on ETH/UCY, `bench/results/training.md`).
    #[arg(long, value_enum, default_value_t = SelectArg::Sum)]
    select: SelectArg,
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
    /// Validate the --checkpoint-every checkpoints too (each then carries a score).
    #[arg(long)]
    validate_checkpoints: bool,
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
    let (mut residual_set, mut mix_set) = (false, false);
    let mut c = match &a.config {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            let v: toml::Value =
                toml::from_str(&text).with_context(|| format!("parsing {}", p.display()))?;
            residual_set = v.get("cv_residual").is_some();
            mix_set = v.get("noise_mix").is_some();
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
    match a.noise_mix {
        Some(NoiseMixArg::Agent) => c.noise_mix = NoiseMix::Agent,
        Some(NoiseMixArg::Scene) => c.noise_mix = NoiseMix::Scene,
        None if mix_set => {}
        None => c.noise_mix = NoiseMix::Scene,
    }
    match a.decoder {
        Some(d) => c.cv_residual = d == DecoderArg::CvResidual,
        None if residual_set => {}
        None => c.cv_residual = true,
    }
    if let Some(n) = a.cv_anchor {
        c.cv_anchor = n;
    }
    if a.cv_sample {
        c.cv_sample = true;
    }
    Ok(c)
}

/// Runs a training job; exit code 130 when interrupted (after the final checkpoint).
pub fn train_main(a: TrainArgs) -> anyhow::Result<ExitCode> {
    if let Some(bad) = a.val_rotate.iter().find(|d| !d.is_finite()) {
        anyhow::bail!("--val-rotate: {bad} is not an angle in degrees");
    }
    let eth = match &a.eth_scene {
        Some(scene) => {
            let root = match &a.eth_root {
                Some(r) => r.clone(),
                None => kigan_data::dataset::data_root()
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
            adv_weight: a.adv_weight,
            mean_weight: a.mean_weight,
            variety: match a.variety {
                VarietyArg::Agent => VarietyReduction::Agent,
                VarietyArg::Scene => VarietyReduction::Scene,
            },
            loss_space: match a.loss_space {
                SpaceArg::Position => LossSpace::Position,
                SpaceArg::Displacement => LossSpace::Displacement,
            },
            clip_mode: match a.clip_mode {
                ClipArg::Global => ClipMode::Global,
                ClipArg::PerTensor => ClipMode::PerTensor,
            },
            augment: match a.augment {
                AugmentArg::None => Augment::None,
                AugmentArg::Rotate => Augment::Rotate,
                AugmentArg::RotateScale => Augment::RotateScale,
            },
            still_share: a.still_share,
            val_rotate: a.val_rotate.clone(),
            disc_input: match a.disc_input {
                DiscArg::Scaled => DiscInput::Scaled,
                DiscArg::Raw => DiscInput::Raw,
            },
            validate_step_checkpoints: a.validate_checkpoints,
            lr_patience: a.lr_patience,
            lr_half_life: a.lr_half_life,
            early_stop: a.early_stop,
            select: match a.select {
                SelectArg::Agent => Selection::Agent,
                SelectArg::Scene => Selection::Scene,
                SelectArg::Sum => Selection::Sum,
            },
            ..TrainConfig::default()
        },
        out: a.out.clone(),
        resume: a.resume,
        init_from: a.init_from.clone(),
        max_steps: a.max_steps,
        max_seconds: a.max_minutes * 60.0,
        on_write_error: a.on_write_error,
        progress: !a.no_progress && !a.json,
        command: Some(command_line()),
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
        Some(prefix) => {
            Some(kigan_wire::announce::Announcer::open(prefix).context("kigan-train: --announce")?)
        }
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
        use std::io::Write;
        let text = serde_json::to_string_pretty(&summary)?;
        match writeln!(std::io::stdout().lock(), "{text}") {
            // The reader has gone (`kigan-train --json | head`): the checkpoints are
            // written, nothing is wrong; end quietly as the Unix tools do.
            Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => {}
            r => r?,
        }
    } else {
        eprintln!(
            "kigan-train: {} steps, {} epochs in {:.0} s, {:.0} samples/s, D {:.3} (acc real {:.2}, fake {:.2}), val minADE / minFDE per agent {:?} / {:?}, per scene {:?} / {:?}, best minADE {:?} (score {:?}), checkpoints {:?}",
            summary.steps,
            summary.epochs,
            summary.wall_s,
            summary.samples_per_s,
            summary.last.d,
            summary.last.d_acc_real,
            summary.last.d_acc_fake,
            summary.val.map(|v| v.ade),
            summary.val.map(|v| v.fde),
            summary.val.map(|v| v.scene_ade),
            summary.val.map(|v| v.scene_fde),
            summary.best_val_ade,
            summary.best_score,
            summary.checkpoints
        );
    }
    Ok(if summary.interrupted {
        ExitCode::from(130)
    } else {
        ExitCode::SUCCESS
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        train: TrainArgs,
    }

    fn config(args: &[&str]) -> KiGanConfig {
        let cli = Cli::try_parse_from(
            ["kigan-train", "--out", "x", "--data", "d"]
                .iter()
                .chain(args),
        )
        .expect("valid arguments");
        model_config(&cli.train).expect("valid configuration")
    }

    /// The decoder corrects constant velocity unless told otherwise, by the flag or by
    /// a configuration file that names `cv_residual`.
    #[test]
    fn decoder_default_is_the_cv_residual() {
        assert!(config(&[]).cv_residual);
        assert!(config(&["--small"]).cv_residual);
        assert!(!config(&["--decoder", "paper"]).cv_residual);
        let dir = tempfile::tempdir().unwrap();
        let (named, silent) = (
            dir.path().join("named.toml"),
            dir.path().join("silent.toml"),
        );
        std::fs::write(&named, "cv_residual = false\nembedding_dim = 8\n").unwrap();
        std::fs::write(&silent, "embedding_dim = 8\n").unwrap();
        let named = named.to_str().unwrap();
        let silent = silent.to_str().unwrap();
        let c = config(&["--config", named]);
        assert!(!c.cv_residual && c.embedding_dim == 8);
        assert!(config(&["--config", silent]).cv_residual);
        assert!(config(&["--config", named, "--decoder", "cv-residual"]).cv_residual);
    }

    /// The anchor is the last displacement unless the flag says how many to average.
    #[test]
    fn cv_anchor_is_the_last_displacement_unless_set() {
        assert_eq!(config(&[]).cv_anchor, 1);
        assert_eq!(config(&["--cv-anchor", "4"]).cv_anchor, 4);
    }

    /// Noise per scene unless the flag or a configuration file that names `noise_mix`
    /// says otherwise.
    #[test]
    fn noise_mix_default_is_per_scene() {
        assert_eq!(config(&[]).noise_mix, NoiseMix::Scene);
        assert_eq!(config(&["--small"]).noise_mix, NoiseMix::Scene);
        assert_eq!(config(&["--noise-mix", "agent"]).noise_mix, NoiseMix::Agent);
        let dir = tempfile::tempdir().unwrap();
        let (named, silent) = (
            dir.path().join("named.toml"),
            dir.path().join("silent.toml"),
        );
        std::fs::write(&named, "noise_mix = \"Agent\"\n").unwrap();
        std::fs::write(&silent, "embedding_dim = 8\n").unwrap();
        let (named, silent) = (named.to_str().unwrap(), silent.to_str().unwrap());
        assert_eq!(config(&["--config", named]).noise_mix, NoiseMix::Agent);
        assert_eq!(config(&["--config", silent]).noise_mix, NoiseMix::Scene);
        let c = config(&["--config", named, "--noise-mix", "scene"]);
        assert_eq!(c.noise_mix, NoiseMix::Scene);
    }
}
