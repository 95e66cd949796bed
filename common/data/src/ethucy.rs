//! The ETH/UCY pedestrian benchmark: a reader for its plain-text files (frame, id, x, y;
//! tabs or spaces; ids and frames written as ints or floats; 10 raw frames per step =
//! 0.4 s; frames, ids and positions checked against the readers' `table::limits`) and
//! the standard leave-one-out split built from `eth_ucy/{train,val}`, so the
//! model can be compared with the literature's 8-observed / 12-predicted numbers.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::agent::AgentClass;
use crate::table::{check_range, limits};
use crate::window::{AgentState, FrameData};

/// Raw frame ids per data step.
pub const RAW_FRAMES_PER_STEP: i64 = 10;
/// Seconds per data step (2.5 Hz).
pub const STEP_S: f64 = 0.4;
/// Nominal footprint given to pedestrians (the files carry no size), metres.
pub const PED_SIZE: f32 = 0.5;

/// Why an ETH/UCY file or split could not be read.
#[derive(Debug, thiserror::Error)]
pub enum EthUcyError {
    #[error("{path}: cannot read: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: empty file")]
    Empty { path: PathBuf },
    #[error("{path}: line {line}, column {column}: {reason} (cell {value:?})")]
    Cell {
        path: PathBuf,
        line: u64,
        column: &'static str,
        value: String,
        reason: String,
    },
    #[error("{path}: line {line}: expected 4 fields (frame, id, x, y), found {found}")]
    Fields {
        path: PathBuf,
        line: u64,
        found: usize,
    },
    #[error("{path}: line {line}: agent {id} appears twice in raw frame {frame}")]
    Duplicate {
        path: PathBuf,
        line: u64,
        id: i64,
        frame: i64,
    },
    #[error("{root}: unknown ETH/UCY scene {scene:?} (known: eth, hotel, univ, zara1, zara2)")]
    UnknownScene { root: PathBuf, scene: String },
    #[error("{dir}: no ETH/UCY files found")]
    NoFiles { dir: PathBuf },
}

/// One row of an ETH/UCY file.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EthRow {
    pub raw_frame: i64,
    pub id: i64,
    pub x: f64,
    pub y: f64,
}

/// A parsed ETH/UCY file.
#[derive(Debug, Clone, PartialEq)]
pub struct EthFile {
    pub path: PathBuf,
    pub rows: Vec<EthRow>,
}

fn parse_int(s: &str) -> Option<i64> {
    if let Ok(v) = s.parse::<i64>() {
        return Some(v);
    }
    let v: f64 = s.parse().ok()?;
    (v.is_finite() && v.fract() == 0.0 && v.abs() < 9.0e15).then_some(v as i64)
}

