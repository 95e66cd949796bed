//! `kigan plot`: a picture of one scene in the style of KI-GAN's Fig. 1 — observed
//! tracks and true futures in reds, the model's K sampled futures in greens, the stop
//! bars of the intersection and the phase code — so a person can see what the model
//! does at the light.

use std::path::{Path, PathBuf};

use burn::backend::NdArray;
use plotters::prelude::*;

use kigan_data::dataset::Dataset;
use kigan_data::signal::phase;
use kigan_data::window::SceneWindow;
use kigan_model::eval::{dataset_windows, window_to_scene};
use kigan_model::{
    ConstantVelocity, HostBatch, HostPrediction, KiGanPredictor, Predictor, load_model,
};

/// Why a plot could not be made.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("kigan plot: {0}")]
    Data(#[from] kigan_data::dataset::DatasetError),
    #[error("kigan plot: {0}")]
    Window(#[from] kigan_data::window::WindowError),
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
    #[error("kigan plot: drawing {out}: {source}")]
    Draw {
        out: PathBuf,
        #[source]
        source: DrawError,
    },
}

/// What drawing into the PNG can fail with (plotters' error of its bitmap backend).
pub type DrawError = DrawingAreaErrorKind<<BitMapBackend<'static> as DrawingBackend>::ErrorType>;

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
    draw(a, &w, &pred, &label).map_err(|source| PlotError::Draw {
        out: a.out.clone(),
        source,
    })?;
    Ok(w.frame)
}

fn draw(
    a: &PlotArgs,
    w: &SceneWindow,
    pred: &HostPrediction,
    label: &str,
) -> Result<(), DrawError> {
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
    root.fill(&WHITE)?;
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
    let mut chart = builder.build_cartesian_2d(x0..x1, y0..y1)?;
    if text {
        chart
            .configure_mesh()
            .x_desc("x (m, east)")
            .y_desc("y (m, north)")
            .light_line_style(WHITE)
            .draw()?;
    }
    if a.stop_bars {
        let layout = kigan_synth::Intersection::tianjin();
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
            chart.draw_series(LineSeries::new(
                vec![
                    (bar.a.x as f32, bar.a.y as f32),
                    (bar.b.x as f32, bar.b.y as f32),
                ],
                colour.stroke_width(4),
            ))?;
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
            chart.draw_series(LineSeries::new(
                pts,
                greens[k % greens.len()].mix(0.6).stroke_width(1),
            ))?;
        }
        let obs: Vec<(f32, f32)> = ag.obs.iter().map(|o| (o[0], o[1])).collect();
        chart.draw_series(LineSeries::new(obs, RGBColor(120, 0, 0).stroke_width(3)))?;
        let mut fut = vec![(ag.last_pos()[0], ag.last_pos()[1])];
        fut.extend(ag.future.iter().map(|f| (f[0], f[1])));
        chart.draw_series(LineSeries::new(fut, RGBColor(240, 90, 90).stroke_width(2)))?;
        chart.draw_series(std::iter::once(Circle::new(
            (ag.last_pos()[0], ag.last_pos()[1]),
            3,
            RGBColor(120, 0, 0).filled(),
        )))?;
    }
    root.present()?;
    Ok(())
}

/// True if `p` is a PNG file (signature check).
pub fn is_png(p: &Path) -> bool {
    std::fs::read(p)
        .map(|b| b.starts_with(b"\x89PNG\r\n\x1a\n"))
        .unwrap_or(false)
}

/// The x axis of the loss plot.
const X_DESC: &str = "training minutes (a fine-tuned run after the rounds it started from)";

