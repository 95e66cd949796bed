//! Process-wide stop requests (SIGINT / SIGTERM) and child-exit notices (SIGCHLD) as
//! file descriptors a [`WaitSet`](iceoryx2::prelude::WaitSet) can wait on.
//!
//! Why this exists: every stage blocks in an iceoryx2 `WaitSet` and must leave it at
//! once when asked to stop, and the launcher must wake when a child dies — without
//! sleep-polling. A signal handler can do almost nothing safely, so it records the
//! signal in an atomic and writes one byte into a pipe (the self-pipe trick); the
//! pipe's read end is attached to the `WaitSet` next to the iceoryx2 listeners. There is
//! no race between "check the flag" and "go to sleep": a byte written before the wait
//! keeps the descriptor readable.
//!
//! iceoryx2 installs its own capture handlers for SIGINT, SIGTERM and a dozen other
//! signals the first time it touches its signal singleton (at the latest when it zeroes
//! a shared-memory segment). [`install`] forces that to happen first and then replaces
//! the handlers, so that ours stay in place for the life of the process; it also gives
//! the job-control and user signals iceoryx2 swallowed back their default actions.
//! Nodes and waitsets are then created with `SignalHandlingMode::Disabled` so iceoryx2
//! never consumes the signal state itself.

use std::sync::Once;
use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};
use std::time::Duration;

use iceoryx2::prelude::*;

static STOP_SIGNAL: AtomicI32 = AtomicI32::new(0);
static STOP_COUNT: AtomicI32 = AtomicI32::new(0);
static STOP_PIPE_W: AtomicI32 = AtomicI32::new(-1);
static STOP_PIPE_R: AtomicI32 = AtomicI32::new(-1);
static CHILD_PIPE_W: AtomicI32 = AtomicI32::new(-1);
static CHILD_PIPE_R: AtomicI32 = AtomicI32::new(-1);
static INSTALLED: AtomicBool = AtomicBool::new(false);
static INSTALL: Once = Once::new();
static INSTALL_CHILD: Once = Once::new();

/// Why the stop handlers could not be installed.
#[derive(Debug, thiserror::Error)]
pub enum StopError {
    #[error("stop handling: cannot create the self-pipe: {0}")]
    Pipe(std::io::Error),
    #[error("stop handling: cannot install the handler for signal {signal}: {source}")]
    Sigaction { signal: i32, source: std::io::Error },
    #[error("stop handling: cannot initialise iceoryx2's signal singleton: {0}")]
    Iceoryx(String),
    #[error("stop handling: {0}")]
    NotInstalled(&'static str),
}

extern "C" fn on_stop(signal: libc::c_int) {
    STOP_SIGNAL.store(signal, Ordering::SeqCst);
    STOP_COUNT.fetch_add(1, Ordering::SeqCst);
    let fd = STOP_PIPE_W.load(Ordering::Relaxed);
    if fd >= 0 {
        let b = 1u8;
        // SAFETY: write(2) is async-signal-safe; `fd` is the non-blocking write end of a
        // pipe that is never closed, and `b` outlives the call. A full pipe (EAGAIN) is
        // fine: the read end is readable already.
        unsafe {
            libc::write(fd, (&b as *const u8).cast(), 1);
        }
    }
}

extern "C" fn on_child(_signal: libc::c_int) {
    let fd = CHILD_PIPE_W.load(Ordering::Relaxed);
    if fd >= 0 {
        let b = 1u8;
        // SAFETY: as in `on_stop`.
        unsafe {
            libc::write(fd, (&b as *const u8).cast(), 1);
        }
    }
}

fn make_pipe() -> Result<(i32, i32), StopError> {
    let mut fds = [-1i32; 2];
    // SAFETY: `fds` is a valid array of two ints for pipe2 to fill.
    let rc = unsafe { libc::pipe2(fds.as_mut_ptr(), libc::O_NONBLOCK | libc::O_CLOEXEC) };
    if rc != 0 {
        return Err(StopError::Pipe(std::io::Error::last_os_error()));
    }
    Ok((fds[0], fds[1]))
}

fn set_handler(signal: i32, handler: libc::sighandler_t) -> Result<(), StopError> {
    // SAFETY: a zeroed sigaction is a valid "no flags, empty mask" value.
    let mut act: libc::sigaction = unsafe { std::mem::zeroed() };
    act.sa_sigaction = handler;
    // No SA_RESTART: a blocking call interrupted by the signal returns EINTR, which is
    // what wakes a waiting loop that is not in a WaitSet.
    act.sa_flags = 0;
    // SAFETY: `act.sa_mask` is a valid sigset_t to initialise; `act` is fully
    // initialised and `signal` is a valid, catchable signal number.
    let rc = unsafe {
        libc::sigemptyset(&mut act.sa_mask);
        libc::sigaction(signal, &act, std::ptr::null_mut())
    };
    if rc != 0 {
        return Err(StopError::Sigaction {
            signal,
            source: std::io::Error::last_os_error(),
        });
    }
    Ok(())
}

/// Makes iceoryx2 create its process-wide signal singleton now (it installs its capture
/// handlers when it does), so that it cannot later overwrite ours.
fn settle_iceoryx2_signals() -> Result<(), StopError> {
    super::quiet_iceoryx2();
    let ws = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<ipc::Service>()
        .map_err(|e| StopError::Iceoryx(format!("{e:?}")))?;
    let _tick = ws
        .attach_interval(Duration::from_secs(3600))
        .map_err(|e| StopError::Iceoryx(format!("{e:?}")))?;
    // The first thing a wait does in this mode is to query the signal singleton.
    ws.wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, Duration::ZERO)
        .map_err(|e| StopError::Iceoryx(format!("{e:?}")))?;
    Ok(())
}

