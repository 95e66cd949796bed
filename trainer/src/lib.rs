//! kigan-trainer: the standalone process that trains KI-GAN and writes checkpoints the
//! live inference process hot-reloads. The library holds the data assembly ([`data`]),
//! the checkpoint directory protocol ([`ckpt`]) and the GAN loop ([`gan`]); the
//! `kigan-train` binary is a thin command line over [`run`].

pub mod cli;
pub mod data;
pub mod gan;

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use burn::tensor::backend::AutodiffBackend;
use kigan_data::window::SceneWindow;
use kigan_model::KiGanConfig;

use crate::data::{DataSpec, TrainData};
use crate::gan::{GanTrainer, TrainConfig, TrainError, make_batch};
use kigan_model::store::{
    BEST, CheckpointDir, CheckpointMeta, EpochLog, LATEST, LOSSES_FILE, StepLosses, TrainProgress,
    TrainRound, Validation, read_losses,
};

/// Everything one training run needs.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    pub data: DataSpec,
    pub model: KiGanConfig,
    pub train: TrainConfig,
    /// Checkpoint directory.
    pub out: PathBuf,
    /// Continue from `out/latest` (networks, optimizers, step, epoch, the position
    /// inside the epoch).
    pub resume: bool,
    /// Start from the weights of this checkpoint folder (fine-tuning; fresh optimizers).
    /// Ignored when resuming from an existing `out/latest`.
    pub init_from: Option<PathBuf>,
    /// Stop after this many steps in all (0 = no limit); for tests and demos.
    pub max_steps: u64,
    /// Stop after this many seconds of training in this run (0 = no limit), with a
    /// final checkpoint.
    pub max_seconds: f64,
    /// What a checkpoint that cannot be written (a full or read-only folder) does.
    pub on_write_error: OnWriteError,
    /// Show an indicatif progress bar.
    pub progress: bool,
    /// The command line, recorded in every checkpoint's meta.
    pub command: Option<String>,
}

/// What the trainer does when a checkpoint (or the loss log beside it) cannot be
/// written: the folder is full or has turned read-only. Either way nothing written
/// before is touched ([`CheckpointDir::write`] removes its half-written temporary).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum OnWriteError {
    /// Stop with the error (a job that should not train on unsaved).
    #[default]
    Stop,
    /// Log it, count it and train on: the next checkpoint tries again (a trainer
    /// beside a live pipeline, where a transient disk fault should not end training).
    Skip,
}

/// What a run did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RunSummary {
    pub steps: u64,
    pub epochs: usize,
    pub train_windows: usize,
    pub val_windows: usize,
    pub last: StepLosses,
    /// The last validation (per agent and per scene).
    pub val: Option<Validation>,
    /// The `best` checkpoint's validation minADE per agent, and its score under the
    /// run's [`Selection`](kigan_model::store::Selection).
    pub best_val_ade: Option<f64>,
    pub best_score: Option<f64>,
    /// Agent-windows per second of training (samples/s).
    pub samples_per_s: f64,
    /// Wall-clock seconds of this run.
    pub wall_s: f64,
    pub checkpoints: Vec<u64>,
    /// Checkpoints (and loss-log updates) that could not be written and were skipped
    /// ([`OnWriteError::Skip`]).
    pub write_failures: u64,
    pub interrupted: bool,
    /// Stopped by `early_stop` (no new best validation minADE for that many
    /// validations).
    pub early_stopped: bool,
}

fn write_losses(path: &std::path::Path, logs: &[EpochLog]) -> Result<(), TrainError> {
    let mut text = String::new();
    for l in logs {
        text.push_str(&serde_json::to_string(l).map_err(|e| TrainError::Model(e.to_string()))?);
        text.push('\n');
    }
    let tmp = path.with_extension("jsonl.tmp");
    std::fs::write(&tmp, text)
        .and_then(|_| std::fs::rename(&tmp, path))
        .map_err(|e| TrainError::Model(format!("{}: {e}", path.display())))
}

/// The `losses.jsonl` line of `epoch` (whole, or cut short: `partial`) as the loop
/// stands now.
fn epoch_line<B: AutodiffBackend>(
    t: &GanTrainer<B>,
    epoch: usize,
    mean: StepLosses,
    progress: &TrainProgress,
    val: Option<Validation>,
    partial: bool,
) -> EpochLog {
    EpochLog {
        epoch,
        step: t.step,
        train_s: progress.train_s,
        lr_scale: t.lr_scale,
        mean,
        val_ade: val.map(|v| v.ade),
        val_fde: val.map(|v| v.fde),
        val_scene_ade: val.map(|v| v.scene_ade),
        val_scene_fde: val.map(|v| v.scene_fde),
        partial,
    }
}

