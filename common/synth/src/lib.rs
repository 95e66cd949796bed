//! SinD-format generator for a signalised four-arm intersection.
//!
//! SinD's real vehicle tracks are not public, but its file formats, one recording's
//! metadata, its light timeline and its HD map are. This module simulates mixed
//! traffic on SinD's Tianjin intersection and writes recordings that are
//! indistinguishable in format from SinD's, so every reader, the trainer and the live
//! pipeline can be exercised end to end on data with the phenomena KI-GAN is about:
//! queues forming and discharging at the light, dilemma-zone decisions, red- and
//! yellow-light runners, right turns on red, left turns waiting for gaps, pedestrians
//! crossing on their phase.
//!
//! * [`layout`](Intersection): geometry measured from `tianjin_lanelet2.osm`, routes
//!   as lines joined by G2 blends, precomputed interactions between routes;
//! * [`SignalPlan`]: the real light timeline, or its measured cycle (NS green 26.0 s,
//!   yellow 3.0 s, all red 1.0 s, EW likewise; 60.0 s);
//! * [`Population`]: class mix, sizes, turn shares and violation propensities fitted
//!   to a `Veh_tracks_meta.csv` (built-in numbers from the Tianjin file otherwise);
//! * the simulation: IDM car following per lane, stop-line logic with the dilemma
//!   zone, gap acceptance at conflicts, pedestrians (modules `traffic`, `walkers`,
//!   `sim`);
//! * the writers (module `record`): the six SinD files, velocities and accelerations
//!   derived from the written positions by central differences;
//! * [`Realism`] (module `realism`): opt-in behaviours of real, drone-tracked traffic
//!   (driver spread, reaction delays, gap acceptance, wander, speed and tracking
//!   noise); off by default, and off reproduces the idealised output byte for byte.
//!
//! Output is deterministic for a seed (one seeded `StdRng`, no hash-map iteration).

mod geom;
mod layout;
mod population;
mod realism;
mod record;
mod signal;
mod sim;
mod traffic;
mod walkers;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use kigan_data::AgentClass;

pub use geom::{Path as RoutePath, PathPoint};
/// The vector type of the generator's geometry (re-exported so callers need no glam
/// dependency of their own).
pub use glam::DVec2;
pub use layout::{
    Approach, BIKE_STRIP_WIDTH, Crosswalk, Intersection, Lane, LaneId, LaneKind, Movement, Rect,
    Route, StopBar,
};
pub use population::{
    ClassLimits, ClassStats, Dynamics, MetaStats, Population, SizeStats, TIANJIN_PED_RATE,
    VEHICLE_CLASSES, class_limits,
};
pub use realism::{
    DriverSpread, GapAcceptance, REALISM_PROFILES, ReactionTime, Realism, SpeedNoise,
    TrackingNoise, Wander,
};
pub use record::RecordingInfo;
pub use signal::{
    EW_LIGHTS, FRAME_DT, LIGHTS, NS_LIGHTS, PlanChange, RAW_FPS, RAW_PER_FRAME, SignalPlan,
    frame_timestamp_ms, raw_timestamp_ms,
};

/// Why a recording could not be generated. Every variant about a file names it.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    /// A configuration value is out of range.
    #[error("invalid synth configuration: {field}: {reason}")]
    Config { field: &'static str, reason: String },
    /// An output file or folder could not be created or written.
    #[error("{path}: cannot write: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The CSV writer failed on an output file.
    #[error("{path}: cannot write CSV: {source}")]
    Csv {
        path: PathBuf,
        #[source]
        source: csv::Error,
    },
    /// The light timeline given with `lights` could not be read.
    #[error("cannot use {path} as light timeline: {source}")]
    Lights {
        path: PathBuf,
        #[source]
        source: Box<kigan_data::sind::SindError>,
    },
    /// The light timeline was read but does not fit the Tianjin layout.
    #[error("{path}: unusable light timeline: {reason}")]
    LightsLayout { path: PathBuf, reason: String },
    /// The vehicle metadata given with `meta` could not be read.
    #[error("cannot use {path} as vehicle metadata: {source}")]
    Meta {
        path: PathBuf,
        #[source]
        source: Box<kigan_data::sind::SindError>,
    },
    /// The vehicle metadata was read but cannot be fitted.
    #[error("{path}: unusable vehicle metadata: {reason}")]
    MetaContent { path: PathBuf, reason: String },
}

