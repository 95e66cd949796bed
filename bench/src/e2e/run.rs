//! Running things: the `kigan` subprocesses (synth, inspect, the checkpoint of an
//! untrained model, one `kigan run` pinned to its cores), their logs and their CPU.

use super::*;

use kigan_pipeline::process::{children_cpu, send_signal};

pub(super) fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git")
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stderr(Stdio::null())
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_owned())
}

pub(super) fn quote(a: &str) -> String {
    if a.is_empty() || a.contains(|c: char| c.is_whitespace() || "'\"$\\".contains(c)) {
        format!("'{}'", a.replace('\'', r"'\''"))
    } else {
        a.to_owned()
    }
}

pub(crate) fn command_line() -> String {
    std::env::args()
        .map(|a| quote(&a))
        .collect::<Vec<_>>()
        .join(" ")
}

pub(crate) fn show_command(cmd: &Command) -> String {
    std::iter::once(cmd.get_program())
        .chain(cmd.get_args())
        .map(|a| quote(&a.to_string_lossy()))
        .collect::<Vec<_>>()
        .join(" ")
}

/// The last `lines` lines of a log file.
pub(super) fn tail(path: &Path, lines: usize) -> String {
    match std::fs::read(path) {
        Ok(b) => {
            let s = String::from_utf8_lossy(&b);
            let v: Vec<&str> = s.lines().collect();
            v[v.len().saturating_sub(lines)..].join("\n")
        }
        Err(e) => format!("(cannot read {}: {e})", path.display()),
    }
}

/// `1` → "1", `2.5` → "2.5": for folder names.
pub(super) fn num_name(x: f64) -> String {
    format!("{x}")
}

/// Runs a helper command to completion, its output into `log`; an error names the
/// command and the log's tail.
pub(super) fn run_logged(mut cmd: Command, log: &Path) -> Result<()> {
    let shown = show_command(&cmd);
    let f = File::create(log).with_context(|| format!("cannot create {}", log.display()))?;
    let f2 = f
        .try_clone()
        .with_context(|| format!("cannot reopen {}", log.display()))?;
    let status = cmd
        .stdin(Stdio::null())
        .stdout(f)
        .stderr(f2)
        .status()
        .with_context(|| format!("cannot start `{shown}`"))?;
    if !status.success() {
        bail!(
            "`{shown}` failed ({status}); last lines of {}:\n{}",
            log.display(),
            tail(log, 30)
        );
    }
    Ok(())
}

pub(crate) fn sibling_exe(name: &str, given: &Option<PathBuf>) -> Result<PathBuf> {
    let p = match given {
        Some(p) => p.clone(),
        None => std::env::current_exe()
            .context("cannot find the kigan-bench executable")?
            .with_file_name(name),
    };
    ensure!(
        p.is_file(),
        "{} not found at {} (build it: cargo build --release -p {} --bin {name}, or pass --{name})",
        name,
        p.display(),
        if name == "kigan" {
            "kigan"
        } else {
            "kigan-trainer"
        }
    );
    Ok(p)
}

/// The workspace's cache folder for the bench.
pub(crate) fn default_cache() -> PathBuf {
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR"));
    match manifest.parent() {
        Some(root) if root.join("Cargo.toml").is_file() => root.join("cache").join("bench"),
        _ => PathBuf::from("cache").join("bench"),
    }
}

pub(super) struct Ctx {
    pub(super) kigan: PathBuf,
    pub(super) cache: PathBuf,
    pub(super) logs: PathBuf,
}

/// A generated recording in the cache, made once: the main job's cache
/// ([`kigan_pipeline::cache::recording`]), so both name and build a recipe alike.
pub(super) fn synth(ctx: &Ctx, density: f64, minutes: f64, seed: u64) -> Result<PathBuf> {
    let recipe = Recipe {
        seed,
        minutes,
        density,
        drone: false,
    };
    eprintln!("e2e: recording {} …", recipe.folder());
    let (dir, made) = cache::recording(&ctx.cache, recipe)
        .with_context(|| format!("cannot generate the recording {}", recipe.folder()))?;
    eprintln!(
        "e2e: {} {}",
        if made { "generated" } else { "reusing" },
        dir.display()
    );
    Ok(dir)
}

