//! Training data: observation windows (with their futures) from SinD recording folders,
//! generated or real, and ETH/UCY leave-one-out scenes, split into train and validation.
//!
//! Splits:
//! * `--val PATH…`: the given recordings are the validation set (split by recording —
//!   the right choice for generated data: train on some seeds, validate on another);
//! * otherwise by time: in every training recording the last `val_fraction` of the
//!   frames is validation; windows whose span (observed + future) crosses the boundary
//!   are dropped, so no frame is seen by both sides;
//! * ETH/UCY `--eth-scene X`: the standard leave-one-out split (train = other scenes'
//!   `train/` files, validation = other scenes' `val/` files).

use std::path::{Path, PathBuf};

use kigan_data::dataset::{Dataset, DatasetError};
use kigan_data::ethucy::{self, EthUcyError};
use kigan_data::window::{SceneWindow, WindowError};
use kigan_model::eval::dataset_windows;

/// Why the training data could not be assembled.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("training data: {0}")]
    Dataset(#[from] DatasetError),
    #[error("training data: {0}")]
    EthUcy(#[from] EthUcyError),
    #[error("training data: {0}")]
    Window(#[from] WindowError),
    #[error(
        "training data: no training windows with {obs} observed + {pred} future frames in {paths:?}"
    )]
    NoWindows {
        obs: usize,
        pred: usize,
        paths: Vec<PathBuf>,
    },
}

/// What to train on.
#[derive(Debug, Clone, Default)]
pub struct DataSpec {
    /// SinD recording folders or ETH/UCY files/folders.
    pub train: Vec<PathBuf>,
    /// Validation recordings (split by recording); empty = split by time.
    pub val: Vec<PathBuf>,
    /// ETH/UCY root and held-out scene (leave-one-out), instead of `train`/`val`.
    pub eth: Option<(PathBuf, String)>,
    pub obs_len: usize,
    pub pred_len: usize,
    /// Window stride for training windows.
    pub stride: u32,
    /// Share of each recording's frames used for validation when splitting by time.
    pub val_fraction: f64,
}

/// The assembled windows.
#[derive(Debug, Clone)]
pub struct TrainData {
    pub train: Vec<SceneWindow>,
    pub val: Vec<SceneWindow>,
    /// Seconds per frame of the (first) dataset, for the CV baseline.
    pub dt_s: f64,
    /// Stable hash of the data and window settings.
    pub fingerprint: String,
    pub description: String,
}

fn fnv(h: &mut u64, bytes: &[u8]) {
    for b in bytes {
        *h ^= u64::from(*b);
        *h = h.wrapping_mul(0x100_0000_01b3);
    }
}

fn fingerprint_paths(paths: &[PathBuf], h: &mut u64) {
    for p in paths {
        fnv(h, p.to_string_lossy().as_bytes());
        let files: Vec<PathBuf> = if p.is_dir() {
            let mut v: Vec<PathBuf> = std::fs::read_dir(p)
                .map(|rd| rd.filter_map(|e| e.ok().map(|e| e.path())).collect())
                .unwrap_or_default();
            v.sort();
            v
        } else {
            vec![p.clone()]
        };
        for f in files {
            if let Ok(m) = std::fs::metadata(&f) {
                fnv(
                    h,
                    f.file_name()
                        .map(|n| n.to_string_lossy().to_string())
                        .unwrap_or_default()
                        .as_bytes(),
                );
                fnv(h, &m.len().to_le_bytes());
            }
        }
    }
}

fn time_split(
    windows: Vec<SceneWindow>,
    ds: &Dataset,
    spec: &DataSpec,
) -> (Vec<SceneWindow>, Vec<SceneWindow>) {
    let (first, last) = match (ds.frames.first(), ds.frames.last()) {
        (Some(a), Some(b)) => (a.frame, b.frame),
        _ => return (windows, Vec::new()),
    };
    let boundary = first + ((last - first) as f64 * (1.0 - spec.val_fraction)).round() as u32;
    let (mut tr, mut va) = (Vec::new(), Vec::new());
    for w in windows {
        let start = w.frame + 1 - spec.obs_len as u32;
        let end = w.frame + spec.pred_len as u32;
        if end < boundary {
            tr.push(w);
        } else if start >= boundary {
            va.push(w);
        }
    }
    (tr, va)
}

impl TrainData {
    /// Loads and windows everything `spec` names.
    pub fn load(spec: &DataSpec) -> Result<TrainData, DataError> {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        fnv(
            &mut h,
            format!(
                "{}/{}/{}/{}",
                spec.obs_len, spec.pred_len, spec.stride, spec.val_fraction
            )
            .as_bytes(),
        );
        let mut train = Vec::new();
        let mut val = Vec::new();
        let mut dt_s = None;
        let description;
        let mut all_paths = Vec::new();
        if let Some((root, scene)) = &spec.eth {
            let split = ethucy::loo_split(root, scene)?;
            let tr = ethucy_windows(&split.train, spec)?;
            let va = ethucy_windows(&split.val, spec)?;
            train = tr;
            val = va;
            dt_s = Some(ethucy::STEP_S);
            fingerprint_paths(&split.train, &mut h);
            fingerprint_paths(&split.val, &mut h);
            all_paths.extend(split.train.iter().cloned());
            description = format!("ETH/UCY leave-one-out, held-out scene {scene}");
        } else {
            for p in &spec.train {
                let ds = Dataset::load(p)?;
                dt_s.get_or_insert(ds.dt_s);
                let ws = dataset_windows(&ds, spec.obs_len, spec.pred_len, spec.stride)?;
                if spec.val.is_empty() {
                    let (tr, va) = time_split(ws, &ds, spec);
                    train.extend(tr);
                    val.extend(va);
                } else {
                    train.extend(ws);
                }
            }
            for p in &spec.val {
                let ds = Dataset::load(p)?;
                val.extend(dataset_windows(
                    &ds,
                    spec.obs_len,
                    spec.pred_len,
                    spec.stride,
                )?);
            }
            fingerprint_paths(&spec.train, &mut h);
            fingerprint_paths(&spec.val, &mut h);
            all_paths.extend(spec.train.iter().cloned());
            description = if spec.val.is_empty() {
                format!(
                    "{} recording(s), last {:.0} % of frames for validation",
                    spec.train.len(),
                    spec.val_fraction * 100.0
                )
            } else {
                format!(
                    "{} training / {} validation recording(s)",
                    spec.train.len(),
                    spec.val.len()
                )
            };
        }
        if train.is_empty() {
            return Err(DataError::NoWindows {
                obs: spec.obs_len,
                pred: spec.pred_len,
                paths: all_paths,
            });
        }
        Ok(TrainData {
            train,
            val,
            dt_s: dt_s.unwrap_or(0.1),
            fingerprint: format!("{h:016x}"),
            description,
        })
    }
}

fn ethucy_windows(files: &[PathBuf], spec: &DataSpec) -> Result<Vec<SceneWindow>, DataError> {
    let mut out = Vec::new();
    for f in files {
        let ds = Dataset::load(f)?;
        out.extend(dataset_windows(
            &ds,
            spec.obs_len,
            spec.pred_len,
            spec.stride,
        )?);
    }
    Ok(out)
}

/// True if `p` looks like something [`Dataset::load`] takes.
pub fn is_data_path(p: &Path) -> bool {
    p.exists()
}
