//! Offline evaluation: minADE / minFDE in metres over K samples on every observation
//! window of a dataset, for any [`Predictor`] (KI-GAN, CV, CA). One implementation for
//! `kigan eval`, the trainer's validation and the pipeline's consistency tests, so
//! their numbers agree.
//!
//! Two protocols are reported side by side:
//! * **per agent** — each agent's best of K samples, independently (the usual one);
//! * **per scene** — the public Social-GAN/KI-GAN code's: for each scene window, the
//!   sample index k with the smallest summed error over the scene's agents, used for
//!   all of them (never lower than per agent).

use std::collections::BTreeMap;

use crate::transform::{SceneTransform, transform_scenes};
use crate::{
    AgentTrack, HostBatch, HostPrediction, HostScene, PredictError, Predictor, ade_fde, scene_key,
};
use kigan_data::agent::AgentClass;
use kigan_data::dataset::Dataset;
use kigan_data::manoeuvre::Manoeuvre;
use kigan_data::signal::phase;
use kigan_data::window::{Assembler, SceneWindow, WindowConfig, WindowError};

/// Why an evaluation failed.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Window(#[from] WindowError),
    #[error("evaluation: predictor {name}: {source}")]
    Predict {
        name: String,
        #[source]
        source: PredictError,
    },
    #[error("evaluation: predictor {name} forecasts {got} steps, the windows need {want}")]
    PredLen {
        name: String,
        got: usize,
        want: usize,
    },
    #[error("evaluation: no windows with {obs} observed + {pred} future frames in {dataset}")]
    NoWindows {
        dataset: String,
        obs: usize,
        pred: usize,
    },
}

/// Converts a window to the model's host scene layout (positions, motion, class, size).
pub fn window_to_scene(w: &SceneWindow) -> HostScene {
    HostScene {
        key: scene_key(w.frame, w.part),
        phase: w.phases.clone(),
        agents: w
            .agents
            .iter()
            .map(|a| AgentTrack::from_obs(&a.obs, a.class, a.length, a.width))
            .collect(),
    }
}

/// Ground-truth futures of a batch of windows, `[B, A, P, 2]` padded like
/// [`HostBatch::from_scenes`] (agents in window order).
pub fn windows_truth(ws: &[&SceneWindow], agents: usize, pred_len: usize) -> Vec<f32> {
    let mut t = vec![0.0f32; ws.len() * agents * pred_len * 2];
    for (b, w) in ws.iter().enumerate() {
        for (a, ag) in w.agents.iter().enumerate() {
            for (s, p) in ag.future.iter().enumerate().take(pred_len) {
                let i = ((b * agents + a) * pred_len + s) * 2;
                t[i] = p[0];
                t[i + 1] = p[1];
            }
        }
    }
    t
}

/// Mean errors of a group of agent-windows.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct Errors {
    /// Agent-windows scored.
    pub agents: u64,
    /// Per-agent minADE (m).
    pub ade: f64,
    /// Per-agent minFDE (m).
    pub fde: f64,
    /// Per-scene minADE (m).
    pub scene_ade: f64,
    /// Per-scene minFDE (m).
    pub scene_fde: f64,
}

#[derive(Debug, Clone, Copy, Default)]
struct Acc {
    n: u64,
    ade: f64,
    fde: f64,
    sade: f64,
    sfde: f64,
}

impl Acc {
    fn add(&mut self, ade: f64, fde: f64, sade: f64, sfde: f64) {
        self.n += 1;
        self.ade += ade;
        self.fde += fde;
        self.sade += sade;
        self.sfde += sfde;
    }

    fn finish(&self) -> Errors {
        let n = self.n.max(1) as f64;
        Errors {
            agents: self.n,
            ade: self.ade / n,
            fde: self.fde / n,
            scene_ade: self.sade / n,
            scene_fde: self.sfde / n,
        }
    }
}

