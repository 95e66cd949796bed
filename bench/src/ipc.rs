//! `kigan-bench ipc`: one-hop publisher → subscriber latency and throughput between two OS
//! processes, for the pipeline's payloads over
//!
//! * `iceoryx2-zero-copy`: `loan_uninit` → write in place → `send`; the subscriber reads the
//!   sample in place. Woken `busy` (the subscriber spins on `receive()`) or `event` (the
//!   publisher notifies an iceoryx2 event service after `send`; the subscriber blocks in a
//!   `WaitSet`).
//! * `iceoryx2-copy`: the publisher builds the payload in a local box and `send_copy`s it
//!   (raw bytes: `loan_slice_uninit(..).write_from_slice(..)`); the subscriber copies the
//!   sample out into a fresh local box before using it. Busy-polled.
//! * `unix-socket`: a `std::os::unix::net::UnixStream`; the publisher encodes the header and
//!   the valid entries field by field, little endian, behind a `u32` length prefix; the
//!   subscriber reads the message and decodes it into a freshly allocated struct (see
//!   [`payload`]). The reader blocks in `read` (the kernel wakes it): reported as `event`;
//!   the `socket-busy` variant makes both ends non-blocking and spin, for a like-for-like
//!   comparison with busy-polled iceoryx2.
//!
//! plus the reference row: iceoryx2's minimal case, a `u64` payload, zero-copy, busy-polled.
//!
//! # How latency is measured
//!
//! One way, on the shared wall clock ([`kigan_wire::msg::now_ns`], `CLOCK_REALTIME`, one
//! clock for every process of the box), closed loop: the publisher sends message `n`, the
//! subscriber takes it, runs the consumer's checks ([`payload::Payload::check`]) and stamps
//! `t1`; it returns `t1 − t0` in a small ack (an iceoryx2 `Ack` service, or the socket's
//! reverse direction), and the publisher sends `n + 1` only after that ack. `t0` is the
//! stamp inside the payload, taken once the producer's own data is written, right before
//! the transport work: zero-copy, right before `send()`, back-dated by the duration of the
//! `loan_uninit` that preceded the in-place writing (so the loan counts, as it does inside
//! `send_copy`, and the writing does not; the loan is also reported as `loan_p50_ns`); copy:
//! before `send_copy` (which loans and copies); socket: before encoding. The producer's
//! writing of the payload is the same work for every transport (into the loaned sample, or
//! into the local box), is not part of the hop, and is reported separately as
//! `fill_p50_ns`. `t1` comes after the consumer has a checked payload: in place
//! (zero-copy), in its fresh box (copy), decoded (socket). Every latency contains the cost
//! of one `now_ns()` call (`clock_read_ns`), zero-copy latencies two (one inside the timed
//! loan): conservative against zero-copy. Zero-copy rows also report the latency without
//! the loan (`p50_excl_loan_ns`: `send()` → checked in place, per message), since a
//! producer that writes in place loans before its data exists, off the data's path.
//!
//! Throughput is a second, open-loop phase of the same number of messages: the publisher
//! produces (fills) and sends back to back, the subscriber receives and checks every one
//! (iceoryx2 with `RetryUntilDelivered` backpressure and no overflow, the socket with its
//! kernel buffer), and acks the count at the end; messages/s = count / (time from the first
//! send to that ack).

mod iox;
mod payload;
mod report;
mod sock;

use std::io::Read;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail, ensure};
use bytemuck::{Pod, Zeroable};
use clap::{Args, ValueEnum};
use hdrhistogram::Histogram;
use iceoryx2::prelude::ZeroCopySend;
use serde::{Deserialize, Serialize};

use kigan_wire::msg::{Frame, Prediction, Window};

/// How long one message (or ack) may take before the run is declared stuck.
const MESSAGE_TIMEOUT: Duration = Duration::from_secs(20);
/// How often a waiting side checks that its counterpart is still alive.
const LIVENESS_PERIOD: Duration = Duration::from_millis(50);

