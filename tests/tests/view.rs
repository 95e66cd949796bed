//! The live view in a real run: `kigan run --view` serves the page and the state while
//! the pipeline runs, the state follows the run (agents, their K futures, the phase, the
//! scores beside shadow CV), and a real headless browser — Chromium from Debian
//! packages, when it is installed — receives the server-sent updates and draws them.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use kigan_tests::{bin, data_or_skip, workspace_root};

use crate::pipeline::{generated_recording, unique_prefix};

/// The body of `GET path` on `addr`, or `None` while nothing answers there.
pub(crate) fn get(addr: &str, path: &str) -> Option<String> {
    let mut s = TcpStream::connect_timeout(&addr.parse().ok()?, Duration::from_secs(2)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(10))).ok()?;
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .ok()?;
    let mut out = String::new();
    s.read_to_string(&mut out).ok()?;
    let (head, body) = out.split_once("\r\n\r\n")?;
    head.starts_with("HTTP/1.1 200").then(|| body.to_string())
}

pub(crate) fn state(addr: &str) -> Option<serde_json::Value> {
    serde_json::from_str(&get(addr, "/state.json")?).ok()
}

/// A Chromium on the PATH.
pub(crate) fn chromium() -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .flat_map(|d| ["chromium", "chromium-browser"].map(|n| d.join(n)))
        .find(|p| p.is_file())
}

/// Kills the run if the test fails before it ends.
struct Running(Child);

impl Drop for Running {
    fn drop(&mut self) {
        if matches!(self.0.try_wait(), Ok(None)) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

/// Runs headless Chromium on `url` and returns its output. An open event stream with
/// nothing on it can hold a virtual-time budget open for good: the browser is killed
/// after a minute, failing the test with what it said.
pub(crate) fn headless(chrome: &Path, args: &[&str], url: &str) -> std::process::Output {
    let out = tempfile::tempfile().expect("a file for chromium's output");
    let mut child = Command::new(chrome)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--no-first-run",
        ])
        .args(args)
        .arg(url)
        .stdout(out.try_clone().unwrap())
        .stderr(Stdio::null())
        .spawn()
        .expect("run chromium");
    let deadline = Instant::now() + Duration::from_secs(60);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!("chromium {args:?} {url} still running after 60 s");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut stdout = Vec::new();
    let mut out = out;
    use std::io::Seek;
    out.seek(std::io::SeekFrom::Start(0)).unwrap();
    out.read_to_end(&mut stdout).unwrap();
    std::process::Output {
        status,
        stdout,
        stderr: Vec::new(),
    }
}

