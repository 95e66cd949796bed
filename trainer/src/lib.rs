//! kigan-trainer: the standalone process that trains KI-GAN and writes checkpoints the
//! live inference process hot-reloads. The library holds the data assembly ([`data`]),
//! the checkpoint directory protocol ([`ckpt`]) and the GAN loop ([`gan`]); the
//! `kigan-train` binary is a thin command line over [`run`].

pub mod ckpt;
pub mod cli;
pub mod data;
pub mod gan;

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use burn::tensor::backend::AutodiffBackend;
use kigan_common::model::KiGanConfig;
use kigan_common::window::SceneWindow;

use crate::ckpt::{BEST, CheckpointDir, CheckpointMeta, LATEST};
use crate::data::{DataSpec, TrainData};
use crate::gan::{GanTrainer, StepLosses, TrainConfig, TrainError, make_batch};

/// Everything one training run needs.
#[derive(Debug, Clone)]
pub struct RunOptions {
    pub data: DataSpec,
    pub model: KiGanConfig,
    pub train: TrainConfig,
    /// Checkpoint directory.
    pub out: PathBuf,
    /// Continue from `out/latest` (networks, optimizers, step, epoch).
    pub resume: bool,
    /// Stop after this many steps in all (0 = no limit); for tests and demos.
    pub max_steps: u64,
    /// Show an indicatif progress bar.
    pub progress: bool,
}

/// What a run did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RunSummary {
    pub steps: u64,
    pub epochs: usize,
    pub train_windows: usize,
    pub val_windows: usize,
    pub last: StepLosses,
    pub val_ade: Option<f64>,
    pub val_fde: Option<f64>,
    /// Agent-windows per second of training (samples/s).
    pub samples_per_s: f64,
    pub checkpoints: Vec<u64>,
    pub interrupted: bool,
}

/// Called after every checkpoint with its version and path (e.g. to announce it).
pub type OnCheckpoint<'a> = dyn FnMut(u64, &std::path::Path) + 'a;

fn unix_now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

