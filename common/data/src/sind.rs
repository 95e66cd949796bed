//! Typed readers for every file of a SinD recording (see `SinD-Format.md`): vehicle and
//! pedestrian tracks, their metadata, the traffic-light timeline and the recording
//! metadata. A recording is a folder; its files are found by name pattern. Columns are
//! read by header name (the real `Veh_tracks_meta.csv` puts width before length), every
//! number with a physical meaning is checked against [`limits`], and every bad cell is
//! reported with its file, line and column. A light timeline that repeats an earlier
//! change row verbatim (real recordings do) is read with a warning; one that goes back
//! in time with other states is an error.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::agent::AgentClass;
use crate::table::{Row, Table, TableError, check_range, limits};

/// Why a SinD recording (or one of its files) could not be read.
#[derive(Debug, thiserror::Error)]
pub enum SindError {
    /// A file-level or cell-level problem; the message names file, line and column.
    #[error(transparent)]
    Table(#[from] TableError),
    /// The folder could not be listed.
    #[error("{dir}: cannot list recording folder: {source}")]
    Dir {
        dir: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The folder holds none of the SinD files.
    #[error(
        "{dir}: no SinD files found (expected Veh_smoothed_tracks*.csv, Ped_smoothed_tracks*.csv, Veh_tracks_meta*.csv, TrafficLight*.csv, ...)"
    )]
    NotFound { dir: PathBuf },
    /// Two files match the same role.
    #[error("{dir}: several files match {role}: {files:?}")]
    Ambiguous {
        dir: PathBuf,
        role: &'static str,
        files: Vec<PathBuf>,
    },
}

/// How a vehicle passes the intersection (`CrossType`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum CrossType {
    StraightCross,
    LeftTurn,
    RightTurn,
    Others,
}

impl CrossType {
    /// SinD's spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            CrossType::StraightCross => "StraightCross",
            CrossType::LeftTurn => "LeftTurn",
            CrossType::RightTurn => "RightTurn",
            CrossType::Others => "Others",
        }
    }

    fn parse(s: &str) -> Option<Self> {
        let t = s.trim().to_ascii_lowercase().replace([' ', '_', '-'], "");
        Some(match t.as_str() {
            "straightcross" | "straight" => CrossType::StraightCross,
            "leftturn" | "left" => CrossType::LeftTurn,
            "rightturn" | "right" => CrossType::RightTurn,
            "others" | "other" => CrossType::Others,
            _ => return None,
        })
    }
}

/// The `Signal_Violation_Behavior` label.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum Violation {
    None,
    RedLightRunning,
    YellowLightRunning,
}

impl Violation {
    /// SinD's spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Violation::None => "No violation of traffic lights",
            Violation::RedLightRunning => "red-light running",
            Violation::YellowLightRunning => "yellow-light running",
        }
    }

    fn parse(s: &str) -> Option<Self> {
        let t = s.trim().to_ascii_lowercase();
        if t.starts_with("red") {
            Some(Violation::RedLightRunning)
        } else if t.starts_with("yellow") {
            Some(Violation::YellowLightRunning)
        } else if t.starts_with("no") || t.is_empty() {
            Some(Violation::None)
        } else {
            None
        }
    }
}

/// One row of `Veh_smoothed_tracks.csv` (18 columns). `track` indexes
/// [`Recording::track_names`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehRow {
    pub track: u32,
    pub frame_id: u32,
    pub timestamp_ms: f64,
    pub agent_type: AgentClass,
    pub x: f64,
    pub y: f64,
    pub vx: f64,
    pub vy: f64,
    pub yaw_rad: f64,
    pub heading_rad: f64,
    pub length: f64,
    pub width: f64,
    pub ax: f64,
    pub ay: f64,
    pub v_lon: f64,
    pub v_lat: f64,
    pub a_lon: f64,
    pub a_lat: f64,
}

/// One row of `Ped_smoothed_tracks.csv`. `track` indexes [`Recording::track_names`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PedRow {
    pub track: u32,
    pub frame_id: u32,
    pub timestamp_ms: f64,
    pub agent_type: AgentClass,
    pub x: f64,
    pub y: f64,
    pub vx: f64,
    pub vy: f64,
    pub ax: f64,
    pub ay: f64,
}

