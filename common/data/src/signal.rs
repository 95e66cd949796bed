//! The signal-phase code of KI-GAN's Table 1 for every data frame of a recording:
//! 1 NS green, 2 NS yellow, 3 all red, 4 EW green, 5 EW yellow, 0 unknown. The traffic
//! encoder embeds this code; it is computed from a recording's light timeline (a state
//! holds until the next change row) and a per-site mapping of light columns to the
//! north–south and east–west groups. Contradictions (both axes green, lights of one
//! group disagreeing) are reported, never silently coded.

use std::path::{Path, PathBuf};

use crate::sind::{LightKind, LightState, LightTimeline};

/// Phase codes of KI-GAN Table 1.
pub mod phase {
    /// No information (before the first timeline row, or a contradiction).
    pub const UNKNOWN: u8 = 0;
    /// North–south green, east–west red.
    pub const NS_GREEN: u8 = 1;
    /// North–south yellow, east–west red.
    pub const NS_YELLOW: u8 = 2;
    /// Every approach red.
    pub const ALL_RED: u8 = 3;
    /// East–west green, north–south red.
    pub const EW_GREEN: u8 = 4;
    /// East–west yellow, north–south red.
    pub const EW_YELLOW: u8 = 5;
    /// Number of codes (embedding table size).
    pub const COUNT: usize = 6;

    /// Human name of a code.
    pub fn name(code: u8) -> &'static str {
        match code {
            NS_GREEN => "NS green",
            NS_YELLOW => "NS yellow",
            ALL_RED => "all red",
            EW_GREEN => "EW green",
            EW_YELLOW => "EW yellow",
            _ => "unknown",
        }
    }
}

/// Why a site mapping could not be built or applied.
#[derive(Debug, thiserror::Error)]
pub enum SignalError {
    /// The site TOML file could not be read.
    #[error("{path}: cannot read site file: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The site TOML file is malformed.
    #[error("{path}: invalid site file: {message}")]
    Toml { path: PathBuf, message: String },
    /// A light named by the site mapping is not a column of the timeline.
    #[error(
        "{timeline}: site {site:?} needs light {number} ({group}) but the timeline has no such vehicle light column"
    )]
    MissingLight {
        timeline: PathBuf,
        site: String,
        number: u32,
        group: &'static str,
    },
    /// Unknown preset name.
    #[error("unknown site preset {0:?} (known: tianjin, chongqing, changchun, xian)")]
    UnknownPreset(String),
}

/// Which light numbers form the north–south and the east–west groups of a site.
/// Numbers refer to vehicle light columns (`Traffic light N` or
/// `Vehicle Traffic light N`); pedestrian lights are not part of the phase code.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct SiteLights {
    pub name: String,
    pub ns: Vec<u32>,
    pub ew: Vec<u32>,
}

impl SiteLights {
    /// Tianjin (SinD): lights 1, 4, 5, 8 on the north–south approaches, 2, 3, 6, 7
    /// east–west (`tianjin_traffic_lights.png`).
    pub fn tianjin() -> Self {
        SiteLights {
            name: "tianjin".into(),
            ns: vec![1, 4, 5, 8],
            ew: vec![2, 3, 6, 7],
        }
    }

    /// Chongqing: vehicle lights 1, 3 against 2, 4 (1, 3 taken as north–south).
    pub fn chongqing() -> Self {
        SiteLights {
            name: "chongqing".into(),
            ns: vec![1, 3],
            ew: vec![2, 4],
        }
    }

    /// Changchun: vehicle light 1 against light 2 (1 taken as north–south).
    pub fn changchun() -> Self {
        SiteLights {
            name: "changchun".into(),
            ns: vec![1],
            ew: vec![2],
        }
    }

    /// Xi'an: vehicle light 1 against light 2 (1 taken as north–south).
    pub fn xian() -> Self {
        SiteLights {
            name: "xian".into(),
            ns: vec![1],
            ew: vec![2],
        }
    }

