//! The pipeline subcommands (`replay`, `assemble`, `infer`, `metrics`, `run`, `clean`):
//! argument parsing and exit codes only; the work is done by the library stage types.
//! A stage started by `kigan run` gets its settings from the run's plan (`--plan FILE`,
//! [`RunPlan`]) and no other flag; started by hand it takes flags, whose defaults are
//! the stage configurations' `Default` values.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;

use kigan_model::store::{CheckpointDir, LATEST};
use kigan_pipeline::assemble::{Assemble, AssembleConfig};
use kigan_pipeline::guard::{Guard, GuardConfig};
use kigan_pipeline::infer::model::val_ade;
use kigan_pipeline::infer::reload::Promote;
use kigan_pipeline::infer::{ConstantVelocity, Infer, InferConfig};
use kigan_pipeline::ipc::{self, Delivery};
use kigan_pipeline::launcher::{
    Launcher, RunConfig, RunStatus, TrainSpec, TrainStart, train_start,
};
use kigan_pipeline::metrics::{Metrics, MetricsConfig};
use kigan_pipeline::plan::RunPlan;
use kigan_pipeline::replay::{Replay, ReplayConfig, Speed};
use kigan_pipeline::stdout;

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
    /// Every setting from this run plan (written by `kigan run`) instead of the flags
    /// below, which it refuses.
    #[arg(long, conflicts_with_all = ["ReplayFlags", "Common"])]
    plan: Option<PathBuf>,
    #[command(flatten)]
    flags: ReplayFlags,
    /// Start right after frame FRAME of pass PASS (the frame's recording id), paced from
    /// there, as `PASS:FRAME` (how `kigan run` restarts a replay that died).
    #[arg(long)]
    resume_after: Option<kigan_pipeline::replay::ResumePoint>,
    #[command(flatten)]
    common: Common,
}

/// The replay settings a run plan carries (their clap group is what `--plan` refuses).
#[derive(Args, Debug)]
pub struct ReplayFlags {
    /// A SinD recording folder or an ETH/UCY file/folder.
    #[arg(long, required_unless_present = "plan")]
    data: Option<PathBuf>,
    /// N× real time (1 = real time) or "max".
    #[arg(long, default_value_t = Speed::default())]
    speed: Speed,
    /// Replay again and again (each pass gets the next recording id).
    #[arg(long = "loop")]
    looped: bool,
    /// Block on full subscriber buffers instead of dropping frames.
    #[arg(long)]
    lossless: bool,
}

#[derive(Args, Debug)]
pub struct AssembleArgs {
    /// Every setting from this run plan (written by `kigan run`) instead of the flags
    /// below, which it refuses.
    #[arg(long, conflicts_with_all = ["AssembleFlags", "Common"])]
    plan: Option<PathBuf>,
    #[command(flatten)]
    flags: AssembleFlags,
    #[command(flatten)]
    common: Common,
}

/// The assemble settings a run plan carries.
#[derive(Args, Debug)]
pub struct AssembleFlags {
    /// Observed frames per window.
    #[arg(long, default_value_t = AssembleConfig::default().obs_len)]
    obs: usize,
    /// Emit windows at anchors divisible by this.
    #[arg(long, default_value_t = AssembleConfig::default().stride)]
    stride: u32,
    /// Block on full subscriber buffers instead of dropping windows.
    #[arg(long)]
    lossless: bool,
    /// Resending delivery (needs --lossless; metrics and infer take --resend too): keep
    /// every window until metrics acknowledges it, and send the unacknowledged ones
    /// again to an infer process that announces itself later.
    #[arg(long)]
    resend: bool,
    /// At most N windows out that metrics has not acknowledged (needs --lossless;
    /// metrics takes --resend or --acks): flow control, so that a lossless run stays
    /// lossless where a queue drops instead of blocking (a tunnel's far side). With
    /// --resend, the bound of the windows kept (default 128).
    #[arg(long, value_name = "N")]
    credits: Option<usize>,
}