/// One row of `Veh_tracks_meta.csv`.
#[derive(Debug, Clone, PartialEq)]
pub struct VehMeta {
    pub track_id: String,
    pub initial_frame: u32,
    pub final_frame: u32,
    pub frame_nums: u32,
    pub length: f64,
    pub width: f64,
    pub class: AgentClass,
    pub cross_type: CrossType,
    pub violation: Violation,
}

/// One row of `Ped_tracks_meta.csv`.
#[derive(Debug, Clone, PartialEq)]
pub struct PedMeta {
    pub track_id: String,
    pub initial_frame: u32,
    pub final_frame: u32,
    pub frame_nums: u32,
    pub class: AgentClass,
}

/// State of one signal head: 0 red, 1 green, 3 yellow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[repr(u8)]
pub enum LightState {
    Red = 0,
    Green = 1,
    Yellow = 3,
}

/// Which kind of light a timeline column describes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LightKind {
    /// `Traffic light N` (Tianjin: vehicle lights).
    Generic,
    /// `Vehicle Traffic light N`.
    Vehicle,
    /// `Pedestrian Traffic light N`.
    Pedestrian,
}

/// One light column of the timeline.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LightColumn {
    pub name: String,
    pub kind: LightKind,
    pub number: u32,
}

/// One change row: from `raw_frame` on, the lights are in `states` (one per column).
#[derive(Debug, Clone, PartialEq)]
pub struct LightChange {
    /// Raw video frame (29.97 Hz); data frame = RawFrameID / 3.
    pub raw_frame: i64,
    /// As written; the first rows can be negative or empty.
    pub timestamp_ms: Option<f64>,
    pub states: Vec<LightState>,
    /// Line in the source file, for diagnostics.
    pub line: u64,
}

impl LightChange {
    /// The first data frame at which this state holds: the smallest `f` with
    /// `3 f >= raw_frame` (so raw 290 → data frame 97).
    pub fn first_data_frame(&self) -> i64 {
        self.raw_frame.div_euclid(3) + i64::from(self.raw_frame.rem_euclid(3) != 0)
    }
}

/// The traffic-light timeline of a recording (`TrafficLight_*.csv`, `Traffic_Lights.csv`).
#[derive(Debug, Clone, PartialEq)]
pub struct LightTimeline {
    pub path: PathBuf,
    pub columns: Vec<LightColumn>,
    /// Change rows, in file order (checked non-decreasing in `raw_frame`).
    pub changes: Vec<LightChange>,
    /// Rows left out because they repeat an earlier change row verbatim.
    pub repeated: Vec<RepeatedRow>,
}

/// A light-timeline row that repeats an earlier one verbatim (raw frame, timestamp and
/// every state), left out of [`LightTimeline::changes`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RepeatedRow {
    /// Its line in the file.
    pub line: u64,
    /// The line of the row it repeats.
    pub of_line: u64,
}

/// `recording_metas.csv`.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordingMeta {
    pub recording_id: String,
    pub city: String,
    pub weekday: String,
    pub time_period: String,
    pub weather: String,
    pub raw_frame_rate: f64,
    pub duration_s: f64,
    pub tps_num: u32,
    /// Per-class participant counts, as the columns after `Tps_num` give them.
    pub class_counts: Vec<(AgentClass, u32)>,
}

/// A SinD recording folder, every file that is present loaded.
#[derive(Debug, Clone, Default)]
pub struct Recording {
    pub dir: PathBuf,
    /// Folder name, used as the recording's name.
    pub name: String,
    /// Interned track ids (vehicles' and pedestrians' share one table).
    pub track_names: Vec<String>,
    pub vehicles: Vec<VehRow>,
    pub pedestrians: Vec<PedRow>,
    pub veh_meta: Vec<VehMeta>,
    pub ped_meta: Vec<PedMeta>,
    pub lights: Option<LightTimeline>,
    pub meta: Option<RecordingMeta>,
    /// Which files were read, by role.
    pub files: RecordingFiles,
}

