//! `kigan-bench infer`: latency of one generator forward call (upload, encode, pool,
//! decode K samples, read back), on a synthetic intersection scene.
//!
//! Weights are random (initialisation), which costs exactly what trained weights cost.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use burn::tensor::backend::Backend;
use clap::{Args, ValueEnum};
use kigan_model::MatmulPrecision;
use kigan_model::{HostBatch, KiGan, KiGanConfig, PairwiseMode, Pooling, SceneBatch, sample_noise};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// Arguments of `kigan-bench infer`.
#[derive(Debug, Args)]
pub struct InferArgs {
    /// Agents per scene.
    #[arg(long, default_value_t = 32)]
    agents: usize,
    /// Samples per agent.
    #[arg(long, default_value_t = 20)]
    k: usize,
    /// Scenes per forward call (latency is reported per call).
    #[arg(long, default_value_t = 1)]
    scenes: usize,
    /// Pool once after encoding, or at every decoder step.
    #[arg(long, value_enum, default_value_t = PoolWhen::Once)]
    pool: PoolWhen,
    /// Interaction module.
    #[arg(long, value_enum, default_value_t = PoolKind::Vap)]
    pooling: PoolKind,
    /// Backend.
    #[arg(long, value_enum, default_value_t = DeviceKind::Cpu)]
    device: DeviceKind,
    /// Timed iterations.
    #[arg(long, default_value_t = 50)]
    iters: usize,
    /// Untimed warm-up iterations.
    #[arg(long, default_value_t = 3)]
    warmup: usize,
    /// Use `KiGanConfig::small()` instead of the full default configuration.
    #[arg(long)]
    small: bool,
    /// Compute pairwise pooling terms directly instead of factored.
    #[arg(long)]
    direct: bool,
    /// Do not fold the decoder's linear chain into the recurrence.
    #[arg(long)]
    no_fold: bool,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
    /// Threads per forward call on a CPU backend (`KiGanConfig::cpu_threads`):
    /// 0 = the CPUs this process may use, 1 = single-threaded.
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Tune glibc's allocator for inference first (`kigan_model::nn::tune_allocator`).
    #[arg(long)]
    malloc_tune: bool,
    /// Stop timing after this many seconds of timed calls (at least 3 calls).
    #[arg(long)]
    budget_s: Option<f64>,
    /// Also time the stages of one call separately (agent encoder, traffic encoder,
    /// pooling, context MLP, decoder) and print their thread-CPU p50s.
    #[arg(long)]
    breakdown: bool,
    /// Before timing, compare this backend's forecasts with ndarray's for the same
    /// weights, batch and noise (`agree_max_rel` in the output); the command still
    /// times the backend and then exits with an error if `max_rel` is above 1e-4.
    #[arg(long)]
    agree: bool,
    /// Matrix products on the GPU: `exact` (f32-accurate: the f32 kernel of
    /// `kigan_model::kernels`, or without it the TF32 split of `kigan_model::precision`)
    /// or `native` (Burn's own, TF32 tensor cores where its autotuner picks them). The
    /// CPU backends are exact either way.
    #[arg(long, default_value = "exact")]
    matmul: MatmulPrecision,
    /// Count the kernel launches of a call (CUDA): cubecl logs every launch to this
    /// file, and `launches_per_call` is the number logged during the timed calls
    /// over their count. The logging costs host time: take latency from a run
    /// without it.
    #[arg(long, value_name = "FILE")]
    launch_log: Option<PathBuf>,
    /// The hand-written GPU kernels to use (`kigan_model::kernels`): the LSTM cell
    /// update and the f32 matmul, one of them, or none (the plain tensor program).
    #[arg(long, value_enum, default_value_t = Kernels::All)]
    kernels: Kernels,
    /// VAP-Net pools over each agent's N nearest agents instead of all
    /// (`KiGanConfig::pool_neighbours`; 0 = all).
    #[arg(long, default_value_t = 0)]
    neighbours: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Kernels {
    All,
    None,
    Lstm,
    Matmul,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum PoolWhen {
    Once,
    Every,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum PoolKind {
    Vap,
    SocialGan,
    SocialLstm,
    None,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum DeviceKind {
    /// burn-ndarray (the default CPU backend).
    Cpu,
    /// burn-flex CPU backend (build with `--features flex`).
    Flex,
    /// CUDA (build with `--features cuda`).
    Cuda,
}

/// A synthetic intersection: agents spread over 60 m × 60 m, straight-line motion with
/// mild acceleration, 0.1 s frames, mixed classes, a phase change mid-window.
fn scene(scenes: usize, agents: usize, obs_len: usize, seed: u64) -> HostBatch {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut h = HostBatch::zeroed(scenes, agents, obs_len);
    for b in 0..scenes {
        for t in 0..obs_len {
            h.phase[b * obs_len + t] = if t < obs_len / 2 { 1 } else { 2 };
        }
        for a in 0..agents {
            let slot = b * agents + a;
            let (x0, y0): (f32, f32) =
                (rng.random_range(-30.0..30.0), rng.random_range(-30.0..30.0));
            let (vx, vy): (f32, f32) =
                (rng.random_range(-10.0..10.0), rng.random_range(-10.0..10.0));
            let (ax, ay): (f32, f32) = (rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
            for t in 0..obs_len {
                let s = t as f32 * 0.1;
                let i = slot * obs_len + t;
                h.obs_xy[i * 2] = x0 + vx * s + 0.5 * ax * s * s;
                h.obs_xy[i * 2 + 1] = y0 + vy * s + 0.5 * ay * s * s;
                h.obs_motion[i * 4..i * 4 + 4].copy_from_slice(&[vx + ax * s, vy + ay * s, ax, ay]);
            }
            h.class[slot] = (a % 7) as i64;
            h.size[slot * 2..slot * 2 + 2].copy_from_slice(&[4.5, 1.8]);
            h.mask[slot] = 1.0;
        }
    }
    h
}

/// CPU time this thread has run (Linux `/proc/thread-self/schedstat`, ns), if known.
/// Unlike wall time it does not grow when other processes take the cores, so it is the
/// figure to compare on a shared machine (it misses work done on other threads).
fn thread_cpu_ns() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    text.split_whitespace().next()?.parse().ok()
}

/// CPU time of the whole process, all threads (`CLOCK_PROCESS_CPUTIME_ID`, ns).
fn process_cpu_ns() -> Option<u64> {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec for the duration of the call.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    (rc == 0).then(|| ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64)
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = (q * (sorted.len() - 1) as f64).round() as usize;
    sorted[rank.min(sorted.len() - 1)]
}

/// ndarray against `B` on the benchmark's own batch: `(max_rel, max_abs, values)`.
fn agreement<B: Backend>(
    args: &InferArgs,
    config: &KiGanConfig,
    device: &B::Device,
) -> anyhow::Result<(f32, f32, usize)> {
    let host = scene(args.scenes, args.agents, config.obs_len, 43);
    let r = kigan_model::backend_agreement::<burn::backend::NdArray, B>(
        config,
        &host,
        args.k,
        5,
        &Default::default(),
        device,
    )
    .context("backend agreement")?;
    Ok((r.max_rel, r.max_abs, r.values))
}

fn bench<B: Backend>(
    args: &InferArgs,
    config: &KiGanConfig,
    device: &B::Device,
    device_name: &str,
) -> anyhow::Result<()> {
    let agree = if args.agree {
        Some(agreement::<B>(args, config, device)?)
    } else {
        None
    };
    let model: KiGan<B> = config.init(device).context("building the model")?;
    let host = scene(args.scenes, args.agents, config.obs_len, 42);
    let mut rng = StdRng::seed_from_u64(7);
    let mut once = || -> anyhow::Result<(f64, Option<f64>, Option<f64>)> {
        let cpu0 = thread_cpu_ns();
        let pcpu0 = process_cpu_ns();
        let start = Instant::now();
        let batch = SceneBatch::<B>::from_host(&host, device)?;
        let noise = sample_noise(
            [args.k, args.scenes, args.agents, config.noise_dim],
            &mut rng,
            device,
        );
        let out = model.forward(&batch, noise)?;
        let positions: Vec<f32> = out
            .positions
            .into_data()
            .to_vec()
            .map_err(|e| anyhow::anyhow!("readback: {e:?}"))?;
        let elapsed = start.elapsed().as_secs_f64() * 1e3;
        let cpu = cpu0
            .zip(thread_cpu_ns())
            .map(|(a, b)| b.saturating_sub(a) as f64 / 1e6);
        let pcpu = pcpu0
            .zip(process_cpu_ns())
            .map(|(a, b)| b.saturating_sub(a) as f64 / 1e6);
        if positions.iter().any(|v| !v.is_finite()) {
            bail!("non-finite forecast");
        }
        Ok((elapsed, cpu, pcpu))
    };
    for _ in 0..args.warmup {
        once()?;
    }
    let launches_before = args
        .launch_log
        .as_deref()
        .map(logged_launches)
        .transpose()?;
    let mut times = Vec::with_capacity(args.iters);
    let mut cpu_times = Vec::with_capacity(args.iters);
    let mut pcpu_times = Vec::with_capacity(args.iters);
    let timed = Instant::now();
    for i in 0..args.iters {
        if let Some(budget) = args.budget_s
            && i >= 3
            && timed.elapsed().as_secs_f64() > budget
        {
            break;
        }
        let (wall, cpu, pcpu) = once()?;
        times.push(wall);
        cpu_times.extend(cpu);
        pcpu_times.extend(pcpu);
    }
    let iters = times.len();
    let launches_per_call = match (&args.launch_log, launches_before) {
        (Some(path), Some(before)) => {
            let after = logged_launches(path)?;
            Some(after.saturating_sub(before) as f64 / iters.max(1) as f64)
        }
        _ => None,
    };
    times.sort_by(f64::total_cmp);
    cpu_times.sort_by(f64::total_cmp);
    pcpu_times.sort_by(f64::total_cmp);
    let cpu_p50 = (!cpu_times.is_empty()).then(|| percentile(&cpu_times, 0.5));
    let pcpu_p50 = (!pcpu_times.is_empty()).then(|| percentile(&pcpu_times, 0.5));
    let threads = kigan_model::nn::cpu_threads::<B>(config.cpu_threads, device);
    let (p50, p99) = (percentile(&times, 0.5), percentile(&times, 0.99));
    let mean = times.iter().sum::<f64>() / times.len().max(1) as f64;
    let params = burn::module::Module::num_params(&model);
    let breakdown = if args.breakdown {
        Some(stage_breakdown::<B>(args, config, &model, &host, device)?)
    } else {
        None
    };
    let pool = match args.pool {
        PoolWhen::Once => "once",
        PoolWhen::Every => "every",
    };
    if args.json {
        let report = serde_json::json!({
            "p50_ms": p50,
            "p99_ms": p99,
            "mean_ms": mean,
            "thread_cpu_p50_ms": cpu_p50,
            "process_cpu_p50_ms": pcpu_p50,
            "threads": threads,
            "malloc_tune": args.malloc_tune,
            "min_ms": times.first(),
            "max_ms": times.last(),
            "agents": args.agents,
            "k": args.k,
            "scenes": args.scenes,
            "pool": pool,
            "pooling": format!("{:?}", config.pooling),
            "pairwise": format!("{:?}", config.pairwise),
            "fold_decoder": config.fold_decoder,
            "device": device_name,
            "gpu": (args.device == DeviceKind::Cuda).then(kigan_bench::machine::gpu_name).flatten(),
            "launches_per_call": launches_per_call,
            "kernels": format!("{:?}", args.kernels).to_lowercase(),
            "neighbours": args.neighbours,
            "iters": iters,
            "config": if args.small { "small" } else { "default" },
            "params": params,
            "agree_max_rel": agree.map(|a| a.0),
            "agree_max_abs_m": agree.map(|a| a.1),
            "agree_values": agree.map(|a| a.2),
            "matmul": kigan_model::matmul_precision::<B>().as_str(),
            "breakdown_wall_p50_ms": breakdown.as_ref().map(|b| b.iter().map(|(n, v)| (n.to_string(), serde_json::json!(v))).collect::<serde_json::Map<_, _>>()),
        });
        println!("{report}");
    } else {
        println!(
            "infer device={device_name} config={} pooling={:?} pool={pool} pairwise={:?} fold={} threads={threads} malloc_tune={} scenes={} agents={} k={} iters={iters} params={params}",
            if args.small { "small" } else { "default" },
            config.pooling,
            config.pairwise,
            config.fold_decoder,
            args.malloc_tune,
            args.scenes,
            args.agents,
            args.k,
        );
        let cpu = cpu_p50.map_or_else(|| "n/a".to_string(), |c| format!("{c:.3}"));
        let pcpu = pcpu_p50.map_or_else(|| "n/a".to_string(), |c| format!("{c:.3}"));
        println!(
            "p50_ms={p50:.3} p99_ms={p99:.3} mean_ms={mean:.3} thread_cpu_p50_ms={cpu} process_cpu_p50_ms={pcpu}"
        );
        if let Some(n) = launches_per_call {
            println!("kernel launches per call: {n:.1}");
        }
        if let Some(b) = &breakdown {
            let parts: Vec<String> = b.iter().map(|(n, v)| format!("{n}={v:.3}")).collect();
            println!("breakdown wall_p50_ms: {}", parts.join(" "));
        }
        if let Some((rel, abs, n)) = agree {
            println!(
                "vs ndarray (matmul={}): max_rel={rel:.2e} max_abs={abs:.2e} m over {n} values",
                kigan_model::matmul_precision::<B>()
            );
        }
    }
    if let Some((rel, abs, n)) = agree
        && rel > 1e-4
    {
        bail!(
            "backends disagree: max relative error {rel} (max abs {abs} m) over {n} values (matmul={})",
            kigan_model::matmul_precision::<B>()
        );
    }
    Ok(())
}

/// Kernel launches logged so far in cubecl's log `path` (its "Executing …" lines),
/// once the asynchronous logger has caught up (it writes and flushes each line).
fn logged_launches(path: &Path) -> anyhow::Result<u64> {
    let count = || -> anyhow::Result<u64> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading the launch log {}", path.display()))?;
        Ok(text.lines().filter(|l| l.starts_with("Executing")).count() as u64)
    };
    // The logger drains a channel on its own task: wait until two readings agree.
    let mut last = count()?;
    loop {
        std::thread::sleep(Duration::from_millis(200));
        let now = count()?;
        if now == last {
            return Ok(now);
        }
        last = now;
    }
}

/// Wall p50 (ms) of each stage of a forward call, each stage timed on its own
/// with its inputs computed beforehand (so the stages do not sum exactly to a call).
fn stage_breakdown<B: Backend>(
    args: &InferArgs,
    config: &KiGanConfig,
    model: &KiGan<B>,
    host: &HostBatch,
    device: &B::Device,
) -> anyhow::Result<Vec<(&'static str, f64)>> {
    use burn::tensor::Tensor;
    use kigan_model::pooling::PoolInput;
    let batch = SceneBatch::<B>::from_host(host, device)?;
    let mut rng = StdRng::seed_from_u64(7);
    let noise = sample_noise(
        [args.k, args.scenes, args.agents, config.noise_dim],
        &mut rng,
        device,
    );
    let sync = |t: Tensor<B, 3>| {
        let _ = t.into_data();
    };
    let iters = args.iters.max(5);
    let time = |f: &mut dyn FnMut()| -> f64 {
        f();
        let mut v: Vec<f64> = (0..iters)
            .map(|_| {
                let t0 = Instant::now();
                f();
                t0.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        v.sort_by(f64::total_cmp);
        percentile(&v, 0.5)
    };
    let combined = model.encoder.forward(
        batch.displacements(),
        batch.obs_motion.clone(),
        batch.class.clone(),
        batch.size.clone(),
    );
    let mut out = Vec::new();
    out.push((
        "agent_encoder",
        time(&mut || {
            sync(model.encoder.forward(
                batch.displacements(),
                batch.obs_motion.clone(),
                batch.class.clone(),
                batch.size.clone(),
            ))
        }),
    ));
    if let Some(t) = &model.traffic {
        out.push((
            "traffic",
            time(&mut || {
                let _ = t.forward(batch.phase.clone()).into_data();
            }),
        ));
    }
    if let Some(pool) = &model.pool {
        let input = PoolInput {
            pos: batch.last_xy(),
            vel: batch.last_velocity(),
            hidden: combined.clone(),
            mask: batch.mask.clone(),
        };
        out.push((
            "pool",
            time(&mut || sync(pool.forward(input.clone()).pooled)),
        ));
    }
    {
        // The context MLP over [pool ; combined ; traffic] on its own.
        let [b, a, c] = combined.dims();
        let width = model
            .context
            .layers
            .first()
            .map_or(c, |l| l.weight.dims()[0]);
        let input = Tensor::<B, 3>::ones([b, a, width], device).mul_scalar(0.1);
        out.push((
            "context_mlp",
            time(&mut || sync(model.context.forward(input.clone()))),
        ));
    }
    let encoded = model.encode(&batch);
    out.push((
        "encode_total",
        time(&mut || sync(model.encode(&batch).context)),
    ));
    out.push((
        "decode",
        time(&mut || {
            let _ = model
                .decode(&encoded, noise.clone())
                .map(|o| o.positions.into_data());
        }),
    ));
    Ok(out)
}

/// Runs the benchmark.
pub fn run(args: &InferArgs) -> anyhow::Result<()> {
    if args.agents == 0 || args.k == 0 || args.scenes == 0 || args.iters == 0 {
        bail!("--agents, --k, --scenes and --iters must be positive");
    }
    let base = if args.small {
        KiGanConfig::small()
    } else {
        KiGanConfig::new()
    };
    let config = base
        .with_pool_every_step(args.pool == PoolWhen::Every)
        .with_pooling(match args.pooling {
            PoolKind::Vap => Pooling::Vap,
            PoolKind::SocialGan => Pooling::SocialGan,
            PoolKind::SocialLstm => Pooling::SocialLstm,
            PoolKind::None => Pooling::None,
        })
        .with_pairwise(if args.direct {
            PairwiseMode::Direct
        } else {
            PairwiseMode::Factored
        })
        .with_fold_decoder(!args.no_fold)
        .with_cpu_threads(args.threads)
        .with_pool_neighbours(args.neighbours);
    kigan_model::kernels::set_enabled(
        matches!(args.kernels, Kernels::All | Kernels::Lstm),
        matches!(args.kernels, Kernels::All | Kernels::Matmul),
    );
    if args.launch_log.is_some() && args.device != DeviceKind::Cuda {
        bail!("--launch-log counts CUDA kernel launches: it needs --device cuda");
    }
    if args.malloc_tune && !kigan_model::nn::tune_allocator() {
        bail!("--malloc-tune: mallopt refused a setting (or not glibc)");
    }
    match args.device {
        DeviceKind::Cpu => {
            bench::<burn::backend::NdArray>(args, &config, &Default::default(), "cpu-ndarray")
        }
        DeviceKind::Flex => run_flex(args, &config),
        DeviceKind::Cuda => run_cuda(args, &config),
    }
}

#[cfg(feature = "flex")]
fn run_flex(args: &InferArgs, config: &KiGanConfig) -> anyhow::Result<()> {
    bench::<burn::backend::Flex>(args, config, &Default::default(), "cpu-flex")
}

#[cfg(not(feature = "flex"))]
fn run_flex(_: &InferArgs, _: &KiGanConfig) -> anyhow::Result<()> {
    bail!("this kigan-bench was built without burn-flex; rebuild with `--features flex`")
}

#[cfg(feature = "cuda")]
fn run_cuda(args: &InferArgs, config: &KiGanConfig) -> anyhow::Result<()> {
    if let Some(path) = &args.launch_log {
        use burn_cubecl::cubecl::config::{
            CubeClRuntimeConfig, RuntimeConfig, profiling::ProfilingLogLevel,
        };
        // Before the device is first used: cubecl reads its configuration once.
        std::fs::write(path, "")
            .with_context(|| format!("creating the launch log {}", path.display()))?;
        let mut cubecl = CubeClRuntimeConfig::default();
        cubecl.profiling.logger.level = ProfilingLogLevel::Minimal;
        cubecl.profiling.logger.file = Some(path.clone());
        CubeClRuntimeConfig::set(cubecl);
    }
    kigan_model::set_matmul_precision::<burn::backend::Cuda>(args.matmul);
    bench::<burn::backend::Cuda>(args, config, &Default::default(), "cuda")
}

#[cfg(not(feature = "cuda"))]
fn run_cuda(_: &InferArgs, _: &KiGanConfig) -> anyhow::Result<()> {
    bail!("this kigan-bench was built without CUDA; rebuild with `--features cuda`")
}