impl EthFile {
    /// Reads one file.
    pub fn read(path: &Path) -> Result<EthFile, EthUcyError> {
        let text = std::fs::read_to_string(path).map_err(|source| EthUcyError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let mut rows = Vec::new();
        let mut seen = std::collections::HashSet::new();
        for (i, line) in text.lines().enumerate() {
            let line_no = i as u64 + 1;
            let fields: Vec<&str> = line.split_whitespace().collect();
            if fields.is_empty() {
                continue;
            }
            if fields.len() != 4 {
                return Err(EthUcyError::Fields {
                    path: path.to_path_buf(),
                    line: line_no,
                    found: fields.len(),
                });
            }
            let cell = |k: usize, column: &'static str, reason: &str| EthUcyError::Cell {
                path: path.to_path_buf(),
                line: line_no,
                column,
                value: fields[k].to_string(),
                reason: reason.to_string(),
            };
            let raw_frame =
                parse_int(fields[0]).ok_or_else(|| cell(0, "frame", "not an integer"))?;
            if raw_frame.abs() > limits::RAW_FRAME_ID {
                return Err(cell(
                    0,
                    "frame",
                    &format!(
                        "frame id out of range (expected -{0} to {0})",
                        limits::RAW_FRAME_ID
                    ),
                ));
            }
            let id = parse_int(fields[1]).ok_or_else(|| cell(1, "id", "not an integer"))?;
            if !(0..=i64::from(u32::MAX)).contains(&id) {
                return Err(cell(
                    1,
                    "id",
                    "agent id out of range (expected 0 to 4294967295)",
                ));
            }
            let num = |k: usize, column: &'static str| -> Result<f64, EthUcyError> {
                let v: f64 = fields[k]
                    .parse()
                    .map_err(|_| cell(k, column, "not a number"))?;
                if !v.is_finite() {
                    return Err(cell(k, column, "non-finite number (NaN or infinity)"));
                }
                check_range(v, -limits::POSITION_M, limits::POSITION_M, "position", "m")
                    .map_err(|reason| cell(k, column, &reason.to_string()))?;
                Ok(v)
            };
            let x = num(2, "x")?;
            let y = num(3, "y")?;
            if !seen.insert((raw_frame, id)) {
                return Err(EthUcyError::Duplicate {
                    path: path.to_path_buf(),
                    line: line_no,
                    id,
                    frame: raw_frame,
                });
            }
            rows.push(EthRow {
                raw_frame,
                id,
                x,
                y,
            });
        }
        if rows.is_empty() {
            return Err(EthUcyError::Empty {
                path: path.to_path_buf(),
            });
        }
        Ok(EthFile {
            path: path.to_path_buf(),
            rows,
        })
    }

    /// Distinct pedestrian ids.
    pub fn track_count(&self) -> usize {
        self.rows
            .iter()
            .map(|r| r.id)
            .collect::<std::collections::BTreeSet<_>>()
            .len()
    }

    /// Converts to data frames (raw frame / 10), velocities and accelerations by
    /// backward differences over the actual time between a track's samples (the first
    /// sample of a track copies the next one's), phase unknown, pedestrians of
    /// [`PED_SIZE`]. Agent ids are `id_offset + id`, so files can be concatenated.
    pub fn to_frames(&self, id_offset: u32) -> Vec<FrameData> {
        let mut by_track: BTreeMap<i64, Vec<EthRow>> = BTreeMap::new();
        for r in &self.rows {
            by_track.entry(r.id).or_default().push(*r);
        }
        let mut by_frame: BTreeMap<i64, Vec<AgentState>> = BTreeMap::new();
        for (id, mut rs) in by_track {
            rs.sort_by_key(|r| r.raw_frame);
            let n = rs.len();
            let mut v = vec![[0.0f64; 2]; n];
            for k in 1..n {
                let dt = (rs[k].raw_frame - rs[k - 1].raw_frame) as f64
                    / RAW_FRAMES_PER_STEP as f64
                    * STEP_S;
                v[k] = [(rs[k].x - rs[k - 1].x) / dt, (rs[k].y - rs[k - 1].y) / dt];
            }
            if n > 1 {
                v[0] = v[1];
            }
            let mut a = vec![[0.0f64; 2]; n];
            for k in 1..n {
                let dt = (rs[k].raw_frame - rs[k - 1].raw_frame) as f64
                    / RAW_FRAMES_PER_STEP as f64
                    * STEP_S;
                a[k] = [(v[k][0] - v[k - 1][0]) / dt, (v[k][1] - v[k - 1][1]) / dt];
            }
            if n > 2 {
                a[0] = a[1];
            }
            for (k, r) in rs.iter().enumerate() {
                by_frame
                    .entry(r.raw_frame.div_euclid(RAW_FRAMES_PER_STEP))
                    .or_default()
                    .push(AgentState {
                        id: id_offset.wrapping_add(id as u32),
                        class: AgentClass::Pedestrian,
                        x: r.x as f32,
                        y: r.y as f32,
                        vx: v[k][0] as f32,
                        vy: v[k][1] as f32,
                        ax: a[k][0] as f32,
                        ay: a[k][1] as f32,
                        length: PED_SIZE,
                        width: PED_SIZE,
                    });
            }
        }
        by_frame
            .into_iter()
            .filter(|(f, _)| *f >= 0)
            .map(|(f, agents)| FrameData {
                frame: f as u32,
                timestamp_ms: f as f64 * STEP_S * 1000.0,
                phase: crate::signal::phase::UNKNOWN,
                agents,
            })
            .collect()
    }
}

/// The five leave-one-out scenes of the literature.
pub const SCENES: [&str; 5] = ["eth", "hotel", "univ", "zara1", "zara2"];

/// The scene a file belongs to, from its name (`biwi_eth_train.txt` → eth;
/// `students001`, `students003` → univ; `crowds_zara03` and `uni_examples` are
/// training-only material and belong to no test scene).
pub fn scene_of(file_name: &str) -> Option<&'static str> {
    let n = file_name.to_ascii_lowercase();
    if n.contains("biwi_eth") || n.starts_with("eth") {
        Some("eth")
    } else if n.contains("hotel") {
        Some("hotel")
    } else if n.contains("zara01") || n.contains("zara1") {
        Some("zara1")
    } else if n.contains("zara02") || n.contains("zara2") {
        Some("zara2")
    } else if n.contains("students001") || n.contains("students003") {
        Some("univ")
    } else {
        None
    }
}

