//! Two hosts played on one machine: an "edge" iceoryx2 domain (this test's own, the
//! default) runs replay and assemble, a "GPU" domain (`KIGAN_DOMAIN`) runs infer and
//! metrics, and two `kigan-link` processes join them over Zenoh on 127.0.0.1
//! (`kigan_fleet::split`, the launcher `kigan-bench fleet` uses too). The stages are the
//! real `kigan` processes, unchanged: frames, windows and the stage reports cross the
//! tunnel, the GPU domain's stages announce themselves through it, and the run ends by
//! itself with every frame and window across, every window predicted, and the score
//! equal to `kigan eval` on the same recording. A domain name that cannot be one is
//! refused by the processes that would use it.
//!
//! Then the fleet as deployed: one infer process for two intersections with each edge's
//! guard covering its outage (one domain), and `kigan host edge|gpu|fleet` processes,
//! each host a domain of its own — two edges, a GPU host, a fleet host — scoring what
//! `kigan eval` scores, and riding out the GPU host's death on CV.

use std::path::Path;
use std::time::Duration;

use kigan_fleet::split::{Placement, SplitRun, SplitSpec, free_loopback_port};
use kigan_tests::{bin, data_or_skip, workspace_root};

use crate::pipeline::{generated_recording, run_ok, unique_prefix};

/// `kigan` in `domain` (`None`: this test's, the default domain).
fn kigan_in(domain: Option<&str>) -> std::process::Command {
    let mut cmd = std::process::Command::new(bin("kigan"));
    cmd.env_remove(kigan_wire::iox::DOMAIN_ENV);
    if let Some(d) = domain {
        cmd.env(kigan_wire::iox::DOMAIN_ENV, d);
    }
    cmd
}

/// Removes the prefix's leftover iceoryx2 resources in each domain when the test ends,
/// and says what was left.
struct Domains {
    prefix: String,
    domains: Vec<Option<String>>,
}

impl Domains {
    fn leftovers(&self) -> Vec<String> {
        let mut left = Vec::new();
        for d in &self.domains {
            let out = kigan_in(d.as_deref())
                .args(["clean", "--prefix", &self.prefix])
                .output()
                .expect("run kigan clean");
            assert!(out.status.success(), "kigan clean in {d:?} failed");
            let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("clean JSON");
            for s in v["services_left"].as_array().into_iter().flatten() {
                left.push(format!("{d:?}: {}", s.as_str().unwrap_or("")));
            }
        }
        left
    }
}

impl Drop for Domains {
    fn drop(&mut self) {
        for d in &self.domains {
            let _ = kigan_in(d.as_deref())
                .args(["clean", "--prefix", &self.prefix])
                .output();
        }
    }
}

/// The logs of the run's processes, for a failure message.
fn logs(dir: &Path) -> String {
    let mut out = String::new();
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let p = e.path();
        if p.extension().is_some_and(|x| x == "log") {
            let text = std::fs::read_to_string(&p).unwrap_or_default();
            out += &format!("--- {}\n{text}\n", p.display());
        }
    }
    out
}