/// Arguments of `kigan-bench ipc`.
#[derive(Debug, Args)]
pub struct IpcArgs {
    /// Which payload type(s) to move; `all` = frame, window, prediction and the raw byte
    /// sizes of `--payload-bytes`. The u64 reference row is always measured.
    #[arg(long, value_enum, default_value_t = PayloadSel::All)]
    payload: PayloadSel,
    /// Raw byte payload size(s) in bytes (comma separated, ≥ 16), moved as an iceoryx2
    /// `[u8]` slice service / a length-prefixed socket message. Measured with `--payload
    /// all|bytes` (default 65536), or whenever given.
    #[arg(long, value_delimiter = ',')]
    payload_bytes: Option<Vec<usize>>,
    /// Timed messages per row, for the latency phase and again for the throughput phase
    /// [default: 20,000 up to 16 KiB, 5,000 up to 128 KiB, 2,000 above].
    #[arg(long)]
    iterations: Option<usize>,
    /// Untimed warm-up messages per row [default: iterations / 10, at most 1,000].
    #[arg(long)]
    warmup: Option<usize>,
    /// Only these transports (comma separated) [default: all but socket-busy].
    #[arg(long, value_enum, value_delimiter = ',')]
    transport: Option<Vec<Variant>>,
    /// Print the JSON report to stdout (instead of the table).
    #[arg(long)]
    json: bool,
    /// Where to write ipc.md and ipc.json [default: bench/results].
    #[arg(long)]
    out: Option<PathBuf>,
    /// Internal: run as the subscriber peer of a parent run (JSON spec).
    #[arg(long, hide = true)]
    peer: Option<String>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum PayloadSel {
    Frame,
    Window,
    Prediction,
    Bytes,
    All,
}

/// The transport × wake combinations of a row.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Variant {
    /// iceoryx2 zero-copy, busy-polled.
    ZeroCopyBusy,
    /// iceoryx2 zero-copy, event-woken (WaitSet).
    ZeroCopyEvent,
    /// iceoryx2 with a copy on each side, busy-polled.
    CopyBusy,
    /// Unix domain socket with field-wise (de)serialisation, blocking reads.
    Socket,
    /// The same socket, non-blocking, both ends spinning on EAGAIN (not in the default set).
    SocketBusy,
}

