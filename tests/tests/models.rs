//! The shipped pretrained models under `models/`: every one is there, loads on the
//! CPU, stays within the size budget, says how it was trained, and beats constant
//! velocity in minADE and minFDE on a slice of data it never trained on (the generated
//! drone-realism validation seed for the vehicles (12/12 and 12/18), where it must beat constant
//! acceleration too, the last fifth of each SinD pedestrian
//! recording, the other city for the two cross-city SinD models, the held-out scene
//! of each ETH/UCY leave-one-out model).

use std::path::{Path, PathBuf};

use burn::backend::NdArray;
use kigan_data::dataset::Dataset;
use kigan_data::window::SceneWindow;
use kigan_model::eval::{EvalConfig, dataset_windows, evaluate_windows};
use kigan_model::store::CheckpointDir;
use kigan_model::{ConstantAcceleration, ConstantVelocity, KiGanPredictor, load_model};
use kigan_tests::{data_or_skip, workspace_root};
use kigan_trainer::data::{DataSpec, TrainData};

/// Every model the repository ships, with its window lengths.
const SHIPPED: [(&str, usize, usize); 10] = [
    ("synth-vehicles", 12, 12),
    ("synth-vehicles-p18", 12, 18),
    ("sind-pedestrians", 12, 12),
    ("sind-ped-from-cq", 12, 12),
    ("sind-ped-from-cc", 12, 12),
    ("eth-ucy-eth", 8, 12),
    ("eth-ucy-hotel", 8, 12),
    ("eth-ucy-univ", 8, 12),
    ("eth-ucy-zara1", 8, 12),
    ("eth-ucy-zara2", 8, 12),
];

fn models_dir() -> PathBuf {
    workspace_root().join("models")
}

fn dir_size(p: &Path) -> u64 {
    std::fs::read_dir(p)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| {
            let m = e.metadata().unwrap();
            if m.is_dir() {
                dir_size(&e.path())
            } else {
                m.len()
            }
        })
        .sum()
}

#[test]
fn every_shipped_model_loads_and_says_how_it_was_trained() {
    let mut total = 0;
    for (name, obs, pred) in SHIPPED {
        let dir = models_dir().join(name);
        let (_, cfg) = load_model::<NdArray>(&dir, &Default::default())
            .unwrap_or_else(|e| panic!("models/{name}: {e}"));
        assert_eq!((cfg.obs_len, cfg.pred_len), (obs, pred), "models/{name}");
        let meta = CheckpointDir::meta(&dir).unwrap();
        assert!(
            meta.val_ade.is_some() && meta.val_fde.is_some(),
            "models/{name}: no validation scores"
        );
        let epochs: usize = meta.rounds().iter().map(|r| r.epoch).sum();
        assert!(epochs > 0, "models/{name}: not trained a whole epoch");
        let command = meta.command.unwrap_or_default();
        assert!(
            command.contains("kigan-train"),
            "models/{name}: command {command:?}"
        );
        assert!(
            dir.join("losses.jsonl").is_file(),
            "models/{name}: no loss curve"
        );
        total += dir_size(&dir);
    }
    assert!(
        total <= 40 << 20,
        "models/ holds {total} bytes, over 40 MiB"
    );
}

