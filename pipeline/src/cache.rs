//! The embedded defaults of the main job: SinD-format recordings generated on first use
//! into a cache folder (never committed), so that `kigan run` with no arguments has
//! vehicles at a signalized intersection to serve and to train on; and the shipped
//! models, committed under `models/<name>/` (each one checkpoint version folder as the
//! trainer writes it: `config.json`, weights, `meta.json`, …), of which
//! [`DEFAULT_MODEL`] is what the main job serves from the start and fine-tunes.
//!
//! A recording is generated into a temporary sibling folder and renamed into place, so
//! a folder under the cache is always complete; an interrupted generation leaves only a
//! temporary folder, which the next call removes. A model is installed into a
//! checkpoint root the same way ([`install_model`]).

use std::path::{Path, PathBuf};

use kigan_model::checkpoint::CONFIG_FILE;
use kigan_model::store::{CheckpointDir, CkptDirError, LATEST, META, version_name};
use kigan_synth::{Realism, SynthConfig, SynthError, generate};

/// Environment variable naming the cache folder (default `./cache`).
pub const CACHE_ENV: &str = "KIGAN_CACHE";

/// The cache folder: `$KIGAN_CACHE`, else `cache` under the working directory.
pub fn cache_root() -> PathBuf {
    match std::env::var_os(CACHE_ENV) {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => PathBuf::from("cache"),
    }
}

/// Environment variable naming the folder of shipped models (default: `models/` of
/// the workspace this binary was built from).
pub const MODELS_ENV: &str = "KIGAN_MODELS";

/// The model the main job serves and fine-tunes: `<models>/synth-vehicles`.
pub const DEFAULT_MODEL: &str = "synth-vehicles";

/// The folder of shipped models: `$KIGAN_MODELS`, else `models` in the workspace
/// (located at compile time, the parent of the pipeline crate).
pub fn models_root() -> PathBuf {
    match std::env::var_os(MODELS_ENV) {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => {
            let krate = Path::new(env!("CARGO_MANIFEST_DIR"));
            krate.parent().unwrap_or(krate).join("models")
        }
    }
}

/// The main job's default model folder, `<models>/`[`DEFAULT_MODEL`].
pub fn default_model() -> PathBuf {
    models_root().join(DEFAULT_MODEL)
}

/// Why the default data could not be made or a model not installed.
#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    #[error("cache {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cache {path}: generating the recording failed: {source}")]
    Synth {
        path: PathBuf,
        #[source]
        source: SynthError,
    },
    #[error("model {path} is missing")]
    ModelMissing { path: PathBuf },
    #[error("model {path} is not a checkpoint folder: it has no {file}")]
    NotAModel { path: PathBuf, file: &'static str },
    #[error("model {path}: {source}")]
    Ckpt {
        path: PathBuf,
        #[source]
        source: CkptDirError,
    },
}

/// Checks that `dir` is one checkpoint version folder (it has `config.json` and
/// `meta.json`); the weights themselves are checked when infer loads it.
pub fn check_model(dir: &Path) -> Result<(), CacheError> {
    if !dir.is_dir() {
        return Err(CacheError::ModelMissing {
            path: dir.to_path_buf(),
        });
    }
    for file in [CONFIG_FILE, META] {
        if !dir.join(file).is_file() {
            return Err(CacheError::NotAModel {
                path: dir.to_path_buf(),
                file,
            });
        }
    }
    Ok(())
}

/// The version a checkpoint folder's `meta.json` records (read leniently; 1 when it
/// has none).
fn model_version(dir: &Path) -> u64 {
    std::fs::read_to_string(dir.join(META))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v.get("version").and_then(|v| v.as_u64()))
        .unwrap_or(1)
        .max(1)
}

/// Installs the checkpoint folder `model` into the checkpoint root `root` as its own
/// version (from its `meta.json`), byte for byte, and points `latest` at it, so that
/// infer serves it from the start and a trainer writing into `root` numbers its own
/// checkpoints after it. Copied into a temporary folder, fsynced and renamed into place
/// (the trainer's protocol). Returns the version.
pub fn install_model(root: &Path, model: &Path) -> Result<u64, CacheError> {
    check_model(model)?;
    let ckpt = |source| CacheError::Ckpt {
        path: model.to_path_buf(),
        source,
    };
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| CacheError::Io { path, source }
    };
    let dir = CheckpointDir::open(root).map_err(ckpt)?;
    let version = model_version(model);
    let name = version_name(version);
    let tmp = root.join(format!(".tmp-{name}-{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    for e in std::fs::read_dir(model).map_err(io(model))? {
        let e = e.map_err(io(model))?;
        let src = e.path();
        if !src.is_file() {
            continue;
        }
        let dst = tmp.join(e.file_name());
        std::fs::copy(&src, &dst).map_err(io(&dst))?;
        std::fs::File::open(&dst)
            .and_then(|f| f.sync_all())
            .map_err(io(&dst))?;
    }
    std::fs::File::open(&tmp)
        .and_then(|f| f.sync_all())
        .map_err(io(&tmp))?;
    let dst = dir.path_of(version);
    if dst.exists() {
        std::fs::remove_dir_all(&dst).map_err(io(&dst))?;
    }
    std::fs::rename(&tmp, &dst).map_err(io(&dst))?;
    dir.set_pointer(LATEST, version).map_err(ckpt)?;
    tracing::info!(model = %model.display(), root = %root.display(), name, "model installed");
    Ok(version)
}

