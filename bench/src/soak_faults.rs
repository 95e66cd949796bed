//! The faults a soak injects besides SIGKILLs, each as an edge box meets it: a
//! checkpoint that arrives broken (a trainer's disk cut it short), a checkpoint folder
//! that turns read-only under the trainer, and a foreign process publishing malformed
//! windows into the running pipeline. Each injector does one thing to the real files
//! or services; what the pipeline made of it is read back from its log
//! ([`evidence`]) and from the samples (the process that should have survived it).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use kigan_data::AgentClass;
use kigan_data::window::{SceneWindow, WindowAgent};
use kigan_model::store::{CheckpointDir, LATEST, version_name};
use kigan_pipeline::assemble::fill_window;
use kigan_pipeline::ipc::{self, Delivery, Names, Outlet, WINDOWS};
use kigan_wire::msg::Window;

/// The injected faults, by the name a soak's schedule and record use.
pub const TRUNCATED: &str = "truncated-checkpoint";
pub const READ_ONLY: &str = "read-only-folder";
pub const ROGUE: &str = "rogue-publisher";

/// The log line each fault must leave, from the stage that must survive it.
pub fn expected(fault: &str) -> Option<(&'static str, &'static str)> {
    match fault {
        TRUNCATED => Some(("infer", "infer: checkpoint rejected")),
        READ_ONLY => Some(("trainer", "checkpoint not written")),
        ROGUE => Some(("infer", "infer: rejected a window payload")),
        _ => None,
    }
}

/// Lines of `log` that hold `needle`.
pub fn evidence(log: &str, needle: &str) -> usize {
    log.lines().filter(|l| l.contains(needle)).count()
}

/// Copies the newest checkpoint of `root` into the next version with its model file cut
/// to half its length and points `latest` at it, as a trainer whose disk filled
/// mid-write would leave it if it did not write atomically. Returns the version.
pub fn truncated_checkpoint(root: &Path) -> Result<u64> {
    let dir = CheckpointDir::open(root)?;
    let Some((_, src)) = dir.pointer(LATEST)? else {
        bail!("{}: no checkpoint to copy yet", root.display());
    };
    let version = dir.next_version()?;
    let tmp = root.join(format!(".soak-{}", version_name(version)));
    std::fs::create_dir_all(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
    for e in std::fs::read_dir(&src).with_context(|| format!("cannot read {}", src.display()))? {
        let e = e?;
        std::fs::copy(e.path(), tmp.join(e.file_name()))
            .with_context(|| format!("cannot copy {}", e.path().display()))?;
    }
    let model = tmp.join("model.mpk");
    let len = std::fs::metadata(&model)
        .with_context(|| format!("{}", model.display()))?
        .len();
    std::fs::OpenOptions::new()
        .write(true)
        .open(&model)?
        .set_len(len / 2)?;
    let meta_path = tmp.join("meta.json");
    let mut meta: serde_json::Value = serde_json::from_slice(&std::fs::read(&meta_path)?)
        .with_context(|| format!("{}: not JSON", meta_path.display()))?;
    meta["version"] = version.into();
    std::fs::write(&meta_path, serde_json::to_vec_pretty(&meta)?)?;
    std::fs::rename(&tmp, dir.path_of(version))?;
    dir.set_pointer(LATEST, version)?;
    Ok(version)
}

/// A folder made read-only until this is dropped: its mode loses every write bit and,
/// where the caller may (root on ext4 and the like), it is also marked immutable
/// (`chattr +i`), since root writes through a mode.
#[derive(Debug)]
pub struct ReadOnly {
    path: PathBuf,
    mode: u32,
    immutable: bool,
}

impl ReadOnly {
    pub fn set(path: &Path) -> Result<ReadOnly> {
        use std::os::unix::fs::PermissionsExt;
        let meta = std::fs::metadata(path).with_context(|| format!("{}", path.display()))?;
        let mode = meta.permissions().mode();
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode & !0o222))
            .with_context(|| format!("cannot make {} read-only", path.display()))?;
        let immutable = Command::new("chattr")
            .arg("+i")
            .arg(path)
            .output()
            .is_ok_and(|o| o.status.success());
        Ok(ReadOnly {
            path: path.to_path_buf(),
            mode,
            immutable,
        })
    }
}

impl Drop for ReadOnly {
    fn drop(&mut self) {
        use std::os::unix::fs::PermissionsExt;
        if self.immutable {
            let _ = Command::new("chattr").arg("-i").arg(&self.path).output();
        }
        let _ = std::fs::set_permissions(&self.path, std::fs::Permissions::from_mode(self.mode));
    }
}

