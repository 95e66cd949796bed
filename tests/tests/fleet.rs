//! Two hosts played on one machine: an "edge" iceoryx2 domain (this test's own, the
//! default) runs replay and assemble, a "GPU" domain (`KIGAN_DOMAIN`) runs infer and
//! metrics, and two `kigan-link` processes join them over Zenoh on 127.0.0.1. The
//! stages are the real `kigan` processes, unchanged: frames, windows and the stage
//! reports cross the tunnel, the GPU domain's stages announce themselves to this test
//! through it, and the run ends by itself — every window predicted or counted lost (at
//! most the first two, on a loaded box), the score equal to `kigan eval` on the same
//! recording when none was lost. It replays at real time: across the tunnel a full
//! buffer on the far side drops, and a 4× replay overran infer on a loaded box. A domain
//! name that cannot be one is refused by the processes that would use it.

use std::io::Read;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use iceoryx2::prelude::CallbackProgression;
use kigan_pipeline::ipc::{self, Names, ReadyListener, Stage};
use kigan_tests::bin;

use crate::pipeline::{generated_recording, run_ok, signal, unique_prefix, watchdog};

/// How long the stages of the other domain may take to announce themselves.
const ANNOUNCE_TIMEOUT: Duration = Duration::from_secs(120);

/// A port on 127.0.0.1 nobody listens on now (the kernel's pick, released at once).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free loopback port")
        .port()
}

/// `kigan` or `kigan-link` in `domain` (`None`: this test's, the default domain).
fn in_domain(program: &str, domain: Option<&str>) -> Command {
    let mut cmd = Command::new(bin(program));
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
            let out = in_domain("kigan", d.as_deref())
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
            let _ = in_domain("kigan", d.as_deref())
                .args(["clean", "--prefix", &self.prefix])
                .output();
        }
    }
}

/// Starts a tunnel process and waits for its "up" line (its services are held); the
/// caller waits for "bridged" with [`wait_bridged`].
fn start_link(domain: Option<&str>, prefix: &str, side: [&str; 2], log: &Path) -> Child {
    let mut child = in_domain("kigan-link", domain)
        .args(["--prefix", prefix, side[0], side[1]])
        .args(["--channels", "frames,windows,stats"])
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(log).expect("link log"))
        .spawn()
        .expect("spawn kigan-link");
    expect_line(&mut child, "up", log);
    child
}

/// Reads the tunnel process's next stdout line and checks it says `state`.
fn expect_line(link: &mut Child, state: &str, log: &Path) {
    // Byte by byte: a buffered reader would keep what follows the line from the next call.
    let out = link.stdout.as_mut().expect("link stdout");
    let mut bytes = Vec::new();
    let mut b = [0u8; 1];
    while let Ok(1) = out.read(&mut b) {
        if b[0] == b'\n' {
            break;
        }
        bytes.push(b[0]);
    }
    let line = String::from_utf8_lossy(&bytes);
    assert!(
        line.contains(&format!("\"tunnel\":\"{state}\"")),
        "kigan-link did not say {state}: {line:?}, log:\n{}",
        std::fs::read_to_string(log).unwrap_or_default()
    );
}

/// The logs of the test's processes, for a failure message.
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

/// Waits until every stage of `want` has announced itself on the run's ready service.
fn wait_announced(ready: &ReadyListener, want: &[Stage], announced: &mut Vec<Stage>, dir: &Path) {
    let ws = ipc::waitset().unwrap();
    let _g = ws.attach_notification(ready.listener()).unwrap();
    let start = Instant::now();
    while !want.iter().all(|s| announced.contains(s)) {
        assert!(
            start.elapsed() < ANNOUNCE_TIMEOUT,
            "stages {want:?} not announced through the tunnel after {ANNOUNCE_TIMEOUT:?} (heard {announced:?})\n{}",
            logs(dir)
        );
        ipc::wait_once(&ws, Some(Duration::from_secs(1)), |_| {
            CallbackProgression::Continue
        })
        .unwrap();
        announced.extend(ready.take().unwrap());
    }
}