pub(super) fn inspect(ctx: &Ctx, recording: &Path) -> Result<RecordingInfo> {
    let mut cmd = Command::new(&ctx.kigan);
    cmd.arg("inspect").arg(recording).arg("--json");
    let shown = show_command(&cmd);
    let out = cmd
        .stdin(Stdio::null())
        .output()
        .with_context(|| format!("cannot start `{shown}`"))?;
    if !out.status.success() {
        bail!(
            "`{shown}` failed ({}):\n{}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
    }
    /// The part of `kigan inspect --json` this bench uses.
    #[derive(Deserialize)]
    struct Inspected {
        frames: u64,
        duration_s: f64,
        rows: u64,
        #[serde(default)]
        tracks: u64,
    }
    let Inspected {
        frames,
        duration_s,
        rows,
        tracks,
    } = serde_json::from_slice(&out.stdout)
        .with_context(|| format!("`{shown}` did not print the inspect report"))?;
    Ok(RecordingInfo {
        frames,
        duration_s,
        rows,
        tracks,
        agents_per_frame: if frames > 0 {
            rows as f64 / frames as f64
        } else {
            0.0
        },
        frame_hz: if duration_s > 0.0 {
            frames as f64 / duration_s
        } else {
            0.0
        },
    })
}

/// The checkpoint directory the model needs (made here for untrained-*), or None for cv.
pub(super) fn prepare_model(
    args: &E2eArgs,
    ctx: &Ctx,
    model: &Model,
    recording: &Path,
) -> Result<Option<PathBuf>> {
    let (small, dir) = match model {
        Model::Cv => return Ok(None),
        Model::Checkpoint(p) => {
            ensure!(p.exists(), "checkpoint {} does not exist", p.display());
            return Ok(Some(p.clone()));
        }
        Model::UntrainedFull => (false, ctx.cache.join("ckpt-full")),
        Model::UntrainedSmall => (true, ctx.cache.join("ckpt-small")),
    };
    if dir.join("latest").is_file() {
        eprintln!("e2e: reusing checkpoint {}", dir.display());
        return Ok(Some(dir));
    }
    let train = sibling_exe("kigan-train", &args.kigan_train)?;
    let _ = std::fs::remove_dir_all(&dir);
    eprintln!(
        "e2e: making an untrained {} checkpoint in {} (one training step) …",
        if small { "small" } else { "full-size" },
        dir.display()
    );
    let mut cmd = Command::new(train);
    cmd.arg("--data")
        .arg(recording)
        .arg("--out")
        .arg(&dir)
        .args(["--max-steps", "1", "--val-windows", "8", "--no-progress"]);
    if small {
        cmd.arg("--small");
    }
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "ckpt".into());
    run_logged(cmd, &ctx.logs.join(format!("{name}.train.log")))?;
    ensure!(
        dir.join("latest").is_file(),
        "kigan-train finished but wrote no `latest` pointer in {}",
        dir.display()
    );
    Ok(Some(dir))
}

/// Whether `kigan run` takes `--checkpoint` (the launcher may not have it yet).
pub(super) fn run_has_checkpoint(kigan: &Path) -> bool {
    Command::new(kigan)
        .args(["run", "--help"])
        .stdin(Stdio::null())
        .stderr(Stdio::null())
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).contains("--checkpoint"))
        .unwrap_or(false)
}

pub(super) fn check_cores_allowed(cores: &Cores) -> Result<()> {
    let allowed = kigan_pipeline::process::allowed_cpus().context("sched_getaffinity")?;
    for c in &cores.0 {
        ensure!(
            allowed.contains(c),
            "--cores {cores}: CPU {c} is not available to this process (allowed: {})",
            Cores(allowed.clone())
        );
    }
    Ok(())
}

/// Sets the CPU affinity of the child before exec, so that the launcher and every stage
/// it starts run on `cores` only.
pub(super) fn pin(cmd: &mut Command, cores: &Cores) -> Result<()> {
    kigan_pipeline::process::pin(cmd, &cores.0).context("--cores")
}

