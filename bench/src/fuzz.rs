//! Mutation fuzzing of everything kigan reads from outside: the iceoryx2 payloads a
//! rogue or broken publisher may send, the SinD and ETH/UCY files, and checkpoint
//! folders. Each case takes a real input (a payload built valid, a file from
//! `../shared/data`, a shipped model), mutates it (bit flips, random bytes, cut, deleted,
//! repeated or swapped lines, numbers replaced by extremes), hands it to the reader a
//! stage or a command uses, and checks that the reader returns — `Ok` or an error, never
//! a panic (which includes every out-of-bounds index: slices are bounds-checked) and
//! never a hang. Deterministic for a seed: a failing case is reproduced by its seed.
//!
//! `kigan-bench fuzz --cases N` runs the long campaign and writes
//! `bench/results/fuzz.{json,md}`; the integration tests run a few thousand cases of
//! every target in CI, under the test profile (debug assertions on).

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use burn::backend::NdArray;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::Serialize;

use kigan_data::Dataset;
use kigan_wire::msg::{Frame, Header, MAX_AGENTS, MAX_K, MAX_OBS, MAX_PRED, Prediction, Window};

/// What one fuzz target reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Target {
    /// Raw and mutated bytes as `Frame`, `Window` and `Prediction` payloads, through
    /// the checks every stage runs on what it receives.
    Payload,
    /// A mutated file of a real SinD pedestrian recording, through `Dataset::load`.
    Sind,
    /// A mutated ETH/UCY text file, through `Dataset::load`.
    Eth,
    /// A mutated file of a shipped checkpoint folder, through `load_model`.
    Checkpoint,
}

impl Target {
    /// Every target.
    pub const ALL: [Target; 4] = [
        Target::Payload,
        Target::Sind,
        Target::Eth,
        Target::Checkpoint,
    ];
}

/// Settings of one campaign.
#[derive(Debug, Clone)]
pub struct FuzzConfig {
    /// Cases per target.
    pub cases: usize,
    /// Seed of case 0; case `i` uses `seed + i`.
    pub seed: u64,
    /// The data root (`../shared/data`): its SinD pedestrian recordings and ETH/UCY files.
    pub data: PathBuf,
    /// The shipped models (`models/`).
    pub models: PathBuf,
    /// A case running longer than this counts as a hang.
    pub hang: Duration,
}

/// One case that failed.
#[derive(Debug, Clone, Serialize)]
pub struct Failure {
    /// Reproduces the case: `--seed SEED --cases 1`.
    pub seed: u64,
    /// The input (file or payload kind) and the mutations applied.
    pub input: String,
    /// The panic message, or how long it ran.
    pub what: String,
}

/// What one target's cases did.
#[derive(Debug, Clone, Serialize)]
pub struct TargetReport {
    pub target: Target,
    pub cases: usize,
    /// The reader accepted the input.
    pub accepted: usize,
    /// The reader returned an error.
    pub rejected: usize,
    pub panics: Vec<Failure>,
    pub hangs: Vec<Failure>,
    /// The slowest case, seconds.
    pub slowest_s: f64,
    pub total_s: f64,
}

