//! One entry point from a path on disk to the frame sequence every consumer uses:
//! a SinD recording folder (tracks + light timeline → phase-coded frames) or an
//! ETH/UCY file/folder. The trainer, `kigan eval`, `kigan inspect` and the replay stage
//! all go through here, so they agree on ids, phases and features.

use std::path::{Path, PathBuf};

use crate::agent::AgentClass;
use crate::ethucy::{self, EthUcyError};
use crate::signal::{PhaseTimeline, SignalError, SiteLights};
use crate::sind::{Recording, SindError};
use crate::window::{AgentState, FrameData};

/// Environment variable naming the data root (default `../shared/data` from the
/// workspace root).
pub const DATA_ENV: &str = "KIGAN_DATA";

/// Nominal footprint of a SinD pedestrian (the files carry no size), metres.
pub const SIND_PED_SIZE: f32 = 0.5;

/// SinD data-frame period: raw 29.97 Hz / 3.
pub const SIND_DT_S: f64 = 3.0 / 29.97;

/// The data root: `$KIGAN_DATA`, else `../shared/data` next to the workspace root,
/// if it exists.
pub fn data_root() -> Option<PathBuf> {
    if let Ok(p) = std::env::var(DATA_ENV) {
        let p = PathBuf::from(p);
        if p.is_dir() {
            return Some(p);
        }
    }
    // This crate sits at `<workspace>/common/data`.
    let ws = Path::new(env!("CARGO_MANIFEST_DIR")).ancestors().nth(2)?;
    let p = ws.join("..").join("shared").join("data");
    p.is_dir().then_some(p)
}

/// Why a dataset could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error(transparent)]
    Sind(#[from] SindError),
    #[error(transparent)]
    EthUcy(#[from] EthUcyError),
    #[error(transparent)]
    Signal(#[from] SignalError),
    #[error("{0}: no such file or folder")]
    Missing(PathBuf),
}

/// Which kind of data a [`Dataset`] came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum DatasetKind {
    Sind,
    EthUcy,
}

impl DatasetKind {
    /// What [`Dataset::load`] reads `path` as, from the path alone: a file, or a folder
    /// of `.txt` files without `.csv` files, is ETH/UCY; any other folder is a SinD
    /// recording.
    pub fn of_path(path: &Path) -> DatasetKind {
        if path.is_file() || (path.is_dir() && is_eth_dir(path)) {
            DatasetKind::EthUcy
        } else {
            DatasetKind::Sind
        }
    }

    /// The literature's default window lengths: 12/12 for SinD, 8/12 for ETH/UCY.
    pub fn default_obs_pred(self) -> (usize, usize) {
        match self {
            DatasetKind::Sind => (12, 12),
            DatasetKind::EthUcy => (8, 12),
        }
    }
}

/// A loaded recording as a frame sequence.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub path: PathBuf,
    pub name: String,
    pub kind: DatasetKind,
    /// Every data frame from the first to the last with an agent, in order (frames
    /// without agents in between are present with an empty agent list).
    pub frames: Vec<FrameData>,
    pub phases: PhaseTimeline,
    /// Seconds per data frame.
    pub dt_s: f64,
    /// Track names by agent id (index).
    pub track_names: Vec<String>,
    /// Class of each agent id (index).
    pub track_class: Vec<AgentClass>,
    /// The SinD recording, when the data is SinD (metadata, lights, raw rows).
    pub recording: Option<Recording>,
}

impl Dataset {
    /// The literature's default window lengths: 12/12 for SinD, 8/12 for ETH/UCY.
    pub fn default_obs_pred(&self) -> (usize, usize) {
        self.kind.default_obs_pred()
    }

    /// Loads a SinD recording folder or an ETH/UCY file or folder.
    pub fn load(path: &Path) -> Result<Dataset, DatasetError> {
        Self::load_with_site(path, None)
    }

    /// As [`Dataset::load`], with an explicit site mapping for the phase code (else
    /// guessed from the folder name).
    pub fn load_with_site(path: &Path, site: Option<&SiteLights>) -> Result<Dataset, DatasetError> {
        if !path.exists() {
            return Err(DatasetError::Missing(path.to_path_buf()));
        }
        if DatasetKind::of_path(path) == DatasetKind::EthUcy {
            return Self::from_eth(path);
        }
        let rec = Recording::load(path)?;
        Self::from_recording(rec, site)
    }

