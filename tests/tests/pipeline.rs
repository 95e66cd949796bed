//! The live pipeline as real processes talking over iceoryx2: a lossless run over a real
//! SinD recording loses nothing and scores exactly what an offline evaluation of the
//! same windows scores; a stage killed with SIGKILL is named by the launcher and leaves
//! nothing behind that would stop a re-run; a window payload claiming more agents than
//! it can hold is rejected by the inference stage, never read; a NaN window and a window
//! with an out-of-range phase code published into a running pipeline are rejected and
//! counted, and the next good window is forecast and scored, by the baseline and by a
//! KI-GAN checkpoint alike; in a live run, a SIGKILLed infer, assemble, metrics or
//! replay is restarted by the launcher (replay resuming after its last frame), the run
//! ends with exit status 0 and the report counts the restart and what was lost in the
//! gap, while `--restart never` still stops the run.
//!
//! Every test uses its own service prefix, removes leftover shared memory on drop, and
//! guards each process with a watchdog that kills it after a generous timeout (instead
//! of asserting on timings).

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::sync::mpsc;
use std::time::Duration;

use iceoryx2::prelude::CallbackProgression;

use kigan_data::AgentClass;
use kigan_data::dataset::Dataset;
use kigan_data::window::{Assembler, SceneWindow, WindowAgent, WindowConfig};
use kigan_pipeline::assemble::fill_window;
use kigan_pipeline::infer::ConstantVelocity;
use kigan_pipeline::ipc::{
    self, Delivery, FRAMES, Inlet, Names, Outlet, PREDICTIONS, ReadyListener, STATS, Sequenced,
    Stage, StageReport, WINDOWS,
};
use kigan_pipeline::launcher::RunReport;
use kigan_pipeline::metrics::StageAccount;
use kigan_tests::{bin, data_or_skip, write_arc_recording};
use kigan_wire::msg::{MAX_AGENTS, Prediction, Window};

/// Generous: debug builds on two shared cores.
const WATCHDOG: Duration = Duration::from_secs(300);

pub(crate) fn unique_prefix(test: &str) -> String {
    format!(
        "kigan-test/{test}/{}-{}",
        std::process::id(),
        kigan_wire::msg::now_ns() % 1_000_000_000
    )
}

/// Removes the prefix's leftover iceoryx2 resources when the test ends (pass or fail).
struct Prefix(String);

impl Prefix {
    fn new(test: &str) -> Prefix {
        Prefix(unique_prefix(test))
    }

    fn leftovers(&self) -> Vec<String> {
        let out = Command::new(bin("kigan"))
            .args(["clean", "--prefix", &self.0])
            .output()
            .expect("run kigan clean");
        assert!(
            out.status.success(),
            "kigan clean failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("clean JSON");
        v["services_left"]
            .as_array()
            .map(|a| {
                a.iter()
                    .map(|s| s.as_str().unwrap_or("").to_string())
                    .collect()
            })
            .unwrap_or_default()
    }
}

impl Drop for Prefix {
    fn drop(&mut self) {
        let _ = Command::new(bin("kigan"))
            .args(["clean", "--prefix", &self.0])
            .output();
    }
}

fn signal(pid: u32, sig: i32) {
    // SAFETY: kill(2) on a pid this test started (or that its launcher reported) with a
    // valid signal number; a pid that already exited only yields ESRCH.
    unsafe {
        libc::kill(pid as i32, sig);
    }
}

/// Kills `pid` (SIGTERM, then SIGKILL) unless the returned sender is dropped first.
fn watchdog(pid: u32, what: String) -> mpsc::Sender<()> {
    let (tx, rx) = mpsc::channel::<()>();
    std::thread::spawn(move || {
        if let Err(mpsc::RecvTimeoutError::Timeout) = rx.recv_timeout(WATCHDOG) {
            eprintln!("watchdog: {what} (pid {pid}) still running after {WATCHDOG:?}; killing it");
            signal(pid, libc::SIGTERM);
            if let Err(mpsc::RecvTimeoutError::Timeout) = rx.recv_timeout(Duration::from_secs(10)) {
                signal(pid, libc::SIGKILL);
            }
        }
    });
    tx
}

/// Runs a command to completion under the watchdog.
fn run_guarded(mut cmd: Command, what: &str) -> Output {
    let child = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn");
    let guard = watchdog(child.id(), what.to_string());
    let out = child.wait_with_output().expect("wait");
    drop(guard);
    out
}

/// [`run_guarded`], then fails the test with the command's stderr unless it succeeded.
pub(crate) fn run_ok(cmd: Command, what: &str) -> Output {
    let out = run_guarded(cmd, what);
    assert!(
        out.status.success(),
        "{what} failed ({}):\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn real_recording(test: &str, name: &str) -> Option<PathBuf> {
    let root = data_or_skip(test)?;
    let p = root.join("sind").join(name);
    if !p.is_dir() {
        eprintln!("SKIP {test}: {} is missing", p.display());
        return None;
    }
    Some(p)
}

/// minADE/minFDE of the constant-velocity baseline over the windows the offline
/// assembler (with future) produces: (agent-windows, mean minADE, mean minFDE).
fn offline_cv(data: &Path, obs: usize, pred: usize) -> (u64, f64, f64) {
    let ds = Dataset::load(data).expect("load dataset");
    let cfg = WindowConfig {
        obs_len: obs,
        pred_len: pred,
        stride: 1,
        max_agents: MAX_AGENTS,
        with_future: true,
    };
    let (windows, _) = Assembler::run_all(cfg, &ds.frames).expect("offline windows");
    let (mut n, mut ade, mut fde) = (0u64, 0.0f64, 0.0f64);
    for w in &windows {
        for a in &w.agents {
            let last = a.obs[obs - 1];
            let mut sum = 0.0;
            let mut fin = 0.0;
            for (t, gt) in a.future.iter().enumerate() {
                // Independent of the pipeline code: f64 throughout.
                let h = (t + 1) as f64 * ds.dt_s;
                let px = last[0] as f64 + last[2] as f64 * h;
                let py = last[1] as f64 + last[3] as f64 * h;
                let d = ((px - gt[0] as f64).powi(2) + (py - gt[1] as f64).powi(2)).sqrt();
                sum += d;
                fin = d;
            }
            n += 1;
            ade += sum / pred as f64;
            fde += fin;
        }
    }
    (n, ade / n as f64, fde / n as f64)
}

/// Reads a run report (the file `kigan run --report` writes, or what the launcher
/// prints; `what` names it in failures) as the launcher's [`RunReport`], strictly: the
/// JSON must be exactly that report written back, no field missing and none the type
/// does not model.
fn parse_report(text: &str, what: &str) -> RunReport {
    let r: RunReport = serde_json::from_str(text)
        .unwrap_or_else(|e| panic!("{what} is not a run report: {e}\n{text}"));
    let json: serde_json::Value = serde_json::from_str(text).expect("report JSON");
    assert_eq!(
        serde_json::to_value(&r).expect("a run report as JSON"),
        json,
        "{what} is not exactly a run report: a field missing, or one it does not model"
    );
    r
}

/// The run report written to `path`, read with [`parse_report`].
fn report_of(path: &Path) -> RunReport {
    let text = std::fs::read_to_string(path).expect("report written");
    parse_report(&text, &path.display().to_string())
}

/// The account `stage` published of itself, from the run report; fails the test when
/// the report has none.
fn account<'a>(r: &'a RunReport, stage: &str) -> &'a StageAccount {
    r.metrics
        .stages
        .get(stage)
        .and_then(|e| e.account.as_ref())
        .unwrap_or_else(|| panic!("no account of {stage}: {:?}", r.metrics.stages))
}

/// The window parts assemble published, from the run report; fails the test when the
/// report lacks the count.
fn windows_of(r: &RunReport) -> u64 {
    r.metrics.windows.expect("the report counts the windows")
}

fn lossless_run_matches_offline(name: &str) {
    let test = "lossless_run_matches_offline";
    let Some(data) = real_recording(test, name) else {
        return;
    };
    let prefix = Prefix::new(name);
    let dir = tempfile::tempdir().unwrap();
    let report_path = dir.path().join("report.json");
    let mut cmd = Command::new(bin("kigan"));
    cmd.arg("run")
        .arg("--lossless")
        .args(["--speed", "max", "--rolling-s", "0", "--prefix", &prefix.0])
        .arg("--data")
        .arg(&data)
        .arg("--report")
        .arg(&report_path);
    let out = run_guarded(cmd, "kigan run");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "kigan run failed ({}):\n{stderr}",
        out.status
    );
    let printed = parse_report(
        std::str::from_utf8(&out.stdout).expect("the launcher prints the report"),
        "the printed report",
    );
    // Every field there, as the run report has it: `report_of` reads strictly.
    let r = report_of(&report_path);
    assert_eq!(printed, r, "printed and written reports differ");
    let m = &r.metrics;
    assert!(m.complete);

    // Nothing lost anywhere, every count agrees across the stages.
    let ds_frames = Dataset::load(&data).unwrap().frames.len() as u64;
    assert_eq!(m.dropped.total, 0, "{:?}", m.dropped);
    assert_eq!(m.frames_replayed, Some(ds_frames));
    assert_eq!(account(&r, "replay").published, ds_frames);
    assert_eq!(account(&r, "assemble").received, ds_frames);
    assert_eq!(m.frames, ds_frames, "frames received by metrics");
    let windows = windows_of(&r);
    assert!(windows > 1000, "{windows} windows");
    let infer = account(&r, "infer");
    assert_eq!(infer.received, windows);
    assert_eq!(infer.rejected, 0);
    assert_eq!(infer.published, windows);
    assert_eq!(m.predictions, windows);
    assert_eq!(m.windows_scored + m.windows_unscorable, windows);
    assert_eq!(m.scored + m.unscorable, m.agent_predictions);
    assert_eq!(m.agent_predictions, account(&r, "assemble").agents);

    // The same accuracy as an offline evaluation of the same windows.
    let (n, ade, fde) = offline_cv(&data, 12, 12);
    assert_eq!(m.scored, n, "scored agent-predictions vs offline windows");
    let live_ade = m.ade.unwrap();
    let live_fde = m.fde.unwrap();
    assert!(
        (live_ade - ade).abs() < 1e-4,
        "live minADE {live_ade} vs offline {ade}"
    );
    assert!(
        (live_fde - fde).abs() < 1e-4,
        "live minFDE {live_fde} vs offline {fde}"
    );
    let v0 = &m.model_versions["0"];
    assert_eq!(v0.scored, n);
    assert!((v0.ade.unwrap() - ade).abs() < 1e-4);
    assert_cv_is_its_own_shadow(&r);
    assert_eq!(m.by_class["pedestrian"].scored, n);
    let lat = &m.latency_ms;
    let (p50, p99) = (lat.p50, lat.p99);
    assert!(p50 > 0.0 && p99 >= p50, "latency {lat:?}");
    for s in [
        "replay_to_assemble",
        "assemble_to_infer",
        "infer",
        "infer_to_metrics",
    ] {
        assert_eq!(lat.stages[s].count, windows, "latency samples of {s}");
    }
    assert!(
        prefix.leftovers().is_empty(),
        "services left after a clean run: {:?}",
        prefix.leftovers()
    );
    eprintln!(
        "{name}: {ds_frames} frames, {windows} windows, {n} scored, minADE {live_ade:.4} (offline {ade:.4}), e2e p50 {p50} ms p99 {p99} ms"
    );
}

