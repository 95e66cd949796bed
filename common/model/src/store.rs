//! The checkpoint directory the trainer writes and the inference process watches, and
//! the records in it: each checkpoint's `meta.json` ([`CheckpointMeta`]) and the
//! run's loss log (`losses.jsonl`, [`EpochLog`]). Here, beside the model, so that
//! everything that reads a checkpoint folder (infer, eval, plot) needs no trainer.
//!
//! Layout:
//! ```text
//! CKPT/
//!   v000001/            one checkpoint: config.json, model.mpk, model.manifest.json,
//!                       discriminator.*, optim_g.mpk, optim_d.mpk, meta.json
//!   v000002/
//!   latest              pointer file: the name of the newest complete checkpoint
//!   best                pointer file: the one with the lowest validation ADE
//! ```
//! Each checkpoint is written into a temporary directory, every file fsynced, then the
//! directory is renamed into place and the parent fsynced; only then are the pointers
//! replaced, each by write-temp + fsync + rename. A reader that follows `latest` thus
//! never sees a half-written checkpoint, whatever moment the writer died at.
//! Versions increase monotonically across restarts (the next is one past the highest
//! directory present).

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Pointer file naming the newest checkpoint.
pub const LATEST: &str = "latest";
/// Pointer file naming the best checkpoint.
pub const BEST: &str = "best";
/// Metadata file inside each checkpoint.
pub const META: &str = "meta.json";

/// Why a checkpoint-directory operation failed.
#[derive(Debug, thiserror::Error)]
pub enum CkptDirError {
    #[error("checkpoint dir {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("checkpoint dir {path}: pointer names {name:?}, which is not a checkpoint")]
    BadPointer { path: PathBuf, name: String },
    #[error("checkpoint {path}: {message}")]
    Meta { path: PathBuf, message: String },
    #[error("checkpoint {path}: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// Another process (a second trainer) holds the folder's lock.
    #[error(
        "checkpoint dir {path}: another trainer is writing here (it holds {lock}); \
         stop it or pick another folder"
    )]
    Locked { path: PathBuf, lock: PathBuf },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CkptDirError + '_ {
    move |source| CkptDirError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// What the trainer records with every checkpoint.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CheckpointMeta {
    /// Monotonic version (also the directory name `v{version:06}`).
    pub version: u64,
    pub epoch: usize,
    pub step: u64,
    pub loss_g: f64,
    pub loss_d: f64,
    pub loss_variety: f64,
    /// Validation minADE / minFDE (m) per agent, if a validation set was given.
    pub val_ade: Option<f64>,
    pub val_fde: Option<f64>,
    /// Validation minADE / minFDE (m) per scene (one sample index for all of a
    /// window's agents, [`crate::eval`]); absent in checkpoints older than the field.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val_scene_ade: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val_scene_fde: Option<f64>,
    /// Hash of the training data (paths, sizes, window settings).
    pub data_fingerprint: String,
    pub obs_len: usize,
    pub pred_len: usize,
    /// Seconds since the Unix epoch.
    pub created_unix_s: u64,
    /// Whether optimizer state (for `--resume`) is stored.
    pub has_optimizer: bool,
    /// Where inside its run the checkpoint was taken (for an exact `--resume`).
    #[serde(default)]
    pub progress: TrainProgress,
    /// The command line that trained it (the last run, when resumed).
    #[serde(default)]
    pub command: Option<String>,
    /// The earlier rounds of a model fine-tuned from another checkpoint
    /// (`--init-from`), oldest first; empty for a model trained from scratch.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub history: Vec<TrainRound>,
}

/// What one round of training (one run, with its resumes) did to a model: recorded in
/// the [`CheckpointMeta::history`] of the models fine-tuned from it.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct TrainRound {
    pub command: Option<String>,
    pub data_fingerprint: String,
    pub epoch: usize,
    pub step: u64,
    /// Seconds of training and agent-windows seen in the round.
    pub train_s: f64,
    pub samples: u64,
    pub val_ade: Option<f64>,
    pub val_fde: Option<f64>,
}

