//! The trainer: a tiny model overfits a small set (ADE well below constant velocity),
//! resume continues exactly as an uninterrupted run, checkpoints round-trip, and
//! `kigan-train` writes a final checkpoint on Ctrl-C with `latest` pointing at it, a
//! second one pointed at the same folder meanwhile refuses, and one that cannot write
//! (a full disk) stops with an error naming the folder and leaves every earlier
//! checkpoint and pointer as it was.

use std::process::{Command, Output};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use burn::backend::NdArray;
use kigan_data::dataset::Dataset;
use kigan_model::eval::{EvalConfig, dataset_windows, evaluate_windows};
use kigan_model::store::{BEST, CheckpointDir, LATEST, Selection};
use kigan_model::{ConstantVelocity, KiGanConfig, KiGanPredictor, load_model};
use kigan_tests::{bin, tree_bytes, write_arc_recording};
use kigan_trainer::data::DataSpec;
use kigan_trainer::gan::TrainConfig;
use kigan_trainer::{CpuBackend, RunOptions, run};

fn spec(rec: &std::path::Path) -> DataSpec {
    DataSpec {
        train: vec![rec.to_path_buf()],
        val: vec![rec.to_path_buf()],
        eth: None,
        obs_len: 8,
        pred_len: 8,
        stride: 2,
        val_fraction: 0.2,
    }
}

fn opts(rec: &std::path::Path, out: &std::path::Path, epochs: usize, steps: u64) -> RunOptions {
    RunOptions {
        data: spec(rec),
        model: KiGanConfig::small(),
        train: TrainConfig {
            epochs,
            batch: 8,
            k_train: 4,
            k_val: 4,
            lr_g: 3e-3,
            val_windows: 0,
            seed: 7,
            ..TrainConfig::default()
        },
        out: out.to_path_buf(),
        resume: false,
        max_steps: steps,
        progress: false,
        ..RunOptions::default()
    }
}

/// Trains `o` to its end on the CPU.
fn train(o: &RunOptions) -> kigan_trainer::RunSummary {
    run::<CpuBackend>(
        o,
        Default::default(),
        Arc::new(AtomicBool::new(false)),
        &mut |_, _| {},
    )
    .unwrap()
}

fn ade_of(ckpt: &std::path::Path, rec: &std::path::Path, k: usize) -> (f64, f64) {
    let ds = Dataset::load(rec).unwrap();
    let windows = dataset_windows(&ds, 8, 8, 2).unwrap();
    let cfg = EvalConfig {
        obs_len: 8,
        pred_len: 8,
        stride: 2,
        k,
        batch: 16,
        dt_s: None,
        transform: None,
    };
    let (model, mcfg) = load_model::<NdArray>(ckpt, &Default::default()).unwrap();
    let p = KiGanPredictor::<NdArray> {
        model,
        device: Default::default(),
        seed: 0,
        obs_len: mcfg.obs_len,
    };
    let m = evaluate_windows(&p, &windows, &cfg, "arcs").unwrap();
    let cv = evaluate_windows(
        &ConstantVelocity {
            pred_len: 8,
            dt: ds.dt_s as f32,
        },
        &windows,
        &cfg,
        "arcs",
    )
    .unwrap();
    (m.ade, cv.ade)
}

#[test]
fn tiny_model_overfits_a_small_set_well_below_cv() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = write_arc_recording(tmp.path(), 6, 40);
    let out = tmp.path().join("ckpt");
    // 320 epochs: at 240 the margin to 0.5 × CV was a few mm, so that any change in
    // float summation order (e.g. 2-D instead of batched matmuls) could flip it.
    let mut o = opts(&rec, &out, 320, 0);
    o.train.epochs_per_checkpoint = 80;
    o.train.adv_weight = 0.1;
    let summary = train(&o);
    let (_, latest) = CheckpointDir::open(&out)
        .unwrap()
        .pointer(LATEST)
        .unwrap()
        .unwrap();
    let (ade, cv) = ade_of(&latest, &rec, 1);
    eprintln!(
        "overfit: {} steps, model ADE {ade:.3} m (K=1), CV ADE {cv:.3} m, summary {summary:?}",
        summary.steps
    );
    assert!(cv > 0.1, "the arcs must defeat CV ({cv})");
    assert!(ade < 0.5 * cv, "model ADE {ade} not well below CV {cv}");
}