/// Why a campaign could not run.
#[derive(Debug, thiserror::Error)]
pub enum FuzzError {
    #[error("fuzz: {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("fuzz: no input files for target {target:?} under {path}")]
    NoInput { target: Target, path: PathBuf },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> FuzzError + '_ {
    move |source| FuzzError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Runs `cfg.cases` cases of `target`.
pub fn run(target: Target, cfg: &FuzzConfig) -> Result<TargetReport, FuzzError> {
    let mut report = TargetReport {
        target,
        cases: 0,
        accepted: 0,
        rejected: 0,
        panics: Vec::new(),
        hangs: Vec::new(),
        slowest_s: 0.0,
        total_s: 0.0,
    };
    let mut subject = Subject::prepare(target, cfg)?;
    // Panics are the finding: count them quietly instead of printing each one.
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let started = Instant::now();
    let mut outcome = Ok(());
    for i in 0..cfg.cases {
        let seed = cfg.seed.wrapping_add(i as u64);
        let t0 = Instant::now();
        let case = subject.case(seed);
        let (input, result) = match case {
            Ok(c) => c,
            Err(e) => {
                outcome = Err(e);
                break;
            }
        };
        let dt = t0.elapsed();
        report.cases += 1;
        report.slowest_s = report.slowest_s.max(dt.as_secs_f64());
        match result {
            Verdict::Accepted => report.accepted += 1,
            Verdict::Rejected => report.rejected += 1,
            Verdict::Panicked(what) => report.panics.push(Failure {
                seed,
                input: input.clone(),
                what,
            }),
        }
        if dt > cfg.hang {
            report.hangs.push(Failure {
                seed,
                input,
                what: format!("ran {:.1} s", dt.as_secs_f64()),
            });
        }
    }
    report.total_s = started.elapsed().as_secs_f64();
    std::panic::set_hook(hook);
    subject.restore()?;
    outcome.map(|()| report)
}

/// What a reader made of one case.
#[derive(Debug, Clone, PartialEq)]
enum Verdict {
    Accepted,
    /// Rejected with an error (the reader's job on bad input).
    Rejected,
    /// The finding: the reader panicked, with this message.
    Panicked(String),
}

/// Runs a reader that says whether it accepted its input, catching a panic.
fn guarded(f: impl FnOnce() -> bool) -> Verdict {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(true) => Verdict::Accepted,
        Ok(false) => Verdict::Rejected,
        Err(p) => Verdict::Panicked(
            p.downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| p.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "panic without a message".into()),
        ),
    }
}

/// The inputs of a target, copied where a case may mutate them.
enum Subject {
    Payload,
    /// Files mutated in place in a temporary copy, restored after each case; `load` is
    /// what is handed to the reader (the folder, or the file itself).
    Files {
        target: Target,
        _tmp: tempfile::TempDir,
        files: Vec<(PathBuf, Vec<u8>)>,
        load: LoadAs,
    },
}

enum LoadAs {
    /// The recording folder.
    Folder(PathBuf),
    /// The mutated file itself.
    File,
}

impl Subject {
    fn prepare(target: Target, cfg: &FuzzConfig) -> Result<Subject, FuzzError> {
        let (src_dirs, load): (Vec<PathBuf>, bool) = match target {
            Target::Payload => return Ok(Subject::Payload),
            Target::Sind => (
                vec![
                    cfg.data.join("sind/chongqing_6_22_NR_1"),
                    cfg.data.join("sind/changchun_pudong_507_009"),
                ],
                true,
            ),
            Target::Eth => (vec![cfg.data.join("eth_ucy/val")], false),
            Target::Checkpoint => (vec![cfg.models.join("eth-ucy-zara1")], true),
        };
        let tmp = tempfile::tempdir().map_err(io(&std::env::temp_dir()))?;
        // The first of the candidate folders that exists is the subject.
        let Some(src) = src_dirs.iter().find(|d| d.is_dir()) else {
            return Err(FuzzError::NoInput {
                target,
                path: src_dirs.first().cloned().unwrap_or_default(),
            });
        };
        let dst = tmp.path().join(src.file_name().unwrap_or_default());
        std::fs::create_dir_all(&dst).map_err(io(&dst))?;
        let mut entries: Vec<PathBuf> = std::fs::read_dir(src)
            .map_err(io(src))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_file())
            .collect();
        entries.sort();
        let mut files = Vec::new();
        for f in entries {
            let bytes = std::fs::read(&f).map_err(io(&f))?;
            let to = dst.join(f.file_name().unwrap_or_default());
            std::fs::write(&to, &bytes).map_err(io(&to))?;
            files.push((to, bytes));
        }
        if files.is_empty() {
            return Err(FuzzError::NoInput {
                target,
                path: src.clone(),
            });
        }
        Ok(Subject::Files {
            target,
            _tmp: tmp,
            files,
            load: if load {
                LoadAs::Folder(dst)
            } else {
                LoadAs::File
            },
        })
    }

    fn case(&mut self, seed: u64) -> Result<(String, Verdict), FuzzError> {
        let mut rng = StdRng::seed_from_u64(seed);
        match self {
            Subject::Payload => Ok(payload_case(&mut rng)),
            Subject::Files {
                target,
                files,
                load,
                ..
            } => {
                let (path, original) = &files[rng.random_range(0..files.len())];
                let mut bytes = original.clone();
                let applied = mutate(&mut bytes, &mut rng);
                std::fs::write(path, &bytes).map_err(io(path))?;
                let input = format!(
                    "{} ({})",
                    path.file_name().unwrap_or_default().to_string_lossy(),
                    applied.join(", ")
                );
                let target = *target;
                let arg = match load {
                    LoadAs::Folder(f) => f.clone(),
                    LoadAs::File => path.clone(),
                };
                let verdict = guarded(|| read(target, &arg));
                std::fs::write(path, original).map_err(io(path))?;
                Ok((input, verdict))
            }
        }
    }

    fn restore(&self) -> Result<(), FuzzError> {
        if let Subject::Files { files, .. } = self {
            for (p, b) in files {
                std::fs::write(p, b).map_err(io(p))?;
            }
        }
        Ok(())
    }
}

