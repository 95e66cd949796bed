//! A probe of how far a checkpoint is from rotation equivariance on ETH/UCY, and
//! whether enforcing it at test time pays: each scene is forecast R times, turned by
//! 360°/R·i about its agents' mean last observed position (the trainer's transform),
//! and the forecasts turned back and averaged sample by sample (the same noise in every
//! turn; `average`), or only the deterministic part that
//! does not turn with the scene is taken off (`unbias`: D_z(x) − (D_0(x) − E_0(x)), with
//! D_0 the forecast at zero noise and E_0 its average over the turns). Prints per agent
//! and per scene minADE / minFDE (K = 20) and the standing agents' minADE.
//!
//! ```sh
//! cargo run --release -p kigan-pipeline --example rotation_average -- \
//!     models/eth-ucy-zara2 zara2 1.5 2 average
//! ```
use anyhow::{Context, Result, bail};
use burn::backend::NdArray;
use kigan_model::baseline::{HostPrediction, KiGanPredictor, PredictError, Predictor};
use kigan_model::batch::HostBatch;
use kigan_model::checkpoint::{ServeOverrides, load_served};
use kigan_model::eval::{EvalConfig, evaluate_windows};
use kigan_model::transform::{SceneTransform, transform_scenes};
use kigan_pipeline::evaluate::{EvalData, Protocol, load_windows};
use std::path::PathBuf;

type B = NdArray<f32>;

#[derive(Clone, Copy, PartialEq)]
enum Mode {
    Average,
    Unbias,
}

struct Turned<'a> {
    model: &'a dyn Predictor,
    zero_noise: &'a dyn Predictor,
    turns: usize,
    mode: Mode,
}

/// Each scene of `batch` turned by `angle` about its agents' mean last observed position
/// (the trainer's and `kigan eval --rotate`'s transform).
fn turned(batch: &HostBatch, angle: f32) -> HostBatch {
    let mut b = batch.clone();
    let tr = vec![SceneTransform { angle, scale: 1.0 }; b.scenes];
    transform_scenes(&mut b, &mut [], 0, &tr);
    b
}

/// `f` (`[K,B,A,P,2]` forecasts of the scenes of `turned`) turned back.
fn turn_back(turned: &HostBatch, angle: f32, f: &mut HostPrediction) {
    // The centre is the same before and after any turn about it, so the inverse is a
    // turn by −angle of the turned scene (whose copy turns along and is thrown away);
    // the forecasts ride along as its "truth", one sample at a time.
    let tr = vec![
        SceneTransform {
            angle: -angle,
            scale: 1.0
        };
        turned.scenes
    ];
    let per_sample = turned.scenes * turned.agents * f.pred_len * 2;
    let mut scratch = turned.clone();
    for sample in f.positions.chunks_mut(per_sample) {
        transform_scenes(&mut scratch, sample, f.pred_len, &tr);
    }
}

/// The average over the turns of R⁻¹·forecast(R·x), `[K,B,A,P,2]`.
fn average(
    p: &dyn Predictor,
    batch: &HostBatch,
    k: usize,
    turns: usize,
) -> Result<HostPrediction, PredictError> {
    let mut acc: Option<HostPrediction> = None;
    for i in 0..turns {
        let angle = std::f32::consts::TAU * i as f32 / turns as f32;
        let b = turned(batch, angle);
        let mut f = p.predict(&b, k)?;
        turn_back(&b, angle, &mut f);
        match &mut acc {
            None => acc = Some(f),
            Some(a) => a
                .positions
                .iter_mut()
                .zip(&f.positions)
                .for_each(|(x, y)| *x += y),
        }
    }
    let mut a = acc.expect("at least one turn");
    a.positions.iter_mut().for_each(|x| *x /= turns as f32);
    Ok(a)
}

impl Predictor for Turned<'_> {
    fn name(&self) -> &str {
        "turned"
    }
    fn pred_len(&self) -> usize {
        self.model.pred_len()
    }
    fn predict(&self, batch: &HostBatch, k: usize) -> Result<HostPrediction, PredictError> {
        if self.mode == Mode::Average {
            return average(self.model, batch, k, self.turns);
        }
        let mut out = self.model.predict(batch, k)?;
        let d0 = self.zero_noise.predict(batch, 1)?;
        let e0 = average(self.zero_noise, batch, 1, self.turns)?;
        let (a, p) = (batch.agents, out.pred_len);
        for kk in 0..k {
            for b in 0..batch.scenes {
                for ag in 0..a {
                    for step in 0..p {
                        let i = (((kk * batch.scenes + b) * a + ag) * p + step) * 2;
                        let j = ((b * a + ag) * p + step) * 2;
                        for c in 0..2 {
                            // The part of D_0 that does not turn with the scene (absolute
                            // positions: the last observed one cancels).
                            out.positions[i + c] -= d0.positions[j + c] - e0.positions[j + c];
                        }
                    }
                }
            }
        }
        Ok(out)
    }
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [dir, scene, noise, turns, mode] = args.as_slice() else {
        bail!("usage: rotation_average CHECKPOINT SCENE NOISE_SCALE TURNS average|unbias");
    };
    let noise: f64 = noise.parse().context("noise scale")?;
    let turns: usize = turns.parse().context("turns")?;
    let mode = match mode.as_str() {
        "average" => Mode::Average,
        "unbias" => Mode::Unbias,
        m => bail!("mode {m}: average or unbias"),
    };
    let root = std::env::var_os("KIGAN_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("../shared/data"))
        .join("eth_ucy");
    let data = EvalData::EthScene {
        root,
        scene: scene.clone(),
    };
    let (windows, dt, name) = load_windows(&data, 8, 12, 1, Protocol::Standard)?;
    let device = Default::default();
    let load = |s: f64| -> Result<KiGanPredictor<B>> {
        let (model, cfg) = load_served::<B>(
            dir,
            ServeOverrides {
                neighbours: None,
                noise_scale: Some(s),
                cv_sample: None,
            },
            &device,
        )?;
        Ok(KiGanPredictor {
            model,
            device,
            seed: 0,
            obs_len: cfg.obs_len,
        })
    };
    let (model, zero_noise) = (load(noise)?, load(0.0)?);
    let p = Turned {
        model: &model,
        zero_noise: &zero_noise,
        turns: turns.max(1),
        mode,
    };
    let cfg = EvalConfig {
        obs_len: 8,
        pred_len: 12,
        stride: 1,
        k: 20,
        batch: 64,
        dt_s: Some(dt),
        transform: None,
    };
    let r = evaluate_windows(&p, &windows, &cfg, &name)?;
    let standing = r.by_manoeuvre.get("standing").map_or(f64::NAN, |e| e.ade);
    println!(
        "{scene} noise ×{noise} turns {turns} {}: per agent {:.3} / {:.3}, per scene {:.3} / {:.3}, standing {:.3}",
        args[4], r.ade, r.fde, r.scene_ade, r.scene_fde, standing
    );
    Ok(())
}
