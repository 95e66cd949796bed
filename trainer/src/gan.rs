//! The GAN training loop of the paper: alternating discriminator and generator steps
//! with Adam (generator lr 1e-3, discriminator lr 5e-4), the best-of-K variety L2 loss
//! plus the adversarial loss for the generator, gradient clipping, and checkpoints with
//! optimizer state so that `--resume` continues exactly where it stopped.

use std::path::Path;

use burn::module::AutodiffModule;
use burn::optim::adaptor::OptimizerAdaptor;
use burn::optim::grad_clipping::GradientClippingConfig;
use burn::optim::{Adam, AdamConfig, GradientsParams, Optimizer};
use burn::record::{FullPrecisionSettings, NamedMpkFileRecorder, Recorder};
use burn::tensor::backend::AutodiffBackend;
use burn::tensor::{Tensor, TensorData};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;

use kigan_common::eval::{EvalConfig, evaluate_windows, window_to_scene, windows_truth};
use kigan_common::model::{
    Discriminator, DiscriminatorConfig, HostBatch, HostScene, KiGan, KiGanConfig, KiGanPredictor,
    SceneBatch, discriminator_loss, generator_adversarial_loss, load_discriminator, load_model,
    save_discriminator, save_model, variety_loss,
};
use kigan_common::window::SceneWindow;

use crate::ckpt::{CheckpointDir, CheckpointMeta};

/// Hyper-parameters of the loop (the paper's defaults).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct TrainConfig {
    pub epochs: usize,
    /// Scenes per batch.
    pub batch: usize,
    /// Samples per scene in the variety loss.
    pub k_train: usize,
    pub lr_g: f64,
    pub lr_d: f64,
    pub d_steps: usize,
    pub g_steps: usize,
    /// Gradient-norm clip (both networks); 0 = off.
    pub clip: f32,
    /// Weight of the adversarial term in the generator loss.
    pub adv_weight: f32,
    pub seed: u64,
    /// Validation samples K.
    pub k_val: usize,
    /// Validation windows used (0 = all).
    pub val_windows: usize,
    /// Checkpoint every this many steps (0 = only at the end of each epoch).
    pub checkpoint_every: u64,
    /// Checkpoints kept.
    pub keep: usize,
    /// Checkpoint (and validate) at the end of every this many epochs.
    pub epochs_per_checkpoint: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            epochs: 50,
            batch: 64,
            k_train: 20,
            lr_g: 1e-3,
            lr_d: 5e-4,
            d_steps: 1,
            g_steps: 1,
            clip: 1.5,
            adv_weight: 1.0,
            seed: 42,
            k_val: 20,
            val_windows: 512,
            checkpoint_every: 0,
            keep: 5,
            epochs_per_checkpoint: 1,
        }
    }
}

/// Why training failed.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("trainer: {0}")]
    Model(String),
    #[error("trainer: checkpoint: {0}")]
    Checkpoint(#[from] kigan_common::model::CheckpointError),
    #[error("trainer: checkpoint dir: {0}")]
    Dir(#[from] crate::ckpt::CkptDirError),
    #[error("trainer: optimizer state {path}: {message}")]
    Optim { path: String, message: String },
    #[error("trainer: resume from {path}: {message}")]
    Resume { path: String, message: String },
}

/// Losses of one step.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct StepLosses {
    pub d: f64,
    pub g: f64,
    pub variety: f64,
}

type OptG<B> = OptimizerAdaptor<Adam, KiGan<B>, B>;
type OptD<B> = OptimizerAdaptor<Adam, Discriminator<B>, B>;

/// The generator, discriminator and their optimizers.
pub struct GanTrainer<B: AutodiffBackend> {
    pub generator: KiGan<B>,
    pub discriminator: Discriminator<B>,
    opt_g: OptG<B>,
    opt_d: OptD<B>,
    pub model_cfg: KiGanConfig,
    pub disc_cfg: DiscriminatorConfig,
    pub cfg: TrainConfig,
    pub device: B::Device,
    rng: StdRng,
    pub step: u64,
    pub epoch: usize,
}

fn adam(clip: f32) -> AdamConfig {
    let c = AdamConfig::new();
    if clip > 0.0 {
        c.with_grad_clipping(Some(GradientClippingConfig::Norm(clip)))
    } else {
        c
    }
}

/// A batch on the device: inputs, ground truth `[B,A,P,2]`.
pub struct DeviceBatch<B: AutodiffBackend> {
    pub scene: SceneBatch<B>,
    pub truth: Tensor<B, 4>,
}