/// The result of one evaluation.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct EvalReport {
    pub predictor: String,
    pub dataset: String,
    pub obs_len: usize,
    pub pred_len: usize,
    pub stride: u32,
    pub k: usize,
    /// Scene windows scored.
    pub windows: u64,
    /// Agent-windows scored.
    pub agents: u64,
    /// Per-agent minADE / minFDE (m).
    pub ade: f64,
    pub fde: f64,
    /// Per-scene minADE / minFDE (m), the public code's protocol.
    pub scene_ade: f64,
    pub scene_fde: f64,
    pub by_class: BTreeMap<String, Errors>,
    /// Keyed by the phase code of the window's last observed frame, `"<code> <name>"`.
    pub by_phase: BTreeMap<String, Errors>,
    /// Keyed by [`Manoeuvre`] name; empty unless [`EvalConfig::dt_s`] is given.
    pub by_manoeuvre: BTreeMap<String, Errors>,
}

/// Evaluation settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EvalConfig {
    pub obs_len: usize,
    pub pred_len: usize,
    /// Anchor stride; 1 = every frame at which an agent has obs + pred frames.
    pub stride: u32,
    pub k: usize,
    /// Scene windows per predictor call.
    pub batch: usize,
    /// Seconds per frame; with it the report also breaks the agents down by
    /// [`Manoeuvre`] (which needs speeds in m/s).
    pub dt_s: Option<f64>,
    /// Every scene turned and zoomed by this before it is forecast and scored (with
    /// its truth): how a model fares on a site whose roads run another way or whose
    /// road users move faster. `None`: as recorded.
    pub transform: Option<SceneTransform>,
}

/// All windows of a dataset with their futures (stride as configured).
pub fn dataset_windows(
    ds: &Dataset,
    obs_len: usize,
    pred_len: usize,
    stride: u32,
) -> Result<Vec<SceneWindow>, WindowError> {
    Ok(Assembler::run_all(window_config(obs_len, pred_len, stride, true), &ds.frames)?.0)
}

fn window_config(obs_len: usize, pred_len: usize, stride: u32, with_future: bool) -> WindowConfig {
    WindowConfig {
        obs_len,
        pred_len,
        stride,
        with_future,
        ..WindowConfig::default()
    }
}

/// The live pipeline's windows: every agent with `obs_len` observed frames at the
/// anchor is in the scene (as `kigan infer` sees it), and only those whose next
/// `pred_len` frames are in the data get a `future` and are scored; the others are
/// neighbours only (empty `future`). Windows without a scorable agent are left out. For
/// a social model this differs from [`dataset_windows`] (the literature's protocol,
/// where a scene holds only agents present over the whole obs + pred span), because
/// the neighbour sets differ; for CV and CA both give the same scores.
pub fn live_windows(
    ds: &Dataset,
    obs_len: usize,
    pred_len: usize,
    stride: u32,
) -> Result<Vec<SceneWindow>, WindowError> {
    let cfg = window_config(obs_len, pred_len, stride, false);
    let (mut windows, _) = Assembler::run_all(cfg, &ds.frames)?;
    let index: std::collections::HashMap<u32, std::collections::HashMap<u32, [f32; 2]>> = ds
        .frames
        .iter()
        .map(|f| {
            (
                f.frame,
                f.agents.iter().map(|a| (a.id, [a.x, a.y])).collect(),
            )
        })
        .collect();
    for w in &mut windows {
        for a in &mut w.agents {
            let fut: Option<Vec<[f32; 2]>> = (1..=pred_len as u32)
                .map(|t| {
                    index
                        .get(&(w.frame + t))
                        .and_then(|m| m.get(&a.id))
                        .copied()
                })
                .collect();
            a.future = fut.unwrap_or_default();
        }
    }
    windows.retain(|w| w.agents.iter().any(|a| a.future.len() == pred_len));
    Ok(windows)
}

