//! The KI-GAN generator as a [`Forecaster`] of the infer stage, and the loading of a
//! checkpoint into one: load, validate against the stage (observation and prediction
//! lengths, frame period), warm up, and only then hand it over.
//!
//! Windows are converted to the model's host layout exactly as offline evaluation
//! converts its windows (same agent order, same noise key = anchor frame and part), so
//! the live pipeline's forecasts are `kigan eval`'s forecasts.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use burn::tensor::backend::Backend;

use kigan_data::AgentClass;
use kigan_model::store::{CkptDirError, LATEST, META};
use kigan_model::{
    AgentTrack, HostBatch, HostScene, KiGanPredictor, PredictError, Predictor, ServeOverrides,
    ServedModelError, load_served, scene_key,
};
use kigan_wire::msg::{MAX_K, Prediction, Window};

use super::{ForecastError, Forecaster, check_args};

/// What the stage needs a checkpoint to match.
#[derive(Debug, Clone)]
pub struct ModelSpec {
    /// A checkpoint root (watched through its `latest` pointer) or one checkpoint folder
    /// (holding `config.json`; loaded once).
    pub source: PathBuf,
    /// `cpu` or `cuda`.
    pub device: String,
    /// Noise seed (with each window's key it fixes the samples).
    pub seed: u64,
    /// Observed frames of the windows the stage serves: learned from the first window
    /// or the first checkpoint taken into service, whichever comes first, and then
    /// required of every later one.
    pub obs_len: ObsLen,
    /// Predicted frames the stage publishes.
    pub pred_len: usize,
    /// Seconds per data frame.
    pub dt_s: f64,
    /// Samples per agent (for the warm-up call).
    pub k: usize,
    /// Matrix-product precision on the GPU (see `kigan_model::precision`).
    pub matmul: kigan_model::MatmulPrecision,
    /// Pool over each agent's this many nearest agents (`None`: as the checkpoint
    /// says; see `KiGanConfig::pool_neighbours`).
    pub neighbours: Option<usize>,
    /// The most windows the stage forecasts in one batch (the scene counts warmed up on
    /// a GPU, see [`ModelForecaster::with_shape_buckets`]).
    pub max_batch: usize,
}

/// The observed frames of the windows an infer stage serves. No flag sets it: the
/// geometry is the windows' (their header's `obs_len`) and the checkpoints' (their
/// configuration's), so it is learned from whichever the stage meets first and then
/// held, shared by the stage loop and the checkpoint loader thread. Clones share it.
#[derive(Debug, Clone, Default)]
pub struct ObsLen(Arc<AtomicUsize>);

impl ObsLen {
    /// Not known yet.
    pub fn unknown() -> ObsLen {
        ObsLen::default()
    }

    /// Known from the start (a stage or a test that fixes it).
    pub fn known(n: usize) -> ObsLen {
        ObsLen(Arc::new(AtomicUsize::new(n)))
    }

    /// The held value; `None` before the first window or checkpoint.
    pub fn get(&self) -> Option<usize> {
        match self.0.load(Ordering::Acquire) {
            0 => None,
            n => Some(n),
        }
    }

    /// Holds `n` if nothing is held yet; returns what is held afterwards (`n`, or the
    /// value an earlier window or checkpoint set).
    pub fn pin(&self, n: usize) -> usize {
        match self
            .0
            .compare_exchange(0, n, Ordering::AcqRel, Ordering::Acquire)
        {
            Ok(_) => n,
            Err(held) => held,
        }
    }
}

/// Why a checkpoint was not taken into service.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    #[error("checkpoint {path}: {source}")]
    Weights {
        path: PathBuf,
        #[source]
        source: ServedModelError,
    },
    #[error("checkpoint folder {0}")]
    Dir(#[from] CkptDirError),
    #[error(
        "checkpoint {path}: the model has {what} {model}, the stage serves {stage} (start the stage with matching settings)"
    )]
    Mismatch {
        path: PathBuf,
        what: &'static str,
        model: String,
        stage: String,
    },
    #[error("checkpoint {path}: the warm-up forecast of {agents} agents failed: {source}")]
    Warmup {
        path: PathBuf,
        agents: usize,
        #[source]
        source: PredictError,
    },
    #[error("checkpoint {path}: the warm-up forecast is not finite")]
    NotFinite { path: PathBuf },
    #[error("checkpoint {path}: device {device:?} is not available in this build{hint}")]
    Device {
        path: PathBuf,
        device: String,
        hint: &'static str,
    },
}

