//! Cross-backend check: the same weights, batch and noise must give the same forecasts
//! on every backend we serve from (ndarray on CPU, CUDA on the GPU machine).
//!
//! [`backend_agreement`] is generic so that it is exercised on CPU in the ordinary
//! test run (ndarray against ndarray); the CUDA comparison is the
//! `#[cfg(feature = "cuda")]` test below, run on a GPU machine with
//! `cargo test -p kigan-model --features cuda agreement`.

use burn::module::Module;
use burn::record::{FullPrecisionSettings, NamedMpkBytesRecorder, Recorder};
use burn::tensor::{Tensor, TensorData, backend::Backend};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, StandardNormal};

use super::ModelError;
use super::batch::{BatchError, HostBatch, SceneBatch};
use super::config::KiGanConfig;

/// Result of a comparison.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Agreement {
    /// `max |a − b|` over all forecast coordinates (m).
    pub max_abs: f32,
    /// `max |a − b| / max(1, |a|)`: relative error, absolute below 1 m.
    pub max_rel: f32,
    /// Number of compared values.
    pub values: usize,
}

/// Why a comparison could not run.
#[derive(Debug, thiserror::Error)]
pub enum AgreementError {
    /// Model construction or forward failed.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// The batch is invalid.
    #[error(transparent)]
    Batch(#[from] BatchError),
    /// Moving the weights between backends failed.
    #[error("weights transfer: {0}")]
    Record(String),
    /// Reading a result back failed.
    #[error("readback: {0}")]
    Readback(String),
}

fn forecast<B: Backend>(
    model: &super::KiGan<B>,
    host: &HostBatch,
    noise: &[f32],
    k: usize,
    z: usize,
    device: &B::Device,
) -> Result<Vec<f32>, AgreementError> {
    let batch = SceneBatch::<B>::from_host(host, device)?;
    let noise = Tensor::<B, 4>::from_data(
        TensorData::new(noise.to_vec(), [k, host.scenes, host.agents, z]),
        device,
    );
    let out = model.forward(&batch, noise)?;
    out.positions
        .into_data()
        .to_vec::<f32>()
        .map_err(|e| AgreementError::Readback(format!("{e:?}")))
}

/// Builds a model from `config` on backend `B1` (weights drawn there), copies the
/// weights to `B2` through a full-precision record, runs both on `host` with the same
/// `K` noise samples (seeded by `seed`) and compares the forecasts.
pub fn backend_agreement<B1: Backend, B2: Backend>(
    config: &KiGanConfig,
    host: &HostBatch,
    k: usize,
    seed: u64,
    d1: &B1::Device,
    d2: &B2::Device,
) -> Result<Agreement, AgreementError> {
    let m1 = config.init::<B1>(d1)?;
    let recorder = NamedMpkBytesRecorder::<FullPrecisionSettings>::default();
    let bytes = Recorder::<B1>::record(&recorder, m1.clone().into_record(), ())
        .map_err(|e| AgreementError::Record(e.to_string()))?;
    let record = Recorder::<B2>::load(&recorder, bytes, d2)
        .map_err(|e| AgreementError::Record(e.to_string()))?;
    let m2 = config.init::<B2>(d2)?.load_record(record);

    let z = config.noise_dim;
    let mut rng = StdRng::seed_from_u64(seed);
    let noise: Vec<f32> = (0..k * host.scenes * host.agents * z)
        .map(|_| StandardNormal.sample(&mut rng))
        .collect();
    let a = forecast(&m1, host, &noise, k, z, d1)?;
    let b = forecast(&m2, host, &noise, k, z, d2)?;
    let (mut max_abs, mut max_rel) = (0.0f32, 0.0f32);
    for (x, y) in a.iter().zip(&b) {
        let d = (x - y).abs();
        max_abs = max_abs.max(d);
        max_rel = max_rel.max(d / x.abs().max(1.0));
    }
    if a.len() != b.len() || a.iter().chain(&b).any(|v| !v.is_finite()) {
        max_abs = f32::INFINITY;
        max_rel = f32::INFINITY;
    }
    Ok(Agreement {
        max_abs,
        max_rel,
        values: a.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::generator::tests::{synthetic_batch, test_config};
    use burn::backend::NdArray;

    #[test]
    fn same_backend_agrees_exactly() {
        let cfg = test_config().with_pool_every_step(true);
        let host = synthetic_batch(&[4, 2], 4, cfg.obs_len, 3);
        let r = backend_agreement::<NdArray, NdArray>(
            &cfg,
            &host,
            3,
            1,
            &Default::default(),
            &Default::default(),
        )
        .expect("runs");
        assert_eq!(r.max_abs, 0.0);
        assert!(r.values > 0);
    }

    /// ndarray vs CUDA within 1e-4 relative, for the default and the small config,
    /// pooling once and at every step, at exact matmul precision (the default of every
    /// CUDA inference path). Needs a CUDA device.
    #[cfg(feature = "cuda")]
    #[test]
    fn ndarray_and_cuda_agree() {
        use burn::backend::Cuda;
        crate::set_matmul_precision::<Cuda>(crate::MatmulPrecision::Exact);
        for cfg in [
            KiGanConfig::new(),
            KiGanConfig::new().with_pool_every_step(true),
            test_config(),
            test_config()
                .with_pooling(crate::Pooling::SocialLstm)
                .with_pool_every_step(true),
        ] {
            // 2 scenes × 40 agents: shapes at which the autotuner picks tensor cores.
            let host = synthetic_batch(&[40, 23], 40, cfg.obs_len, 11);
            let r = backend_agreement::<NdArray, Cuda>(
                &cfg,
                &host,
                4,
                2,
                &Default::default(),
                &Default::default(),
            )
            .expect("runs");
            assert!(r.max_rel <= 1e-4, "{cfg}: {r:?}");
        }
    }
}