#[derive(Args, Debug)]
pub struct InferArgs {
    /// Every setting from this run plan (written by `kigan run`) instead of the flags
    /// below, which it refuses.
    #[arg(long, conflicts_with_all = ["InferFlags", "Common"])]
    plan: Option<PathBuf>,
    #[command(flatten)]
    flags: InferFlags,
    #[command(flatten)]
    common: Common,
}

/// The infer settings a run plan carries.
#[derive(Args, Debug)]
pub struct InferFlags {
    /// Samples per agent.
    #[arg(long, default_value_t = InferConfig::default().k)]
    k: usize,
    /// Predicted frames.
    #[arg(long, default_value_t = InferConfig::default().pred_len)]
    pred: usize,
    /// Most windows per batch.
    #[arg(long, default_value_t = InferConfig::default().max_batch)]
    max_batch: usize,
    /// Where the model runs: cpu (ndarray) or cuda (a build with --features cuda).
    #[arg(long, default_value_t = InferConfig::default().device)]
    device: String,
    /// Seconds per data frame (default: SinD's 0.1001 s).
    #[arg(long, default_value_t = InferConfig::default().dt_s)]
    dt_s: f64,
    /// Block on full subscriber buffers instead of dropping predictions.
    #[arg(long)]
    lossless: bool,
    /// Resending delivery (see `kigan assemble --resend`): answer every window, a
    /// rejected one with an empty prediction, so that metrics can acknowledge it.
    #[arg(long)]
    resend: bool,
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
    /// Noise seed of the model's samples.
    #[arg(long, default_value_t = InferConfig::default().seed)]
    seed: u64,
    /// Seconds between rescans of the checkpoint folder (announcements wake it at once).
    #[arg(long, default_value_t = InferConfig::default().rescan.as_secs_f64())]
    rescan_s: f64,
    /// Matrix products on the GPU: exact (f32-accurate) or native (Burn's TF32
    /// tensor-core kernels; faster, ~1e-3 relative off the CPU's forecasts).
    #[arg(long, default_value_t = InferConfig::default().matmul)]
    gpu_matmul: kigan_model::MatmulPrecision,
    /// Models pool over each agent's N nearest agents (itself included) instead of
    /// the whole scene: pooling cost N·A instead of A² (VAP-Net checkpoints).
    #[arg(long, value_name = "N")]
    neighbours: Option<usize>,
    /// Which newer checkpoints replace the serving model: best-val (only one whose
    /// validation minADE in meta.json is no worse than the serving one's) or latest
    /// (every one).
    #[arg(long, default_value_t = InferConfig::default().promote)]
    promote: Promote,
    /// Also serve the run (intersection) under this service prefix, repeatable: the
    /// windows of every prefix go into the same batches, one forward over all, and each
    /// prediction goes back under its own prefix (a GPU host serving several edge boxes).
    #[arg(long, value_name = "PREFIX")]
    also_prefix: Vec<String>,
    /// Publish on <prefix>/forecasts for an edge box's `kigan guard` (which answers
    /// with constant velocity what does not come back in time) instead of on
    /// <prefix>/predictions.
    #[arg(long)]
    forecasts: bool,
}

#[derive(Args, Debug)]
pub struct GuardArgs {
    /// Samples per agent of the constant-velocity answers.
    #[arg(long, default_value_t = GuardConfig::default().k)]
    k: usize,
    /// Predicted frames of the constant-velocity answers.
    #[arg(long, default_value_t = GuardConfig::default().pred_len)]
    pred: usize,
    /// Seconds per data frame (default: SinD's 0.1001 s).
    #[arg(long, default_value_t = GuardConfig::default().dt_s)]
    dt_s: f64,
    /// Milliseconds a window waits for its remote forecast before constant velocity
    /// answers it.
    #[arg(long, default_value_t = GuardConfig::default().deadline.as_secs_f64() * 1e3)]
    deadline_ms: f64,
    /// Missed deadlines in a row after which every window is answered with constant
    /// velocity at once, until a forecast comes back.
    #[arg(long, default_value_t = GuardConfig::default().misses_to_fall_back)]
    misses: u32,
    /// Block on full subscriber buffers instead of dropping predictions.
    #[arg(long)]
    lossless: bool,
    #[command(flatten)]
    common: Common,
}