/// A checkpoint's validation scores (m): minADE / minFDE per agent and per scene, the
/// two protocols of [`crate::eval`].
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Validation {
    pub ade: f64,
    pub fde: f64,
    pub scene_ade: f64,
    pub scene_fde: f64,
}

/// Which validation score ranks checkpoints: it names the `best` pointer and drives
/// the plateau halving and early stopping of the trainer.
///
/// Per agent alone rewards a spread of samples that no single one of them explains
/// a whole scene with; per scene alone, one coherent guess. Their sum is the default:
/// on the five ETH/UCY leave-one-out splits the checkpoints it chose on validation
/// scored better on the held-out scenes, in both protocols, than the per-agent pick
/// (`bench/results/training.md`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Selection {
    /// Per-agent minADE.
    Agent,
    /// Per-scene minADE.
    Scene,
    /// Per-agent plus per-scene minADE.
    #[default]
    Sum,
}

impl Selection {
    /// The score (lower is better) of per-agent and per-scene minADE; `None` when the
    /// one it needs is missing (an unvalidated checkpoint, or one older than the
    /// per-scene field), which ranks below every scored one.
    pub fn score(self, ade: Option<f64>, scene_ade: Option<f64>) -> Option<f64> {
        let s = match self {
            Selection::Agent => ade?,
            Selection::Scene => scene_ade?,
            Selection::Sum => ade? + scene_ade?,
        };
        s.is_finite().then_some(s)
    }

    /// The score of a validation.
    pub fn of(self, v: &Validation) -> Option<f64> {
        self.score(Some(v.ade), Some(v.scene_ade))
    }
}

impl std::fmt::Display for Selection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Selection::Agent => "agent",
            Selection::Scene => "scene",
            Selection::Sum => "sum",
        })
    }
}

impl CheckpointMeta {
    /// This checkpoint's validation, if it has every score.
    pub fn validation(&self) -> Option<Validation> {
        Some(Validation {
            ade: self.val_ade?,
            fde: self.val_fde?,
            scene_ade: self.val_scene_ade?,
            scene_fde: self.val_scene_fde?,
        })
    }

    /// This checkpoint's score under `select` (see [`Selection::score`]).
    pub fn score(&self, select: Selection) -> Option<f64> {
        select.score(self.val_ade, self.val_scene_ade)
    }

    /// The round that produced this checkpoint.
    pub fn round(&self) -> TrainRound {
        TrainRound {
            command: self.command.clone(),
            data_fingerprint: self.data_fingerprint.clone(),
            epoch: self.epoch,
            step: self.step,
            train_s: self.progress.train_s,
            samples: self.progress.samples,
            val_ade: self.val_ade,
            val_fde: self.val_fde,
        }
    }

    /// Every round behind this checkpoint, oldest first, ending with its own: the
    /// history a model fine-tuned from it inherits.
    pub fn rounds(&self) -> Vec<TrainRound> {
        let mut r = self.history.clone();
        r.push(self.round());
        r
    }

    /// Seconds of training in the rounds before this checkpoint's own (its
    /// [`history`](Self::history)): where a fine-tuned run's clock starts on the
    /// lineage's time axis (`kigan plot --losses` draws it after its parent).
    pub fn prior_train_s(&self) -> f64 {
        self.history.iter().map(|r| r.train_s).sum()
    }
}

/// The training loop's state beyond weights and optimizers.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct TrainProgress {
    /// Batches of `epoch` already trained (0 at an epoch boundary).
    pub batch_in_epoch: usize,
    /// Learning-rate multiplier.
    pub lr_scale: f64,
    /// Validations in a row without a new best.
    pub since_best: usize,
    /// Best validation score so far in this run, under its [`Selection`]. Progress
    /// written before the selection existed named a per-agent minADE `best_val_ade`;
    /// that is not a score of today's default, so it is not read: a run resumed from
    /// it takes its next validation as the best so far.
    pub best_score: Option<f64>,
    /// Loss sums of the steps of `epoch` trained so far.
    pub epoch_losses: LossSums,
    /// Training wall-clock seconds, over every resumed run.
    pub train_s: f64,
    /// Agent windows trained on, over every resumed run.
    pub samples: u64,
}

