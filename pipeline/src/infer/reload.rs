//! Checkpoint hot reload, off the hot path.
//!
//! A loader thread owns everything slow: it waits for the trainer's announcement on
//! `<prefix>/model` (see [`kigan_wire::announce`]) or for the rescan period to pass
//! (so that checkpoints copied into the folder by hand are found too), reads the
//! folder's `latest` pointer, and when it names a version newer than the one serving,
//! loads, validates and warms it up ([`super::model::load_boxed`]). A model that passes
//! goes to the serving thread over a channel; the infer loop takes it between two
//! batches ([`Reloader::take`]), so no window is ever served half by one model and
//! half by another and none waits for a load. A checkpoint that fails is reported once
//! (the old model keeps serving) and not retried; a later version is.
//!
//! Promotion: by default ([`Promote::BestVal`]) a newer checkpoint replaces the serving
//! model only when its validation minADE (`val_ade` in its `meta.json`) is no worse
//! than the serving model's ([`promotes`] has the whole rule); one that is not promoted
//! is reported as skipped, never loaded, and not looked at again. [`Promote::Latest`]
//! takes every newer checkpoint.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::thread::JoinHandle;
use std::time::Duration;

use kigan_wire::announce::ModelListener;

use super::Forecaster;
use super::model::{Candidate, LoadError, ModelSpec, candidate, is_single, load_boxed};

/// Which newer checkpoints replace the serving model (`kigan infer --promote`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Promote {
    /// Only one whose validation minADE is no worse than the serving model's
    /// (`best-val`, the default; see [`promotes`]).
    #[default]
    BestVal,
    /// Every newer checkpoint (`latest`).
    Latest,
}

/// An unknown `--promote` value.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown promotion policy {0:?} (best-val or latest)")]
pub struct PromoteParseError(pub String);

impl std::str::FromStr for Promote {
    type Err = PromoteParseError;
    fn from_str(s: &str) -> Result<Promote, PromoteParseError> {
        match s.to_ascii_lowercase().as_str() {
            "best-val" | "best_val" | "bestval" => Ok(Promote::BestVal),
            "latest" => Ok(Promote::Latest),
            _ => Err(PromoteParseError(s.to_string())),
        }
    }
}

impl std::fmt::Display for Promote {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Promote::BestVal => "best-val",
            Promote::Latest => "latest",
        })
    }
}

/// The model serving now, as far as promotion is concerned.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Serving {
    /// Model version (0: the constant-velocity baseline).
    pub version: u64,
    /// Its validation minADE, when its checkpoint records one.
    pub val_ade: Option<f64>,
}

impl Serving {
    /// The constant-velocity baseline (version 0).
    pub const BASELINE: Serving = Serving {
        version: 0,
        val_ade: None,
    };
}

/// Whether a newer checkpoint with validation minADE `candidate` replaces `serving`.
///
/// With [`Promote::Latest`]: always. With [`Promote::BestVal`]: always while the
/// baseline (version 0) serves; else a known score must be no worse than the serving
/// one's (`candidate ≤ serving`), a known score beats an unknown one, and an unknown
/// score (no `val_ade`, or not finite) replaces only an unknown one.
pub fn promotes(policy: Promote, serving: Serving, candidate: Option<f64>) -> bool {
    let known = |v: Option<f64>| v.filter(|x| x.is_finite());
    if policy == Promote::Latest || serving.version == 0 {
        return true;
    }
    match (known(candidate), known(serving.val_ade)) {
        (Some(c), Some(s)) => c <= s,
        (Some(_), None) => true,
        (None, Some(_)) => false,
        (None, None) => true,
    }
}

/// What the loader thread hands over.
pub enum Reload {
    /// A validated, warmed-up model: swap it in.
    Ready(Box<dyn Forecaster>),
    /// A checkpoint that was not taken into service.
    Failed { version: u64, error: LoadError },
    /// The folder could not be read for a candidate (a malformed `latest` pointer, say):
    /// handed over once for each new error, not at every rescan that sees it again.
    Unreadable { error: LoadError },
    /// A checkpoint that was not promoted ([`promotes`]): its validation minADE and the
    /// serving model's.
    Skipped {
        version: u64,
        val_ade: Option<f64>,
        serving: Serving,
    },
}