/// The shipped weights are half precision (the size halves, minADE moves < 0.2 %,
/// `bench/results/accuracy.md`), and half → full is exact: a full-precision copy
/// forecasts the same bits.
#[test]
fn shipped_weights_are_half_precision_and_widen_exactly() {
    use kigan_model::{Precision, save_model_with};
    let tmp = tempfile::tempdir().unwrap();
    for (name, _, _) in SHIPPED {
        let dir = models_dir().join(name);
        let manifest: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join("model.manifest.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(manifest["precision"], "half", "models/{name}");
    }
    let (model, cfg) =
        load_model::<NdArray>(models_dir().join("synth-vehicles"), &Default::default()).unwrap();
    let full = tmp.path().join("full");
    save_model_with(&full, &model, &cfg, Precision::Full).unwrap();
    let (widened, _) = load_model::<NdArray>(&full, &Default::default()).unwrap();
    let rec = tmp.path().join("s3");
    kigan_synth::generate(
        &kigan_synth::SynthConfig {
            seed: 3,
            minutes: 0.5,
            ..Default::default()
        },
        &rec,
    )
    .unwrap();
    let ds = Dataset::load(&rec).unwrap();
    let ws = slice(dataset_windows(&ds, 12, 12, 1).unwrap(), 7, 20);
    let score = |m| {
        let p = KiGanPredictor::<NdArray> {
            model: m,
            device: Default::default(),
            seed: 0,
            obs_len: 12,
        };
        let r = evaluate_windows(&p, &ws, &eval_config(12, 12), "half").unwrap();
        (r.ade, r.fde)
    };
    assert_eq!(score(model), score(widened));
}

/// How every model here is scored: K = 20, stride 1.
fn eval_config(obs_len: usize, pred_len: usize) -> EvalConfig {
    EvalConfig {
        obs_len,
        pred_len,
        stride: 1,
        k: 20,
        batch: 32,
        dt_s: None,
        transform: None,
    }
}

/// minADE/minFDE (K = 20) of a shipped model and of CV on `windows`. The model's 20
/// samples are all the generator's: a model served with CV as one of them
/// (`cv_sample`) could never score worse than CV, so here it is scored without.
fn model_vs_cv(name: &str, windows: &[SceneWindow], dt: f64) -> ((f64, f64), (f64, f64)) {
    let (mut model, cfg) =
        load_model::<NdArray>(models_dir().join(name), &Default::default()).unwrap();
    model.cv_sample = false;
    let ecfg = eval_config(cfg.obs_len, cfg.pred_len);
    let p = KiGanPredictor::<NdArray> {
        model,
        device: Default::default(),
        seed: 0,
        obs_len: cfg.obs_len,
    };
    let m = evaluate_windows(&p, windows, &ecfg, name).unwrap();
    let cv = ConstantVelocity {
        pred_len: cfg.pred_len,
        dt: dt as f32,
    };
    let c = evaluate_windows(&cv, windows, &ecfg, name).unwrap();
    eprintln!(
        "{name}: {} agent windows, minADE/minFDE {:.3}/{:.3} vs CV {:.3}/{:.3}",
        m.agents, m.ade, m.fde, c.ade, c.fde
    );
    ((m.ade, m.fde), (c.ade, c.fde))
}

fn assert_beats_cv(name: &str, windows: &[SceneWindow], dt: f64) {
    assert!(!windows.is_empty(), "{name}: no windows");
    let ((ade, fde), (cv_ade, cv_fde)) = model_vs_cv(name, windows, dt);
    assert!(
        ade < cv_ade,
        "{name}: minADE {ade:.3} not below CV {cv_ade:.3}"
    );
    assert!(
        fde < cv_fde,
        "{name}: minFDE {fde:.3} not below CV {cv_fde:.3}"
    );
}

/// Every `n`-th window, at most `max` of them.
fn slice(ws: Vec<SceneWindow>, every: usize, max: usize) -> Vec<SceneWindow> {
    ws.into_iter().step_by(every.max(1)).take(max).collect()
}

#[test]
fn synth_vehicles_beats_cv_and_ca_on_the_drone_validation_seed() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path().join("s3");
    kigan_synth::generate(
        &kigan_synth::SynthConfig {
            seed: 3,
            minutes: 1.5,
            realism: kigan_synth::Realism::drone(),
            ..Default::default()
        },
        &rec,
    )
    .unwrap();
    let ds = Dataset::load(&rec).unwrap();
    // The 12/12 model and the 12/18 one, each on its own horizon.
    for (name, pred) in [("synth-vehicles", 12), ("synth-vehicles-p18", 18)] {
        let ws = slice(dataset_windows(&ds, 12, pred, 1).unwrap(), 5, 150);
        let ((ade, fde), (cv_ade, cv_fde)) = model_vs_cv(name, &ws, ds.dt_s);
        assert!(
            ade < cv_ade && fde < cv_fde,
            "{name}: not below CV {cv_ade:.3}/{cv_fde:.3}"
        );
        let ca = ConstantAcceleration {
            pred_len: pred,
            dt: ds.dt_s as f32,
        };
        let c = evaluate_windows(&ca, &ws, &eval_config(12, pred), name).unwrap();
        eprintln!("{name}: CA {:.3}/{:.3}", c.ade, c.fde);
        assert!(
            ade < c.ade,
            "{name}: minADE {ade:.3} not below CA {:.3}",
            c.ade
        );
        assert!(
            fde < c.fde,
            "{name}: minFDE {fde:.3} not below CA {:.3}",
            c.fde
        );
    }
}

#[test]
fn sind_pedestrians_beats_cv_on_the_held_out_fifth() {
    let Some(root) = data_or_skip("sind_pedestrians_beats_cv_on_the_held_out_fifth") else {
        return;
    };
    let sind = root.join("sind");
    let data = TrainData::load(&DataSpec {
        train: vec![
            sind.join("chongqing_6_22_NR_1"),
            sind.join("changchun_pudong_507_009"),
        ],
        val: vec![],
        eth: None,
        obs_len: 12,
        pred_len: 12,
        stride: 1,
        val_fraction: 0.2,
    })
    .unwrap();
    assert_beats_cv("sind-pedestrians", &slice(data.val, 3, 300), data.dt_s);
}

/// The models trained on one city's pedestrians only, scored on the other city's
/// recording (every window of it is unseen).
#[test]
fn sind_cross_city_models_beat_cv_on_the_other_city() {
    let Some(root) = data_or_skip("sind_cross_city_models_beat_cv_on_the_other_city") else {
        return;
    };
    let sind = root.join("sind");
    for (name, other) in [
        ("sind-ped-from-cq", "changchun_pudong_507_009"),
        ("sind-ped-from-cc", "chongqing_6_22_NR_1"),
    ] {
        let ds = Dataset::load(&sind.join(other)).unwrap();
        let ws = dataset_windows(&ds, 12, 12, 1).unwrap();
        assert_beats_cv(name, &slice(ws, 20, 300), ds.dt_s);
    }
}

#[test]
fn eth_ucy_models_beat_cv_on_their_held_out_scene() {
    let Some(root) = data_or_skip("eth_ucy_models_beat_cv_on_their_held_out_scene") else {
        return;
    };
    for scene in ["eth", "hotel", "univ", "zara1", "zara2"] {
        let split = kigan_data::ethucy::loo_split(&root.join("eth_ucy"), scene).unwrap();
        let mut ws = Vec::new();
        for f in &split.test {
            let ds = Dataset::load(f).unwrap();
            ws.extend(dataset_windows(&ds, 8, 12, 1).unwrap());
        }
        assert_beats_cv(
            &format!("eth-ucy-{scene}"),
            &slice(ws, 2, 300),
            kigan_data::ethucy::STEP_S,
        );
    }
}