#[test]
fn lossless_run_matches_offline_chongqing() {
    lossless_run_matches_offline("chongqing_6_22_NR_1");
}

#[test]
fn lossless_run_matches_offline_changchun() {
    lossless_run_matches_offline("changchun_pudong_507_009");
}

#[test]
fn lossy_run_counts_every_drop() {
    let test = "lossy_run_counts_every_drop";
    let Some(data) = real_recording(test, "chongqing_6_22_NR_1") else {
        return;
    };
    let prefix = Prefix::new("lossy");
    let dir = tempfile::tempdir().unwrap();
    let report_path = dir.path().join("report.json");
    // Default delivery at full speed: replay does not wait for anyone, so the other
    // stages lose frames and windows; every loss must show up as a counted gap.
    let mut cmd = Command::new(bin("kigan"));
    cmd.arg("run")
        .args(["--speed", "max", "--rolling-s", "0", "--prefix", &prefix.0])
        .arg("--data")
        .arg(&data)
        .arg("--report")
        .arg(&report_path);
    run_ok(cmd, "kigan run (lossy)");
    let r = report_of(&report_path);
    let m = &r.metrics;
    assert!(m.complete, "end of stream must survive a lossy run");
    let replayed = account(&r, "replay").published;
    let frames_at_assemble = m.dropped.frames_at_assemble.expect("assemble's drops");
    assert_eq!(
        account(&r, "assemble").received + frames_at_assemble,
        replayed
    );
    assert_eq!(m.frames + m.dropped.frames_at_metrics, replayed);
    let windows_at_infer = m.dropped.windows_at_infer.expect("infer's drops");
    assert_eq!(
        account(&r, "infer").received + windows_at_infer,
        windows_of(&r)
    );
    assert_eq!(
        m.predictions + m.dropped.predictions_at_metrics,
        account(&r, "infer").published
    );
    assert_infer_accounts(&r);
    assert_eq!(m.windows_scored + m.windows_unscorable, m.predictions);
    eprintln!("lossy: dropped {:?}", m.dropped);
}

/// Every window infer received was forecast, rejected or superseded, and the run's
/// drop table shows the superseded ones.
fn assert_infer_accounts(r: &RunReport) {
    let infer = account(r, "infer");
    assert_eq!(
        infer.received,
        infer.published + infer.rejected + infer.superseded,
        "{infer:?}"
    );
    assert_eq!(
        r.metrics.dropped.windows_superseded_at_infer,
        Some(infer.superseded)
    );
}

/// Stage pids as the launcher reports them on stderr, plus the full stderr text once
/// the launcher has exited.
struct Launched {
    child: Child,
    lines: mpsc::Receiver<String>,
    log: Vec<String>,
}

impl Launched {
    fn wait_for_line(&mut self, contains: &str) -> Option<String> {
        loop {
            match self.lines.recv_timeout(WATCHDOG) {
                Ok(l) => {
                    self.log.push(l.clone());
                    if l.contains(contains) {
                        return Some(l);
                    }
                }
                Err(_) => return None,
            }
        }
    }

    fn finish(mut self) -> (ExitStatus, String) {
        let guard = watchdog(self.child.id(), "kigan run".into());
        let status = self.child.wait().expect("wait launcher");
        drop(guard);
        while let Ok(l) = self.lines.recv() {
            self.log.push(l);
        }
        (status, self.log.join("\n"))
    }
}

fn launch(args: &[&str], data: &Path) -> Launched {
    let mut child = Command::new(bin("kigan"))
        .arg("run")
        .args(args)
        .arg("--data")
        .arg(data)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn kigan run");
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for l in BufReader::new(stderr).lines() {
            let Ok(l) = l else { break };
            if tx.send(l).is_err() {
                break;
            }
        }
    });
    Launched {
        child,
        lines: rx,
        log: Vec::new(),
    }
}

fn pid_in(line: &str) -> u32 {
    let i = line.find("(pid ").expect("pid in line") + 5;
    line[i..]
        .trim_end_matches(')')
        .parse()
        .unwrap_or_else(|_| panic!("no pid in {line:?}"))
}

/// SIGKILLs the infer stage of `run` once replay has started, then waits for the run
/// to end (under a watchdog): its exit status, its log and the killed pid.
fn kill_infer_once_replay_runs(run: Launched, what: &str) -> (ExitStatus, String, u32) {
    kill_once_replay_runs(run, "infer", what)
}

/// SIGKILLs `stage` once replay has started; returns how the launcher ended, its log and
/// the killed pid.
fn kill_once_replay_runs(mut run: Launched, stage: &str, what: &str) -> (ExitStatus, String, u32) {
    let watchdog_guard = watchdog(run.child.id(), format!("kigan run ({what})"));
    let started = run
        .wait_for_line(&format!("started {stage} (pid"))
        .expect("launcher started the stage");
    let pid = pid_in(&started);
    run.wait_for_line("started replay (pid")
        .expect("launcher started replay");
    signal(pid, libc::SIGKILL);
    let (status, log) = run.finish();
    drop(watchdog_guard);
    (status, log, pid)
}

/// The flags of a run that a test kills a stage of: real time, so the stage is surely
/// mid-stream when killed, no rolling prints, 3 s of grace for the others to stop.
const KILLED_RUN: [&str; 6] = ["--speed", "1", "--rolling-s", "0", "--grace-s", "3"];

#[test]
fn killed_stage_is_named_and_rerun_starts_clean() {
    let test = "killed_stage_is_named_and_rerun_starts_clean";
    let Some(data) = real_recording(test, "chongqing_6_22_NR_1") else {
        return;
    };
    let prefix = Prefix::new("kill");
    // Real time: the run lasts minutes, so infer is surely mid-stream when killed.
    let mut args = vec!["--lossless"];
    args.extend(KILLED_RUN);
    args.extend(["--prefix", &prefix.0]);
    let run = launch(&args, &data);
    let (status, log, infer_pid) = kill_infer_once_replay_runs(run, "kill test");
    assert!(
        !status.success(),
        "launcher succeeded after a stage was killed:\n{log}"
    );
    assert!(
        log.contains(&format!(
            "stage infer (pid {infer_pid}) was killed by signal 9 (SIGKILL)"
        )),
        "launcher did not name the killed stage:\n{log}"
    );
    assert!(
        log.contains("error: kigan run") && log.contains("stage infer"),
        "final error does not name the stage:\n{log}"
    );
    assert!(
        prefix.leftovers().is_empty(),
        "the failed run left services behind: {:?}",
        prefix.leftovers()
    );

    // Same prefix again: starts and completes cleanly.
    let dir = tempfile::tempdir().unwrap();
    let report = dir.path().join("r.json");
    let mut cmd = Command::new(bin("kigan"));
    cmd.arg("run")
        .args([
            "--lossless",
            "--speed",
            "max",
            "--rolling-s",
            "0",
            "--prefix",
            &prefix.0,
        ])
        .arg("--data")
        .arg(&data)
        .arg("--report")
        .arg(&report);
    run_ok(cmd, "kigan run (re-run)");
    let r = report_of(&report);
    assert!(r.metrics.complete);
    assert_eq!(r.metrics.dropped.total, 0);
    assert_eq!(r.metrics.predictions, windows_of(&r));
}

fn scene(frame: u32, agents: usize) -> SceneWindow {
    SceneWindow {
        frame,
        timestamp_ms: frame as f64 * 100.0,
        part: 0,
        parts: 1,
        phases: vec![1; 12],
        agents: (0..agents)
            .map(|i| WindowAgent {
                id: 100 + i as u32,
                class: AgentClass::Car,
                length: 4.5,
                width: 1.8,
                obs: (0..12)
                    .map(|t| [t as f32, i as f32, 2.0, -1.0, 0.0, 0.0])
                    .collect(),
                future: vec![],
            })
            .collect(),
    }
}