/// One pedestrian standing still: a well-formed window to spoil.
fn still_window(obs_len: usize) -> SceneWindow {
    SceneWindow {
        frame: 1,
        timestamp_ms: 0.0,
        part: 0,
        parts: 1,
        phases: vec![1; obs_len],
        agents: vec![WindowAgent {
            id: 1,
            class: AgentClass::Pedestrian,
            length: 0.5,
            width: 0.5,
            obs: vec![[1.0, 2.0, 0.0, 0.0, 0.0, 0.0]; obs_len],
            future: Vec::new(),
        }],
    }
}

/// Publishes into `prefix`'s window service, as a foreign process, a window with a NaN
/// position and one with a phase code outside KI-GAN's table (1–5), then goes away.
/// Returns how many subscribers (infer) each reached.
pub fn rogue_windows(prefix: &str, obs_len: usize) -> Result<usize> {
    let names = Names::new(prefix);
    let node = ipc::node("kigan-bench-rogue")?;
    let mut out = Outlet::<Window>::open(&node, &names, &WINDOWS, Delivery::Lossy)?;
    let reached = out.connect(Duration::from_secs(10))?;
    let good = still_window(obs_len);
    let spoil: [fn(&mut Window); 2] = [|w| w.agents[0].obs[0][1] = f32::NAN, |w| w.phases[0] = 9];
    for f in spoil {
        let mut s = out.loan()?;
        fill_window(s.payload_mut(), &good, u32::MAX, kigan_wire::msg::now_ns());
        f(s.payload_mut());
        out.send(s)?;
    }
    Ok(reached)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn evidence_counts_the_lines_that_hold_the_needle() {
        let log = "a infer: checkpoint rejected v=3\nb\nc infer: checkpoint rejected v=4\n";
        assert_eq!(evidence(log, "infer: checkpoint rejected"), 2);
        assert_eq!(evidence(log, "checkpoint not written"), 0);
        assert_eq!(expected(TRUNCATED).map(|e| e.0), Some("infer"));
        assert_eq!(expected("infer"), None);
    }

    /// The copy is the newest checkpoint with half its model file, under the next
    /// version, and `latest` names it; the checkpoint it copied is untouched.
    #[test]
    fn a_truncated_checkpoint_is_the_next_version_cut_in_half() {
        let tmp = tempfile::tempdir().unwrap();
        let root = tmp.path();
        let v1 = root.join(version_name(1));
        std::fs::create_dir_all(&v1).unwrap();
        std::fs::write(v1.join("model.mpk"), vec![7u8; 1000]).unwrap();
        std::fs::write(v1.join("meta.json"), r#"{"version": 1, "step": 5}"#).unwrap();
        let dir = CheckpointDir::open(root).unwrap();
        dir.set_pointer(LATEST, 1).unwrap();
        assert_eq!(truncated_checkpoint(root).unwrap(), 2);
        let v2 = root.join(version_name(2));
        assert_eq!(std::fs::read(v2.join("model.mpk")).unwrap().len(), 500);
        assert_eq!(std::fs::read(v1.join("model.mpk")).unwrap().len(), 1000);
        let meta: serde_json::Value =
            serde_json::from_slice(&std::fs::read(v2.join("meta.json")).unwrap()).unwrap();
        assert_eq!(
            (meta["version"].as_u64(), meta["step"].as_u64()),
            (Some(2), Some(5))
        );
        assert_eq!(dir.pointer(LATEST).unwrap().map(|p| p.0), Some(2));
    }

    /// While held, nothing can be created in the folder (as root too, where `chattr`
    /// works); dropped, the folder is writable again with its old mode.
    #[test]
    fn a_read_only_folder_refuses_writes_until_dropped() {
        use std::os::unix::fs::PermissionsExt;
        let tmp = tempfile::tempdir().unwrap();
        let mode = std::fs::metadata(tmp.path()).unwrap().permissions().mode();
        let guard = ReadOnly::set(tmp.path()).unwrap();
        let root = unsafe_is_root();
        if !root || guard.immutable {
            assert!(std::fs::write(tmp.path().join("x"), b"1").is_err());
        } else {
            eprintln!("skip the write check: root without chattr ignores the mode");
        }
        drop(guard);
        std::fs::write(tmp.path().join("x"), b"1").unwrap();
        assert_eq!(
            std::fs::metadata(tmp.path()).unwrap().permissions().mode(),
            mode
        );
    }

    fn unsafe_is_root() -> bool {
        // SAFETY: geteuid has no preconditions and cannot fail.
        unsafe { libc::geteuid() == 0 }
    }
}