/// Loss curves of one or more training runs (`kigan plot --losses DIR…`): for each
/// run's `losses.jsonl`, against training minutes, (top) the training variety loss and
/// the validation minADE, (middle) the discriminator loss with the chance level 2·ln 2,
/// (bottom) the discriminator's accuracy on real and on generated trajectories. A run
/// fine-tuned from another checkpoint (`--init-from`) is drawn after the rounds in its
/// checkpoints' history.
/// Returns the number of epochs drawn.
pub fn plot_losses(
    runs: &[PathBuf],
    out: &Path,
    width: u32,
    height: u32,
) -> Result<usize, PlotError> {
    let draw_err = |source: DrawError| PlotError::Draw {
        out: out.to_path_buf(),
        source,
    };
    let mut series = Vec::new();
    for r in runs {
        let file = if r.is_dir() {
            r.join(kigan_model::store::LOSSES_FILE)
        } else {
            r.clone()
        };
        let logs = kigan_model::store::read_losses(&file).map_err(|e| PlotError::Model {
            path: file.clone(),
            message: e.to_string(),
        })?;
        if logs.is_empty() {
            return Err(PlotError::Model {
                path: file,
                message: "no epoch lines".into(),
            });
        }
        let name = r
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_else(|| r.display().to_string());
        // A run fine-tuned from another checkpoint starts where its lineage left off.
        let offset_s = prior_train_s(&file);
        let logs: Vec<_> = logs
            .into_iter()
            .map(|mut e| {
                e.train_s += offset_s;
                e
            })
            .collect();
        series.push((name, logs));
    }
    let fonts = register_font();
    let root = BitMapBackend::new(out, (width, height)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let panels = root.split_evenly((3, 1));
    let t_max = series
        .iter()
        .flat_map(|(_, l)| l.iter().map(|e| e.train_s / 60.0))
        .fold(1e-3, f64::max);
    let chance_loss = 2.0 * std::f64::consts::LN_2;
    let panel_specs: [Panel; 3] = [
        Panel {
            title: "variety loss (train) · minADE m per agent, per scene (validation, dashed)",
            picks: vec![
                ("variety", |e| Some(e.mean.variety)),
                ("val minADE", |e| e.val_ade),
                ("val minADE/scene", |e| e.val_scene_ade),
            ],
            log_y: true,
            fixed: None,
            chance: None,
        },
        Panel {
            title: "discriminator loss (chance 2 ln 2 = 1.386)",
            picks: vec![("D loss", |e| Some(e.mean.d))],
            log_y: false,
            fixed: None,
            chance: Some(chance_loss),
        },
        Panel {
            title: "discriminator accuracy: real (solid), generated (dashed)",
            picks: vec![
                ("acc real", |e| Some(e.mean.d_acc_real)),
                ("acc fake", |e| Some(e.mean.d_acc_fake)),
            ],
            log_y: false,
            fixed: Some((0.0, 1.0)),
            chance: Some(0.5),
        },
    ];
    let mut epochs = 0;
    for (area, panel) in panels.iter().zip(panel_specs) {
        let Panel {
            title,
            picks,
            log_y,
            fixed,
            chance,
        } = panel;
        let values: Vec<f64> = series
            .iter()
            .flat_map(|(_, l)| {
                l.iter()
                    .flat_map(|e| picks.iter().filter_map(move |(_, p)| p(e)))
            })
            .filter(|v| v.is_finite())
            .collect();
        let (lo, hi) = values
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
                (a.min(v), b.max(v))
            });
        let (lo, hi) = if lo.is_finite() { (lo, hi) } else { (0.0, 1.0) };
        let mut builder = ChartBuilder::on(area);
        builder
            .margin(12)
            .x_label_area_size(30)
            .y_label_area_size(50);
        if fonts {
            builder.caption(title, ("sans-serif", 16));
        }
        let x = 0.0..t_max;
        if log_y {
            let mut chart = builder
                .build_cartesian_2d(x, (lo.max(1e-4) * 0.8..hi * 1.2).log_scale())
                .map_err(draw_err)?;
            chart
                .configure_mesh()
                .x_desc(X_DESC)
                .y_label_formatter(&|v| tick_label(*v))
                .draw()
                .map_err(draw_err)?;
            draw_runs(&mut chart, &series, &picks, log_y, fonts, out)?;
            if fonts {
                chart
                    .configure_series_labels()
                    .background_style(WHITE.mix(0.8))
                    .border_style(BLACK)
                    .draw()
                    .map_err(draw_err)?;
            }
        } else {
            // The chance line stays in view.
            let (lo, hi) = fixed.unwrap_or_else(|| match chance {
                Some(c) => (lo.min(c) * 0.95, hi.max(c) * 1.05),
                None => (lo * 0.95, hi * 1.05),
            });
            let mut chart = builder.build_cartesian_2d(x, lo..hi).map_err(draw_err)?;
            chart
                .configure_mesh()
                .x_desc(X_DESC)
                .y_label_formatter(&|v| tick_label(*v))
                .draw()
                .map_err(draw_err)?;
            if let Some(c) = chance {
                chart
                    .draw_series(DashedLineSeries::new(
                        vec![(0.0, c), (t_max, c)],
                        4,
                        4,
                        ShapeStyle::from(BLACK.mix(0.5)),
                    ))
                    .map_err(draw_err)?;
            }
            draw_runs(&mut chart, &series, &picks, log_y, fonts, out)?;
        }
    }
    for (_, l) in &series {
        epochs += l.len();
    }
    root.present().map_err(draw_err)?;
    Ok(epochs)
}

/// The seconds of training behind the run whose `losses.jsonl` is `losses`: the
/// earlier rounds recorded in its checkpoints' history (0 for a run from scratch, or
/// when the folder has no readable checkpoint).
fn prior_train_s(losses: &Path) -> f64 {
    let Some(root) = losses.parent() else {
        return 0.0;
    };
    let pointers = [kigan_model::store::LATEST, kigan_model::store::BEST];
    match kigan_model::store::resolve(root, &pointers) {
        Ok(Some((_, dir))) => kigan_model::store::CheckpointDir::meta(&dir)
            .map(|m| m.prior_train_s())
            .unwrap_or(0.0),
        _ => 0.0,
    }
}

