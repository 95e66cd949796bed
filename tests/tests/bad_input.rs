//! Bad input never panics: every file of the corpus in `tests/data/bad` gives an error
//! that names the file, the line and the column, through the library and through
//! `kigan inspect` (non-zero exit, the same message on stderr).

use std::process::Command;

use kigan_common::dataset::Dataset;
use kigan_tests::{bad_corpus, bin};

/// (case, file name in the message, fragments the message must contain)
const CASES: &[(&str, &str, &[&str])] = &[
    (
        "truncated_row",
        "Ped_smoothed_tracks.csv",
        &["line 4", "expected 10 fields, found 5"],
    ),
    (
        "non_numeric",
        "Ped_smoothed_tracks.csv",
        &["line 3", "column \"x\"", "not a number", "abc"],
    ),
    (
        "nan",
        "Ped_smoothed_tracks.csv",
        &["line 4", "column \"vx\"", "non-finite"],
    ),
    (
        "unknown_class",
        "Veh_tracks_meta.csv",
        &["line 3", "column \"class\"", "unknown agent class", "tank"],
    ),
    (
        "missing_column",
        "Ped_smoothed_tracks.csv",
        &["line 1", "missing column \"vy\""],
    ),
    ("empty", "Ped_smoothed_tracks.csv", &["empty file"]),
    (
        "bad_light_state",
        "TrafficLight_bad.csv",
        &[
            "line 3",
            "column \"Traffic light 1\"",
            "unknown light state",
        ],
    ),
    (
        "eth/eth_nan.txt",
        "eth_nan.txt",
        &["line 2", "column y", "non-finite"],
    ),
];

#[test]
fn library_errors_name_file_line_and_column() {
    for (case, file, frags) in CASES {
        let p = bad_corpus().join(case);
        let err = Dataset::load(&p).expect_err(case).to_string();
        assert!(err.contains(file), "{case}: {err}");
        for f in *frags {
            assert!(err.contains(f), "{case}: missing {f:?} in {err}");
        }
    }
}

#[test]
fn inspect_exits_non_zero_with_the_message() {
    let kigan = bin("kigan");
    for (case, file, frags) in CASES {
        let out = Command::new(&kigan)
            .arg("inspect")
            .arg(bad_corpus().join(case))
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success(),
            "{case}: exit status {:?}",
            out.status
        );
        assert_eq!(
            out.status.code(),
            Some(1),
            "{case}: no panic (exit code 101) — {stderr}"
        );
        assert!(stderr.contains(file), "{case}: {stderr}");
        for f in *frags {
            assert!(stderr.contains(f), "{case}: missing {f:?} in {stderr}");
        }
    }
}

#[test]
fn inspect_on_a_missing_path_fails_cleanly() {
    let out = Command::new(bin("kigan"))
        .args(["inspect", "/nonexistent/recording"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/recording"));
}