#[derive(Args, Debug)]
pub struct MetricsArgs {
    /// Every setting from this run plan (written by `kigan run`) instead of the flags
    /// below, which it refuses.
    #[arg(long, conflicts_with_all = ["MetricsFlags", "Common"])]
    plan: Option<PathBuf>,
    #[command(flatten)]
    flags: MetricsFlags,
    #[command(flatten)]
    common: Common,
}

/// The metrics settings a run plan carries.
#[derive(Args, Debug)]
pub struct MetricsFlags {
    /// Write the final report here (JSON) instead of printing it.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Ground-truth frames kept for the join.
    #[arg(long, default_value_t = MetricsConfig::default().frame_buffer)]
    frame_buffer: usize,
    /// Seconds between rolling accuracy lines on stderr (0 = none).
    #[arg(long, default_value_t = MetricsConfig::default().rolling_s)]
    rolling_s: f64,
    /// Seconds per data frame, for the shadow constant-velocity score (default: SinD's
    /// 0.1001 s; give infer's value).
    #[arg(long, default_value_t = MetricsConfig::default().dt_s)]
    dt_s: f64,
    /// Resending delivery (see `kigan assemble --resend`): acknowledge the windows
    /// answered and score each window once.
    #[arg(long)]
    resend: bool,
    /// Acknowledge the windows answered and score each window once, for an assemble
    /// stage with --credits (the same as --resend on this side).
    #[arg(long)]
    acks: bool,
    /// Serve the live view (a web page of the agents, their predicted futures and the
    /// scores) on this address, e.g. 127.0.0.1:8080.
    #[arg(long, value_name = "ADDR")]
    view: Option<String>,
    /// The intersection's lanelet2 map (SinD's `maps/<site>_lanelet2.osm`), drawn under
    /// the live view's agents.
    #[arg(long, value_name = "FILE", requires = "view")]
    map: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct RunArgs {
    /// A SinD recording folder or an ETH/UCY file/folder. Without: a generated
    /// SinD-format recording (made once into the cache), and unless --checkpoint is
    /// given the shipped default model serves and the trainer fine-tunes it (the main
    /// job).
    #[arg(long)]
    data: Option<PathBuf>,
    /// Serve this checkpoint folder (hot-reloading newer checkpoints) or checkpoint.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// A trained model (one checkpoint folder, e.g. models/NAME) served from the start;
    /// with --train the trainer fine-tunes it (--init-from), unless --checkpoint already
    /// holds a trained model, which is continued instead. Default for the main job:
    /// $KIGAN_MODELS/synth-vehicles, else models/synth-vehicles of the workspace.
    #[arg(long, conflicts_with = "no_model")]
    model: Option<PathBuf>,
    /// The main job without the shipped model: constant velocity until the first
    /// checkpoint of a model trained from scratch.
    #[arg(long)]
    no_model: bool,
    /// Which newer checkpoints replace the serving model: best-val (only one whose
    /// validation minADE is no worse than the serving one's) or latest (every one).
    #[arg(long, default_value_t = RunConfig::default().promote)]
    promote: Promote,
    /// Also run kigan-train, writing into --checkpoint (default: <cache>/main/checkpoints,
    /// emptied first) and announcing each checkpoint to the infer stage. A --checkpoint
    /// folder that already holds a trained model (a `latest` pointer) is continued
    /// (--resume), never replaced.
    #[arg(long)]
    train: bool,
    /// Training recordings for --train (default: a generated recording of another seed
    /// than the one served, validated on a third).
    #[arg(long, num_args = 1..)]
    train_data: Vec<PathBuf>,
    /// kigan-train arguments instead of the default: batch 16, validation on 512
    /// windows, a checkpoint every 25 steps unless a scored model serves under
    /// `--promote best-val` (then only validated ones), the small model when training
    /// from scratch.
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
    #[arg(long, default_value_t = RunConfig::default().device)]
    device: String,
    /// Matrix products on the GPU: exact (f32-accurate) or native (Burn's TF32
    /// tensor-core kernels; faster, ~1e-3 relative off the CPU's forecasts).
    #[arg(long, default_value_t = RunConfig::default().gpu_matmul)]
    gpu_matmul: kigan_model::MatmulPrecision,
    /// Models pool over each agent's N nearest agents (itself included) instead of
    /// the whole scene: pooling cost N·A instead of A² (VAP-Net checkpoints).
    #[arg(long, value_name = "N")]
    neighbours: Option<usize>,
    /// Noise seed of the model's samples.
    #[arg(long, default_value_t = RunConfig::default().seed)]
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
    #[arg(long, default_value_t = RunConfig::default().speed)]
    speed: Speed,
    /// Replay the recording again and again (stop with Ctrl-C).
    #[arg(long = "loop")]
    looped: bool,
    /// Also write the final report here (JSON).
    #[arg(long)]
    report: Option<PathBuf>,
    /// Samples per agent.
    #[arg(long, default_value_t = RunConfig::default().k)]
    k: usize,
    /// Predicted frames (default: the checkpoint's, else 12).
    #[arg(long)]
    pred: Option<usize>,
    /// Most windows per inference batch.
    #[arg(long, default_value_t = RunConfig::default().max_batch)]
    max_batch: usize,
    /// Observed frames (default: the checkpoint's, else 12 for SinD, 8 for ETH/UCY).
    #[arg(long)]
    obs: Option<usize>,
    /// Window stride.
    #[arg(long, default_value_t = RunConfig::default().stride)]
    stride: u32,
    /// Seconds between metrics' rolling lines (0 = none).
    #[arg(long, default_value_t = RunConfig::default().rolling_s)]
    rolling_s: f64,
    /// Serve the live view (a web page of the agents, their predicted futures, the
    /// signal phase and the scores, updated as the run goes) on this address, e.g.
    /// 127.0.0.1:8080; the metrics stage serves it.
    #[arg(long, value_name = "ADDR")]
    view: Option<String>,
    /// The intersection's lanelet2 map, drawn under the live view's agents (default,
    /// for the generated recording: SinD's Tianjin map, `sind/maps/tianjin_lanelet2.osm`
    /// under the data root, when it is there — the generator drives on that crossing).
    #[arg(long, value_name = "FILE", requires = "view")]
    map: Option<PathBuf>,
    /// Seconds between SIGTERM and SIGKILL when stopping the stages.
    #[arg(long, default_value_t = RunConfig::default().grace.as_secs_f64())]
    grace_s: f64,
    /// Service prefix (default: $KIGAN_PREFIX, else kigan/<launcher pid>).
    #[arg(long)]
    prefix: Option<String>,
    /// What happens when a stage dies mid-run: on-failure starts it again (backoff,
    /// --restart-budget per stage; replay resumes after its last frame) while the others
    /// keep running; never stops every stage and fails the run. With --lossless only
    /// infer is restarted, and assemble sends it again every window metrics has not
    /// acknowledged, so nothing is lost. Default: on-failure, never with --lossless.
    #[arg(long)]
    restart: Option<kigan_pipeline::launcher::Restart>,
    /// Restarts allowed per stage over the run.
    #[arg(long, default_value_t = RunConfig::default().restart_budget)]
    restart_budget: u32,
    /// Milliseconds before a stage's first restart; doubled for each later one (at most
    /// 10 s).
    #[arg(long, default_value_t = RunConfig::default().restart_backoff.as_millis() as u64)]
    restart_backoff_ms: u64,
}

/// The main job's trainer settings; validation as the shipped vehicle model was
/// validated (512 windows of [`VAL_RECIPE`]), so that the scores promotion compares
/// are of the same windows.
const MAIN_JOB_TRAIN_ARGS: &str = "--batch 16 --epochs 1000 --keep 5 --val-windows 512";
/// Step checkpoints, each validated, so that a new user sees scored versions arrive
/// within minutes on a laptop CPU (an epoch of the main job's recording is ~370 steps).
const MAIN_JOB_STEP_ARGS: &str = "--checkpoint-every 60 --validate-checkpoints";
/// The main job's training recording (generated into the cache). All of the main
/// job's recordings have the drone realism profile, as the shipped `synth-vehicles`
/// model's do.
const TRAIN_RECIPE: kigan_pipeline::cache::Recipe = kigan_pipeline::cache::Recipe {
    seed: 1,
    minutes: 10.0,
    density: 1.0,
    drone: true,
};
/// The main job's validation recording: `kigan synth --seed 3 --minutes 5 --realism
/// drone`, the one the shipped `synth-vehicles` was validated on (seed 2 is served).
const VAL_RECIPE: kigan_pipeline::cache::Recipe = kigan_pipeline::cache::Recipe {
    seed: 3,
    minutes: 5.0,
    density: 1.0,
    drone: true,
};
/// Added when fine-tuning a trained model (`--init-from`): a fresh Adam at the paper's
/// 1e-3 first throws the model away (validation minADE of the shipped vehicles model
/// 0.064 → 0.08–0.16 over 480 steps), 3e-4 holds for ~350 steps and then diverges,
/// 1e-4 improves it to 0.051–0.056 at every checkpoint (`bench/results/training.md`).
/// The shipped vehicle model was trained with the trainer's own objective (the
/// variety loss per scene), which fine-tuning keeps.
const MAIN_JOB_FINETUNE_ARGS: &str = "--lr-g 1e-4 --lr-d 1e-4";
/// Added when training from scratch: the small model (a fine-tuned or resumed model
/// keeps its checkpoint's configuration).
const MAIN_JOB_FRESH_ARGS: &str = "--small";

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
    let f = a.flags;
    let cfg = ReplayConfig {
        resume_after: a.resume_after,
        ..match &a.plan {
            Some(p) => RunPlan::read(p)?.replay,
            None => ReplayConfig {
                data: f.data.expect("clap requires --data without --plan"),
                speed: f.speed,
                looped: f.looped,
                prefix: a.common.prefix(),
                delivery: Delivery::from_flag(f.lossless),
                resume_after: None,
            },
        }
    };
    let s = Replay::new(cfg)?.run()?;
    Ok(code(s.ending.unwrap_or(ipc::Ending::Complete)))
}