/// A tick label with three significant digits and no float noise (`0.3`, not
/// `0.30000000000000004`).
fn tick_label(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let digits = (2 - v.abs().log10().floor() as i32).clamp(0, 6) as usize;
    let s = format!("{v:.digits$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

/// Picks one value of an epoch line for a loss curve.
type Pick = fn(&kigan_model::store::EpochLog) -> Option<f64>;

/// One panel of the loss plot.
struct Panel {
    title: &'static str,
    /// The named values drawn (the first solid, the others dashed).
    picks: Vec<(&'static str, Pick)>,
    /// Logarithmic y axis.
    log_y: bool,
    /// A fixed y range instead of the data's.
    fixed: Option<(f64, f64)>,
    /// A dashed horizontal line at chance level.
    chance: Option<f64>,
}

/// One line per run and value (the first solid, the others dashed).
fn draw_runs<'a, Y>(
    chart: &mut ChartContext<
        'a,
        BitMapBackend<'a>,
        Cartesian2d<plotters::coord::types::RangedCoordf64, Y>,
    >,
    series: &[(String, Vec<kigan_model::store::EpochLog>)],
    picks: &[(&str, Pick)],
    log_y: bool,
    fonts: bool,
    out: &Path,
) -> Result<(), PlotError>
where
    Y: Ranged<ValueType = f64>,
{
    let draw_err = |source: DrawError| PlotError::Draw {
        out: out.to_path_buf(),
        source,
    };
    for (i, (name, logs)) in series.iter().enumerate() {
        let c = Palette99::pick(i).to_rgba();
        for (j, (what, pick)) in picks.iter().enumerate() {
            let pts: Vec<(f64, f64)> = logs
                .iter()
                .filter_map(|e| pick(e).map(|v| (e.train_s / 60.0, v)))
                .filter(|(_, v)| v.is_finite() && (!log_y || *v > 0.0))
                .collect();
            let style = ShapeStyle::from(c).stroke_width(2);
            let s = if j == 0 {
                chart.draw_series(LineSeries::new(pts, style))
            } else {
                chart.draw_series(DashedLineSeries::new(pts, 6, 4, style))
            }
            .map_err(draw_err)?;
            if fonts && j == 0 {
                s.label(format!("{name} ({what})"))
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], c));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::tick_label;

    #[test]
    fn tick_labels_have_three_significant_digits_and_no_float_noise() {
        assert_eq!(tick_label(0.30000000000000004), "0.3");
        assert_eq!(tick_label(0.0412345), "0.0412");
        assert_eq!(tick_label(1.386), "1.39");
        assert_eq!(tick_label(25.0), "25");
        assert_eq!(tick_label(1234.0), "1234");
        assert_eq!(tick_label(0.0), "0");
    }
}

/// One panel of [`plot_time_series`]: named series of (minutes, value) points.
#[derive(Debug, Clone)]
pub struct SeriesPanel {
    pub title: String,
    pub series: Vec<(String, Vec<(f64, f64)>)>,
}

/// Panels of time series stacked in one PNG (a soak run's memory, open files and
/// shared-memory entries per process against minutes), each from zero to its largest
/// value; a series is drawn in its own colour and named in the legend.
pub fn plot_time_series(
    panels: &[SeriesPanel],
    out: &Path,
    width: u32,
    height: u32,
) -> Result<(), PlotError> {
    let draw_err = |source: DrawError| PlotError::Draw {
        out: out.to_path_buf(),
        source,
    };
    let fonts = register_font();
    let root = BitMapBackend::new(out, (width, height)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let areas = root.split_evenly((panels.len().max(1), 1));
    for (area, panel) in areas.iter().zip(panels) {
        let pts = || panel.series.iter().flat_map(|(_, p)| p.iter());
        let t_max = pts().map(|p| p.0).fold(1e-3, f64::max);
        let y_max = pts()
            .map(|p| p.1)
            .filter(|v| v.is_finite())
            .fold(1e-3, f64::max);
        let mut builder = ChartBuilder::on(area);
        builder
            .margin(12)
            .x_label_area_size(30)
            .y_label_area_size(60);
        if fonts {
            builder.caption(&panel.title, ("sans-serif", 16));
        }
        let mut chart = builder
            .build_cartesian_2d(0.0..t_max, 0.0..y_max * 1.1)
            .map_err(draw_err)?;
        chart
            .configure_mesh()
            .x_desc("minutes")
            .y_label_formatter(&|v| tick_label(*v))
            .draw()
            .map_err(draw_err)?;
        for (i, (name, points)) in panel.series.iter().enumerate() {
            let colour = Palette99::pick(i).to_rgba();
            let s = chart
                .draw_series(LineSeries::new(
                    points.iter().copied(),
                    colour.stroke_width(2),
                ))
                .map_err(draw_err)?;
            if fonts {
                s.label(name.as_str()).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 16, y)], colour.stroke_width(2))
                });
            }
        }
        if fonts {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()
                .map_err(draw_err)?;
        }
    }
    root.present().map_err(draw_err)?;
    Ok(())
}