#[test]
fn the_live_view_follows_a_run_and_a_browser_draws_it() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated_recording(dir.path(), 5, 0.75);
    let port = kigan_fleet::split::free_loopback_port().expect("a free port");
    let addr = format!("127.0.0.1:{port}");
    let prefix = unique_prefix("view");
    // The generator drives on SinD's Tianjin crossing: its map goes under the picture.
    let map = data_or_skip("the_live_view_follows_a_run_and_a_browser_draws_it (its map)")
        .map(|d| d.join("sind/maps/tianjin_lanelet2.osm"));
    let log = std::fs::File::create(dir.path().join("run.log")).unwrap();
    let child = Command::new(bin("kigan"))
        .arg("run")
        .args(
            map.iter()
                .flat_map(|m| [std::ffi::OsStr::new("--map"), m.as_os_str()]),
        )
        .arg("--data")
        .arg(&data)
        .arg("--checkpoint")
        .arg(workspace_root().join("models/synth-vehicles"))
        .args(["--speed", "1", "--rolling-s", "0", "--prefix", &prefix])
        .args(["--view", &addr])
        .arg("--report")
        .arg(dir.path().join("report.json"))
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .expect("start kigan run");
    let mut run = Running(child);
    let log = || std::fs::read_to_string(dir.path().join("run.log")).unwrap_or_default();

    // The model's first forecasts reach the page's state.
    let deadline = Instant::now() + Duration::from_secs(120);
    let first = loop {
        if let Some(s) = state(&addr)
            && s["predictions"].as_u64().unwrap_or(0) > 0
            && s["versions"].as_str().is_some_and(|v| v.contains("CV"))
            && s["classes"].as_str().is_some_and(|v| v.contains(" vs CV "))
        {
            break s;
        }
        assert!(
            Instant::now() < deadline,
            "no forecast in the view within 120 s; the run's log:\n{}",
            log()
        );
        assert!(
            matches!(run.0.try_wait(), Ok(None)),
            "the run ended before the view showed a forecast:\n{}",
            log()
        );
        std::thread::sleep(Duration::from_millis(250));
    };
    let page = get(&addr, "/").expect("the page");
    assert!(page.contains("EventSource('/events')"), "{page}");
    let lines = serde_json::from_str::<serde_json::Value>(&get(&addr, "/map.json").unwrap())
        .unwrap()["lines"]
        .as_array()
        .unwrap()
        .len();
    assert_eq!(lines > 0, map.is_some(), "{lines} map lines");
    let agents = first["agents"].as_array().expect("agents");
    assert!(!agents.is_empty(), "{first}");
    let forecast = agents
        .iter()
        .find(|a| !a["futures"].as_array().unwrap().is_empty())
        .unwrap_or_else(|| panic!("no agent with futures: {first}"));
    let futures = forecast["futures"].as_array().unwrap();
    assert_eq!(futures.len(), 20, "K futures");
    assert!(futures.iter().all(|f| f.as_array().unwrap().len() == 12));
    assert!(
        forecast["version"].as_u64().unwrap() > 0,
        "a KI-GAN version"
    );
    let code = first["phase"].as_u64().unwrap();
    assert!((1..=5).contains(&code), "phase {code}");

    // It follows the run.
    std::thread::sleep(Duration::from_millis(1500));
    let later = state(&addr).expect("the state, later");
    assert!(later["frame"].as_u64() > first["frame"].as_u64(), "{later}");
    assert!(later["updates"].as_u64() > first["updates"].as_u64());

    match chromium() {
        Some(chrome) => {
            let url = format!("http://{addr}/");
            // The page's counter of server-sent snapshots, after 5 s of the page's time.
            let dom = headless(&chrome, &["--virtual-time-budget=5000", "--dump-dom"], &url);
            let dom = String::from_utf8_lossy(&dom.stdout);
            let updates: u64 = dom
                .split("<span id=\"updates\">")
                .nth(1)
                .and_then(|r| r.split('<').next())
                .and_then(|n| n.parse().ok())
                .unwrap_or_else(|| panic!("no update counter in the page:\n{dom}"));
            assert!(updates >= 2, "the page received {updates} updates:\n{dom}");
            assert!(dom.contains("vs CV"), "the scores are on the page:\n{dom}");
            let drawn = if map.is_some() {
                format!("{lines} map lines")
            } else {
                "no map".to_string()
            };
            assert!(
                dom.contains(&drawn),
                "the page has the map ({drawn}):\n{dom}"
            );
            let shot = dir.path().join("view.png");
            headless(
                &chrome,
                &[
                    "--window-size=1100,800",
                    "--virtual-time-budget=3000",
                    &format!("--screenshot={}", shot.display()),
                ],
                &url,
            );
            let png = std::fs::read(&shot).expect("a screenshot");
            assert!(
                png.starts_with(b"\x89PNG") && png.len() > 10_000,
                "{} bytes",
                png.len()
            );
        }
        None => eprintln!(
            "SKIP the browser part of the_live_view_follows_a_run_and_a_browser_draws_it: \
             no chromium on the PATH (apt-get install chromium)"
        ),
    }

    let status = run.0.wait().expect("wait for the run");
    assert!(status.success(), "kigan run failed ({status}):\n{}", log());
}
