//! Checkpoints: a directory holding the weights and the configuration they belong to.
//!
//! Layout of a generator checkpoint directory:
//!
//! | file                  | content                                                     |
//! |-----------------------|-------------------------------------------------------------|
//! | `config.json`         | the [`KiGanConfig`] (Burn `Config` JSON)                     |
//! | `model.mpk`           | the module record, Burn named MessagePack, full or half precision |
//! | `model.manifest.json` | format tag, precision, byte length and FNV-1a-64 checksum of `model.mpk` |
//!
//! A discriminator is stored the same way as `discriminator.config.json`,
//! `discriminator.mpk`, `discriminator.manifest.json` (same directory or another).
//!
//! Loading checks, in order: the config parses and validates; the manifest parses;
//! the weights file has the recorded length and checksum (so truncation and bit rot
//! are caught before decoding); the record decodes; and every parameter of the loaded
//! module has the path and shape a fresh module built from the config has. Every
//! failure is a [`CheckpointError`]; decoding runs under `catch_unwind` as a last guard
//! so that even a defect in a dependency surfaces as an error, not a crash.
//!
//! Weights are written in full precision (f32) unless asked for half (f16, half the
//! size; [`save_model_with`]); a manifest without a `precision` field is full. Either
//! loads into f32 tensors.
//!
//! Writes are plain (not atomic); the trainer layers atomic renames on top.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::config::Config;
use burn::module::{Module, ModuleVisitor, Param};
use burn::record::{
    FullPrecisionSettings, HalfPrecisionSettings, NamedMpkBytesRecorder, PrecisionSettings,
    Recorder,
};
use burn::tensor::{Bool, Int, Tensor, backend::Backend};
use serde::{Deserialize, Serialize};

use super::ModelError;
use super::config::KiGanConfig;
use super::discriminator::{Discriminator, DiscriminatorConfig};
use super::generator::KiGan;

/// Format tag written into every manifest.
pub const FORMAT: &str = "kigan-checkpoint";
/// Manifest format version.
pub const FORMAT_VERSION: u32 = 1;

/// How the weights' floats are stored.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// f32, exactly the trained weights.
    #[default]
    Full,
    /// f16: half the size, each weight rounded to 11 significant bits.
    Half,
}

