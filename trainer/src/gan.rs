//! The GAN training loop of the paper: alternating discriminator and generator steps
//! with Adam (generator lr 1e-3, discriminator lr 5e-4), the best-of-K variety L2 loss
//! plus the adversarial loss for the generator, gradient clipping, and checkpoints with
//! optimizer state so that `--resume` continues exactly where it stopped.
//!
//! Every step reports the discriminator's loss on real and on generated trajectories
//! and its accuracy on each, so that a run shows whether the adversary learns at all
//! (a loss stuck at 2·ln 2 with 50 % accuracy means the generator was trained on the
//! variety loss alone). The sampling noise of a step is seeded by the step number, so
//! a run resumed at any step draws what the uninterrupted run drew.

use std::path::Path;

use burn::module::{AutodiffModule, ModuleVisitor, Param};
use burn::optim::adaptor::OptimizerAdaptor;
use burn::optim::grad_clipping::GradientClippingConfig;
use burn::optim::{Adam, AdamConfig, GradientsParams, Optimizer};
use burn::record::{FullPrecisionSettings, NamedMpkFileRecorder, Recorder};
use burn::tensor::backend::AutodiffBackend;
use burn::tensor::{Tensor, TensorData};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;

use kigan_data::window::SceneWindow;
use kigan_model::eval::{EvalConfig, evaluate_windows, window_to_scene, windows_truth};
use kigan_model::{
    Discriminator, DiscriminatorConfig, HostBatch, HostScene, KiGan, KiGanConfig, KiGanPredictor,
    LossSpace, SceneBatch, VarietyReduction, bce_masked, best_of_k, discriminator_accuracy,
    generator_adversarial_loss, load_discriminator, load_model, mean_of_k, sample_errors,
    save_discriminator, save_model,
};

use kigan_model::store::{CheckpointDir, CheckpointMeta, Selection, StepLosses, Validation};
use kigan_model::transform::{SceneTransform, ZOOM, transform_scenes};

/// How gradients are clipped before the optimizer step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ClipMode {
    /// By the norm of all of a network's gradients together (PyTorch's
    /// `clip_grad_norm_`, what Social-GAN uses): the direction of the update is kept.
    #[default]
    Global,
    /// Each parameter tensor by its own norm (Burn's `GradientClipping::Norm`).
    PerTensor,
}

/// Data augmentation of training scenes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Augment {
    /// Scenes as recorded.
    #[default]
    None,
    /// Every training scene rotated by its own random angle about its centre
    /// (positions, velocities, accelerations and the future alike). The model is
    /// translation-invariant but not rotation-invariant; scenes whose walkers keep
    /// to one heading (ETH/UCY's HOTEL) are then no longer out of distribution. Not
    /// for one fixed site whose signal phases mean north–south / east–west.
    Rotate,
    /// `Rotate`, and every scene zoomed about the same centre by its own factor,
    /// log-uniform in [1/[`ZOOM`], [`ZOOM`]]: the walkers of another site walk faster
    /// or slower, and another recording's metres are calibrated differently. Agent
    /// sizes are kept.
    RotateScale,
}

/// What the discriminator reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DiscInput {
    /// Displacements and their changes, each divided by the training data's mean
    /// (see [`data_scales`]).
    #[default]
    Scaled,
    /// Raw displacements in metres (Social-GAN's input; stays at chance here).
    Raw,
}

/// Hyper-parameters of the loop (the paper's defaults).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
#[serde(default)]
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
    /// Weight of the error of every sample ([`mean_of_k`]) in the generator
    /// loss, beside the variety loss of the best (0 = off).
    pub mean_weight: f32,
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
    /// Best-of-K minimum per agent or per scene.
    pub variety: VarietyReduction,
    /// Variety loss on positions or displacements.
    pub loss_space: LossSpace,
    /// Gradient clipping by the global norm or per tensor.
    pub clip_mode: ClipMode,
    /// Training-scene augmentation.
    pub augment: Augment,
    /// The share of standing agents (every observed and true position within
    /// [`STILL_RADIUS_M`] of the last observed one) whose track is made exactly still
    /// in a training batch: their positions all the last observed one, their motion 0.
    /// Tracking jitter makes a standing walker look as if about to move; recordings
    /// differ in how much of it they have (ZARA2's interpolated tracks have none), and
    /// a model that has seen only jittered ones spreads a still one's samples as widely
    /// as a walker's. 0: off.
    pub still_share: f64,
    /// Validation turns every window by each of these angles (degrees) and scores the
    /// mean: a model meant for sites whose roads run any way is ranked by how it does
    /// at all of them. Empty: as recorded.
    pub val_rotate: Vec<f32>,
    /// Halve both learning rates after this many validations in a row without a new
    /// best validation minADE (0 = constant rates).
    pub lr_patience: usize,
    /// Halve both learning rates every this many steps, smoothly (0 = no decay); on
    /// top of the plateau halving of `lr_patience`. See [`step_decay`].
    pub lr_half_life: u64,
    /// Stop after this many validations in a row without a new best (0 = never).
    pub early_stop: usize,
    /// The validation score that ranks checkpoints (`best`, plateau, early stop).
    pub select: Selection,
    /// The discriminator's input.
    pub disc_input: DiscInput,
    /// Validate the step checkpoints (`checkpoint_every`) too, so that each carries a
    /// validation score (hot reload promotes only scored checkpoints).
    pub validate_step_checkpoints: bool,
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
            mean_weight: 0.0,
            seed: 42,
            k_val: 20,
            val_windows: 512,
            checkpoint_every: 0,
            keep: 5,
            epochs_per_checkpoint: 1,
            variety: VarietyReduction::Scene,
            loss_space: LossSpace::Position,
            clip_mode: ClipMode::Global,
            augment: Augment::None,
            still_share: 0.0,
            val_rotate: Vec::new(),
            lr_patience: 0,
            lr_half_life: 0,
            early_stop: 0,
            select: Selection::Sum,
            disc_input: DiscInput::Scaled,
            validate_step_checkpoints: false,
        }
    }
}