/// Paths of the files found in a recording folder.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RecordingFiles {
    pub veh_tracks: Option<PathBuf>,
    pub ped_tracks: Option<PathBuf>,
    pub veh_meta: Option<PathBuf>,
    pub ped_meta: Option<PathBuf>,
    pub lights: Option<PathBuf>,
    pub meta: Option<PathBuf>,
}

impl RecordingFiles {
    /// Finds the SinD files of `dir` by name pattern (case-insensitive).
    pub fn discover(dir: &Path) -> Result<RecordingFiles, SindError> {
        let entries = std::fs::read_dir(dir).map_err(|source| SindError::Dir {
            dir: dir.to_path_buf(),
            source,
        })?;
        let mut names: Vec<PathBuf> = Vec::new();
        for e in entries {
            let e = e.map_err(|source| SindError::Dir {
                dir: dir.to_path_buf(),
                source,
            })?;
            let p = e.path();
            if p.is_file() {
                names.push(p);
            }
        }
        names.sort();
        let pick = |role: &'static str,
                    pred: &dyn Fn(&str) -> bool|
         -> Result<Option<PathBuf>, SindError> {
            let found: Vec<PathBuf> = names
                .iter()
                .filter(|p| {
                    let n = p
                        .file_name()
                        .and_then(|s| s.to_str())
                        .unwrap_or("")
                        .to_ascii_lowercase();
                    n.ends_with(".csv") && pred(&n)
                })
                .cloned()
                .collect();
            match found.len() {
                0 => Ok(None),
                1 => Ok(found.into_iter().next()),
                _ => Err(SindError::Ambiguous {
                    dir: dir.to_path_buf(),
                    role,
                    files: found,
                }),
            }
        };
        let files = RecordingFiles {
            veh_tracks: pick("vehicle tracks", &|n| n.starts_with("veh_smoothed_tracks"))?,
            ped_tracks: pick("pedestrian tracks", &|n| {
                n.starts_with("ped_smoothed_tracks")
            })?,
            veh_meta: pick("vehicle metadata", &|n| n.starts_with("veh_tracks_meta"))?,
            ped_meta: pick("pedestrian metadata", &|n| n.starts_with("ped_tracks_meta"))?,
            lights: pick("traffic-light timeline", &|n| {
                n.starts_with("trafficlight") || n.starts_with("traffic_light")
            })?,
            meta: pick("recording metadata", &|n| n.starts_with("recording_meta"))?,
        };
        if files == RecordingFiles::default() {
            return Err(SindError::NotFound {
                dir: dir.to_path_buf(),
            });
        }
        Ok(files)
    }
}

impl Recording {
    /// Loads every SinD file present in `dir`.
    pub fn load(dir: &Path) -> Result<Recording, SindError> {
        let files = RecordingFiles::discover(dir)?;
        let mut rec = Recording {
            dir: dir.to_path_buf(),
            name: dir
                .file_name()
                .and_then(|s| s.to_str())
                .unwrap_or("recording")
                .to_string(),
            ..Recording::default()
        };
        let mut interner = Interner::default();
        if let Some(p) = &files.veh_tracks {
            rec.vehicles = read_veh_tracks(p, &mut interner)?;
        }
        if let Some(p) = &files.ped_tracks {
            rec.pedestrians = read_ped_tracks(p, &mut interner)?;
        }
        if let Some(p) = &files.veh_meta {
            rec.veh_meta = read_veh_meta(p)?;
        }
        if let Some(p) = &files.ped_meta {
            rec.ped_meta = read_ped_meta(p)?;
        }
        if let Some(p) = &files.lights {
            rec.lights = Some(read_lights(p)?);
        }
        if let Some(p) = &files.meta {
            rec.meta = Some(read_recording_meta(p)?);
        }
        rec.track_names = interner.names;
        rec.files = files;
        Ok(rec)
    }

    /// Name of an interned track.
    pub fn track_name(&self, track: u32) -> &str {
        self.track_names
            .get(track as usize)
            .map(String::as_str)
            .unwrap_or("?")
    }