impl Variant {
    fn split(self) -> (Transport, Wake) {
        match self {
            Variant::ZeroCopyBusy => (Transport::Iceoryx2ZeroCopy, Wake::Busy),
            Variant::ZeroCopyEvent => (Transport::Iceoryx2ZeroCopy, Wake::Event),
            Variant::CopyBusy => (Transport::Iceoryx2Copy, Wake::Busy),
            Variant::Socket => (Transport::UnixSocket, Wake::Event),
            Variant::SocketBusy => (Transport::UnixSocket, Wake::Busy),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Transport {
    Iceoryx2ZeroCopy,
    Iceoryx2Copy,
    UnixSocket,
}

impl Transport {
    pub fn name(self) -> &'static str {
        match self {
            Transport::Iceoryx2ZeroCopy => "iceoryx2-zero-copy",
            Transport::Iceoryx2Copy => "iceoryx2-copy",
            Transport::UnixSocket => "unix-socket",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Wake {
    Busy,
    Event,
}

impl Wake {
    pub fn name(self) -> &'static str {
        match self {
            Wake::Busy => "busy",
            Wake::Event => "event",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PayloadKind {
    U64,
    Frame,
    Window,
    Prediction,
    Bytes,
}

impl PayloadKind {
    pub fn name(self) -> &'static str {
        match self {
            PayloadKind::U64 => "u64",
            PayloadKind::Frame => "frame",
            PayloadKind::Window => "window",
            PayloadKind::Prediction => "prediction",
            PayloadKind::Bytes => "bytes",
        }
    }
}

/// One row of the benchmark.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Case {
    pub transport: Transport,
    pub wake: Wake,
    pub payload: PayloadKind,
    pub payload_bytes: usize,
    pub warmup: usize,
    pub iterations: usize,
}

impl Case {
    fn label(&self) -> String {
        format!(
            "{} {} {} ({} B)",
            self.transport.name(),
            self.wake.name(),
            self.payload.name(),
            self.payload_bytes
        )
    }
}

/// What the parent hands its peer process.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PeerSpec {
    pub case: Case,
    /// iceoryx2 service name prefix, or socket path.
    pub endpoint: String,
}

/// The peer's reply: readiness, one latency per message, the final count.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Pod, Zeroable, ZeroCopySend)]
#[type_name("kigan-bench::ipc::Ack")]
pub struct Ack {
    pub kind: u64,
    pub seq: u64,
    pub value: u64,
}

impl Ack {
    pub const READY: u64 = 1;
    pub const LATENCY: u64 = 2;
    pub const DONE: u64 = 3;
    pub const WIRE: usize = 24;

    pub fn to_bytes(self) -> [u8; Self::WIRE] {
        let mut b = [0; Self::WIRE];
        b[..8].copy_from_slice(&self.kind.to_le_bytes());
        b[8..16].copy_from_slice(&self.seq.to_le_bytes());
        b[16..].copy_from_slice(&self.value.to_le_bytes());
        b
    }

    pub fn from_bytes(b: &[u8; Self::WIRE]) -> Ack {
        let u = |r: std::ops::Range<usize>| u64::from_le_bytes(b[r].try_into().expect("8 bytes"));
        Ack {
            kind: u(0..8),
            seq: u(8..16),
            value: u(16..24),
        }
    }
}

/// Producer-side timings of one message (latency phase only).
#[derive(Debug, Clone, Copy, Default)]
pub struct SendTimes {
    /// The producer writing the payload.
    pub fill_ns: u64,
    /// Zero-copy only: `loan_uninit` / `loan_slice_uninit`.
    pub loan_ns: Option<u64>,
}

/// What a parent-side transport does: produce and send message `seq`, take the next ack.
pub trait ParentLink {
    /// Fills and sends message `seq`. With `timed`, also measures the producer's own work
    /// (extra clock reads, so only in the latency phase).
    fn send(&mut self, seq: u64, peer: &mut Peer, timed: bool) -> Result<SendTimes>;
    fn ack(&mut self, peer: &mut Peer) -> Result<Ack>;
    /// Bytes per message on the wire, where that differs from the payload size.
    fn wire_bytes(&self) -> Option<usize> {
        None
    }
}

/// What a peer-side transport does: take message `seq`, check it, ack.
pub trait PeerLink {
    /// Receives and checks message `seq`; returns (its send stamp, `now_ns` after the check).
    fn recv(&mut self, seq: u64) -> Result<(u64, u64)>;
    fn ack(&mut self, ack: Ack) -> Result<()>;
}

/// A counterpart whose death ends the wait.
pub trait Alive {
    fn check_alive(&mut self) -> Result<()>;
}

/// Waiting discipline shared by every receive loop: spin (or block with a timeout), check
/// the counterpart every [`LIVENESS_PERIOD`], give up after [`MESSAGE_TIMEOUT`].
pub struct Patience {
    start: Instant,
    last_check: Instant,
    spins: u32,
}

impl Patience {
    pub fn new() -> Self {
        let now = Instant::now();
        Patience {
            start: now,
            last_check: now,
            spins: 0,
        }
    }

    /// Called after each empty poll. `blocked`: the caller already blocked for a while.
    pub fn idle(
        &mut self,
        alive: &mut dyn Alive,
        what: &dyn Fn() -> String,
        blocked: bool,
    ) -> Result<()> {
        if !blocked {
            self.spins = self.spins.wrapping_add(1);
            if !self.spins.is_multiple_of(1024) {
                std::hint::spin_loop();
                return Ok(());
            }
        }
        let now = Instant::now();
        if now - self.last_check >= LIVENESS_PERIOD {
            self.last_check = now;
            alive.check_alive()?;
            if now - self.start > MESSAGE_TIMEOUT {
                bail!(
                    "timed out after {:?} waiting on {}",
                    MESSAGE_TIMEOUT,
                    what()
                );
            }
        }
        Ok(())
    }
}

/// The peer process, seen from the parent. Killed (and reaped) on drop unless it finished.
pub struct Peer {
    child: Child,
    stderr: Option<JoinHandle<String>>,
    what: String,
    exited: bool,
}

impl Peer {
    pub fn spawn(spec: &PeerSpec, what: String) -> Result<Peer> {
        let exe = std::env::current_exe().context("cannot locate the kigan-bench executable")?;
        let mut child = Command::new(&exe)
            .arg("ipc")
            .arg("--peer")
            .arg(serde_json::to_string(spec)?)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| {
                format!("cannot start the peer process {} for {what}", exe.display())
            })?;
        let mut err = child.stderr.take().expect("piped stderr");
        let stderr = std::thread::spawn(move || {
            let mut s = String::new();
            let _ = err.read_to_string(&mut s);
            s
        });
        Ok(Peer {
            child,
            stderr: Some(stderr),
            what,
            exited: false,
        })
    }

    fn stderr_tail(&mut self) -> String {
        let text = self
            .stderr
            .take()
            .and_then(|h| h.join().ok())
            .unwrap_or_default();
        let text = text.trim();
        if text.is_empty() {
            String::new()
        } else {
            let tail: String = text
                .chars()
                .rev()
                .take(2000)
                .collect::<Vec<_>>()
                .into_iter()
                .rev()
                .collect();
            format!("; peer stderr: {tail}")
        }
    }

    /// Waits for a clean exit after the last ack.
    pub fn finish(mut self) -> Result<()> {
        let start = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait()? {
                self.exited = true;
                if !status.success() {
                    let tail = self.stderr_tail();
                    bail!(
                        "the peer process for {} failed with {status}{tail}",
                        self.what
                    );
                }
                let _ = self.stderr.take().map(|h| h.join());
                return Ok(());
            }
            if start.elapsed() > Duration::from_secs(10) {
                bail!(
                    "the peer process for {} did not exit after its last ack",
                    self.what
                );
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }
}

impl Alive for Peer {
    fn check_alive(&mut self) -> Result<()> {
        if let Some(status) = self.child.try_wait()? {
            self.exited = true;
            let tail = self.stderr_tail();
            bail!(
                "the peer process (pid {}) for {} died ({status}){tail}",
                self.child.id(),
                self.what
            );
        }
        Ok(())
    }
}

impl Drop for Peer {
    fn drop(&mut self) {
        if !self.exited {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// The parent process, seen from the peer: it is gone once we are re-parented.
pub struct ParentWatch {
    ppid: u32,
}

impl ParentWatch {
    pub fn new() -> Self {
        ParentWatch {
            ppid: std::os::unix::process::parent_id(),
        }
    }
}

impl Alive for ParentWatch {
    fn check_alive(&mut self) -> Result<()> {
        ensure!(
            std::os::unix::process::parent_id() == self.ppid,
            "the benchmark parent process (pid {}) is gone",
            self.ppid
        );
        Ok(())
    }
}

/// Raw measurements of one row.
pub struct Measured {
    pub latency: Histogram<u64>,
    pub fill: Histogram<u64>,
    pub loan: Option<Histogram<u64>>,
    /// Zero-copy only: the latency without the loan (`send()` → checked in place), per
    /// message `latency − loan`.
    pub latency_excl_loan: Option<Histogram<u64>>,
    pub throughput_ns: u64,
    pub throughput_msgs: u64,
    pub wire_bytes: Option<usize>,
    pub negative_latencies: u64,
}

fn histogram() -> Histogram<u64> {
    // 1 ns .. 1 h at 3 significant figures; values outside are clamped.
    Histogram::new_with_bounds(1, 3_600_000_000_000, 3).expect("valid histogram bounds")
}

/// The parent's side of one row, on any transport.
pub fn drive(link: &mut dyn ParentLink, peer: &mut Peer, case: &Case) -> Result<Measured> {
    let ready = link
        .ack(peer)
        .context("waiting for the peer to get ready")?;
    ensure!(
        ready.kind == Ack::READY,
        "expected the peer's ready ack, got {ready:?}"
    );

    let mut latency = histogram();
    let mut fill = histogram();
    let mut loan: Option<Histogram<u64>> = None;
    let mut excl_loan: Option<Histogram<u64>> = None;
    let mut negative = 0;
    let closed = (case.warmup + case.iterations) as u64;
    for seq in 0..closed {
        let times = link
            .send(seq, peer, true)
            .with_context(|| format!("sending message #{seq}"))?;
        let ack = link
            .ack(peer)
            .with_context(|| format!("waiting for the ack of message #{seq}"))?;
        ensure!(
            ack.kind == Ack::LATENCY && ack.seq == seq,
            "expected the latency ack of message #{seq}, got {ack:?}"
        );
        if seq >= case.warmup as u64 {
            if ack.value > i64::MAX as u64 {
                // t1 < t0: the wall clock stepped; not a latency. Counted and reported.
                negative += 1;
            } else {
                latency.saturating_record(ack.value.max(1));
                if let Some(l) = times.loan_ns {
                    excl_loan
                        .get_or_insert_with(histogram)
                        .saturating_record(ack.value.saturating_sub(l).max(1));
                }
            }
            fill.saturating_record(times.fill_ns.max(1));
            if let Some(l) = times.loan_ns {
                loan.get_or_insert_with(histogram)
                    .saturating_record(l.max(1));
            }
        }
    }

    let n = case.iterations as u64;
    let t0 = Instant::now();
    for seq in closed..closed + n {
        link.send(seq, peer, false)
            .with_context(|| format!("streaming message #{seq}"))?;
    }
    let done = link
        .ack(peer)
        .context("waiting for the peer's final count")?;
    let elapsed = t0.elapsed();
    ensure!(
        done.kind == Ack::DONE && done.value == n,
        "expected the peer to count {n} streamed messages, got {done:?}"
    );
    Ok(Measured {
        latency,
        fill,
        loan,
        latency_excl_loan: excl_loan,
        throughput_ns: elapsed.as_nanos() as u64,
        throughput_msgs: n,
        wire_bytes: link.wire_bytes(),
        negative_latencies: negative,
    })
}

/// The peer's side of one row, on any transport.
pub fn peer_drive(link: &mut dyn PeerLink, case: &Case) -> Result<()> {
    link.ack(Ack {
        kind: Ack::READY,
        seq: 0,
        value: 0,
    })?;
    let closed = (case.warmup + case.iterations) as u64;
    for seq in 0..closed {
        let (stamp, t1) = link
            .recv(seq)
            .with_context(|| format!("receiving message #{seq}"))?;
        // A negative difference (clock stepped) is sent as a huge value and counted.
        let ack = Ack {
            kind: Ack::LATENCY,
            seq,
            value: t1.wrapping_sub(stamp),
        };
        link.ack(ack)
            .with_context(|| format!("acking message #{seq}"))?;
    }
    let n = case.iterations as u64;
    for seq in closed..closed + n {
        link.recv(seq)
            .with_context(|| format!("receiving streamed message #{seq}"))?;
    }
    link.ack(Ack {
        kind: Ack::DONE,
        seq: closed + n,
        value: n,
    })?;
    Ok(())
}

fn default_iterations(bytes: usize) -> usize {
    match bytes {
        0..=16_384 => 20_000,
        16_385..=131_072 => 5_000,
        _ => 2_000,
    }
}

fn build_cases(args: &IpcArgs) -> Result<Vec<Case>> {
    let mut payloads: Vec<(PayloadKind, usize)> = Vec::new();
    let sel = args.payload;
    if matches!(sel, PayloadSel::Frame | PayloadSel::All) {
        payloads.push((PayloadKind::Frame, size_of::<Frame>()));
    }
    if matches!(sel, PayloadSel::Window | PayloadSel::All) {
        payloads.push((PayloadKind::Window, size_of::<Window>()));
    }
    if matches!(sel, PayloadSel::Prediction | PayloadSel::All) {
        payloads.push((PayloadKind::Prediction, size_of::<Prediction>()));
    }
    let raw = match (&args.payload_bytes, sel) {
        (Some(sizes), _) => sizes.clone(),
        (None, PayloadSel::Bytes | PayloadSel::All) => vec![65_536],
        (None, _) => vec![],
    };
    for b in raw {
        ensure!(
            b >= payload::MIN_RAW_BYTES,
            "--payload-bytes {b}: a raw payload carries a stamp and a sequence number, at least {} bytes",
            payload::MIN_RAW_BYTES
        );
        payloads.push((PayloadKind::Bytes, b));
    }
    let variants = args.transport.clone().unwrap_or_else(|| {
        vec![
            Variant::ZeroCopyBusy,
            Variant::ZeroCopyEvent,
            Variant::CopyBusy,
            Variant::Socket,
        ]
    });
    let make = |transport, wake, payload, payload_bytes| {
        let iterations = args
            .iterations
            .unwrap_or_else(|| default_iterations(payload_bytes))
            .max(1);
        let warmup = args.warmup.unwrap_or((iterations / 10).min(1_000));
        Case {
            transport,
            wake,
            payload,
            payload_bytes,
            warmup,
            iterations,
        }
    };
    let mut cases = vec![make(
        Transport::Iceoryx2ZeroCopy,
        Wake::Busy,
        PayloadKind::U64,
        8,
    )];
    for (kind, bytes) in payloads {
        for v in &variants {
            let (t, w) = v.split();
            cases.push(make(t, w, kind, bytes));
        }
    }
    Ok(cases)
}

fn run_case(case: &Case, index: usize) -> Result<Measured> {
    let pid = std::process::id();
    match case.transport {
        Transport::Iceoryx2ZeroCopy | Transport::Iceoryx2Copy => {
            let prefix = format!("kigan-bench/ipc/{pid}/{index}");
            match case.payload {
                PayloadKind::U64 => iox::parent_typed::<u64>(case, &prefix),
                PayloadKind::Frame => iox::parent_typed::<Frame>(case, &prefix),
                PayloadKind::Window => iox::parent_typed::<Window>(case, &prefix),
                PayloadKind::Prediction => iox::parent_typed::<Prediction>(case, &prefix),
                PayloadKind::Bytes => iox::parent_bytes(case, &prefix),
            }
        }
        Transport::UnixSocket => {
            let path = std::env::temp_dir().join(format!("kigan-bench-ipc-{pid}-{index}.sock"));
            let path = path
                .to_str()
                .context("temporary directory path is not UTF-8")?
                .to_owned();
            match case.payload {
                PayloadKind::U64 => sock::parent_typed::<u64>(case, &path),
                PayloadKind::Frame => sock::parent_typed::<Frame>(case, &path),
                PayloadKind::Window => sock::parent_typed::<Window>(case, &path),
                PayloadKind::Prediction => sock::parent_typed::<Prediction>(case, &path),
                PayloadKind::Bytes => sock::parent_bytes(case, &path),
            }
        }
    }
}

fn run_peer(spec: &str) -> Result<()> {
    let spec: PeerSpec = serde_json::from_str(spec).context("malformed --peer spec")?;
    let case = &spec.case;
    let e = spec.endpoint.as_str();
    match case.transport {
        Transport::Iceoryx2ZeroCopy | Transport::Iceoryx2Copy => match case.payload {
            PayloadKind::U64 => iox::peer_typed::<u64>(case, e),
            PayloadKind::Frame => iox::peer_typed::<Frame>(case, e),
            PayloadKind::Window => iox::peer_typed::<Window>(case, e),
            PayloadKind::Prediction => iox::peer_typed::<Prediction>(case, e),
            PayloadKind::Bytes => iox::peer_bytes(case, e),
        },
        Transport::UnixSocket => match case.payload {
            PayloadKind::U64 => sock::peer_typed::<u64>(case, e),
            PayloadKind::Frame => sock::peer_typed::<Frame>(case, e),
            PayloadKind::Window => sock::peer_typed::<Window>(case, e),
            PayloadKind::Prediction => sock::peer_typed::<Prediction>(case, e),
            PayloadKind::Bytes => sock::peer_bytes(case, e),
        },
    }
}

/// Entry point of `kigan-bench ipc`.
pub fn run(args: &IpcArgs) -> Result<()> {
    iox::quiet_logs();
    if let Some(spec) = &args.peer {
        return run_peer(spec);
    }
    let cases = build_cases(args)?;
    let machine_before = report::Machine::probe();
    let started = Instant::now();
    let mut rows = Vec::with_capacity(cases.len());
    for (i, case) in cases.iter().enumerate() {
        if !args.json {
            eprintln!("[{}/{}] {} …", i + 1, cases.len(), case.label());
        }
        let t = Instant::now();
        let m = run_case(case, i).with_context(|| format!("row {}: {}", i + 1, case.label()))?;
        rows.push(report::Row::new(case, &m, t.elapsed()));
    }
    let machine = machine_before.finish();
    let rep = report::Report::new(machine, rows, started.elapsed());
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("results"));
    rep.write(&out)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&rep)?);
    } else {
        println!("{}", rep.markdown());
        eprintln!(
            "wrote {} and {}",
            out.join("ipc.md").display(),
            out.join("ipc.json").display()
        );
    }
    Ok(())
}