pub fn assemble(a: AssembleArgs) -> anyhow::Result<ExitCode> {
    let cfg = match &a.plan {
        Some(p) => RunPlan::read(p)?.assemble,
        None => AssembleConfig {
            obs_len: a.flags.obs,
            stride: a.flags.stride,
            prefix: a.common.prefix(),
            delivery: Delivery::from_flag(a.flags.lossless),
            resend: a.flags.resend,
            credits: a.flags.credits,
        },
    };
    let s = Assemble::new(cfg)?.run()?;
    Ok(code(s.ending.unwrap_or(ipc::Ending::Complete)))
}

pub fn infer(a: InferArgs) -> anyhow::Result<ExitCode> {
    // A long-running inference process: keep freed memory in the heap instead of
    // returning (and re-faulting) it on every forward call.
    kigan_model::nn::tune_allocator();
    let cfg = match &a.plan {
        Some(p) => RunPlan::read(p)?.infer,
        None => {
            let f = a.flags;
            InferConfig {
                k: f.k,
                pred_len: f.pred,
                max_batch: f.max_batch,
                device: f.device,
                dt_s: f.dt_s,
                prefix: a.common.prefix(),
                delivery: Delivery::from_flag(f.lossless),
                checkpoint: f.checkpoint,
                seed: f.seed,
                rescan: std::time::Duration::from_secs_f64(f.rescan_s.max(0.05)),
                matmul: f.gpu_matmul,
                serve_stale: f.serve_stale,
                promote: f.promote,
                neighbours: f.neighbours,
                resend: f.resend,
                more_prefixes: f.also_prefix,
                publish_forecasts: f.forecasts,
            }
        }
    };
    let cv = ConstantVelocity { dt_s: cfg.dt_s };
    let s = Infer::new(cfg, Box::new(cv))?.run()?;
    Ok(code(s.ending.unwrap_or(ipc::Ending::Complete)))
}