/// Installs the SIGINT/SIGTERM handlers (idempotent). Call it once at the start of a
/// stage, before its first wait.
pub fn install() -> Result<(), StopError> {
    let mut result = Ok(());
    INSTALL.call_once(|| {
        result = (|| {
            settle_iceoryx2_signals()?;
            let (r, w) = make_pipe()?;
            STOP_PIPE_R.store(r, Ordering::SeqCst);
            STOP_PIPE_W.store(w, Ordering::SeqCst);
            set_handler(libc::SIGINT, on_stop as *const () as libc::sighandler_t)?;
            set_handler(libc::SIGTERM, on_stop as *const () as libc::sighandler_t)?;
            // Give back what iceoryx2 captured but we do not handle.
            for s in [
                libc::SIGQUIT,
                libc::SIGTSTP,
                libc::SIGTTIN,
                libc::SIGTTOU,
                libc::SIGCONT,
                libc::SIGABRT,
                libc::SIGUSR1,
                libc::SIGUSR2,
                libc::SIGPROF,
                libc::SIGURG,
                libc::SIGVTALRM,
            ] {
                set_handler(s, libc::SIG_DFL)?;
            }
            INSTALLED.store(true, Ordering::SeqCst);
            Ok(())
        })();
    });
    if result.is_ok() && !INSTALLED.load(Ordering::SeqCst) {
        return Err(StopError::NotInstalled("an earlier installation failed"));
    }
    result
}

/// Also turns SIGCHLD into a readable [`child_waker`] (for the launcher).
pub fn install_child_notices() -> Result<(), StopError> {
    install()?;
    let mut result = Ok(());
    INSTALL_CHILD.call_once(|| {
        result = (|| {
            let (r, w) = make_pipe()?;
            CHILD_PIPE_R.store(r, Ordering::SeqCst);
            CHILD_PIPE_W.store(w, Ordering::SeqCst);
            set_handler(libc::SIGCHLD, on_child as *const () as libc::sighandler_t)
        })();
    });
    result
}

/// The signal that asked this process to stop, if one did.
pub fn requested() -> Option<i32> {
    match STOP_SIGNAL.load(Ordering::SeqCst) {
        0 => None,
        s => Some(s),
    }
}

/// How many stop signals arrived (the launcher escalates on the second).
pub fn count() -> i32 {
    STOP_COUNT.load(Ordering::SeqCst)
}

/// Records a stop request from inside the process (as if a signal had arrived).
pub fn request(signal: i32) {
    on_stop(signal);
}

/// A `WaitSet` attachment that becomes readable once a stop was requested and stays
/// readable (the byte is never drained), so every later wait returns at once.
#[derive(Debug)]
pub struct Waker {
    fd: FileDescriptor,
}

impl FileDescriptorBased for Waker {
    fn file_descriptor(&self) -> &FileDescriptor {
        &self.fd
    }
}

impl SynchronousMultiplexing for Waker {}

fn waker_for(fd: i32, what: &'static str) -> Result<Waker, StopError> {
    let fd = FileDescriptor::non_owning_new(fd).ok_or(StopError::NotInstalled(what))?;
    Ok(Waker { fd })
}

/// The stop waker ([`install`] first).
pub fn waker() -> Result<Waker, StopError> {
    waker_for(
        STOP_PIPE_R.load(Ordering::SeqCst),
        "call stop::install() before stop::waker()",
    )
}

/// The child-exit waker ([`install_child_notices`] first); drain it with
/// [`drain_child_notices`] after each wake-up.
pub fn child_waker() -> Result<Waker, StopError> {
    waker_for(
        CHILD_PIPE_R.load(Ordering::SeqCst),
        "call stop::install_child_notices() before stop::child_waker()",
    )
}

fn drain(fd: i32) {
    if fd < 0 {
        return;
    }
    let mut buf = [0u8; 64];
    loop {
        // SAFETY: `buf` is a valid writable buffer of the given length and `fd` is the
        // non-blocking read end of our pipe.
        let n = unsafe { libc::read(fd, buf.as_mut_ptr().cast(), buf.len()) };
        if n <= 0 {
            break;
        }
    }
}

/// Empties the child-exit pipe.
pub fn drain_child_notices() {
    drain(CHILD_PIPE_R.load(Ordering::SeqCst));
}

/// Empties the stop pipe (the launcher does, after acting on a stop; the request itself
/// stays recorded in [`requested`]).
pub fn drain_stop_notices() {
    drain(STOP_PIPE_R.load(Ordering::SeqCst));
}