impl std::fmt::Debug for Reload {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Reload::Ready(m) => write!(f, "Ready({} v{})", m.name(), m.version()),
            Reload::Failed { version, error } => write!(f, "Failed(v{version}: {error})"),
            Reload::Unreadable { error } => write!(f, "Unreadable({error})"),
            Reload::Skipped {
                version,
                val_ade,
                serving,
            } => write!(
                f,
                "Skipped(v{version} val_ade {val_ade:?}; v{} val_ade {:?} serves)",
                serving.version, serving.val_ade
            ),
        }
    }
}

/// A model loaded by [`initial`] and its checkpoint's validation minADE.
pub type Loaded = (Box<dyn Forecaster>, Option<f64>);

/// The first model of a run, loaded synchronously before the stage announces itself
/// ready, so that a run with a trained checkpoint serves it from the first window; with
/// its validation minADE. `Ok(None)`: no checkpoint yet. An error: the candidate is
/// broken (the caller logs it and starts with the baseline; the loader will not retry
/// that version).
pub fn initial(spec: &ModelSpec) -> Result<Option<Loaded>, (u64, LoadError)> {
    match candidate(&spec.source) {
        Ok(None) => Ok(None),
        Ok(Some(c)) => load_boxed(&c, spec)
            .map(|m| Some((m, c.val_ade)))
            .map_err(|e| (c.version, e)),
        Err(e) => Err((0, e)),
    }
}

/// Handle of the loader thread.
pub struct Reloader {
    rx: Receiver<Reload>,
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for Reloader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Reloader").finish_non_exhaustive()
    }
}

/// How the loader thread watches.
#[derive(Debug, Clone)]
pub struct Watch {
    /// The announcement service's prefix; without it (or when it cannot be opened)
    /// only the rescan runs.
    pub prefix: Option<String>,
    /// The model serving when the watch starts.
    pub serving: Serving,
    /// A version already reported as broken (not retried).
    pub failed: Option<u64>,
    /// Rescan period of the folder.
    pub rescan: Duration,
    /// Which newer checkpoints are taken into service.
    pub promote: Promote,
}

impl Reloader {
    /// Starts watching `spec.source` for versions above the serving one (and above
    /// `failed`, which was already reported).
    pub fn spawn(spec: ModelSpec, watch_cfg: Watch) -> Reloader {
        let (tx, rx) = channel();
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let handle = std::thread::Builder::new()
            .name("kigan-infer-loader".into())
            .spawn(move || watch(spec, watch_cfg, tx, flag))
            .map_err(|e| tracing::error!(error = %e, "infer: cannot start the checkpoint loader"))
            .ok();
        Reloader { rx, stop, handle }
    }

    /// The next hand-over, if any (never blocks).
    pub fn take(&self) -> Option<Reload> {
        // Empty or disconnected (the loader thread ended): nothing to hand over.
        self.rx.try_recv().ok()
    }

    /// Waits up to `timeout` for the next hand-over (tests and tools).
    pub fn wait(&self, timeout: Duration) -> Option<Reload> {
        self.rx.recv_timeout(timeout).ok()
    }
}

impl Drop for Reloader {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(h) = self.handle.take() {
            // The thread wakes at least every `LISTEN_SLICE` to see the flag.
            let _ = h.join();
        }
    }
}

/// Longest single wait of the loader thread, so that a stop is seen promptly.
const LISTEN_SLICE: Duration = Duration::from_millis(250);

fn watch(spec: ModelSpec, cfg: Watch, tx: Sender<Reload>, stop: Arc<AtomicBool>) {
    if is_single(&spec.source) {
        // One fixed checkpoint: loaded by `initial`, nothing to watch.
        return;
    }
    let Watch {
        prefix,
        mut serving,
        failed,
        rescan,
        promote,
    } = cfg;
    // Every version up to this one was served, reported broken or skipped.
    let mut seen = serving.version.max(failed.unwrap_or(0));
    let listener = prefix.and_then(|p| match ModelListener::open(&p) {
        Ok(l) => {
            tracing::info!(service = l.service(), "infer: listening for checkpoint announcements");
            Some(l)
        }
        Err(e) => {
            tracing::warn!(error = %e, "infer: no checkpoint announcements; rescanning the folder only");
            None
        }
    });
    let mut since_scan = Duration::ZERO;
    let mut announced = true; // scan once at start
    // The folder's last read error, so that one broken pointer is reported once.
    let mut unreadable: Option<String> = None;
    while !stop.load(Ordering::SeqCst) {
        if announced || since_scan >= rescan {
            since_scan = Duration::ZERO;
            match candidate(&spec.source) {
                Ok(found) => {
                    unreadable = None;
                    if let Some(c) = found.filter(|c| c.version > seen) {
                        seen = c.version;
                        if !offer(&spec, &c, promote, &tx, &mut serving) {
                            return;
                        }
                    }
                }
                Err(e) => {
                    // The stage logs and counts it when it takes the hand-over.
                    let text = e.to_string();
                    if unreadable.as_ref() != Some(&text) {
                        unreadable = Some(text);
                        if tx.send(Reload::Unreadable { error: e }).is_err() {
                            return;
                        }
                    }
                }
            }
        }
        let slice = LISTEN_SLICE
            .min(rescan.saturating_sub(since_scan))
            .max(Duration::from_millis(1));
        announced = match &listener {
            Some(l) => match l.wait(slice) {
                Ok(a) => a,
                Err(e) => {
                    tracing::warn!(error = %e, "infer: waiting for announcements failed");
                    std::thread::park_timeout(slice);
                    false
                }
            },
            None => {
                std::thread::park_timeout(slice);
                false
            }
        };
        since_scan += slice;
    }
}