/// Measured in the Tianjin metadata: 101 of 423 straight and left tracks ran the red.
pub const TIANJIN_RED_SHARE: f64 = 101.0 / 423.0;
/// 15 of 423 straight and left tracks ran the yellow.
pub const TIANJIN_YELLOW_SHARE: f64 = 15.0 / 423.0;

/// What to generate.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthConfig {
    pub seed: u64,
    /// Length of the recording (minutes); frames 0..=⌊60·minutes / 0.1001⌋.
    pub minutes: f64,
    /// Multiplies SinD Tianjin's arrival rates (611 vehicles and 66 pedestrians in
    /// 1201.6 s, or the rate of the `meta` file).
    pub density: f64,
    /// A SinD `TrafficLight_*.csv` with `Traffic light 1..8` to follow (extended
    /// cyclically beyond its span); `None`: the built-in Tianjin cycle.
    pub lights: Option<PathBuf>,
    /// A `Veh_tracks_meta.csv` to fit class mix, sizes, turn shares, violation
    /// propensities and the vehicle arrival rate to; `None`: built-in Tianjin numbers.
    pub meta: Option<PathBuf>,
    /// Target share of straight and left vehicles labelled `red-light running`.
    pub red_runner_share: f64,
    /// Target share of straight and left vehicles labelled `yellow-light running`
    /// (they could have stopped comfortably; dilemma-zone vehicles are not labelled).
    pub yellow_runner_share: f64,
    /// Right turns ignore the signal (legal in China); they still yield.
    pub right_on_red: bool,
    /// Recording name: the light file is `TrafficLight_<name>.csv`.
    pub name: String,
    /// Relative arrival shares of the north, east, south and west approaches
    /// (assumed: the three-lane east–west road carries 60 %).
    pub approach_shares: [f64; 4],
    /// Simulated seconds before frame 0 (queues are already there when recording starts).
    pub warmup_s: f64,
    /// Descriptive columns of `recording_metas.csv`.
    pub recording: RecordingInfo,
    /// Behaviours of real traffic to add (all off by default; see [`Realism`]).
    pub realism: Realism,
}

impl Default for SynthConfig {
    fn default() -> SynthConfig {
        SynthConfig {
            seed: 1,
            minutes: 20.0,
            density: 1.0,
            lights: None,
            meta: None,
            red_runner_share: TIANJIN_RED_SHARE,
            yellow_runner_share: TIANJIN_YELLOW_SHARE,
            right_on_red: true,
            name: "synth".into(),
            approach_shares: [0.2, 0.3, 0.2, 0.3],
            warmup_s: 120.0,
            recording: RecordingInfo::default(),
            realism: Realism::default(),
        }
    }
}