    /// A preset by name (case-insensitive).
    pub fn preset(name: &str) -> Result<Self, SignalError> {
        match name
            .to_ascii_lowercase()
            .replace(['\'', '_', ' '], "")
            .as_str()
        {
            "tianjin" => Ok(Self::tianjin()),
            "chongqing" => Ok(Self::chongqing()),
            "changchun" => Ok(Self::changchun()),
            "xian" => Ok(Self::xian()),
            _ => Err(SignalError::UnknownPreset(name.to_string())),
        }
    }

    /// Guesses the preset from a recording folder name (`tianjin_8_2_1`,
    /// `chongqing_6_22_NR_1`, `changchun_pudong_507_009`, `xian_...`); Tianjin otherwise,
    /// which is also the layout the generator writes.
    pub fn for_recording(name: &str) -> Self {
        let n = name.to_ascii_lowercase();
        if n.starts_with("chongqing") {
            Self::chongqing()
        } else if n.starts_with("changchun") {
            Self::changchun()
        } else if n.starts_with("xian") || n.starts_with("xi'an") {
            Self::xian()
        } else {
            Self::tianjin()
        }
    }

    /// Reads a site definition from TOML:
    /// ```toml
    /// name = "my-site"
    /// ns = [1, 3]
    /// ew = [2, 4]
    /// ```
    pub fn from_toml_file(path: &Path) -> Result<Self, SignalError> {
        let text = std::fs::read_to_string(path).map_err(|source| SignalError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let site: SiteLights = toml::from_str(&text).map_err(|e| SignalError::Toml {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        if site.ns.is_empty() || site.ew.is_empty() {
            return Err(SignalError::Toml {
                path: path.to_path_buf(),
                message: "both `ns` and `ew` need at least one light".into(),
            });
        }
        Ok(site)
    }
}

/// A contradiction found while coding the timeline.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct SignalIssue {
    /// Line of the change row in the timeline file.
    pub line: u64,
    /// First data frame at which the contradictory state holds.
    pub frame: i64,
    pub message: String,
}

/// Which clock places a timeline's change rows on the data frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum LightClock {
    /// `RawFrameID / 3` (SinD's documented rule; right for Tianjin).
    #[default]
    RawFrame,
    /// `timestamp(ms)` on the tracks' clock (frame = t / 100.1 ms). In the Chongqing
    /// file the two clocks are ~90 s apart and pedestrian speeds follow the pedestrian
    /// lights only on this clock.
    Timestamp,
}

/// The phase code of every data frame `0..len`, plus the contradictions found.
#[derive(Debug, Clone, PartialEq)]
pub struct PhaseTimeline {
    /// `codes[f]` is the phase of data frame `f`.
    pub codes: Vec<u8>,
    /// Change points `(first data frame, code)` in order, for frames beyond `codes`.
    pub changes: Vec<(i64, u8)>,
    pub issues: Vec<SignalIssue>,
}

impl PhaseTimeline {
    /// Codes a light timeline for data frames `0..frames`.
    pub fn from_lights(
        lights: &LightTimeline,
        site: &SiteLights,
        frames: u32,
    ) -> Result<PhaseTimeline, SignalError> {
        Self::from_lights_with_clock(lights, site, frames, LightClock::RawFrame)
    }

