//! `kigan eval`: minADE/minFDE of checkpoints and baselines on recordings, as markdown
//! tables in the style of KI-GAN's Tables 2–4 and as JSON. A thin layer over
//! `kigan_model::eval` (the same code the trainer validates with), plus checkpoint
//! resolution: a checkpoint folder, or a checkpoint directory whose `latest` / `best`
//! pointer is followed.

use std::path::{Path, PathBuf};

use burn::backend::NdArray;
use kigan_data::dataset::Dataset;
use kigan_data::ethucy;
use kigan_data::window::SceneWindow;
use kigan_model::eval::{EvalConfig, EvalReport, dataset_windows, evaluate_windows, live_windows};
use kigan_model::{
    ConstantAcceleration, ConstantVelocity, KiGanConfig, KiGanPredictor, Pooling, Predictor,
    ServeOverrides, ServedModelError, load_served,
};

/// Why an evaluation command failed.
#[derive(Debug, thiserror::Error)]
pub enum EvalCmdError {
    #[error("kigan eval: variants in {path}: {msg}")]
    Variants { path: PathBuf, msg: String },
    #[error("kigan eval: --device cuda needs a build with --features cuda")]
    NoCuda,
    #[error("kigan eval: {0}")]
    Data(#[from] kigan_data::dataset::DatasetError),
    #[error("kigan eval: {0}")]
    EthUcy(#[from] ethucy::EthUcyError),
    #[error("kigan eval: {0}")]
    Window(#[from] kigan_data::window::WindowError),
    #[error("kigan eval: {0}")]
    Eval(#[from] kigan_model::eval::EvalError),
    #[error("kigan eval: checkpoint {path}: {source}")]
    Checkpoint {
        path: PathBuf,
        #[source]
        source: ServedModelError,
    },
    #[error("kigan eval: {path}: not a checkpoint (no config.json) and no `latest` pointer inside")]
    NotCheckpoint { path: PathBuf },
    #[error("kigan eval: {0}")]
    Dir(#[from] kigan_model::store::CkptDirError),
}

/// Resolves a checkpoint argument: a folder holding `config.json`, or a checkpoint
/// directory (its `best` pointer when `prefer_best`, else `latest`).
pub fn resolve_checkpoint(path: &Path, prefer_best: bool) -> Result<PathBuf, EvalCmdError> {
    use kigan_model::store::{BEST, LATEST, resolve};
    let order = if prefer_best {
        [BEST, LATEST]
    } else {
        [LATEST, BEST]
    };
    resolve(path, &order)?
        .map(|(_, dir)| dir)
        .ok_or_else(|| EvalCmdError::NotCheckpoint {
            path: path.to_path_buf(),
        })
}

/// The observed and predicted frames every checkpoint among `subjects` was trained
/// for, when they all agree (the windows `kigan eval` cuts without `--obs`/`--pred`);
/// `None` when there is no checkpoint, one cannot be read (its own load reports why) or
/// they differ.
pub fn checkpoint_geometry(subjects: &[Subject]) -> Option<(usize, usize)> {
    let mut shared = None;
    for s in subjects {
        let Subject::Checkpoint(p) = s else { continue };
        let c = kigan_model::read_config(resolve_checkpoint(p, true).ok()?).ok()?;
        match shared {
            None => shared = Some((c.obs_len, c.pred_len)),
            Some(g) if g != (c.obs_len, c.pred_len) => return None,
            Some(_) => {}
        }
    }
    shared
}

/// A row label describing a model configuration (pooling, ablations, how it is served).
pub fn describe(cfg: &KiGanConfig) -> String {
    let pooling = match cfg.pooling {
        Pooling::Vap => "VAP-Net",
        Pooling::SocialGan => "SGAN pool",
        Pooling::SocialLstm => "S-LSTM grid",
        Pooling::None => "no pooling",
    };
    let mut off = Vec::new();
    if !cfg.use_traffic {
        off.push("traffic");
    }
    if !cfg.use_motion {
        off.push("motion");
    }
    if !cfg.use_physical {
        off.push("physical");
    }
    let mut s = format!("KI-GAN ({pooling}");
    if !off.is_empty() {
        s.push_str(&format!(", w/o {}", off.join("+")));
    }
    if cfg.pool_every_step {
        s.push_str(", pool every step");
    }
    if cfg.pool_neighbours > 0 {
        s.push_str(&format!(", {} nearest", cfg.pool_neighbours));
    }
    if cfg.noise_scale != 1.0 {
        s.push_str(&format!(", noise ×{}", cfg.noise_scale));
    }
    if cfg.cv_sample {
        s.push_str(", CV as one sample");
    }
    s.push(')');
    s
}

/// What to evaluate on.
#[derive(Debug, Clone)]
pub enum EvalData {
    /// Recordings (SinD folders, ETH/UCY files), windows concatenated.
    Paths(Vec<PathBuf>),
    /// ETH/UCY leave-one-out: the held-out scene's files under `root`.
    EthScene { root: PathBuf, scene: String },
}

/// Windows and the frame period of the data.
pub fn load_windows(
    data: &EvalData,
    obs: usize,
    pred: usize,
    stride: u32,
    protocol: Protocol,
) -> Result<(Vec<SceneWindow>, f64, String), EvalCmdError> {
    let paths = match data {
        EvalData::Paths(p) => p.clone(),
        EvalData::EthScene { root, scene } => ethucy::loo_split(root, scene)?.test,
    };
    let mut windows = Vec::new();
    let mut dt = None;
    let mut names = Vec::new();
    for p in &paths {
        let ds = Dataset::load(p)?;
        dt.get_or_insert(ds.dt_s);
        names.push(ds.name.clone());
        windows.extend(match protocol {
            Protocol::Standard => dataset_windows(&ds, obs, pred, stride)?,
            Protocol::Live => live_windows(&ds, obs, pred, stride)?,
        });
    }
    let name = match data {
        EvalData::EthScene { scene, .. } => format!("eth_ucy/{scene}"),
        EvalData::Paths(_) => names.join("+"),
    };
    Ok((windows, dt.unwrap_or(0.1), name))
}

/// Which agents make up a scene (see [`kigan_model::eval::live_windows`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Protocol {
    /// The literature's: agents present over the whole observed + predicted span.
    #[default]
    Standard,
    /// The live pipeline's: every agent observed at the anchor is a neighbour; those
    /// with a complete future are scored.
    Live,
}

/// Settings of an evaluation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EvalOptions {
    pub obs: usize,
    pub pred: usize,
    pub stride: u32,
    pub k: usize,
    pub batch: usize,
    pub seed: u64,
    pub protocol: Protocol,
    /// Every scene turned and zoomed before scoring ([`EvalConfig::transform`]).
    pub transform: Option<kigan_model::SceneTransform>,
    /// Run checkpoints on the GPU (a build with `--features cuda`).
    pub cuda: bool,
    /// Matrix-product precision on the GPU.
    pub gpu_matmul: kigan_model::MatmulPrecision,
    /// How checkpoints are served where it differs from their configuration (a
    /// neighbourhood, a noise scale).
    pub serve: ServeOverrides,
}

/// One thing to score.
#[derive(Debug, Clone)]
pub enum Subject {
    Baseline(String),
    Checkpoint(PathBuf),
}

fn eval_checkpoint<B: burn::tensor::backend::Backend>(
    dir: &Path,
    seed: u64,
    serve: ServeOverrides,
    windows: &[SceneWindow],
    cfg: &EvalConfig,
    name: &str,
) -> Result<EvalReport, EvalCmdError> {
    let device = B::Device::default();
    let (model, mcfg) =
        load_served::<B>(dir, serve, &device).map_err(|source| EvalCmdError::Checkpoint {
            path: dir.to_path_buf(),
            source,
        })?;
    let predictor = KiGanPredictor::<B> {
        model,
        device,
        seed,
        obs_len: mcfg.obs_len,
    };
    let mut r = evaluate_windows(&predictor as &dyn Predictor, windows, cfg, name)?;
    r.predictor = format!("{} [{}]", describe(&mcfg), dir.display());
    Ok(r)
}

/// The variants under `root` for `kigan eval --ablation/--pooling ROOT`: every
/// subfolder that is a checkpoint or a checkpoint directory, sorted by name.
pub fn variant_subjects(root: &Path) -> Result<Vec<(String, Subject)>, EvalCmdError> {
    let io = |e: std::io::Error| EvalCmdError::Variants {
        path: root.to_path_buf(),
        msg: e.to_string(),
    };
    let mut out = Vec::new();
    for e in std::fs::read_dir(root).map_err(io)? {
        let p = e.map_err(io)?.path();
        let is_ckpt = p.join(kigan_model::checkpoint::CONFIG_FILE).is_file()
            || p.join(kigan_model::store::LATEST).is_file()
            || p.join(kigan_model::store::BEST).is_file();
        if p.is_dir() && is_ckpt {
            let name = p
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            out.push((name, Subject::Checkpoint(p)));
        }
    }
    if out.is_empty() {
        return Err(EvalCmdError::Variants {
            path: root.to_path_buf(),
            msg: "no checkpoint folders inside".into(),
        });
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
}

/// A paper Table 3 / Table 4 style comparison: one row per subject (`names[i]` labels
/// `reports[i]`), with the minADE / minFDE change against the row named `reference`
/// (or the first KI-GAN row).
pub fn variants_markdown(
    title: &str,
    names: &[String],
    reports: &[EvalReport],
    reference: &str,
) -> String {
    use std::fmt::Write;
    let r0 = names
        .iter()
        .position(|n| n == reference)
        .or_else(|| {
            reports
                .iter()
                .position(|r| r.predictor.starts_with("KI-GAN"))
        })
        .unwrap_or(0);
    let (a0, f0) = (reports[r0].ade, reports[r0].fde);
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{title} — {} (K = {})\n",
        reports[r0].dataset, reports[r0].k
    );
    let _ = writeln!(
        s,
        "| variant | model | minADE (m) | minFDE (m) | ΔADE vs {} | ΔFDE |",
        names[r0]
    );
    let _ = writeln!(s, "| --- | --- | --- | --- | --- | --- |");
    for (n, r) in names.iter().zip(reports) {
        let model = r.predictor.split(" [").next().unwrap_or(&r.predictor);
        let _ = writeln!(
            s,
            "| {n} | {model} | {:.3} | {:.3} | {:+.1} % | {:+.1} % |",
            r.ade,
            r.fde,
            100.0 * (r.ade - a0) / a0.max(1e-12),
            100.0 * (r.fde - f0) / f0.max(1e-12)
        );
    }
    s
}

/// Scores every subject on the same windows.
pub fn run_eval(
    subjects: &[Subject],
    data: &EvalData,
    o: &EvalOptions,
) -> Result<Vec<EvalReport>, EvalCmdError> {
    let EvalOptions {
        obs,
        pred,
        stride,
        k,
        batch,
        seed,
        protocol,
        transform,
        ..
    } = *o;
    let (windows, dt, name) = load_windows(data, obs, pred, stride, protocol)?;
    let cfg = EvalConfig {
        obs_len: obs,
        pred_len: pred,
        stride,
        k,
        batch,
        dt_s: Some(dt),
        transform,
    };
    let mut out = Vec::new();
    for s in subjects {
        let report = match s {
            Subject::Baseline(b) if b.eq_ignore_ascii_case("ca") => evaluate_windows(
                &ConstantAcceleration {
                    pred_len: pred,
                    dt: dt as f32,
                },
                &windows,
                &cfg,
                &name,
            )?,
            Subject::Baseline(_) => evaluate_windows(
                &ConstantVelocity {
                    pred_len: pred,
                    dt: dt as f32,
                },
                &windows,
                &cfg,
                &name,
            )?,
            Subject::Checkpoint(p) => {
                let dir = resolve_checkpoint(p, true)?;
                if o.cuda {
                    #[cfg(feature = "cuda")]
                    {
                        kigan_model::set_matmul_precision::<burn::backend::Cuda>(o.gpu_matmul);
                        eval_checkpoint::<burn::backend::Cuda>(
                            &dir, seed, o.serve, &windows, &cfg, &name,
                        )?
                    }
                    #[cfg(not(feature = "cuda"))]
                    return Err(EvalCmdError::NoCuda);
                } else {
                    eval_checkpoint::<NdArray>(&dir, seed, o.serve, &windows, &cfg, &name)?
                }
            }
        };
        out.push(report);
    }
    Ok(out)
}
