//! `kigan inspect` on the real recordings: the JSON carries the documented keys and
//! its numbers agree with the library readers.

use std::process::Command;

use kigan_tests::{bin, data_or_skip};

fn inspect_json(path: &std::path::Path) -> serde_json::Value {
    let out = Command::new(bin("kigan"))
        .arg("inspect")
        .arg(path)
        .arg("--json")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn inspect_json_on_real_recordings() {
    let Some(root) = data_or_skip("inspect_json_on_real_recordings") else {
        return;
    };
    let v = inspect_json(&root.join("sind/chongqing_6_22_NR_1"));
    for k in [
        "tracks",
        "tracks_by_class",
        "frames",
        "rows",
        "phase_share",
        "windows_12_12",
    ] {
        assert!(v.get(k).is_some(), "missing key {k} in {v}");
    }
    assert_eq!(v["tracks"], 40);
    assert_eq!(v["rows"], 15_453);
    assert_eq!(v["tracks_by_class"]["pedestrian"], 40);
    assert!(v["windows_12_12"].as_u64().unwrap() > 1000);
    let share: f64 = v["phase_share"]
        .as_object()
        .unwrap()
        .values()
        .map(|x| x.as_f64().unwrap())
        .sum();
    assert!((share - 1.0).abs() < 1e-9);

    let t = inspect_json(&root.join("sind/tianjin_8_2_1"));
    assert_eq!(t["tracks"], 611 + 66);
    assert_eq!(t["tracks_source"], "metadata");
    assert_eq!(t["tracks_by_class"]["car"], 268);
    assert_eq!(t["frames"], 12_005);
    let ns_green = t["phase_share"]["1 NS green"].as_f64().unwrap();
    assert!(ns_green > 0.3 && ns_green < 0.55, "{ns_green}");

    let e = inspect_json(&root.join("eth_ucy/val/biwi_eth_val.txt"));
    assert_eq!(e["rows"], 1826);
    assert_eq!(e["tracks"], 120);
    assert!(e["windows_8_12"].as_u64().unwrap() > 0);
}
