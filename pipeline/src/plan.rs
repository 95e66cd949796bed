//! The typed plan of one `kigan run`: every stage's configuration, built once by the
//! launcher and handed to each child process as one file (`kigan <stage> --plan FILE`),
//! so that no setting is turned into argv strings and parsed again on the other side.
//!
//! Each stage reads its own part ([`RunPlan::replay`], …) and nothing else; the defaults
//! live in the configurations' `Default` impls, which the subcommands' flags also take
//! theirs from. A plan file that cannot be read or does not parse is an error naming the
//! file (and, for JSON errors, its line and column).

use std::path::{Path, PathBuf};

use crate::assemble::AssembleConfig;
use crate::infer::InferConfig;
use crate::metrics::MetricsConfig;
use crate::replay::ReplayConfig;

/// Format version of a plan file; a child refuses a plan of another version (a launcher
/// and a stage binary of different builds).
pub const PLAN_VERSION: u32 = 1;

/// Every stage's settings for one run.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RunPlan {
    /// [`PLAN_VERSION`] of the writer.
    pub version: u32,
    pub replay: ReplayConfig,
    pub assemble: AssembleConfig,
    pub infer: InferConfig,
    pub metrics: MetricsConfig,
}

/// Why a plan file could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error("run plan {path}: cannot write it")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("run plan {path}: cannot read it")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("run plan {path}: not a run plan")]
    Parse {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("run plan {path}: version {found}, this build reads version {PLAN_VERSION}")]
    Version { path: PathBuf, found: u32 },
}

impl RunPlan {
    /// Writes the plan as JSON to `path` (replacing the file).
    pub fn write(&self, path: &Path) -> Result<(), PlanError> {
        let json = serde_json::to_vec_pretty(self).expect("a run plan always serializes");
        std::fs::write(path, json).map_err(|source| PlanError::Write {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Reads a plan written by [`RunPlan::write`].
    pub fn read(path: &Path) -> Result<RunPlan, PlanError> {
        let bytes = std::fs::read(path).map_err(|source| PlanError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        #[derive(serde::Deserialize)]
        struct Versioned {
            version: u32,
        }
        let parse = |source| PlanError::Parse {
            path: path.to_path_buf(),
            source,
        };
        let v: Versioned = serde_json::from_slice(&bytes).map_err(parse)?;
        if v.version != PLAN_VERSION {
            return Err(PlanError::Version {
                path: path.to_path_buf(),
                found: v.version,
            });
        }
        serde_json::from_slice(&bytes).map_err(parse)
    }
}

/// Serializes a value as the text its `Display` writes and reads it back with its
/// `FromStr` (the same spelling as on the command line: `"max"`, `"best-val"`, `"3:120"`).
macro_rules! serde_as_text {
    ($($t:ty),+) => {$(
        impl serde::Serialize for $t {
            fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                s.collect_str(self)
            }
        }
        impl<'de> serde::Deserialize<'de> for $t {
            fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<$t, D::Error> {
                let text = <std::borrow::Cow<'de, str>>::deserialize(d)?;
                text.parse().map_err(serde::de::Error::custom)
            }
        }
    )+};
}
serde_as_text!(
    crate::replay::Speed,
    crate::replay::ResumePoint,
    crate::infer::reload::Promote
);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ipc::Delivery;
    use crate::replay::{ResumePoint, Speed};
    use std::time::Duration;

    fn plan() -> RunPlan {
        RunPlan {
            version: PLAN_VERSION,
            replay: ReplayConfig {
                data: PathBuf::from("rec/a b"),
                speed: Speed::Factor(2.5),
                looped: true,
                prefix: "kigan/7".into(),
                delivery: Delivery::Lossless,
                resume_after: Some(ResumePoint {
                    pass: 3,
                    frame: 120,
                }),
            },
            assemble: AssembleConfig {
                obs_len: 8,
                stride: 2,
                prefix: "kigan/7".into(),
                delivery: Delivery::Lossless,
                resend: true,
                credits: Some(64),
            },
            infer: InferConfig {
                k: 5,
                checkpoint: Some(PathBuf::from("models/x")),
                rescan: Duration::from_millis(250),
                promote: crate::infer::reload::Promote::Latest,
                matmul: kigan_model::MatmulPrecision::Native,
                prefix: "kigan/7".into(),
                ..InferConfig::default()
            },
            metrics: MetricsConfig {
                report: Some(PathBuf::from("/tmp/r.json")),
                rolling_s: 0.0,
                prefix: "kigan/7".into(),
                ..MetricsConfig::default()
            },
        }
    }

    #[test]
    fn a_plan_reads_back_as_written() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("plan.json");
        let mut want = plan();
        want.write(&p).unwrap();
        assert_eq!(RunPlan::read(&p).unwrap(), want);
        // Text-valued settings keep the command line's spelling in the file.
        let text = std::fs::read_to_string(&p).unwrap();
        for s in ["\"2.5\"", "\"3:120\"", "\"latest\"", "\"lossless\""] {
            assert!(text.contains(s), "{s} missing from {text}");
        }
        want.replay.speed = Speed::Max;
        want.replay.resume_after = None;
        want.write(&p).unwrap();
        assert_eq!(RunPlan::read(&p).unwrap(), want);
    }

    #[test]
    fn a_bad_plan_names_its_file_and_line() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("plan.json");
        let missing = RunPlan::read(&p).unwrap_err();
        assert!(matches!(missing, PlanError::Read { .. }), "{missing:?}");
        assert!(missing.to_string().contains("plan.json"), "{missing}");

        let mut v = serde_json::to_value(plan()).unwrap();
        v["replay"]["speed"] = "fast".into();
        std::fs::write(&p, serde_json::to_string_pretty(&v).unwrap()).unwrap();
        let e = RunPlan::read(&p).unwrap_err();
        let PlanError::Parse { source, .. } = &e else {
            panic!("{e:?}")
        };
        assert!(source.line() > 1, "line {}", source.line());
        assert!(source.to_string().contains("invalid speed"), "{source}");

        v["version"] = (PLAN_VERSION + 1).into();
        std::fs::write(&p, v.to_string()).unwrap();
        let e = RunPlan::read(&p).unwrap_err();
        assert!(matches!(e, PlanError::Version { found, .. } if found == PLAN_VERSION + 1));
    }
}