/// Hands `path` to the reader of a file target; whether it was accepted.
fn read(target: Target, path: &Path) -> bool {
    if target == Target::Checkpoint {
        kigan_model::load_model::<NdArray>(path, &Default::default()).is_ok()
            && kigan_model::store::resolve(path, &[kigan_model::store::LATEST]).is_ok()
    } else {
        Dataset::load(path).is_ok()
    }
}

/// Values that break naive number handling.
const EXTREMES: [&str; 12] = [
    "NaN",
    "inf",
    "-inf",
    "1e308",
    "-1e308",
    "99999999999999999999",
    "-99999999999999999999",
    "4294967296",
    "-1",
    "0",
    "",
    "1e-320",
];

/// Applies one to three mutations to `b`; what was done.
fn mutate(b: &mut Vec<u8>, rng: &mut StdRng) -> Vec<String> {
    let n = rng.random_range(1..=3);
    let mut done = Vec::new();
    for _ in 0..n {
        let len = b.len();
        let at = |rng: &mut StdRng| {
            if len == 0 {
                0
            } else {
                rng.random_range(0..len)
            }
        };
        match rng.random_range(0..9) {
            0 if len > 0 => {
                let i = at(rng);
                b[i] ^= 1 << rng.random_range(0..8);
                done.push(format!("bit flip at {i}"));
            }
            1 if len > 0 => {
                let i = at(rng);
                b[i] = rng.random();
                done.push(format!("random byte at {i}"));
            }
            2 => {
                let i = at(rng);
                b.truncate(i);
                done.push(format!("cut at {i}"));
            }
            3..=5 => {
                let mut lines: Vec<Vec<u8>> =
                    b.split(|&c| c == b'\n').map(<[u8]>::to_vec).collect();
                let k = rng.random_range(0..lines.len());
                match rng.random_range(0..3) {
                    0 => {
                        lines.remove(k);
                        done.push(format!("line {} deleted", k + 1));
                    }
                    1 => {
                        let l = lines[k].clone();
                        lines.insert(k, l);
                        done.push(format!("line {} repeated", k + 1));
                    }
                    _ => {
                        let j = rng.random_range(0..lines.len());
                        lines.swap(k, j);
                        done.push(format!("lines {} and {} swapped", k + 1, j + 1));
                    }
                }
                *b = lines.join(&b'\n');
            }
            6 | 7 => {
                // A number (a run of digits, '.', '-', 'e') replaced by an extreme.
                let i = at(rng);
                let is_num = |c: u8| c.is_ascii_digit() || matches!(c, b'.' | b'-' | b'e' | b'+');
                let (mut s, mut e) = (i, i);
                while s > 0 && is_num(b[s - 1]) {
                    s -= 1;
                }
                while e < len && is_num(b[e]) {
                    e += 1;
                }
                let x = EXTREMES[rng.random_range(0..EXTREMES.len())];
                b.splice(s..e, x.bytes());
                done.push(format!("number at {s} → {x:?}"));
            }
            _ => {
                let i = at(rng);
                let junk: Vec<u8> = (0..rng.random_range(1..16)).map(|_| rng.random()).collect();
                b.splice(i..i, junk);
                done.push(format!("random bytes at {i}"));
            }
        }
    }
    done
}