    /// Number of distinct tracks with rows (vehicles + pedestrians).
    pub fn track_count(&self) -> usize {
        let mut seen = vec![false; self.track_names.len()];
        for r in &self.vehicles {
            seen[r.track as usize] = true;
        }
        for r in &self.pedestrians {
            seen[r.track as usize] = true;
        }
        seen.iter().filter(|s| **s).count()
    }

    /// Track rows in all (vehicles + pedestrians).
    pub fn row_count(&self) -> usize {
        self.vehicles.len() + self.pedestrians.len()
    }

    /// One past the last data frame seen in any file (tracks, metadata or the
    /// recording duration).
    pub fn frame_end(&self) -> u32 {
        let mut end = 0u32;
        for r in &self.vehicles {
            end = end.max(r.frame_id + 1);
        }
        for r in &self.pedestrians {
            end = end.max(r.frame_id + 1);
        }
        for m in &self.veh_meta {
            end = end.max(m.final_frame + 1);
        }
        for m in &self.ped_meta {
            end = end.max(m.final_frame + 1);
        }
        if let Some(meta) = &self.meta {
            let rate = if meta.raw_frame_rate > 0.0 {
                meta.raw_frame_rate / 3.0
            } else {
                10.0
            };
            end = end.max((meta.duration_s * rate).floor() as u32);
        }
        end
    }
}

#[derive(Default)]
struct Interner {
    map: HashMap<String, u32>,
    names: Vec<String>,
}

impl Interner {
    fn get(&mut self, s: &str) -> u32 {
        if let Some(&i) = self.map.get(s) {
            return i;
        }
        let i = self.names.len() as u32;
        self.names.push(s.to_string());
        self.map.insert(s.to_string(), i);
        i
    }
}

fn position(r: &Row<'_>, col: usize) -> Result<f64, TableError> {
    r.f64_abs(col, limits::POSITION_M, "position", "m")
}

fn speed(r: &Row<'_>, col: usize) -> Result<f64, TableError> {
    r.f64_abs(col, limits::SPEED_M_S, "speed", "m/s")
}

fn accel(r: &Row<'_>, col: usize) -> Result<f64, TableError> {
    r.f64_abs(col, limits::ACCEL_M_S2, "acceleration", "m/s²")
}

fn size(r: &Row<'_>, col: usize) -> Result<f64, TableError> {
    r.f64_in(col, 0.0, limits::SIZE_M, "size", "m")
}

fn timestamp(r: &Row<'_>, col: usize) -> Result<f64, TableError> {
    r.f64_abs(col, limits::TIMESTAMP_MS, "timestamp", "ms")
}

fn class_cell(row: &Row<'_>, col: usize) -> Result<AgentClass, TableError> {
    row.text(col)?
        .parse::<AgentClass>()
        .map_err(|e| row.error(col, e.to_string()))
}

/// Reads `Veh_smoothed_tracks.csv`.
pub fn read_veh_tracks_file(path: &Path) -> Result<(Vec<VehRow>, Vec<String>), SindError> {
    let mut i = Interner::default();
    let rows = read_veh_tracks(path, &mut i)?;
    Ok((rows, i.names))
}

fn read_veh_tracks(path: &Path, interner: &mut Interner) -> Result<Vec<VehRow>, SindError> {
    let t = Table::open(path)?;
    let c = [
        t.col("track_id")?,
        t.col("frame_id")?,
        t.col("timestamp_ms")?,
        t.col("agent_type")?,
        t.col("x")?,
        t.col("y")?,
        t.col("vx")?,
        t.col("vy")?,
        t.col("yaw_rad")?,
        t.col("heading_rad")?,
        t.col("length")?,
        t.col("width")?,
        t.col("ax")?,
        t.col("ay")?,
        t.col("v_lon")?,
        t.col("v_lat")?,
        t.col("a_lon")?,
        t.col("a_lat")?,
    ];
    let mut out = Vec::new();
    t.for_each(|r| -> Result<(), SindError> {
        let track = interner.get(r.text(c[0])?);
        out.push(VehRow {
            track,
            frame_id: r.frame_id(c[1])?,
            timestamp_ms: timestamp(r, c[2])?,
            agent_type: class_cell(r, c[3])?,
            x: position(r, c[4])?,
            y: position(r, c[5])?,
            vx: speed(r, c[6])?,
            vy: speed(r, c[7])?,
            yaw_rad: r.f64(c[8])?,
            heading_rad: r.f64(c[9])?,
            length: size(r, c[10])?,
            width: size(r, c[11])?,
            ax: accel(r, c[12])?,
            ay: accel(r, c[13])?,
            v_lon: speed(r, c[14])?,
            v_lat: speed(r, c[15])?,
            a_lon: accel(r, c[16])?,
            a_lat: accel(r, c[17])?,
        });
        Ok(())
    })?;
    Ok(out)
}