#[test]
fn resume_equals_an_uninterrupted_run() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = write_arc_recording(tmp.path(), 4, 30);
    let stop = || Arc::new(AtomicBool::new(false));
    // A: 2 epochs straight.
    let a = tmp.path().join("a");
    run::<CpuBackend>(
        &opts(&rec, &a, 2, 0),
        Default::default(),
        stop(),
        &mut |_, _| {},
    )
    .unwrap();
    // B: 1 epoch, then resume for the second.
    let b = tmp.path().join("b");
    run::<CpuBackend>(
        &opts(&rec, &b, 1, 0),
        Default::default(),
        stop(),
        &mut |_, _| {},
    )
    .unwrap();
    let mut ob = opts(&rec, &b, 2, 0);
    ob.resume = true;
    let sb = run::<CpuBackend>(&ob, Default::default(), stop(), &mut |_, _| {}).unwrap();
    assert_eq!(sb.epochs, 2);
    let la = CheckpointDir::open(&a)
        .unwrap()
        .pointer(LATEST)
        .unwrap()
        .unwrap();
    let lb = CheckpointDir::open(&b)
        .unwrap()
        .pointer(LATEST)
        .unwrap()
        .unwrap();
    let ma = CheckpointDir::meta(&la.1).unwrap();
    let mb = CheckpointDir::meta(&lb.1).unwrap();
    assert_eq!(ma.step, mb.step);
    let (ea, _) = ade_of(&la.1, &rec, 3);
    let (eb, _) = ade_of(&lb.1, &rec, 3);
    assert!((ea - eb).abs() < 1e-6, "uninterrupted {ea} vs resumed {eb}");
    assert!(
        (ma.loss_g - mb.loss_g).abs() < 1e-6,
        "{} vs {}",
        ma.loss_g,
        mb.loss_g
    );
}

/// A run stopped in the middle of an epoch (as Ctrl-C stops it) and resumed ends with
/// the same weights, losses and loss log as the run that never stopped.
#[test]
fn resume_mid_epoch_equals_an_uninterrupted_run() {
    // Bit for bit only where the kernels' work splits are the same in every run: one
    // thread, whatever else the test binary runs meanwhile.
    rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("a one-thread pool")
        .install(resume_mid_epoch_equals_an_uninterrupted_run_in_one_thread);
}