pub fn guard(a: GuardArgs) -> anyhow::Result<ExitCode> {
    anyhow::ensure!(
        a.deadline_ms.is_finite() && a.deadline_ms >= 0.0,
        "guard: --deadline-ms {} must be a number of milliseconds",
        a.deadline_ms
    );
    let cfg = GuardConfig {
        prefix: a.common.prefix(),
        k: a.k,
        pred_len: a.pred,
        dt_s: a.dt_s,
        deadline: std::time::Duration::from_secs_f64(a.deadline_ms / 1e3),
        misses_to_fall_back: a.misses,
        delivery: Delivery::from_flag(a.lossless),
    };
    let s = Guard::new(cfg)?.run()?;
    stdout::println(&serde_json::to_string(&s)?)?;
    Ok(code(s.ending.unwrap_or(ipc::Ending::Complete)))
}

pub fn metrics(a: MetricsArgs) -> anyhow::Result<ExitCode> {
    let cfg = match &a.plan {
        Some(p) => RunPlan::read(p)?.metrics,
        None => MetricsConfig {
            prefix: a.common.prefix(),
            report: a.flags.report,
            frame_buffer: a.flags.frame_buffer,
            rolling_s: a.flags.rolling_s,
            dt_s: a.flags.dt_s,
            acks: a.flags.resend || a.flags.acks,
            view: a.flags.view,
            map: a.flags.map,
        },
    };
    let (_, ending) = Metrics::new(cfg)?.run()?;
    Ok(code(ending))
}

