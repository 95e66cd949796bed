//! The embedded default data: SinD-format recordings generated on first use into a cache
//! folder (never committed), so that `kigan run` with no arguments has vehicles at a
//! signalized intersection to serve and to train on.
//!
//! A recording is generated into a temporary sibling folder and renamed into place, so
//! a folder under the cache is always complete; an interrupted generation leaves only a
//! temporary folder, which the next call removes.

use std::path::{Path, PathBuf};

use kigan_common::synth::{SynthConfig, SynthError, generate};

/// Environment variable naming the cache folder (default `./cache`).
pub const CACHE_ENV: &str = "KIGAN_CACHE";

/// The cache folder: `$KIGAN_CACHE`, else `cache` under the working directory.
pub fn cache_root() -> PathBuf {
    match std::env::var_os(CACHE_ENV) {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => PathBuf::from("cache"),
    }
}

/// Why the default data could not be made.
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
}

/// A generated recording's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Recipe {
    pub seed: u64,
    pub minutes: f64,
    pub density: f64,
}

impl Recipe {
    /// The folder name that identifies the recipe.
    pub fn folder(&self) -> String {
        format!(
            "synth-s{}-m{}-d{}",
            self.seed,
            trim(self.minutes),
            trim(self.density)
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
    fn generated_once_then_reused() {
        let root = tempfile::tempdir().unwrap();
        let r = Recipe {
            seed: 3,
            minutes: 0.2,
            density: 1.0,
        };
        assert_eq!(r.folder(), "synth-s3-m0.2-d1");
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
    }
}
