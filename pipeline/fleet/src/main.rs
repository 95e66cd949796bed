//! `kigan-link`: the tunnel process of one domain (`KIGAN_DOMAIN`), joining it to the
//! peers' domains over Zenoh for the services of one or more runs (intersections).
//! Runs until SIGINT/SIGTERM.

use std::process::ExitCode;
use std::time::Duration;

use clap::Parser;
use kigan_fleet::tunnel::{TunnelError, TunnelProcess, TunnelSpec};
use kigan_pipeline::ipc::{Channel, stop};

/// How long one wait for work lasts: what a sample published in this domain may wait
/// before it crosses (only the carrier's arrivals wake the tunnel; `TunnelProcess::step`).
const TURN: Duration = Duration::from_millis(1);

#[derive(Parser)]
#[command(
    name = "kigan-link",
    version,
    about = "Join this iceoryx2 domain ($KIGAN_DOMAIN) to its peers over Zenoh, for one run's services"
)]
struct Args {
    /// Service prefix of a run whose services cross (the stages' --prefix); repeatable,
    /// one per intersection this host's stages serve.
    #[arg(long, required = true)]
    prefix: Vec<String>,
    /// Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable; none: listen nowhere).
    #[arg(long)]
    listen: Vec<String>,
    /// Zenoh endpoint of a peer to connect to (repeatable).
    #[arg(long)]
    connect: Vec<String>,
    /// The channels that cross, comma-separated: frames, windows, forecasts, predictions, stats, acks.
    #[arg(long, value_delimiter = ',', default_value = "frames,windows,predictions,stats", value_parser = parse_channel)]
    channels: Vec<Channel>,
    /// Let Zenoh find peers by multicast scouting on the local network.
    #[arg(long)]
    scout: bool,
}

fn parse_channel(s: &str) -> Result<Channel, String> {
    Channel::from_name(s).ok_or_else(|| {
        format!("unknown channel {s:?} (frames, windows, forecasts, predictions, stats or acks)")
    })
}

impl Args {
    fn spec(self) -> TunnelSpec {
        TunnelSpec {
            listen: self.listen,
            connect: self.connect,
            prefixes: self.prefix,
            channels: self.channels,
            scout: self.scout,
        }
    }
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    match run(Args::parse().spec()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("kigan-link: {e}");
            ExitCode::FAILURE
        }
    }
}

/// One line on stdout. A reader that went away (a launcher that read what it waited
/// for) does not stop the tunnel: the line is dropped.
fn say(line: serde_json::Value) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{line}").and_then(|()| out.flush());
}

fn run(spec: TunnelSpec) -> Result<(), TunnelError> {
    stop::install().map_err(kigan_pipeline::ipc::IpcError::from)?;
    let mut tunnel = TunnelProcess::open(&spec)?;
    tracing::info!(
        domain = kigan_wire::iox::domain().unwrap_or_default(),
        prefixes = ?spec.prefixes,
        listen = ?spec.listen,
        connect = ?spec.connect,
        services = ?tunnel.held_names(),
        "tunnel up"
    );
    // One line on stdout once the services are held, one each time the bridges to the
    // peers stand or fall: a launcher or test waits for them.
    say(serde_json::json!({"tunnel": "up", "services": tunnel.held_names()}));
    let mut failures = 0u64;
    let mut bridging = false;
    while stop::requested().is_none() {
        match tunnel.step(TURN) {
            Ok(()) => {}
            // SIGINT/SIGTERM interrupt the wait: the loop's condition ends the run.
            Err(TunnelError::Wait(_)) if stop::requested().is_some() => {}
            // A failed turn leaves the link usable for the next one (iceoryx2-link).
            Err(e @ (TunnelError::Discover(_) | TunnelError::Propagate(_))) => {
                failures += 1;
                if failures.is_power_of_two() {
                    tracing::warn!(failures, "{e}");
                }
            }
            Err(e) => return Err(e),
        }
        if tunnel.bridging() != bridging {
            bridging = !bridging;
            tracing::info!(
                bridging,
                "peers' services {}",
                if bridging { "bridged" } else { "gone" }
            );
            // A notification sent before the bridges stand does not cross: a launcher
            // or test starts the far side's stages after this line.
            say(serde_json::json!({"tunnel": if bridging { "bridged" } else { "unbridged" }}));
        }
    }
    tracing::info!(failures, "tunnel stopped");
    Ok(())
}