fn resume_mid_epoch_equals_an_uninterrupted_run_in_one_thread() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = write_arc_recording(tmp.path(), 4, 30);
    let stop = || Arc::new(AtomicBool::new(false));
    // Small batches, so that an epoch has several steps to stop between.
    let small = |out: &std::path::Path, epochs, steps| {
        let mut o = opts(&rec, out, epochs, steps);
        o.train.batch = 2;
        o
    };
    let a = tmp.path().join("a");
    let sa =
        run::<CpuBackend>(&small(&a, 2, 0), Default::default(), stop(), &mut |_, _| {}).unwrap();
    let per_epoch = sa.steps / 2;
    assert!(
        per_epoch >= 3,
        "{per_epoch} steps an epoch: too few to stop inside one"
    );
    let mid = per_epoch + per_epoch / 2; // inside the second epoch
    let b = tmp.path().join("b");
    let sb1 = run::<CpuBackend>(
        &small(&b, 2, mid),
        Default::default(),
        stop(),
        &mut |_, _| {},
    )
    .unwrap();
    assert_eq!((sb1.steps, sb1.epochs), (mid, 1));
    // The cut epoch has a line of its own, marked partial, which the resume replaces.
    let losses = |d: &std::path::Path| {
        kigan_model::store::read_losses(&d.join(kigan_model::store::LOSSES_FILE)).unwrap()
    };
    let cut = losses(&b);
    assert_eq!(cut.len(), 2, "the first epoch and the cut second");
    assert!(!cut[0].partial && cut[1].partial);
    assert_eq!((cut[1].epoch, cut[1].step), (2, mid));
    let mut ob = small(&b, 2, 0);
    ob.resume = true;
    let sb = run::<CpuBackend>(&ob, Default::default(), stop(), &mut |_, _| {}).unwrap();
    assert_eq!((sb.steps, sb.epochs), (sa.steps, 2));
    let latest = |d: &std::path::Path| {
        CheckpointDir::open(d)
            .unwrap()
            .pointer(LATEST)
            .unwrap()
            .unwrap()
            .1
    };
    let (ma, mb) = (
        CheckpointDir::meta(&latest(&a)).unwrap(),
        CheckpointDir::meta(&latest(&b)).unwrap(),
    );
    assert_eq!(ma.step, mb.step);
    assert_eq!(mb.progress.batch_in_epoch, 0);
    assert_eq!(ma.loss_g, mb.loss_g, "final generator loss");
    assert_eq!(ma.val_ade, mb.val_ade, "validation minADE");
    let (ea, _) = ade_of(&latest(&a), &rec, 3);
    let (eb, _) = ade_of(&latest(&b), &rec, 3);
    assert_eq!(ea, eb, "uninterrupted {ea} vs resumed {eb}");
    // The loss log: the same epochs with the same means (wall-clock time aside).
    let (la, lb) = (losses(&a), losses(&b));
    assert_eq!(la.len(), 2);
    assert_eq!(la.len(), lb.len());
    assert!(
        lb.iter().all(|l| !l.partial),
        "the resumed run's lines are whole"
    );
    for (x, y) in la.iter().zip(&lb) {
        assert_eq!((x.epoch, x.step), (y.epoch, y.step));
        assert!((x.mean.variety - y.mean.variety).abs() < 1e-9 * x.mean.variety.abs().max(1.0));
        assert!((x.mean.d - y.mean.d).abs() < 1e-9);
    }
}

/// Older trainers wrote progress without the best score. A resume takes it from the
/// checkpoint `best` names, so a validation that does not beat that checkpoint counts
/// towards the plateau instead of becoming the new best.
#[test]
fn resume_takes_the_best_score_from_the_best_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = write_arc_recording(tmp.path(), 4, 30);
    let out = tmp.path().join("c");
    let mut o = opts(&rec, &out, 1, 0);
    assert_eq!(train(&o).epochs, 1);
    let dir = CheckpointDir::open(&out).unwrap();
    let edit = |path: std::path::PathBuf, f: &dyn Fn(&mut serde_json::Value)| {
        let mut m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        f(&mut m);
        std::fs::write(&path, serde_json::to_string(&m).unwrap()).unwrap();
    };
    // The best checkpoint claims a score no later validation beats.
    edit(
        dir.pointer(BEST).unwrap().unwrap().1.join("meta.json"),
        &|m| {
            m["val_ade"] = 0.0.into();
            m["val_scene_ade"] = 0.0.into();
        },
    );
    edit(
        dir.pointer(LATEST).unwrap().unwrap().1.join("meta.json"),
        &|m| {
            m["progress"].as_object_mut().unwrap().remove("best_score");
        },
    );
    o.resume = true;
    o.train.epochs = 2;
    assert_eq!(train(&o).epochs, 2);
    let end = CheckpointDir::meta(&dir.pointer(LATEST).unwrap().unwrap().1).unwrap();
    assert_eq!(end.progress.best_score, Some(0.0));
    assert_eq!(end.progress.since_best, 1, "epoch 2 did not beat the best");
}