/// Reads `Ped_smoothed_tracks.csv`.
pub fn read_ped_tracks_file(path: &Path) -> Result<(Vec<PedRow>, Vec<String>), SindError> {
    let mut i = Interner::default();
    let rows = read_ped_tracks(path, &mut i)?;
    Ok((rows, i.names))
}

fn read_ped_tracks(path: &Path, interner: &mut Interner) -> Result<Vec<PedRow>, SindError> {
    let t = Table::open(path)?;
    let c = [
        t.col("track_id")?,
        t.col("frame_id")?,
        t.col("timestamp_ms")?,
        t.col("agent_type")?,
        t.col("x")?,
        t.col("y")?,
        t.col("vx")?,
        t.col("vy")?,
        t.col("ax")?,
        t.col("ay")?,
    ];
    let mut out = Vec::new();
    t.for_each(|r| -> Result<(), SindError> {
        let track = interner.get(r.text(c[0])?);
        out.push(PedRow {
            track,
            frame_id: r.frame_id(c[1])?,
            timestamp_ms: timestamp(r, c[2])?,
            agent_type: class_cell(r, c[3])?,
            x: position(r, c[4])?,
            y: position(r, c[5])?,
            vx: speed(r, c[6])?,
            vy: speed(r, c[7])?,
            ax: accel(r, c[8])?,
            ay: accel(r, c[9])?,
        });
        Ok(())
    })?;
    Ok(out)
}

/// Reads `Veh_tracks_meta.csv` (columns by name; width may come before length).
pub fn read_veh_meta(path: &Path) -> Result<Vec<VehMeta>, SindError> {
    let t = Table::open(path)?;
    let c_id = t.col_any(&["trackId", "track_id"])?;
    let c_init = t.col("initialFrame")?;
    let c_fin = t.col("finalFrame")?;
    let c_num = t.col("Frame_nums")?;
    let c_len = t.col("length")?;
    let c_wid = t.col("width")?;
    let c_cls = t.col_any(&["class", "agent_type"])?;
    let c_cross = t.col("CrossType")?;
    let c_viol = t.col("Signal_Violation_Behavior")?;
    let mut out = Vec::new();
    t.for_each(|r| -> Result<(), SindError> {
        let cross_type = CrossType::parse(r.str(c_cross)).ok_or_else(|| {
            r.error(c_cross, "unknown CrossType (expected StraightCross, LeftTurn, RightTurn or Others)")
        })?;
        let violation = Violation::parse(r.str(c_viol)).ok_or_else(|| {
            r.error(
                c_viol,
                "unknown Signal_Violation_Behavior (expected red-light running, yellow-light running or No violation of traffic lights)",
            )
        })?;
        let initial_frame = r.frame_id(c_init)?;
        let final_frame = r.frame_id(c_fin)?;
        if final_frame < initial_frame {
            return Err(r.error(c_fin, "finalFrame is before initialFrame").into());
        }
        out.push(VehMeta {
            track_id: r.text(c_id)?.to_string(),
            initial_frame,
            final_frame,
            frame_nums: r.u32(c_num)?,
            length: size(r, c_len)?,
            width: size(r, c_wid)?,
            class: class_cell(r, c_cls)?,
            cross_type,
            violation,
        });
        Ok(())
    })?;
    Ok(out)
}