impl Default for TrainProgress {
    fn default() -> Self {
        TrainProgress {
            batch_in_epoch: 0,
            lr_scale: 1.0,
            since_best: 0,
            best_score: None,
            epoch_losses: Default::default(),
            train_s: 0.0,
            samples: 0,
        }
    }
}

/// Losses of one step (of the last discriminator and generator step in it).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct StepLosses {
    /// Discriminator loss, `d_real + d_fake` (2·ln 2 ≈ 1.386 at chance).
    pub d: f64,
    /// BCE of the discriminator on real trajectories.
    pub d_real: f64,
    /// BCE of the discriminator on generated trajectories.
    pub d_fake: f64,
    /// Share of real agents the discriminator calls real.
    pub d_acc_real: f64,
    /// Share of generated agents the discriminator calls fake.
    pub d_acc_fake: f64,
    /// Generator loss, `variety + adv_weight · adv`.
    pub g: f64,
    /// The generator's adversarial term (ln 2 ≈ 0.693 at chance).
    pub adv: f64,
    pub variety: f64,
    /// Global gradient norms before clipping.
    pub grad_norm_g: f64,
    pub grad_norm_d: f64,
}

impl StepLosses {
    /// Fields, in the order of [`StepLosses::to_array`].
    pub const FIELDS: usize = 10;

    /// The fields in declaration order.
    pub fn to_array(self) -> [f64; Self::FIELDS] {
        [
            self.d,
            self.d_real,
            self.d_fake,
            self.d_acc_real,
            self.d_acc_fake,
            self.g,
            self.adv,
            self.variety,
            self.grad_norm_g,
            self.grad_norm_d,
        ]
    }

    /// The inverse of [`StepLosses::to_array`].
    pub fn from_array(a: [f64; Self::FIELDS]) -> Self {
        let [
            d,
            d_real,
            d_fake,
            d_acc_real,
            d_acc_fake,
            g,
            adv,
            variety,
            gn_g,
            gn_d,
        ] = a;
        StepLosses {
            d,
            d_real,
            d_fake,
            d_acc_real,
            d_acc_fake,
            g,
            adv,
            variety,
            grad_norm_g: gn_g,
            grad_norm_d: gn_d,
        }
    }
}

/// Running sums of [`StepLosses`] over the steps of an epoch.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct LossSums {
    pub steps: u64,
    pub sums: Vec<f64>,
}

impl LossSums {
    /// Adds one step.
    pub fn add(&mut self, l: &StepLosses) {
        let a = l.to_array();
        if self.sums.len() != a.len() {
            self.sums = vec![0.0; a.len()];
        }
        for (s, v) in self.sums.iter_mut().zip(a) {
            *s += v;
        }
        self.steps += 1;
    }

    /// The mean of the steps added (zeros when none).
    pub fn mean(&self) -> StepLosses {
        let mut a = [0.0; StepLosses::FIELDS];
        if self.steps > 0 && self.sums.len() == a.len() {
            for (o, s) in a.iter_mut().zip(&self.sums) {
                *o = s / self.steps as f64;
            }
        }
        StepLosses::from_array(a)
    }
}

/// One line of `losses.jsonl`: the means of an epoch's steps and its validation.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpochLog {
    /// Epochs completed (1 = the first).
    pub epoch: usize,
    pub step: u64,
    /// Training seconds so far, over every resumed run.
    pub train_s: f64,
    pub lr_scale: f64,
    #[serde(flatten)]
    pub mean: StepLosses,
    pub val_ade: Option<f64>,
    pub val_fde: Option<f64>,
    /// Per scene; absent in logs older than the field.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val_scene_ade: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val_scene_fde: Option<f64>,
    /// The epoch was cut short (Ctrl-C, or a step or time budget): the means are of
    /// the steps it had, and a resumed run drops the line and writes the whole epoch's.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub partial: bool,
}

