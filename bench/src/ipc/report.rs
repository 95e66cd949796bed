//! Machine description, per-row statistics, the target check, and the JSON / markdown
//! output of `kigan-bench ipc`.

use std::fmt::Write as _;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

use anyhow::{Context, Result};
use kigan_bench::machine::{self, read_trim};
use kigan_wire::msg::now_ns;
use serde::Serialize;

use super::{Case, Measured, PayloadKind, Transport, Wake};

/// Raw payload size at which the targets are stated.
const TARGET_BYTES: usize = 65_536;

#[derive(Debug, Clone, Serialize)]
pub struct Machine {
    pub nproc: usize,
    pub cpu_model: String,
    pub kernel: String,
    pub clocksource: String,
    /// Cost of one `now_ns()` call (mean of 200,000), included once in every latency.
    pub clock_read_ns: f64,
    pub loadavg_start: String,
    pub loadavg_end: String,
}

impl Machine {
    pub fn probe() -> Machine {
        let n = 200_000;
        let t = std::time::Instant::now();
        let mut acc = 0u64;
        for _ in 0..n {
            acc = acc.wrapping_add(now_ns());
        }
        std::hint::black_box(acc);
        let clock_read_ns = t.elapsed().as_nanos() as f64 / n as f64;
        Machine {
            nproc: machine::cores(),
            cpu_model: machine::cpu_model(),
            kernel: read_trim("/proc/sys/kernel/osrelease"),
            clocksource: read_trim(
                "/sys/devices/system/clocksource/clocksource0/current_clocksource",
            ),
            clock_read_ns,
            loadavg_start: read_trim("/proc/loadavg"),
            loadavg_end: String::new(),
        }
    }

    pub fn finish(mut self) -> Machine {
        self.loadavg_end = read_trim("/proc/loadavg");
        self
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub transport: &'static str,
    pub wake: &'static str,
    pub payload: &'static str,
    pub payload_bytes: usize,
    /// Bytes per message on the socket (length prefix + encoding); null for iceoryx2.
    pub wire_bytes: Option<usize>,
    pub reference: bool,
    pub warmup: usize,
    pub iterations: usize,
    pub p50_ns: u64,
    pub p99_ns: u64,
    pub p999_ns: u64,
    pub max_ns: u64,
    pub min_ns: u64,
    pub mean_ns: f64,
    /// The producer writing the payload (into the loaned sample or the local box); not
    /// part of the latency above.
    pub fill_p50_ns: u64,
    /// Zero-copy only: the `loan_uninit` before the producer writes in place (measured with
    /// a pair of clock reads, so it includes one `now_ns()` call); included in the latency.
    pub loan_p50_ns: Option<u64>,
    /// Zero-copy only: latency without the loan (`send()` → checked in place).
    pub p50_excl_loan_ns: Option<u64>,
    pub p99_excl_loan_ns: Option<u64>,
    /// Latency samples dropped because the wall clock stepped backwards (t1 < t0).
    pub clock_steps: u64,
    pub throughput_messages: u64,
    pub msgs_per_s: f64,
    pub gb_per_s: f64,
    /// Wall time of the row (peer start to peer exit).
    pub row_seconds: f64,
}

impl Row {
    pub fn new(case: &Case, m: &Measured, took: Duration) -> Row {
        let h = &m.latency;
        let secs = m.throughput_ns as f64 / 1e9;
        let msgs_per_s = if secs > 0.0 {
            m.throughput_msgs as f64 / secs
        } else {
            0.0
        };
        Row {
            transport: case.transport.name(),
            wake: case.wake.name(),
            payload: case.payload.name(),
            payload_bytes: case.payload_bytes,
            wire_bytes: m.wire_bytes,
            reference: case.payload == PayloadKind::U64,
            warmup: case.warmup,
            iterations: case.iterations,
            p50_ns: h.value_at_quantile(0.50),
            p99_ns: h.value_at_quantile(0.99),
            p999_ns: h.value_at_quantile(0.999),
            max_ns: h.max(),
            min_ns: h.min(),
            mean_ns: h.mean(),
            fill_p50_ns: m.fill.value_at_quantile(0.50),
            loan_p50_ns: m.loan.as_ref().map(|h| h.value_at_quantile(0.50)),
            p50_excl_loan_ns: m
                .latency_excl_loan
                .as_ref()
                .map(|h| h.value_at_quantile(0.50)),
            p99_excl_loan_ns: m
                .latency_excl_loan
                .as_ref()
                .map(|h| h.value_at_quantile(0.99)),
            clock_steps: m.negative_latencies,
            throughput_messages: m.throughput_msgs,
            msgs_per_s,
            gb_per_s: msgs_per_s * case.payload_bytes as f64 / 1e9,
            row_seconds: took.as_secs_f64(),
        }
    }