/// Packs windows into a device batch.
pub fn make_batch<B: AutodiffBackend>(
    windows: &[&SceneWindow],
    obs_len: usize,
    pred_len: usize,
    device: &B::Device,
) -> Result<DeviceBatch<B>, TrainError> {
    let scenes: Vec<HostScene> = windows.iter().map(|w| window_to_scene(w)).collect();
    let host =
        HostBatch::from_scenes(&scenes, obs_len).map_err(|e| TrainError::Model(e.to_string()))?;
    let truth = windows_truth(windows, host.agents, pred_len);
    let scene =
        SceneBatch::from_host(&host, device).map_err(|e| TrainError::Model(e.to_string()))?;
    let truth = Tensor::from_data(
        TensorData::new(truth, [host.scenes, host.agents, pred_len, 2]),
        device,
    );
    Ok(DeviceBatch { scene, truth })
}

impl<B: AutodiffBackend> GanTrainer<B> {
    /// Fresh networks and optimizers.
    pub fn new(
        model_cfg: KiGanConfig,
        cfg: TrainConfig,
        device: B::Device,
    ) -> Result<Self, TrainError> {
        B::seed(&device, cfg.seed);
        let generator = model_cfg
            .init::<B>(&device)
            .map_err(|e| TrainError::Model(e.to_string()))?;
        let disc_cfg = model_cfg.discriminator();
        let discriminator = disc_cfg.init::<B>(&device);
        Ok(GanTrainer {
            generator,
            discriminator,
            opt_g: adam(cfg.clip).init(),
            opt_d: adam(cfg.clip).init(),
            model_cfg,
            disc_cfg,
            rng: StdRng::seed_from_u64(cfg.seed),
            cfg,
            device,
            step: 0,
            epoch: 0,
        })
    }

    /// One discriminator step and one generator step (as many as configured).
    pub fn train_step(&mut self, batch: &DeviceBatch<B>) -> StepLosses {
        let mut out = StepLosses::default();
        let mask = batch.scene.mask.clone();
        let real_traj = Discriminator::join(
            batch.scene.obs_xy.clone(),
            batch.truth.clone().unsqueeze_dim::<5>(0),
        );
        for _ in 0..self.cfg.d_steps {
            let fake = match self.generator.sample(&batch.scene, 1, &mut self.rng) {
                Ok(o) => o.positions.detach(),
                Err(_) => continue,
            };
            let fake_traj = Discriminator::join(batch.scene.obs_xy.clone(), fake);
            let loss = discriminator_loss(
                self.discriminator.forward(real_traj.clone()),
                self.discriminator.forward(fake_traj),
                mask.clone(),
            );
            out.d = loss.clone().into_scalar().elem::<f64>();
            let grads = GradientsParams::from_grads(loss.backward(), &self.discriminator);
            self.discriminator = self
                .opt_d
                .step(self.cfg.lr_d, self.discriminator.clone(), grads);
        }
        for _ in 0..self.cfg.g_steps {
            let Ok(o) = self
                .generator
                .sample(&batch.scene, self.cfg.k_train.max(1), &mut self.rng)
            else {
                continue;
            };
            let variety = variety_loss(o.positions.clone(), batch.truth.clone(), mask.clone());
            let first = o.positions.narrow(0, 0, 1);
            let logits = self
                .discriminator
                .forward(Discriminator::join(batch.scene.obs_xy.clone(), first));
            let adv = generator_adversarial_loss(logits, mask.clone());
            let loss = variety.clone() + adv.mul_scalar(self.cfg.adv_weight);
            out.variety = variety.into_scalar().elem::<f64>();
            out.g = loss.clone().into_scalar().elem::<f64>();
            let grads = GradientsParams::from_grads(loss.backward(), &self.generator);
            self.generator = self
                .opt_g
                .step(self.cfg.lr_g, self.generator.clone(), grads);
        }
        self.step += 1;
        out
    }

    /// Shuffled batches of one epoch (deterministic for the seed and epoch).
    pub fn epoch_order(&self, n: usize) -> Vec<usize> {
        let mut idx: Vec<usize> = (0..n).collect();
        idx.shuffle(&mut StdRng::seed_from_u64(
            self.cfg.seed ^ (self.epoch as u64).wrapping_mul(0x9e37_79b9),
        ));
        idx
    }