/// Reads `Ped_tracks_meta.csv`.
pub fn read_ped_meta(path: &Path) -> Result<Vec<PedMeta>, SindError> {
    let t = Table::open(path)?;
    let c_id = t.col_any(&["trackId", "track_id"])?;
    let c_init = t.col("initialFrame")?;
    let c_fin = t.col("finalFrame")?;
    let c_num = t.col("Frame_nums")?;
    let c_cls = t.find("class");
    let mut out = Vec::new();
    t.for_each(|r| -> Result<(), SindError> {
        let class = match c_cls {
            Some(c) => class_cell(r, c)?,
            None => AgentClass::Pedestrian,
        };
        out.push(PedMeta {
            track_id: r.text(c_id)?.to_string(),
            initial_frame: r.frame_id(c_init)?,
            final_frame: r.frame_id(c_fin)?,
            frame_nums: r.u32(c_num)?,
            class,
        });
        Ok(())
    })?;
    Ok(out)
}

fn light_column(name: &str) -> Option<LightColumn> {
    let lower = name.trim().to_ascii_lowercase();
    let (kind, rest) = if let Some(r) = lower.strip_prefix("vehicle traffic light") {
        (LightKind::Vehicle, r)
    } else if let Some(r) = lower.strip_prefix("pedestrian traffic light") {
        (LightKind::Pedestrian, r)
    } else if let Some(r) = lower.strip_prefix("traffic light") {
        (LightKind::Generic, r)
    } else {
        return None;
    };
    let number: u32 = rest.trim().trim_start_matches(['_', '-']).parse().ok()?;
    Some(LightColumn {
        name: name.trim().to_string(),
        kind,
        number,
    })
}

/// Reads a traffic-light timeline: `RawFrameID`, `timestamp(ms)` and any number of
/// light columns (`Traffic light N`, `Vehicle Traffic light N`, `Pedestrian Traffic light N`).
pub fn read_lights(path: &Path) -> Result<LightTimeline, SindError> {
    let t = Table::open(path)?;
    let c_raw = t.col("RawFrameID")?;
    let c_ts = t.find("timestamp(ms)").or_else(|| t.find("timestamp_ms"));
    let mut cols: Vec<(usize, LightColumn)> = Vec::new();
    for (i, h) in t.header().iter().enumerate() {
        if let Some(lc) = light_column(h) {
            cols.push((i, lc));
        }
    }
    if cols.is_empty() {
        return Err(TableError::MissingColumn {
            path: path.to_path_buf(),
            column: "Traffic light 1".into(),
            header: t.header().join(","),
        }
        .into());
    }
    let mut changes: Vec<LightChange> = Vec::new();
    let mut repeated: Vec<RepeatedRow> = Vec::new();
    t.for_each(|r| -> Result<(), SindError> {
        let raw_frame = r.i64(c_raw)?;
        if raw_frame.abs() > limits::RAW_FRAME_ID {
            return Err(r
                .error(
                    c_raw,
                    format!(
                        "raw frame id out of range (expected -{0} to {0})",
                        limits::RAW_FRAME_ID
                    ),
                )
                .into());
        }
        let timestamp_ms = match c_ts {
            Some(c) if !r.str(c).is_empty() => Some(timestamp(r, c)?),
            _ => None,
        };
        let mut states = Vec::with_capacity(cols.len());
        for (c, _) in &cols {
            let v = r.i64(*c)?;
            let s = match v {
                0 => LightState::Red,
                1 => LightState::Green,
                3 => LightState::Yellow,
                _ => {
                    return Err(r
                        .error(
                            *c,
                            "unknown light state (expected 0 red, 1 green or 3 yellow)",
                        )
                        .into());
                }
            };
            states.push(s);
        }
        let row = LightChange {
            raw_frame,
            timestamp_ms,
            states,
            line: r.line(),
        };
        let same = |c: &&LightChange| {
            c.raw_frame == row.raw_frame
                && c.timestamp_ms == row.timestamp_ms
                && c.states == row.states
        };
        if let Some(earlier) = changes.iter().find(same) {
            tracing::warn!(
                "{}: line {}: repeats the change row of line {} verbatim; read once",
                path.display(),
                row.line,
                earlier.line
            );
            repeated.push(RepeatedRow {
                line: row.line,
                of_line: earlier.line,
            });
            return Ok(());
        }
        if let Some(prev) = changes.last()
            && raw_frame < prev.raw_frame
        {
            return Err(r
                .error(
                    c_raw,
                    format!(
                        "RawFrameID goes backwards (previous row {} at line {})",
                        prev.raw_frame, prev.line
                    ),
                )
                .into());
        }
        changes.push(row);
        Ok(())
    })?;
    Ok(LightTimeline {
        path: path.to_path_buf(),
        columns: cols.into_iter().map(|(_, c)| c).collect(),
        changes,
        repeated,
    })
}

