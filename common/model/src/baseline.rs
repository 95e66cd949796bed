//! Physics baselines and the prediction interface they share with the model.
//!
//! Every forecast table needs the constant-velocity (CV) and constant-acceleration (CA)
//! rows, and the evaluation and the live pipeline should not care whether a forecast
//! comes from a network or a formula: hence the [`Predictor`] trait over host data,
//! implemented by [`ConstantVelocity`], [`ConstantAcceleration`] and [`KiGanPredictor`].

use burn::tensor::backend::Backend;
use burn::tensor::{Tensor, TensorData};
use rand::rngs::StdRng;

use super::ModelError;
use super::batch::{BatchError, HostBatch, SceneBatch};
use super::generator::{GeneratorOutput, KiGan, keyed_noise};

/// Forecast on the host: `positions` is `[K, B, A, P, 2]` row-major absolute metres,
/// zeros for padding slots.
#[derive(Debug, Clone, PartialEq)]
pub struct HostPrediction {
    /// `K`.
    pub k: usize,
    /// `B`.
    pub scenes: usize,
    /// `A`.
    pub agents: usize,
    /// `P`.
    pub pred_len: usize,
    /// `[K,B,A,P,2]`.
    pub positions: Vec<f32>,
}

impl HostPrediction {
    /// Position of sample `k`, slot `(b, a)`, step `t`.
    ///
    /// # Panics
    /// If an index is out of range.
    pub fn at(&self, k: usize, b: usize, a: usize, t: usize) -> [f32; 2] {
        let i = (((k * self.scenes + b) * self.agents + a) * self.pred_len + t) * 2;
        [self.positions[i], self.positions[i + 1]]
    }
}

/// Why a prediction failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PredictError {
    /// The input batch is invalid.
    #[error(transparent)]
    Batch(#[from] BatchError),
    /// The model rejected its arguments.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// `K` must be at least 1.
    #[error("at least one sample (K ≥ 1) is needed")]
    NoSamples,
    /// The observation window does not match what the predictor was built for.
    #[error("batch has obs_len {got}, the predictor expects {expected}")]
    ObsLen {
        /// What the predictor was built for.
        expected: usize,
        /// What the batch has.
        got: usize,
    },
    /// Reading the result back from the device failed.
    #[error("reading the forecast back from the device failed: {0}")]
    Readback(String),
}

/// Anything that turns observed scenes into `K` forecasts per agent.
pub trait Predictor {
    /// Short name for tables ("CV", "CA", "KI-GAN").
    fn name(&self) -> &str;
    /// `P`.
    fn pred_len(&self) -> usize;
    /// `K` forecasts per agent; deterministic predictors repeat the same one `K` times.
    fn predict(&self, batch: &HostBatch, k: usize) -> Result<HostPrediction, PredictError>;
}

/// Step `t` (0-based: `t + 1` periods of `dt` s ahead) of the CV (`accel` 0) or CA
/// (`accel` 1) extrapolation from the last observed position `xy` and motion
/// `[vx, vy, ax, ay]`: `p_T + v_T·τ + ½·accel·a_T·τ²` with `τ = (t + 1)·dt`, in f32.
///
/// The one formula behind [`ConstantVelocity`], [`ConstantAcceleration`], the live
/// pipeline's model version 0 and the metrics stage's shadow constant-velocity score,
/// so that all of them produce the same bits for the same state.
pub fn extrapolate_step(xy: [f32; 2], motion: [f32; 4], t: usize, dt: f32, accel: f32) -> [f32; 2] {
    let [x, y] = xy;
    let [vx, vy, ax, ay] = motion;
    let tau = (t + 1) as f32 * dt;
    [
        x + vx * tau + 0.5 * accel * ax * tau * tau,
        y + vy * tau + 0.5 * accel * ay * tau * tau,
    ]
}

