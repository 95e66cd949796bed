//! The `kigan` command line: one binary, one subcommand per job or pipeline stage.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};

use kigan_data::signal::SiteLights;
use kigan_pipeline::stdout;

mod convert;
mod host;
mod jobs;
mod stages;

#[derive(Parser)]
#[command(
    name = "kigan",
    version,
    about = "KI-GAN trajectory forecasting at signalized intersections"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Tracks per class, frames, duration, phase share and window counts of a recording.
    Inspect {
        /// A SinD recording folder, or an ETH/UCY file or folder.
        path: PathBuf,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
        /// Site preset for the phase code (tianjin, chongqing, changchun, xian); guessed
        /// from the folder name by default.
        #[arg(long, conflicts_with = "site_file")]
        site: Option<String>,
        /// A TOML file mapping light numbers to the NS and EW groups.
        #[arg(long)]
        site_file: Option<PathBuf>,
    },
    /// minADE/minFDE of checkpoints and baselines (paper Tables 2–4 style).
    Eval(jobs::EvalArgs),
    /// Generate a SinD-format recording of a signalized intersection.
    Synth(jobs::SynthArgs),
    /// Draw one scene: observed and true futures (reds), K samples (greens), stop bars.
    Plot(jobs::PlotArgs),
    /// Pipeline stage: publish a recording's frames on <prefix>/frames.
    Replay(stages::ReplayArgs),
    /// Pipeline stage: frames → observation windows on <prefix>/windows.
    Assemble(stages::AssembleArgs),
    /// Pipeline stage: windows → predictions on <prefix>/predictions.
    Infer(stages::InferArgs),
    /// Pipeline stage: score predictions against the frames; latency, throughput, drops.
    Metrics(stages::MetricsArgs),
    /// Edge-box stage: pass a remote infer stage's <prefix>/forecasts on as
    /// <prefix>/predictions, answering with constant velocity what does not come back in
    /// time.
    Guard(stages::GuardArgs),
    /// Run the whole pipeline (replay, assemble, infer, metrics as separate processes).
    Run(stages::RunArgs),
    /// One host's part of a fleet of intersections (its stages and its Zenoh tunnel to
    /// the other hosts): an edge box, the GPU host or the fleet's metrics host.
    Host(host::HostArgs),
    /// Train KI-GAN and write checkpoints (the same as the `kigan-train` binary).
    #[command(args_override_self = true)]
    Train(kigan_trainer::cli::TrainArgs),
    /// Copy a checkpoint folder with the generator's weights at another precision.
    Convert(convert::ConvertArgs),
    /// Remove stale iceoryx2 resources of dead processes; list what is left under a prefix.
    Clean(stages::CleanArgs),
}

fn site_arg(
    site: Option<String>,
    site_file: Option<PathBuf>,
) -> anyhow::Result<Option<SiteLights>> {
    Ok(match (site, site_file) {
        (Some(n), _) => Some(SiteLights::preset(&n)?),
        (None, Some(p)) => Some(SiteLights::from_toml_file(&p)?),
        (None, None) => None,
    })
}

fn run() -> anyhow::Result<ExitCode> {
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Inspect {
            path,
            json,
            site,
            site_file,
        } => {
            let site = site_arg(site, site_file)?;
            let report = kigan_pipeline::inspect::inspect(&path, site.as_ref())
                .with_context(|| format!("kigan inspect {}", path.display()))?;
            if json {
                stdout::println(&serde_json::to_string_pretty(&report)?)?;
            } else {
                stdout::print(&report.to_text())?;
            }
        }
        Cmd::Eval(a) => return jobs::eval(a),
        Cmd::Synth(a) => return jobs::synth(a),
        Cmd::Plot(a) => return jobs::plot(a),
        Cmd::Replay(a) => return stages::replay(a),
        Cmd::Assemble(a) => return stages::assemble(a),
        Cmd::Infer(a) => return stages::infer(a),
        Cmd::Metrics(a) => return stages::metrics(a),
        Cmd::Guard(a) => return stages::guard(a),
        Cmd::Run(a) => return stages::run(a),
        Cmd::Host(a) => return host::host(a),
        Cmd::Train(a) => return kigan_trainer::cli::train_main(a),
        Cmd::Clean(a) => return stages::clean(a),
        Cmd::Convert(a) => return convert::convert(a),
    }
    Ok(ExitCode::SUCCESS)
}

/// `print!` in code that does not go through [`stdout`] (the trainer's `--json` summary)
/// panics when the reader has closed stdout; that panic ends the process quietly with
/// exit status 0 as well. Every other panic goes to the default hook.
fn quiet_closed_stdout_panics() {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let payload = info.payload();
        let msg = payload
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| payload.downcast_ref::<&str>().copied())
            .unwrap_or("");
        if msg.starts_with("failed printing to stdout")
            && msg.contains(&format!("(os error {})", libc::EPIPE))
        {
            std::process::exit(0);
        }
        default(info)
    }));
}

fn main() -> ExitCode {
    quiet_closed_stdout_panics();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match run() {
        Ok(code) => code,
        // The reader of stdout has gone (`kigan eval … | head`): nothing is wrong.
        Err(e) if stdout::is_closed(e.as_ref()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", kigan_data::report::report(e.as_ref()));
            ExitCode::FAILURE
        }
    }
}