    fn is(&self, t: Transport, w: Wake, p: PayloadKind, bytes: usize) -> bool {
        self.transport == t.name()
            && self.wake == w.name()
            && self.payload == p.name()
            && self.payload_bytes == bytes
    }
}

/// The two stated targets, evaluated at [`TARGET_BYTES`] on p50 (p99 shown alongside).
#[derive(Debug, Clone, Serialize)]
pub struct Targets {
    pub payload_bytes: usize,
    pub reference_p50_ns: Option<u64>,
    pub reference_p99_ns: Option<u64>,
    pub zero_copy_busy_p50_ns: Option<u64>,
    pub zero_copy_busy_p99_ns: Option<u64>,
    pub zero_copy_event_p50_ns: Option<u64>,
    pub socket_p50_ns: Option<u64>,
    pub socket_p99_ns: Option<u64>,
    /// zero-copy busy p50 / reference p50; target ≤ 2.
    pub hop_vs_reference: Option<f64>,
    pub hop_vs_reference_p99: Option<f64>,
    pub within_2x_of_reference: Option<bool>,
    /// socket p50 / zero-copy busy p50; target ≥ 10.
    pub socket_vs_hop: Option<f64>,
    pub socket_vs_hop_p99: Option<f64>,
    pub at_least_10x_better_than_socket: Option<bool>,
    /// socket p50 / zero-copy event-woken p50 (like for like: both block in the kernel).
    pub socket_vs_event_hop: Option<f64>,
    pub socket_busy_p50_ns: Option<u64>,
    /// busy socket p50 / zero-copy busy p50 (like for like: both spin).
    pub socket_busy_vs_hop: Option<f64>,
    /// messages/s zero-copy busy / socket at 64 KiB (informative).
    pub throughput_vs_socket: Option<f64>,
    /// The same two ratios with the zero-copy loan excluded on both zero-copy rows.
    pub reference_p50_excl_loan_ns: Option<u64>,
    pub zero_copy_busy_p50_excl_loan_ns: Option<u64>,
    pub hop_vs_reference_excl_loan: Option<f64>,
    pub socket_vs_hop_excl_loan: Option<f64>,
}

impl Targets {
    fn evaluate(rows: &[Row]) -> Targets {
        let find = |t, w, p, b| rows.iter().find(|r| r.is(t, w, p, b));
        let reference = find(Transport::Iceoryx2ZeroCopy, Wake::Busy, PayloadKind::U64, 8);
        let zc = find(
            Transport::Iceoryx2ZeroCopy,
            Wake::Busy,
            PayloadKind::Bytes,
            TARGET_BYTES,
        );
        let zce = find(
            Transport::Iceoryx2ZeroCopy,
            Wake::Event,
            PayloadKind::Bytes,
            TARGET_BYTES,
        );
        let so = find(
            Transport::UnixSocket,
            Wake::Event,
            PayloadKind::Bytes,
            TARGET_BYTES,
        );
        let sob = find(
            Transport::UnixSocket,
            Wake::Busy,
            PayloadKind::Bytes,
            TARGET_BYTES,
        );
        let ratio = |a: Option<u64>, b: Option<u64>| match (a, b) {
            (Some(a), Some(b)) if b > 0 => Some(a as f64 / b as f64),
            _ => None,
        };
        let hop = ratio(zc.map(|r| r.p50_ns), reference.map(|r| r.p50_ns));
        let sock = ratio(so.map(|r| r.p50_ns), zc.map(|r| r.p50_ns));
        Targets {
            payload_bytes: TARGET_BYTES,
            reference_p50_ns: reference.map(|r| r.p50_ns),
            reference_p99_ns: reference.map(|r| r.p99_ns),
            zero_copy_busy_p50_ns: zc.map(|r| r.p50_ns),
            zero_copy_busy_p99_ns: zc.map(|r| r.p99_ns),
            zero_copy_event_p50_ns: zce.map(|r| r.p50_ns),
            socket_p50_ns: so.map(|r| r.p50_ns),
            socket_p99_ns: so.map(|r| r.p99_ns),
            hop_vs_reference: hop,
            hop_vs_reference_p99: ratio(zc.map(|r| r.p99_ns), reference.map(|r| r.p99_ns)),
            within_2x_of_reference: hop.map(|r| r <= 2.0),
            socket_vs_hop: sock,
            socket_vs_hop_p99: ratio(so.map(|r| r.p99_ns), zc.map(|r| r.p99_ns)),
            at_least_10x_better_than_socket: sock.map(|r| r >= 10.0),
            socket_vs_event_hop: ratio(so.map(|r| r.p50_ns), zce.map(|r| r.p50_ns)),
            socket_busy_p50_ns: sob.map(|r| r.p50_ns),
            socket_busy_vs_hop: ratio(sob.map(|r| r.p50_ns), zc.map(|r| r.p50_ns)),
            throughput_vs_socket: match (zc, so) {
                (Some(z), Some(s)) if s.msgs_per_s > 0.0 => Some(z.msgs_per_s / s.msgs_per_s),
                _ => None,
            },
            reference_p50_excl_loan_ns: reference.and_then(|r| r.p50_excl_loan_ns),
            zero_copy_busy_p50_excl_loan_ns: zc.and_then(|r| r.p50_excl_loan_ns),
            hop_vs_reference_excl_loan: ratio(
                zc.and_then(|r| r.p50_excl_loan_ns),
                reference.and_then(|r| r.p50_excl_loan_ns),
            ),
            socket_vs_hop_excl_loan: ratio(
                so.map(|r| r.p50_ns),
                zc.and_then(|r| r.p50_excl_loan_ns),
            ),
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Method {
    pub latency: &'static str,
    pub throughput: &'static str,
    pub payload_fill: &'static str,
    pub socket_encoding: &'static str,
    pub iceoryx2_qos: &'static str,
}

const METHOD: Method = Method {
    latency: "one-way, closed loop, on the shared wall clock (kigan_wire::msg::now_ns, CLOCK_REALTIME): \
              the publisher stamps t0 into the payload right before the transport work (zero-copy: right before \
              send(), back-dated by the duration of the loan_uninit that preceded the in-place write, so the loan \
              counts and the writing does not; copy: before send_copy, which loans and copies; socket: before \
              encoding); the subscriber stamps t1 after receiving and checking the payload (in place / in its \
              fresh box / decoded) and returns t1-t0 in an ack; the next message is sent only after that ack. \
              Same for every transport; each latency includes the cost of one now_ns() call (clock_read_ns), \
              zero-copy two (one inside the timed loan): conservative against zero-copy.",
    throughput: "open loop: the same number of messages produced (filled) and sent back to back; the subscriber \
                 receives and checks each and acks the count; msgs/s = count / (first send .. final ack); \
                 GB/s = msgs/s x payload_bytes",
    payload_fill: "full capacity: 256 agents (prediction: K=20 x 18 steps x 256 agents, window: 12 steps); the \
                   producer writes every field each message; its cost is fill_p50_ns, outside the latency",
    socket_encoding: "field-wise little endian of the header, stamps, scalars and valid entries only, u32 length \
                      prefix, decoded into a freshly allocated struct; raw bytes are sent as is behind the prefix \
                      (one writev) and read into a fresh Vec; wake event = blocking reads (what users write), \
                      busy = non-blocking socket, both ends spinning on EAGAIN",
    iceoryx2_qos: "ipc::Service, 1 publisher / 1 subscriber, subscriber buffer 8, no history, no safe overflow, \
                   RetryUntilDelivered; event-woken: one event service per direction, notify after each send, \
                   the receiver blocks in a WaitSet",
};

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub bench: &'static str,
    /// The exact command line of this process.
    pub command: String,
    /// "cargo run" when cargo launched it (cargo sets CARGO_PKG_NAME for `cargo run`).
    pub launched_by: Option<String>,
    pub git_commit: Option<String>,
    pub git_worktree_dirty: Option<bool>,
    pub unix_time_s: u64,
    pub duration_s: f64,
    pub machine: Machine,
    pub method: Method,
    pub results: Vec<Row>,
    pub targets: Targets,
}

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git")
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stderr(std::process::Stdio::null())
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_owned())
}

fn command_line() -> String {
    std::env::args()
        .map(|a| {
            if a.is_empty() || a.contains(|c: char| c.is_whitespace() || "'\"$\\".contains(c)) {
                format!("'{}'", a.replace('\'', r"'\''"))
            } else {
                a
            }
        })
        .collect::<Vec<_>>()
        .join(" ")
}

fn us(ns: u64) -> String {
    format!("{:.2}", ns as f64 / 1e3)
}

fn ratio(v: Option<f64>) -> String {
    match v {
        Some(r) if r < 0.1 => format!("{r:.4}×"),
        Some(r) => format!("{r:.1}×"),
        None => "n/a".into(),
    }
}

fn verdict(v: Option<bool>) -> &'static str {
    match v {
        Some(true) => "**met**",
        Some(false) => "**missed**",
        None => "not evaluated (no 65536 B raw rows in this run)",
    }
}