/// A checkpoint on disk: its version, folder and validation minADE.
#[derive(Debug, Clone, PartialEq)]
pub struct Candidate {
    pub version: u64,
    pub dir: PathBuf,
    /// `val_ade` of its `meta.json` (`None`: not recorded, or unreadable).
    pub val_ade: Option<f64>,
}

/// The validation minADE a checkpoint folder's `meta.json` records. Read leniently
/// (only that field), so that metadata written by another trainer version still
/// gives its score; `None` when absent, null, not finite or unreadable.
pub fn val_ade(dir: &Path) -> Option<f64> {
    let text = std::fs::read_to_string(dir.join(META)).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    v.get("val_ade")?.as_f64().filter(|x| x.is_finite())
}

/// The checkpoint `source` offers now: a single checkpoint folder (version from its
/// `meta.json`, else 1), or the target of a root's `latest` pointer (`None` before the
/// first checkpoint).
pub fn candidate(source: &Path) -> Result<Option<Candidate>, LoadError> {
    Ok(
        kigan_model::store::resolve(source, &[LATEST])?.map(|(version, dir)| Candidate {
            version,
            val_ade: val_ade(&dir),
            dir,
        }),
    )
}

/// Whether `source` is one fixed checkpoint (nothing to watch).
pub fn is_single(source: &Path) -> bool {
    source.join(kigan_model::checkpoint::CONFIG_FILE).is_file()
}

/// Smallest agent width of a padded GPU batch.
const MIN_AGENT_BUCKET: usize = 8;
/// Agent widths warmed up at load on a GPU (wider scenes compile on first use).
const WARM_AGENT_BUCKETS: usize = 64;
/// Agent widths warmed up for batches of several scenes (a batch's width is its widest
/// scene's; wider batches compile on first use).
const WARM_BATCH_AGENT_BUCKETS: usize = 32;

/// The padded width for `n`: the next power of two, at least [`MIN_AGENT_BUCKET`].
pub fn agent_bucket(n: usize) -> usize {
    n.max(1).next_power_of_two().max(MIN_AGENT_BUCKET)
}

/// KI-GAN serving forecasts.
pub struct ModelForecaster<B: Backend> {
    predictor: KiGanPredictor<B>,
    version: u64,
    dir: PathBuf,
    /// Pad batches to power-of-two scene counts and agent widths (see
    /// [`ModelForecaster::with_shape_buckets`]).
    shape_buckets: bool,
}

impl<B: Backend> std::fmt::Debug for ModelForecaster<B> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ModelForecaster")
            .field("version", &self.version)
            .field("dir", &self.dir)
            .finish()
    }
}

impl<B: Backend> ModelForecaster<B> {
    /// Loads checkpoint `c`, checks it against `spec` and runs one warm-up forecast.
    pub fn load(c: &Candidate, spec: &ModelSpec, device: B::Device) -> Result<Self, LoadError> {
        let path = c.dir.clone();
        let (model, cfg) = load_served::<B>(
            &path,
            ServeOverrides {
                neighbours: spec.neighbours,
                ..ServeOverrides::default()
            },
            &device,
        )
        .map_err(|source| LoadError::Weights {
            path: path.clone(),
            source,
        })?;
        let mismatch = |what, model: String, stage: String| LoadError::Mismatch {
            path: path.clone(),
            what,
            model,
            stage,
        };
        let obs_mismatch = |held: usize| {
            mismatch(
                "obs_len",
                cfg.obs_len.to_string(),
                format!("windows of {held} observed frames"),
            )
        };
        if let Some(held) = spec.obs_len.get().filter(|&h| h != cfg.obs_len) {
            return Err(obs_mismatch(held));
        }
        if cfg.pred_len != spec.pred_len {
            return Err(mismatch(
                "pred_len",
                cfg.pred_len.to_string(),
                spec.pred_len.to_string(),
            ));
        }
        if (cfg.dt - spec.dt_s).abs() > 1e-6 * spec.dt_s.max(1e-9) {
            return Err(mismatch(
                "frame period (s)",
                cfg.dt.to_string(),
                spec.dt_s.to_string(),
            ));
        }
        let f = ModelForecaster {
            predictor: KiGanPredictor {
                model,
                device,
                seed: spec.seed,
                obs_len: cfg.obs_len,
            },
            version: c.version,
            dir: path.clone(),
            shape_buckets: false,
        };
        // Warm-up: one small forecast off the hot path (on a GPU this compiles the
        // kernels), which also proves that every tensor loaded into a working model.
        let mut warm = HostBatch::zeroed(1, 2, cfg.obs_len);
        for t in 0..cfg.obs_len {
            warm.obs_xy[t * 2] = t as f32 * 0.5;
            warm.obs_motion[t * 4] = 5.0;
        }
        warm.mask[0] = 1.0;
        let out = f
            .predictor
            .predict(&warm, spec.k.clamp(1, MAX_K))
            .map_err(|source| LoadError::Warmup {
                path: path.clone(),
                agents: warm.agents,
                source,
            })?;
        if out.positions.iter().any(|v| !v.is_finite()) {
            return Err(LoadError::NotFinite { path });
        }
        // A window may have set the geometry while this one loaded.
        match spec.obs_len.pin(cfg.obs_len) {
            held if held == cfg.obs_len => Ok(f),
            held => Err(obs_mismatch(held)),
        }
    }