/// File of [`EpochLog`] lines in the checkpoint directory.
pub const LOSSES_FILE: &str = "losses.jsonl";

/// Reads `losses.jsonl`, skipping lines that do not parse (a line cut by a crash).
pub fn read_losses(path: &Path) -> std::io::Result<Vec<EpochLog>> {
    let text = std::fs::read_to_string(path)?;
    Ok(text
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect())
}

/// The checkpoint a path names, without creating anything: a folder holding
/// `config.json` is one checkpoint (its version from its `meta.json`, else 1); any
/// other folder is a checkpoint root, followed through the first of `pointers` it has
/// ([`LATEST`], [`BEST`]). `None`: no such folder, or none of the pointers written yet.
/// The one resolution of `kigan eval --checkpoint`, `kigan convert` and infer's watch.
pub fn resolve(path: &Path, pointers: &[&str]) -> Result<Option<(u64, PathBuf)>, CkptDirError> {
    if path.join(crate::checkpoint::CONFIG_FILE).is_file() {
        let version = CheckpointDir::meta(path).map(|m| m.version).unwrap_or(1);
        return Ok(Some((version.max(1), path.to_path_buf())));
    }
    if !path.is_dir() {
        return Ok(None);
    }
    let root = CheckpointDir {
        root: path.to_path_buf(),
    };
    for p in pointers {
        if let Some((version, dir)) = root.pointer(p)? {
            return Ok(Some((version.max(1), dir)));
        }
    }
    Ok(None)
}

/// The file whose lock a checkpoint folder's writer holds ([`CheckpointDir::lock`]).
pub const LOCK_FILE: &str = ".lock";

/// A checkpoint folder's writer lock; released when dropped.
#[derive(Debug)]
pub struct DirLock {
    _file: File,
}

/// A checkpoint directory.
#[derive(Debug, Clone)]
pub struct CheckpointDir {
    root: PathBuf,
}

/// Name of the directory of checkpoint `version`.
pub fn version_name(version: u64) -> String {
    format!("v{version:06}")
}

fn parse_version(name: &str) -> Option<u64> {
    name.strip_prefix('v')
        .filter(|s| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit()))?
        .parse()
        .ok()
}

fn fsync_dir(p: &Path) -> Result<(), CkptDirError> {
    File::open(p).and_then(|f| f.sync_all()).map_err(io(p))
}

fn fsync_tree(p: &Path) -> Result<(), CkptDirError> {
    for e in std::fs::read_dir(p).map_err(io(p))? {
        let e = e.map_err(io(p))?;
        let path = e.path();
        if path.is_file() {
            File::open(&path)
                .and_then(|f| f.sync_all())
                .map_err(io(&path))?;
        }
    }
    fsync_dir(p)
}

impl CheckpointDir {
    /// Opens (creating if needed) a checkpoint directory.
    pub fn open(root: impl Into<PathBuf>) -> Result<Self, CkptDirError> {
        let root = root.into();
        std::fs::create_dir_all(&root).map_err(io(&root))?;
        Ok(CheckpointDir { root })
    }

    /// Takes the folder's writer lock (an exclusive lock on `<root>/.lock`, held until
    /// the returned guard drops or the process ends, however it ends), so that two
    /// trainers never write checkpoints, pointers and temporary folders into one
    /// folder at once. Readers (inference, `kigan eval`) take no lock.
    pub fn lock(&self) -> Result<DirLock, CkptDirError> {
        let path = self.root.join(LOCK_FILE);
        let file = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .map_err(io(&path))?;
        match file.try_lock() {
            Ok(()) => Ok(DirLock { _file: file }),
            Err(std::fs::TryLockError::WouldBlock) => Err(CkptDirError::Locked {
                path: self.root.clone(),
                lock: path,
            }),
            Err(std::fs::TryLockError::Error(e)) => Err(io(&path)(e)),
        }
    }