impl SynthConfig {
    /// Checks every value; the error names the field.
    pub fn validate(&self) -> Result<(), SynthError> {
        let bad = |field: &'static str, reason: String| Err(SynthError::Config { field, reason });
        if !(self.minutes.is_finite() && self.minutes > 0.0 && self.minutes <= 7.0 * 24.0 * 60.0) {
            return bad("minutes", format!("{} is not in (0, 10080]", self.minutes));
        }
        if !(self.density.is_finite() && (0.0..=100.0).contains(&self.density)) {
            return bad("density", format!("{} is not in [0, 100]", self.density));
        }
        for (field, v) in [
            ("red_runner_share", self.red_runner_share),
            ("yellow_runner_share", self.yellow_runner_share),
        ] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return bad(field, format!("{v} is not in [0, 1]"));
            }
        }
        if self.red_runner_share + self.yellow_runner_share > 1.0 {
            return bad(
                "red_runner_share",
                "red and yellow shares add up to more than 1".into(),
            );
        }
        if self
            .approach_shares
            .iter()
            .any(|s| !s.is_finite() || *s < 0.0)
            || self.approach_shares.iter().sum::<f64>() <= 0.0
        {
            return bad(
                "approach_shares",
                format!(
                    "{:?} must be non-negative with a positive sum",
                    self.approach_shares
                ),
            );
        }
        if !(self.warmup_s.is_finite() && (0.0..=3600.0).contains(&self.warmup_s)) {
            return bad("warmup_s", format!("{} is not in [0, 3600]", self.warmup_s));
        }
        if self.name.is_empty()
            || !self
                .name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'))
        {
            return bad(
                "name",
                format!(
                    "{:?} must be non-empty ASCII letters, digits, '_', '-' or '.'",
                    self.name
                ),
            );
        }
        self.realism.validate()
    }

    /// Index of the last data frame.
    pub fn last_frame(&self) -> i64 {
        (self.minutes * 60.0 / FRAME_DT).floor() as i64
    }
}

/// What [`generate`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthSummary {
    pub out_dir: PathBuf,
    /// The six files, tracks first.
    pub files: Vec<PathBuf>,
    /// Data frames 0..frames.
    pub frames: u64,
    pub duration_s: f64,
    pub vehicle_tracks: usize,
    pub pedestrian_tracks: usize,
    pub vehicle_rows: usize,
    pub pedestrian_rows: usize,
    /// Tracks per class (pedestrians included).
    pub tracks_per_class: BTreeMap<AgentClass, usize>,
    /// Vehicle tracks per `CrossType`.
    pub straight: usize,
    pub left: usize,
    pub right: usize,
    pub others: usize,
    /// Vehicle tracks labelled `red-light running` / `yellow-light running`.
    pub red_runners: usize,
    pub yellow_runners: usize,
    /// Rows of the light file.
    pub light_rows: usize,
    /// Vehicles that arrived (warm-up included) and those still queued upstream at
    /// the end because their lane was full.
    pub arrivals: u64,
    pub unserved_arrivals: usize,
    pub max_backlog: usize,
    /// Steps where a vehicle was stopped by the hard no-collision limit rather than by
    /// its own braking (0 in normal operation).
    pub hard_stops: u64,
}

impl SynthSummary {
    /// Straight plus left tracks (the ones that can carry a violation label).
    pub fn eligible(&self) -> usize {
        self.straight + self.left
    }

    /// Labelled red runners among eligible tracks.
    pub fn red_share(&self) -> f64 {
        if self.eligible() == 0 {
            0.0
        } else {
            self.red_runners as f64 / self.eligible() as f64
        }
    }

    /// Labelled yellow runners among eligible tracks.
    pub fn yellow_share(&self) -> f64 {
        if self.eligible() == 0 {
            0.0
        } else {
            self.yellow_runners as f64 / self.eligible() as f64
        }
    }
}

/// The signal plan a configuration drives with, covering raw frames
/// `from_raw..=to_raw`.
pub fn signal_plan(
    cfg: &SynthConfig,
    from_raw: i64,
    to_raw: i64,
) -> Result<SignalPlan, SynthError> {
    match &cfg.lights {
        Some(p) => SignalPlan::from_file(p, from_raw, to_raw),
        None => Ok(SignalPlan::tianjin(from_raw, to_raw)),
    }
}

/// The arrival model a configuration drives with.
pub fn population(cfg: &SynthConfig) -> Result<Population, SynthError> {
    let stats = match &cfg.meta {
        Some(p) => MetaStats::from_file(p)?,
        None => MetaStats::tianjin(),
    };
    Ok(Population::from_stats(&stats))
}