/// Waits for the child, killing it (SIGTERM, then SIGKILL) past `timeout`.
pub(super) fn wait_with_timeout(
    child: &mut std::process::Child,
    timeout: Duration,
) -> Result<ExitStatus> {
    let start = Instant::now();
    let mut termed: Option<Instant> = None;
    loop {
        if let Some(st) = child.try_wait().context("cannot wait for kigan run")? {
            if termed.is_some() {
                bail!(
                    "kigan run exceeded --timeout-s {:.0} and was stopped ({st})",
                    timeout.as_secs_f64()
                );
            }
            return Ok(st);
        }
        match termed {
            None if start.elapsed() > timeout => {
                eprintln!("e2e: run exceeded {timeout:?}; sending SIGTERM");
                send_signal(child.id() as i32, libc::SIGTERM);
                termed = Some(Instant::now());
            }
            Some(t) if t.elapsed() > KILL_GRACE => {
                let _ = child.kill();
            }
            _ => {}
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

pub(super) fn one_run(
    args: &E2eArgs,
    ctx: &Ctx,
    n: usize,
    plan: &Plan,
    info: &RecordingInfo,
    checkpoint: Option<&Path>,
) -> Result<RunEntry> {
    let pid = std::process::id();
    let model = &plan.model;
    let label = format!(
        "{}-{}-k{}-{}",
        match plan.density {
            Some(d) => format!("d{}", num_name(d)),
            None => plan
                .recording
                .file_name()
                .map(|f| f.to_string_lossy().into_owned())
                .unwrap_or_else(|| "data".into()),
        },
        match plan.speed {
            Speed::Max => "max".to_owned(),
            Speed::Factor(x) => format!("{x}x"),
        },
        args.k,
        model.tag()
    );
    let runs = ctx.cache.join("runs");
    std::fs::create_dir_all(&runs).with_context(|| format!("cannot create {}", runs.display()))?;
    let report = runs.join(format!("{pid}-{n}-{label}.json"));
    let log = ctx.logs.join(format!("{pid}-{n}-{label}.run.log"));
    let _ = std::fs::remove_file(&report);

    let mut cmd = Command::new(&ctx.kigan);
    cmd.arg("run")
        .arg("--data")
        .arg(&plan.recording)
        .arg("--lossless")
        .args(["--speed", &plan.speed.to_string()])
        .args(["--k", &args.k.to_string()])
        .arg("--report")
        .arg(&report)
        .args(["--prefix", &format!("kigan-bench/{pid}/{n}")]);
    if let Some(b) = args.max_batch {
        cmd.args(["--max-batch", &b.to_string()]);
    }
    if let Some(c) = checkpoint {
        cmd.arg("--checkpoint").arg(c);
    }
    if let Some(d) = &args.device {
        cmd.args(["--device", d]);
    }
    if let Some(cores) = &args.cores {
        pin(&mut cmd, cores)?;
    }
    let shown = format!(
        "{}{}",
        match &args.cores {
            Some(c) => format!("taskset -c {c} "),
            None => String::new(),
        },
        show_command(&cmd)
    );
    eprintln!("e2e: [{n}] {shown}");
    let out = File::create(&log).with_context(|| format!("cannot create {}", log.display()))?;
    let loadavg_before = read_trim("/proc/loadavg");
    let (u0, s0) = children_cpu();
    let t = Instant::now();
    let mut child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(out)
        .spawn()
        .with_context(|| format!("cannot start `{shown}`"))?;
    let status = wait_with_timeout(&mut child, Duration::from_secs_f64(args.timeout_s.max(1.0)))
        .with_context(|| format!("`{shown}`; log tail:\n{}", tail(&log, 30)))?;
    let wall_s = t.elapsed().as_secs_f64();
    let (u1, s1) = children_cpu();
    let loadavg_after = read_trim("/proc/loadavg");
    if !status.success() {
        bail!(
            "`{shown}` failed ({status}); last lines of its stderr ({}):\n{}",
            log.display(),
            tail(&log, 30)
        );
    }
    let text = std::fs::read_to_string(&report).with_context(|| {
        format!(
            "`{shown}` exited 0 but its report {} cannot be read",
            report.display()
        )
    })?;
    let rates = rates_from_report(&text).with_context(|| format!("report {}", report.display()))?;
    let mut warnings = Vec::new();
    if !rates.complete {
        warnings.push("the run did not complete (an input did not reach its end)".to_owned());
    }
    if rates.dropped > 0 {
        warnings.push(format!(
            "{} payloads dropped in a lossless run",
            rates.dropped
        ));
    }
    let cv_only = !rates.model_versions.is_empty() && rates.model_versions.iter().all(|v| v == "0");
    if !model.is_cv() && cv_only {
        warnings.push(
            "only model version 0 (constant velocity) was served although a checkpoint was asked for"
                .to_owned(),
        );
    }
    let (user_s, sys_s) = ((u1 - u0).max(0.0), (s1 - s0).max(0.0));
    Ok(RunEntry {
        label,
        recording: plan.recording.display().to_string(),
        density: plan.density,
        minutes: plan.minutes,
        recording_info: info.clone(),
        agents_per_frame: info.agents_per_frame,
        speed: plan.speed.to_string(),
        k: args.k,
        model: model.name(),
        checkpoint: checkpoint.map(|c| c.display().to_string()),
        cores: args.cores.as_ref().map(|c| c.0.clone()),
        device: args.device.clone().unwrap_or_else(|| "cpu".into()),
        command: shown,
        invocation: command_line(),
        commit: git(&["rev-parse", "--short", "HEAD"]),
        loadavg_before,
        loadavg_after,
        realtime_factor: if info.frame_hz > 0.0 {
            rates.frames_per_s / info.frame_hz
        } else {
            0.0
        },
        rates,
        cpu_tree: TreeCpu {
            user_s,
            sys_s,
            cores_busy: if wall_s > 0.0 {
                (user_s + sys_s) / wall_s
            } else {
                0.0
            },
        },
        wall_s,
        report: report.display().to_string(),
        log: log.display().to_string(),
        warnings,
    })
}