/// Why training failed.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("trainer: {0}")]
    Model(String),
    #[error("trainer: step {step}: the generator failed: {source}")]
    Generator {
        step: u64,
        #[source]
        source: kigan_model::ModelError,
    },
    #[error("trainer: --init-from {path}: {message}")]
    InitFrom { path: String, message: String },
    #[error("trainer: checkpoint: {0}")]
    Checkpoint(#[from] kigan_model::CheckpointError),
    #[error("trainer: checkpoint dir: {0}")]
    Dir(#[from] kigan_model::store::CkptDirError),
    #[error("trainer: optimizer state {path}: {message}")]
    Optim { path: String, message: String },
    #[error("trainer: resume from {path}: {message}")]
    Resume { path: String, message: String },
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
    /// Learning-rate multiplier (halved on validation plateaus).
    pub lr_scale: f64,
}

fn adam(cfg: &TrainConfig) -> AdamConfig {
    let c = AdamConfig::new();
    if cfg.clip > 0.0 && cfg.clip_mode == ClipMode::PerTensor {
        c.with_grad_clipping(Some(GradientClippingConfig::Norm(cfg.clip)))
    } else {
        c
    }
}

/// Sums the squares of every gradient of a module's float parameters.
struct SquaredNorm<'a, B: AutodiffBackend> {
    grads: &'a GradientsParams,
    sum: Option<Tensor<B::InnerBackend, 1>>,
}

impl<B: AutodiffBackend> ModuleVisitor<B> for SquaredNorm<'_, B> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        if let Some(g) = self.grads.get::<B::InnerBackend, D>(param.id) {
            let s = g.square().sum();
            self.sum = Some(match self.sum.take() {
                Some(acc) => acc + s,
                None => s,
            });
        }
    }
}

/// Multiplies every gradient of a module's float parameters by one factor.
struct ScaleGrads<'a, B: AutodiffBackend> {
    grads: &'a mut GradientsParams,
    factor: Tensor<B::InnerBackend, 1>,
}

impl<B: AutodiffBackend> ModuleVisitor<B> for ScaleGrads<'_, B> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        if let Some(g) = self.grads.remove::<B::InnerBackend, D>(param.id) {
            let f = self.factor.clone().reshape([1; D]);
            self.grads.register::<B::InnerBackend, D>(param.id, g * f);
        }
    }
}

/// Clips `grads` of `module` to a global L2 norm of at most `max_norm` (no clipping
/// when `max_norm <= 0`) and returns the norm before clipping, as a device scalar (no
/// host synchronisation here).
///
/// # Shapes
/// - output: `[1]`
pub fn clip_global_norm<B: AutodiffBackend, M: AutodiffModule<B>>(
    module: &M,
    grads: &mut GradientsParams,
    max_norm: f32,
    device: &B::Device,
) -> Tensor<B::InnerBackend, 1> {
    let mut v = SquaredNorm::<B> { grads, sum: None };
    module.visit(&mut v);
    let inner_device = Tensor::<B, 1>::zeros([1], device).inner().device();
    let norm = v
        .sum
        .unwrap_or_else(|| Tensor::zeros([1], &inner_device))
        .sqrt();
    if max_norm > 0.0 {
        // min(1, max / (norm + ε)), computed on the device.
        let factor = (norm.clone().add_scalar(1e-6).recip() * max_norm).clamp_max(1.0);
        module.visit(&mut ScaleGrads::<B> { grads, factor });
    }
    norm
}

/// A batch on the device: inputs, ground truth `[B,A,P,2]`.
pub struct DeviceBatch<B: AutodiffBackend> {
    pub scene: SceneBatch<B>,
    pub truth: Tensor<B, 4>,
}

