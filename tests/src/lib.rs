//! Shared fixtures for the integration tests in `tests/tests/`: where the real data is
//! (`KIGAN_DATA` or `../shared/data`), where the built binaries are, and helpers that
//! keep each test's files and services separate.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

pub use kigan_data::dataset::data_root;

/// The data root, or `None` after printing why the calling test skips.
pub fn data_or_skip(test: &str) -> Option<PathBuf> {
    match data_root() {
        Some(p) => Some(p),
        None => {
            eprintln!(
                "SKIP {test}: no shared data (set KIGAN_DATA or provide ../shared/data next to the workspace)"
            );
            None
        }
    }
}

/// The workspace root.
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("workspace root")
        .to_path_buf()
}

/// The corpus of bad input files kept under `tests/data/bad`.
pub fn bad_corpus() -> PathBuf {
    workspace_root().join("tests").join("data").join("bad")
}

/// Why the workspace binaries could not be built for the tests.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    #[error("cannot locate the test executable: {0}")]
    Exe(#[source] std::io::Error),
    #[error("cannot run cargo build: {0}")]
    Spawn(#[source] std::io::Error),
    #[error("cargo build --bins --tests failed:\n{stderr}")]
    Failed { stderr: String },
    #[error("cannot locate the target folder above {0}")]
    TargetDir(PathBuf),
}

/// Path of a workspace binary (`kigan`, `kigan-train`, `kigan-bench`), built on first
/// use with the same profile and feature set as the tests, so a test never runs a stale
/// binary.
///
/// # Panics
/// If the binaries cannot be built ([`BuildError`]): no test can run without them.
pub fn bin(name: &str) -> PathBuf {
    static BUILT: OnceLock<Result<PathBuf, BuildError>> = OnceLock::new();
    match BUILT.get_or_init(build_bins) {
        Ok(dir) => dir.join(name),
        Err(e) => panic!("{e}"),
    }
}

/// Builds every workspace binary as the running `cargo test` would; returns the target
/// folder of this profile.
fn build_bins() -> Result<PathBuf, BuildError> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let exe = std::env::current_exe().map_err(BuildError::Exe)?;
    // `--tests` makes cargo resolve features with the dev-dependencies, as the
    // `cargo test` that runs us did: without it the bins get another feature set
    // and a fresh clone rebuilds burn and everything under it (7 min in CI).
    let mut args = vec!["build", "--bins", "--tests", "--workspace"];
    if exe.components().any(|c| c.as_os_str() == "release") {
        args.push("--release");
    }
    let out = Command::new(cargo)
        .current_dir(workspace_root())
        .args(&args)
        .output()
        .map_err(BuildError::Spawn)?;
    if !out.status.success() {
        return Err(BuildError::Failed {
            stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
        });
    }
    // target/<profile>/deps/<test> → target/<profile>
    exe.parent()
        .and_then(|p| p.parent())
        .map(Path::to_path_buf)
        .ok_or(BuildError::TargetDir(exe.clone()))
}

/// Writes a small SinD-format recording (`Veh_smoothed_tracks.csv` + a constant
/// NS-green light timeline) of `agents` cars driving circular arcs of different radii
/// and directions at 8 m/s for `frames` frames — motion a constant-velocity forecast
/// gets wrong but a model that sees the history can learn. Returns the folder.
pub fn write_arc_recording(dir: &Path, agents: usize, frames: usize) -> PathBuf {
    use std::fmt::Write as _;
    let rec = dir.join("arcs");
    std::fs::create_dir_all(&rec).unwrap();
    let mut s = String::from(
        "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,yaw_rad,heading_rad,length,width,ax,ay,v_lon,v_lat,a_lon,a_lat\n",
    );
    let dt = 0.1f64;
    let speed = 8.0f64;
    for a in 0..agents {
        let radius = 15.0 + 5.0 * (a % 3) as f64;
        let dir = if a % 2 == 0 { 1.0 } else { -1.0 };
        let omega = dir * speed / radius;
        let (cx, cy) = (-30.0 + 20.0 * (a % 4) as f64, -20.0 + 25.0 * (a / 4) as f64);
        let phase0 = a as f64 * 0.7;
        for f in 0..frames {
            let th = phase0 + omega * f as f64 * dt;
            let (x, y) = (cx + radius * th.cos(), cy + radius * th.sin());
            let (vx, vy) = (-radius * omega * th.sin(), radius * omega * th.cos());
            let (ax, ay) = (
                -radius * omega * omega * th.cos(),
                -radius * omega * omega * th.sin(),
            );
            let yaw = vy.atan2(vx);
            let _ = writeln!(
                s,
                "{},{},{},car,{x},{y},{vx},{vy},{yaw},{yaw},4.5,1.8,{ax},{ay},{speed},0,0,{}",
                a + 1,
                f,
                f as f64 * 100.1001001001,
                speed * omega
            );
        }
    }
    std::fs::write(rec.join("Veh_smoothed_tracks.csv"), s).unwrap();
    std::fs::write(
        rec.join("TrafficLight_arcs.csv"),
        "RawFrameID,timestamp(ms),Traffic light 1,Traffic light 2,Traffic light 3,Traffic light 4,Traffic light 5,Traffic light 6,Traffic light 7,Traffic light 8\n0,0,1,0,0,1,1,0,0,1\n",
    )
    .unwrap();
    rec
}

/// Every file under `root` with its bytes, by path relative to `root`, sorted: two
/// folders compare equal when they hold the same files with the same contents.
pub fn tree_bytes(root: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(root).unwrap().display().to_string();
                out.push((rel, std::fs::read(&p).unwrap()));
            }
        }
    }
    out.sort();
    out
}