    /// Builds frames from a loaded SinD recording.
    pub fn from_recording(
        rec: Recording,
        site: Option<&SiteLights>,
    ) -> Result<Dataset, DatasetError> {
        let site = site
            .cloned()
            .unwrap_or_else(|| SiteLights::for_recording(&rec.name));
        let frame_end = rec.frame_end();
        let phases = match &rec.lights {
            Some(l) => PhaseTimeline::from_lights(l, &site, frame_end)?,
            None => PhaseTimeline::unknown(frame_end),
        };
        let mut track_class = vec![AgentClass::Car; rec.track_names.len()];
        let mut cells: Vec<(u32, f64, AgentState)> = Vec::with_capacity(rec.row_count());
        for r in &rec.vehicles {
            track_class[r.track as usize] = r.agent_type;
            cells.push((
                r.frame_id,
                r.timestamp_ms,
                AgentState {
                    id: r.track,
                    class: r.agent_type,
                    x: r.x as f32,
                    y: r.y as f32,
                    vx: r.vx as f32,
                    vy: r.vy as f32,
                    ax: r.ax as f32,
                    ay: r.ay as f32,
                    length: r.length as f32,
                    width: r.width as f32,
                },
            ));
        }
        for r in &rec.pedestrians {
            track_class[r.track as usize] = r.agent_type;
            cells.push((
                r.frame_id,
                r.timestamp_ms,
                AgentState {
                    id: r.track,
                    class: r.agent_type,
                    x: r.x as f32,
                    y: r.y as f32,
                    vx: r.vx as f32,
                    vy: r.vy as f32,
                    ax: r.ax as f32,
                    ay: r.ay as f32,
                    length: SIND_PED_SIZE,
                    width: SIND_PED_SIZE,
                },
            ));
        }
        // Stable sort: within a frame, agents keep file order (vehicles, then pedestrians).
        cells.sort_by_key(|c| c.0);
        let mut frames: Vec<FrameData> = Vec::new();
        for (f, ts, a) in cells {
            if let Some(last) = frames.last() {
                for g in last.frame + 1..f {
                    frames.push(FrameData {
                        frame: g,
                        timestamp_ms: g as f64 * SIND_DT_S * 1000.0,
                        phase: phases.at(g as i64),
                        agents: Vec::new(),
                    });
                }
            }
            if frames.last().is_none_or(|l| l.frame != f) {
                frames.push(FrameData {
                    frame: f,
                    timestamp_ms: ts,
                    phase: phases.at(f as i64),
                    agents: Vec::new(),
                });
            }
            if let Some(l) = frames.last_mut() {
                l.agents.push(a);
            }
        }
        Ok(Dataset {
            path: rec.dir.clone(),
            name: rec.name.clone(),
            kind: DatasetKind::Sind,
            frames,
            phases,
            dt_s: SIND_DT_S,
            track_names: rec.track_names.clone(),
            track_class,
            recording: Some(rec),
        })
    }

    /// Loads an ETH/UCY file or folder; files of a folder are concatenated in time with
    /// disjoint agent ids and a gap of frames between them (so no window spans two
    /// files).
    pub fn from_eth(path: &Path) -> Result<Dataset, DatasetError> {
        let files = ethucy::read_path(path)?;
        Ok(Self::from_eth_files(path, &files))
    }

    /// Concatenates parsed ETH/UCY files into one frame sequence.
    pub fn from_eth_files(path: &Path, files: &[ethucy::EthFile]) -> Dataset {
        let mut frames: Vec<FrameData> = Vec::new();
        let mut track_names = Vec::new();
        let mut frame_offset = 0u32;
        for file in files {
            let offset = track_names.len() as u32;
            let mut ids: Vec<i64> = file.rows.iter().map(|r| r.id).collect();
            ids.sort_unstable();
            ids.dedup();
            // Dense ids per file: agent id = offset + rank of its id.
            let rank: std::collections::HashMap<i64, u32> = ids
                .iter()
                .enumerate()
                .map(|(i, &id)| (id, i as u32))
                .collect();
            let stem = file
                .path
                .file_stem()
                .and_then(|s| s.to_str())
                .unwrap_or("eth");
            track_names.extend(ids.iter().map(|id| format!("{stem}:{id}")));
            let dense = ethucy::EthFile {
                path: file.path.clone(),
                rows: file
                    .rows
                    .iter()
                    .map(|r| ethucy::EthRow {
                        id: rank[&r.id] as i64,
                        ..*r
                    })
                    .collect(),
            };
            let mut fs = dense.to_frames(offset);
            let base = fs.first().map(|f| f.frame).unwrap_or(0);
            for f in &mut fs {
                f.frame = f.frame - base + frame_offset;
                f.timestamp_ms = f.frame as f64 * ethucy::STEP_S * 1000.0;
            }
            frame_offset = fs.last().map(|f| f.frame + 2).unwrap_or(frame_offset);
            frames.extend(fs);
        }
        let n = frame_offset;
        let track_class = vec![AgentClass::Pedestrian; track_names.len()];
        Dataset {
            path: path.to_path_buf(),
            name: path
                .file_stem()
                .and_then(|s| s.to_str())
                .unwrap_or("eth_ucy")
                .to_string(),
            kind: DatasetKind::EthUcy,
            frames,
            phases: PhaseTimeline::unknown(n),
            dt_s: ethucy::STEP_S,
            track_names,
            track_class,
            recording: None,
        }
    }

    /// Total agent rows over all frames.
    pub fn rows(&self) -> usize {
        self.frames.iter().map(|f| f.agents.len()).sum()
    }
}

fn is_eth_dir(dir: &Path) -> bool {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return false;
    };
    let mut txt = false;
    let mut csv = false;
    for e in rd.flatten() {
        let p = e.path();
        match p.extension().and_then(|s| s.to_str()) {
            Some("txt") => txt = true,
            Some("csv") => csv = true,
            _ => {}
        }
    }
    txt && !csv
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_kind_of_a_path() {
        let d = tempfile::tempdir().unwrap();
        let eth = d.path().join("eth");
        std::fs::create_dir_all(&eth).unwrap();
        std::fs::write(eth.join("a.txt"), "0 1 2.0 3.0\n").unwrap();
        let sind = d.path().join("sind");
        std::fs::create_dir_all(&sind).unwrap();
        std::fs::write(sind.join("recording_metas.csv"), "x\n").unwrap();
        std::fs::write(sind.join("notes.txt"), "x\n").unwrap();
        assert_eq!(DatasetKind::of_path(&eth), DatasetKind::EthUcy);
        assert_eq!(
            DatasetKind::of_path(&eth.join("a.txt")),
            DatasetKind::EthUcy
        );
        assert_eq!(
            DatasetKind::of_path(&sind),
            DatasetKind::Sind,
            "csv beside txt: SinD"
        );
        assert_eq!(DatasetKind::EthUcy.default_obs_pred(), (8, 12));
        assert_eq!(DatasetKind::Sind.default_obs_pred(), (12, 12));
    }
}
