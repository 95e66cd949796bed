//! Bad input never panics: every file of the corpus in `tests/data/bad` gives an error
//! that names the file, the line and the column, through the library and through
//! `kigan inspect` (non-zero exit, the same message on stderr). Real recordings with one
//! value pushed outside its physical range (a frame rate, a duration, a size, a speed,
//! a frame id, a position) fail the same way; a light timeline that repeats an earlier
//! row verbatim is read with a warning, one that contradicts itself is not. A command
//! whose stdout is closed by its reader ends quietly with exit status 0.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use kigan_data::dataset::Dataset;
use kigan_data::sind::RepeatedRow;
use kigan_tests::{bad_corpus, bin, data_or_skip, write_arc_recording};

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

/// A stage given a run plan that is not one fails before it opens a service, naming the
/// file and the line; a plan does not mix with the flags it replaces.
#[test]
fn a_stage_refuses_a_bad_plan_naming_file_and_line() {
    let d = tempfile::tempdir().unwrap();
    let plan = d.path().join("plan.json");
    std::fs::write(&plan, "{\n  \"version\": 1,\n  \"replay\": [\n").unwrap();
    for stage in ["replay", "assemble", "infer", "metrics"] {
        let out = Command::new(bin("kigan"))
            .arg(stage)
            .arg("--plan")
            .arg(&plan)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{stage}: {err}");
        assert!(
            err.contains("plan.json") && err.contains("line 4"),
            "{stage}: {err}"
        );
    }
    for flags in [
        &["replay", "--speed", "2"][..],
        &["assemble", "--obs", "8"],
        &["infer", "--k", "3"],
        &["metrics", "--rolling-s", "1"],
        &["infer", "--prefix", "p"],
    ] {
        let out = Command::new(bin("kigan"))
            .args(flags)
            .arg("--plan")
            .arg(&plan)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{flags:?}: {err}");
        assert!(err.contains("cannot be used with"), "{flags:?}: {err}");
    }
}

/// A copy of the real data folder `rel` (under the data root) in a temporary folder, or
/// `None` after printing why the calling test skips.
fn real_copy(test: &str, rel: &str) -> Option<(tempfile::TempDir, PathBuf)> {
    let src = data_or_skip(test)?.join(rel);
    if !src.exists() {
        eprintln!("SKIP {test}: {} is missing", src.display());
        return None;
    }
    let tmp = tempfile::tempdir().unwrap();
    let dst = tmp.path().join(src.file_name().unwrap());
    if src.is_dir() {
        std::fs::create_dir(&dst).unwrap();
        for e in std::fs::read_dir(&src).unwrap() {
            let p = e.unwrap().path();
            if p.is_file() {
                std::fs::copy(&p, dst.join(p.file_name().unwrap())).unwrap();
            }
        }
    } else {
        std::fs::copy(&src, &dst).unwrap();
    }
    Some((tmp, dst))
}

/// Sets the cell of CSV column `column` on (1-based) line `line` of `file` to `value`.
fn set_csv_cell(file: &Path, line: usize, column: &str, value: &str) {
    let text = std::fs::read_to_string(file).unwrap();
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    let col = lines[0]
        .trim_start_matches('\u{feff}')
        .split(',')
        .position(|h| h.trim() == column)
        .unwrap_or_else(|| panic!("no column {column:?} in {}", file.display()));
    let mut cells: Vec<String> = lines[line - 1].split(',').map(str::to_string).collect();
    cells[col] = value.to_string();
    lines[line - 1] = cells.join(",");
    std::fs::write(file, lines.join("\n") + "\n").unwrap();
}

/// The file of `dir` whose name starts with `prefix`.
fn file_in(dir: &Path, prefix: &str) -> PathBuf {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.file_name().unwrap().to_string_lossy().starts_with(prefix))
        .unwrap_or_else(|| panic!("no {prefix}* in {}", dir.display()))
}

/// Loads `dir` (which must load untouched), sets one cell, and checks that loading then
/// fails with an error naming the file, the line, the column and `reason`.
fn out_of_range(
    test: &str,
    rel: &str,
    file: &str,
    line: usize,
    column: &str,
    value: &str,
    reason: &str,
) {
    let Some((_tmp, dir)) = real_copy(test, rel) else {
        return;
    };
    Dataset::load(&dir).unwrap_or_else(|e| panic!("{test}: the untouched copy: {e}"));
    let path = file_in(&dir, file);
    set_csv_cell(&path, line, column, value);
    let err = Dataset::load(&dir).expect_err(test).to_string();
    let name = path.file_name().unwrap().to_string_lossy().to_string();
    for frag in [
        name.as_str(),
        &format!("line {line}"),
        &format!("column {column:?}"),
        reason,
        value,
    ] {
        assert!(err.contains(frag), "{test}: missing {frag:?} in {err}");
    }
}