/// A generated recording's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Recipe {
    pub seed: u64,
    pub minutes: f64,
    pub density: f64,
    /// The drone realism profile ([`kigan_synth::Realism::drone`]) instead of
    /// the idealised traffic.
    pub drone: bool,
}

impl Recipe {
    /// The folder name that identifies the recipe.
    pub fn folder(&self) -> String {
        format!(
            "synth-s{}-m{}-d{}{}",
            self.seed,
            trim(self.minutes),
            trim(self.density),
            if self.drone { "-drone" } else { "" }
        )
    }
}

fn trim(x: f64) -> String {
    let s = format!("{x:.3}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

/// The recording of `recipe` under `root/synth/`, generated if absent. Returns the
/// folder and whether it was generated now.
pub fn recording(root: &Path, recipe: Recipe) -> Result<(PathBuf, bool), CacheError> {
    let parent = root.join("synth");
    let dir = parent.join(recipe.folder());
    if dir.is_dir() {
        return Ok((dir, false));
    }
    std::fs::create_dir_all(&parent).map_err(|source| CacheError::Io {
        path: parent.clone(),
        source,
    })?;
    let tmp = parent.join(format!(".{}.tmp-{}", recipe.folder(), std::process::id()));
    if tmp.exists() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    let cfg = SynthConfig {
        seed: recipe.seed,
        minutes: recipe.minutes,
        density: recipe.density,
        realism: if recipe.drone {
            Realism::drone()
        } else {
            Realism::default()
        },
        ..SynthConfig::default()
    };
    generate(&cfg, &tmp).map_err(|source| CacheError::Synth {
        path: dir.clone(),
        source,
    })?;
    match std::fs::rename(&tmp, &dir) {
        Ok(()) => Ok((dir, true)),
        // Another process finished the same recipe first: use theirs.
        Err(_) if dir.is_dir() => {
            let _ = std::fs::remove_dir_all(&tmp);
            Ok((dir, false))
        }
        Err(source) => Err(CacheError::Io { path: dir, source }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_model_is_installed_as_its_own_version() {
        let tmp = tempfile::tempdir().unwrap();
        let model = tmp.path().join("models").join("m");
        std::fs::create_dir_all(&model).unwrap();
        std::fs::write(model.join(CONFIG_FILE), b"{}").unwrap();
        std::fs::write(model.join("model.mpk"), b"weights").unwrap();
        std::fs::write(model.join(META), br#"{"version": 7, "val_ade": 0.25}"#).unwrap();
        let root = tmp.path().join("ckpt");
        assert_eq!(install_model(&root, &model).unwrap(), 7);
        let c = CheckpointDir::open(&root).unwrap();
        let (v, dir) = c.pointer(LATEST).unwrap().expect("latest");
        assert_eq!((v, dir.clone()), (7, root.join("v000007")));
        assert_eq!(std::fs::read(dir.join("model.mpk")).unwrap(), b"weights");
        assert_eq!(c.next_version().unwrap(), 8, "a trainer numbers after it");
        // No temporary folder is left behind.
        let names: Vec<_> = std::fs::read_dir(&root)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
            .collect();
        assert!(names.iter().all(|n| !n.starts_with('.')), "{names:?}");
    }

    #[test]
    fn a_missing_or_incomplete_model_is_named() {
        let tmp = tempfile::tempdir().unwrap();
        let missing = tmp.path().join("nope");
        assert!(matches!(
            check_model(&missing),
            Err(CacheError::ModelMissing { .. })
        ));
        std::fs::create_dir_all(&missing).unwrap();
        std::fs::write(missing.join(CONFIG_FILE), b"{}").unwrap();
        let e = install_model(&tmp.path().join("ckpt"), &missing).unwrap_err();
        assert!(e.to_string().contains("meta.json"), "{e}");
        assert!(!tmp.path().join("ckpt").join(LATEST).exists());
    }

    #[test]
    fn generated_once_then_reused() {
        let root = tempfile::tempdir().unwrap();
        let r = Recipe {
            seed: 3,
            minutes: 0.2,
            density: 1.0,
            drone: false,
        };
        assert_eq!(r.folder(), "synth-s3-m0.2-d1");
        let drone = Recipe { drone: true, ..r };
        assert_eq!(drone.folder(), "synth-s3-m0.2-d1-drone");
        let (dir, made) = recording(root.path(), r).unwrap();
        assert!(made && dir.join("recording_metas.csv").is_file());
        let before = std::fs::metadata(dir.join("Veh_smoothed_tracks.csv"))
            .unwrap()
            .modified()
            .unwrap();
        let (again, made) = recording(root.path(), r).unwrap();
        assert!(!made);
        assert_eq!(again, dir);
        let after = std::fs::metadata(dir.join("Veh_smoothed_tracks.csv"))
            .unwrap()
            .modified()
            .unwrap();
        assert_eq!(before, after);
        // No temporary folder is left behind.
        let names: Vec<_> = std::fs::read_dir(root.path().join("synth"))
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 1, "{names:?}");
        // The drone recipe is a recording of its own, made with the realism profile.
        let (ddir, made) = recording(root.path(), drone).unwrap();
        assert!(made && ddir != dir);
        let tracks = |d: &Path| std::fs::read(d.join("Veh_smoothed_tracks.csv")).unwrap();
        assert_ne!(tracks(&ddir), tracks(&dir));
    }
}