    /// As [`PhaseTimeline::from_lights`], placing change rows by `clock`. Rows whose
    /// timestamp and RawFrameID disagree by more than one data frame are reported (once).
    pub fn from_lights_with_clock(
        lights: &LightTimeline,
        site: &SiteLights,
        frames: u32,
        clock: LightClock,
    ) -> Result<PhaseTimeline, SignalError> {
        let index = |number: u32, group: &'static str| -> Result<usize, SignalError> {
            lights
                .columns
                .iter()
                .position(|c| c.number == number && c.kind != LightKind::Pedestrian)
                .ok_or_else(|| SignalError::MissingLight {
                    timeline: lights.path.clone(),
                    site: site.name.clone(),
                    number,
                    group,
                })
        };
        let ns: Vec<usize> = site
            .ns
            .iter()
            .map(|&n| index(n, "north-south"))
            .collect::<Result<_, _>>()?;
        let ew: Vec<usize> = site
            .ew
            .iter()
            .map(|&n| index(n, "east-west"))
            .collect::<Result<_, _>>()?;
        let mut changes = Vec::with_capacity(lights.changes.len());
        let mut issues = Vec::new();
        const FRAME_MS: f64 = 3000.0 / 29.97;
        if let Some(ch) = lights.changes.iter().find(|ch| {
            ch.timestamp_ms
                .is_some_and(|t| (t - ch.raw_frame as f64 * FRAME_MS / 3.0).abs() > FRAME_MS)
        }) {
            let t = ch.timestamp_ms.unwrap_or(0.0);
            issues.push(SignalIssue {
                line: ch.line,
                frame: ch.first_data_frame(),
                message: format!(
                    "clocks disagree: RawFrameID {} is {:.1} s but timestamp(ms) says {:.1} s; coded by {:?}",
                    ch.raw_frame,
                    ch.raw_frame as f64 / 29.97,
                    t / 1000.0,
                    clock
                ),
            });
        }
        for ch in &lights.changes {
            let frame = match (clock, ch.timestamp_ms) {
                (LightClock::Timestamp, Some(t)) => (t / FRAME_MS).ceil() as i64,
                _ => ch.first_data_frame(),
            };
            let group =
                |idx: &[usize], label: &str, issues: &mut Vec<SignalIssue>| -> Option<LightState> {
                    let first = ch.states[idx[0]];
                    if idx.iter().any(|&i| ch.states[i] != first) {
                        issues.push(SignalIssue {
                            line: ch.line,
                            frame,
                            message: format!(
                                "lights of the {label} group disagree: {}",
                                idx.iter()
                                    .map(|&i| format!(
                                        "{}={}",
                                        lights.columns[i].name, ch.states[i] as u8
                                    ))
                                    .collect::<Vec<_>>()
                                    .join(", ")
                            ),
                        });
                        None
                    } else {
                        Some(first)
                    }
                };
            let s_ns = group(&ns, "north-south", &mut issues);
            let s_ew = group(&ew, "east-west", &mut issues);
            let code = match (s_ns, s_ew) {
                (Some(a), Some(b)) => match code_of(a, b) {
                    Some(c) => c,
                    None => {
                        issues.push(SignalIssue {
                            line: ch.line,
                            frame,
                            message: format!(
                                "contradictory state: north-south {:?} while east-west {:?}",
                                a, b
                            ),
                        });
                        phase::UNKNOWN
                    }
                },
                _ => phase::UNKNOWN,
            };
            changes.push((frame, code));
        }
        let mut codes = vec![phase::UNKNOWN; frames as usize];
        let mut k = 0usize;
        let mut current = phase::UNKNOWN;
        for (f, slot) in codes.iter_mut().enumerate() {
            while k < changes.len() && changes[k].0 <= f as i64 {
                current = changes[k].1;
                k += 1;
            }
            *slot = current;
        }
        Ok(PhaseTimeline {
            codes,
            changes,
            issues,
        })
    }

    /// A timeline that is unknown everywhere (recordings without lights, ETH/UCY).
    pub fn unknown(frames: u32) -> PhaseTimeline {
        PhaseTimeline {
            codes: vec![phase::UNKNOWN; frames as usize],
            changes: Vec::new(),
            issues: Vec::new(),
        }
    }

    /// Phase of data frame `f` (also beyond `codes`, from the change points).
    pub fn at(&self, f: i64) -> u8 {
        if f >= 0 && (f as usize) < self.codes.len() {
            return self.codes[f as usize];
        }
        let mut code = phase::UNKNOWN;
        for &(start, c) in &self.changes {
            if start <= f {
                code = c;
            } else {
                break;
            }
        }
        code
    }

