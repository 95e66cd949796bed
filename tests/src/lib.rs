//! Shared fixtures for the integration tests in `tests/tests/`: where the real data is
//! (`KIGAN_DATA` or `../shared/data`), where the built binaries are, and helpers that
//! keep each test's files and services separate.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

pub use kigan_common::dataset::data_root;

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

/// Path of a workspace binary (`kigan`, `kigan-train`, `kigan-bench`), built on first
/// use with the same profile as the tests, so a test never runs a stale binary.
pub fn bin(name: &str) -> PathBuf {
    static BUILT: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    let dir = BUILT
        .get_or_init(|| {
            let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
            let exe = std::env::current_exe().map_err(|e| e.to_string())?;
            let mut args = vec!["build", "--bins", "--workspace"];
            if exe.components().any(|c| c.as_os_str() == "release") {
                args.push("--release");
            }
            let out = Command::new(cargo)
                .current_dir(workspace_root())
                .args(&args)
                .output()
                .map_err(|e| format!("cannot run cargo build: {e}"))?;
            if !out.status.success() {
                return Err(format!(
                    "cargo build --bins failed:\n{}",
                    String::from_utf8_lossy(&out.stderr)
                ));
            }
            // target/<profile>/deps/<test> → target/<profile>
            let dir = exe
                .parent()
                .and_then(|p| p.parent())
                .ok_or("cannot locate target dir")?
                .to_path_buf();
            Ok(dir)
        })
        .as_ref()
        .unwrap_or_else(|e| panic!("{e}"));
    dir.join(name)
}
