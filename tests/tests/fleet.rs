//! Two hosts played on one machine: an "edge" iceoryx2 domain (this test's own, the
//! default) runs replay and assemble, a "GPU" domain (`KIGAN_DOMAIN`) runs infer and
//! metrics, and two `kigan-link` processes join them over Zenoh on 127.0.0.1
//! (`kigan_fleet::split`, the launcher `kigan-bench fleet` uses too). The stages are the
//! real `kigan` processes, unchanged: frames, windows and the stage reports cross the
//! tunnel, the GPU domain's stages announce themselves through it, and the run ends by
//! itself with every frame and window across, every window predicted, and the score
//! equal to `kigan eval` on the same recording. A domain name that cannot be one is
//! refused by the processes that would use it.

use std::path::Path;
use std::time::Duration;

use kigan_fleet::split::{Placement, SplitRun, SplitSpec, free_loopback_port};
use kigan_tests::bin;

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