    /// Share of frames per code (index = code), summing to 1 when non-empty.
    pub fn share(&self) -> [f64; phase::COUNT] {
        let mut s = [0.0; phase::COUNT];
        for &c in &self.codes {
            s[(c as usize).min(phase::COUNT - 1)] += 1.0;
        }
        let n = self.codes.len().max(1) as f64;
        s.map(|v| v / n)
    }

    /// Data frames at which a full cycle restarts with north–south green.
    pub fn ns_green_starts(&self) -> Vec<i64> {
        let mut out = Vec::new();
        let mut prev = phase::UNKNOWN;
        for &(f, c) in &self.changes {
            if c == phase::NS_GREEN && prev != phase::NS_GREEN {
                out.push(f);
            }
            prev = c;
        }
        out
    }
}

/// The phase code for a north–south state `ns` and an east–west state `ew`;
/// `None` when the two contradict each other (both non-red).
pub fn code_of(ns: LightState, ew: LightState) -> Option<u8> {
    use LightState::*;
    match (ns, ew) {
        (Green, Red) => Some(phase::NS_GREEN),
        (Yellow, Red) => Some(phase::NS_YELLOW),
        (Red, Red) => Some(phase::ALL_RED),
        (Red, Green) => Some(phase::EW_GREEN),
        (Red, Yellow) => Some(phase::EW_YELLOW),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sind::{LightChange, LightColumn};

    fn timeline(rows: &[(i64, [u8; 2])]) -> LightTimeline {
        let st = |v: u8| match v {
            0 => LightState::Red,
            1 => LightState::Green,
            _ => LightState::Yellow,
        };
        LightTimeline {
            path: "t.csv".into(),
            columns: vec![
                LightColumn {
                    name: "Traffic light 1".into(),
                    kind: LightKind::Generic,
                    number: 1,
                },
                LightColumn {
                    name: "Traffic light 2".into(),
                    kind: LightKind::Generic,
                    number: 2,
                },
            ],
            changes: rows
                .iter()
                .enumerate()
                .map(|(i, (raw, s))| LightChange {
                    raw_frame: *raw,
                    timestamp_ms: None,
                    states: s.iter().map(|&v| st(v)).collect(),
                    line: i as u64 + 2,
                })
                .collect(),
            repeated: Vec::new(),
        }
    }

    #[test]
    fn holds_until_next_change() {
        let site = SiteLights::changchun();
        let t = timeline(&[(-30, [1, 0]), (30, [3, 0]), (60, [0, 0]), (63, [0, 1])]);
        let p = PhaseTimeline::from_lights(&t, &site, 30).unwrap();
        assert_eq!(p.codes[0], phase::NS_GREEN);
        assert_eq!(p.codes[9], phase::NS_GREEN);
        assert_eq!(p.codes[10], phase::NS_YELLOW);
        assert_eq!(p.codes[20], phase::ALL_RED);
        assert_eq!(p.codes[21], phase::EW_GREEN);
        assert_eq!(p.at(1000), phase::EW_GREEN);
        assert!(p.issues.is_empty());
    }

    #[test]
    fn contradictions_are_reported() {
        let site = SiteLights::changchun();
        let t = timeline(&[(0, [1, 1])]);
        let p = PhaseTimeline::from_lights(&t, &site, 5).unwrap();
        assert_eq!(p.codes, vec![0; 5]);
        assert_eq!(p.issues.len(), 1);
        assert!(
            p.issues[0].message.contains("contradictory"),
            "{:?}",
            p.issues
        );
    }

    #[test]
    fn missing_light_is_an_error() {
        let t = timeline(&[(0, [1, 0])]);
        let err = PhaseTimeline::from_lights(&t, &SiteLights::tianjin(), 5).unwrap_err();
        assert!(err.to_string().contains("light 4"), "{err}");
    }

    #[test]
    fn before_first_row_is_unknown() {
        let t = timeline(&[(30, [1, 0])]);
        let p = PhaseTimeline::from_lights(&t, &SiteLights::changchun(), 12).unwrap();
        assert_eq!(p.codes[9], phase::UNKNOWN);
        assert_eq!(p.codes[10], phase::NS_GREEN);
    }
}