    /// The `(scenes, agents)` a batch of `scenes` scenes, the widest with `widest`
    /// agents, is padded to.
    pub fn batch_shape(&self, scenes: usize, widest: usize) -> (usize, usize) {
        if self.shape_buckets {
            (scenes.max(1).next_power_of_two(), agent_bucket(widest))
        } else {
            (scenes, widest.max(1))
        }
    }

    /// Pads every batch to a power-of-two number of scenes and of agents (at least
    /// [`MIN_AGENT_BUCKET`]) and runs one forecast per shape bucket now: one scene at
    /// every agent width up to [`WARM_AGENT_BUCKETS`], and every power-of-two scene
    /// count up to `spec.max_batch` at the widths up to [`WARM_BATCH_AGENT_BUCKETS`].
    ///
    /// For a GPU backend: Burn/cubecl compile (and autotune) kernels for every new
    /// tensor shape, which stalled the first batch of each new agent count by up to
    /// 2.7 s on an H100, and the first batch of each new scene count when a queue is
    /// drained several windows at a time (an infer p99 of 1.9 s at max speed). With
    /// buckets, a batch only picks one of a few shapes, all compiled here, off the hot
    /// path. Forecasts do not change (padding invariance and keyed noise; tested). On a
    /// CPU padding is pure extra work, so only the GPU path asks for this.
    pub fn with_shape_buckets(mut self, spec: &ModelSpec) -> Result<Self, LoadError> {
        self.shape_buckets = true;
        let k = spec.k.clamp(1, MAX_K);
        let most_scenes = spec.max_batch.max(1).next_power_of_two();
        let mut shapes = Vec::new();
        let mut width = MIN_AGENT_BUCKET;
        while width <= WARM_AGENT_BUCKETS {
            shapes.push((1, width));
            width *= 2;
        }
        let mut scenes = 2;
        while scenes <= most_scenes {
            let mut width = MIN_AGENT_BUCKET;
            while width <= WARM_BATCH_AGENT_BUCKETS {
                shapes.push((scenes, width));
                width *= 2;
            }
            scenes *= 2;
        }
        for (scenes, width) in shapes {
            let warm = warm_batch(scenes, width, self.predictor.obs_len);
            self.predictor
                .predict(&warm, k)
                .map_err(|source| LoadError::Warmup {
                    path: self.dir.clone(),
                    agents: width,
                    source,
                })?;
        }
        Ok(self)
    }
}

/// A batch of `scenes` full scenes of `width` agents walking apart, for a warm-up.
fn warm_batch(scenes: usize, width: usize, obs_len: usize) -> HostBatch {
    let mut warm = HostBatch::zeroed(scenes, width, obs_len);
    for a in 0..scenes * width {
        for t in 0..obs_len {
            let i = a * obs_len + t;
            warm.obs_xy[i * 2] = t as f32 * 0.5 + (a % width) as f32 * 3.0;
            warm.obs_motion[i * 4] = 5.0;
        }
        warm.mask[a] = 1.0;
    }
    warm
}