    /// The root folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Complete checkpoint versions present, ascending.
    pub fn versions(&self) -> Result<Vec<u64>, CkptDirError> {
        let mut v = Vec::new();
        for e in std::fs::read_dir(&self.root).map_err(io(&self.root))? {
            let e = e.map_err(io(&self.root))?;
            if let Some(n) = e.file_name().to_str().and_then(parse_version)
                && e.path().join(META).is_file()
            {
                v.push(n);
            }
        }
        v.sort_unstable();
        Ok(v)
    }

    /// The next version to write.
    pub fn next_version(&self) -> Result<u64, CkptDirError> {
        Ok(self.versions()?.last().copied().unwrap_or(0) + 1)
    }

    /// Path of checkpoint `version`.
    pub fn path_of(&self, version: u64) -> PathBuf {
        self.root.join(version_name(version))
    }

    /// Writes checkpoint `meta.version`: `fill` writes the model files into the
    /// temporary directory it is given; then meta.json is added, everything fsynced and
    /// the directory renamed into place. Returns the final path.
    pub fn write<F>(&self, meta: &CheckpointMeta, fill: F) -> Result<PathBuf, CkptDirError>
    where
        F: FnOnce(&Path) -> Result<(), Box<dyn std::error::Error + Send + Sync>>,
    {
        let name = version_name(meta.version);
        let tmp = self
            .root
            .join(format!(".tmp-{name}-{}", std::process::id()));
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
        }
        std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
        let filled = (|| {
            fill(&tmp).map_err(|source| CkptDirError::Write {
                path: tmp.clone(),
                source,
            })?;
            let meta_json = serde_json::to_vec_pretty(meta).map_err(|e| CkptDirError::Meta {
                path: tmp.clone(),
                message: e.to_string(),
            })?;
            let mp = tmp.join(META);
            std::fs::write(&mp, meta_json).map_err(io(&mp))?;
            fsync_tree(&tmp)
        })();
        if let Err(e) = filled {
            // A full disk should not stay fuller by the half-written files.
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(e);
        }
        let dst = self.root.join(&name);
        if dst.exists() {
            std::fs::remove_dir_all(&dst).map_err(io(&dst))?;
        }
        std::fs::rename(&tmp, &dst).map_err(io(&dst))?;
        fsync_dir(&self.root)?;
        Ok(dst)
    }

    /// Atomically points `pointer` (`latest` or `best`) at `version`.
    pub fn set_pointer(&self, pointer: &str, version: u64) -> Result<(), CkptDirError> {
        let tmp = self
            .root
            .join(format!(".{pointer}.tmp-{}", std::process::id()));
        {
            let mut f = File::create(&tmp).map_err(io(&tmp))?;
            f.write_all(version_name(version).as_bytes())
                .map_err(io(&tmp))?;
            f.write_all(b"\n").map_err(io(&tmp))?;
            f.sync_all().map_err(io(&tmp))?;
        }
        let dst = self.root.join(pointer);
        std::fs::rename(&tmp, &dst).map_err(io(&dst))?;
        fsync_dir(&self.root)
    }

    /// The checkpoint a pointer names, if the pointer exists.
    pub fn pointer(&self, pointer: &str) -> Result<Option<(u64, PathBuf)>, CkptDirError> {
        let p = self.root.join(pointer);
        let text = match std::fs::read_to_string(&p) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(io(&p)(e)),
        };
        let name = text.trim().to_string();
        let version = parse_version(&name).ok_or_else(|| CkptDirError::BadPointer {
            path: p.clone(),
            name: name.clone(),
        })?;
        let dir = self.root.join(&name);
        if !dir.join(META).is_file() {
            return Err(CkptDirError::BadPointer { path: p, name });
        }
        Ok(Some((version, dir)))
    }

    /// Reads a checkpoint's metadata.
    pub fn meta(dir: &Path) -> Result<CheckpointMeta, CkptDirError> {
        let p = dir.join(META);
        let text = std::fs::read_to_string(&p).map_err(io(&p))?;
        serde_json::from_str(&text).map_err(|e| CkptDirError::Meta {
            path: p,
            message: e.to_string(),
        })
    }

    /// Removes all but the newest `keep` checkpoints (never the ones `latest` or `best`
    /// name) and stale temporary directories of dead writers.
    pub fn prune(&self, keep: usize) -> Result<(), CkptDirError> {
        let protect: Vec<u64> = [LATEST, BEST]
            .iter()
            .filter_map(|p| self.pointer(p).ok().flatten().map(|(v, _)| v))
            .collect();
        let versions = self.versions()?;
        let cut = versions.len().saturating_sub(keep);
        for &v in &versions[..cut] {
            if !protect.contains(&v) {
                let p = self.path_of(v);
                std::fs::remove_dir_all(&p).map_err(io(&p))?;
            }
        }
        let me = format!("-{}", std::process::id());
        for e in std::fs::read_dir(&self.root).map_err(io(&self.root))? {
            let e = e.map_err(io(&self.root))?;
            let n = e.file_name().to_string_lossy().to_string();
            if n.starts_with(".tmp-v") && !n.ends_with(&me) {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meta(v: u64) -> CheckpointMeta {
        CheckpointMeta {
            version: v,
            epoch: 0,
            step: 0,
            loss_g: 0.0,
            loss_d: 0.0,
            loss_variety: 0.0,
            val_ade: None,
            val_fde: None,
            val_scene_ade: None,
            val_scene_fde: None,
            data_fingerprint: "x".into(),
            obs_len: 12,
            pred_len: 12,
            created_unix_s: 0,
            has_optimizer: false,
            progress: TrainProgress::default(),
            command: None,
            history: Vec::new(),
        }
    }

    #[test]
    fn resolve_follows_pointers_and_creates_nothing() {
        let d = tempfile::tempdir().unwrap();
        let missing = d.path().join("typo");
        assert_eq!(resolve(&missing, &[LATEST, BEST]).unwrap(), None);
        assert!(
            !missing.exists(),
            "resolving a missing path must not create it"
        );
        let c = CheckpointDir::open(d.path().join("root")).unwrap();
        assert_eq!(
            resolve(c.root(), &[LATEST]).unwrap(),
            None,
            "no pointer yet"
        );
        for v in 1..=2 {
            c.write(&meta(v), |p| {
                std::fs::write(p.join(crate::checkpoint::CONFIG_FILE), b"{}")?;
                Ok(())
            })
            .unwrap();
        }
        c.set_pointer(LATEST, 2).unwrap();
        c.set_pointer(BEST, 1).unwrap();
        let (v, dir) = resolve(c.root(), &[BEST, LATEST]).unwrap().unwrap();
        assert_eq!((v, dir.clone()), (1, c.path_of(1)));
        assert_eq!(resolve(c.root(), &[LATEST]).unwrap().unwrap().0, 2);
        // One checkpoint folder stands for itself, its version from its meta.json.
        assert_eq!(
            resolve(&c.path_of(2), &[LATEST]).unwrap(),
            Some((2, c.path_of(2)))
        );
    }

    #[test]
    fn prior_train_s_sums_the_earlier_rounds_only() {
        let mut m = meta(3);
        m.progress.train_s = 50.0;
        assert_eq!(m.prior_train_s(), 0.0, "trained from scratch");
        let round = |train_s| TrainRound {
            train_s,
            ..TrainRound::default()
        };
        m.history = vec![round(120.0), round(30.5)];
        assert_eq!(m.prior_train_s(), 150.5);
        // A model fine-tuned from m starts after all three rounds.
        let mut child = meta(1);
        child.history = m.rounds();
        assert_eq!(child.prior_train_s(), 200.5);
    }

    #[test]
    fn versions_pointers_and_prune() {
        let d = tempfile::tempdir().unwrap();
        let c = CheckpointDir::open(d.path()).unwrap();
        assert_eq!(c.next_version().unwrap(), 1);
        for v in 1..=4 {
            c.write(&meta(v), |p| {
                std::fs::write(p.join("model.mpk"), b"w")?;
                Ok(())
            })
            .unwrap();
            c.set_pointer(LATEST, v).unwrap();
        }
        c.set_pointer(BEST, 1).unwrap();
        assert_eq!(c.next_version().unwrap(), 5);
        assert_eq!(c.pointer(LATEST).unwrap().unwrap().0, 4);
        c.prune(2).unwrap();
        assert_eq!(c.versions().unwrap(), vec![1, 3, 4], "best (1) is kept");
    }

    /// One writer at a time: a second lock on the folder is refused (and names the
    /// lock file) until the first is dropped.
    #[test]
    fn one_writer_holds_the_lock() {
        let d = tempfile::tempdir().unwrap();
        let c = CheckpointDir::open(d.path()).unwrap();
        let first = c.lock().unwrap();
        let again = CheckpointDir::open(d.path()).unwrap().lock();
        match again {
            Err(CkptDirError::Locked { lock, .. }) => assert_eq!(lock, d.path().join(LOCK_FILE)),
            other => panic!("a second writer got {other:?}"),
        }
        drop(first);
        c.lock().expect("free again once the first writer is gone");
        assert!(
            c.versions().unwrap().is_empty(),
            "the lock file is no checkpoint"
        );
    }

    #[test]
    fn a_failed_write_leaves_latest_alone() {
        let d = tempfile::tempdir().unwrap();
        let c = CheckpointDir::open(d.path()).unwrap();
        c.write(&meta(1), |_| Ok(())).unwrap();
        c.set_pointer(LATEST, 1).unwrap();
        let err = c.write(&meta(2), |p| {
            std::fs::write(p.join("model.mpk"), b"half")?;
            Err("disk full".into())
        });
        assert!(err.is_err());
        assert_eq!(c.pointer(LATEST).unwrap().unwrap().0, 1);
        assert_eq!(
            c.versions().unwrap(),
            vec![1],
            "the half-written one is not a checkpoint"
        );
        let left: Vec<_> = std::fs::read_dir(d.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .filter(|n| n.to_string_lossy().starts_with(".tmp-"))
            .collect();
        assert!(left.is_empty(), "half-written files left behind: {left:?}");
    }

    #[test]
    fn selection_scores_by_agent_scene_or_their_sum() {
        let mut m = meta(1);
        m.val_ade = Some(0.25);
        m.val_scene_ade = Some(0.5);
        assert_eq!(m.score(Selection::Agent), Some(0.25));
        assert_eq!(m.score(Selection::Scene), Some(0.5));
        assert_eq!(m.score(Selection::Sum), Some(0.75));
        // A checkpoint older than the per-scene field ranks only per agent.
        m.val_scene_ade = None;
        assert_eq!(m.score(Selection::Agent), Some(0.25));
        assert_eq!(m.score(Selection::Sum), None);
        m.val_ade = Some(f64::NAN);
        assert_eq!(m.score(Selection::Agent), None, "NaN is no score");
    }

    #[test]
    fn old_meta_and_progress_still_load() {
        // A meta.json written before the per-scene fields, its progress naming the
        // best score by its old name.
        let mut v = serde_json::to_value(meta(3)).unwrap();
        let o = v.as_object_mut().unwrap();
        assert!(!o.contains_key("val_scene_ade"), "None is not written");
        let p = o["progress"].as_object_mut().unwrap();
        let best = p.remove("best_score").unwrap();
        assert!(best.is_null());
        p.insert("best_val_ade".into(), serde_json::json!(0.3));
        let m: CheckpointMeta = serde_json::from_value(v).unwrap();
        assert_eq!(
            m.progress.best_score, None,
            "a per-agent minADE is no sum score"
        );
        assert_eq!(m.val_scene_ade, None);
        assert_eq!(m.validation(), None);
    }
}
