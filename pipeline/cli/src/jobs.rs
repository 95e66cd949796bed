//! Offline jobs of the `kigan` command: evaluation (and, as they land, the generator
//! and the plot). Kept apart from the pipeline stages' argument structs.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::bail;
use clap::Args;

use kigan_data::DatasetKind;
use kigan_model::SceneTransform;
use kigan_model::eval::EvalReport;
use kigan_pipeline::evaluate::{
    EvalData, EvalOptions, Protocol, Subject, checkpoint_geometry, run_eval, variant_subjects,
    variants_markdown,
};
use kigan_pipeline::stdout;

/// `kigan eval`.
#[derive(Args, Debug)]
pub struct EvalArgs {
    /// A checkpoint folder or checkpoint directory (its `best`, else `latest`); repeat
    /// to compare variants (Table 3 ablations, Table 4 poolings).
    #[arg(long = "checkpoint")]
    pub checkpoints: Vec<PathBuf>,
    /// Baselines to score: cv, ca (repeatable).
    #[arg(long = "baseline", value_parser = ["cv", "ca"])]
    pub baselines: Vec<String>,
    /// Recordings: SinD folders or ETH/UCY files/folders (windows are pooled).
    #[arg(long = "data", num_args = 1..)]
    pub data: Vec<PathBuf>,
    /// ETH/UCY leave-one-out scene to evaluate on (its held-out files).
    #[arg(long)]
    pub eth_scene: Option<String>,
    /// ETH/UCY root (default $KIGAN_DATA/eth_ucy).
    #[arg(long)]
    pub eth_root: Option<PathBuf>,
    #[arg(long, default_value_t = 20)]
    pub k: usize,
    /// Observed frames (default: the checkpoints' when they agree, else 12 SinD, 8
    /// ETH/UCY).
    #[arg(long)]
    pub obs: Option<usize>,
    /// Predicted frames (default: the checkpoints' when they agree, else 12).
    #[arg(long)]
    pub pred: Option<usize>,
    /// Window stride: 1 = every frame at which an agent has obs + pred frames.
    #[arg(long, default_value_t = 1)]
    pub stride: u32,
    /// Scenes per forward pass.
    #[arg(long, default_value_t = 64)]
    pub batch: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// JSON on stdout (one object per subject; a single object for one subject).
    #[arg(long)]
    pub json: bool,
    /// Also print the per-class, per-phase and per-manoeuvre breakdown.
    #[arg(long)]
    pub breakdown: bool,
    /// Scene composition: `standard` (agents present over obs + pred, as in the
    /// literature) or `live` (every agent observed at the anchor, as `kigan run`
    /// serves them; only agents with a complete future are scored).
    #[arg(long, value_enum, default_value_t = Protocol::Standard)]
    pub protocol: Protocol,
    /// Where checkpoints run: cpu (ndarray) or cuda (a build with --features cuda).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Matrix products on the GPU: exact (f32-accurate) or native (Burn's TF32
    /// tensor-core kernels; faster, ~1e-3 relative off the CPU's forecasts).
    #[arg(long, default_value = "exact")]
    pub gpu_matmul: kigan_model::MatmulPrecision,
    /// Paper Table 3: every checkpoint folder under ROOT is one ablation variant (e.g.
    /// full/, no-traffic/, no-motion/, no-physical/); printed with the change against
    /// `full` (or the first variant).
    #[arg(long, value_name = "ROOT", conflicts_with = "pooling")]
    pub ablation: Option<PathBuf>,
    /// Paper Table 4: every checkpoint folder under ROOT is one pooling variant (e.g.
    /// vap/, sgan/, slstm/, none/); printed with the change against `vap`.
    #[arg(long, value_name = "ROOT")]
    pub pooling: Option<PathBuf>,
    /// Turn every scene by this many degrees (counter-clockwise, about its agents' mean
    /// last observed position) before it is forecast and scored: a probe of how a
    /// model fares where the roads run another way. CV and CA score the same.
    #[arg(
        long,
        value_name = "DEG",
        default_value_t = 0.0,
        allow_negative_numbers = true
    )]
    pub rotate: f32,
    /// Zoom every scene about the same centre by this factor (positions, velocities,
    /// accelerations and the truth; agent sizes kept): road users faster or slower than
    /// the training data's. CV's and CA's errors scale by it.
    #[arg(long, value_name = "FACTOR", default_value_t = 1.0)]
    pub zoom: f32,
    /// Checkpoints pool over each agent's N nearest agents (itself included) instead
    /// of the whole scene: pooling cost N·A instead of A² per scene (VAP-Net models).
    #[arg(long, value_name = "N")]
    pub neighbours: Option<usize>,
    /// Checkpoints sample their noise with this standard deviation instead of their
    /// configuration's `noise_scale` (1 as trained; below 1 the K samples gather near
    /// the model's mode).
    #[arg(long, value_name = "STD")]
    pub noise_scale: Option<f64>,
    /// Checkpoints make (true) or do not make (false) the last of their K samples
    /// constant velocity, instead of their configuration's `cv_sample`.
    #[arg(long, value_name = "BOOL")]
    pub cv_sample: Option<bool>,
}