    /// minADE / minFDE on validation windows (inference on the inner backend).
    pub fn validate(&self, windows: &[SceneWindow]) -> Option<(f64, f64)> {
        if windows.is_empty() {
            return None;
        }
        let take = if self.cfg.val_windows == 0 {
            windows.len()
        } else {
            self.cfg.val_windows.min(windows.len())
        };
        // Evenly spaced subset, so the same windows are scored every time.
        let step = windows.len() as f64 / take as f64;
        let subset: Vec<SceneWindow> = (0..take)
            .map(|i| windows[(i as f64 * step) as usize].clone())
            .collect();
        let predictor = KiGanPredictor::<B::InnerBackend> {
            model: self.generator.valid(),
            device: self.device.clone(),
            seed: self.cfg.seed,
            obs_len: self.model_cfg.obs_len,
        };
        let r = evaluate_windows(
            &predictor,
            &subset,
            &EvalConfig {
                obs_len: self.model_cfg.obs_len,
                pred_len: self.model_cfg.pred_len,
                stride: 1,
                k: self.cfg.k_val,
                batch: self.cfg.batch,
            },
            "validation",
        )
        .ok()?;
        Some((r.ade, r.fde))
    }

    /// Writes a checkpoint (weights, configs, optimizer state, meta) atomically.
    pub fn save(
        &self,
        dir: &CheckpointDir,
        mut meta: CheckpointMeta,
    ) -> Result<std::path::PathBuf, TrainError> {
        meta.has_optimizer = true;
        let generator = self.generator.clone();
        let discriminator = self.discriminator.clone();
        let opt_g = self.opt_g.to_record();
        let opt_d = self.opt_d.to_record();
        let (mc, dc) = (self.model_cfg.clone(), self.disc_cfg.clone());
        let train_cfg = serde_json::to_vec_pretty(&self.cfg).unwrap_or_default();
        let path = dir.write(&meta, move |p| {
            save_model(p, &generator, &mc)?;
            save_discriminator(p, &discriminator, &dc)?;
            let rec = NamedMpkFileRecorder::<FullPrecisionSettings>::new();
            rec.record(opt_g, p.join("optim_g"))
                .map_err(|e| format!("optimizer (generator): {e}"))?;
            rec.record(opt_d, p.join("optim_d"))
                .map_err(|e| format!("optimizer (discriminator): {e}"))?;
            std::fs::write(p.join("train.json"), &train_cfg)?;
            Ok(())
        })?;
        Ok(path)
    }

    /// Restores networks, optimizers, step and epoch from a checkpoint.
    pub fn resume(ckpt: &Path, cfg: TrainConfig, device: B::Device) -> Result<Self, TrainError> {
        let meta = CheckpointDir::meta(ckpt)?;
        let (generator, model_cfg) = load_model::<B>(ckpt, &device)?;
        let (discriminator, disc_cfg) = load_discriminator::<B>(ckpt, &device)?;
        let rec = NamedMpkFileRecorder::<FullPrecisionSettings>::new();
        let og = rec
            .load(ckpt.join("optim_g"), &device)
            .map_err(|e| TrainError::Optim {
                path: ckpt.join("optim_g.mpk").display().to_string(),
                message: e.to_string(),
            })?;
        let od = rec
            .load(ckpt.join("optim_d"), &device)
            .map_err(|e| TrainError::Optim {
                path: ckpt.join("optim_d.mpk").display().to_string(),
                message: e.to_string(),
            })?;
        let opt_g: OptG<B> = adam(cfg.clip).init();
        let opt_d: OptD<B> = adam(cfg.clip).init();
        Ok(GanTrainer {
            generator,
            discriminator,
            opt_g: opt_g.load_record(og),
            opt_d: opt_d.load_record(od),
            model_cfg,
            disc_cfg,
            rng: StdRng::seed_from_u64(cfg.seed ^ meta.step.wrapping_mul(0x2545_f491_4f6c_dd1d)),
            cfg,
            device,
            step: meta.step,
            epoch: meta.epoch,
        })
    }

    /// Re-seeds the sampling RNG from the current step (called at checkpoints, so a
    /// resumed run draws the same noise as an uninterrupted one).
    pub fn reseed_from_step(&mut self) {
        self.rng =
            StdRng::seed_from_u64(self.cfg.seed ^ self.step.wrapping_mul(0x2545_f491_4f6c_dd1d));
    }
}

use burn::tensor::ElementConversion as _;