#[test]
fn oversized_window_is_rejected_by_infer() {
    let prefix = Prefix::new("reject");
    let names = Names::new(&prefix.0);
    let node = ipc::node("kigan-test-reject").unwrap();
    let ready = ReadyListener::open(&node, &names).unwrap();
    // This test plays assemble (publisher) and metrics (subscriber) around a real
    // `kigan infer` process.
    let preds = Inlet::<Prediction>::open(&node, &names, &PREDICTIONS).unwrap();
    let stats = Inlet::<StageReport>::open(&node, &names, &STATS).unwrap();
    let dt_s = 0.1;
    let child = Command::new(bin("kigan"))
        .args([
            "infer",
            "--lossless",
            "--k",
            "3",
            "--pred",
            "4",
            "--prefix",
            &prefix.0,
        ])
        .args(["--dt-s", &dt_s.to_string()])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn kigan infer");
    let guard = watchdog(child.id(), "kigan infer".into());

    let ws = ipc::waitset().unwrap();
    let _g1 = ws.attach_notification(ready.listener()).unwrap();
    let _g2 = ws.attach_notification(preds.listener()).unwrap();
    let _g3 = ws.attach_notification(stats.listener()).unwrap();
    // Answer infer's connection handshake until it says it is ready.
    let mut announced = Vec::new();
    while !announced.contains(&Stage::Infer) {
        ipc::wait_once(&ws, None, |_| CallbackProgression::Continue).unwrap();
        preds.clear_wakeups().unwrap();
        stats.clear_wakeups().unwrap();
        announced.extend(ready.take().unwrap());
    }

    let mut windows = Outlet::<Window>::open(&node, &names, &WINDOWS, Delivery::Lossless).unwrap();
    assert_eq!(windows.connect(Duration::from_secs(60)).unwrap(), 1);
    fn too_many(w: &mut Window) {
        // More agents than a Window holds (the array has 256 slots).
        w.header.agent_count = 300;
    }
    fn absurd(w: &mut Window) {
        w.header.agent_count = u32::MAX;
    }
    fn other_layout(w: &mut Window) {
        w.header.layout_version = 99;
    }
    fn other_geometry(w: &mut Window) {
        // A valid window, but of 8 observed frames where the first one had 12: the
        // stage serves one window geometry, learned from the first.
        w.obs_len = 8;
    }
    let send =
        |windows: &mut Outlet<Window>, sw: &SceneWindow, corrupt: Option<fn(&mut Window)>| {
            let mut s = windows.loan().unwrap();
            fill_window(s.payload_mut(), sw, 0, kigan_wire::msg::now_ns());
            if let Some(c) = corrupt {
                c(s.payload_mut());
            }
            windows.send(s).unwrap();
        };
    send(&mut windows, &scene(20, 3), None);
    send(&mut windows, &scene(21, 2), Some(too_many));
    send(&mut windows, &scene(22, 2), Some(absurd));
    send(&mut windows, &scene(23, 2), Some(other_layout));
    send(&mut windows, &scene(24, 1), None);
    send(&mut windows, &scene(25, 2), Some(other_geometry));
    let mut eos = windows.loan().unwrap();
    eos.payload_mut().header.layout_version = kigan_wire::msg::LAYOUT_VERSION;
    eos.payload_mut().end_of_stream = 1;
    windows.send(eos).unwrap();

    let mut got: Vec<(u32, u32, Vec<[f32; 2]>)> = Vec::new();
    let mut report = None;
    let mut preds_done = false;
    while !(preds_done && report.is_some()) {
        ipc::wait_once(&ws, None, |_| CallbackProgression::Continue).unwrap();
        preds.clear_wakeups().unwrap();
        stats.clear_wakeups().unwrap();
        while let Some(s) = preds.receive().unwrap() {
            let p = s.payload();
            if p.is_eos() {
                preds_done = true;
                break;
            }
            let (n, k, pl) = p.checked_dims().expect("infer publishes valid predictions");
            assert_eq!((k, pl), (3, 4));
            got.push((p.header.frame, n as u32, p.positions[2][0][..pl].to_vec()));
            assert_eq!(p.ids[0], 100);
            assert_eq!(p.classes[0], AgentClass::Car.code());
        }
        while let Some(s) = stats.receive().unwrap() {
            if s.payload().stage == Stage::Infer as u32 {
                report = Some(*s.payload());
            }
        }
    }
    preds.finish().unwrap();
    stats.finish().unwrap();
    let out = child.wait_with_output().expect("wait infer");
    drop(guard);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "kigan infer failed:\n{stderr}");
    let r = report.unwrap();
    assert_eq!(r.received, 6, "{r:?}");
    assert_eq!(r.rejected, 4, "{r:?}");
    assert_eq!(r.published, 2, "{r:?}");
    assert_eq!(r.dropped, 0, "{r:?}");
    assert_eq!(
        got.iter().map(|g| (g.0, g.1)).collect::<Vec<_>>(),
        vec![(20, 3), (24, 1)],
        "only the valid windows are forecast"
    );
    // Constant velocity from the last observed state (11, 0, 2, -1).
    let last = [11.0f32, 0.0, 2.0, -1.0, 0.0, 0.0];
    for (t, xy) in got[0].2.iter().enumerate() {
        assert_eq!(*xy, ConstantVelocity::at(&last, t, dt_s));
    }
    assert!(
        stderr.contains("rejected a window payload") && stderr.contains("capacity is 256"),
        "infer did not log the rejection:\n{stderr}"
    );
    assert!(
        stderr.contains("observation length 8, the stage serves windows of 12"),
        "infer did not log the window of another geometry:\n{stderr}"
    );
    drop(windows);
}

/// The arc recording of the poison tests (6 agents, 150 frames), a good window of it (a
/// copy of one assemble also sends) and how many agent-windows of it CV can score.
fn poison_recording(dir: &Path) -> (PathBuf, SceneWindow, u64) {
    let data = write_arc_recording(dir, 6, 150);
    let (obs, pred) = (12, 12);
    let cfg = WindowConfig {
        obs_len: obs,
        pred_len: pred,
        stride: 1,
        max_agents: MAX_AGENTS,
        with_future: true,
    };
    let ds = Dataset::load(&data).unwrap();
    let (offline, _) = Assembler::run_all(cfg, &ds.frames).expect("offline windows");
    let good = offline[offline.len() / 3].clone();
    let (scorable, _, _) = offline_cv(&data, obs, pred);
    (data, good, scorable)
}

/// A rogue publisher (this test process) on the window service of a running pipeline,
/// connected to its infer.
fn rogue_windows(prefix: &str) -> (iceoryx2::prelude::Node<ipc::Ipc>, Outlet<Window>) {
    let names = Names::new(prefix);
    let node = ipc::node("kigan-test-rogue").unwrap();
    let windows = Outlet::<Window>::open(&node, &names, &WINDOWS, Delivery::Lossless).unwrap();
    assert_eq!(
        windows.connect(Duration::from_secs(60)).unwrap(),
        1,
        "{prefix}: infer is subscribed"
    );
    (node, windows)
}

/// Sends a copy of `good`, spoilt by `poison` if given.
fn send_copy(windows: &mut Outlet<Window>, good: &SceneWindow, poison: Option<fn(&mut Window)>) {
    let mut s = windows.loan().unwrap();
    fill_window(s.payload_mut(), good, 0, kigan_wire::msg::now_ns());
    if let Some(p) = poison {
        p(s.payload_mut());
    }
    windows.send(s).unwrap();
}

/// Waits for a run a rogue publisher sent into: it must end with exit status 0 and a
/// complete report. Returns the report and the launcher's log.
fn finish_rogue(
    run: Launched,
    guard: mpsc::Sender<()>,
    windows: Outlet<Window>,
    report: &Path,
    what: &str,
) -> (RunReport, String) {
    let (status, log) = run.finish();
    drop(guard);
    drop(windows);
    assert!(status.success(), "{what}: kigan run failed:\n{log}");
    let r = report_of(report);
    assert!(r.metrics.complete, "{what}: {r:?}");
    (r, log)
}

fn nan_position(w: &mut Window) {
    w.agents[0].obs[5][1] = f32::NAN;
}

/// A rogue publisher (this test process) sends into a running pipeline's window service
/// a window with a NaN position, one with a phase code outside KI-GAN's table and then a
/// good window of the same recording (a copy of one assemble also sends). Infer must
/// reject and count the first two — each reason logged once — and go on: the good one
/// is forecast and scored, and so is every window assemble sends after them.
#[test]
fn poison_windows_are_rejected_and_the_pipeline_keeps_serving() {
    let dir = tempfile::tempdir().unwrap();
    let (data, good, scorable) = poison_recording(dir.path());
    let good = &good;
    let dt_s = Dataset::load(&data).unwrap().dt_s;
    let ckpt = write_checkpoint(&dir.path().join("ckpt"), 1, dt_s, false);
    for (path, model) in [("cv", None), ("ki-gan", Some(&ckpt))] {
        let prefix = Prefix::new(&format!("poison-{path}"));
        let report = dir.path().join(format!("r-{path}.json"));
        let mut args = vec![
            "--lossless",
            "--speed",
            "1",
            "--rolling-s",
            "0",
            "--prefix",
            &prefix.0,
            "--report",
            report.to_str().unwrap(),
        ];
        if let Some(m) = model {
            args.extend(["--checkpoint", m.to_str().unwrap()]);
        }
        let mut run = launch(&args, &data);
        let guard = watchdog(run.child.id(), format!("kigan run ({path})"));
        run.wait_for_line("started replay (pid")
            .expect("launcher started replay");

        let (_node, mut windows) = rogue_windows(&prefix.0);
        fn phase_out_of_range(w: &mut Window) {
            w.phases[3] = 9;
        }
        send_copy(&mut windows, good, Some(nan_position));
        send_copy(&mut windows, good, Some(phase_out_of_range));
        send_copy(&mut windows, good, None);

        let (r, log) = finish_rogue(run, guard, windows, &report, path);
        let m = &r.metrics;
        let infer = account(&r, "infer");
        assert_eq!(infer.rejected, 2, "{path}: {infer:?}");
        assert_eq!(infer.rejected_by.non_finite, 1, "{path}: {infer:?}");
        assert_eq!(infer.rejected_by.phase_code, 1, "{path}: {infer:?}");
        assert_eq!(infer.rejected_by.forecast_failed, 0, "{path}: {infer:?}");
        // Two publishers on one service: neither's windows count as lost.
        assert_eq!(m.dropped.total, 0, "{path}: {:?}", m.dropped);
        let assembled = windows_of(&r);
        assert_eq!(infer.received, assembled + 3, "{path}: {infer:?}");
        assert_eq!(infer.published, assembled + 1, "{path}: {infer:?}");
        assert_eq!(m.predictions, assembled + 1, "{path}");
        // Every agent of the good window is scored, on top of what assemble's windows give.
        assert_eq!(
            m.scored,
            scorable + good.agents.len() as u64,
            "{path}: {r:?}"
        );
        let version = if model.is_some() { "1" } else { "0" };
        assert_eq!(versions(&r), vec![version.to_string()], "{path}");
        for reason in ["non_finite", "phase_code"] {
            assert_eq!(
                log.matches(&format!("rejected_by.{reason}, not logged"))
                    .count(),
                1,
                "{path}: {reason} logged once:\n{log}"
            );
        }
        assert!(
            log.contains(&format!("{}/windows", prefix.0)),
            "{path}: the log names the service:\n{log}"
        );
        assert!(
            !log.contains("error: kigan run"),
            "{path}: the run failed:\n{log}"
        );
    }
}

