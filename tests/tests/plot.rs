//! `kigan plot` produces a valid PNG, for the baseline and for a real checkpoint.

use std::path::Path;
use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use kigan_model::KiGanConfig;
use kigan_tests::{bin, write_arc_recording};
use kigan_trainer::data::DataSpec;
use kigan_trainer::gan::TrainConfig;
use kigan_trainer::{CpuBackend, RunOptions, run};

/// Trains the small model on `rec` into `out`: `len` observed and predicted frames,
/// validating on `val` (else on the recording's last fifth), for `epochs` epochs or
/// `max_steps` steps (0 = no limit).
fn train_small(
    rec: &Path,
    out: &Path,
    len: usize,
    val: Option<&Path>,
    epochs: usize,
    max_steps: u64,
) {
    let opts = RunOptions {
        data: DataSpec {
            train: vec![rec.to_path_buf()],
            val: val.map(Path::to_path_buf).into_iter().collect(),
            eth: None,
            obs_len: len,
            pred_len: len,
            stride: 4,
            val_fraction: 0.2,
        },
        model: KiGanConfig::small(),
        train: TrainConfig {
            epochs,
            batch: 4,
            k_train: 2,
            k_val: 2,
            ..TrainConfig::default()
        },
        out: out.to_path_buf(),
        max_steps,
        progress: false,
        ..RunOptions::default()
    };
    run::<CpuBackend>(
        &opts,
        Default::default(),
        Arc::new(AtomicBool::new(false)),
        &mut |_, _| {},
    )
    .unwrap();
}

fn png_ok(p: &Path) -> bool {
    let b = std::fs::read(p).unwrap_or_default();
    // PNG signature, then the IHDR chunk.
    b.len() > 33 && b.starts_with(b"\x89PNG\r\n\x1a\n") && &b[12..16] == b"IHDR"
}

#[test]
fn plot_writes_a_png_for_a_checkpoint_and_for_cv() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = write_arc_recording(tmp.path(), 4, 40);
    let out = tmp.path().join("ckpt");
    train_small(&rec, &out, 12, None, 1, 2);
    for (name, ckpt) in [("model.png", Some(&out)), ("cv.png", None)] {
        let png = tmp.path().join(name);
        let mut cmd = Command::new(bin("kigan"));
        cmd.arg("plot")
            .arg("--data")
            .arg(&rec)
            .arg("--frame")
            .arg("15")
            .arg("--out")
            .arg(&png)
            .args(["--k", "5"]);
        if let Some(c) = ckpt {
            cmd.arg("--checkpoint").arg(c);
        }
        let o = cmd.output().unwrap();
        assert!(
            o.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        assert!(png_ok(&png), "{name} is not a PNG");
    }
    // A frame past the end is a clean error.
    let o = Command::new(bin("kigan"))
        .arg("plot")
        .arg("--data")
        .arg(&rec)
        .args(["--frame", "100000", "--out"])
        .arg(tmp.path().join("x.png"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no 12+12 window"));
}

/// `kigan plot --losses` draws a run's loss curves from its `losses.jsonl`, and says
/// which file is wrong when a run has none.
#[test]
fn plot_losses_draws_the_curves_of_a_run() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = write_arc_recording(tmp.path(), 4, 40);
    let out = tmp.path().join("ckpt");
    train_small(&rec, &out, 8, Some(&rec), 3, 0);
    let logs = kigan_model::store::read_losses(&out.join(kigan_model::store::LOSSES_FILE)).unwrap();
    assert_eq!(logs.len(), 3);
    assert!(logs.iter().all(|l| l.val_ade.is_some() && l.mean.d > 0.0));
    let png = tmp.path().join("losses.png");
    let o = Command::new(bin("kigan"))
        .arg("plot")
        .arg("--losses")
        .arg(&out)
        .arg("--out")
        .arg(&png)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(png_ok(&png));
    let o = Command::new(bin("kigan"))
        .arg("plot")
        .arg("--losses")
        .arg(tmp.path().join("nowhere"))
        .arg("--out")
        .arg(&png)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("nowhere"));
}