pub fn run(a: RunArgs) -> anyhow::Result<ExitCode> {
    use kigan_pipeline::cache::{self, Recipe};
    let root = a.cache.clone().unwrap_or_else(cache::cache_root);
    let main_job = a.data.is_none() && a.checkpoint.is_none();
    let map = match (&a.map, &a.view, &a.data) {
        (Some(m), _, _) => Some(m.clone()),
        (None, Some(_), None) => kigan_data::dataset::data_root()
            .map(|r| r.join("sind").join("maps").join("tianjin_lanelet2.osm"))
            .filter(|m| m.is_file()),
        _ => None,
    };
    let data = match a.data {
        Some(d) => d,
        None => {
            let recipe = Recipe {
                seed: 2,
                minutes: a.minutes,
                density: 1.0,
                drone: true,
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
    // The model served from the start: --model, else the shipped default for the main
    // job. A missing default is said plainly and the job goes on without it.
    let model = match (&a.model, main_job && !a.no_model) {
        (Some(m), _) => {
            cache::check_model(m).context("kigan run --model")?;
            Some(m.clone())
        }
        (None, true) => {
            let m = cache::default_model();
            match cache::check_model(&m) {
                Ok(()) => Some(m),
                Err(e) => {
                    eprintln!(
                        "kigan run: no default model: {e} (set {} to the folder holding {}/, or give --model DIR); \
                         serving constant velocity (v0) until the first checkpoint of a model trained from scratch",
                        cache::MODELS_ENV,
                        cache::DEFAULT_MODEL
                    );
                    None
                }
            }
        }
        (None, false) => None,
    };
    if !train && let Some(m) = &model {
        if a.checkpoint.is_some() {
            anyhow::bail!(
                "kigan run: --model and --checkpoint without --train: give one of them (the folder to serve)"
            );
        }
        eprintln!("kigan run: serving the model {}", m.display());
    }
    let mut checkpoint = a
        .checkpoint
        .clone()
        .or_else(|| model.clone().filter(|_| !train));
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
        let start = train_start(&dir, model.as_deref());
        match &start {
            TrainStart::Resume => eprintln!(
                "kigan run: {} already holds a trained model: serving its latest checkpoint and continuing its training (--resume){}",
                dir.display(),
                if model.is_some() {
                    "; --model is not used"
                } else {
                    ""
                }
            ),
            TrainStart::InitFrom(m) if m.starts_with(&dir) => eprintln!(
                "kigan run: {} already holds a trained model ({}, no optimizer state): serving it and fine-tuning it (--init-from){}",
                dir.display(),
                m.display(),
                if model.is_some() {
                    "; --model is not used"
                } else {
                    ""
                }
            ),
            TrainStart::InitFrom(m) => {
                let v = cache::install_model(&dir, m)
                    .with_context(|| format!("kigan run: installing {}", m.display()))?;
                eprintln!(
                    "kigan run: serving the model {} (as v{v}) from the start; the trainer fine-tunes it (--init-from) into {}",
                    m.display(),
                    dir.display()
                );
            }
            TrainStart::Fresh => {}
        }
        let fresh = start == TrainStart::Fresh;
        // The validation score of the model that serves from the start.
        let serving_val = match &start {
            TrainStart::InitFrom(m) => val_ade(m),
            TrainStart::Resume => CheckpointDir::open(&dir)
                .ok()
                .and_then(|d| d.pointer(LATEST).ok().flatten())
                .and_then(|(_, p)| val_ade(&p)),
            TrainStart::Fresh => None,
        };
        if let Some(v) = serving_val {
            eprintln!(
                "kigan run: the serving model's validation minADE is {v:.4} m; a new checkpoint is promoted only if it scores no worse (--promote latest takes every one)"
            );
        }
        checkpoint = Some(dir.clone());
        let (train_data, val_data) = if a.train_data.is_empty() {
            let (d, made) = cache::recording(&root, TRAIN_RECIPE)
                .context("kigan run: the default training recording")?;
            let (v, made_v) = cache::recording(&root, VAL_RECIPE)
                .context("kigan run: the default validation recording")?;
            eprintln!(
                "kigan run: training on the generated recording {}{}, validating on {}{}; checkpoints in {}",
                d.display(),
                if made { " (generated now)" } else { "" },
                v.display(),
                if made_v { " (generated now)" } else { "" },
                dir.display()
            );
            (vec![d], vec![v])
        } else {
            (a.train_data.clone(), Vec::new())
        };
        let args = a.train_args.clone().unwrap_or_else(|| {
            let mut args = MAIN_JOB_TRAIN_ARGS.to_string();
            args = format!("{args} {MAIN_JOB_STEP_ARGS}");
            if fresh {
                args = format!("{MAIN_JOB_FRESH_ARGS} {args}");
            }
            if matches!(start, TrainStart::InitFrom(_)) {
                args = format!("{args} {MAIN_JOB_FINETUNE_ARGS}");
            }
            args
        });
        let args: Vec<String> = args.split_whitespace().map(str::to_string).collect();
        // Validation recordings named in --train-args win.
        let val_data = if args.iter().any(|a| a == "--val") {
            Vec::new()
        } else {
            val_data
        };
        Some(TrainSpec {
            exe: None,
            data: train_data,
            val: val_data,
            args,
            start,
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
        view: a.view,
        map,
        grace: std::time::Duration::from_secs_f64(a.grace_s.max(0.0)),
        checkpoint,
        device: a.device,
        gpu_matmul: a.gpu_matmul,
        neighbours: a.neighbours,
        seed: a.seed,
        promote: a.promote,
        train: train_spec,
        restart: a.restart.unwrap_or(if a.lossless {
            kigan_pipeline::launcher::Restart::Never
        } else {
            kigan_pipeline::launcher::Restart::OnFailure
        }),
        restart_budget: a.restart_budget,
        restart_backoff: std::time::Duration::from_millis(a.restart_backoff_ms),
        ..RunConfig::default()
    };
    let out = Launcher::new(cfg).run()?;
    // A failed run is reported as such even when its report could not be printed.
    let printed = match &out.report {
        Some(r) => stdout::print(r),
        None => Ok(()),
    };
    match out.status {
        RunStatus::Ok => {
            printed?;
            Ok(ExitCode::SUCCESS)
        }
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
    stdout::println(&serde_json::to_string_pretty(&r)?)?;
    Ok(ExitCode::SUCCESS)
}