/// Why a checkpoint could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// Filesystem error.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// `config.json` (or the manifest) is not valid JSON of the expected type.
    #[error("{}: cannot parse: {message}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// Parser message.
        message: String,
    },
    /// The configuration parses but cannot build a model.
    #[error("{}: {source}", path.display())]
    InvalidConfig {
        /// The config file.
        path: PathBuf,
        /// Why.
        source: ModelError,
    },
    /// The manifest is of another format / version / module kind.
    #[error("{}: {message}", path.display())]
    Manifest {
        /// The manifest.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The weights file is truncated, extended or altered.
    #[error("{}: corrupt weights: {reason}", path.display())]
    Corrupt {
        /// The weights file.
        path: PathBuf,
        /// Length or checksum mismatch.
        reason: String,
    },
    /// Burn's recorder could not (de)serialise the record.
    #[error("{}: record: {message}", path.display())]
    Record {
        /// The weights file.
        path: PathBuf,
        /// Recorder message.
        message: String,
    },
    /// The loaded parameters do not match the module the config builds.
    #[error("{}: weights do not match the config: {mismatches:?}", path.display())]
    Mismatch {
        /// The weights file.
        path: PathBuf,
        /// `path: expected shape, got shape` per offending parameter.
        mismatches: Vec<String>,
    },
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
struct Manifest {
    format: String,
    version: u32,
    kind: String,
    weights: String,
    weights_bytes: u64,
    weights_fnv1a64: String,
    burn_version: String,
    #[serde(default)]
    precision: Precision,
}

/// FNV-1a, 64 bit: cheap, dependency-free integrity check (not a security measure).
fn fnv1a64(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Parameter path → shape, walking the module tree.
#[derive(Default)]
struct Shapes {
    path: Vec<String>,
    shapes: BTreeMap<String, Vec<usize>>,
}

impl Shapes {
    fn record(&mut self, shape: Vec<usize>) {
        let mut key = self.path.join(".");
        // Parameters of one module are visited in order; disambiguate same-path leaves.
        let mut n = 0;
        while self.shapes.contains_key(&key) {
            n += 1;
            key = format!("{}#{n}", self.path.join("."));
        }
        self.shapes.insert(key, shape);
    }
}

impl<B: Backend> ModuleVisitor<B> for Shapes {
    fn enter_module(&mut self, name: &str, _container: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        self.record(param.lazy_shape().to_vec());
    }
    fn visit_int<const D: usize>(&mut self, param: &Param<Tensor<B, D, Int>>) {
        self.record(param.lazy_shape().to_vec());
    }
    fn visit_bool<const D: usize>(&mut self, param: &Param<Tensor<B, D, Bool>>) {
        self.record(param.lazy_shape().to_vec());
    }
}

fn shapes<B: Backend, M: Module<B>>(module: &M) -> BTreeMap<String, Vec<usize>> {
    let mut v = Shapes::default();
    module.visit(&mut v);
    v.shapes
}

/// The record of `module` as named MessagePack with the floats at precision `S`.
fn encode<B: Backend, M: Module<B>, S: PrecisionSettings>(
    module: &M,
    path: &Path,
) -> Result<Vec<u8>, CheckpointError> {
    NamedMpkBytesRecorder::<S>::default()
        .record(module.clone().into_record(), ())
        .map_err(|e| CheckpointError::Record {
            path: path.to_path_buf(),
            message: e.to_string(),
        })
}

fn save_module<B: Backend, M: Module<B>, C: Config>(
    dir: &Path,
    stem: &str,
    config_file: &str,
    kind: &str,
    module: &M,
    config: &C,
    precision: Precision,
) -> Result<(), CheckpointError> {
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    let config_path = dir.join(config_file);
    std::fs::write(&config_path, burn::config::config_to_json(config))
        .map_err(io_err(&config_path))?;
    let weights_name = format!("{stem}.mpk");
    let weights_path = dir.join(&weights_name);
    // Initialise lazily-initialised parameters in place first, so that the clone
    // recorded is the module the caller holds (see `nn::materialize`).
    super::nn::materialize_in_place(module);
    let bytes = match precision {
        Precision::Full => encode::<B, M, FullPrecisionSettings>(module, &weights_path)?,
        Precision::Half => encode::<B, M, HalfPrecisionSettings>(module, &weights_path)?,
    };
    std::fs::write(&weights_path, &bytes).map_err(io_err(&weights_path))?;
    let manifest = Manifest {
        format: FORMAT.into(),
        version: FORMAT_VERSION,
        kind: kind.into(),
        weights: weights_name,
        weights_bytes: bytes.len() as u64,
        weights_fnv1a64: format!("{:016x}", fnv1a64(&bytes)),
        burn_version: "0.21.0".into(),
        precision,
    };
    let manifest_path = dir.join(format!("{stem}.manifest.json"));
    let text = serde_json::to_string_pretty(&manifest).map_err(|e| CheckpointError::Parse {
        path: manifest_path.clone(),
        message: e.to_string(),
    })?;
    std::fs::write(&manifest_path, text).map_err(io_err(&manifest_path))
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, CheckpointError> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    serde_json::from_str(&text).map_err(|e| CheckpointError::Parse {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

fn load_module<B: Backend, M: Module<B>>(
    dir: &Path,
    stem: &str,
    kind: &str,
    fresh: M,
    device: &B::Device,
) -> Result<M, CheckpointError> {
    let manifest_path = dir.join(format!("{stem}.manifest.json"));
    let manifest: Manifest = read_json(&manifest_path)?;
    let bad_manifest = |message: String| CheckpointError::Manifest {
        path: manifest_path.clone(),
        message,
    };
    if manifest.format != FORMAT || manifest.version != FORMAT_VERSION {
        return Err(bad_manifest(format!(
            "format {} v{} is not {FORMAT} v{FORMAT_VERSION}",
            manifest.format, manifest.version
        )));
    }
    if manifest.kind != kind {
        return Err(bad_manifest(format!(
            "holds a {}, not a {kind}",
            manifest.kind
        )));
    }
    if manifest.weights.contains(['/', '\\']) || manifest.weights.starts_with('.') {
        return Err(bad_manifest(format!(
            "weights file name {:?} leaves the directory",
            manifest.weights
        )));
    }
    let weights_path = dir.join(&manifest.weights);
    let bytes = std::fs::read(&weights_path).map_err(io_err(&weights_path))?;
    let corrupt = |reason: String| CheckpointError::Corrupt {
        path: weights_path.clone(),
        reason,
    };
    if bytes.len() as u64 != manifest.weights_bytes {
        return Err(corrupt(format!(
            "{} bytes, the manifest records {}",
            bytes.len(),
            manifest.weights_bytes
        )));
    }
    let sum = format!("{:016x}", fnv1a64(&bytes));
    if sum != manifest.weights_fnv1a64 {
        return Err(corrupt(format!(
            "checksum {sum}, the manifest records {}",
            manifest.weights_fnv1a64
        )));
    }

    let expected = shapes::<B, M>(&fresh);
    let decoded = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        match manifest.precision {
            Precision::Full => NamedMpkBytesRecorder::<FullPrecisionSettings>::default()
                .load::<M::Record>(bytes, device),
            Precision::Half => NamedMpkBytesRecorder::<HalfPrecisionSettings>::default()
                .load::<M::Record>(bytes, device),
        }
        .map(|record| fresh.load_record(record))
    }));
    let module = match decoded {
        Ok(Ok(module)) => module,
        Ok(Err(e)) => {
            return Err(CheckpointError::Record {
                path: weights_path,
                message: e.to_string(),
            });
        }
        Err(panic) => {
            let message = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "decoder panicked".into());
            return Err(CheckpointError::Record {
                path: weights_path,
                message,
            });
        }
    };
    let got = shapes::<B, M>(&module);
    let mut mismatches = Vec::new();
    for (path, shape) in &expected {
        match got.get(path) {
            Some(s) if s == shape => {}
            Some(s) => mismatches.push(format!("{path}: expected {shape:?}, got {s:?}")),
            None => mismatches.push(format!("{path}: missing")),
        }
    }
    mismatches.extend(
        got.keys()
            .filter(|p| !expected.contains_key(*p))
            .map(|p| format!("{p}: unexpected")),
    );
    if !mismatches.is_empty() {
        return Err(CheckpointError::Mismatch {
            path: weights_path,
            mismatches,
        });
    }
    Ok(module)
}

/// Name of the generator's configuration file.
pub const CONFIG_FILE: &str = "config.json";
const MODEL_STEM: &str = "model";
const DISC_STEM: &str = "discriminator";
const DISC_CONFIG_FILE: &str = "discriminator.config.json";

/// Writes `config.json`, `model.mpk` and `model.manifest.json` into `dir` (created
/// if needed; existing files are replaced), in full precision.
pub fn save_model<B: Backend>(
    dir: impl AsRef<Path>,
    model: &KiGan<B>,
    config: &KiGanConfig,
) -> Result<(), CheckpointError> {
    save_model_with(dir, model, config, Precision::Full)
}

/// [`save_model`] with the weights at `precision`.
pub fn save_model_with<B: Backend>(
    dir: impl AsRef<Path>,
    model: &KiGan<B>,
    config: &KiGanConfig,
    precision: Precision,
) -> Result<(), CheckpointError> {
    let dir = dir.as_ref();
    config
        .validate()
        .map_err(|source| CheckpointError::InvalidConfig {
            path: dir.join(CONFIG_FILE),
            source,
        })?;
    save_module(
        dir,
        MODEL_STEM,
        CONFIG_FILE,
        "generator",
        model,
        config,
        precision,
    )
}

/// The configuration of the generator saved in `dir` (its `config.json`, fields a
/// newer trainer added taking their defaults), without loading the weights: what a
/// launcher needs to know of a checkpoint's window geometry before anything runs.
pub fn read_config(dir: impl AsRef<Path>) -> Result<KiGanConfig, CheckpointError> {
    let config_path = dir.as_ref().join(CONFIG_FILE);
    let value: serde_json::Value = read_json(&config_path)?;
    KiGanConfig::from_value_with_defaults(value).map_err(|e| CheckpointError::Parse {
        path: config_path,
        message: e.to_string(),
    })
}

/// Loads a generator saved by [`save_model`], checking everything listed in the
/// module docs.
pub fn load_model<B: Backend>(
    dir: impl AsRef<Path>,
    device: &B::Device,
) -> Result<(KiGan<B>, KiGanConfig), CheckpointError> {
    let dir = dir.as_ref();
    let config = read_config(dir)?;
    let config_path = dir.join(CONFIG_FILE);
    let fresh = {
        let _init = crate::init_lock();
        config.init::<B>(device)
    }
    .map_err(|source| CheckpointError::InvalidConfig {
        path: config_path,
        source,
    })?;
    let model = load_module(dir, MODEL_STEM, "generator", fresh, device)?;
    Ok((model, config))
}

/// Why a checkpoint could not be loaded to serve it ([`load_served`]).
#[derive(Debug, thiserror::Error)]
pub enum ServedModelError {
    /// The checkpoint itself (files, configuration, weights).
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    /// The neighbourhood asked for does not fit the model's pooling.
    #[error("--neighbours: {0}")]
    Neighbours(#[source] ModelError),
    /// The noise scale asked for is not a standard deviation.
    #[error("--noise-scale: {0}")]
    NoiseScale(#[source] ModelError),
}

/// How a checkpoint is served where that differs from how it was trained or
/// configured (`kigan eval|run|infer --neighbours`, `kigan eval --noise-scale`); the
/// default serves it as it is.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ServeOverrides {
    /// VAP-Net pools over each agent's that many nearest agents
    /// ([`KiGan::set_pool_neighbours`]).
    pub neighbours: Option<usize>,
    /// The noise's standard deviation ([`KiGanConfig::noise_scale`]).
    pub noise_scale: Option<f64>,
    /// Whether the last of the K samples is constant velocity ([`KiGanConfig::cv_sample`]).
    pub cv_sample: Option<bool>,
}

/// Loads the generator of `dir` as the evaluation and the infer stage serve it, with
/// `overrides` applied to the model and to the configuration returned.
pub fn load_served<B: Backend>(
    dir: impl AsRef<Path>,
    overrides: ServeOverrides,
    device: &B::Device,
) -> Result<(KiGan<B>, KiGanConfig), ServedModelError> {
    let (mut model, mut config) = load_model::<B>(dir, device)?;
    if let Some(k) = overrides.neighbours {
        model
            .set_pool_neighbours(k)
            .map_err(ServedModelError::Neighbours)?;
        config.pool_neighbours = k;
    }
    if let Some(s) = overrides.noise_scale {
        config.noise_scale = s;
        config.validate().map_err(ServedModelError::NoiseScale)?;
        model.noise_scale = s as f32;
    }
    if let Some(on) = overrides.cv_sample {
        config.cv_sample = on;
        model.cv_sample = on;
    }
    Ok((model, config))
}

/// Writes `discriminator.config.json`, `discriminator.mpk` and
/// `discriminator.manifest.json` into `dir`.
pub fn save_discriminator<B: Backend>(
    dir: impl AsRef<Path>,
    model: &Discriminator<B>,
    config: &DiscriminatorConfig,
) -> Result<(), CheckpointError> {
    save_module(
        dir.as_ref(),
        DISC_STEM,
        DISC_CONFIG_FILE,
        "discriminator",
        model,
        config,
        Precision::Full,
    )
}

/// Loads a discriminator saved by [`save_discriminator`].
pub fn load_discriminator<B: Backend>(
    dir: impl AsRef<Path>,
    device: &B::Device,
) -> Result<(Discriminator<B>, DiscriminatorConfig), CheckpointError> {
    let dir = dir.as_ref();
    let config_path = dir.join(DISC_CONFIG_FILE);
    let value: serde_json::Value = read_json(&config_path)?;
    let config = DiscriminatorConfig::from_value_with_defaults(value).map_err(|e| {
        CheckpointError::Parse {
            path: config_path.clone(),
            message: e.to_string(),
        }
    })?;
    if config.embedding_dim == 0 || config.encoder_hidden == 0 || config.mlp_dim == 0 {
        return Err(CheckpointError::InvalidConfig {
            path: config_path,
            source: ModelError::InvalidConfig("discriminator widths must be positive".into()),
        });
    }
    let fresh = {
        let _init = crate::init_lock();
        config.init::<B>(device)
    };
    let model = load_module(dir, DISC_STEM, "discriminator", fresh, device)?;
    Ok((model, config))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::batch::SceneBatch;
    use crate::generator::sample_noise;
    use crate::generator::tests::{synthetic_batch, test_config};
    use burn::backend::NdArray;
    use rand::SeedableRng;
    use rand::rngs::StdRng;

    type B = NdArray;

    fn saved(dir: &Path) -> (KiGan<B>, KiGanConfig) {
        let cfg = test_config().with_pool_every_step(true);
        let model = cfg.init::<B>(&Default::default()).expect("config");
        save_model(dir, &model, &cfg).expect("save");
        (model, cfg)
    }

    /// The positions `model` forecasts for a fixed two-scene batch and fixed noise.
    fn forecast(model: &KiGan<B>, cfg: &KiGanConfig) -> Vec<f32> {
        let dev = Default::default();
        let batch =
            SceneBatch::from_host(&synthetic_batch(&[3, 2], 3, cfg.obs_len, 2), &dev).expect("b");
        let noise = sample_noise(
            [2, 2, 3, cfg.noise_dim],
            &mut StdRng::seed_from_u64(1),
            &dev,
        );
        model
            .forward(&batch, noise)
            .expect("fwd")
            .positions
            .into_data()
            .to_vec()
            .expect("f32")
    }

    #[test]
    fn round_trip_gives_identical_outputs() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let (model, cfg) = saved(tmp.path());
        let dev = Default::default();
        let (loaded, loaded_cfg) = load_model::<B>(tmp.path(), &dev).expect("load");
        assert_eq!(loaded_cfg.to_string(), cfg.to_string());
        assert_eq!(forecast(&model, &cfg), forecast(&loaded, &cfg));
        assert_eq!(shapes::<B, _>(&model), shapes::<B, _>(&loaded));

        let d_cfg = cfg.discriminator().with_mlp_dim(16);
        let d = d_cfg.init::<B>(&dev);
        save_discriminator(tmp.path(), &d, &d_cfg).expect("save d");
        let (d2, _) = load_discriminator::<B>(tmp.path(), &dev).expect("load d");
        let traj = Tensor::<B, 4>::ones([1, 2, 5, 2], &dev);
        let s1: Vec<f32> = d.forward(traj.clone()).into_data().to_vec().expect("f32");
        let s2: Vec<f32> = d2.forward(traj).into_data().to_vec().expect("f32");
        assert_eq!(s1, s2);
    }

    /// Half precision: about half the bytes, outputs within f16 rounding of the full
    /// model's; a manifest written before the `precision` field loads as full.
    #[test]
    fn half_precision_is_half_the_size_and_close() {
        let full = tempfile::tempdir().expect("tempdir");
        let half = tempfile::tempdir().expect("tempdir");
        let (model, cfg) = saved(full.path());
        save_model_with(half.path(), &model, &cfg, Precision::Half).expect("save half");
        let size = |d: &Path| std::fs::metadata(d.join("model.mpk")).expect("mpk").len();
        let (f, h) = (size(full.path()), size(half.path()));
        assert!(h * 10 < f * 6, "half {h} bytes against full {f}");
        let manifest: Manifest =
            read_json(&half.path().join("model.manifest.json")).expect("manifest");
        assert_eq!(manifest.precision, Precision::Half);

        let dev = Default::default();
        let (loaded, _) = load_model::<B>(half.path(), &dev).expect("load half");
        let (x, y) = (forecast(&model, &cfg), forecast(&loaded, &cfg));
        let worst = x
            .iter()
            .zip(&y)
            .map(|(a, b)| (a - b).abs() / a.abs().max(1.0))
            .fold(0.0f32, f32::max);
        assert!(
            worst > 0.0,
            "f16 rounding changed nothing: not half precision"
        );
        assert!(worst < 1e-2, "relative error {worst}");

        // The manifest as written before precision was recorded: full.
        let path = full.path().join("model.manifest.json");
        let mut v: serde_json::Value = read_json(&path).expect("manifest");
        v.as_object_mut().expect("object").remove("precision");
        std::fs::write(&path, v.to_string()).expect("write");
        let (old, _) = load_model::<B>(full.path(), &dev).expect("load old manifest");
        assert_eq!(forecast(&old, &cfg), x);
    }

    #[test]
    fn truncated_or_corrupt_weights_are_errors() {
        let tmp = tempfile::tempdir().expect("tempdir");
        saved(tmp.path());
        let weights = tmp.path().join("model.mpk");
        let original = std::fs::read(&weights).expect("read");
        let dev = Default::default();

        std::fs::write(&weights, &original[..original.len() / 2]).expect("write");
        assert!(matches!(
            load_model::<B>(tmp.path(), &dev),
            Err(CheckpointError::Corrupt { .. })
        ));

        let mut flipped = original.clone();
        flipped[original.len() / 3] ^= 0x40;
        std::fs::write(&weights, &flipped).expect("write");
        assert!(matches!(
            load_model::<B>(tmp.path(), &dev),
            Err(CheckpointError::Corrupt { .. })
        ));

        // A truncated file whose manifest was "fixed up" still fails, in the decoder.
        let cut = &original[..original.len() - 7];
        std::fs::write(&weights, cut).expect("write");
        let manifest_path = tmp.path().join("model.manifest.json");
        let mut manifest: Manifest = read_json(&manifest_path).expect("manifest");
        manifest.weights_bytes = cut.len() as u64;
        manifest.weights_fnv1a64 = format!("{:016x}", fnv1a64(cut));
        std::fs::write(
            &manifest_path,
            serde_json::to_string(&manifest).expect("json"),
        )
        .expect("write");
        assert!(matches!(
            load_model::<B>(tmp.path(), &dev),
            Err(CheckpointError::Record { .. })
        ));

        std::fs::remove_file(&weights).expect("rm");
        assert!(matches!(
            load_model::<B>(tmp.path(), &dev),
            Err(CheckpointError::Io { .. })
        ));
    }

    /// A checkpoint written before a configuration field existed still loads (the field
    /// takes its default); a field the code does not know is an error naming the file.
    #[test]
    fn older_config_files_load_and_unknown_fields_are_errors() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let (_, cfg) = saved(tmp.path());
        let dev = Default::default();
        let cfg_path = tmp.path().join(CONFIG_FILE);
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&cfg_path).expect("read")).expect("json");
        let obj = v.as_object_mut().expect("object");
        assert!(obj.remove("cpu_threads").is_some());
        std::fs::write(&cfg_path, serde_json::to_string(&v).expect("json")).expect("write");
        let (_, loaded) = load_model::<B>(tmp.path(), &dev).expect("older config loads");
        assert_eq!(loaded.cpu_threads, KiGanConfig::new().cpu_threads);
        assert_eq!(loaded.mlp_dim, cfg.mlp_dim);

        v.as_object_mut()
            .expect("object")
            .insert("from_the_future".into(), serde_json::json!(1));
        std::fs::write(&cfg_path, serde_json::to_string(&v).expect("json")).expect("write");
        match load_model::<B>(tmp.path(), &dev) {
            Err(CheckpointError::Parse { path, message }) => {
                assert_eq!(path, cfg_path);
                assert!(message.contains("from_the_future"), "{message}");
            }
            other => panic!("expected a parse error, got {other:?}"),
        }
    }

    #[test]
    fn config_that_does_not_match_the_weights_is_an_error() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let (_, cfg) = saved(tmp.path());
        let dev = Default::default();
        let cfg_path = tmp.path().join(CONFIG_FILE);

        std::fs::write(
            &cfg_path,
            burn::config::config_to_json(&cfg.clone().with_mlp_dim(48)),
        )
        .expect("write");
        assert!(matches!(
            load_model::<B>(tmp.path(), &dev),
            Err(CheckpointError::Mismatch { .. })
        ));

        std::fs::write(
            &cfg_path,
            burn::config::config_to_json(&cfg.clone().with_use_motion(false)),
        )
        .expect("write");
        assert!(matches!(
            load_model::<B>(tmp.path(), &dev),
            Err(CheckpointError::Mismatch { .. })
        ));

        std::fs::write(
            &cfg_path,
            burn::config::config_to_json(&cfg.clone().with_decoder_hidden(4)),
        )
        .expect("write");
        assert!(matches!(
            load_model::<B>(tmp.path(), &dev),
            Err(CheckpointError::InvalidConfig { .. })
        ));

        std::fs::write(&cfg_path, "{ not json").expect("write");
        assert!(matches!(
            load_model::<B>(tmp.path(), &dev),
            Err(CheckpointError::Parse { .. })
        ));

        // A discriminator directory is not a generator.
        std::fs::write(&cfg_path, burn::config::config_to_json(&cfg)).expect("write");
        let manifest_path = tmp.path().join("model.manifest.json");
        let mut manifest: Manifest = read_json(&manifest_path).expect("manifest");
        manifest.kind = "discriminator".into();
        std::fs::write(
            &manifest_path,
            serde_json::to_string(&manifest).expect("json"),
        )
        .expect("write");
        assert!(matches!(
            load_model::<B>(tmp.path(), &dev),
            Err(CheckpointError::Manifest { .. })
        ));
    }
}