/// Trains until the configured epochs are done, `max_steps` is reached or `stop` is
/// set (Ctrl-C), writing a checkpoint at the end of every epoch and a final one when
/// stopped early.
pub fn run<B: AutodiffBackend>(
    opts: &RunOptions,
    device: B::Device,
    stop: Arc<AtomicBool>,
    on_checkpoint: &mut OnCheckpoint<'_>,
) -> Result<RunSummary, TrainError> {
    let data = TrainData::load(&opts.data).map_err(|e| TrainError::Model(e.to_string()))?;
    tracing::info!(
        train = data.train.len(),
        val = data.val.len(),
        fingerprint = %data.fingerprint,
        "{}",
        data.description
    );
    let dir = CheckpointDir::open(&opts.out)?;
    let mut model_cfg = opts.model.clone();
    model_cfg.obs_len = opts.data.obs_len;
    model_cfg.pred_len = opts.data.pred_len;
    model_cfg.dt = data.dt_s;
    let mut t: GanTrainer<B> = match (opts.resume, dir.pointer(LATEST)?) {
        (true, Some((v, path))) => {
            tracing::info!(version = v, path = %path.display(), "resuming");
            GanTrainer::resume(&path, opts.train.clone(), device)?
        }
        (true, None) => {
            tracing::warn!(dir = %opts.out.display(), "--resume: no checkpoint yet, starting fresh");
            GanTrainer::new(model_cfg, opts.train.clone(), device)?
        }
        (false, _) => GanTrainer::new(model_cfg, opts.train.clone(), device)?,
    };
    let mut best_ade = dir
        .pointer(BEST)?
        .and_then(|(_, p)| CheckpointDir::meta(&p).ok())
        .and_then(|m| m.val_ade)
        .unwrap_or(f64::INFINITY);

    let batch = t.cfg.batch.max(1);
    let n = data.train.len();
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
    let mut samples = 0u64;
    let mut last = StepLosses::default();
    let mut checkpoints = Vec::new();
    let mut val = (None, None);
    let mut interrupted = false;
    let start_step = t.step;

    let mut save = |t: &mut GanTrainer<B>,
                    last: &StepLosses,
                    val: (Option<f64>, Option<f64>),
                    checkpoints: &mut Vec<u64>,
                    best_ade: &mut f64|
     -> Result<(), TrainError> {
        let version = dir.next_version()?;
        let meta = CheckpointMeta {
            version,
            epoch: t.epoch,
            step: t.step,
            loss_g: last.g,
            loss_d: last.d,
            loss_variety: last.variety,
            val_ade: val.0,
            val_fde: val.1,
            data_fingerprint: data.fingerprint.clone(),
            obs_len: t.model_cfg.obs_len,
            pred_len: t.model_cfg.pred_len,
            created_unix_s: unix_now(),
            has_optimizer: true,
        };
        let path = t.save(&dir, meta)?;
        dir.set_pointer(LATEST, version)?;
        if let Some(a) = val.0
            && a < *best_ade
        {
            *best_ade = a;
            dir.set_pointer(BEST, version)?;
        }
        dir.prune(t.cfg.keep.max(1))?;
        t.reseed_from_step();
        checkpoints.push(version);
        tracing::info!(version, step = t.step, epoch = t.epoch, val_ade = ?val.0, "checkpoint {}", path.display());
        on_checkpoint(version, &path);
        Ok(())
    };

    'epochs: while t.epoch < t.cfg.epochs {
        bar.set_prefix(format!("{}/{}", t.epoch + 1, t.cfg.epochs));
        let order = t.epoch_order(n);
        for chunk in order.chunks(batch) {
            if stop.load(Ordering::Relaxed) {
                interrupted = true;
                break 'epochs;
            }
            if opts.max_steps > 0 && t.step >= opts.max_steps {
                break 'epochs;
            }
            let ws: Vec<&SceneWindow> = chunk.iter().map(|&i| &data.train[i]).collect();
            let b = make_batch::<B>(&ws, t.model_cfg.obs_len, t.model_cfg.pred_len, &t.device)?;
            last = t.train_step(&b);
            samples += ws.iter().map(|w| w.agents.len() as u64).sum::<u64>();
            bar.inc(1);
            bar.set_message(format!(
                "D {:.3} G {:.3} L2 {:.3}",
                last.d, last.g, last.variety
            ));
            if t.cfg.checkpoint_every > 0 && t.step.is_multiple_of(t.cfg.checkpoint_every) {
                save(&mut t, &last, (None, None), &mut checkpoints, &mut best_ade)?;
            }
        }
        t.epoch += 1;
        if !t.epoch.is_multiple_of(t.cfg.epochs_per_checkpoint.max(1)) && t.epoch < t.cfg.epochs {
            continue;
        }
        val = match t.validate(&data.val) {
            Some((a, f)) => (Some(a), Some(f)),
            None => (None, None),
        };
        save(&mut t, &last, val, &mut checkpoints, &mut best_ade)?;
    }
    // A final checkpoint for Ctrl-C and for step-limited runs that stopped mid-epoch.
    let latest_step = dir
        .pointer(LATEST)?
        .and_then(|(_, p)| CheckpointDir::meta(&p).ok())
        .map(|m| m.step);
    if t.step > start_step && latest_step != Some(t.step) {
        val = match t.validate(&data.val) {
            Some((a, f)) => (Some(a), Some(f)),
            None => (None, None),
        };
        save(&mut t, &last, val, &mut checkpoints, &mut best_ade)?;
    }
    bar.finish_and_clear();
    let secs = started.elapsed().as_secs_f64().max(1e-9);
    Ok(RunSummary {
        steps: t.step,
        epochs: t.epoch,
        train_windows: data.train.len(),
        val_windows: data.val.len(),
        last,
        val_ade: val.0,
        val_fde: val.1,
        samples_per_s: samples as f64 / secs,
        checkpoints,
        interrupted,
    })
}

/// The training backend on the CPU.
pub type CpuBackend = burn::backend::Autodiff<burn::backend::NdArray>;
/// The training backend on the GPU.
#[cfg(feature = "cuda")]
pub type CudaBackend = burn::backend::Autodiff<burn::backend::Cuda>;