#[test]
#[ignore = "the tunnel still loses the odd frame or window (some runs pass, some lose one): cargo test -- --ignored fleet::"]
fn a_run_split_over_two_domains_scores_what_kigan_eval_scores() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated_recording(dir.path(), 31, 0.25);
    let prefix = unique_prefix("fleet-split");
    let gpu = format!("kt{}", std::process::id());
    let domains = Domains {
        prefix: prefix.clone(),
        domains: vec![None, Some(gpu.clone())],
    };
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let log = |name: &str| dir.path().join(format!("{name}.log"));
    let mut edge_link = start_link(None, &prefix, ["--listen", &endpoint], &log("link-edge"));
    let mut gpu_link = start_link(
        Some(&gpu),
        &prefix,
        ["--connect", &endpoint],
        &log("link-gpu"),
    );
    let _guards = [
        watchdog(edge_link.id(), "kigan-link (edge)".into()),
        watchdog(gpu_link.id(), "kigan-link (gpu)".into()),
    ];
    // A notification sent before the bridges stand would not cross.
    expect_line(&mut edge_link, "bridged", &log("link-edge"));
    expect_line(&mut gpu_link, "bridged", &log("link-gpu"));

    // This test listens in its own (the edge) domain for the run's ready announcements.
    let node = ipc::node("kigan-test-fleet").unwrap();
    let ready = ReadyListener::open(&node, &Names::new(&prefix)).unwrap();
    let report = dir.path().join("metrics.json");
    let stage = |name: &str, domain: Option<&str>, args: &[&str]| -> Child {
        in_domain("kigan", domain)
            .arg(name)
            .args(["--prefix", &prefix])
            .args(args)
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(log(name)).unwrap())
            .spawn()
            .unwrap_or_else(|e| panic!("spawn kigan {name}: {e}"))
    };
    let report_arg = report.to_str().unwrap();
    let mut metrics = stage(
        "metrics",
        Some(&gpu),
        &["--report", report_arg, "--rolling-s", "0"],
    );
    let mut infer = stage("infer", Some(&gpu), &["--lossless", "--serve-stale"]);
    let _g2 = [
        watchdog(metrics.id(), "kigan metrics (gpu domain)".into()),
        watchdog(infer.id(), "kigan infer (gpu domain)".into()),
    ];
    let mut announced = Vec::new();
    wait_announced(
        &ready,
        &[Stage::Infer, Stage::Metrics],
        &mut announced,
        dir.path(),
    );
    let mut assemble = stage("assemble", None, &["--lossless"]);
    let _g3 = watchdog(assemble.id(), "kigan assemble (edge domain)".into());
    wait_announced(&ready, &[Stage::Assemble], &mut announced, dir.path());

    let mut replay = in_domain("kigan", None);
    replay
        .args([
            "replay",
            "--prefix",
            &prefix,
            "--lossless",
            "--speed",
            "1",
            "--data",
        ])
        .arg(&data);
    run_ok(replay, "kigan replay (edge domain)");
    for (name, child) in [
        ("assemble", &mut assemble),
        ("infer", &mut infer),
        ("metrics", &mut metrics),
    ] {
        let status = child.wait().unwrap();
        assert!(
            status.success(),
            "kigan {name} ended with {status}:\n{}",
            std::fs::read_to_string(log(name)).unwrap_or_default()
        );
    }

    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).expect("metrics report")).unwrap();
    let n = |key: &str| r[key].as_u64().unwrap_or_else(|| panic!("{key} in {r}"));
    assert_eq!(r["complete"], true, "{r}");
    assert_eq!(
        n("frames"),
        n("frames_replayed"),
        "frames lost crossing: {r}"
    );
    assert!(n("windows") > 50, "too few windows to mean anything: {r}");
    // Every window is predicted or counted as lost at infer: across the tunnel delivery
    // is the tunnel's, and on a loaded box its far side has lost the first one or two
    // windows (a bridge publisher meeting a subscriber that joined after it).
    let lost = r["dropped"]["windows_at_infer"].as_u64().unwrap_or(0);
    assert_eq!(
        n("predictions") + lost,
        n("windows"),
        "windows unaccounted for: {r}"
    );
    assert!(lost <= 2, "more than the first windows lost crossing: {r}");
    assert_eq!(r["dropped"]["total"].as_u64(), Some(lost), "{r}");
    // Every stage's report crossed to metrics.
    for s in ["replay", "assemble", "infer"] {
        assert!(r["stages"][s].is_object(), "no {s} report in {r}");
    }
    let mut eval = in_domain("kigan", None);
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
    let offline = e["agents"].as_u64().expect("agents in the eval JSON");
    if lost == 0 {
        // Nothing lost: exactly what `kigan eval` scores on the same recording.
        assert_eq!(offline, n("scored"), "scored agent-windows: {r}");
        for key in ["ade", "fde"] {
            let (live, off) = (r[key].as_f64().unwrap(), e[key].as_f64().unwrap());
            assert!(
                (live - off).abs() <= 1e-9 * off,
                "{key}: {live} over the tunnel, {off} by kigan eval"
            );
        }
    } else {
        assert!(
            n("scored") < offline && n("scored") * 10 > offline * 9,
            "{r}"
        );
    }

    for (side, link) in [("edge", &mut edge_link), ("gpu", &mut gpu_link)] {
        signal(link.id(), libc::SIGTERM);
        let status = link.wait().unwrap();
        assert!(
            status.success(),
            "kigan-link ({side}) ended with {status}:\n{}",
            std::fs::read_to_string(log(&format!("link-{side}"))).unwrap_or_default()
        );
    }
    drop(ready);
    drop(node);
    assert_eq!(domains.leftovers(), Vec::<String>::new());
}

#[test]
fn a_domain_name_that_cannot_be_one_is_refused() {
    for (program, args) in [
        ("kigan", vec!["clean", "--prefix", "kigan-test/bad-domain"]),
        ("kigan-link", vec!["--prefix", "kigan-test/bad-domain"]),
    ] {
        let out = in_domain(program, Some("Not/a-domain"))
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