/// Every checkpoint records its validation per agent and per scene (never the lower
/// of the two), and `best` names the one with the lowest score of the run's
/// selection, whichever the selection is.
#[test]
fn best_is_the_lowest_score_of_the_selection() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = write_arc_recording(tmp.path(), 6, 30);
    for select in [Selection::Agent, Selection::Scene, Selection::Sum] {
        let out = tmp.path().join(select.to_string());
        let mut o = opts(&rec, &out, 6, 0);
        o.train.keep = 10;
        o.train.select = select;
        let summary = train(&o);
        let dir = CheckpointDir::open(&out).unwrap();
        let metas: Vec<_> = dir
            .versions()
            .unwrap()
            .into_iter()
            .map(|v| CheckpointDir::meta(&dir.path_of(v)).unwrap())
            .collect();
        assert_eq!(metas.len(), 6, "one checkpoint an epoch");
        for m in &metas {
            let v = m.validation().expect("every epoch checkpoint is validated");
            assert!(
                v.scene_ade >= v.ade - 1e-9,
                "{select}: per scene below per agent: {v:?}"
            );
        }
        let lowest = metas
            .iter()
            .min_by(|a, b| {
                a.score(select)
                    .unwrap()
                    .total_cmp(&b.score(select).unwrap())
            })
            .unwrap();
        let (best, _) = dir.pointer(BEST).unwrap().unwrap();
        assert_eq!(
            best, lowest.version,
            "{select}: best is not the lowest score"
        );
        assert_eq!(summary.best_score, lowest.score(select));
        let scores: Vec<f64> = metas.iter().map(|m| m.score(select).unwrap()).collect();
        eprintln!("{select}: scores {scores:?}, best v{best}");
    }
}

/// `--init-from` starts from a checkpoint's weights, records that checkpoint's round
/// in its history, refuses one that observes another number of frames than the data,
/// and takes the data's horizon when it forecasts another one.
#[test]
fn init_from_fine_tunes_and_checks_window_lengths() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = write_arc_recording(tmp.path(), 4, 30);
    let stop = || Arc::new(AtomicBool::new(false));
    let src = tmp.path().join("src");
    run::<CpuBackend>(
        &opts(&rec, &src, 1, 0),
        Default::default(),
        stop(),
        &mut |_, _| {},
    )
    .unwrap();
    let src_ckpt = CheckpointDir::open(&src)
        .unwrap()
        .pointer(LATEST)
        .unwrap()
        .unwrap()
        .1;
    let mut o = opts(&rec, &tmp.path().join("ft"), 1, 1);
    o.init_from = Some(src_ckpt.clone());
    o.train.lr_g = 0.0;
    o.train.lr_d = 0.0;
    let s = run::<CpuBackend>(&o, Default::default(), stop(), &mut |_, _| {}).unwrap();
    assert_eq!(s.steps, 1);
    let ft = CheckpointDir::open(tmp.path().join("ft"))
        .unwrap()
        .pointer(LATEST)
        .unwrap()
        .unwrap()
        .1;
    // With zero learning rates the fine-tuned weights are the source's.
    assert_eq!(ade_of(&ft, &rec, 2).0, ade_of(&src_ckpt, &rec, 2).0);
    // The fine-tuned checkpoint records the round it started from, then its own.
    let src_meta = CheckpointDir::meta(&src_ckpt).unwrap();
    let ft_meta = CheckpointDir::meta(&ft).unwrap();
    assert!(src_meta.history.is_empty());
    assert_eq!(ft_meta.history, vec![src_meta.round()]);
    assert_eq!(ft_meta.history[0].step, src_meta.step);
    assert_eq!(ft_meta.rounds().len(), 2);
    let mut bad = opts(&rec, &tmp.path().join("bad"), 1, 1);
    bad.data.obs_len += 2;
    bad.init_from = Some(src_ckpt.clone());
    let e = run::<CpuBackend>(&bad, Default::default(), stop(), &mut |_, _| {}).unwrap_err();
    assert!(e.to_string().contains("--init-from"), "{e}");
    let mut longer = opts(&rec, &tmp.path().join("longer"), 1, 1);
    longer.data.pred_len += 2;
    longer.init_from = Some(src_ckpt.clone());
    longer.train.lr_g = 0.0;
    longer.train.lr_d = 0.0;
    run::<CpuBackend>(&longer, Default::default(), stop(), &mut |_, _| {}).unwrap();
    let long_ckpt = CheckpointDir::open(tmp.path().join("longer"))
        .unwrap()
        .pointer(LATEST)
        .unwrap()
        .unwrap()
        .1;
    let (long_model, long_cfg) = load_model::<CpuBackend>(&long_ckpt, &Default::default()).unwrap();
    assert_eq!(long_cfg.pred_len, o.data.pred_len + 2);
    assert_eq!(long_model.pred_len, o.data.pred_len + 2);
    // With zero learning rates the weights are the source's.
    let (src_model, _) = load_model::<CpuBackend>(&src_ckpt, &Default::default()).unwrap();
    assert_eq!(
        src_model.dec_out.weight.val().into_data(),
        long_model.dec_out.weight.val().into_data()
    );
}