impl Report {
    pub fn new(machine: Machine, results: Vec<Row>, took: Duration) -> Report {
        let targets = Targets::evaluate(&results);
        Report {
            bench: "ipc",
            command: command_line(),
            launched_by: (std::env::var("CARGO_PKG_NAME").as_deref() == Ok("kigan-bench"))
                .then(|| "cargo run".to_owned()),
            git_commit: git(&["rev-parse", "--short", "HEAD"]),
            git_worktree_dirty: git(&["status", "--porcelain"]).map(|s| !s.is_empty()),
            unix_time_s: now_ns() / 1_000_000_000,
            duration_s: took.as_secs_f64(),
            machine,
            method: METHOD,
            results,
            targets,
        }
    }

    pub fn markdown(&self) -> String {
        let mut s = String::new();
        let m = &self.machine;
        let _ = writeln!(s, "# kigan-bench ipc\n");
        let _ = writeln!(
            s,
            "Command: `{}`{}  ",
            self.command,
            match &self.launched_by {
                Some(l) => format!(" (launched by {l})"),
                None => String::new(),
            }
        );
        let _ = writeln!(
            s,
            "Commit: {}{}; run took {:.1} s  ",
            self.git_commit.as_deref().unwrap_or("unknown"),
            if self.git_worktree_dirty == Some(true) {
                " (work tree dirty)"
            } else {
                ""
            },
            self.duration_s
        );
        let _ = writeln!(
            s,
            "Machine: {} × {}, kernel {}, clocksource {}, now_ns() {:.0} ns/call; load average {} → {}\n",
            m.nproc,
            m.cpu_model,
            m.kernel,
            m.clocksource,
            m.clock_read_ns,
            m.loadavg_start,
            m.loadavg_end
        );
        let _ = writeln!(s, "Latency: {}\n", self.method.latency);
        let _ = writeln!(s, "Throughput: {}\n", self.method.throughput);
        let _ = writeln!(s, "Payloads: {}\n", self.method.payload_fill);
        let _ = writeln!(s, "Socket encoding: {}\n", self.method.socket_encoding);
        let _ = writeln!(s, "iceoryx2: {}\n", self.method.iceoryx2_qos);
        let _ = writeln!(
            s,
            "| transport | wake | payload | bytes | p50 µs | p99 µs | p99.9 µs | max µs | p50 w/o loan µs | fill p50 µs | msgs/s | GB/s | n |"
        );
        let _ = writeln!(
            s,
            "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
        );
        for r in &self.results {
            let payload = if r.reference {
                "u64 (reference)".to_owned()
            } else {
                r.payload.to_owned()
            };
            let bytes = match r.wire_bytes {
                Some(w) if w != r.payload_bytes => format!("{} (wire {})", r.payload_bytes, w),
                _ => r.payload_bytes.to_string(),
            };
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {:.0} | {:.3} | {} |",
                r.transport,
                r.wake,
                payload,
                bytes,
                us(r.p50_ns),
                us(r.p99_ns),
                us(r.p999_ns),
                us(r.max_ns),
                r.p50_excl_loan_ns.map(us).unwrap_or_else(|| "–".into()),
                us(r.fill_p50_ns),
                r.msgs_per_s,
                r.gb_per_s,
                r.iterations
            );
        }
        let steps: u64 = self.results.iter().map(|r| r.clock_steps).sum();
        if steps > 0 {
            let _ = writeln!(
                s,
                "\n{steps} latency samples dropped: the wall clock stepped backwards."
            );
        }
        let load = |l: &str| {
            l.split_whitespace()
                .next()
                .and_then(|v| v.parse::<f64>().ok())
        };
        let busiest = load(&m.loadavg_start)
            .into_iter()
            .chain(load(&m.loadavg_end))
            .fold(0.0, f64::max);
        if busiest > m.nproc as f64 {
            let _ = writeln!(
                s,
                "\nNote: the 1-minute load average reached {busiest:.1} on {} CPUs during this run: other \
                 work competed for the cores. Busy-polled rows keep both processes spinning, so whenever a \
                 third runnable task takes a core one of them waits a scheduler time slice (milliseconds): \
                 their p99 and above measure that preemption, not the transport. p50 is robust to it.",
                m.nproc
            );
        }
        let t = &self.targets;
        let _ = writeln!(
            s,
            "\n## Targets at {} B (p50; p99 in brackets)\n",
            t.payload_bytes
        );
        let _ = writeln!(
            s,
            "- IPC hop within 2× of iceoryx2's own figure (u64, zero-copy, busy, same machine, same method): \
             {} / {} µs = {} [{}] → {}",
            t.zero_copy_busy_p50_ns
                .map(us)
                .unwrap_or_else(|| "n/a".into()),
            t.reference_p50_ns.map(us).unwrap_or_else(|| "n/a".into()),
            ratio(t.hop_vs_reference),
            ratio(t.hop_vs_reference_p99),
            verdict(t.within_2x_of_reference)
        );
        let _ = writeln!(
            s,
            "- ≥ 10× better than the socket baseline: {} / {} µs = {} [{}] → {}",
            t.socket_p50_ns.map(us).unwrap_or_else(|| "n/a".into()),
            t.zero_copy_busy_p50_ns
                .map(us)
                .unwrap_or_else(|| "n/a".into()),
            ratio(t.socket_vs_hop),
            ratio(t.socket_vs_hop_p99),
            verdict(t.at_least_10x_better_than_socket)
        );
        let _ = writeln!(
            s,
            "- the same without the zero-copy loan (`send()` → checked in place; the loan precedes \
             the in-place write): hop {} / reference {} µs = {}; socket / hop = {}",
            t.zero_copy_busy_p50_excl_loan_ns
                .map(us)
                .unwrap_or_else(|| "n/a".into()),
            t.reference_p50_excl_loan_ns
                .map(us)
                .unwrap_or_else(|| "n/a".into()),
            ratio(t.hop_vs_reference_excl_loan),
            ratio(t.socket_vs_hop_excl_loan)
        );
        let _ = writeln!(
            s,
            "- like for like (informative): blocking socket / event-woken zero-copy = {}; \
             busy socket / busy zero-copy = {}; zero-copy busy / blocking socket throughput = {}",
            ratio(t.socket_vs_event_hop),
            ratio(t.socket_busy_vs_hop),
            ratio(t.throughput_vs_socket)
        );
        s
    }

    pub fn write(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let json = dir.join("ipc.json");
        std::fs::write(&json, serde_json::to_string_pretty(self)? + "\n")
            .with_context(|| format!("cannot write {}", json.display()))?;
        let md = dir.join("ipc.md");
        std::fs::write(&md, self.markdown())
            .with_context(|| format!("cannot write {}", md.display()))?;
        Ok(())
    }
}