/// Packs windows into a device batch; `transforms` (one per window) turns and zooms
/// each scene (see [`transform_scenes`]).
pub fn make_batch<B: AutodiffBackend>(
    windows: &[&SceneWindow],
    obs_len: usize,
    pred_len: usize,
    transforms: Option<&[SceneTransform]>,
    still: Option<&[Vec<usize>]>,
    device: &B::Device,
) -> Result<DeviceBatch<B>, TrainError> {
    let scenes: Vec<HostScene> = windows.iter().map(|w| window_to_scene(w)).collect();
    let mut host =
        HostBatch::from_scenes(&scenes, obs_len).map_err(|e| TrainError::Model(e.to_string()))?;
    let mut truth = windows_truth(windows, host.agents, pred_len);
    for (b, agents) in still.unwrap_or_default().iter().enumerate() {
        for &ai in agents {
            make_still(&mut host, &mut truth, pred_len, b, ai);
        }
    }
    if let Some(tr) = transforms {
        transform_scenes(&mut host, &mut truth, pred_len, tr);
    }
    let scene =
        SceneBatch::from_host(&host, device).map_err(|e| TrainError::Model(e.to_string()))?;
    let truth = Tensor::from_data(
        TensorData::new(truth, [host.scenes, host.agents, pred_len, 2]),
        device,
    );
    Ok(DeviceBatch { scene, truth })
}

/// An agent stands when every observed and true position is within this of its last
/// observed one (m) ([`TrainConfig::still_share`]).
pub const STILL_RADIUS_M: f32 = 0.3;

/// Whether `a` stands over its window (observed and true future).
pub fn stands(a: &kigan_data::window::WindowAgent) -> bool {
    let Some(last) = a.obs.last() else {
        return false;
    };
    let near = |x: f32, y: f32| (x - last[0]).hypot(y - last[1]) <= STILL_RADIUS_M;
    !a.future.is_empty()
        && a.obs.iter().all(|o| near(o[0], o[1]))
        && a.future.iter().all(|f| near(f[0], f[1]))
}

/// Agent `ai` of scene `b` made exactly still: every observed position and the truth
/// its last observed position, its motion 0.
fn make_still(host: &mut HostBatch, truth: &mut [f32], pred_len: usize, b: usize, ai: usize) {
    let (a, t) = (host.agents, host.obs_len);
    if ai >= a || host.mask[b * a + ai] == 0.0 {
        return;
    }
    let base = (b * a + ai) * t;
    let last = [
        host.obs_xy[(base + t - 1) * 2],
        host.obs_xy[(base + t - 1) * 2 + 1],
    ];
    for ti in 0..t {
        host.obs_xy[(base + ti) * 2..(base + ti) * 2 + 2].copy_from_slice(&last);
        host.obs_motion[(base + ti) * 4..(base + ti) * 4 + 4].fill(0.0);
    }
    let f = (b * a + ai) * pred_len;
    for p in 0..pred_len {
        truth[(f + p) * 2..(f + p) * 2 + 2].copy_from_slice(&last);
    }
}

/// Mean displacement per frame and mean change of displacement per frame of the
/// observed tracks of `windows` (m; each floored at 1 mm), the discriminator's input
/// scales. `None` without any moving agent.
pub fn data_scales(windows: &[SceneWindow]) -> Option<(f64, f64)> {
    let (mut d_sum, mut d_n, mut c_sum, mut c_n) = (0.0f64, 0u64, 0.0f64, 0u64);
    for w in windows {
        for ag in &w.agents {
            let disp: Vec<[f64; 2]> = ag
                .obs
                .windows(2)
                .map(|p| [f64::from(p[1][0] - p[0][0]), f64::from(p[1][1] - p[0][1])])
                .collect();
            for d in &disp {
                d_sum += d[0].hypot(d[1]);
                d_n += 1;
            }
            for p in disp.windows(2) {
                c_sum += (p[1][0] - p[0][0]).hypot(p[1][1] - p[0][1]);
                c_n += 1;
            }
        }
    }
    (d_n > 0 && c_n > 0).then(|| {
        (
            (d_sum / d_n as f64).max(1e-3),
            (c_sum / c_n as f64).max(1e-3),
        )
    })
}

/// Batches per group sorted by scene size in [`GanTrainer::epoch_batches`].
pub const BUCKET_BATCHES: usize = 16;

/// The learning-rate factor of step `step` under a decay of half-life `half_life`
/// steps: `0.5^(step / half_life)`, 1 when `half_life` is 0. A function of the step
/// alone, so a resumed run decays exactly as the uninterrupted one.
pub fn step_decay(step: u64, half_life: u64) -> f64 {
    if half_life == 0 {
        return 1.0;
    }
    0.5f64.powf(step as f64 / half_life as f64)
}

/// Seed of the sampling noise of step `step` (one stream per step, so that a run
/// resumed at any step draws what the uninterrupted run drew).
fn step_seed(seed: u64, step: u64) -> u64 {
    seed ^ step.wrapping_add(1).wrapping_mul(0x2545_f491_4f6c_dd1d)
}

impl<B: AutodiffBackend> GanTrainer<B> {
    /// Fresh networks and optimizers; the discriminator reads its inputs at the
    /// scales of `data_scales` (see [`data_scales`]) when given.
    pub fn new(
        model_cfg: KiGanConfig,
        cfg: TrainConfig,
        data_scales: Option<(f64, f64)>,
        device: B::Device,
    ) -> Result<Self, TrainError> {
        let _init = kigan_model::init_lock();
        B::seed(&device, cfg.seed);
        let generator = model_cfg
            .init::<B>(&device)
            .map_err(|e| TrainError::Model(e.to_string()))?;
        let mut disc_cfg = model_cfg.discriminator();
        if let Some((disp, change)) = data_scales {
            disc_cfg.disp_scale = disp;
            disc_cfg.second_differences = true;
            disc_cfg.accel_scale = change;
        }
        let discriminator = disc_cfg.init::<B>(&device);
        Ok(Self::assemble(
            generator,
            discriminator,
            model_cfg,
            disc_cfg,
            cfg,
            device,
        ))
    }