/// Scores `predictor` on `windows`. Agents whose `future` is shorter than `pred_len`
/// are neighbours only: they take part in the forecast but are not scored.
pub fn evaluate_windows(
    predictor: &dyn Predictor,
    windows: &[SceneWindow],
    cfg: &EvalConfig,
    dataset: &str,
) -> Result<EvalReport, EvalError> {
    if windows.is_empty() {
        return Err(EvalError::NoWindows {
            dataset: dataset.to_string(),
            obs: cfg.obs_len,
            pred: cfg.pred_len,
        });
    }
    if predictor.pred_len() != cfg.pred_len {
        return Err(EvalError::PredLen {
            name: predictor.name().to_string(),
            got: predictor.pred_len(),
            want: cfg.pred_len,
        });
    }
    let mut all = Acc::default();
    let mut by_class: BTreeMap<AgentClass, Acc> = BTreeMap::new();
    let mut by_phase: BTreeMap<u8, Acc> = BTreeMap::new();
    let mut by_manoeuvre: BTreeMap<Manoeuvre, Acc> = BTreeMap::new();
    let mut n_windows = 0u64;
    let p = cfg.pred_len;
    for chunk in windows.chunks(cfg.batch.max(1)) {
        let scenes: Vec<HostScene> = chunk.iter().map(window_to_scene).collect();
        let mut batch =
            HostBatch::from_scenes(&scenes, cfg.obs_len).map_err(|e| EvalError::Predict {
                name: predictor.name().to_string(),
                source: e.into(),
            })?;
        let refs: Vec<&SceneWindow> = chunk.iter().collect();
        let mut truth = windows_truth(&refs, batch.agents, p);
        if let Some(tr) = cfg.transform {
            let all = vec![tr; batch.scenes];
            transform_scenes(&mut batch, &mut truth, p, &all);
        }
        let pred = predictor
            .predict(&batch, cfg.k)
            .map_err(|source| EvalError::Predict {
                name: predictor.name().to_string(),
                source,
            })?;
        score_batch(&pred, &truth, chunk, batch.agents, p, &mut |w, ag, e| {
            all.add(e[0], e[1], e[2], e[3]);
            by_class
                .entry(ag.class)
                .or_default()
                .add(e[0], e[1], e[2], e[3]);
            let ph = *w.phases.last().unwrap_or(&phase::UNKNOWN);
            by_phase.entry(ph).or_default().add(e[0], e[1], e[2], e[3]);
            if let Some(m) = cfg.dt_s.and_then(|dt| Manoeuvre::of(ag, dt)) {
                by_manoeuvre
                    .entry(m)
                    .or_default()
                    .add(e[0], e[1], e[2], e[3]);
            }
        });
        n_windows += chunk.len() as u64;
    }
    let e = all.finish();
    Ok(EvalReport {
        predictor: predictor.name().to_string(),
        dataset: dataset.to_string(),
        obs_len: cfg.obs_len,
        pred_len: cfg.pred_len,
        stride: cfg.stride,
        k: cfg.k,
        windows: n_windows,
        agents: e.agents,
        ade: e.ade,
        fde: e.fde,
        scene_ade: e.scene_ade,
        scene_fde: e.scene_fde,
        by_class: by_class
            .iter()
            .map(|(c, a)| (c.to_string(), a.finish()))
            .collect(),
        by_phase: by_phase
            .iter()
            .map(|(c, a)| (format!("{c} {}", phase::name(*c)), a.finish()))
            .collect(),
        by_manoeuvre: by_manoeuvre
            .iter()
            .map(|(m, a)| (m.to_string(), a.finish()))
            .collect(),
    })
}