#[test]
fn an_absurd_frame_rate_is_an_error() {
    // Parsed as a number it used to give 4,294,967,295 frames.
    out_of_range(
        "an_absurd_frame_rate_is_an_error",
        "sind/tianjin_8_2_1",
        "recording_metas",
        2,
        "Raw frame rate",
        "99999999999999999999",
        "frame rate out of range",
    );
}

#[test]
fn an_absurd_duration_is_an_error() {
    out_of_range(
        "an_absurd_duration_is_an_error",
        "sind/tianjin_8_2_1",
        "recording_metas",
        2,
        "Record duration",
        "99999999.5s",
        "duration out of range",
    );
}

#[test]
fn an_absurd_vehicle_size_is_an_error() {
    out_of_range(
        "an_absurd_vehicle_size_is_an_error",
        "sind/tianjin_8_2_1",
        "Veh_tracks_meta",
        5,
        "length",
        "1200",
        "size out of range",
    );
    out_of_range(
        "an_absurd_vehicle_size_is_an_error",
        "sind/tianjin_8_2_1",
        "Veh_tracks_meta",
        6,
        "width",
        "-1.5",
        "size out of range",
    );
}

#[test]
fn an_absurd_speed_or_frame_id_is_an_error() {
    let test = "an_absurd_speed_or_frame_id_is_an_error";
    let rec = "sind/chongqing_6_22_NR_1";
    let tracks = "Ped_smoothed_tracks";
    out_of_range(test, rec, tracks, 100, "vx", "5000", "speed out of range");
    out_of_range(
        test,
        rec,
        tracks,
        101,
        "ay",
        "-800",
        "acceleration out of range",
    );
    // One empty frame per id up to it, were it read.
    out_of_range(
        test,
        rec,
        tracks,
        102,
        "frame_id",
        "4000000000",
        "frame id out of range",
    );
    out_of_range(test, rec, tracks, 103, "x", "1e12", "position out of range");
}

#[test]
fn an_absurd_eth_position_is_an_error() {
    let test = "an_absurd_eth_position_is_an_error";
    let Some((_tmp, file)) = real_copy(test, "eth_ucy/train/biwi_hotel_train.txt") else {
        return;
    };
    Dataset::load(&file).unwrap_or_else(|e| panic!("the untouched copy: {e}"));
    let text = std::fs::read_to_string(&file).unwrap();
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    let mut fields: Vec<&str> = lines[2].split_whitespace().collect();
    fields[3] = "-3e9";
    lines[2] = fields.join("\t");
    std::fs::write(&file, lines.join("\n") + "\n").unwrap();
    let err = Dataset::load(&file).expect_err(test).to_string();
    for frag in [
        "biwi_hotel_train.txt",
        "line 3",
        "column y",
        "position out of range",
    ] {
        assert!(err.contains(frag), "missing {frag:?} in {err}");
    }
}

/// The light timeline of `dir` with line `copy` (1-based) inserted again after line
/// `after`, its states changed by `edit`.
fn repeat_light_row(dir: &Path, copy: usize, after: usize, edit: impl Fn(&mut Vec<String>)) {
    let path = file_in(dir, "TrafficLight");
    let text = std::fs::read_to_string(&path).unwrap();
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    let mut cells: Vec<String> = lines[copy - 1].split(',').map(str::to_string).collect();
    edit(&mut cells);
    lines.insert(after, cells.join(","));
    std::fs::write(&path, lines.join("\n") + "\n").unwrap();
}