    fn assemble(
        generator: KiGan<B>,
        discriminator: Discriminator<B>,
        model_cfg: KiGanConfig,
        disc_cfg: DiscriminatorConfig,
        cfg: TrainConfig,
        device: B::Device,
    ) -> Self {
        GanTrainer {
            generator,
            discriminator,
            opt_g: adam(&cfg).init(),
            opt_d: adam(&cfg).init(),
            model_cfg,
            disc_cfg,
            rng: StdRng::seed_from_u64(step_seed(cfg.seed, 0)),
            cfg,
            device,
            step: 0,
            epoch: 0,
            lr_scale: 1.0,
        }
    }

    /// Networks initialised from the weights of a checkpoint folder (fine-tuning): the
    /// generator and, when the folder has one, the discriminator; fresh optimizers,
    /// step and epoch 0. The checkpoint must observe `obs_len` frames; it may forecast
    /// another horizon than `pred_len` (no weight depends on it: the decoder's rollout
    /// just runs longer or shorter), so a 12/12 model can start a 12/18 training.
    pub fn init_from(
        ckpt: &Path,
        cfg: TrainConfig,
        obs_len: usize,
        pred_len: usize,
        device: B::Device,
    ) -> Result<Self, TrainError> {
        let err = |message: String| TrainError::InitFrom {
            path: ckpt.display().to_string(),
            message,
        };
        let _init = kigan_model::init_lock();
        B::seed(&device, cfg.seed);
        let (mut generator, mut model_cfg) =
            load_model::<B>(ckpt, &device).map_err(|e| err(e.to_string()))?;
        if model_cfg.obs_len != obs_len {
            return Err(err(format!(
                "the model observes {} frames, the data {obs_len}",
                model_cfg.obs_len
            )));
        }
        model_cfg.pred_len = pred_len;
        generator.pred_len = pred_len;
        let (discriminator, disc_cfg) = match load_discriminator::<B>(ckpt, &device) {
            Ok(d) => d,
            Err(e) => {
                tracing::info!(error = %e, "--init-from: no discriminator, starting a fresh one");
                let dc = model_cfg.discriminator();
                (dc.init::<B>(&device), dc)
            }
        };
        Ok(Self::assemble(
            generator,
            discriminator,
            model_cfg,
            disc_cfg,
            cfg,
            device,
        ))
    }

    /// Random transforms for a batch of `n` scenes (the configured augmentation).
    pub fn augment(&mut self, n: usize) -> Option<Vec<SceneTransform>> {
        use rand::Rng;
        let zoom = match self.cfg.augment {
            Augment::None => return None,
            Augment::Rotate => false,
            Augment::RotateScale => true,
        };
        let ln = ZOOM.ln();
        Some(
            (0..n)
                .map(|_| SceneTransform {
                    angle: self.rng.random_range(0.0..std::f32::consts::TAU),
                    scale: if zoom {
                        self.rng.random_range(-ln..=ln).exp()
                    } else {
                        1.0
                    },
                })
                .collect(),
        )
    }

    /// The agents of each of `windows` to make still ([`TrainConfig::still_share`]),
    /// drawn from the step's stream after the augmentation's angles; `None` when off.
    pub fn still_agents(&mut self, windows: &[&SceneWindow]) -> Option<Vec<Vec<usize>>> {
        use rand::Rng;
        if self.cfg.still_share <= 0.0 {
            return None;
        }
        let share = self.cfg.still_share.min(1.0);
        Some(
            windows
                .iter()
                .map(|w| {
                    w.agents
                        .iter()
                        .enumerate()
                        .filter(|(_, a)| stands(a))
                        .filter(|_| self.rng.random_bool(share))
                        .map(|(i, _)| i)
                        .collect()
                })
                .collect(),
        )
    }

    /// Re-seeds the step's sampling stream. [`crate::run`] calls it before building
    /// each batch (augmentation angles come from the same stream as the noise).
    pub fn begin_step(&mut self) {
        self.rng = StdRng::seed_from_u64(step_seed(self.cfg.seed, self.step));
    }