pub fn eval(a: EvalArgs) -> anyhow::Result<ExitCode> {
    let data = match &a.eth_scene {
        Some(scene) => {
            let root = match &a.eth_root {
                Some(r) => r.clone(),
                None => match kigan_data::dataset::data_root() {
                    Some(d) => d.join("eth_ucy"),
                    None => bail!("kigan eval: --eth-scene needs --eth-root or KIGAN_DATA"),
                },
            };
            EvalData::EthScene {
                root,
                scene: scene.clone(),
            }
        }
        None if a.data.is_empty() => bail!("kigan eval: give --data PATH… or --eth-scene SCENE"),
        None => EvalData::Paths(a.data.clone()),
    };
    let mut subjects: Vec<Subject> = a.baselines.iter().cloned().map(Subject::Baseline).collect();
    let mut names: Vec<String> = a.baselines.iter().map(|b| b.to_uppercase()).collect();
    subjects.extend(a.checkpoints.iter().cloned().map(Subject::Checkpoint));
    names.extend(a.checkpoints.iter().map(|p| p.display().to_string()));
    let table = match (&a.ablation, &a.pooling) {
        (Some(root), _) => Some(("Table 3: encoder ablations", root, "full")),
        (None, Some(root)) => Some(("Table 4: interaction modules", root, "vap")),
        (None, None) => None,
    };
    if let Some((_, root, _)) = table {
        for (name, subject) in variant_subjects(root)? {
            names.push(name);
            subjects.push(subject);
        }
    }
    if subjects.is_empty() {
        bail!("kigan eval: give --checkpoint DIR and/or --baseline cv|ca");
    }
    // Window lengths: the checkpoints' when they agree, else the data's own (ETH/UCY
    // 8/12 when every path is ETH/UCY).
    let eth = a.eth_scene.is_some()
        || (!a.data.is_empty()
            && a.data
                .iter()
                .all(|p| DatasetKind::of_path(p) == DatasetKind::EthUcy));
    let (obs_d, pred_d) = checkpoint_geometry(&subjects).unwrap_or_else(|| {
        if eth {
            DatasetKind::EthUcy
        } else {
            DatasetKind::Sind
        }
        .default_obs_pred()
    });
    let reports = run_eval(
        &subjects,
        &data,
        &EvalOptions {
            obs: a.obs.unwrap_or(obs_d),
            pred: a.pred.unwrap_or(pred_d),
            stride: a.stride,
            k: a.k,
            batch: a.batch,
            seed: a.seed,
            protocol: a.protocol,
            transform: (a.rotate != 0.0 || a.zoom != 1.0).then(|| SceneTransform {
                angle: a.rotate.to_radians(),
                scale: a.zoom,
            }),
            cuda: match a.device.as_str() {
                "cpu" => false,
                "cuda" => true,
                d => bail!("kigan eval: --device {d}: cpu or cuda"),
            },
            gpu_matmul: a.gpu_matmul,
            serve: kigan_model::ServeOverrides {
                neighbours: a.neighbours,
                noise_scale: a.noise_scale,
                cv_sample: a.cv_sample,
            },
        },
    )?;
    if a.json {
        if reports.len() == 1 {
            stdout::println(&serde_json::to_string_pretty(&reports[0])?)?;
        } else {
            stdout::println(&serde_json::to_string_pretty(&reports)?)?;
        }
    } else if let Some((title, _, reference)) = table {
        stdout::print(&variants_markdown(title, &names, &reports, reference))?;
    } else {
        stdout::print(&EvalReport::markdown_table(&reports))?;
        if a.breakdown {
            for r in &reports {
                stdout::print(&format!("\n{}", r.breakdown_markdown()))?;
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// `kigan synth`.
#[derive(Args, Debug)]
pub struct SynthArgs {
    /// Output folder (created); the recording's files are written into it.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Recording length in minutes.
    #[arg(long, default_value_t = 20.0)]
    pub minutes: f64,
    /// Multiple of SinD Tianjin's arrival rate.
    #[arg(long, default_value_t = 1.0)]
    pub density: f64,
    /// A SinD light timeline to follow (e.g. tianjin_8_2_1/TrafficLight_8_2_1.csv).
    #[arg(long)]
    pub lights: Option<PathBuf>,
    /// A Veh_tracks_meta.csv to fit class mix, sizes, turn shares and rates to.
    #[arg(long)]
    pub meta: Option<PathBuf>,
    /// Share of straight/left vehicles that run the red light.
    #[arg(long)]
    pub red_runners: Option<f64>,
    /// Share of straight/left vehicles that run the yellow light.
    #[arg(long)]
    pub yellow_runners: Option<f64>,
    /// Forbid right turns on red.
    #[arg(long)]
    pub no_right_on_red: bool,
    /// Recording name (the light file is TrafficLight_<name>.csv).
    #[arg(long, default_value = "synth")]
    pub name: String,
    /// Realism profile: `off` (idealised drivers and exact positions, the shipped
    /// data) or `drone` (driver spread, reaction delays, gap acceptance, lane wander,
    /// speed noise, smoothed tracking noise).
    #[arg(long, default_value = "off", value_name = "off|drone")]
    pub realism: kigan_synth::Realism,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn synth(a: SynthArgs) -> anyhow::Result<ExitCode> {
    use kigan_synth::{SynthConfig, generate};
    let mut cfg = SynthConfig {
        seed: a.seed,
        minutes: a.minutes,
        density: a.density,
        lights: a.lights.clone(),
        meta: a.meta.clone(),
        right_on_red: !a.no_right_on_red,
        name: a.name.clone(),
        realism: a.realism.clone(),
        ..SynthConfig::default()
    };
    if let Some(r) = a.red_runners {
        cfg.red_runner_share = r;
    }
    if let Some(y) = a.yellow_runners {
        cfg.yellow_runner_share = y;
    }
    let t = std::time::Instant::now();
    let s = generate(&cfg, &a.out).map_err(|e| anyhow::anyhow!("kigan synth: {e}"))?;
    let secs = t.elapsed().as_secs_f64();
    if a.json {
        let v = serde_json::json!({
            "out": s.out_dir,
            "frames": s.frames,
            "duration_s": s.duration_s,
            "vehicle_tracks": s.vehicle_tracks,
            "pedestrian_tracks": s.pedestrian_tracks,
            "vehicle_rows": s.vehicle_rows,
            "pedestrian_rows": s.pedestrian_rows,
            "tracks_per_class": s.tracks_per_class.iter().map(|(c, n)| (c.to_string(), *n)).collect::<std::collections::BTreeMap<_, _>>(),
            "red_runners": s.red_runners,
            "yellow_runners": s.yellow_runners,
            "generate_s": secs,
        });
        stdout::println(&serde_json::to_string_pretty(&v)?)?;
    } else {
        eprintln!(
            "kigan synth: {} — {:.0} s, {} vehicles ({} rows), {} pedestrians ({} rows), {} red / {} yellow runners, in {:.2} s",
            s.out_dir.display(),
            s.duration_s,
            s.vehicle_tracks,
            s.vehicle_rows,
            s.pedestrian_tracks,
            s.pedestrian_rows,
            s.red_runners,
            s.yellow_runners,
            secs
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// `kigan plot`.
#[derive(Args, Debug)]
pub struct PlotArgs {
    /// Checkpoint folder or directory; without it the constant-velocity baseline is drawn.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// The recording (for a scene plot).
    #[arg(long, required_unless_present = "losses")]
    pub data: Option<PathBuf>,
    /// Draw the loss curves of these training runs (checkpoint directories or
    /// `losses.jsonl` files) instead of a scene.
    #[arg(long, num_args = 1.., conflicts_with_all = ["data", "checkpoint"])]
    pub losses: Vec<PathBuf>,
    /// Anchor frame: the first window at or after it is drawn.
    #[arg(long, default_value_t = 0)]
    pub frame: u32,
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 20)]
    pub k: usize,
    #[arg(long, default_value_t = 12)]
    pub obs: usize,
    #[arg(long, default_value_t = 12)]
    pub pred: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Do not draw the generator's stop bars (for recordings of other sites).
    #[arg(long)]
    pub no_stop_bars: bool,
    #[arg(long, default_value_t = 1000)]
    pub width: u32,
    #[arg(long, default_value_t = 1000)]
    pub height: u32,
}

pub fn plot(a: PlotArgs) -> anyhow::Result<ExitCode> {
    if !a.losses.is_empty() {
        let n = kigan_pipeline::plot::plot_losses(&a.losses, &a.out, a.width, a.height)?;
        eprintln!("kigan plot: {n} epoch lines → {}", a.out.display());
        return Ok(ExitCode::SUCCESS);
    }
    let Some(data) = a.data else {
        anyhow::bail!("kigan plot: --data is needed for a scene plot");
    };
    let args = kigan_pipeline::plot::PlotArgs {
        checkpoint: a.checkpoint,
        data,
        frame: a.frame,
        out: a.out.clone(),
        k: a.k,
        obs: a.obs,
        pred: a.pred,
        seed: a.seed,
        stop_bars: !a.no_stop_bars,
        width: a.width,
        height: a.height,
    };
    let f = kigan_pipeline::plot::plot(&args)?;
    eprintln!("kigan plot: window at frame {f} → {}", a.out.display());
    Ok(ExitCode::SUCCESS)
}