/// Per agent: [minADE, minFDE, scene-min ADE, scene-min FDE].
fn score_batch(
    pred: &HostPrediction,
    truth: &[f32],
    windows: &[SceneWindow],
    agents: usize,
    p: usize,
    sink: &mut dyn FnMut(&SceneWindow, &kigan_data::window::WindowAgent, [f64; 4]),
) {
    let k = pred.k;
    for (b, w) in windows.iter().enumerate() {
        let n = w.agents.len();
        // ade[k][a], fde[k][a]
        let mut ade = vec![0.0f64; k * n];
        let mut fde = vec![0.0f64; k * n];
        for s in 0..k {
            for a in 0..n {
                let i0 = (b * agents + a) * p * 2;
                (ade[s * n + a], fde[s * n + a]) = ade_fde(
                    p,
                    |t| pred.at(s, b, a, t),
                    |t| [truth[i0 + 2 * t], truth[i0 + 2 * t + 1]],
                );
            }
        }
        let scored: Vec<bool> = w.agents.iter().map(|a| a.future.len() >= p).collect();
        let best_scene = |v: &[f64]| -> usize {
            let sum =
                |x: usize| -> f64 { (0..n).filter(|&a| scored[a]).map(|a| v[x * n + a]).sum() };
            (0..k)
                .min_by(|&x, &y| sum(x).total_cmp(&sum(y)))
                .unwrap_or(0)
        };
        let ka = best_scene(&ade);
        let kf = best_scene(&fde);
        for (a, ag) in w.agents.iter().enumerate() {
            if !scored[a] {
                continue;
            }
            let min_ade = (0..k).map(|s| ade[s * n + a]).fold(f64::INFINITY, f64::min);
            let min_fde = (0..k).map(|s| fde[s * n + a]).fold(f64::INFINITY, f64::min);
            sink(w, ag, [min_ade, min_fde, ade[ka * n + a], fde[kf * n + a]]);
        }
    }
}

/// Evaluates `predictor` on every window of `ds`.
pub fn evaluate(
    predictor: &dyn Predictor,
    ds: &Dataset,
    cfg: &EvalConfig,
) -> Result<EvalReport, EvalError> {
    let windows = dataset_windows(ds, cfg.obs_len, cfg.pred_len, cfg.stride)?;
    evaluate_windows(predictor, &windows, cfg, &ds.name)
}