#[test]
fn a_repeated_light_row_is_read_once_with_a_warning() {
    let test = "a_repeated_light_row_is_read_once_with_a_warning";
    let Some((_tmp, dir)) = real_copy(test, "sind/tianjin_8_2_1") else {
        return;
    };
    let before = Dataset::load(&dir).unwrap();
    // Line 3 again as line 7, after later changes: RawFrameID goes back, yet it is the
    // very same change.
    repeat_light_row(&dir, 3, 6, |_| {});
    let after = Dataset::load(&dir).expect("a verbatim repeat is not an error");
    let lights = after.recording.as_ref().unwrap().lights.as_ref().unwrap();
    assert_eq!(
        lights.repeated,
        vec![RepeatedRow {
            line: 7,
            of_line: 3
        }]
    );
    assert_eq!(
        lights.changes.len(),
        before
            .recording
            .as_ref()
            .unwrap()
            .lights
            .as_ref()
            .unwrap()
            .changes
            .len()
    );
    assert_eq!(after.phases.codes, before.phases.codes, "the same phases");
    let out = Command::new(bin("kigan"))
        .arg("inspect")
        .arg(&dir)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "kigan inspect: {stderr}");
    assert!(
        stderr.contains("line 7: repeats the change row of line 3 verbatim"),
        "no warning: {stderr}"
    );
}

#[test]
fn a_contradicting_light_row_is_an_error() {
    let test = "a_contradicting_light_row_is_an_error";
    let Some((_tmp, dir)) = real_copy(test, "sind/tianjin_8_2_1") else {
        return;
    };
    // Line 3 again after line 6, with another state for light 1.
    repeat_light_row(&dir, 3, 6, |cells| {
        cells[2] = if cells[2].trim() == "1" {
            "0".into()
        } else {
            "1".into()
        };
    });
    let err = Dataset::load(&dir).expect_err(test).to_string();
    for frag in [
        "TrafficLight_8_2_1.csv",
        "line 7",
        "RawFrameID goes backwards",
    ] {
        assert!(err.contains(frag), "missing {frag:?} in {err}");
    }
}

#[test]
fn inspect_names_an_out_of_range_value() {
    let test = "inspect_names_an_out_of_range_value";
    let Some((_tmp, dir)) = real_copy(test, "sind/tianjin_8_2_1") else {
        return;
    };
    set_csv_cell(
        &file_in(&dir, "recording_metas"),
        2,
        "Raw frame rate",
        "1e20",
    );
    let out = Command::new(bin("kigan"))
        .arg("inspect")
        .arg(&dir)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "no panic: {stderr}");
    for frag in [
        "recording_metas.csv",
        "line 2",
        "column \"Raw frame rate\"",
        "out of range",
    ] {
        assert!(stderr.contains(frag), "missing {frag:?} in {stderr}");
    }
}

/// Runs `kigan ARGS` with a stdout whose reader is already gone; returns its exit code
/// and stderr.
fn with_closed_stdout(args: &[&std::ffi::OsStr]) -> (Option<i32>, String) {
    let mut child = Command::new(bin("kigan"))
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Close the read end before the command has written anything (it loads data first).
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn a_closed_stdout_ends_a_command_quietly() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = write_arc_recording(tmp.path(), 4, 80);
    let ckpt = tmp.path().join("ckpt");
    let os = |s: &'static str| std::ffi::OsStr::new(s);
    let cases: Vec<(&str, Vec<&std::ffi::OsStr>)> = vec![
        (
            "eval",
            vec![
                os("eval"),
                os("--baseline"),
                os("cv"),
                os("--breakdown"),
                os("--data"),
                rec.as_os_str(),
            ],
        ),
        (
            "eval --json",
            vec![
                os("eval"),
                os("--baseline"),
                os("cv"),
                os("--json"),
                os("--data"),
                rec.as_os_str(),
            ],
        ),
        ("inspect", vec![os("inspect"), rec.as_os_str()]),
        (
            "inspect --json",
            vec![os("inspect"), os("--json"), rec.as_os_str()],
        ),
        (
            "clean",
            vec![os("clean"), os("--prefix"), os("kigan-test/closed-stdout")],
        ),
        // The trainer prints its summary with `println!` (the panic it raises on a
        // closed stdout ends the process quietly too).
        (
            "train --json",
            vec![
                os("train"),
                os("--data"),
                rec.as_os_str(),
                os("--small"),
                os("--max-steps"),
                os("1"),
                os("--json"),
                os("--out"),
                ckpt.as_os_str(),
            ],
        ),
    ];
    for (what, args) in cases {
        let (code, stderr) = with_closed_stdout(&args);
        assert!(!stderr.contains("panicked"), "kigan {what}: {stderr}");
        assert!(!stderr.contains("Broken pipe"), "kigan {what}: {stderr}");
        assert_eq!(code, Some(0), "kigan {what}: {stderr}");
    }
}