/// Under resending delivery (`--lossless --restart on-failure`) windows are acknowledged
/// by sequence number, so infer answers only the first publisher it heard from
/// (assemble): a rogue publisher's windows, good ones and a NaN one alike, are rejected
/// as `foreign_publisher`, and every window of assemble is still answered once.
#[test]
fn a_second_window_publisher_is_refused_under_resending_delivery() {
    let dir = tempfile::tempdir().unwrap();
    let (data, good, scorable) = poison_recording(dir.path());
    let prefix = Prefix::new("rogue-resend");
    let report = dir.path().join("r.json");
    let mut run = launch(
        &[
            "--lossless",
            "--restart",
            "on-failure",
            "--speed",
            "1",
            "--rolling-s",
            "1",
            "--prefix",
            &prefix.0,
            "--report",
            report.to_str().unwrap(),
        ],
        &data,
    );
    let guard = watchdog(run.child.id(), "kigan run (rogue, resend)".into());
    run.wait_for_line("started replay (pid")
        .expect("launcher started replay");
    wait_for_predictions(&mut run);
    let (_node, mut windows) = rogue_windows(&prefix.0);
    send_copy(&mut windows, &good, None);
    send_copy(&mut windows, &good, Some(nan_position));
    send_copy(&mut windows, &good, None);
    let (r, log) = finish_rogue(run, guard, windows, &report, "resend");
    let m = &r.metrics;
    let infer = account(&r, "infer");
    assert_eq!(infer.rejected, 3, "{infer:?}");
    assert_eq!(infer.rejected_by.foreign_publisher, 3, "{infer:?}");
    let assembled = windows_of(&r);
    assert_eq!(infer.received, assembled + 3, "{infer:?}");
    assert_eq!(m.predictions, assembled, "{r:?}");
    assert_eq!(m.scored, scorable, "{r:?}");
    assert_eq!(m.duplicates, 0, "{r:?}");
    assert_eq!(m.dropped.total, 0, "{:?}", m.dropped);
    assert_eq!(
        log.matches("rejected_by.foreign_publisher, not logged")
            .count(),
        1,
        "logged once:\n{log}"
    );
}

// ---------------------------------------------------------------------------------
// KI-GAN checkpoints in the live pipeline: served from the first window, hot-reloaded
// mid-run, a broken one ignored.

/// A generated SinD-format recording of `minutes` (seed `seed`) in `dir`.
pub(crate) fn generated_recording(dir: &Path, seed: u64, minutes: f64) -> PathBuf {
    let out = dir.join(format!("synth-{seed}"));
    let cfg = kigan_synth::SynthConfig {
        seed,
        minutes,
        ..kigan_synth::SynthConfig::default()
    };
    kigan_synth::generate(&cfg, &out).expect("generate a recording");
    out
}

/// Writes checkpoint `version` (a freshly initialised small KI-GAN for 12 + 12 frames
/// at `dt` s) into the checkpoint folder `root` through the trainer's atomic writer and
/// points `latest` at it. With `truncate`, the weights file is cut in half afterwards
/// (a broken checkpoint that still has every file).
fn write_checkpoint(root: &Path, version: u64, dt: f64, truncate: bool) -> PathBuf {
    write_checkpoint_of(root, version, dt, truncate, (12, 12))
}

/// [`write_checkpoint`] of a model for `(obs, pred)` frames.
fn write_checkpoint_of(
    root: &Path,
    version: u64,
    dt: f64,
    truncate: bool,
    (obs, pred): (usize, usize),
) -> PathBuf {
    use kigan_model::store::{CheckpointDir, CheckpointMeta, LATEST};
    use kigan_model::{KiGanConfig, save_model};
    let cfg = KiGanConfig::small()
        .with_obs_len(obs)
        .with_pred_len(pred)
        .with_dt(dt);
    let device = Default::default();
    let model = {
        let _init = kigan_model::init_lock();
        cfg.init::<burn::backend::NdArray>(&device)
    }
    .expect("init model");
    let dir = CheckpointDir::open(root).expect("checkpoint folder");
    let meta = CheckpointMeta {
        version,
        epoch: 0,
        step: version,
        loss_g: 0.0,
        loss_d: 0.0,
        loss_variety: 0.0,
        val_ade: None,
        val_fde: None,
        val_scene_ade: None,
        val_scene_fde: None,
        data_fingerprint: "test".into(),
        obs_len: obs,
        pred_len: pred,
        created_unix_s: 0,
        has_optimizer: false,
        progress: Default::default(),
        command: None,
        history: Vec::new(),
    };
    let path = dir
        .write(&meta, |p| {
            save_model(p, &model, &cfg).map_err(|e| Box::new(e) as Box<_>)
        })
        .expect("write checkpoint");
    if truncate {
        let weights = std::fs::read_dir(&path)
            .unwrap()
            .map(|e| e.unwrap().path())
            .find(|p| p.extension().is_some_and(|x| x == "mpk"))
            .expect("a weights file");
        let len = std::fs::metadata(&weights).unwrap().len();
        let f = std::fs::OpenOptions::new()
            .write(true)
            .open(&weights)
            .unwrap();
        f.set_len(len / 2).unwrap();
    }
    dir.set_pointer(LATEST, version).expect("latest pointer");
    path
}

/// The model versions the run report scores, in its order.
fn versions(r: &RunReport) -> Vec<String> {
    r.metrics.model_versions.keys().cloned().collect()
}

/// Every window assembled was predicted and every prediction reached metrics.
fn assert_nothing_lost(r: &RunReport) {
    let m = &r.metrics;
    assert!(m.complete, "{r:?}");
    assert_eq!(m.dropped.total, 0, "{:?}", m.dropped);
    let windows = windows_of(r);
    assert!(windows > 100, "{windows} windows");
    let infer = account(r, "infer");
    assert_eq!(infer.received, windows);
    assert_eq!(infer.rejected, 0);
    assert_eq!(infer.superseded, 0);
    assert_eq!(infer.published, windows);
    assert_eq!(m.predictions, windows);
    assert_eq!(m.windows_scored + m.windows_unscorable, windows);
    assert_eq!(m.agent_predictions, account(r, "assemble").agents);
}

/// Live delivery with a model far slower than a max-speed replay: by default infer
/// forecasts only the newest frame of what is waiting and counts the rest as
/// superseded; with `--serve-stale` it forecasts every window it receives. Either way
/// every received window is accounted for.
#[test]
fn overloaded_live_infer_forecasts_the_newest_window() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated_recording(dir.path(), 12, 0.5);
    let dt = Dataset::load(&data).unwrap().dt_s;
    let ckpt = write_checkpoint(&dir.path().join("ckpt"), 1, dt, false);
    for serve_stale in [false, true] {
        let prefix = Prefix::new(if serve_stale {
            "serve-stale"
        } else {
            "skip-stale"
        });
        let report = dir.path().join(format!("r-{serve_stale}.json"));
        let mut cmd = Command::new(bin("kigan"));
        cmd.arg("run")
            .args(["--speed", "max", "--rolling-s", "0", "--prefix", &prefix.0])
            .arg("--checkpoint")
            .arg(&ckpt)
            .arg("--data")
            .arg(&data)
            .arg("--report")
            .arg(&report);
        if serve_stale {
            cmd.arg("--serve-stale");
        }
        run_ok(cmd, "kigan run (overloaded, live)");
        let r = report_of(&report);
        assert!(r.metrics.complete, "{r:?}");
        assert_infer_accounts(&r);
        let infer = account(&r, "infer");
        if serve_stale {
            assert_eq!(infer.superseded, 0, "{infer:?}");
        } else {
            assert!(infer.superseded > 0, "{infer:?}");
        }
        assert!(r.metrics.predictions > 0, "{r:?}");
        eprintln!(
            "serve_stale={serve_stale}: infer {infer:?} dropped {:?}",
            r.metrics.dropped
        );
    }
}

