//! The pipeline subcommands (`replay`, `assemble`, `infer`, `metrics`, `run`, `clean`):
//! argument parsing and exit codes only; the work is done by the library stage types.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;

use kigan_pipeline::assemble::{Assemble, AssembleConfig};
use kigan_pipeline::infer::{ConstantVelocity, Infer, InferConfig};
use kigan_pipeline::ipc::{self, Delivery};
use kigan_pipeline::launcher::{Launcher, RunConfig, RunStatus, TrainSpec};
use kigan_pipeline::metrics::{Metrics, MetricsConfig};
use kigan_pipeline::replay::{Replay, ReplayConfig, Speed};

/// Options every stage shares.
#[derive(Args, Debug, Clone)]
pub struct Common {
    /// Service prefix of the run (default: $KIGAN_PREFIX, else kigan/<pid>).
    #[arg(long)]
    prefix: Option<String>,
}

impl Common {
    fn prefix(&self) -> String {
        self.prefix.clone().unwrap_or_else(ipc::default_prefix)
    }
}

#[derive(Args, Debug)]
pub struct ReplayArgs {
    /// A SinD recording folder or an ETH/UCY file/folder.
    #[arg(long)]
    data: PathBuf,
    /// N× real time (1 = real time) or "max".
    #[arg(long, default_value = "1")]
    speed: Speed,
    /// Replay again and again (each pass gets the next recording id).
    #[arg(long = "loop")]
    looped: bool,
    /// Block on full subscriber buffers instead of dropping frames.
    #[arg(long)]
    lossless: bool,
    #[command(flatten)]
    common: Common,
}

#[derive(Args, Debug)]
pub struct AssembleArgs {
    /// Observed frames per window.
    #[arg(long, default_value_t = 12)]
    obs: usize,
    /// Emit windows at anchors divisible by this.
    #[arg(long, default_value_t = 1)]
    stride: u32,
    /// Block on full subscriber buffers instead of dropping windows.
    #[arg(long)]
    lossless: bool,
    #[command(flatten)]
    common: Common,
}