    /// One discriminator step and one generator step (as many as configured).
    pub fn train_step(&mut self, batch: &DeviceBatch<B>) -> Result<StepLosses, TrainError> {
        let mask = batch.scene.mask.clone();
        let last = batch.scene.last_xy();
        let real_traj = Discriminator::join(
            batch.scene.obs_xy.clone(),
            batch.truth.clone().unsqueeze_dim::<5>(0),
        );
        let gen_err = |step, source| TrainError::Generator { step, source };
        let scale = self.lr_scale * step_decay(self.step, self.cfg.lr_half_life);
        let lr_d = self.cfg.lr_d * scale;
        let lr_g = self.cfg.lr_g * scale;
        // Every reported number stays on the device until one read at the end, in the
        // order of `StepLosses::from_array`.
        let mut d_stats: Option<Vec<Tensor<B::InnerBackend, 1>>> = None;
        let mut d_norm: Option<Tensor<B::InnerBackend, 1>> = None;
        for _ in 0..self.cfg.d_steps {
            let fake = self
                .generator
                .sample(&batch.scene, 1, &mut self.rng)
                .map_err(|e| gen_err(self.step, e))?
                .positions
                .detach();
            let fake_traj = Discriminator::join(batch.scene.obs_xy.clone(), fake);
            let real_logits = self.discriminator.forward(real_traj.clone());
            let fake_logits = self.discriminator.forward(fake_traj);
            let real_loss = bce_masked(real_logits.clone(), mask.clone(), 1.0);
            let fake_loss = bce_masked(fake_logits.clone(), mask.clone(), 0.0);
            let loss = real_loss.clone() + fake_loss.clone();
            let mut grads = GradientsParams::from_grads(loss.backward(), &self.discriminator);
            let norm = self.clip(&self.discriminator.clone(), &mut grads);
            d_stats = Some(vec![
                loss.inner(),
                real_loss.inner(),
                fake_loss.inner(),
                discriminator_accuracy(real_logits.inner(), mask.clone().inner(), true),
                discriminator_accuracy(fake_logits.inner(), mask.clone().inner(), false),
            ]);
            d_norm = Some(norm);
            self.discriminator = self.opt_d.step(lr_d, self.discriminator.clone(), grads);
        }
        let mut g_stats: Option<Vec<Tensor<B::InnerBackend, 1>>> = None;
        for _ in 0..self.cfg.g_steps {
            let o = self
                .generator
                .sample(&batch.scene, self.cfg.k_train.max(1), &mut self.rng)
                .map_err(|e| gen_err(self.step, e))?;
            // One error tensor for the variety loss and, when weighted, every
            // sample's (not part of the logged variety).
            let err = sample_errors(
                o.positions.clone(),
                batch.truth.clone(),
                last.clone(),
                self.cfg.loss_space,
            );
            let variety = best_of_k(err.clone(), mask.clone(), self.cfg.variety);
            let first = o.positions.narrow(0, 0, 1);
            let logits = self
                .discriminator
                .forward(Discriminator::join(batch.scene.obs_xy.clone(), first));
            let adv = generator_adversarial_loss(logits, mask.clone());
            let mut loss = variety.clone() + adv.clone().mul_scalar(self.cfg.adv_weight);
            if self.cfg.mean_weight > 0.0 {
                loss = loss + mean_of_k(err, mask.clone()).mul_scalar(self.cfg.mean_weight);
            }
            let mut grads = GradientsParams::from_grads(loss.backward(), &self.generator);
            let norm = self.clip(&self.generator.clone(), &mut grads);
            g_stats = Some(vec![loss.inner(), adv.inner(), variety.inner(), norm]);
            self.generator = self.opt_g.step(lr_g, self.generator.clone(), grads);
        }
        self.step += 1;
        let dev = mask.clone().inner().device();
        let zeros = |n| -> Vec<Tensor<B::InnerBackend, 1>> {
            (0..n).map(|_| Tensor::zeros([1], &dev)).collect()
        };
        // [d, d_real, d_fake, acc_real, acc_fake] ++ [g, adv, variety, ‖∇G‖] ++ [‖∇D‖]
        let all: Vec<Tensor<B::InnerBackend, 1>> = d_stats
            .unwrap_or_else(|| zeros(5))
            .into_iter()
            .chain(g_stats.unwrap_or_else(|| zeros(4)))
            .chain(d_norm.map_or_else(|| zeros(1), |n| vec![n]))
            .map(|t| t.reshape([1]))
            .collect();
        let v: Vec<f64> = Tensor::cat(all, 0)
            .into_data()
            .convert::<f64>()
            .into_vec::<f64>()
            .map_err(|e| TrainError::Model(format!("reading the step's losses: {e:?}")))?;
        let a = <[f64; StepLosses::FIELDS]>::try_from(v).map_err(|v| {
            TrainError::Model(format!(
                "{} loss values, expected {}",
                v.len(),
                StepLosses::FIELDS
            ))
        })?;
        Ok(StepLosses::from_array(a))
    }

    /// Global-norm clipping when configured; returns the norm before clipping.
    fn clip<M: AutodiffModule<B>>(
        &self,
        module: &M,
        grads: &mut GradientsParams,
    ) -> Tensor<B::InnerBackend, 1> {
        let max = if self.cfg.clip_mode == ClipMode::Global {
            self.cfg.clip
        } else {
            0.0
        };
        clip_global_norm::<B, M>(module, grads, max, &self.device)
    }

    /// Shuffled batches of one epoch (deterministic for the seed and epoch).
    pub fn epoch_order(&self, n: usize) -> Vec<usize> {
        let mut idx: Vec<usize> = (0..n).collect();
        idx.shuffle(&mut StdRng::seed_from_u64(
            self.cfg.seed ^ (self.epoch as u64).wrapping_mul(0x9e37_79b9),
        ));
        idx
    }