/// Reads `recording_metas.csv` (the first data row).
pub fn read_recording_meta(path: &Path) -> Result<RecordingMeta, SindError> {
    let t = Table::open(path)?;
    let c_id = t.col("RecordingID")?;
    let c_city = t.col("City")?;
    let c_wd = t.col("Record weekday")?;
    let c_tp = t.col("Record time period")?;
    let c_w = t.col("Weather")?;
    let c_rate = t.col("Raw frame rate")?;
    let c_dur = t.col("Record duration")?;
    let c_tps = t.col("Tps_num")?;
    let class_cols: Vec<(usize, AgentClass)> = t
        .header()
        .iter()
        .enumerate()
        .filter_map(|(i, h)| h.parse::<AgentClass>().ok().map(|c| (i, c)))
        .collect();
    let path_buf = path.to_path_buf();
    let mut meta: Option<RecordingMeta> = None;
    t.for_each(|r| -> Result<(), SindError> {
        if meta.is_some() {
            return Ok(());
        }
        let dur = r.text(c_dur)?;
        let duration_s: f64 = dur
            .trim_end_matches(['s', 'S'])
            .trim()
            .parse()
            .ok()
            .filter(|v: &f64| v.is_finite())
            .ok_or_else(|| r.error(c_dur, "expected a duration in seconds such as 1201.6s"))?;
        check_range(duration_s, 0.0, limits::DURATION_S, "duration", "s")
            .map_err(|reason| r.error(c_dur, reason.to_string()))?;
        let mut class_counts = Vec::new();
        for (c, cls) in &class_cols {
            class_counts.push((*cls, r.u32(*c)?));
        }
        meta = Some(RecordingMeta {
            recording_id: r.text(c_id)?.to_string(),
            city: r.str(c_city).to_string(),
            weekday: r.str(c_wd).to_string(),
            time_period: r.str(c_tp).to_string(),
            weather: r.str(c_w).to_string(),
            raw_frame_rate: r.f64_in(
                c_rate,
                limits::FRAME_RATE_HZ.0,
                limits::FRAME_RATE_HZ.1,
                "frame rate",
                "Hz",
            )?,
            duration_s,
            tps_num: r.u32(c_tps)?,
            class_counts,
        });
        Ok(())
    })?;
    meta.ok_or(SindError::Table(TableError::Empty { path: path_buf }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_data_frame_rounds_up() {
        let c = |raw| LightChange {
            raw_frame: raw,
            timestamp_ms: None,
            states: vec![],
            line: 0,
        };
        assert_eq!(c(290).first_data_frame(), 97);
        assert_eq!(c(291).first_data_frame(), 97);
        assert_eq!(c(292).first_data_frame(), 98);
        assert_eq!(c(-489).first_data_frame(), -163);
        assert_eq!(c(0).first_data_frame(), 0);
    }

    #[test]
    fn light_column_names() {
        assert_eq!(light_column("Traffic light 3").unwrap().number, 3);
        assert_eq!(
            light_column("Vehicle Traffic light 2").unwrap().kind,
            LightKind::Vehicle
        );
        assert_eq!(
            light_column("Pedestrian Traffic light 4").unwrap().kind,
            LightKind::Pedestrian
        );
        assert!(light_column("timestamp(ms)").is_none());
    }

    #[test]
    fn labels() {
        assert_eq!(
            Violation::parse("yellow-light running "),
            Some(Violation::YellowLightRunning)
        );
        assert_eq!(CrossType::parse("LeftTurn"), Some(CrossType::LeftTurn));
        assert_eq!(CrossType::parse("U-turn"), None);
    }
}