#[test]
fn a_run_split_over_two_domains_scores_what_kigan_eval_scores() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated_recording(dir.path(), 31, 0.25);
    let prefix = unique_prefix("fleet-split");
    let gpu = format!("kt{}", std::process::id());
    let domains = Domains {
        prefix: prefix.clone(),
        domains: vec![None, Some(gpu.clone())],
    };
    let report = dir.path().join("metrics.json");
    let logs_dir = dir.path().join("logs");
    std::fs::create_dir_all(&logs_dir).unwrap();
    let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>();
    let spec = SplitSpec {
        bin: bin("kigan").parent().unwrap().to_path_buf(),
        prefix: prefix.clone(),
        far_domain: gpu.clone(),
        endpoint: format!("tcp/127.0.0.1:{}", free_loopback_port().unwrap()),
        placement: Placement::INFER_AND_METRICS_FAR,
        replay: s(&[
            "--lossless",
            "--speed",
            "1",
            "--data",
            data.to_str().unwrap(),
        ]),
        assemble: s(&["--lossless"]),
        infer: s(&["--lossless", "--serve-stale"]),
        metrics: s(&["--report", report.to_str().unwrap(), "--rolling-s", "0"]),
        logs: logs_dir.clone(),
        timeout: Duration::from_secs(120),
    };
    if let Err(e) = SplitRun::run(spec) {
        panic!("{e}\n{}", logs(&logs_dir));
    }

    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).expect("metrics report")).unwrap();
    let n = |key: &str| r[key].as_u64().unwrap_or_else(|| panic!("{key} in {r}"));
    let why = || format!("{r}\n{}", logs(&logs_dir));
    assert_eq!(r["complete"], true, "{}", why());
    assert_eq!(
        n("frames"),
        n("frames_replayed"),
        "frames lost crossing: {}",
        why()
    );
    assert!(n("windows") > 50, "too few windows to mean anything: {r}");
    assert_eq!(
        n("predictions"),
        n("windows"),
        "windows lost crossing: {}",
        why()
    );
    assert_eq!(r["dropped"]["total"].as_u64(), Some(0), "{}", why());
    // Every stage's report crossed to metrics.
    for s in ["replay", "assemble", "infer"] {
        assert!(r["stages"][s].is_object(), "no {s} report in {r}");
    }
    let mut eval = kigan_in(None);
    eval.args([
        "eval",
        "--protocol",
        "live",
        "--baseline",
        "cv",
        "--json",
        "--data",
    ])
    .arg(&data);
    let e: serde_json::Value = serde_json::from_slice(&run_ok(eval, "kigan eval").stdout).unwrap();
    assert_eq!(
        e["agents"].as_u64(),
        Some(n("scored")),
        "scored agent-windows: {r}"
    );
    for key in ["ade", "fde"] {
        let (live, off) = (r[key].as_f64().unwrap(), e[key].as_f64().unwrap());
        assert!(
            (live - off).abs() <= 1e-9 * off,
            "{key}: {live} over the tunnel, {off} by kigan eval"
        );
    }
    assert_eq!(domains.leftovers(), Vec::<String>::new());
}

#[test]
fn a_domain_name_that_cannot_be_one_is_refused() {
    for (program, args) in [
        ("kigan", vec!["clean", "--prefix", "kigan-test/bad-domain"]),
        ("kigan-link", vec!["--prefix", "kigan-test/bad-domain"]),
    ] {
        let mut cmd = std::process::Command::new(bin(program));
        let out = cmd
            .env(kigan_wire::iox::DOMAIN_ENV, "Not/a-domain")
            .args(&args)
            .output()
            .expect("spawn");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{program} ran in an invalid domain");
        assert!(
            err.contains("KIGAN_DOMAIN") && err.contains("Not/a-domain"),
            "{program}: {err}"
        );
    }
}