/// Leave-one-out split for one scene.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LooSplit {
    pub scene: String,
    /// `train/` files of every other scene (and the training-only files).
    pub train: Vec<PathBuf>,
    /// `val/` files of every other scene (and the training-only files).
    pub val: Vec<PathBuf>,
    /// The held-out scene's own `val/` files: the test set here, since the raw test
    /// files are not shipped; the model never sees them in training or validation.
    pub test: Vec<PathBuf>,
}

fn list_txt(dir: &Path) -> Result<Vec<PathBuf>, EthUcyError> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|source| EthUcyError::Io {
            path: dir.to_path_buf(),
            source,
        })?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && p.extension().is_some_and(|e| e == "txt"))
        .collect();
    v.sort();
    Ok(v)
}

/// Builds the leave-one-out split of `scene` from `root/{train,val}`.
pub fn loo_split(root: &Path, scene: &str) -> Result<LooSplit, EthUcyError> {
    let scene_l = scene.to_ascii_lowercase();
    if !SCENES.contains(&scene_l.as_str()) {
        return Err(EthUcyError::UnknownScene {
            root: root.to_path_buf(),
            scene: scene.to_string(),
        });
    }
    let train_all = list_txt(&root.join("train"))?;
    let val_all = list_txt(&root.join("val"))?;
    let name = |p: &PathBuf| {
        p.file_name()
            .and_then(|s| s.to_str())
            .unwrap_or("")
            .to_string()
    };
    let is_scene = |p: &PathBuf| scene_of(&name(p)) == Some(scene_l.as_str());
    let split = LooSplit {
        scene: scene_l.clone(),
        train: train_all.iter().filter(|p| !is_scene(p)).cloned().collect(),
        val: val_all.iter().filter(|p| !is_scene(p)).cloned().collect(),
        test: val_all.iter().filter(|p| is_scene(p)).cloned().collect(),
    };
    if split.test.is_empty() || split.train.is_empty() {
        return Err(EthUcyError::NoFiles {
            dir: root.to_path_buf(),
        });
    }
    Ok(split)
}

/// Reads an ETH/UCY file, or every `.txt` file of a folder (sorted).
pub fn read_path(path: &Path) -> Result<Vec<EthFile>, EthUcyError> {
    if path.is_dir() {
        let files = list_txt(path)?;
        if files.is_empty() {
            return Err(EthUcyError::NoFiles {
                dir: path.to_path_buf(),
            });
        }
        files.iter().map(|p| EthFile::read(p)).collect()
    } else {
        Ok(vec![EthFile::read(path)?])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_ints_floats_tabs_spaces() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.txt");
        std::fs::write(
            &p,
            "780.0\t1.0\t8.46\t3.59\n790 1 9.57 3.79\n\n800\t1\t10.67   3.99\n",
        )
        .unwrap();
        let f = EthFile::read(&p).unwrap();
        assert_eq!(f.rows.len(), 3);
        let frames = f.to_frames(0);
        assert_eq!(
            frames.iter().map(|f| f.frame).collect::<Vec<_>>(),
            vec![78, 79, 80]
        );
        let a = frames[1].agents[0];
        assert!((a.vx - (9.57 - 8.46) / 0.4).abs() < 1e-4);
        assert_eq!(frames[0].agents[0].vx, a.vx);
    }

    #[test]
    fn bad_cells_name_line_and_column() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("b.txt");
        std::fs::write(&p, "780.0\t1.0\t8.46\t3.59\n790\t1\tnan\t3.79\n").unwrap();
        let e = EthFile::read(&p).unwrap_err().to_string();
        assert!(e.contains("line 2") && e.contains("column x"), "{e}");
        std::fs::write(&p, "780.0\t1.0\t8.46\n").unwrap();
        let e = EthFile::read(&p).unwrap_err().to_string();
        assert!(
            e.contains("line 1") && e.contains("expected 4 fields"),
            "{e}"
        );
        std::fs::write(&p, "").unwrap();
        assert!(matches!(EthFile::read(&p), Err(EthUcyError::Empty { .. })));
    }

    #[test]
    fn scenes() {
        assert_eq!(scene_of("biwi_eth_train.txt"), Some("eth"));
        assert_eq!(scene_of("students003_val.txt"), Some("univ"));
        assert_eq!(scene_of("crowds_zara03_train.txt"), None);
        assert_eq!(scene_of("uni_examples_val.txt"), None);
    }
}