/// [`extrapolate_step`] of the constant-velocity baseline from the last observed
/// position `xy` and velocity `v` (the acceleration does not enter).
pub fn constant_velocity_step(xy: [f32; 2], v: [f32; 2], t: usize, dt: f32) -> [f32; 2] {
    extrapolate_step(xy, [v[0], v[1], 0.0, 0.0], t, dt, 0.0)
}

/// Shared body of the CV and CA extrapolations:
/// `p(τ) = p_T + v_T·τ + ½·accel·a_T·τ²` with `τ = t·dt`, `t = 1..=P`.
fn extrapolate(
    batch: &HostBatch,
    k: usize,
    pred_len: usize,
    dt: f32,
    accel: f32,
) -> Result<HostPrediction, PredictError> {
    batch.validate()?;
    if k == 0 {
        return Err(PredictError::NoSamples);
    }
    let (b, a, p) = (batch.scenes, batch.agents, pred_len);
    let mut one = vec![0.0f32; b * a * p * 2];
    for bi in 0..b {
        for ai in 0..a {
            if batch.mask[bi * a + ai] == 0.0 {
                continue;
            }
            let xy = batch.last_xy(bi, ai);
            let motion = batch.last_motion(bi, ai);
            for t in 0..p {
                let i = ((bi * a + ai) * p + t) * 2;
                [one[i], one[i + 1]] = extrapolate_step(xy, motion, t, dt, accel);
            }
        }
    }
    let positions = one.repeat(k);
    Ok(HostPrediction {
        k,
        scenes: b,
        agents: a,
        pred_len: p,
        positions,
    })
}

/// Constant velocity: last observed position + last observed (vx, vy) × elapsed time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConstantVelocity {
    /// `P`.
    pub pred_len: usize,
    /// Seconds per step (0.1 for SinD).
    pub dt: f32,
}

impl Predictor for ConstantVelocity {
    fn name(&self) -> &str {
        "CV"
    }
    fn pred_len(&self) -> usize {
        self.pred_len
    }
    fn predict(&self, batch: &HostBatch, k: usize) -> Result<HostPrediction, PredictError> {
        extrapolate(batch, k, self.pred_len, self.dt, 0.0)
    }
}

/// Constant acceleration: CV plus ½ · last observed (ax, ay) × elapsed time².
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConstantAcceleration {
    /// `P`.
    pub pred_len: usize,
    /// Seconds per step.
    pub dt: f32,
}

impl Predictor for ConstantAcceleration {
    fn name(&self) -> &str {
        "CA"
    }
    fn pred_len(&self) -> usize {
        self.pred_len
    }
    fn predict(&self, batch: &HostBatch, k: usize) -> Result<HostPrediction, PredictError> {
        extrapolate(batch, k, self.pred_len, self.dt, 1.0)
    }
}

/// The generator behind the [`Predictor`] interface. [`Predictor::predict`] draws the
/// noise with [`keyed_noise`] from `seed` and the scenes' keys, so a scene always gets
/// the same samples, whatever batch it is served in.
#[derive(Debug, Clone)]
pub struct KiGanPredictor<B: Backend> {
    /// The generator.
    pub model: KiGan<B>,
    /// Where it runs.
    pub device: B::Device,
    /// Noise seed of every call.
    pub seed: u64,
    /// The observation length the model was trained for.
    pub obs_len: usize,
}

impl<B: Backend> KiGanPredictor<B> {
    fn check(&self, batch: &HostBatch, k: usize) -> Result<(), PredictError> {
        if k == 0 {
            return Err(PredictError::NoSamples);
        }
        if batch.obs_len != self.obs_len {
            return Err(PredictError::ObsLen {
                expected: self.obs_len,
                got: batch.obs_len,
            });
        }
        Ok(())
    }

