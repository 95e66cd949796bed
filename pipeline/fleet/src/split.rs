//! One run split over two iceoryx2 domains of this machine, joined by two tunnel
//! processes (`kigan-link`) over Zenoh on one endpoint: the stages are the real `kigan`
//! processes, unchanged, each started in the domain its [`Placement`] names.
//!
//! Why it exists: a fleet of hosts is tested and benchmarked on one machine by playing
//! each host as a domain of its own. The order that makes a lossless run lose nothing
//! across hosts is the one `kigan run` keeps inside a host, stretched over the tunnel:
//! both tunnels up and bridged (a notification sent before the bridges stand does not
//! cross), then the far domain's consumers, announced through the tunnel on the run's
//! ready service, then the near ones, then replay. Every child is killed when the
//! [`SplitRun`] is dropped, so a failed run leaves no process behind.

use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use iceoryx2::prelude::CallbackProgression;
use kigan_pipeline::ipc::{self, Channel, IpcError, Names, ReadyListener, Stage};
use kigan_pipeline::process::{read_line, send_signal};
use kigan_wire::iox::DOMAIN_ENV;

/// Which domain a stage runs in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// This process's domain (`$KIGAN_DOMAIN` as inherited), where replay runs.
    Near,
    /// The other domain ([`SplitSpec::far_domain`]).
    Far,
}

/// Where assemble, infer and metrics run (replay always runs near).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Placement {
    pub assemble: Side,
    pub infer: Side,
    pub metrics: Side,
}

impl Placement {
    /// Everything but infer near: windows cross out, predictions and infer's report
    /// come back (an edge box with its inference on a GPU host).
    pub const INFER_FAR: Placement = Placement {
        assemble: Side::Near,
        infer: Side::Far,
        metrics: Side::Near,
    };

    /// Replay and assemble near, infer and metrics far: frames, windows and the near
    /// stages' reports cross.
    pub const INFER_AND_METRICS_FAR: Placement = Placement {
        assemble: Side::Near,
        infer: Side::Far,
        metrics: Side::Far,
    };

    fn side(&self, stage: Stage) -> Side {
        match stage {
            // The guard stands in for a remote infer on the edge box, beside replay.
            Stage::Replay | Stage::Guard => Side::Near,
            Stage::Assemble => self.assemble,
            Stage::Infer => self.infer,
            Stage::Metrics => self.metrics,
        }
    }

    /// The channels whose publisher and subscribers sit in different domains: exactly
    /// the ones that must cross.
    pub fn crossing(&self) -> Vec<Channel> {
        let at = |stage| self.side(stage);
        let mut out = Vec::new();
        // frames: replay → assemble and metrics
        if at(Stage::Assemble) != at(Stage::Replay) || at(Stage::Metrics) != at(Stage::Replay) {
            out.push(Channel::Frames);
        }
        if at(Stage::Infer) != at(Stage::Assemble) {
            out.push(Channel::Windows);
        }
        if at(Stage::Metrics) != at(Stage::Infer) {
            out.push(Channel::Predictions);
        }
        // stats: every other stage's report → metrics
        if [Stage::Replay, Stage::Assemble, Stage::Infer]
            .into_iter()
            .any(|s| at(s) != at(Stage::Metrics))
        {
            out.push(Channel::Stats);
        }
        // acks: metrics → assemble (credits, resending)
        if at(Stage::Assemble) != at(Stage::Metrics) {
            out.push(Channel::Acks);
        }
        out
    }
}

/// One split run.
#[derive(Debug, Clone)]
pub struct SplitSpec {
    /// Folder holding `kigan` and `kigan-link`.
    pub bin: PathBuf,
    /// The run's service prefix.
    pub prefix: String,
    /// The far domain's name (`$KIGAN_DOMAIN` of its processes).
    pub far_domain: String,
    /// The Zenoh endpoint the near tunnel listens on and the far one connects to.
    pub endpoint: String,
    pub placement: Placement,
    /// Extra arguments of each stage (after `--prefix`), e.g. `--lossless`.
    pub replay: Vec<String>,
    pub assemble: Vec<String>,
    pub infer: Vec<String>,
    pub metrics: Vec<String>,
    /// Where each process's stderr goes, as `<name>.log`.
    pub logs: PathBuf,
    /// How long the stages may take to announce themselves, replay to end, and each
    /// other process to end after it.
    pub timeout: Duration,
}