#[test]
fn ctrl_c_writes_a_final_checkpoint_and_latest_points_at_it() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = write_arc_recording(tmp.path(), 6, 60);
    let out = tmp.path().join("ckpt");
    let mut child = tiny_trainer(&rec, &out)
        .args(["--epochs", "100000"])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Wait (watchdog-bounded) for the first end-of-epoch checkpoint, then interrupt.
    let dir = CheckpointDir::open(&out).unwrap();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    while dir.pointer(LATEST).ok().flatten().is_none() {
        assert!(
            std::time::Instant::now() < deadline,
            "no checkpoint within the watchdog time"
        );
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    // A second trainer pointed at the same folder refuses while the first holds it.
    let second = Command::new(bin("kigan-train"))
        .arg("--data")
        .arg(&rec)
        .arg("--out")
        .arg(&out)
        .args(["--small", "--obs", "8", "--pred", "8", "--max-steps", "1"])
        .arg("--no-progress")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&second.stderr);
    assert!(!second.status.success(), "the second trainer ran: {err}");
    assert!(err.contains("another trainer"), "{err}");
    // SAFETY: plain kill(2) on our own child's pid.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(130), "exit status {status:?}");
    let (v, path) = dir.pointer(LATEST).unwrap().unwrap();
    let meta = CheckpointDir::meta(&path).unwrap();
    assert!(
        v >= 2,
        "a final checkpoint after the first one (latest = v{v})"
    );
    assert!(meta.has_optimizer);
    load_model::<NdArray>(&path, &Default::default()).unwrap();
}

/// `kigan-train` on the recording `rec` into `out` with the tiny settings of these
/// tests (small model, 8/8 frames, batch 2, K = 2, 8 validation windows).
fn tiny_trainer(rec: &std::path::Path, out: &std::path::Path) -> Command {
    let mut c = Command::new(bin("kigan-train"));
    c.arg("--data").arg(rec).arg("--out").arg(out).args([
        "--small",
        "--obs",
        "8",
        "--pred",
        "8",
        "--batch",
        "2",
        "--k",
        "2",
        "--no-progress",
        "--val-windows",
        "8",
    ]);
    c
}

/// A folder's files and their bytes, as `tree_bytes` reads them.
type Tree = Vec<(String, Vec<u8>)>;