#[derive(Args, Debug)]
pub struct InferArgs {
    /// Samples per agent.
    #[arg(long, default_value_t = 20)]
    k: usize,
    /// Predicted frames.
    #[arg(long, default_value_t = 12)]
    pred: usize,
    /// Most windows per batch.
    #[arg(long, default_value_t = 16)]
    max_batch: usize,
    /// Where the model runs: cpu (ndarray) or cuda (a build with --features cuda).
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Seconds per data frame (default: SinD's 0.1001 s).
    #[arg(long, default_value_t = kigan_common::dataset::SIND_DT_S)]
    dt_s: f64,
    /// Block on full subscriber buffers instead of dropping predictions.
    #[arg(long)]
    lossless: bool,
    /// Live delivery: forecast every window received, also those a newer window of the
    /// same recording has overtaken (default: a stage that falls behind forecasts the
    /// newest frame only and counts the others as superseded).
    #[arg(long)]
    serve_stale: bool,
    /// A checkpoint folder (its `latest` is served and newer ones are hot-reloaded as
    /// the trainer writes them) or one checkpoint. Without: the constant-velocity
    /// baseline (model version 0).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Observed frames of the windows (must match the checkpoint's).
    #[arg(long, default_value_t = 12)]
    obs: usize,
    /// Noise seed of the model's samples.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Seconds between rescans of the checkpoint folder (announcements wake it at once).
    #[arg(long, default_value_t = 2.0)]
    rescan_s: f64,
    /// Matrix products on the GPU: exact (f32-accurate) or native (Burn's TF32
    /// tensor-core kernels; faster, ~1e-3 relative off the CPU's forecasts).
    #[arg(long, default_value = "exact")]
    gpu_matmul: kigan_common::model::MatmulPrecision,
    #[command(flatten)]
    common: Common,
}

#[derive(Args, Debug)]
pub struct MetricsArgs {
    /// Write the final report here (JSON) instead of printing it.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Ground-truth frames kept for the join.
    #[arg(long, default_value_t = 4096)]
    frame_buffer: usize,
    /// Seconds between rolling accuracy lines on stderr (0 = none).
    #[arg(long, default_value_t = 5.0)]
    rolling_s: f64,
    #[command(flatten)]
    common: Common,
}

#[derive(Args, Debug)]
pub struct RunArgs {
    /// A SinD recording folder or an ETH/UCY file/folder. Without: a generated
    /// SinD-format recording (made once into the cache), and unless --checkpoint is
    /// given the trainer runs too (the main job).
    #[arg(long)]
    data: Option<PathBuf>,
    /// Serve this checkpoint folder (hot-reloading newer checkpoints) or checkpoint.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Also run kigan-train, writing into --checkpoint (default: <cache>/main/checkpoints,
    /// emptied first) and announcing each checkpoint to the infer stage.
    #[arg(long)]
    train: bool,
    /// Training recordings for --train (default: a generated recording of another seed
    /// than the one served).
    #[arg(long, num_args = 1..)]
    train_data: Vec<PathBuf>,
    /// Extra kigan-train arguments (default for the main job: a small model that
    /// checkpoints every 25 steps).
    #[arg(long, allow_hyphen_values = true)]
    train_args: Option<String>,
    /// Minutes of the generated recording that is served when --data is not given.
    #[arg(long, default_value_t = 5.0)]
    minutes: f64,
    /// Cache folder for generated data and the main job's checkpoints (default:
    /// $KIGAN_CACHE, else ./cache).
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Where the model runs (infer and trainer): cpu or cuda.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Matrix products on the GPU: exact (f32-accurate) or native (Burn's TF32
    /// tensor-core kernels; faster, ~1e-3 relative off the CPU's forecasts).
    #[arg(long, default_value = "exact")]
    gpu_matmul: kigan_common::model::MatmulPrecision,
    /// Noise seed of the model's samples.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Lossless delivery: backpressure reaches replay, nothing is dropped.
    #[arg(long)]
    lossless: bool,
    /// Live delivery: infer forecasts every window, also those a newer window of the
    /// same recording has overtaken (default: when it falls behind it forecasts the
    /// newest frame only, so latency stays about one forward pass).
    #[arg(long)]
    serve_stale: bool,
    /// N× real time (1 = real time) or "max".
    #[arg(long, default_value = "1")]
    speed: Speed,
    /// Replay the recording again and again (stop with Ctrl-C).
    #[arg(long = "loop")]
    looped: bool,
    /// Also write the final report here (JSON).
    #[arg(long)]
    report: Option<PathBuf>,
    /// Samples per agent.
    #[arg(long, default_value_t = 20)]
    k: usize,
    /// Predicted frames.
    #[arg(long, default_value_t = 12)]
    pred: usize,
    /// Most windows per inference batch.
    #[arg(long, default_value_t = 16)]
    max_batch: usize,
    /// Observed frames (default: 12 for SinD, 8 for ETH/UCY).
    #[arg(long)]
    obs: Option<usize>,
    /// Window stride.
    #[arg(long, default_value_t = 1)]
    stride: u32,
    /// Seconds between metrics' rolling lines (0 = none).
    #[arg(long, default_value_t = 5.0)]
    rolling_s: f64,
    /// Seconds between SIGTERM and SIGKILL when stopping the stages.
    #[arg(long, default_value_t = 5.0)]
    grace_s: f64,
    /// Service prefix (default: $KIGAN_PREFIX, else kigan/<launcher pid>).
    #[arg(long)]
    prefix: Option<String>,
}

/// The main job's trainer settings: a small model that checkpoints often, so that a
/// new user sees versions arrive within a minute on a laptop CPU.
const MAIN_JOB_TRAIN_ARGS: &str =
    "--small --batch 16 --checkpoint-every 25 --epochs 1000 --keep 5 --val-windows 256";

#[derive(Args, Debug)]
pub struct CleanArgs {
    /// Service prefix whose leftovers to list (default: $KIGAN_PREFIX, else kigan/<pid>).
    #[arg(long)]
    prefix: Option<String>,
}

fn code(e: ipc::Ending) -> ExitCode {
    ExitCode::from(e.exit_code())
}

pub fn replay(a: ReplayArgs) -> anyhow::Result<ExitCode> {
    let cfg = ReplayConfig {
        data: a.data,
        speed: a.speed,
        looped: a.looped,
        prefix: a.common.prefix(),
        delivery: Delivery::from_flag(a.lossless),
    };
    let s = Replay::new(cfg)?.run()?;
    Ok(code(s.ending.unwrap_or(ipc::Ending::Complete)))
}

pub fn assemble(a: AssembleArgs) -> anyhow::Result<ExitCode> {
    let cfg = AssembleConfig {
        obs_len: a.obs,
        stride: a.stride,
        prefix: a.common.prefix(),
        delivery: Delivery::from_flag(a.lossless),
    };
    let s = Assemble::new(cfg)?.run()?;
    Ok(code(s.ending.unwrap_or(ipc::Ending::Complete)))
}

pub fn infer(a: InferArgs) -> anyhow::Result<ExitCode> {
    // A long-running inference process: keep freed memory in the heap instead of
    // returning (and re-faulting) it on every forward call.
    kigan_common::model::nn::tune_allocator();
    let cfg = InferConfig {
        k: a.k,
        pred_len: a.pred,
        max_batch: a.max_batch,
        device: a.device,
        dt_s: a.dt_s,
        prefix: a.common.prefix(),
        delivery: Delivery::from_flag(a.lossless),
        checkpoint: a.checkpoint,
        obs_len: a.obs,
        seed: a.seed,
        rescan: std::time::Duration::from_secs_f64(a.rescan_s.max(0.05)),
        matmul: a.gpu_matmul,
        serve_stale: a.serve_stale,
    };
    let cv = ConstantVelocity { dt_s: cfg.dt_s };
    let s = Infer::new(cfg, Box::new(cv))?.run()?;
    Ok(code(s.ending.unwrap_or(ipc::Ending::Complete)))
}

pub fn metrics(a: MetricsArgs) -> anyhow::Result<ExitCode> {
    let cfg = MetricsConfig {
        prefix: a.common.prefix(),
        report: a.report,
        frame_buffer: a.frame_buffer,
        rolling_s: a.rolling_s,
    };
    let (_, ending) = Metrics::new(cfg)?.run()?;
    Ok(code(ending))
}

pub fn run(a: RunArgs) -> anyhow::Result<ExitCode> {
    use kigan_pipeline::cache::{self, Recipe};
    let root = a.cache.clone().unwrap_or_else(cache::cache_root);
    let main_job = a.data.is_none() && a.checkpoint.is_none();
    let data = match a.data {
        Some(d) => d,
        None => {
            let recipe = Recipe {
                seed: 2,
                minutes: a.minutes,
                density: 1.0,
            };
            let (dir, made) =
                cache::recording(&root, recipe).context("kigan run: the default recording")?;
            eprintln!(
                "kigan run: serving the generated recording {}{}",
                dir.display(),
                if made { " (generated now)" } else { "" }
            );
            dir
        }
    };
    let train = a.train || main_job;
    let mut checkpoint = a.checkpoint.clone();
    let train_spec = if train {
        let dir = match &checkpoint {
            Some(d) => d.clone(),
            None => {
                let d = root.join("main").join("checkpoints");
                if d.exists() {
                    std::fs::remove_dir_all(&d)
                        .with_context(|| format!("kigan run: emptying {}", d.display()))?;
                }
                d
            }
        };
        checkpoint = Some(dir.clone());
        let train_data = if a.train_data.is_empty() {
            let recipe = Recipe {
                seed: 1,
                minutes: 10.0,
                density: 1.0,
            };
            let (d, made) = cache::recording(&root, recipe)
                .context("kigan run: the default training recording")?;
            eprintln!(
                "kigan run: training on the generated recording {}{}; checkpoints in {}",
                d.display(),
                if made { " (generated now)" } else { "" },
                dir.display()
            );
            vec![d]
        } else {
            a.train_data.clone()
        };
        let args = a
            .train_args
            .clone()
            .unwrap_or_else(|| MAIN_JOB_TRAIN_ARGS.to_string());
        Some(TrainSpec {
            exe: None,
            data: train_data,
            args: args.split_whitespace().map(str::to_string).collect(),
            grace: std::time::Duration::from_secs(120),
        })
    } else {
        None
    };
    let cfg = RunConfig {
        data,
        lossless: a.lossless,
        serve_stale: a.serve_stale,
        speed: a.speed,
        looped: a.looped,
        report: a.report,
        k: a.k,
        pred_len: a.pred,
        max_batch: a.max_batch,
        obs_len: a.obs,
        stride: a.stride,
        prefix: a.prefix,
        rolling_s: a.rolling_s,
        grace: std::time::Duration::from_secs_f64(a.grace_s.max(0.0)),
        checkpoint,
        device: a.device,
        gpu_matmul: a.gpu_matmul,
        seed: a.seed,
        train: train_spec,
        ..RunConfig::default()
    };
    let out = Launcher::new(cfg).run()?;
    if let Some(r) = &out.report {
        print!("{r}");
    }
    match out.status {
        RunStatus::Ok => Ok(ExitCode::SUCCESS),
        RunStatus::Interrupted(s) => {
            eprintln!(
                "kigan run: interrupted ({})",
                kigan_pipeline::launcher::signal_name(s)
            );
            Ok(ExitCode::from((128 + s).clamp(1, 255) as u8))
        }
        RunStatus::Failed(f) => {
            let list: Vec<String> = f.iter().map(|f| f.to_string()).collect();
            Err(anyhow::anyhow!(
                "kigan run (prefix {}): {}",
                out.prefix,
                list.join("; ")
            ))
        }
        RunStatus::NotReady(s) => Err(anyhow::anyhow!(
            "kigan run (prefix {}): {} never subscribed",
            out.prefix,
            s.iter().map(|s| s.name()).collect::<Vec<_>>().join(", ")
        )),
    }
}

pub fn clean(a: CleanArgs) -> anyhow::Result<ExitCode> {
    let prefix = a.prefix.unwrap_or_else(ipc::default_prefix);
    let r = ipc::cleanup(&prefix).with_context(|| format!("kigan clean --prefix {prefix}"))?;
    println!("{}", serde_json::to_string_pretty(&r)?);
    Ok(ExitCode::SUCCESS)
}