/// Loads `c` on the device `spec` names.
pub fn load_boxed(c: &Candidate, spec: &ModelSpec) -> Result<Box<dyn Forecaster>, LoadError> {
    if spec.device.eq_ignore_ascii_case("cpu") {
        let f = ModelForecaster::<burn::backend::NdArray>::load(c, spec, Default::default())?;
        return Ok(Box::new(f));
    }
    if spec.device.eq_ignore_ascii_case("cuda") {
        #[cfg(feature = "cuda")]
        {
            kigan_model::set_matmul_precision::<burn::backend::Cuda>(spec.matmul);
            let f = ModelForecaster::<burn::backend::Cuda>::load(c, spec, Default::default())?
                .with_shape_buckets(spec)?;
            return Ok(Box::new(f));
        }
        #[cfg(not(feature = "cuda"))]
        return Err(LoadError::Device {
            path: c.dir.clone(),
            device: spec.device.clone(),
            hint: " (build with --features cuda)",
        });
    }
    Err(LoadError::Device {
        path: c.dir.clone(),
        device: spec.device.clone(),
        hint: " (cpu or cuda)",
    })
}

/// A window payload in the model's host layout (see the module docs).
pub fn window_scene(w: &Window) -> Result<HostScene, ForecastError> {
    const NAME: &str = "ki-gan";
    let agents = w
        .agents()
        .map_err(|source| ForecastError::Window { name: NAME, source })?;
    let obs = w.obs_len as usize;
    let mut tracks = Vec::with_capacity(agents.len());
    for a in agents {
        let class = AgentClass::from_code(a.class).ok_or(ForecastError::Class {
            name: NAME,
            id: a.id,
            code: a.class,
        })?;
        tracks.push(AgentTrack::from_obs(
            &a.obs[..obs],
            class,
            a.length,
            a.width,
        ));
    }
    Ok(HostScene {
        key: scene_key(w.header.frame, w.part),
        phase: w.phases[..obs].to_vec(),
        agents: tracks,
    })
}

impl<B: Backend> Forecaster for ModelForecaster<B> {
    fn version(&self) -> u64 {
        self.version
    }