/// A trained folder and a resumed trainer on it whose disk has no room for a
/// checkpoint (its file-size limit below a model file: writes fail with EFBIG as they
/// do with ENOSPC). Returns the folder's bytes before, the resumed run's output and the
/// folder's bytes after.
fn resume_on_a_full_disk(extra: &[&str]) -> (Tree, Output, Tree) {
    use std::os::unix::process::CommandExt;
    let tmp = tempfile::tempdir().unwrap();
    let rec = write_arc_recording(tmp.path(), 6, 120);
    let out = tmp.path().join("ckpt");
    let args = ["--checkpoint-every", "3", "--validate-checkpoints"];
    let ok = tiny_trainer(&rec, &out)
        .args(args)
        .args(["--max-steps", "6"])
        .output()
        .unwrap();
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    let before = tree_bytes(&out);
    assert!(
        ["latest", "best"]
            .iter()
            .all(|p| names(&before).iter().any(|n| n == p)),
        "{:?}: {}",
        names(&before),
        String::from_utf8_lossy(&ok.stderr)
    );
    let model = before
        .iter()
        .find(|(k, _)| k.ends_with("model.mpk"))
        .map(|(_, v)| v.len())
        .unwrap();

    let mut full = tiny_trainer(&rec, &out);
    full.args(args)
        .args(["--resume", "--max-steps", "12", "--json"])
        .args(extra);
    let limit = (model / 2) as libc::rlim_t;
    // SAFETY: runs in the forked child before exec and only calls setrlimit(2) and
    // signal(2), both async-signal-safe; nothing is allocated or locked.
    unsafe {
        full.pre_exec(move || {
            let r = libc::rlimit {
                rlim_cur: limit,
                rlim_max: limit,
            };
            if libc::setrlimit(libc::RLIMIT_FSIZE, &r) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // A write past the limit then fails with EFBIG instead of killing.
            libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
            Ok(())
        });
    }
    let failed = full.output().unwrap();
    let err = String::from_utf8_lossy(&failed.stderr).into_owned();
    assert!(
        err.contains(&out.display().to_string()) && err.contains("File too large"),
        "{err}"
    );
    let after = tree_bytes(&out);
    (before, failed, after)
}

fn names(t: &[(String, Vec<u8>)]) -> Vec<String> {
    t.iter().map(|(n, _)| n.clone()).collect()
}

/// On a full disk the trainer stops with an error that names the checkpoint folder,
/// and the folder is byte for byte what it was: every earlier checkpoint, `latest`,
/// `best`, the loss log, no half-written version.
#[test]
fn a_full_disk_stops_the_trainer_and_keeps_every_checkpoint() {
    let (before, failed, after) = resume_on_a_full_disk(&[]);
    let err = String::from_utf8_lossy(&failed.stderr);
    assert_eq!(failed.status.code(), Some(1), "{err}");
    assert_eq!(names(&after), names(&before), "{err}");
    assert!(after == before, "a file changed: {err}");
}

/// With `--on-write-error skip` (what `kigan run --train` asks for) the same full disk
/// costs checkpoints, not the training: the run trains to its last step, ends with
/// status 0, counts every skipped write in its summary, and leaves every checkpoint and
/// pointer as it was.
#[test]
fn a_full_disk_under_skip_trains_on_and_keeps_every_checkpoint() {
    let (before, done, after) = resume_on_a_full_disk(&["--on-write-error", "skip"]);
    let err = String::from_utf8_lossy(&done.stderr);
    assert!(done.status.success(), "{err}");
    let summary: serde_json::Value = serde_json::from_slice(&done.stdout)
        .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&done.stdout)));
    assert_eq!(summary["steps"], 12, "{summary}");
    // Every checkpoint after the resumed step 6 (every 3 steps and at epoch ends).
    let failures = summary["write_failures"].as_u64().unwrap();
    assert!(failures >= 2, "{summary}");
    assert_eq!(summary["checkpoints"], serde_json::json!([]), "{summary}");
    assert!(err.contains("checkpoint not written"), "{err}");
    assert_eq!(names(&after), names(&before), "{err}");
    // The loss log is small enough for the disk's limit and goes on growing; every
    // checkpoint and pointer is as it was.
    let kept = |t: &[(String, Vec<u8>)]| -> Tree {
        t.iter()
            .filter(|(n, _)| !n.ends_with("losses.jsonl"))
            .cloned()
            .collect()
    };
    assert!(
        kept(&after) == kept(&before),
        "a checkpoint file changed: {err}"
    );
}
