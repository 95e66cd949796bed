//! `kigan plot`: a picture of one scene in the style of KI-GAN's Fig. 1 — observed
//! tracks and true futures in reds, the model's K sampled futures in greens, the stop
//! bars of the intersection and the phase code — so a person can see what the model
//! does at the light.

use std::path::{Path, PathBuf};

use burn::backend::NdArray;
use plotters::prelude::*;

use kigan_common::dataset::Dataset;
use kigan_common::eval::{dataset_windows, window_to_scene};
use kigan_common::model::{
    ConstantVelocity, HostBatch, HostPrediction, KiGanPredictor, Predictor, load_model,
};
use kigan_common::signal::phase;
use kigan_common::window::SceneWindow;

/// Why a plot could not be made.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("kigan plot: {0}")]
    Data(#[from] kigan_common::dataset::DatasetError),
    #[error("kigan plot: {0}")]
    Window(#[from] kigan_common::window::WindowError),
    #[error("kigan plot: {0}")]
    Eval(#[from] crate::evaluate::EvalCmdError),
    #[error("kigan plot: checkpoint {path}: {message}")]
    Model { path: PathBuf, message: String },
    #[error("kigan plot: {data}: no {obs}+{pred} window at or after frame {frame}")]
    NoWindow {
        data: PathBuf,
        frame: u32,
        obs: usize,
        pred: usize,
    },
    #[error("kigan plot: drawing {out}: {message}")]
    Draw { out: PathBuf, message: String },
}

/// What to plot.
#[derive(Debug, Clone)]
pub struct PlotArgs {
    /// Checkpoint (folder or directory); `None` plots the constant-velocity baseline.
    pub checkpoint: Option<PathBuf>,
    pub data: PathBuf,
    /// Anchor frame (the first window at or after it is used).
    pub frame: u32,
    pub out: PathBuf,
    pub k: usize,
    pub obs: usize,
    pub pred: usize,
    pub seed: u64,
    /// Draw the generator's (Tianjin-like) stop bars.
    pub stop_bars: bool,
    pub width: u32,
    pub height: u32,
}

/// Registers a system TrueType font for text, if one is found; without it the plot
/// is drawn without captions.
fn register_font() -> bool {
    const CANDIDATES: [&str; 3] = [
        "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
        "/usr/share/fonts/TTF/DejaVuSans.ttf",
        "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    ];
    for c in CANDIDATES {
        if let Ok(bytes) = std::fs::read(c) {
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                return true;
            }
        }
    }
    false
}

fn pick_window(windows: Vec<SceneWindow>, frame: u32) -> Option<SceneWindow> {
    windows
        .into_iter()
        .filter(|w| w.frame >= frame)
        .min_by_key(|w| (w.frame, std::cmp::Reverse(w.agents.len())))
}

/// Draws the plot; returns the window's anchor frame.
pub fn plot(a: &PlotArgs) -> Result<u32, PlotError> {
    let ds = Dataset::load(&a.data)?;
    let windows = dataset_windows(&ds, a.obs, a.pred, 1)?;
    let w = pick_window(windows, a.frame).ok_or_else(|| PlotError::NoWindow {
        data: a.data.clone(),
        frame: a.frame,
        obs: a.obs,
        pred: a.pred,
    })?;
    let batch =
        HostBatch::from_scenes(&[window_to_scene(&w)], a.obs).map_err(|e| PlotError::Model {
            path: a.data.clone(),
            message: e.to_string(),
        })?;
    let (pred, label): (HostPrediction, String) = match &a.checkpoint {
        Some(c) => {
            let dir = crate::evaluate::resolve_checkpoint(c, true)?;
            let (model, cfg) =
                load_model::<NdArray>(&dir, &Default::default()).map_err(|e| PlotError::Model {
                    path: dir.clone(),
                    message: e.to_string(),
                })?;
            let p = KiGanPredictor::<NdArray> {
                model,
                device: Default::default(),
                seed: a.seed,
                obs_len: cfg.obs_len,
            };
            let out = p.predict(&batch, a.k).map_err(|e| PlotError::Model {
                path: dir.clone(),
                message: e.to_string(),
            })?;
            (out, crate::evaluate::describe(&cfg))
        }
        None => {
            let cv = ConstantVelocity {
                pred_len: a.pred,
                dt: ds.dt_s as f32,
            };
            let out = cv.predict(&batch, 1).map_err(|e| PlotError::Model {
                path: a.data.clone(),
                message: e.to_string(),
            })?;
            (out, "constant velocity".into())
        }
    };
    draw(a, &w, &pred, &label).map_err(|message| PlotError::Draw {
        out: a.out.clone(),
        message,
    })?;
    Ok(w.frame)
}

fn draw(a: &PlotArgs, w: &SceneWindow, pred: &HostPrediction, label: &str) -> Result<(), String> {
    let text = register_font();
    // Extent: every point drawn, with a margin.
    let mut xs: Vec<f32> = Vec::new();
    let mut ys: Vec<f32> = Vec::new();
    for ag in &w.agents {
        for o in &ag.obs {
            xs.push(o[0]);
            ys.push(o[1]);
        }
        for f in &ag.future {
            xs.push(f[0]);
            ys.push(f[1]);
        }
    }
    for k in 0..pred.k {
        for ai in 0..w.agents.len() {
            for t in 0..pred.pred_len {
                let p = pred.at(k, 0, ai, t);
                xs.push(p[0]);
                ys.push(p[1]);
            }
        }
    }
    let (mut x0, mut x1) = (
        xs.iter().cloned().fold(f32::INFINITY, f32::min),
        xs.iter().cloned().fold(f32::NEG_INFINITY, f32::max),
    );
    let (mut y0, mut y1) = (
        ys.iter().cloned().fold(f32::INFINITY, f32::min),
        ys.iter().cloned().fold(f32::NEG_INFINITY, f32::max),
    );
    // Equal scale on both axes.
    let span = ((x1 - x0).max(y1 - y0) * 0.5 + 5.0).max(10.0);
    let (cx, cy) = ((x0 + x1) * 0.5, (y0 + y1) * 0.5);
    (x0, x1, y0, y1) = (cx - span, cx + span, cy - span, cy + span);

    let root = BitMapBackend::new(&a.out, (a.width, a.height)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let ph = *w.phases.last().unwrap_or(&0);
    let caption = format!(
        "frame {} | phase {} ({}) | {} agents | {} | K = {}",
        w.frame,
        ph,
        phase::name(ph),
        w.agents.len(),
        label,
        pred.k
    );
    let mut builder = ChartBuilder::on(&root);
    builder.margin(20);
    if text {
        builder
            .caption(caption, ("sans-serif", 18))
            .x_label_area_size(30)
            .y_label_area_size(40);
    }
    let mut chart = builder
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| e.to_string())?;
    if text {
        chart
            .configure_mesh()
            .x_desc("x (m, east)")
            .y_desc("y (m, north)")
            .light_line_style(WHITE)
            .draw()
            .map_err(|e| e.to_string())?;
    }
    if a.stop_bars {
        let layout = kigan_common::synth::Intersection::tianjin();
        for bar in layout.stop_bars() {
            let red_for_it = match ph {
                phase::NS_GREEN | phase::NS_YELLOW => !bar.approach.is_north_south(),
                phase::EW_GREEN | phase::EW_YELLOW => bar.approach.is_north_south(),
                phase::ALL_RED => true,
                _ => false,
            };
            let colour = if red_for_it {
                RGBColor(200, 0, 0)
            } else {
                RGBColor(0, 150, 0)
            };
            chart
                .draw_series(LineSeries::new(
                    vec![
                        (bar.a.x as f32, bar.a.y as f32),
                        (bar.b.x as f32, bar.b.y as f32),
                    ],
                    colour.stroke_width(4),
                ))
                .map_err(|e| e.to_string())?;
        }
    }
    let greens = [
        RGBColor(0, 120, 0),
        RGBColor(60, 170, 60),
        RGBColor(120, 200, 120),
    ];
    for (ai, ag) in w.agents.iter().enumerate() {
        for k in 0..pred.k {
            let mut pts = vec![(ag.last_pos()[0], ag.last_pos()[1])];
            pts.extend((0..pred.pred_len).map(|t| {
                let p = pred.at(k, 0, ai, t);
                (p[0], p[1])
            }));
            chart
                .draw_series(LineSeries::new(
                    pts,
                    greens[k % greens.len()].mix(0.6).stroke_width(1),
                ))
                .map_err(|e| e.to_string())?;
        }
        let obs: Vec<(f32, f32)> = ag.obs.iter().map(|o| (o[0], o[1])).collect();
        chart
            .draw_series(LineSeries::new(obs, RGBColor(120, 0, 0).stroke_width(3)))
            .map_err(|e| e.to_string())?;
        let mut fut = vec![(ag.last_pos()[0], ag.last_pos()[1])];
        fut.extend(ag.future.iter().map(|f| (f[0], f[1])));
        chart
            .draw_series(LineSeries::new(fut, RGBColor(240, 90, 90).stroke_width(2)))
            .map_err(|e| e.to_string())?;
        chart
            .draw_series(std::iter::once(Circle::new(
                (ag.last_pos()[0], ag.last_pos()[1]),
                3,
                RGBColor(120, 0, 0).filled(),
            )))
            .map_err(|e| e.to_string())?;
    }
    root.present().map_err(|e| e.to_string())?;
    Ok(())
}

/// True if `p` is a PNG file (signature check).
pub fn is_png(p: &Path) -> bool {
    std::fs::read(p)
        .map(|b| b.starts_with(b"\x89PNG\r\n\x1a\n"))
        .unwrap_or(false)
}