    fn name(&self) -> &'static str {
        "ki-gan"
    }

    fn predict(
        &mut self,
        windows: &[&Window],
        k: usize,
        pred_len: usize,
        out: &mut [&mut Prediction],
    ) -> Result<(), ForecastError> {
        let name = "ki-gan";
        check_args(name, windows.len(), out.len(), k, pred_len)?;
        if pred_len != self.predictor.pred_len() {
            return Err(ForecastError::Horizon {
                name,
                model: self.predictor.pred_len(),
                asked: pred_len,
            });
        }
        let scenes = windows
            .iter()
            .map(|w| window_scene(w))
            .collect::<Result<Vec<_>, _>>()?;
        let widest = scenes.iter().map(|s| s.agents.len()).max().unwrap_or(1);
        let (min_scenes, min_agents) = self.batch_shape(scenes.len(), widest);
        let batch =
            HostBatch::from_scenes_padded(&scenes, self.predictor.obs_len, min_scenes, min_agents)
                .map_err(|source| ForecastError::Batch { name, source })?;
        let pred = self
            .predictor
            .predict(&batch, k)
            .map_err(|source| ForecastError::Predict { name, source })?;
        for (b, (scene, p)) in scenes.iter().zip(out.iter_mut()).enumerate() {
            for a in 0..scene.agents.len() {
                for s in 0..k {
                    for t in 0..pred_len {
                        p.positions[s][a][t] = pred.at(s, b, a, t);
                    }
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::backend::NdArray;
    use kigan_model::{KiGanConfig, save_model};
    use kigan_wire::msg::{Header, MAX_OBS};

    fn window(frame: u32, agents: usize, obs: usize) -> Box<Window> {
        let mut w: Box<Window> = bytemuck::zeroed_box();
        w.header = Header::new(1, u64::from(frame), frame, agents as u32, 0.0);
        w.obs_len = obs as u16;
        w.parts = 1;
        for t in 0..obs.min(MAX_OBS) {
            w.phases[t] = 1 + (t % 5) as u8;
        }
        for a in 0..agents {
            let r = &mut w.agents[a];
            r.id = a as u32 + 10;
            r.class = (a % 3) as u8;
            r.length = 4.0 + a as f32 * 0.1;
            r.width = 1.8;
            let (vx, vy) = (3.0 + a as f32, -1.0 + 0.3 * a as f32);
            for t in 0..obs {
                let s = t as f32 * 0.1;
                r.obs[t] = [
                    a as f32 * 4.0 + vx * s,
                    2.0 - a as f32 + vy * s,
                    vx,
                    vy,
                    0.1,
                    0.0,
                ];
            }
        }
        w
    }

    /// The geometry is held from the first thing that sets it; clones share it.
    #[test]
    fn obs_len_is_held_from_the_first_setter() {
        let held = ObsLen::unknown();
        let other = held.clone();
        assert_eq!(held.get(), None);
        assert_eq!(other.pin(8), 8);
        assert_eq!(held.get(), Some(8), "clones share the value");
        assert_eq!(held.pin(12), 8, "a later value does not replace it");
        assert_eq!(ObsLen::known(12).get(), Some(12));
        assert_eq!(ObsLen::unknown().get(), None);
    }

    /// A checkpoint taken into service first sets the stage's geometry; one of other
    /// observed frames is refused afterwards, naming both lengths, and leaves it as is.
    #[test]
    fn the_first_checkpoint_sets_the_geometry_and_a_later_one_must_match() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let dev = Default::default();
        let save = |name: &str, obs: usize| {
            let cfg = KiGanConfig::small()
                .with_obs_len(obs)
                .with_pred_len(5)
                .with_dt(0.1);
            let dir = tmp.path().join(name);
            save_model(&dir, &cfg.init::<NdArray>(&dev).expect("config"), &cfg).expect("save");
            candidate(&dir).expect("readable").expect("a checkpoint")
        };
        let (six, eight) = (save("six", 6), save("eight", 8));
        let spec = ModelSpec {
            source: six.dir.clone(),
            device: "cpu".into(),
            seed: 3,
            obs_len: ObsLen::unknown(),
            pred_len: 5,
            dt_s: 0.1,
            k: 2,
            matmul: Default::default(),
            neighbours: None,
            max_batch: 1,
        };
        let f = ModelForecaster::<NdArray>::load(&six, &spec, dev).expect("loads");
        assert_eq!(f.predictor.obs_len, 6);
        assert_eq!(spec.obs_len.get(), Some(6), "the model set the geometry");
        let e = ModelForecaster::<NdArray>::load(&eight, &spec, dev).unwrap_err();
        assert!(
            matches!(
                &e,
                LoadError::Mismatch {
                    what: "obs_len",
                    ..
                }
            ),
            "{e}"
        );
        let text = e.to_string();
        assert!(
            text.contains("obs_len 8") && text.contains("windows of 6 observed frames"),
            "{text}"
        );
        assert_eq!(spec.obs_len.get(), Some(6));
    }

    /// Padding batches to shape buckets changes no forecast of a real agent.
    #[test]
    fn shape_buckets_do_not_change_forecasts() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let (obs, pred) = (6, 5);
        let cfg = KiGanConfig::small()
            .with_obs_len(obs)
            .with_pred_len(pred)
            .with_dt(0.1);
        let dev = Default::default();
        let model = cfg.init::<NdArray>(&dev).expect("config");
        let dir = tmp.path().join("ckpt");
        save_model(&dir, &model, &cfg).expect("save");
        let spec = ModelSpec {
            source: dir.clone(),
            device: "cpu".into(),
            seed: 3,
            obs_len: ObsLen::known(obs),
            pred_len: pred,
            dt_s: 0.1,
            k: 4,
            matmul: Default::default(),
            neighbours: None,
            max_batch: 4,
        };
        let c = candidate(&dir).expect("readable").expect("a checkpoint");
        let mut plain = ModelForecaster::<NdArray>::load(&c, &spec, dev).expect("loads");
        let mut padded = ModelForecaster::<NdArray>::load(&c, &spec, dev)
            .expect("loads")
            .with_shape_buckets(&spec)
            .expect("warms up");
        // 3 scenes (→ 4) of 5, 9 (→ 16) and 1 agents.
        let windows = [
            window(100, 5, obs),
            window(101, 9, obs),
            window(102, 1, obs),
        ];
        let refs: Vec<&Window> = windows.iter().map(|w| w.as_ref()).collect();
        let run = |f: &mut ModelForecaster<NdArray>| {
            let mut out: Vec<Box<Prediction>> = (0..3).map(|_| bytemuck::zeroed_box()).collect();
            let mut slots: Vec<&mut Prediction> = out.iter_mut().map(|p| p.as_mut()).collect();
            f.predict(&refs, 4, pred, &mut slots).expect("predicts");
            out
        };
        assert_eq!(plain.batch_shape(3, 9), (3, 9));
        assert_eq!(padded.batch_shape(3, 9), (4, 16));
        let (a, b) = (run(&mut plain), run(&mut padded));
        let mut compared = 0;
        for (w, (pa, pb)) in windows.iter().zip(a.iter().zip(&b)) {
            for ag in 0..w.header.agent_count as usize {
                for s in 0..4 {
                    for t in 0..pred {
                        let (x, y) = (pa.positions[s][ag][t], pb.positions[s][ag][t]);
                        assert!(x[0].is_finite() && x[0] != 0.0, "a real forecast");
                        assert!(
                            (x[0] - y[0]).abs() <= 1e-4 && (x[1] - y[1]).abs() <= 1e-4,
                            "frame {} agent {ag} sample {s} step {t}: {x:?} vs {y:?}",
                            w.header.frame
                        );
                        compared += 1;
                    }
                }
            }
        }
        assert_eq!(compared, (5 + 9 + 1) * 4 * pred);
        assert_eq!(agent_bucket(0), 8);
        assert_eq!(agent_bucket(9), 16);
        assert_eq!(agent_bucket(64), 64);
        assert_eq!(agent_bucket(65), 128);
    }

    /// A served neighbourhood reaches the model (a VAP-Net checkpoint forecasts
    /// otherwise with 2 nearest than with all 9 agents) and one asked of a model without
    /// VAP-Net is a load error naming the checkpoint.
    #[test]
    fn a_served_neighbourhood_reaches_the_model() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let (obs, pred) = (6, 5);
        let dev = Default::default();
        let spec = |dir: &Path, neighbours| ModelSpec {
            source: dir.to_path_buf(),
            device: "cpu".into(),
            seed: 3,
            obs_len: ObsLen::known(obs),
            pred_len: pred,
            dt_s: 0.1,
            k: 2,
            matmul: Default::default(),
            neighbours,
            max_batch: 1,
        };
        let base = KiGanConfig::small()
            .with_obs_len(obs)
            .with_pred_len(pred)
            .with_dt(0.1);
        let vap = tmp.path().join("vap");
        save_model(&vap, &base.init::<NdArray>(&dev).expect("config"), &base).expect("save");
        let c = candidate(&vap).expect("readable").expect("a checkpoint");
        let w = window(100, 9, obs);
        let run = |neighbours| {
            let mut f =
                ModelForecaster::<NdArray>::load(&c, &spec(&vap, neighbours), dev).expect("loads");
            let mut out: Box<Prediction> = bytemuck::zeroed_box();
            f.predict(&[w.as_ref()], 2, pred, &mut [out.as_mut()])
                .expect("predicts");
            out.positions[0][0][pred - 1]
        };
        let (all, near, every) = (run(None), run(Some(2)), run(Some(9)));
        assert_eq!(all, every, "9 nearest of 9 agents are all of them");
        assert_ne!(all, near, "2 nearest change the pooled terms");

        let sgan_cfg = base.clone().with_pooling(kigan_model::Pooling::SocialGan);
        let sgan = tmp.path().join("sgan");
        let model = sgan_cfg.init::<NdArray>(&dev).expect("config");
        save_model(&sgan, &model, &sgan_cfg).expect("save");
        let c = candidate(&sgan).expect("readable").expect("a checkpoint");
        match ModelForecaster::<NdArray>::load(&c, &spec(&sgan, Some(4)), dev) {
            Err(
                e @ LoadError::Weights {
                    source: ServedModelError::Neighbours(_),
                    ..
                },
            ) => {
                assert!(e.to_string().contains("sgan"), "{e}")
            }
            Err(e) => panic!("another error: {e}"),
            Ok(_) => panic!("Social-GAN pooling took a neighbourhood"),
        }
    }
}