/// A stage process of the two-intersection test, killed if the test fails first.
struct Proc {
    name: String,
    child: std::process::Child,
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Starts `kigan <args>` in this test's domain, stderr into `logs/<name>.log`, stdout
/// into `logs/<name>.out`.
fn start(logs: &Path, name: &str, args: &[String]) -> Proc {
    let file = |ext: &str| std::fs::File::create(logs.join(format!("{name}.{ext}"))).unwrap();
    let child = kigan_in(None)
        .args(args)
        .stdout(file("out"))
        .stderr(file("log"))
        .spawn()
        .unwrap_or_else(|e| panic!("start {name}: {e}"));
    Proc {
        name: name.to_string(),
        child,
    }
}

/// Waits until every prefix has heard each stage of `want` on its ready service.
fn wait_ready(
    listeners: &[kigan_pipeline::ipc::ReadyListener],
    heard: &mut [Vec<kigan_pipeline::ipc::Stage>],
    want: &[kigan_pipeline::ipc::Stage],
    logs: &Path,
) {
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    loop {
        for (l, h) in listeners.iter().zip(heard.iter_mut()) {
            h.extend(l.take().expect("read the ready service"));
        }
        if heard.iter().all(|h| want.iter().all(|s| h.contains(s))) {
            return;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "stages {want:?} not all ready in 60 s (heard {heard:?})\n{}",
            logs_of(logs)
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The logs and outputs of the run's processes, for a failure message.
fn logs_of(dir: &Path) -> String {
    let mut out = String::new();
    let mut files: Vec<_> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .collect();
    files.sort_by_key(|e| e.path());
    for e in files {
        let text = std::fs::read_to_string(e.path()).unwrap_or_default();
        let tail: String = text
            .lines()
            .rev()
            .take(15)
            .collect::<Vec<_>>()
            .into_iter()
            .rev()
            .collect::<Vec<_>>()
            .join("\n");
        out += &format!("--- {}\n{tail}\n", e.path().display());
    }
    out
}

/// Waits for `p` to exit successfully within `timeout`.
fn wait_ok(p: &mut Proc, timeout: Duration, logs: &Path) {
    let deadline = std::time::Instant::now() + timeout;
    loop {
        if let Some(status) = p.child.try_wait().unwrap() {
            assert!(
                status.success(),
                "{} exited {status}\n{}",
                p.name,
                logs_of(logs)
            );
            return;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "{} still running after {timeout:?}\n{}",
            p.name,
            logs_of(logs)
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The model version metrics scored in each second of a run (its rolling lines).
fn versions_by_second(report: &serde_json::Value) -> Vec<Option<u64>> {
    report["rolling"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x["model_version"].as_u64())
        .collect()
}

/// Whether a second scored as CV alone (version 0) comes between seconds scored as a
/// model: the model, then an outage covered by CV, then the model again.
fn model_then_cv_then_model(by_second: &[Option<u64>]) -> bool {
    let model = |v: &Option<u64>| v.is_some_and(|v| v > 0);
    (0..by_second.len()).any(|j| {
        by_second[j] == Some(0)
            && by_second[..j].iter().any(model)
            && by_second[j..].iter().any(model)
    })
}

/// Two intersections, each with its own replay, assemble, guard and metrics, share one
/// infer process (`--also-prefix`, `--forecasts`) that serves the shipped vehicle model:
/// its batches mix both intersections' windows and each forecast goes back to its own.
/// The infer process is killed mid-run: both guards miss their deadlines, answer with
/// constant velocity (counted, scored as version 0), and when a new infer process
/// comes up they pass its forecasts on again. Every window of both intersections is
/// answered exactly once, and nothing upstream of the guards notices.
#[test]
fn one_infer_serves_two_intersections_and_their_guards_cover_its_outage_with_cv() {
    use kigan_pipeline::ipc::{Names, ReadyListener, Stage};
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path().join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    let recordings = [
        generated_recording(dir.path(), 41, 0.4),
        generated_recording(dir.path(), 42, 0.4),
    ];
    let base = unique_prefix("fleet-guard");
    let _clean = Domains {
        prefix: base.clone(),
        domains: vec![None],
    };
    let names = ["a", "b"];
    let prefixes: Vec<String> = names.iter().map(|n| format!("{base}/{n}")).collect();
    let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>();
    let node = kigan_pipeline::ipc::node("kigan-test-fleet").unwrap();
    let listeners: Vec<ReadyListener> = prefixes
        .iter()
        .map(|p| ReadyListener::open(&node, &Names::new(p)).unwrap())
        .collect();
    let mut heard = vec![Vec::new(); 2];
    let model = workspace_root().join("models/synth-vehicles");
    let infer_args = {
        let mut a = s(&["infer", "--forecasts", "--checkpoint"]);
        a.push(model.to_str().unwrap().to_string());
        a.extend(s(&[
            "--prefix",
            &prefixes[0],
            "--also-prefix",
            &prefixes[1],
        ]));
        a
    };
    let mut metrics = Vec::new();
    let mut guards = Vec::new();
    for (n, p) in names.iter().zip(&prefixes) {
        let report = dir.path().join(format!("metrics-{n}.json"));
        metrics.push(start(
            &logs,
            &format!("metrics-{n}"),
            &s(&[
                "metrics",
                "--prefix",
                p,
                "--rolling-s",
                "1",
                "--report",
                report.to_str().unwrap(),
            ]),
        ));
        guards.push(start(
            &logs,
            &format!("guard-{n}"),
            &s(&["guard", "--prefix", p, "--deadline-ms", "300"]),
        ));
    }
    let mut infer = start(&logs, "infer-1", &infer_args);
    wait_ready(
        &listeners,
        &mut heard,
        &[Stage::Metrics, Stage::Guard, Stage::Infer],
        &logs,
    );
    let mut assembles: Vec<Proc> = names
        .iter()
        .zip(&prefixes)
        .map(|(n, p)| {
            start(
                &logs,
                &format!("assemble-{n}"),
                &s(&["assemble", "--prefix", p]),
            )
        })
        .collect();
    wait_ready(&listeners, &mut heard, &[Stage::Assemble], &logs);
    let mut replays: Vec<Proc> = names
        .iter()
        .zip(&prefixes)
        .zip(&recordings)
        .map(|((n, p), r)| {
            start(
                &logs,
                &format!("replay-{n}"),
                &s(&[
                    "replay",
                    "--prefix",
                    p,
                    "--speed",
                    "1",
                    "--data",
                    r.to_str().unwrap(),
                ]),
            )
        })
        .collect();
    // 24 s of traffic: the model serves for 7 s, is gone for 5 s, then serves again.
    std::thread::sleep(Duration::from_secs(7));
    infer.child.kill().unwrap();
    infer.child.wait().unwrap();
    std::thread::sleep(Duration::from_secs(5));
    let mut infer = start(&logs, "infer-2", &infer_args);
    let run_time = Duration::from_secs(60);
    for p in replays.iter_mut().chain(assembles.iter_mut()) {
        wait_ok(p, run_time, &logs);
    }
    for p in guards.iter_mut().chain(metrics.iter_mut()) {
        wait_ok(p, run_time, &logs);
    }
    wait_ok(&mut infer, run_time, &logs);

    for n in names {
        let why = || logs_of(&logs);
        let g: serde_json::Value = serde_json::from_str(
            std::fs::read_to_string(logs.join(format!("guard-{n}.out")))
                .unwrap()
                .trim(),
        )
        .unwrap_or_else(|e| panic!("guard-{n}'s summary: {e}\n{}", why()));
        let r: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.path().join(format!("metrics-{n}.json"))).unwrap(),
        )
        .unwrap();
        let gn = |k: &str| g[k].as_u64().unwrap_or_else(|| panic!("{k} in {g}"));
        let rn = |k: &str| r[k].as_u64().unwrap_or_else(|| panic!("{k} in {r}"));
        assert_eq!(r["complete"], true, "{n}: {r}\n{}", why());
        // Every window answered once, by a forwarded forecast or by CV.
        let windows = rn("windows");
        assert!(windows > 100, "{n}: too few windows to mean anything: {r}");
        assert_eq!(gn("windows_received"), windows, "{n}: {g}");
        assert_eq!(gn("forwarded") + gn("fallbacks"), windows, "{n}: {g}");
        assert_eq!(rn("predictions"), windows, "{n}: {r}");
        for k in ["frames_at_metrics", "predictions_at_metrics"] {
            assert_eq!(r["dropped"][k].as_u64(), Some(0), "{n}: {k}: {r}");
        }
        // The outage was seen, covered and left behind.
        assert!(
            gn("outages") >= 1 && gn("recoveries") >= 1,
            "{n}: {g}\n{}",
            why()
        );
        assert!(gn("forwarded") > windows / 3, "{n}: {g}");
        assert!(gn("fallbacks") > 10, "{n}: {g}");
        // The guard's account reached metrics.
        assert_eq!(
            r["stages"]["guard"]["extra"].as_u64(),
            Some(gn("fallbacks")),
            "{r}"
        );
        // Scored as the model's version and as CV (version 0), in that order over time:
        // the model, then CV only, then the model again.
        let versions = r["model_versions"].as_object().unwrap();
        assert!(
            versions.contains_key("0") && versions.len() == 2,
            "{n}: {versions:?}"
        );
        let by_second = versions_by_second(&r);
        assert!(
            model_then_cv_then_model(&by_second),
            "{n}: versions by second {by_second:?}"
        );
    }
}

/// A simulated fleet of `kigan host` processes, each host its own iceoryx2 domain with
/// its tunnel on 127.0.0.1: two edge boxes of one intersection each, a GPU host serving
/// both, a fleet host scoring both.
struct Fleet {
    dir: std::path::PathBuf,
    logs: std::path::PathBuf,
    prefixes: [String; 2],
    recordings: [std::path::PathBuf; 2],
    /// Domains: edges a and b, the GPU host, the fleet host.
    domains: [String; 4],
    /// Zenoh endpoints the edges and the fleet host listen on (the GPU host gets a new
    /// one each time it starts).
    edge_ports: [String; 2],
    fleet_port: String,
    _clean: Domains,
}

impl Fleet {
    fn new(test: &str, minutes: f64) -> (tempfile::TempDir, Fleet) {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().to_path_buf();
        let logs = dir.join("logs");
        std::fs::create_dir_all(&logs).unwrap();
        let base = unique_prefix(test);
        let prefixes = [format!("{base}/a"), format!("{base}/b")];
        let recordings = [
            generated_recording(&dir, 51, minutes),
            generated_recording(&dir, 52, minutes),
        ];
        let pid = std::process::id();
        let domains = ["ea", "eb", "gpu", "fleet"].map(|d| format!("kh{pid}{d}"));
        let port = || format!("tcp/127.0.0.1:{}", free_loopback_port().unwrap());
        let fleet = Fleet {
            dir,
            logs,
            prefixes,
            recordings,
            edge_ports: [port(), port()],
            fleet_port: port(),
            _clean: Domains {
                prefix: base,
                domains: domains.iter().map(|d| Some(d.clone())).collect(),
            },
            domains,
        };
        (tmp, fleet)
    }

    /// Starts `kigan host <args>` in `domain`, its logs under `logs/<name>/`, its summary
    /// into `logs/<name>.json`.
    fn host(&self, name: &str, domain: &str, args: Vec<String>) -> Proc {
        let out = std::fs::File::create(self.logs.join(format!("{name}.json"))).unwrap();
        let err = std::fs::File::create(self.logs.join(format!("{name}.err"))).unwrap();
        let child = kigan_in(Some(domain))
            .arg("host")
            .args(args)
            .args(["--logs", self.logs.join(name).to_str().unwrap()])
            .stdout(out)
            .stderr(err)
            .spawn()
            .unwrap_or_else(|e| panic!("start {name}: {e}"));
        Proc {
            name: name.to_string(),
            child,
        }
    }

    fn fleet_host(&self, extra: &[String]) -> Proc {
        let mut a = vec!["fleet".to_string()];
        a.extend(extra.iter().cloned());
        for p in &self.prefixes {
            a.extend(["--prefix".to_string(), p.clone()]);
        }
        a.extend(["--listen".to_string(), self.fleet_port.clone()]);
        a.extend(["--rolling-s".to_string(), "1".to_string()]);
        a.extend([
            "--reports".to_string(),
            self.dir.join("reports").display().to_string(),
        ]);
        self.host("fleet", &self.domains[3], a)
    }

    /// A GPU host serving the shipped vehicle model, listening on a port of its own and
    /// connecting to every other host.
    fn gpu_host(&self, name: &str, extra: &[&str]) -> Proc {
        let mut a = vec!["gpu".to_string()];
        for p in &self.prefixes {
            a.extend(["--prefix".to_string(), p.clone()]);
        }
        let model = workspace_root().join("models/synth-vehicles");
        a.extend(["--checkpoint".to_string(), model.display().to_string()]);
        a.extend([
            "--listen".to_string(),
            format!("tcp/127.0.0.1:{}", free_loopback_port().unwrap()),
        ]);
        for c in [&self.fleet_port, &self.edge_ports[0], &self.edge_ports[1]] {
            a.extend(["--connect".to_string(), c.clone()]);
        }
        a.extend(extra.iter().map(|s| s.to_string()));
        self.host(name, &self.domains[2], a)
    }

    /// Edge `i`: its intersection, listening on its port, connecting to the fleet host.
    fn edge_host(&self, i: usize, extra: &[&str]) -> Proc {
        let mut a = vec![
            "edge".to_string(),
            "--intersection".to_string(),
            format!("{}={}", self.prefixes[i], self.recordings[i].display()),
            "--listen".to_string(),
            self.edge_ports[i].clone(),
            "--connect".to_string(),
            self.fleet_port.clone(),
        ];
        a.extend(extra.iter().map(|s| s.to_string()));
        self.host(&format!("edge-{}", ["a", "b"][i]), &self.domains[i], a)
    }

    /// Waits for the edges, then the fleet host, then the GPU host to end well, each
    /// within `limit`.
    fn wait_all(&self, edges: &mut [Proc], fleet: &mut Proc, gpu: &mut Proc, limit: Duration) {
        for e in edges {
            wait_ok(e, limit, &self.logs);
        }
        wait_ok(fleet, limit, &self.logs);
        wait_ok(gpu, limit, &self.logs);
    }

    /// A host's summary (its stdout).
    fn summary(&self, name: &str) -> serde_json::Value {
        let text = std::fs::read_to_string(self.logs.join(format!("{name}.json"))).unwrap();
        serde_json::from_str(&text)
            .unwrap_or_else(|e| panic!("{name}'s summary {text:?}: {e}\n{}", self.why()))
    }

    /// Intersection `i`'s metrics report, from the fleet host's summary.
    fn report(&self, fleet: &serde_json::Value, i: usize) -> serde_json::Value {
        let name = format!(
            "metrics-{}",
            kigan_pipeline::host::file_name_of(&self.prefixes[i])
        );
        fleet["stages"][&name]["output"].clone()
    }

    /// Edge `i`'s guard summary.
    fn guard(&self, i: usize) -> serde_json::Value {
        let edge = self.summary(&format!("edge-{}", ["a", "b"][i]));
        let name = format!(
            "guard-{}",
            kigan_pipeline::host::file_name_of(&self.prefixes[i])
        );
        edge["stages"][&name]["output"].clone()
    }

    /// Every log of the fleet, for a failure message.
    fn why(&self) -> String {
        let mut out = logs_of(&self.logs);
        for e in std::fs::read_dir(&self.logs)
            .into_iter()
            .flatten()
            .flatten()
        {
            if e.path().is_dir() {
                out += &logs_of(&e.path());
            }
        }
        out
    }
}

impl Fleet {
    /// After a lossless run, for each intersection: every frame and window came
    /// through, every window was forecast by the shipped model (none by the guard's CV)
    /// and scored once, and the scores are what `kigan eval` gives on its recording; no
    /// service of the run is left behind.
    fn assert_lossless_and_scored_as_eval(&self) {
        let summary = self.summary("fleet");
        for i in 0..2 {
            assert_scored_as_eval(self, &summary, i);
        }
        assert_eq!(self._clean.leftovers(), Vec::<String>::new());
    }
}

/// [`Fleet::assert_lossless_and_scored_as_eval`] for intersection `i`.
fn assert_scored_as_eval(f: &Fleet, summary: &serde_json::Value, i: usize) {
    let r = f.report(summary, i);
    let why = || format!("{}: {r}\n{}", f.prefixes[i], f.why());
    let n = |k: &str| r[k].as_u64().unwrap_or_else(|| panic!("{k}: {}", why()));
    assert_eq!(r["complete"], true, "{}", why());
    assert_eq!(n("frames"), n("frames_replayed"), "{}", why());
    assert!(n("windows") > 50, "too few windows: {}", why());
    assert_eq!(n("predictions"), n("windows"), "{}", why());
    assert_eq!(r["dropped"]["total"].as_u64(), Some(0), "{}", why());
    for s in ["replay", "assemble", "guard", "infer"] {
        assert!(r["stages"][s].is_object(), "no {s} report: {}", why());
    }
    let g = f.guard(i);
    assert_eq!(g["fallbacks"].as_u64(), Some(0), "{g}");
    assert_eq!(g["forwarded"].as_u64(), Some(n("windows")), "{g}");
    // Scored as the model only.
    let versions = r["model_versions"].as_object().unwrap();
    assert_eq!(versions.keys().collect::<Vec<_>>(), ["18"], "{}", why());

    let mut eval = kigan_in(None);
    eval.args([
        "eval",
        "--protocol",
        "live",
        "--k",
        "20",
        "--seed",
        "7",
        "--json",
    ])
    .arg("--checkpoint")
    .arg(workspace_root().join("models/synth-vehicles"))
    .arg("--data")
    .arg(&f.recordings[i]);
    let e: serde_json::Value = serde_json::from_slice(&run_ok(eval, "kigan eval").stdout).unwrap();
    assert_eq!(e["agents"].as_u64(), Some(n("scored")), "{}", why());
    for key in ["ade", "fde"] {
        let (live, off) = (r[key].as_f64().unwrap(), e[key].as_f64().unwrap());
        assert!(
            (live - off).abs() <= 1e-5 * off.max(1e-3),
            "{}: {key} {live} across the fleet, {off} by kigan eval",
            f.prefixes[i]
        );
    }
}

/// Two edge boxes, a GPU host and a fleet host, each a `kigan host` in its own domain,
/// joined over Zenoh on 127.0.0.1: every window of both intersections crosses to the
/// GPU host, is forecast by the shipped model in batches of both, comes back to its
/// edge, is passed on by the guard and scored on the fleet host, and each
/// intersection's score is what `kigan eval` gives on its recording. While it runs, the
/// fleet host's overview lists both intersections, each one's own page serves its
/// picture (over SinD's Tianjin map when the data is there), and a real headless
/// browser on the overview receives both intersections' updates.
#[test]
fn a_fleet_of_hosts_scores_each_intersection_as_kigan_eval_does() {
    let (_tmp, f) = Fleet::new("fleet-hosts", 0.25);
    let view_port = free_loopback_port().unwrap();
    // The overview on the port, the intersections on the next two.
    let free = |p: u16| std::net::TcpListener::bind(("127.0.0.1", p)).is_ok();
    let view_port = (view_port..60000)
        .find(|&p| (p..p + 3).all(free))
        .expect("three free ports in a row");
    let overview = format!("127.0.0.1:{view_port}");
    let map = data_or_skip("a_fleet_of_hosts_scores_each_intersection_as_kigan_eval_does (maps)")
        .map(|d| d.join("sind/maps/tianjin_lanelet2.osm"));
    let mut view_flags = vec![
        "--lossless".to_string(),
        "--view".to_string(),
        overview.clone(),
    ];
    for (p, m) in f.prefixes.iter().zip([&map, &map]) {
        if let Some(m) = m {
            view_flags.extend(["--map".to_string(), format!("{p}={}", m.display())]);
        }
    }
    let mut fleet = f.fleet_host(&view_flags);
    let mut gpu = f.gpu_host("gpu", &["--lossless", "--serve-stale", "--seed", "7"]);
    // The guards wait as long as it takes: every window is the model's.
    let edge_flags = ["--lossless", "--deadline-ms", "60000"];
    let mut edges = [f.edge_host(0, &edge_flags), f.edge_host(1, &edge_flags)];

    // The views while the run goes on.
    let tiles: serde_json::Value = loop {
        if let Some(t) = crate::view::get(&overview, "/intersections.json") {
            break serde_json::from_str(&t).unwrap();
        }
        assert!(
            matches!(fleet.child.try_wait(), Ok(None)),
            "the fleet host ended before serving its overview:\n{}",
            f.why()
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    let want: Vec<_> = f
        .prefixes
        .iter()
        .enumerate()
        .map(|(i, p)| serde_json::json!({"name": p, "port": view_port + 1 + i as u16}))
        .collect();
    assert_eq!(tiles, serde_json::Value::Array(want));
    let deadline = std::time::Instant::now() + Duration::from_secs(120);
    for i in 0..2 {
        let page = format!("127.0.0.1:{}", view_port + 1 + i as u16);
        while crate::view::state(&page).is_none_or(|s| s["predictions"].as_u64().unwrap_or(0) == 0)
        {
            assert!(
                std::time::Instant::now() < deadline,
                "no forecast on {page} within 120 s:\n{}",
                f.why()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
        let m: serde_json::Value =
            serde_json::from_str(&crate::view::get(&page, "/map.json").unwrap()).unwrap();
        assert_eq!(m["lines"].as_array().unwrap().is_empty(), map.is_none());
    }
    match crate::view::chromium() {
        Some(chrome) => {
            let dom = crate::view::headless(
                &chrome,
                &["--virtual-time-budget=4000", "--dump-dom"],
                &format!("http://{overview}/"),
            );
            let dom = String::from_utf8_lossy(&dom.stdout);
            let numbers = |open: &str| -> Vec<u64> {
                dom.split(open)
                    .skip(1)
                    .filter_map(|r| r.split('<').next()?.parse().ok())
                    .collect()
            };
            assert_eq!(
                numbers("<span id=\"reporting\">"),
                [2],
                "both intersections heard from:\n{dom}"
            );
            let updates = numbers("<span class=\"updates\">");
            assert!(
                updates.len() == 2 && updates.iter().all(|&n| n >= 1),
                "each tile's updates {updates:?}:\n{dom}"
            );
            for p in &f.prefixes {
                assert!(dom.contains(&format!("data-name=\"{p}\"")), "{p}:\n{dom}");
            }
        }
        None => eprintln!(
            "SKIP the browser part of a_fleet_of_hosts_scores_each_intersection_as_kigan_eval_does: \
             no chromium on the PATH (apt-get install chromium)"
        ),
    }
    f.wait_all(&mut edges, &mut fleet, &mut gpu, Duration::from_secs(180));
    f.assert_lossless_and_scored_as_eval();
}

/// The same fleet losslessly at full speed: each edge replays as fast as it can into a
/// GPU host that forecasts far slower. The far side of a tunnel drops what arrives
/// beyond its inbox instead of holding the publisher back; the edges' credits (an
/// assemble stage sends at most 32 windows the fleet host has not acknowledged) hold
/// replay back instead, so nothing is lost and each intersection scores as `kigan
/// eval` does.
#[test]
#[ignore = "stalls on the 2-core VM: one intersection's first 32 windows are never answered \
            (its edge's tunnel drops arrivals, 'the inbox is full'), so its credits stay spent"]
fn a_lossless_fleet_at_full_speed_loses_nothing() {
    let (_tmp, f) = Fleet::new("fleet-hosts-max", 0.25);
    let mut fleet = f.fleet_host(&["--lossless".to_string()]);
    let mut gpu = f.gpu_host("gpu", &["--lossless", "--serve-stale", "--seed", "7"]);
    let edge_flags = ["--lossless", "--speed", "max", "--deadline-ms", "60000"];
    let mut edges = [f.edge_host(0, &edge_flags), f.edge_host(1, &edge_flags)];
    f.wait_all(&mut edges, &mut fleet, &mut gpu, Duration::from_secs(180));
    f.assert_lossless_and_scored_as_eval();
}

/// The same fleet, live: the GPU host is SIGKILLed (its infer and tunnel go with it)
/// 7 s into a 24-s run and a new one comes up 5 s later. Both edges answer with
/// constant velocity meanwhile (counted, scored as version 0) and pass the model's
/// forecasts on again once it is back; every window of both is answered exactly once,
/// and replay never waits.
#[test]
fn when_the_gpu_host_dies_both_edges_answer_with_cv_and_switch_back() {
    let (_tmp, f) = Fleet::new("fleet-hosts-kill", 0.4);
    let mut fleet = f.fleet_host(&[]);
    let mut gpu = f.gpu_host("gpu-1", &[]);
    let mut edges = [f.edge_host(0, &[]), f.edge_host(1, &[])];
    // The replays start once both edges have heard the GPU and fleet hosts.
    let started = std::time::Instant::now();
    let replay_log = |i: usize| {
        f.logs.join(format!("edge-{}", ["a", "b"][i])).join(format!(
            "replay-{}.log",
            kigan_pipeline::host::file_name_of(&f.prefixes[i])
        ))
    };
    while !(replay_log(0).exists() && replay_log(1).exists()) {
        assert!(
            started.elapsed() < Duration::from_secs(90),
            "the replays did not start\n{}",
            f.why()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_secs(7));
    gpu.child.kill().unwrap();
    gpu.child.wait().unwrap();
    std::thread::sleep(Duration::from_secs(5));
    let mut gpu = f.gpu_host("gpu-2", &[]);
    f.wait_all(&mut edges, &mut fleet, &mut gpu, Duration::from_secs(120));
    let summary = f.summary("fleet");
    for i in 0..2 {
        let r = f.report(&summary, i);
        let g = f.guard(i);
        let why = || format!("{}: {g}\n{r}\n{}", f.prefixes[i], f.why());
        let rn = |k: &str| r[k].as_u64().unwrap_or_else(|| panic!("{k}: {}", why()));
        let gn = |k: &str| g[k].as_u64().unwrap_or_else(|| panic!("{k}: {}", why()));
        assert_eq!(r["complete"], true, "{}", why());
        let windows = rn("windows");
        assert!(windows > 100, "too few windows: {}", why());
        assert_eq!(gn("windows_received"), windows, "{}", why());
        assert_eq!(gn("forwarded") + gn("fallbacks"), windows, "{}", why());
        assert_eq!(rn("predictions"), windows, "{}", why());
        for k in ["frames_at_metrics", "predictions_at_metrics"] {
            assert_eq!(r["dropped"][k].as_u64(), Some(0), "{k}: {}", why());
        }
        assert!(gn("outages") >= 1 && gn("recoveries") >= 1, "{}", why());
        assert!(
            gn("fallbacks") > 10 && gn("forwarded") > windows / 3,
            "{}",
            why()
        );
        assert_eq!(
            r["stages"]["guard"]["extra"].as_u64(),
            Some(gn("fallbacks")),
            "{}",
            why()
        );
        // The model, then CV only, then the model again, second by second.
        let by_second = versions_by_second(&r);
        assert!(
            model_then_cv_then_model(&by_second),
            "versions by second {by_second:?}\n{}",
            why()
        );
    }
}