    /// The epoch's batches of window indices, deterministic for the seed and epoch.
    ///
    /// A batch is padded to its largest scene, so mixing a 3-agent scene with a
    /// 50-agent one (ETH/UCY's UNIV) costs the work of two 50-agent scenes. The shuffled
    /// windows are therefore taken in groups of [`BUCKET_BATCHES`] batches, each group
    /// sorted by agent count and cut into batches, and the batches shuffled again:
    /// every window is still seen once an epoch in a random context, with little
    /// padding.
    pub fn epoch_batches(&self, agents: &[usize]) -> Vec<Vec<usize>> {
        let batch = self.cfg.batch.max(1);
        let order = self.epoch_order(agents.len());
        let mut batches: Vec<Vec<usize>> = Vec::with_capacity(order.len().div_ceil(batch));
        for group in order.chunks(batch * BUCKET_BATCHES) {
            let mut g = group.to_vec();
            g.sort_by_key(|&i| agents[i]);
            batches.extend(g.chunks(batch).map(<[usize]>::to_vec));
        }
        batches.shuffle(&mut StdRng::seed_from_u64(
            self.cfg.seed ^ (self.epoch as u64).wrapping_mul(0x51_7cc1_b727_220a) ^ 1,
        ));
        batches
    }

    /// minADE / minFDE per agent and per scene on validation windows (inference on
    /// the inner backend).
    pub fn validate(&self, windows: &[SceneWindow]) -> Option<Validation> {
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
        let angles: &[f32] = if self.cfg.val_rotate.is_empty() {
            &[0.0]
        } else {
            &self.cfg.val_rotate
        };
        let mut sum = [0.0f64; 4];
        for &deg in angles {
            let r = evaluate_windows(
                &predictor,
                &subset,
                &EvalConfig {
                    obs_len: self.model_cfg.obs_len,
                    pred_len: self.model_cfg.pred_len,
                    stride: 1,
                    k: self.cfg.k_val,
                    batch: self.cfg.batch,
                    dt_s: None,
                    transform: (deg != 0.0).then(|| SceneTransform {
                        angle: deg.to_radians(),
                        scale: 1.0,
                    }),
                },
                "validation",
            )
            .ok()?;
            for (acc, v) in sum.iter_mut().zip([r.ade, r.fde, r.scene_ade, r.scene_fde]) {
                *acc += v;
            }
        }
        let n = angles.len() as f64;
        Some(Validation {
            ade: sum[0] / n,
            fde: sum[1] / n,
            scene_ade: sum[2] / n,
            scene_fde: sum[3] / n,
        })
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

    /// Restores networks, optimizers, step, epoch and learning-rate scale from a
    /// checkpoint.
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
        let mut t = Self::assemble(generator, discriminator, model_cfg, disc_cfg, cfg, device);
        t.opt_g = t.opt_g.load_record(og);
        t.opt_d = t.opt_d.load_record(od);
        t.step = meta.step;
        t.epoch = meta.epoch;
        t.lr_scale = meta.progress.lr_scale;
        Ok(t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::backend::{Autodiff, NdArray};
    use burn::tensor::Distribution;
    use burn::tensor::ElementConversion as _;
    use kigan_model::discriminator_loss;
    use rand::Rng;

    type AB = Autodiff<NdArray>;

    fn agent(id: u32, xs: &[f32]) -> kigan_data::window::WindowAgent {
        kigan_data::window::WindowAgent {
            id,
            class: kigan_data::AgentClass::Pedestrian,
            length: 0.5,
            width: 0.5,
            obs: xs[..3]
                .iter()
                .map(|&x| [x, 1.0, 0.5, 0.0, 0.1, 0.0])
                .collect(),
            future: xs[3..].iter().map(|&x| [x, 1.0]).collect(),
        }
    }

    /// A walker that keeps within 0.3 m stands, one that leaves it in its future does
    /// not; made still, the first one's observed positions and truth are all its last
    /// observed position and its motion is 0, and the second one is untouched.
    #[test]
    fn a_standing_agent_is_made_exactly_still() {
        let jitter = agent(1, &[0.1, -0.1, 0.05, 0.2, -0.2]);
        let starts = agent(2, &[0.0, 0.0, 0.1, 0.3, 0.6]);
        assert!(stands(&jitter) && !stands(&starts));
        let w = SceneWindow {
            frame: 3,
            timestamp_ms: 0.0,
            part: 0,
            parts: 1,
            phases: vec![1; 3],
            agents: vec![jitter, starts],
        };
        let b = make_batch::<AB>(&[&w], 3, 2, None, Some(&[vec![0]]), &Default::default()).unwrap();
        let xy = b.scene.obs_xy.into_data().to_vec::<f32>().unwrap(); // [1,2,3,2]
        let motion = b.scene.obs_motion.into_data().to_vec::<f32>().unwrap(); // [1,2,3,4]
        let truth = b.truth.into_data().to_vec::<f32>().unwrap(); // [1,2,2,2]
        assert_eq!(&xy[..6], &[0.05, 1.0, 0.05, 1.0, 0.05, 1.0]);
        assert_eq!(&xy[6..], &[0.0, 1.0, 0.0, 1.0, 0.1, 1.0]);
        assert!(motion[..12].iter().all(|&v| v == 0.0));
        assert_eq!(&motion[12..16], &[0.5, 0.0, 0.1, 0.0]);
        assert_eq!(&truth[..4], &[0.05, 1.0, 0.05, 1.0]);
        assert_eq!(&truth[4..], &[0.3, 1.0, 0.6, 1.0]);
    }

    /// `n` tracks of `len` points: smooth arcs, or the same arcs with jitter.
    fn toy_tracks(n: usize, len: usize, jitter: f32, rng: &mut StdRng) -> Vec<f32> {
        let mut v = Vec::with_capacity(n * len * 2);
        for _ in 0..n {
            let (mut x, mut y) = (
                rng.random_range(-20.0..20.0f32),
                rng.random_range(-20.0..20.0f32),
            );
            let speed = rng.random_range(0.3..1.5f32);
            let mut heading = rng.random_range(0.0..std::f32::consts::TAU);
            let turn = rng.random_range(-0.05..0.05f32);
            for _ in 0..len {
                let (jx, jy) = if jitter > 0.0 {
                    (
                        rng.random_range(-jitter..jitter),
                        rng.random_range(-jitter..jitter),
                    )
                } else {
                    (0.0, 0.0)
                };
                v.push(x + jx);
                v.push(y + jy);
                x += speed * heading.cos();
                y += speed * heading.sin();
                heading += turn;
            }
        }
        v
    }

    /// The discriminator alone, trained as the loop trains it (Adam at the paper's
    /// rate, global-norm clipping), separates smooth tracks from jittered ones: its
    /// loss falls well below chance (2·ln 2) and its accuracy rises on both sides.
    #[test]
    fn discriminator_learns_a_separable_toy() {
        let dev = Default::default();
        <AB as burn::tensor::backend::Backend>::seed(&dev, 3);
        let mut rng = StdRng::seed_from_u64(5);
        let (m, a, l) = (4, 8, 24);
        // The input scales as the trainer measures them, on real (smooth) tracks.
        let sample = toy_tracks(256, l, 0.0, &mut rng);
        let (mut dsum, mut csum, mut dn, mut cn) = (0.0f64, 0.0f64, 0.0, 0.0);
        for tr in sample.chunks(2 * l) {
            let d: Vec<(f64, f64)> = (1..l)
                .map(|i| {
                    (
                        f64::from(tr[2 * i] - tr[2 * i - 2]),
                        f64::from(tr[2 * i + 1] - tr[2 * i - 1]),
                    )
                })
                .collect();
            for (x, y) in &d {
                dsum += x.hypot(*y);
                dn += 1.0;
            }
            for w in d.windows(2) {
                csum += (w[1].0 - w[0].0).hypot(w[1].1 - w[0].1);
                cn += 1.0;
            }
        }
        let mut d = DiscriminatorConfig::new()
            .with_embedding_dim(16)
            .with_encoder_hidden(16)
            .with_mlp_dim(32)
            .with_disp_scale(dsum / dn)
            .with_second_differences(true)
            .with_accel_scale(csum / cn)
            .init::<AB>(&dev);
        let cfg = TrainConfig::default();
        let mut opt: OptD<AB> = adam(&cfg).init();
        let mask = Tensor::<AB, 2>::ones([m, a], &dev);
        let mut first = None;
        let mut last = (0.0, 0.0, 0.0);
        let steps: usize = std::env::var("TOY_STEPS")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(150);
        let lr: f64 = std::env::var("TOY_LR")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(cfg.lr_d);
        let jit: f32 = std::env::var("TOY_JIT")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(0.15);
        for step in 0..steps {
            let real = Tensor::<AB, 4>::from_data(
                TensorData::new(toy_tracks(m * a, l, 0.0, &mut rng), [m, a, l, 2]),
                &dev,
            );
            let fake = Tensor::<AB, 4>::from_data(
                TensorData::new(toy_tracks(m * a, l, jit, &mut rng), [m, a, l, 2]),
                &dev,
            );
            let (rl, fl) = (d.forward(real), d.forward(fake));
            let loss = discriminator_loss(rl.clone(), fl.clone(), mask.clone());
            let value: f64 = loss.clone().into_scalar().elem();
            first.get_or_insert(value);
            last = (
                value,
                discriminator_accuracy(rl, mask.clone(), true)
                    .into_scalar()
                    .elem::<f64>(),
                discriminator_accuracy(fl, mask.clone(), false)
                    .into_scalar()
                    .elem::<f64>(),
            );
            let mut grads = GradientsParams::from_grads(loss.backward(), &d);
            clip_global_norm::<AB, _>(&d, &mut grads, cfg.clip, &dev);
            d = opt.step(lr, d, grads);
            if step % 100 == 0 {
                eprintln!("toy step {step}: {last:?}");
            }
        }
        let chance = 2.0 * std::f64::consts::LN_2;
        eprintln!("toy D: first loss {first:?}, last (loss, acc real, acc fake) {last:?}");
        assert!(
            last.0 < 0.5 * chance,
            "loss {} not well below 2 ln 2",
            last.0
        );
        assert!(last.1 > 0.8 && last.2 > 0.8, "accuracy {last:?}");
    }

    /// The step decay by hand: off at half-life 0, a half per half-life, smooth between.
    #[test]
    fn step_decay_by_hand() {
        assert_eq!(step_decay(0, 0), 1.0);
        assert_eq!(step_decay(12_345, 0), 1.0);
        assert_eq!(step_decay(0, 100), 1.0);
        assert_eq!(step_decay(100, 100), 0.5);
        assert_eq!(step_decay(300, 100), 0.125);
        assert!((step_decay(50, 100) - std::f64::consts::FRAC_1_SQRT_2).abs() < 1e-15);
    }

    /// Global clipping scales all gradients by one factor so that their joint norm is
    /// the limit, and reports the norm before clipping.
    #[test]
    fn global_norm_clipping_by_hand() {
        let dev = Default::default();
        let d = DiscriminatorConfig::new()
            .with_embedding_dim(4)
            .with_encoder_hidden(4)
            .with_mlp_dim(8)
            .init::<AB>(&dev);
        let traj = Tensor::<AB, 4>::random([2, 3, 6, 2], Distribution::Normal(0.0, 3.0), &dev);
        let loss = d.forward(traj).square().sum();
        let grads = GradientsParams::from_grads(loss.backward(), &d);
        let norm_of = |g: &mut GradientsParams| -> f64 {
            clip_global_norm::<AB, _>(&d, g, 0.0, &dev)
                .into_scalar()
                .elem()
        };
        let mut unclipped = grads;
        let before = norm_of(&mut unclipped);
        assert!(before > 0.0);
        let limit = (before / 4.0) as f32;
        let reported: f64 = clip_global_norm::<AB, _>(&d, &mut unclipped, limit, &dev)
            .into_scalar()
            .elem();
        assert!((reported - before).abs() < 1e-4 * before);
        let after = norm_of(&mut unclipped);
        assert!(
            (after - f64::from(limit)).abs() < 1e-3 * f64::from(limit),
            "{after} vs {limit}"
        );
        // A limit above the norm leaves the gradients alone.
        let again: f64 = clip_global_norm::<AB, _>(&d, &mut unclipped, limit * 10.0, &dev)
            .into_scalar()
            .elem();
        assert!((again - after).abs() < 1e-6 * after.max(1.0));
        assert!((norm_of(&mut unclipped) - after).abs() < 1e-6 * after.max(1.0));
    }

    /// Validation at several turns of the windows is the mean of the evaluations at
    /// each turn (scored as `kigan eval --rotate` scores them); no turn is the
    /// windows as recorded.
    #[test]
    fn validation_at_turns_is_the_mean_over_them() {
        use kigan_data::AgentClass;
        use kigan_data::window::{AgentState, Assembler, FrameData, WindowConfig};
        // Two cars crossing at right angles, 3 observed and 2 future frames.
        let frames: Vec<FrameData> = (0..8u32)
            .map(|f| {
                let t = f as f32;
                let car = |id, x: f32, y: f32, vx, vy| AgentState {
                    id,
                    class: AgentClass::Car,
                    x,
                    y,
                    vx,
                    vy,
                    ax: 0.0,
                    ay: 0.0,
                    length: 4.0,
                    width: 2.0,
                };
                FrameData {
                    frame: f,
                    timestamp_ms: f64::from(f) * 100.0,
                    phase: 1,
                    agents: vec![
                        car(1, t, 0.2 * t * t, 10.0, 4.0 * t),
                        car(2, 3.0, 8.0 - 1.5 * t, 0.0, -15.0),
                    ],
                }
            })
            .collect();
        let wc = WindowConfig {
            obs_len: 3,
            pred_len: 2,
            stride: 1,
            with_future: true,
            ..WindowConfig::default()
        };
        let windows = Assembler::run_all(wc, &frames).unwrap().0;
        assert!(windows.len() >= 2);
        let mut mc = KiGanConfig::small();
        mc.obs_len = 3;
        mc.pred_len = 2;
        let trainer = |val_rotate: Vec<f32>| {
            let cfg = TrainConfig {
                k_val: 4,
                val_rotate,
                ..TrainConfig::default()
            };
            GanTrainer::<AB>::new(mc.clone(), cfg, None, Default::default()).unwrap()
        };
        let plain = trainer(Vec::new()).validate(&windows).unwrap();
        let at = |deg: f32| trainer(vec![deg]).validate(&windows).unwrap();
        let (a0, a40) = (at(0.0), at(40.0));
        assert_eq!(plain, a0, "a turn of 0 is the windows as recorded");
        assert!(
            (a40.ade - a0.ade).abs() > 1e-6,
            "the model is not rotation-invariant"
        );
        let both = trainer(vec![0.0, 40.0]).validate(&windows).unwrap();
        for (m, x, y) in [
            (both.ade, a0.ade, a40.ade),
            (both.fde, a0.fde, a40.fde),
            (both.scene_ade, a0.scene_ade, a40.scene_ade),
            (both.scene_fde, a0.scene_fde, a40.scene_fde),
        ] {
            assert!((m - (x + y) / 2.0).abs() < 1e-9, "{m} vs {x}, {y}");
        }
    }
}