/// A payload: a quarter of the cases fully random bytes, the rest a valid payload with
/// a few bytes overwritten; then the receiving stage's checks and accessors.
fn payload_case(rng: &mut StdRng) -> (String, Verdict) {
    let kind = rng.random_range(0..3);
    let random = rng.random_range(0..4) == 0;
    let edits = rng.random_range(1..8);
    let name = ["Frame", "Window", "Prediction"][kind];
    let input = if random {
        format!("{name}: random bytes")
    } else {
        format!("{name}: valid, {edits} bytes overwritten")
    };
    let fill = |bytes: &mut [u8], rng: &mut StdRng| {
        if random {
            rng.fill(bytes);
        } else {
            for _ in 0..edits {
                // Most edits land in the first kilobyte: the header and the counts.
                let hi = if rng.random_range(0..2) == 0 {
                    1024.min(bytes.len())
                } else {
                    bytes.len()
                };
                let i = rng.random_range(0..hi);
                bytes[i] = rng.random();
            }
        }
    };
    let verdict = match kind {
        0 => {
            let mut f: Box<Frame> = bytemuck::zeroed_box();
            let n = rng.random_range(0..=MAX_AGENTS);
            f.header = Header::new(1, 1, 1, n as u32, 0.0);
            f.phase = 1;
            fill(bytemuck::bytes_of_mut(&mut *f), rng);
            guarded(|| {
                let ok = f.validate().is_ok();
                let _ = f.agents().map(|a| a.iter().map(|r| r.x).sum::<f32>());
                ok
            })
        }
        1 => {
            let mut w: Box<Window> = bytemuck::zeroed_box();
            let n = rng.random_range(0..=MAX_AGENTS);
            w.header = Header::new(1, 1, 1, n as u32, 0.0);
            w.obs_len = rng.random_range(0..=MAX_OBS) as u16;
            w.parts = 1;
            fill(bytemuck::bytes_of_mut(&mut *w), rng);
            guarded(|| {
                let ok = w.validate().is_ok();
                if let Ok(agents) = w.agents() {
                    let obs = (w.obs_len as usize).min(MAX_OBS);
                    let _ = agents.iter().map(|a| a.obs[..obs].len()).sum::<usize>();
                }
                ok
            })
        }
        _ => {
            let mut p: Box<Prediction> = bytemuck::zeroed_box();
            let n = rng.random_range(0..=MAX_AGENTS);
            p.header = Header::new(1, 1, 1, n as u32, 0.0);
            p.k = rng.random_range(0..=MAX_K) as u16;
            p.pred_len = rng.random_range(0..=MAX_PRED) as u16;
            fill(bytemuck::bytes_of_mut(&mut *p), rng);
            guarded(|| {
                let ok = p.validate().is_ok();
                if let Ok((a, k, t)) = p.checked_dims() {
                    let _ = p.positions[..k]
                        .iter()
                        .map(|s| s[..a].iter().map(|x| x[..t].len()).sum::<usize>())
                        .sum::<usize>();
                }
                ok
            })
        }
    };
    (input, verdict)
}

/// The campaign's markdown table.
pub fn markdown(reports: &[TargetReport], command: &str) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(s, "`{command}`\n");
    let _ = writeln!(
        s,
        "| target | cases | accepted | rejected (error) | panics | hangs | slowest case s | total s |"
    );
    let _ = writeln!(
        s,
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"
    );
    for r in reports {
        let _ = writeln!(
            s,
            "| {:?} | {} | {} | {} | {} | {} | {:.3} | {:.1} |",
            r.target,
            r.cases,
            r.accepted,
            r.rejected,
            r.panics.len(),
            r.hangs.len(),
            r.slowest_s,
            r.total_s
        );
    }
    for r in reports {
        for f in r.panics.iter().chain(&r.hangs) {
            let _ = writeln!(
                s,
                "\n- {:?} seed {}: {} — {}",
                r.target, f.seed, f.input, f.what
            );
        }
    }
    s
}