/// Why a split run failed; each names the process and says where its log is.
#[derive(Debug, thiserror::Error)]
pub enum SplitError {
    #[error("split run: cannot start {program}: {source}")]
    Spawn {
        program: String,
        #[source]
        source: std::io::Error,
    },
    #[error("split run: cannot write the log {path}: {source}")]
    Log {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("split run: kigan-link ({side}) did not say {want:?} but {line:?} (log {log})")]
    Link {
        side: &'static str,
        want: &'static str,
        line: String,
        log: PathBuf,
    },
    #[error(
        "split run: {missing:?} did not announce themselves within {timeout:?} (heard {heard:?}; logs in {logs})"
    )]
    Announce {
        missing: Vec<Stage>,
        heard: Vec<Stage>,
        timeout: Duration,
        logs: PathBuf,
    },
    #[error("split run: {name} ended with {status} (log {log})")]
    Exit {
        name: String,
        status: ExitStatus,
        log: PathBuf,
    },
    #[error("split run: {name} still running after {timeout:?} (log {log})")]
    Stuck {
        name: String,
        timeout: Duration,
        log: PathBuf,
    },
    #[error("split run: {0}")]
    Ipc(#[from] IpcError),
}

/// The run's processes; every one still running is killed on drop.
#[derive(Debug)]
pub struct SplitRun {
    spec: SplitSpec,
    children: Vec<(String, Child)>,
}

/// What a finished split run took.
#[derive(Debug, Clone, Copy)]
pub struct SplitOutcome {
    /// From replay's start to the last stage's exit.
    pub wall: Duration,
}