/// Called after every checkpoint with its version and path (e.g. to announce it).
pub type OnCheckpoint<'a> = dyn FnMut(u64, &std::path::Path) + 'a;

fn unix_now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

/// Trains until the configured epochs are done, `max_steps` or `max_seconds` is
/// reached, early stopping fires or `stop` is set (Ctrl-C), writing a checkpoint at
/// the end of every `epochs_per_checkpoint` epochs and a final one when stopped
/// mid-epoch. Every checkpoint records the position inside the epoch, so that
/// `--resume` continues exactly where the run stopped.
pub fn run<B: AutodiffBackend>(
    opts: &RunOptions,
    device: B::Device,
    stop: Arc<AtomicBool>,
    on_checkpoint: &mut OnCheckpoint<'_>,
) -> Result<RunSummary, TrainError> {
    // The folder first: a second trainer pointed at it refuses before loading anything.
    let dir = CheckpointDir::open(&opts.out)?;
    let _lock = dir.lock()?;
    let data = TrainData::load(&opts.data).map_err(|e| TrainError::Model(e.to_string()))?;
    tracing::info!(
        train = data.train.len(),
        val = data.val.len(),
        fingerprint = %data.fingerprint,
        "{}",
        data.description
    );
    let mut model_cfg = opts.model.clone();
    model_cfg.obs_len = opts.data.obs_len;
    model_cfg.pred_len = opts.data.pred_len;
    model_cfg.dt = data.dt_s;
    let fresh = |model_cfg: KiGanConfig| -> Result<GanTrainer<B>, TrainError> {
        match &opts.init_from {
            Some(p) => GanTrainer::init_from(
                p,
                opts.train.clone(),
                opts.data.obs_len,
                opts.data.pred_len,
                device.clone(),
            )
            .map(|mut t| {
                // The starting weights keep their configuration; a CV sample asked for
                // on the command line is added to it.
                if model_cfg.cv_sample {
                    t.model_cfg.cv_sample = true;
                    t.generator.cv_sample = true;
                }
                t
            }),
            None => GanTrainer::new(
                model_cfg,
                opts.train.clone(),
                match opts.train.disc_input {
                    gan::DiscInput::Scaled => gan::data_scales(&data.train),
                    gan::DiscInput::Raw => None,
                },
                device.clone(),
            ),
        }
    };
    // The rounds behind the starting weights: kept on resume, inherited on --init-from.
    let inherited = || match &opts.init_from {
        Some(p) => CheckpointDir::meta(p)
            .map(|m| m.rounds())
            .unwrap_or_default(),
        None => Vec::new(),
    };
    let latest = dir.pointer(LATEST)?;
    let (mut t, mut progress, history): (GanTrainer<B>, TrainProgress, Vec<TrainRound>) = match (
        opts.resume,
        latest,
    ) {
        (true, Some((v, path))) => {
            tracing::info!(version = v, path = %path.display(), "resuming");
            let meta = CheckpointDir::meta(&path)?;
            let mut progress = meta.progress;
            // Progress written before the selection existed carries no score; the best
            // checkpoint's meta gives it whenever it holds what the selection ranks by.
            if progress.best_score.is_none() {
                progress.best_score = dir
                    .pointer(BEST)?
                    .and_then(|(_, p)| CheckpointDir::meta(&p).ok())
                    .and_then(|m| m.score(opts.train.select));
            }
            (
                GanTrainer::resume(&path, opts.train.clone(), device.clone())?,
                progress,
                meta.history,
            )
        }
        (true, None) => {
            tracing::warn!(dir = %opts.out.display(), "--resume: no checkpoint yet, starting fresh");
            (fresh(model_cfg)?, TrainProgress::default(), inherited())
        }
        (false, _) => (fresh(model_cfg)?, TrainProgress::default(), inherited()),
    };
    let losses_path = opts.out.join(LOSSES_FILE);
    // The log keeps the epochs the checkpoint we continue from has seen.
    let mut logs: Vec<EpochLog> = if opts.resume {
        read_losses(&losses_path)
            .unwrap_or_default()
            .into_iter()
            .filter(|l| l.epoch <= t.epoch)
            .collect()
    } else {
        Vec::new()
    };
    write_losses(&losses_path, &logs)?;

    let batch = t.cfg.batch.max(1);
    let n = data.train.len();
    let agents: Vec<usize> = data.train.iter().map(|w| w.agents.len()).collect();
    let steps_per_epoch = n.div_ceil(batch) as u64;
    let total = if opts.max_steps > 0 {
        opts.max_steps.min(steps_per_epoch * t.cfg.epochs as u64)
    } else {
        steps_per_epoch * t.cfg.epochs as u64
    };
    let bar = if opts.progress {
        let b = indicatif::ProgressBar::new(total);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{spinner} epoch {prefix} [{bar:30}] {pos}/{len} {per_sec} steps/s eta {eta} {msg}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .progress_chars("=> "),
        );
        b.set_position(t.step.min(total));
        b
    } else {
        indicatif::ProgressBar::hidden()
    };
    let started = Instant::now();
    let train_s0 = progress.train_s;
    let samples0 = progress.samples;
    let mut last = StepLosses::default();
    let mut checkpoints = Vec::new();
    let mut val: Option<Validation> = None;
    let mut interrupted = false;
    let mut early_stopped = false;
    let start_step = t.step;

    let mut save = |t: &mut GanTrainer<B>,
                    last: &StepLosses,
                    val: Option<Validation>,
                    progress: &TrainProgress,
                    checkpoints: &mut Vec<u64>|
     -> Result<(), TrainError> {
        let version = dir.next_version()?;
        let mut progress = progress.clone();
        progress.lr_scale = t.lr_scale;
        let meta = CheckpointMeta {
            version,
            epoch: t.epoch,
            step: t.step,
            loss_g: last.g,
            loss_d: last.d,
            loss_variety: last.variety,
            val_ade: val.map(|v| v.ade),
            val_fde: val.map(|v| v.fde),
            val_scene_ade: val.map(|v| v.scene_ade),
            val_scene_fde: val.map(|v| v.scene_fde),
            data_fingerprint: data.fingerprint.clone(),
            obs_len: t.model_cfg.obs_len,
            pred_len: t.model_cfg.pred_len,
            created_unix_s: unix_now(),
            has_optimizer: true,
            progress,
            command: opts.command.clone(),
            history: history.clone(),
        };
        let path = t.save(&dir, meta)?;
        dir.set_pointer(LATEST, version)?;
        let select = t.cfg.select;
        let best_so_far = dir
            .pointer(BEST)?
            .and_then(|(_, p)| CheckpointDir::meta(&p).ok())
            .and_then(|m| m.score(select))
            .unwrap_or(f64::INFINITY);
        if let Some(a) = val.and_then(|v| select.of(&v))
            && a < best_so_far
        {
            dir.set_pointer(BEST, version)?;
        }
        dir.prune(t.cfg.keep.max(1))?;
        checkpoints.push(version);
        tracing::info!(version, step = t.step, epoch = t.epoch, val_ade = ?val.map(|v| v.ade), val_scene_ade = ?val.map(|v| v.scene_ade), "checkpoint {}", path.display());
        on_checkpoint(version, &path);
        Ok(())
    };
    // A write that fails under `OnWriteError::Skip` is logged and counted; the next
    // checkpoint tries again.
    let mut write_failures = 0u64;
    let on_write_error = opts.on_write_error;
    let skip = |r: Result<(), TrainError>, failures: &mut u64| match (r, on_write_error) {
        (Err(e), OnWriteError::Skip) => {
            *failures += 1;
            tracing::warn!(error = %e, failures = *failures, "checkpoint not written; training goes on and the next checkpoint tries again");
            Ok(())
        }
        (r, _) => r,
    };
    let out_of_time = |started: &Instant| {
        opts.max_seconds > 0.0 && started.elapsed().as_secs_f64() >= opts.max_seconds
    };

    'epochs: while t.epoch < t.cfg.epochs {
        bar.set_prefix(format!("{}/{}", t.epoch + 1, t.cfg.epochs));
        for chunk in t
            .epoch_batches(&agents)
            .iter()
            .skip(progress.batch_in_epoch)
        {
            if stop.load(Ordering::Relaxed) {
                interrupted = true;
                break 'epochs;
            }
            if (opts.max_steps > 0 && t.step >= opts.max_steps) || out_of_time(&started) {
                break 'epochs;
            }
            let ws: Vec<&SceneWindow> = chunk.iter().map(|&i| &data.train[i]).collect();
            t.begin_step();
            let transforms = t.augment(ws.len());
            let still = t.still_agents(&ws);
            let b = make_batch::<B>(
                &ws,
                t.model_cfg.obs_len,
                t.model_cfg.pred_len,
                transforms.as_deref(),
                still.as_deref(),
                &t.device,
            )?;
            last = t.train_step(&b)?;
            progress.epoch_losses.add(&last);
            progress.batch_in_epoch += 1;
            progress.samples += ws.iter().map(|w| w.agents.len() as u64).sum::<u64>();
            progress.train_s = train_s0 + started.elapsed().as_secs_f64();
            bar.inc(1);
            bar.set_message(format!(
                "D {:.3} (acc {:.2}/{:.2}) G {:.3} L2 {:.3}",
                last.d, last.d_acc_real, last.d_acc_fake, last.g, last.variety
            ));
            if t.cfg.checkpoint_every > 0 && t.step.is_multiple_of(t.cfg.checkpoint_every) {
                let v = if t.cfg.validate_step_checkpoints {
                    t.validate(&data.val)
                } else {
                    None
                };
                skip(
                    save(&mut t, &last, v, &progress, &mut checkpoints),
                    &mut write_failures,
                )?;
                val = v;
            }
        }
        t.epoch += 1;
        let mean = progress.epoch_losses.mean();
        progress.batch_in_epoch = 0;
        progress.epoch_losses = Default::default();
        let validate_now =
            t.epoch.is_multiple_of(t.cfg.epochs_per_checkpoint.max(1)) || t.epoch >= t.cfg.epochs;
        val = if validate_now {
            t.validate(&data.val)
        } else {
            None
        };
        tracing::info!(
            epoch = t.epoch,
            d = mean.d,
            d_acc_real = mean.d_acc_real,
            d_acc_fake = mean.d_acc_fake,
            g = mean.g,
            adv = mean.adv,
            variety = mean.variety,
            val_ade = ?val.map(|v| v.ade),
            val_fde = ?val.map(|v| v.fde),
            val_scene_ade = ?val.map(|v| v.scene_ade),
            "epoch"
        );
        logs.push(epoch_line(&t, t.epoch, mean, &progress, val, false));
        skip(write_losses(&losses_path, &logs), &mut write_failures)?;
        if !validate_now {
            continue;
        }
        if let Some(a) = val.and_then(|v| t.cfg.select.of(&v)) {
            if progress.best_score.is_none_or(|b| a < b) {
                progress.best_score = Some(a);
                progress.since_best = 0;
            } else {
                progress.since_best += 1;
                if t.cfg.lr_patience > 0 && progress.since_best.is_multiple_of(t.cfg.lr_patience) {
                    t.lr_scale *= 0.5;
                    tracing::info!(
                        lr_scale = t.lr_scale,
                        "validation plateau: learning rates halved"
                    );
                }
                if t.cfg.early_stop > 0 && progress.since_best >= t.cfg.early_stop {
                    early_stopped = true;
                }
            }
        }
        skip(
            save(&mut t, &last, val, &progress, &mut checkpoints),
            &mut write_failures,
        )?;
        if early_stopped {
            tracing::info!(epoch = t.epoch, select = %t.cfg.select, "early stop: no new best validation score");
            break;
        }
    }
    // A final checkpoint for Ctrl-C and for step- or time-limited runs that stopped
    // mid-epoch.
    let latest_step = dir
        .pointer(LATEST)?
        .and_then(|(_, p)| CheckpointDir::meta(&p).ok())
        .map(|m| m.step);
    if t.step > start_step && latest_step != Some(t.step) {
        val = t.validate(&data.val);
        // The cut epoch's line, so that a time-limited run's curve ends where it
        // stopped (`l.epoch <= t.epoch` drops it again on resume).
        if progress.batch_in_epoch > 0 {
            let mean = progress.epoch_losses.mean();
            logs.push(epoch_line(&t, t.epoch + 1, mean, &progress, val, true));
            skip(write_losses(&losses_path, &logs), &mut write_failures)?;
        }
        skip(
            save(&mut t, &last, val, &progress, &mut checkpoints),
            &mut write_failures,
        )?;
    }
    bar.finish_and_clear();
    let secs = started.elapsed().as_secs_f64().max(1e-9);
    let best = dir
        .pointer(BEST)?
        .and_then(|(_, p)| CheckpointDir::meta(&p).ok());
    Ok(RunSummary {
        steps: t.step,
        epochs: t.epoch,
        train_windows: data.train.len(),
        val_windows: data.val.len(),
        last,
        val,
        best_val_ade: best.as_ref().and_then(|m| m.val_ade),
        best_score: best.as_ref().and_then(|m| m.score(t.cfg.select)),
        samples_per_s: (progress.samples - samples0) as f64 / secs,
        wall_s: secs,
        checkpoints,
        write_failures,
        interrupted,
        early_stopped,
    })
}

/// The training backend on the CPU.
pub type CpuBackend = burn::backend::Autodiff<burn::backend::NdArray>;
/// The training backend on the GPU.
#[cfg(feature = "cuda")]
pub type CudaBackend = burn::backend::Autodiff<burn::backend::Cuda>;