    fn read_back(
        &self,
        batch: &HostBatch,
        k: usize,
        out: GeneratorOutput<B>,
    ) -> Result<HostPrediction, PredictError> {
        let positions = out
            .positions
            .into_data()
            .to_vec::<f32>()
            .map_err(|e| PredictError::Readback(format!("{e:?}")))?;
        Ok(HostPrediction {
            k,
            scenes: batch.scenes,
            agents: batch.agents,
            pred_len: self.model.pred_len,
            positions,
        })
    }

    /// Like [`Predictor::predict`] but with noise drawn from the caller's RNG for the
    /// whole `[K, B, A, Z]` batch (so the samples depend on the batch layout).
    pub fn predict_with_rng(
        &self,
        batch: &HostBatch,
        k: usize,
        rng: &mut StdRng,
    ) -> Result<HostPrediction, PredictError> {
        self.check(batch, k)?;
        let scene = SceneBatch::<B>::from_host(batch, &self.device)?;
        let out = self.model.sample(&scene, k, rng)?;
        self.read_back(batch, k, out)
    }
}

impl<B: Backend> Predictor for KiGanPredictor<B> {
    fn name(&self) -> &str {
        "KI-GAN"
    }
    fn pred_len(&self) -> usize {
        self.model.pred_len
    }
    fn predict(&self, batch: &HostBatch, k: usize) -> Result<HostPrediction, PredictError> {
        self.check(batch, k)?;
        let scene = SceneBatch::<B>::from_host(batch, &self.device)?;
        let shape = [k, batch.scenes, batch.agents, self.model.noise_dim];
        let noise = Tensor::from_data(
            TensorData::new(
                keyed_noise(
                    batch,
                    k,
                    self.model.noise_dim,
                    self.model.noise_mix(),
                    self.seed,
                ),
                shape,
            ),
            &self.device,
        );
        let out = self.model.forward(&scene, noise)?;
        self.read_back(batch, k, out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::generator::tests::{synthetic_batch, test_config};
    use burn::backend::NdArray;

    #[test]
    fn cv_and_ca_extrapolate_the_last_state() {
        let mut h = HostBatch::zeroed(1, 2, 3);
        // Slot 0 real: last position (1, 2), v = (10, 0), a = (0, 2). Slot 1 padding.
        let last = 2;
        h.obs_xy[last * 2..last * 2 + 2].copy_from_slice(&[1.0, 2.0]);
        h.obs_motion[last * 4..last * 4 + 4].copy_from_slice(&[10.0, 0.0, 0.0, 2.0]);
        h.mask[0] = 1.0;
        let cv = ConstantVelocity {
            pred_len: 4,
            dt: 0.1,
        }
        .predict(&h, 2)
        .expect("valid");
        assert_eq!(
            (cv.k, cv.scenes, cv.agents, cv.pred_len, cv.positions.len()),
            (2, 1, 2, 4, 32)
        );
        let close =
            |p: [f32; 2], q: [f32; 2]| (p[0] - q[0]).abs() < 1e-5 && (p[1] - q[1]).abs() < 1e-5;
        assert!(close(cv.at(0, 0, 0, 0), [2.0, 2.0]));
        assert!(close(cv.at(1, 0, 0, 3), [5.0, 2.0]));
        assert_eq!(cv.at(0, 0, 1, 2), [0.0, 0.0]);
        let ca = ConstantAcceleration {
            pred_len: 4,
            dt: 0.1,
        }
        .predict(&h, 1)
        .expect("valid");
        assert!(close(ca.at(0, 0, 0, 3), [5.0, 2.0 + 0.5 * 2.0 * 0.16]));
        assert_eq!(
            ConstantVelocity {
                pred_len: 4,
                dt: 0.1
            }
            .predict(&h, 0),
            Err(PredictError::NoSamples)
        );
        let mut bad = h.clone();
        bad.obs_xy[0] = f32::NAN;
        assert!(matches!(
            ConstantAcceleration {
                pred_len: 4,
                dt: 0.1
            }
            .predict(&bad, 1),
            Err(PredictError::Batch(_))
        ));
    }

    /// The per-step function is the batch baseline, bit for bit, whatever the
    /// acceleration (which CV ignores).
    #[test]
    fn the_step_function_is_the_batch_baseline() {
        let mut h = HostBatch::zeroed(1, 1, 2);
        h.obs_xy[2..4].copy_from_slice(&[3.25, -7.5]);
        h.obs_motion[4..8].copy_from_slice(&[1.3, -0.7, -2.0, 0.9]);
        h.mask[0] = 1.0;
        let cv = ConstantVelocity {
            pred_len: 12,
            dt: 0.1001,
        }
        .predict(&h, 1)
        .expect("valid");
        for t in 0..12 {
            assert_eq!(
                cv.at(0, 0, 0, t),
                constant_velocity_step([3.25, -7.5], [1.3, -0.7], t, 0.1001)
            );
        }
    }

    #[test]
    fn model_predictor_is_deterministic_and_shaped_like_the_baselines() {
        let cfg = test_config();
        let dev = Default::default();
        let model = cfg.init::<NdArray>(&dev).expect("config");
        let p = KiGanPredictor {
            model,
            device: dev,
            seed: 5,
            obs_len: cfg.obs_len,
        };
        let h = synthetic_batch(&[2, 3], 3, cfg.obs_len, 1);
        let x = p.predict(&h, 3).expect("predict");
        let y = p.predict(&h, 3).expect("predict");
        assert_eq!(x, y);
        let cv = ConstantVelocity {
            pred_len: cfg.pred_len,
            dt: 0.1,
        }
        .predict(&h, 3)
        .expect("cv");
        assert_eq!(
            (x.k, x.scenes, x.agents, x.pred_len, x.positions.len()),
            (cv.k, cv.scenes, cv.agents, cv.pred_len, cv.positions.len())
        );
        let short = synthetic_batch(&[2], 2, cfg.obs_len - 1, 1);
        assert!(matches!(
            p.predict(&short, 1),
            Err(PredictError::ObsLen { .. })
        ));
    }

    /// A scene's samples do not depend on the batch it is served in: alone, next to
    /// another scene, padded wider; they do depend on its key and the seed.
    #[test]
    fn keyed_samples_are_independent_of_the_batch() {
        let cfg = test_config();
        let device = Default::default();
        let predictor = KiGanPredictor::<NdArray> {
            model: cfg.init::<NdArray>(&device).expect("init"),
            device,
            seed: 9,
            obs_len: cfg.obs_len,
        };
        let k = 4;
        // Scene 0 has 3 real agents; scene 1 has 5 (so scene 0 gets padded to 5).
        let mut pair = synthetic_batch(&[3, 5], 5, cfg.obs_len, 21);
        pair.noise_keys = vec![100, 200];
        let mut alone = synthetic_batch(&[3], 3, cfg.obs_len, 21);
        alone.noise_keys = vec![100];
        let both = predictor.predict(&pair, k).expect("pair");
        let one = predictor.predict(&alone, k).expect("alone");
        for s in 0..k {
            for a in 0..3 {
                for t in 0..cfg.pred_len {
                    let (x, y) = (both.at(s, 0, a, t), one.at(s, 0, a, t));
                    assert!(
                        (x[0] - y[0]).abs() < 1e-5 && (x[1] - y[1]).abs() < 1e-5,
                        "sample {s} agent {a} step {t}: {x:?} vs {y:?}"
                    );
                }
            }
        }
        // The samples differ among themselves, and another key gives other samples.
        assert_ne!(
            one.at(0, 0, 0, cfg.pred_len - 1),
            one.at(1, 0, 0, cfg.pred_len - 1)
        );
        alone.noise_keys = vec![101];
        let other = predictor.predict(&alone, k).expect("other key");
        assert_ne!(other.positions, one.positions);
    }
}