impl Drop for SplitRun {
    fn drop(&mut self) {
        for (_, c) in &mut self.children {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl SplitRun {
    fn log(&self, name: &str) -> PathBuf {
        self.spec.logs.join(format!("{name}.log"))
    }

    fn command(&self, program: &str, side: Side) -> Command {
        let mut cmd = Command::new(self.spec.bin.join(program));
        if side == Side::Far {
            cmd.env(DOMAIN_ENV, &self.spec.far_domain);
        }
        cmd
    }

    fn spawn(&mut self, name: &str, mut cmd: Command) -> Result<(), SplitError> {
        let path = self.log(name);
        let log = std::fs::File::create(&path).map_err(|source| SplitError::Log {
            path: path.clone(),
            source,
        })?;
        let child = cmd
            .stderr(log)
            .spawn()
            .map_err(|source| SplitError::Spawn {
                program: name.to_string(),
                source,
            })?;
        self.children.push((name.to_string(), child));
        Ok(())
    }

    fn child(&mut self, name: &str) -> &mut Child {
        &mut self
            .children
            .iter_mut()
            .find(|(n, _)| n == name)
            .expect("a child this run spawned")
            .1
    }

    /// Reads the tunnel's next stdout line and checks it says `want`.
    fn expect_line(&mut self, side: &'static str, want: &'static str) -> Result<(), SplitError> {
        let name = format!("link-{side}");
        let log = self.log(&name);
        let out = self.child(&name).stdout.as_mut().expect("piped stdout");
        let line = read_line(out);
        if line.contains(&format!("\"tunnel\":\"{want}\"")) {
            Ok(())
        } else {
            Err(SplitError::Link {
                side,
                want,
                line,
                log,
            })
        }
    }

    /// Starts the two tunnels and waits until both say their bridges stand.
    fn start_links(&mut self) -> Result<(), SplitError> {
        let channels = self
            .spec
            .placement
            .crossing()
            .iter()
            .map(|c| c.spec().name)
            .collect::<Vec<_>>()
            .join(",");
        for (side, flag, domain) in [
            ("near", "--listen", Side::Near),
            ("far", "--connect", Side::Far),
        ] {
            let mut cmd = self.command("kigan-link", domain);
            cmd.args(["--prefix", &self.spec.prefix, flag, &self.spec.endpoint])
                .args(["--channels", &channels])
                .stdout(Stdio::piped());
            self.spawn(&format!("link-{side}"), cmd)?;
            self.expect_line(side, "up")?;
        }
        self.expect_line("near", "bridged")?;
        self.expect_line("far", "bridged")?;
        Ok(())
    }

    fn start_stage(&mut self, stage: Stage) -> Result<(), SplitError> {
        let side = self.spec.placement.side(stage);
        // A split run of one intersection runs no guard.
        static NO_ARGS: Vec<String> = Vec::new();
        let args = match stage {
            Stage::Guard => &NO_ARGS,
            Stage::Replay => &self.spec.replay,
            Stage::Assemble => &self.spec.assemble,
            Stage::Infer => &self.spec.infer,
            Stage::Metrics => &self.spec.metrics,
        }
        .clone();
        let mut cmd = self.command("kigan", side);
        cmd.arg(stage.name())
            .args(["--prefix", &self.spec.prefix])
            .args(args)
            .stdout(Stdio::null());
        self.spawn(stage.name(), cmd)
    }

    /// Waits until each stage of `want` has announced itself on the run's ready
    /// service (in this domain: the far stages' announcements come through the tunnel).
    fn wait_announced(
        &self,
        ready: &ReadyListener,
        want: &[Stage],
        heard: &mut Vec<Stage>,
    ) -> Result<(), SplitError> {
        let ws = ipc::waitset()?;
        let _g = ws
            .attach_notification(ready.listener())
            .map_err(|e| IpcError::WaitSet(e.into()))?;
        let start = Instant::now();
        while !want.iter().all(|s| heard.contains(s)) {
            if start.elapsed() > self.spec.timeout {
                return Err(SplitError::Announce {
                    missing: want
                        .iter()
                        .filter(|s| !heard.contains(s))
                        .copied()
                        .collect(),
                    heard: heard.clone(),
                    timeout: self.spec.timeout,
                    logs: self.spec.logs.clone(),
                });
            }
            ipc::wait_once(&ws, Some(Duration::from_millis(200)), |_| {
                CallbackProgression::Continue
            })?;
            heard.extend(ready.take()?);
        }
        Ok(())
    }

    /// Runs `spec` to its end: tunnels, consumers far then near (each announced), replay,
    /// every stage's exit (each must succeed), then the tunnels stopped with SIGTERM
    /// (each must exit 0).
    pub fn run(spec: SplitSpec) -> Result<SplitOutcome, SplitError> {
        let mut run = SplitRun {
            spec,
            children: Vec::new(),
        };
        run.start_links()?;
        let node = ipc::node("kigan-split")?;
        let ready = ReadyListener::open(&node, &Names::new(&run.spec.prefix))?;
        let mut heard = Vec::new();
        let consumers = [Stage::Metrics, Stage::Infer, Stage::Assemble];
        for side in [Side::Far, Side::Near] {
            let here: Vec<Stage> = consumers
                .into_iter()
                .filter(|s| run.spec.placement.side(*s) == side)
                .collect();
            for s in &here {
                run.start_stage(*s)?;
            }
            run.wait_announced(&ready, &here, &mut heard)?;
        }
        let t0 = Instant::now();
        run.start_stage(Stage::Replay)?;
        run.wait_exit("replay", t0)?;
        let ended = Instant::now();
        for name in ["assemble", "infer", "metrics"] {
            run.wait_exit(name, ended)?;
        }
        let wall = t0.elapsed();
        for side in ["near", "far"] {
            let name = format!("link-{side}");
            let pid = run.child(&name).id() as i32;
            send_signal(pid, libc::SIGTERM);
            run.wait_exit(&name, Instant::now())?;
        }
        Ok(SplitOutcome { wall })
    }

    /// Waits for `name` to exit, successfully, within the timeout from `since`.
    fn wait_exit(&mut self, name: &str, since: Instant) -> Result<(), SplitError> {
        let timeout = self.spec.timeout;
        let log = self.log(name);
        let child = self.child(name);
        loop {
            if let Some(status) = child.try_wait().map_err(|source| SplitError::Spawn {
                program: name.to_string(),
                source,
            })? {
                return if status.success() {
                    Ok(())
                } else {
                    Err(SplitError::Exit {
                        name: name.to_string(),
                        status,
                        log,
                    })
                };
            }
            if since.elapsed() > timeout {
                return Err(SplitError::Stuck {
                    name: name.to_string(),
                    timeout,
                    log,
                });
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// A port on 127.0.0.1 that nobody listens on now (the kernel's pick, released at once).
pub fn free_loopback_port() -> std::io::Result<u16> {
    std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()
        .map(|a| a.port())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_channels_between_domains_cross() {
        assert_eq!(
            Placement::INFER_FAR.crossing(),
            [Channel::Windows, Channel::Predictions, Channel::Stats]
        );
        assert_eq!(
            Placement::INFER_AND_METRICS_FAR.crossing(),
            [
                Channel::Frames,
                Channel::Windows,
                Channel::Stats,
                Channel::Acks
            ]
        );
        let local = Placement {
            assemble: Side::Near,
            infer: Side::Near,
            metrics: Side::Near,
        };
        assert!(local.crossing().is_empty());
    }
}