/// Decides on `c`, loads it if promoted and hands the result over; false when the
/// receiver is gone.
fn offer(
    spec: &ModelSpec,
    c: &Candidate,
    promote: Promote,
    tx: &Sender<Reload>,
    serving: &mut Serving,
) -> bool {
    if !promotes(promote, *serving, c.val_ade) {
        tracing::info!(
            version = c.version,
            val_ade = ?c.val_ade,
            serving = serving.version,
            serving_val_ade = ?serving.val_ade,
            "infer: checkpoint not promoted (validation minADE not better than the serving model's)"
        );
        return tx
            .send(Reload::Skipped {
                version: c.version,
                val_ade: c.val_ade,
                serving: *serving,
            })
            .is_ok();
    }
    let started = std::time::Instant::now();
    match load_boxed(c, spec) {
        Ok(m) => {
            tracing::info!(
                version = c.version,
                dir = %c.dir.display(),
                load_ms = started.elapsed().as_secs_f64() * 1e3,
                "infer: checkpoint loaded, swapping it in between batches"
            );
            *serving = Serving {
                version: c.version,
                val_ade: c.val_ade,
            };
            tx.send(Reload::Ready(m)).is_ok()
        }
        Err(e) => {
            tracing::warn!(version = c.version, error = %e, "infer: checkpoint rejected; the serving model stays");
            tx.send(Reload::Failed {
                version: c.version,
                error: e,
            })
            .is_ok()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn serving(version: u64, val_ade: Option<f64>) -> Serving {
        Serving { version, val_ade }
    }

    #[test]
    fn best_val_promotes_only_what_is_no_worse() {
        let p = Promote::BestVal;
        // Known against known: no worse is enough.
        assert!(promotes(p, serving(3, Some(0.20)), Some(0.19)));
        assert!(promotes(p, serving(3, Some(0.20)), Some(0.20)));
        assert!(!promotes(p, serving(3, Some(0.20)), Some(0.21)));
        // Unknown against known: kept out; known against unknown: taken.
        assert!(!promotes(p, serving(3, Some(0.20)), None));
        assert!(promotes(p, serving(3, None), Some(0.50)));
        // Unknown against unknown: taken (as before scores existed).
        assert!(promotes(p, serving(3, None), None));
        // A score that is not finite counts as unknown.
        assert!(!promotes(p, serving(3, Some(0.20)), Some(f64::NAN)));
        assert!(promotes(p, serving(3, Some(f64::NAN)), None));
        // The baseline gives way to anything.
        assert!(promotes(p, Serving::BASELINE, None));
        assert!(promotes(p, Serving::BASELINE, Some(9.0)));
    }

    #[test]
    fn latest_promotes_everything() {
        for (s, c) in [
            (serving(3, Some(0.2)), Some(0.9)),
            (serving(3, Some(0.2)), None),
            (serving(3, None), None),
        ] {
            assert!(promotes(Promote::Latest, s, c));
        }
    }

    #[test]
    fn promote_parses_and_prints() {
        for p in [Promote::BestVal, Promote::Latest] {
            assert_eq!(p.to_string().parse::<Promote>(), Ok(p));
        }
        assert_eq!(Promote::default(), Promote::BestVal);
        assert!("newest".parse::<Promote>().is_err());
    }
}