/// `kigan run` of `data` at max speed, nothing dropped, serving `ckpt`, writing
/// `report`.
fn lossless_run(prefix: &Prefix, data: &Path, ckpt: &Path, report: &Path) -> Command {
    let mut cmd = Command::new(bin("kigan"));
    cmd.arg("run")
        .args(["--lossless", "--speed", "max", "--rolling-s", "0"])
        .args(["--prefix", &prefix.0])
        .arg("--data")
        .arg(data)
        .arg("--checkpoint")
        .arg(ckpt)
        .arg("--report")
        .arg(report);
    cmd
}

#[test]
fn checkpoint_served_end_to_end_matches_kigan_eval() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated_recording(dir.path(), 11, 0.5);
    let dt = Dataset::load(&data).unwrap().dt_s;
    let ckpt = write_checkpoint(&dir.path().join("ckpt"), 1, dt, false);
    let prefix = Prefix::new("ckpt-e2e");
    let report = dir.path().join("r.json");
    let mut cmd = lossless_run(&prefix, &data, &ckpt, &report);
    cmd.args(["--seed", "7"]);
    run_ok(cmd, "kigan run --checkpoint");
    let r = report_of(&report);
    assert_nothing_lost(&r);
    // Served by the checkpoint from the first window: the baseline never ran.
    assert_eq!(versions(&r), vec!["1".to_string()]);
    assert_eq!(account(&r, "infer").reloads, 0);
    for stage in ["replay", "assemble", "infer", "metrics"] {
        assert!(
            r.processes.get(stage).is_some_and(|p| p.user_s.is_finite()),
            "no CPU time for {stage}: {:?}",
            r.processes
        );
    }

    // `kigan eval` of the same checkpoint on the same recording, with the live
    // pipeline's scene composition and the same noise seed.
    let eval = |seed: &str| -> serde_json::Value {
        let mut cmd = Command::new(bin("kigan"));
        cmd.args([
            "eval",
            "--protocol",
            "live",
            "--k",
            "20",
            "--seed",
            seed,
            "--json",
        ])
        .arg("--checkpoint")
        .arg(&ckpt)
        .arg("--data")
        .arg(&data);
        let out = run_ok(cmd, "kigan eval");
        serde_json::from_slice(&out.stdout).expect("eval JSON")
    };
    let e = eval("7");
    assert_eq!(
        e["agents"].as_u64().expect("agents in the eval JSON"),
        r.metrics.scored,
        "scored agent-windows"
    );
    for (key, live) in [("ade", r.metrics.ade), ("fde", r.metrics.fde)] {
        let (live, offline) = (live.unwrap(), e[key].as_f64().unwrap());
        assert!(
            (live - offline).abs() <= 1e-5 * offline.max(1e-3),
            "live {key} {live} vs kigan eval {offline}"
        );
    }
    // A different seed gives different samples (the comparison above is not vacuous).
    let e8 = eval("8");
    assert_ne!(e8["ade"].as_f64(), e["ade"].as_f64());
}

/// Without `--obs`/`--pred`, `kigan run` cuts the windows the checkpoint was trained
/// for and `kigan eval` scores the same ones; a flag against the checkpoint is refused
/// before anything starts.
#[test]
fn run_and_eval_take_the_window_geometry_from_the_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated_recording(dir.path(), 12, 0.3);
    let dt = Dataset::load(&data).unwrap().dt_s;
    let ckpt = write_checkpoint_of(&dir.path().join("ckpt"), 1, dt, false, (10, 8));
    let prefix = Prefix::new("geometry");
    let report = dir.path().join("r.json");
    let cmd = lossless_run(&prefix, &data, &ckpt, &report);
    run_ok(cmd, "kigan run (a 10/8 checkpoint)");
    let r = report_of(&report);
    assert_nothing_lost(&r);
    assert_eq!(versions(&r), vec!["1".to_string()], "{r:?}");
    let infer = account(&r, "infer");
    assert_eq!(infer.rejected, 0, "{infer:?}");
    assert!(r.metrics.scored > 0, "{r:?}");

    let mut cmd = Command::new(bin("kigan"));
    cmd.args(["eval", "--protocol", "live", "--json", "--checkpoint"])
        .arg(&ckpt)
        .arg("--data")
        .arg(&data);
    let e: serde_json::Value =
        serde_json::from_slice(&run_ok(cmd, "kigan eval").stdout).expect("eval JSON");
    assert_eq!(
        (e["obs_len"].as_u64(), e["pred_len"].as_u64()),
        (Some(10), Some(8))
    );
    assert_eq!(
        e["agents"].as_u64(),
        Some(r.metrics.scored),
        "the same windows"
    );
    let (live, offline) = (r.metrics.ade.unwrap(), e["ade"].as_f64().unwrap());
    assert!(
        (live - offline).abs() <= 1e-5 * offline.max(1e-3),
        "{live} vs {offline}"
    );

    let out = Command::new(bin("kigan"))
        .args([
            "run", "--speed", "max", "--pred", "12", "--prefix", &prefix.0,
        ])
        .arg("--data")
        .arg(&data)
        .arg("--checkpoint")
        .arg(&ckpt)
        .output()
        .expect("kigan run --pred 12");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success(),
        "a contradicting --pred ran:\n{stderr}"
    );
    assert!(
        stderr.contains("--pred 12") && stderr.contains("trained with 8"),
        "{stderr}"
    );
    assert!(!stderr.contains("started"), "a stage started:\n{stderr}");
}

/// Starts a lossless run at 2× real time on a generated recording serving checkpoint
/// folder `root` (plus the arguments `extra`); calls `during` with the prefix and the
/// running launch once the first rolling metrics line is printed (the first model is
/// serving); returns the report and the log.
fn run_with_midway(
    test: &str,
    root: &Path,
    data: &Path,
    extra: &[&str],
    during: impl FnOnce(&str, &mut Launched),
) -> (RunReport, String) {
    let prefix = Prefix::new(test);
    let dir = tempfile::tempdir().unwrap();
    let report = dir.path().join("r.json");
    let report_s = report.display().to_string();
    let root_s = root.display().to_string();
    let mut args = vec![
        "--lossless",
        "--speed",
        "2",
        "--rolling-s",
        "1",
        "--prefix",
        &prefix.0,
        "--checkpoint",
        &root_s,
        "--report",
        &report_s,
    ];
    args.extend_from_slice(extra);
    let mut run = launch(&args, data);
    let guard = watchdog(run.child.id(), format!("kigan run ({test})"));
    run.wait_for_line("metrics: t=")
        .expect("metrics printed a rolling line");
    during(&prefix.0, &mut run);
    let (status, log) = run.finish();
    drop(guard);
    assert!(status.success(), "kigan run failed ({status}):\n{log}");
    assert!(
        prefix.leftovers().is_empty(),
        "services left: {:?}",
        prefix.leftovers()
    );
    (report_of(&report), log)
}

#[test]
fn hot_reload_mid_run_switches_versions_and_answers_every_window() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated_recording(dir.path(), 12, 0.5);
    let dt = Dataset::load(&data).unwrap().dt_s;
    let root = dir.path().join("ckpt");
    write_checkpoint(&root, 1, dt, false);
    let (r, log) = run_with_midway("hot-reload", &root, &data, &[], |prefix, _| {
        // What the trainer does: write atomically, move `latest`, announce.
        write_checkpoint(&root, 2, dt, false);
        let a = kigan_wire::announce::Announcer::open(prefix).expect("announcer");
        a.announce().expect("announce");
    });
    assert_nothing_lost(&r);
    assert_eq!(
        versions(&r),
        vec!["1".to_string(), "2".to_string()],
        "{log}"
    );
    assert_eq!(account(&r, "infer").reloads, 1, "{log}");
    assert_eq!(account(&r, "infer").reload_failures, 0);
    // Both versions answered windows, and together they answered all of them.
    let p1 = r.metrics.model_versions["1"].predictions;
    let p2 = r.metrics.model_versions["2"].predictions;
    assert!(p1 > 0 && p2 > 0, "v1 {p1}, v2 {p2}");
    assert_eq!(p1 + p2, r.metrics.predictions);
}

/// A `latest` pointer that names no checkpoint is counted once as a reload failure
/// (not at every rescan that sees it again), and the serving model stays.
#[test]
fn malformed_latest_pointer_is_counted_while_the_old_model_keeps_serving() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated_recording(dir.path(), 14, 0.5);
    let dt = Dataset::load(&data).unwrap().dt_s;
    let root = dir.path().join("ckpt");
    write_checkpoint(&root, 1, dt, false);
    let (r, log) = run_with_midway("bad-pointer", &root, &data, &[], |_, _| {
        // Renamed into place, as the trainer writes pointers: a rescan never sees half.
        let tmp = root.join("latest.tmp");
        std::fs::write(&tmp, "v000009-garbage\n").unwrap();
        std::fs::rename(&tmp, root.join(kigan_model::store::LATEST)).unwrap();
    });
    assert_nothing_lost(&r);
    assert_eq!(versions(&r), vec!["1".to_string()], "{log}");
    assert_eq!(account(&r, "infer").reloads, 0);
    assert_eq!(account(&r, "infer").reload_failures, 1, "{log}");
    assert!(
        log.contains("checkpoint folder unreadable") && log.contains("v000009-garbage"),
        "the broken pointer is not logged with what it names:\n{log}"
    );
}

#[test]
fn truncated_checkpoint_is_ignored_while_the_old_model_keeps_serving() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated_recording(dir.path(), 13, 0.5);
    let dt = Dataset::load(&data).unwrap().dt_s;
    let root = dir.path().join("ckpt");
    write_checkpoint(&root, 1, dt, false);
    let (r, log) = run_with_midway("corrupt", &root, &data, &[], |_, _| {
        // No announcement: the folder rescan must find it.
        write_checkpoint(&root, 2, dt, true);
    });
    assert_nothing_lost(&r);
    assert_eq!(versions(&r), vec!["1".to_string()], "{log}");
    assert_eq!(account(&r, "infer").reloads, 0);
    assert_eq!(account(&r, "infer").reload_failures, 1, "{log}");
    assert!(
        log.contains("checkpoint rejected") && log.contains("v000002"),
        "the rejection is not logged with the checkpoint's path:\n{log}"
    );
}