/// Simulates `cfg` and writes a SinD recording into `out_dir` (created if missing):
/// `Veh_smoothed_tracks.csv`, `Veh_tracks_meta.csv`, `Ped_smoothed_tracks.csv`,
/// `Ped_tracks_meta.csv`, `TrafficLight_<name>.csv`, `recording_metas.csv`.
pub fn generate(cfg: &SynthConfig, out_dir: &Path) -> Result<SynthSummary, SynthError> {
    cfg.validate()?;
    let last_frame = cfg.last_frame();
    let warm = (cfg.warmup_s / FRAME_DT).ceil() as i64;
    let plan = signal_plan(
        cfg,
        -(warm + 1) * RAW_PER_FRAME,
        (last_frame + 2) * RAW_PER_FRAME,
    )?;
    let pop = population(cfg)?;
    let x = Intersection::tianjin();
    std::fs::create_dir_all(out_dir).map_err(|source| SynthError::Io {
        path: out_dir.to_path_buf(),
        source,
    })?;
    let mut rec = record::Recorder::create(out_dir)?;
    let mut world = sim::World::new(&x, &plan, &pop, cfg, -(warm as f64) * FRAME_DT);
    world.run(-warm, last_frame, &mut rec)?;
    let (mut files, w) = rec.finish()?;
    let lights = out_dir.join(format!("TrafficLight_{}.csv", cfg.name));
    let light_rows = record::write_lights(&lights, &plan, last_frame)?;
    files.push(lights);
    let meta = out_dir.join(record::RECORDING_META);
    record::write_recording_meta(&meta, &cfg.recording, last_frame, &w)?;
    files.push(meta);
    let count = |k: &str| w.cross.get(k).copied().unwrap_or(0);
    let summary = SynthSummary {
        out_dir: out_dir.to_path_buf(),
        files,
        frames: (last_frame + 1) as u64,
        duration_s: last_frame as f64 * FRAME_DT,
        vehicle_tracks: w.vehicle_tracks,
        pedestrian_tracks: w.pedestrian_tracks,
        vehicle_rows: w.vehicle_rows,
        pedestrian_rows: w.pedestrian_rows,
        tracks_per_class: w.per_class.clone(),
        straight: count("StraightCross"),
        left: count("LeftTurn"),
        right: count("RightTurn"),
        others: count("Others"),
        red_runners: w.red,
        yellow_runners: w.yellow,
        light_rows,
        arrivals: world.stats.arrivals,
        unserved_arrivals: world.unserved(),
        max_backlog: world.stats.max_backlog,
        hard_stops: world.stats.hard_stops,
    };
    let c = world.controller();
    tracing::debug!(
        red_chances = c.red_chances,
        red_wanted = c.red_wanted,
        red_not_safe = c.red_not_safe,
        yellow_chances = c.yellow_chances,
        eligible = c.eligible,
        "violation controller"
    );
    tracing::info!(
        dir = %out_dir.display(),
        vehicles = summary.vehicle_tracks,
        pedestrians = summary.pedestrian_tracks,
        red = summary.red_runners,
        yellow = summary.yellow_runners,
        "synthetic SinD recording written"
    );
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_is_validated() {
        assert!(SynthConfig::default().validate().is_ok());
        let bad = SynthConfig {
            minutes: -1.0,
            ..SynthConfig::default()
        };
        assert!(matches!(
            bad.validate(),
            Err(SynthError::Config {
                field: "minutes",
                ..
            })
        ));
        let bad = SynthConfig {
            name: "../x".into(),
            ..SynthConfig::default()
        };
        assert!(matches!(
            bad.validate(),
            Err(SynthError::Config { field: "name", .. })
        ));
        let bad = SynthConfig {
            red_runner_share: 0.8,
            yellow_runner_share: 0.3,
            ..SynthConfig::default()
        };
        assert!(bad.validate().is_err());
    }

    #[test]
    fn a_short_recording_is_written() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = SynthConfig {
            minutes: 1.0,
            ..SynthConfig::default()
        };
        let s = generate(&cfg, dir.path()).unwrap();
        assert_eq!(s.files.len(), 6);
        for f in &s.files {
            assert!(f.is_file(), "{}", f.display());
        }
        assert!(s.vehicle_tracks > 10 && s.vehicle_rows > 1000, "{s:?}");
        assert_eq!(s.frames, 600);
        assert_eq!(s.hard_stops, 0, "{s:?}");
    }
}