impl EvalReport {
    /// A markdown table in the style of KI-GAN Table 2 (one row per predictor).
    pub fn markdown_table(reports: &[EvalReport]) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "| model | data | obs/pred | K | windows | agents | minADE (m) | minFDE (m) | scene minADE | scene minFDE |"
        );
        let _ = writeln!(
            s,
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"
        );
        for r in reports {
            let _ = writeln!(
                s,
                "| {} | {} | {}/{} | {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} |",
                r.predictor,
                r.dataset,
                r.obs_len,
                r.pred_len,
                r.k,
                r.windows,
                r.agents,
                r.ade,
                r.fde,
                r.scene_ade,
                r.scene_fde
            );
        }
        s
    }

    /// Per-class, per-phase and (when scored) per-manoeuvre breakdown as markdown.
    pub fn breakdown_markdown(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "| {} | group | agents | minADE (m) | minFDE (m) |",
            self.predictor
        );
        let _ = writeln!(s, "| --- | --- | --- | --- | --- |");
        for (k, e) in &self.by_class {
            let _ = writeln!(
                s,
                "| class | {k} | {} | {:.3} | {:.3} |",
                e.agents, e.ade, e.fde
            );
        }
        for (k, e) in &self.by_phase {
            let _ = writeln!(
                s,
                "| phase | {k} | {} | {:.3} | {:.3} |",
                e.agents, e.ade, e.fde
            );
        }
        // In the order of `Manoeuvre::ALL`, not alphabetically.
        for m in Manoeuvre::ALL {
            if let Some(e) = self.by_manoeuvre.get(m.name()) {
                let _ = writeln!(
                    s,
                    "| manoeuvre | {m} | {} | {:.3} | {:.3} |",
                    e.agents, e.ade, e.fde
                );
            }
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ConstantVelocity;
    use kigan_data::window::{AgentState, FrameData};

    /// One agent moving at constant speed then braking: CV is exact on the straight
    /// part and off by a hand-computed amount where it brakes.
    #[test]
    fn cv_on_hand_made_data_equals_hand_computed_errors() {
        // Agent 1: x = t (1 m per 0.1 s frame → vx = 10 m/s) for frames 0..=3, then stops.
        let xs = [0.0f32, 1.0, 2.0, 3.0, 3.0, 3.0];
        let frames: Vec<FrameData> = xs
            .iter()
            .enumerate()
            .map(|(f, &x)| FrameData {
                frame: f as u32,
                timestamp_ms: f as f64 * 100.0,
                phase: 1,
                agents: vec![AgentState {
                    id: 1,
                    class: AgentClass::Car,
                    x,
                    y: 0.0,
                    vx: if f <= 3 { 10.0 } else { 0.0 },
                    vy: 0.0,
                    ax: 0.0,
                    ay: 0.0,
                    length: 4.0,
                    width: 2.0,
                }],
            })
            .collect();
        let cfg = WindowConfig {
            obs_len: 2,
            pred_len: 2,
            stride: 1,
            with_future: true,
            ..WindowConfig::default()
        };
        let windows = Assembler::run_all(cfg, &frames).unwrap().0;
        assert_eq!(
            windows.iter().map(|w| w.frame).collect::<Vec<_>>(),
            vec![1, 2, 3]
        );
        let cv = ConstantVelocity {
            pred_len: 2,
            dt: 0.1,
        };
        let eval = |transform| {
            let cfg = EvalConfig {
                obs_len: 2,
                pred_len: 2,
                stride: 1,
                k: 3,
                batch: 2,
                dt_s: Some(0.1),
                transform,
            };
            evaluate_windows(&cv, &windows, &cfg, "hand").unwrap()
        };
        let r = eval(None);
        // anchor 1: predicts 2, 3; truth 2, 3 → 0, 0.
        // anchor 2: predicts 3, 4; truth 3, 3 → errors 0, 1 → ADE 0.5, FDE 1.
        // anchor 3: predicts 4, 5; truth 3, 3 → errors 1, 2 → ADE 1.5, FDE 2.
        assert_eq!(r.windows, 3);
        assert_eq!(r.agents, 3);
        assert!((r.ade - (0.0 + 0.5 + 1.5) / 3.0).abs() < 1e-6, "{}", r.ade);
        assert!((r.fde - (0.0 + 1.0 + 2.0) / 3.0).abs() < 1e-6, "{}", r.fde);
        assert!(
            (r.scene_ade - r.ade).abs() < 1e-9,
            "deterministic: both protocols agree"
        );
        assert_eq!(r.by_class["car"].agents, 3);
        assert_eq!(r.by_phase["1 NS green"].agents, 3);
        // Speeds over two frames: anchors 1 and 2 still move at the horizon's end
        // (10 and 5 m/s), anchor 3 has stood for two frames.
        assert_eq!(r.by_manoeuvre["straight"].agents, 2);
        assert!((r.by_manoeuvre["straight"].ade - 0.25).abs() < 1e-6);
        assert_eq!(r.by_manoeuvre["stopping"].agents, 1);
        assert!((r.by_manoeuvre["stopping"].fde - 2.0).abs() < 1e-6);
        assert_eq!(r.by_manoeuvre.len(), 2);
        // CV turns with the scene: turned, the same errors; zoomed by 2, twice them.
        for (angle, scale) in [(0.7f32, 1.0f32), (0.0, 2.0), (-2.0, 2.0)] {
            let t = eval(Some(SceneTransform { angle, scale }));
            let s = f64::from(scale);
            assert!(
                (t.ade - s * r.ade).abs() < 1e-5,
                "{angle} {scale}: {}",
                t.ade
            );
            assert!(
                (t.fde - s * r.fde).abs() < 1e-5,
                "{angle} {scale}: {}",
                t.fde
            );
        }
    }
}