#[test]
fn run_with_the_trainer_serves_its_checkpoints_as_they_arrive() {
    let dir = tempfile::tempdir().unwrap();
    let serve = generated_recording(dir.path(), 14, 0.5);
    let train = generated_recording(dir.path(), 15, 1.0);
    let ckpt = dir.path().join("ckpt");
    let prefix = Prefix::new("train");
    let report = dir.path().join("r.json");
    let mut cmd = Command::new(bin("kigan"));
    cmd.arg("run")
        .args(["--lossless", "--speed", "2", "--rolling-s", "0"])
        .args(["--prefix", &prefix.0, "--train"])
        .arg("--data")
        .arg(&serve)
        .arg("--train-data")
        .arg(&train)
        .arg("--checkpoint")
        .arg(&ckpt)
        // Tiny and quick: a checkpoint every 2 steps, done after 6.
        .args([
            "--train-args",
            "--small --batch 2 --checkpoint-every 2 --max-steps 6 --val-windows 16",
        ])
        .arg("--report")
        .arg(&report);
    let out = run_guarded(cmd, "kigan run --train");
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "kigan run --train failed:\n{log}");
    assert!(log.contains("started trainer (pid"), "{log}");
    let r = report_of(&report);
    assert_nothing_lost(&r);
    // The trainer wrote checkpoints into the served folder and infer took at least one
    // of them into service while the recording played.
    let written = kigan_model::store::CheckpointDir::open(&ckpt)
        .unwrap()
        .versions()
        .unwrap();
    assert!(!written.is_empty(), "no checkpoint written:\n{log}");
    let served: Vec<u64> = versions(&r).iter().map(|v| v.parse().unwrap()).collect();
    assert!(
        served.iter().any(|&v| v > 0),
        "no checkpoint served (versions {served:?}):\n{log}"
    );
    assert!(account(&r, "infer").reloads >= 1);
    assert!(
        r.processes
            .get("trainer")
            .is_some_and(|p| p.user_s.is_finite()),
        "{:?}",
        r.processes
    );
    if r.metrics.model_versions.contains_key("0") {
        assert_cv_is_its_own_shadow(&r);
    }
}

#[test]
fn eval_ablation_prints_a_table_of_the_variants() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated_recording(dir.path(), 16, 0.3);
    let dt = Dataset::load(&data).unwrap().dt_s;
    let root = dir.path().join("variants");
    write_checkpoint(&root.join("full"), 1, dt, false);
    write_checkpoint(&root.join("no-traffic"), 1, dt, false);
    std::fs::create_dir_all(root.join("not-a-checkpoint")).unwrap();
    let mut cmd = Command::new(bin("kigan"));
    cmd.args(["eval", "--baseline", "cv", "--k", "4", "--ablation"])
        .arg(&root)
        .arg("--data")
        .arg(&data);
    let out = run_guarded(cmd, "kigan eval --ablation");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "kigan eval --ablation failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(text.contains("Table 3"), "{text}");
    let rows: Vec<&str> = text
        .lines()
        .filter(|l| l.starts_with("| ") && !l.starts_with("| ---"))
        .collect();
    // Header + CV + the two checkpoint folders (the empty folder is skipped).
    assert_eq!(rows.len(), 4, "{text}");
    assert!(rows[1].starts_with("| CV | CV |"), "{text}");
    assert!(
        rows[2].starts_with("| full | KI-GAN") && rows[2].contains("+0.0 %"),
        "{text}"
    );
    assert!(rows[3].starts_with("| no-traffic | KI-GAN"), "{text}");
}

// ---------------------------------------------------------------------------------
// Shadow constant velocity, promotion by validation score, the shipped default model.

/// Version 0 (the constant-velocity baseline) scores exactly what its shadow scores,
/// on every agent-window; the overall shadow covers every scored agent-prediction.
fn assert_cv_is_its_own_shadow(r: &RunReport) {
    let v0 = &r.metrics.model_versions["0"];
    assert_eq!(v0.cv_scored, v0.scored, "{v0:?}");
    for (m, model, cv) in [("ade", v0.ade, v0.cv_ade), ("fde", v0.fde, v0.cv_fde)] {
        let (model, cv) = (model.unwrap(), cv.unwrap());
        assert!(
            (model - cv).abs() <= 1e-12,
            "v0 {m} {model} vs its shadow {cv}"
        );
    }
    assert_eq!(
        r.metrics.cv_scored, r.metrics.scored,
        "nothing lost, every shadow"
    );
    assert!(r.metrics.cv_ade.is_some() && r.metrics.cv_fde.is_some());
}

/// Checkpoint `version` with validation minADE `val_ade` in `root`, written through the
/// trainer's atomic writer, `latest` moved last.
fn write_scored_checkpoint(root: &Path, version: u64, dt: f64, val_ade: f64) {
    use kigan_model::store::{CheckpointDir, LATEST};
    let scratch = tempfile::tempdir().unwrap();
    let made = write_checkpoint(scratch.path(), version, dt, false);
    let mut meta = CheckpointDir::meta(&made).expect("meta");
    meta.val_ade = Some(val_ade);
    meta.val_fde = Some(2.0 * val_ade);
    let dir = CheckpointDir::open(root).expect("checkpoint folder");
    dir.write(&meta, |p| {
        for e in std::fs::read_dir(&made)? {
            let e = e?;
            if e.file_name() != "meta.json" {
                std::fs::copy(e.path(), p.join(e.file_name()))?;
            }
        }
        Ok(())
    })
    .expect("write checkpoint");
    dir.set_pointer(LATEST, version).expect("latest pointer");
}

/// By default a newer checkpoint with a worse validation minADE than the serving one's
/// is skipped (logged, counted) and a better one later is taken; `--promote latest`
/// takes the worse one too.
#[test]
fn a_checkpoint_with_a_worse_validation_score_is_not_promoted() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated_recording(dir.path(), 17, 0.5);
    let dt = Dataset::load(&data).unwrap().dt_s;
    for policy in ["best-val", "latest"] {
        let root = dir.path().join(format!("ckpt-{policy}"));
        write_scored_checkpoint(&root, 1, dt, 0.5);
        let test = format!("promote-{policy}");
        let (r, log) = run_with_midway(
            &test,
            &root,
            &data,
            &["--promote", policy],
            |prefix, run| {
                let announce = || {
                    kigan_wire::announce::Announcer::open(prefix)
                        .expect("announcer")
                        .announce()
                        .expect("announce");
                };
                // Worse than the serving v1.
                write_scored_checkpoint(&root, 2, dt, 0.9);
                announce();
                // Skipped, or serving (the rolling line names the newest version scored).
                let seen = if policy == "best-val" {
                    "checkpoint v2 not promoted"
                } else {
                    "model=v2 "
                };
                assert!(run.wait_for_line(seen).is_some(), "no {seen:?} line");
                // Better than both.
                write_scored_checkpoint(&root, 3, dt, 0.4);
                announce();
            },
        );
        assert_nothing_lost(&r);
        let infer = account(&r, "infer");
        assert_eq!(infer.reload_failures, 0, "{log}");
        if policy == "best-val" {
            assert_eq!(
                versions(&r),
                vec!["1".to_string(), "3".to_string()],
                "{log}"
            );
            assert_eq!((infer.reloads, infer.reload_skipped), (1, 1), "{log}");
            assert!(
                log.contains("validation minADE 0.9000 against 0.5000 of the serving v1"),
                "the skip does not say why:\n{log}"
            );
        } else {
            assert_eq!(
                versions(&r),
                vec!["1".to_string(), "2".to_string(), "3".to_string()],
                "{log}"
            );
            assert_eq!((infer.reloads, infer.reload_skipped), (2, 0), "{log}");
        }
        // Every version is compared with constant velocity on its own agent-windows.
        for (v, m) in &r.metrics.model_versions {
            assert_eq!(m.cv_scored, m.scored, "v{v}: {m:?}");
            assert!(m.cv_ade.is_some() && m.cv_fde.is_some(), "v{v}: {m:?}");
        }
        assert!(log.contains("vs CV"), "{log}");
    }
}

/// A throwaway trained model as the shipped default: `<models>/synth-vehicles`, one
/// checkpoint folder exactly as the trainer writes it. Returns the models folder.
fn throwaway_models(dir: &Path) -> PathBuf {
    let rec = generated_recording(dir, 21, 1.0);
    let out = dir.join("shipped-train");
    let mut cmd = Command::new(bin("kigan-train"));
    cmd.args([
        "--small",
        "--max-steps",
        "5",
        "--val-windows",
        "16",
        "--no-progress",
    ])
    .arg("--data")
    .arg(&rec)
    .arg("--out")
    .arg(&out);
    run_ok(cmd, "kigan-train (the throwaway model)");
    let models = dir.join("models");
    let model = models.join("synth-vehicles");
    std::fs::create_dir_all(&model).unwrap();
    for e in std::fs::read_dir(out.join("v000001")).expect("v000001 written") {
        let e = e.unwrap();
        std::fs::copy(e.path(), model.join(e.file_name())).unwrap();
    }
    models
}

fn meta_of(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).expect("meta.json"))
        .expect("meta JSON")
}

