//! Checkpoint hot reload, off the hot path.
//!
//! A loader thread owns everything slow: it waits for the trainer's announcement on
//! `<prefix>/model` (see [`kigan_common::announce`]) or for the rescan period to pass
//! (so that checkpoints copied into the folder by hand are found too), reads the
//! folder's `latest` pointer, and when it names a version newer than the one serving,
//! loads, validates and warms it up ([`super::model::load_boxed`]). A model that passes
//! goes to the serving thread over a channel; the infer loop takes it between two
//! batches ([`Reloader::take`]), so no window is ever served half by one model and
//! half by another and none waits for a load. A checkpoint that fails is reported once
//! (the old model keeps serving) and not retried; a later version is.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::thread::JoinHandle;
use std::time::Duration;

use kigan_common::announce::ModelListener;

use super::Forecaster;
use super::model::{Candidate, LoadError, ModelSpec, candidate, is_single, load_boxed};

/// What the loader thread hands over.
pub enum Reload {
    /// A validated, warmed-up model: swap it in.
    Ready(Box<dyn Forecaster>),
    /// A checkpoint that was not taken into service.
    Failed { version: u64, error: String },
}

impl std::fmt::Debug for Reload {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Reload::Ready(m) => write!(f, "Ready({} v{})", m.name(), m.version()),
            Reload::Failed { version, error } => write!(f, "Failed(v{version}: {error})"),
        }
    }
}

/// The first model of a run, loaded synchronously before the stage announces itself
/// ready, so that a run with a trained checkpoint serves it from the first window.
/// `Ok(None)`: no checkpoint yet. An error: the candidate is broken (the caller logs it
/// and starts with the baseline; the loader will not retry that version).
pub fn initial(spec: &ModelSpec) -> Result<Option<Box<dyn Forecaster>>, (u64, LoadError)> {
    match candidate(&spec.source) {
        Ok(None) => Ok(None),
        Ok(Some(c)) => load_boxed(&c, spec).map(Some).map_err(|e| (c.version, e)),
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

impl Reloader {
    /// Starts watching `spec.source` for versions above `serving` (and above
    /// `failed`, which was already reported). `prefix`: the announcement service's
    /// prefix; without it (or when it cannot be opened) only the rescan runs.
    pub fn spawn(
        spec: ModelSpec,
        prefix: Option<String>,
        serving: u64,
        failed: Option<u64>,
        rescan: Duration,
    ) -> Reloader {
        let (tx, rx) = channel();
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let handle = std::thread::Builder::new()
            .name("kigan-infer-loader".into())
            .spawn(move || watch(spec, prefix, serving, failed, rescan, tx, flag))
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

fn watch(
    spec: ModelSpec,
    prefix: Option<String>,
    mut serving: u64,
    mut failed: Option<u64>,
    rescan: Duration,
    tx: Sender<Reload>,
    stop: Arc<AtomicBool>,
) {
    if is_single(&spec.source) {
        // One fixed checkpoint: loaded by `initial`, nothing to watch.
        return;
    }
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
    while !stop.load(Ordering::SeqCst) {
        if announced || since_scan >= rescan {
            since_scan = Duration::ZERO;
            match candidate(&spec.source) {
                Ok(Some(c)) if c.version > serving && Some(c.version) != failed => {
                    if !offer(&spec, &c, &tx, &mut serving, &mut failed) {
                        return;
                    }
                }
                Ok(_) => {}
                Err(e) => tracing::warn!(error = %e, "infer: reading the checkpoint folder failed"),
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

/// Loads `c` and hands the result over; false when the receiver is gone.
fn offer(
    spec: &ModelSpec,
    c: &Candidate,
    tx: &Sender<Reload>,
    serving: &mut u64,
    failed: &mut Option<u64>,
) -> bool {
    let started = std::time::Instant::now();
    match load_boxed(c, spec) {
        Ok(m) => {
            tracing::info!(
                version = c.version,
                dir = %c.dir.display(),
                load_ms = started.elapsed().as_secs_f64() * 1e3,
                "infer: checkpoint loaded, swapping it in between batches"
            );
            *serving = c.version;
            tx.send(Reload::Ready(m)).is_ok()
        }
        Err(e) => {
            tracing::warn!(version = c.version, error = %e, "infer: checkpoint rejected; the serving model stays");
            *failed = Some(c.version);
            tx.send(Reload::Failed {
                version: c.version,
                error: e.to_string(),
            })
            .is_ok()
        }
    }
}