/// `kigan run` with no data and no checkpoint (the main job) serves the shipped model
/// from the first window (no version 0), lets the trainer fine-tune it into the job's
/// checkpoint folder, numbered after it; `kigan run --train --checkpoint DIR` on that
/// trained folder continues it (`--resume`) instead of starting afresh. Without the
/// model folder the main job says so and serves constant velocity first.
#[test]
fn main_job_serves_the_shipped_model_and_fine_tunes_it() {
    let dir = tempfile::tempdir().unwrap();
    let models = throwaway_models(dir.path());
    let shipped_val = meta_of(&models.join("synth-vehicles"))["val_ade"]
        .as_f64()
        .expect("the throwaway model was validated");
    let cache = dir.path().join("cache");
    let root = cache.join("main").join("checkpoints");
    let train_args = "--batch 2 --checkpoint-every 2 --max-steps 6 --val-windows 16";
    let main_job = |test: &str, models: &Path, train_args: &str, extra: &[&str]| {
        let prefix = Prefix::new(test);
        let report = dir.path().join(format!("{test}.json"));
        let mut cmd = Command::new(bin("kigan"));
        cmd.env("KIGAN_MODELS", models)
            .env("KIGAN_CACHE", &cache)
            .arg("run")
            .args(["--minutes", "0.3", "--lossless", "--rolling-s", "0"])
            .args(["--prefix", &prefix.0, "--train-args", train_args])
            .args(extra)
            .arg("--report")
            .arg(&report);
        let out = run_guarded(cmd, "kigan run (main job)");
        let log = String::from_utf8_lossy(&out.stderr).to_string();
        assert!(out.status.success(), "{test} failed:\n{log}");
        (report_of(&report), log)
    };

    // The main job: the shipped model from the start, fine-tuned by the trainer.
    let (r, log) = main_job("main-job", &models, train_args, &[]);
    assert!(
        log.contains("serving the model") && log.contains("(--init-from)"),
        "{log}"
    );
    // Served, trained on and validated on: recordings with the drone realism profile.
    for seed in [
        "synth-s2-m0.3-d1-drone",
        "synth-s1-m10-d1-drone",
        "synth-s3-m5-d1-drone",
    ] {
        assert!(cache.join("synth").join(seed).is_dir(), "no {seed}:\n{log}");
    }
    assert_nothing_lost(&r);
    let served = versions(&r);
    assert_eq!(
        served[0], "1",
        "the shipped model serves first: {served:?}\n{log}"
    );
    assert!(
        !served.contains(&"0".to_string()),
        "constant velocity served: {log}"
    );
    let written = kigan_model::store::CheckpointDir::open(&root)
        .unwrap()
        .versions()
        .unwrap();
    assert!(
        written.iter().any(|&v| v > 1),
        "the trainer wrote no checkpoint after the shipped one: {written:?}\n{log}"
    );
    assert_eq!(account(&r, "infer").reload_failures, 0, "{log}");
    // Only checkpoints no worse on validation than the shipped model were promoted.
    for v in served.iter().skip(1) {
        let m = meta_of(&root.join(format!("v{:06}", v.parse::<u64>().unwrap())));
        assert!(
            m["val_ade"].as_f64().is_some_and(|a| a <= shipped_val),
            "{m}"
        );
    }
    assert!(r.metrics.model_versions["1"].cv_ade.is_some(), "{r:?}");
    assert!(log.contains("vs CV"), "{log}");
    let latest = kigan_model::store::CheckpointDir::open(&root)
        .unwrap()
        .pointer(kigan_model::store::LATEST)
        .unwrap()
        .expect("latest");
    let (before_version, before_step) = (latest.0, meta_of(&latest.1)["step"].as_u64().unwrap());

    // The same folder, trained: continued, never replaced.
    let root_s = root.display().to_string();
    let more = format!(
        "--batch 2 --checkpoint-every 1 --max-steps {}",
        before_step + 2
    );
    let (r, log) = main_job(
        "continue",
        &models,
        &more,
        &["--train", "--checkpoint", &root_s],
    );
    assert!(log.contains("(--resume)"), "{log}");
    // Its latest serves first (or a newer one the trainer wrote before the first window).
    let served: Vec<u64> = versions(&r).iter().map(|v| v.parse().unwrap()).collect();
    assert!(
        served.iter().all(|&v| v >= before_version),
        "served {served:?}, the folder's latest was v{before_version}:\n{log}"
    );
    let after = kigan_model::store::CheckpointDir::open(&root)
        .unwrap()
        .versions()
        .unwrap();
    let new: Vec<u64> = after.into_iter().filter(|&v| v > before_version).collect();
    assert!(!new.is_empty(), "no checkpoint written:\n{log}");
    for v in new {
        let step = meta_of(&root.join(format!("v{v:06}")))["step"]
            .as_u64()
            .unwrap();
        assert!(
            step > before_step,
            "v{v} at step {step}: not continued from {before_step}"
        );
    }

    // No model folder: said plainly, trained from scratch (constant velocity serves
    // until its first checkpoint, if the run gets to a window before that).
    let fresh = format!("--small {train_args}");
    let (r, log) = main_job("no-model", &dir.path().join("no-models"), &fresh, &[]);
    assert!(
        log.contains("no default model") && !log.contains("--init-from"),
        "{log}"
    );
    let written = kigan_model::store::CheckpointDir::open(&root)
        .unwrap()
        .versions()
        .unwrap();
    assert_eq!(
        written.first(),
        Some(&1),
        "a fresh folder: {written:?}\n{log}"
    );
    if r.metrics.model_versions.contains_key("0") {
        assert_cv_is_its_own_shadow(&r);
    }
    assert!(r.metrics.cv_ade.is_some(), "{r:?}");
}

/// Waits until metrics' rolling line shows predictions arriving.
fn wait_for_predictions(run: &mut Launched) {
    loop {
        let l = run
            .wait_for_line("metrics: t=")
            .expect("metrics printed a rolling line");
        if !l.contains("predictions=0 ") {
            return;
        }
    }
}

/// A live run (the default restart policy) over a short generated recording at 2× real
/// time, with the CV baseline; `stage` is killed with SIGKILL once predictions flow.
/// Returns the report, the killed pid and the launcher's log.
fn run_and_kill(stage: &str) -> (RunReport, u32, String) {
    run_and_kill_with(&[], 21, stage, false)
}

/// [`run_and_kill`] with `extra` flags, the recording of `seed`, and (`stop_first`) the
/// stage stopped with SIGSTOP for 1.5 s before it is killed, so that its input piles up
/// unanswered. Checks what every such run must show: exit status 0, the launcher's
/// restart line, no services left, one restart of `stage` and none of the others.
fn run_and_kill_with(
    extra: &[&str],
    seed: u64,
    stage: &str,
    stop_first: bool,
) -> (RunReport, u32, String) {
    let dir = tempfile::tempdir().unwrap();
    let data = generated_recording(dir.path(), seed, 0.5);
    let prefix = Prefix::new(&format!("restart-{stage}-{seed}"));
    let report = dir.path().join("r.json");
    let mut args = extra.to_vec();
    args.extend([
        "--speed",
        "2",
        "--rolling-s",
        "1",
        "--grace-s",
        "3",
        "--prefix",
        &prefix.0,
        "--report",
        report.to_str().unwrap(),
    ]);
    let mut run = launch(&args, &data);
    let watchdog_guard = watchdog(run.child.id(), format!("kigan run (kill {stage})"));
    let started = run
        .wait_for_line(&format!("started {stage} (pid"))
        .expect("launcher started the stage");
    let pid = pid_in(&started);
    if stage != "replay" {
        run.wait_for_line("started replay (pid")
            .expect("launcher started replay");
    }
    wait_for_predictions(&mut run);
    if stop_first {
        signal(pid, libc::SIGSTOP);
        std::thread::sleep(Duration::from_millis(1500));
    }
    signal(pid, libc::SIGKILL);
    let restarted = run
        .wait_for_line(&format!("started {stage} (pid"))
        .expect("launcher restarted the stage");
    assert_ne!(pid_in(&restarted), pid);
    let (status, log) = run.finish();
    drop(watchdog_guard);
    assert!(
        status.success(),
        "the run failed after {stage} was killed ({status}):\n{log}"
    );
    assert!(
        log.contains(&format!(
            "stage {stage} (pid {pid}) was killed by signal 9 (SIGKILL); restarting it"
        )),
        "launcher did not say it restarts {stage}:\n{log}"
    );
    assert!(
        prefix.leftovers().is_empty(),
        "the run left services behind: {:?}",
        prefix.leftovers()
    );
    let r = report_of(&report);
    assert!(r.metrics.complete, "{r:?}");
    // The new process saw its input to the end (it was not stopped for waiting in vain).
    if stage != "metrics" {
        assert!(account(&r, stage).complete, "{:?}", r.metrics.stages);
    }
    assert!(!log.contains("stopping it"), "{log}");
    assert_eq!(
        r.metrics.stages[stage].restarts,
        Some(1),
        "{:?}",
        r.metrics.stages
    );
    for other in ["replay", "assemble", "infer", "metrics"] {
        if other != stage {
            assert_eq!(
                r.metrics.stages[other].restarts,
                Some(0),
                "{:?}",
                r.metrics.stages
            );
        }
    }
    let events = &r.restarts;
    assert_eq!(events.len(), 1, "{events:?}");
    assert_eq!(events[0].stage.name(), stage);
    assert_eq!(i64::from(events[0].pid), i64::from(pid));
    assert!(
        events[0].restarted_pid.is_some_and(|p| p >= 0),
        "{:?}",
        events[0]
    );
    eprintln!(
        "{stage} killed: restart {:?} dropped {:?} prediction publishers {:?} joined after {:?}",
        events[0], r.metrics.dropped, r.metrics.prediction_publishers, r.metrics.joined_after
    );
    (r, pid, log)
}

/// SIGKILL of infer in a live run: the launcher starts a new infer, the other stages
/// keep running, the run ends with exit status 0, the report counts the restart, the
/// new infer's forecasts are scored, and the windows lost in the gap are what the
/// report's definition says.
#[test]
fn killed_infer_is_restarted_and_predictions_go_on() {
    let (r, pid, _) = run_and_kill("infer");
    let m = &r.metrics;
    let infer = account(&r, "infer");
    assert_ne!(infer.pid, pid, "the report is the new infer's");
    assert_infer_accounts(&r);
    let p = &m.prediction_publishers;
    assert_eq!(p.len(), 2, "one entry per infer process: {p:?}");
    assert!(p[0] > 0 && p[1] > 0, "{p:?}");
    // Scored windows beyond what the killed infer answered: the new one's were scored.
    assert!(m.windows_scored > p[0], "{r:?}");
    // The new infer saw every window assemble published after it joined.
    let windows = windows_of(&r);
    assert_eq!(
        infer.joined_after + infer.received + infer.dropped,
        windows,
        "{infer:?}"
    );
    let lost = m
        .dropped
        .windows_lost_in_infer_restarts
        .expect("windows lost in infer restarts");
    assert_eq!(lost, infer.joined_after - p[0]);
    assert!(lost < windows / 2, "{lost} of {windows} windows lost");
    assert!(m.dropped.total >= lost);
}

/// SIGKILL of assemble in a live run: a new assemble joins the frames mid-stream, infer
/// forecasts the windows of both, and the run ends with exit status 0.
#[test]
fn killed_assemble_is_restarted_and_windows_go_on() {
    let (r, pid, _) = run_and_kill("assemble");
    let assemble = account(&r, "assemble");
    assert_ne!(assemble.pid, pid, "the report is the new assemble's");
    assert!(assemble.joined_after > 0, "{assemble:?}");
    assert!(assemble.published > 0, "{assemble:?}");
    // Infer received the killed assemble's windows and the new one's.
    assert!(
        account(&r, "infer").received > assemble.published,
        "{:?}",
        r.metrics.stages
    );
    assert_eq!(
        r.metrics.prediction_publishers.len(),
        1,
        "infer was not restarted"
    );
    // Its sequence numbers started afresh: the lost-windows estimate is withdrawn.
    assert_eq!(r.metrics.dropped.windows_lost_in_infer_restarts, None);
    assert!(r.metrics.windows_scored > 0, "{r:?}");
}

/// SIGKILL of metrics in a live run: a new metrics joins mid-stream and writes the
/// report, which scores what came after it joined and says what it joined after.
#[test]
fn killed_metrics_is_restarted_and_writes_the_report() {
    let (r, _, _) = run_and_kill("metrics");
    let m = &r.metrics;
    assert!(m.joined_after.frames > 0, "{:?}", m.joined_after);
    assert!(m.joined_after.predictions > 0, "{:?}", m.joined_after);
    assert!(m.predictions > 0, "{r:?}");
    assert!(m.windows_scored > 0, "{r:?}");
    assert_eq!(account(&r, "infer").joined_after, 0);
}

/// SIGKILL of replay in a live run: a new replay resumes after the last frame the old
/// one published, so the recording is published once, in order, and the run ends with
/// exit status 0.
#[test]
fn killed_replay_resumes_after_its_last_frame() {
    let (r, pid, log) = run_and_kill("replay");
    let replay = account(&r, "replay");
    assert_ne!(replay.pid, pid, "the report is the new replay's");
    assert!(log.contains("replay resumes after frame"), "{log}");
    let recording = generated_frames(21, 0.5);
    // Frames before the resume point came from the old replay, the rest from the new.
    assert!(replay.joined_after > 0, "{replay:?}");
    assert_eq!(replay.joined_after + replay.published, recording);
    // Nothing went back in time or came twice.
    let assemble = account(&r, "assemble");
    assert_eq!(assemble.rejected_by.out_of_order, 0, "{assemble:?}");
    assert!(r.metrics.frames <= recording, "{r:?}");
    assert!(r.metrics.windows_scored > 0, "{r:?}");
}

/// Frames of the recording [`generated_recording`] makes for `seed` and `minutes`.
fn generated_frames(seed: u64, minutes: f64) -> u64 {
    let dir = tempfile::tempdir().unwrap();
    let data = generated_recording(dir.path(), seed, minutes);
    Dataset::load(&data).unwrap().frames.len() as u64
}

/// A consumer that subscribes after its producer sent the end of stream (a stage the
/// launcher restarted just then) still gets it while the producer lingers, so it ends
/// instead of waiting forever: this test publishes the frames' end of stream to nobody,
/// starts a real `kigan assemble`, and the producer's linger ends with every subscriber
/// gone and assemble exiting 0.
#[test]
fn a_consumer_that_joins_after_the_end_of_stream_still_gets_it() {
    let prefix = Prefix::new("late-eos");
    let names = Names::new(&prefix.0);
    let node = ipc::node("kigan-test-late-eos").unwrap();
    let ready = ReadyListener::open(&node, &names).unwrap();
    let mut frames =
        Outlet::<kigan_wire::msg::Frame>::open(&node, &names, &FRAMES, Delivery::Lossy).unwrap();
    let mut eos = frames.loan().unwrap();
    eos.payload_mut().header.layout_version = kigan_wire::msg::LAYOUT_VERSION;
    eos.payload_mut().end_of_stream = 1;
    assert_eq!(frames.send(eos).unwrap(), 0, "nobody subscribed yet");
    let mut child = Command::new(bin("kigan"))
        .args(["assemble", "--prefix", &prefix.0])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn kigan assemble");
    let guard = watchdog(child.id(), "kigan assemble (late end of stream)".into());
    let ws = ipc::waitset().unwrap();
    let _g = ws.attach_notification(ready.listener()).unwrap();
    let mut announced = Vec::new();
    while !announced.contains(&Stage::Assemble) {
        ipc::wait_once(&ws, Some(Duration::from_secs(1)), |_| {
            CallbackProgression::Continue
        })
        .unwrap();
        announced.extend(ready.take().unwrap());
    }
    assert_eq!(frames.subscribers(), 1);
    let left = frames.finish(&node, Duration::from_secs(30)).unwrap();
    if left != 0 {
        let _ = child.kill();
        let _ = child.wait();
    }
    assert_eq!(left, 0, "assemble never got the end of stream");
    let status = child.wait().expect("wait assemble");
    drop(guard);
    assert!(status.success(), "assemble ended with {status}");
}

/// Under `--restart never` a live run still stops at the first dead stage.
#[test]
fn restart_never_stops_a_live_run() {
    let (log, pid) = killed_stage_fails_the_run(&["--restart", "never"], 22, "infer");
    assert!(
        log.contains(&format!(
            "stage infer (pid {pid}) was killed by signal 9 (SIGKILL); stopping the other stages"
        )),
        "{log}"
    );
}

/// A real-time run over a short generated recording (seed `seed`) with `flags`, in which
/// `stage` is SIGKILLed once replay has started: the run must fail without restarting
/// it. Returns the launcher's log and the killed pid.
fn killed_stage_fails_the_run(flags: &[&str], seed: u64, stage: &str) -> (String, u32) {
    let dir = tempfile::tempdir().unwrap();
    let data = generated_recording(dir.path(), seed, 0.5);
    let prefix = Prefix::new(&format!("no-restart-{stage}-{seed}"));
    let mut args = flags.to_vec();
    args.extend(KILLED_RUN);
    args.extend(["--prefix", &prefix.0]);
    let run = launch(&args, &data);
    let (status, log, pid) = kill_once_replay_runs(run, stage, &format!("kill {stage}"));
    assert!(!status.success(), "the run succeeded:\n{log}");
    assert!(!log.contains("restarting it"), "{log}");
    (log, pid)
}

/// `--lossless --restart on-failure`: infer is stopped (SIGSTOP, so that windows pile up
/// unanswered) and then killed; the launcher starts a new infer, assemble sends it every
/// window metrics has not acknowledged, and the run ends with every window answered
/// exactly once: windows = predictions = scored + unscorable, nothing lost.
#[test]
fn killed_infer_in_a_lossless_run_loses_no_window() {
    let (r, _, _) = run_and_kill_with(
        &["--lossless", "--restart", "on-failure"],
        24,
        "infer",
        true,
    );
    let m = &r.metrics;
    assert_eq!(
        m.prediction_publishers.len(),
        2,
        "{:?}",
        m.prediction_publishers
    );
    let windows = windows_of(&r);
    assert!(windows > 100, "{windows} windows");
    let assemble = account(&r, "assemble");
    assert!(
        assemble.resent > 0,
        "the stopped infer left windows unanswered: {assemble:?}"
    );
    assert_eq!(m.passed_over, 0, "{r:?}");
    assert_eq!(m.predictions, windows, "every window answered once: {r:?}");
    assert_eq!(m.windows_scored + m.windows_unscorable, windows, "{r:?}");
    assert_eq!(m.agent_predictions, assemble.agents, "{r:?}");
    assert_eq!(
        m.dropped.windows_lost_in_infer_restarts,
        Some(0),
        "{:?}",
        m.dropped
    );
    assert_eq!(m.dropped.total, 0, "{:?}", m.dropped);
    eprintln!(
        "lossless restart: {windows} windows, {} resent, {} duplicates not scored twice",
        assemble.resent, m.duplicates
    );
}

/// Under `--lossless` only infer is restarted: a killed assemble fails the run, and the
/// launcher says why.
#[test]
fn a_lossless_run_restarts_only_infer() {
    let flags = ["--lossless", "--restart", "on-failure"];
    let (log, pid) = killed_stage_fails_the_run(&flags, 23, "assemble");
    assert!(
        log.contains(&format!(
            "stage assemble (pid {pid}) was killed by signal 9 (SIGKILL); under --lossless only infer is restarted"
        )),
        "{log}"
    );
}
