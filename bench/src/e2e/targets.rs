//! Judging the runs against the targets (latency at SinD density on the target cores,
//! throughput at max speed).

use super::*;

/// Whether a run is on the 2 cores of the target: pinned to 2, or unpinned on a
/// 2-CPU machine.
pub(super) fn on_target_cores(r: &RunEntry, m: &MachineInfo) -> bool {
    match &r.cores {
        Some(c) => c.len() == TARGET_CORES,
        None => m.nproc == TARGET_CORES,
    }
}

/// SinD density: density 1 of the generator, or a real recording.
pub(super) fn at_sind_density(r: &RunEntry) -> bool {
    r.density.is_none_or(|d| (d - 1.0).abs() < 1e-9)
}

pub(super) fn evaluate(runs: &[RunEntry], m: &MachineInfo) -> Vec<Target> {
    let name = format!(
        "end to end at SinD density keeps up with 10 Hz real time on {TARGET_CORES} cores with \
         K = {TARGET_K} (p99 ≤ {TARGET_P99_MS} ms)"
    );
    let eligible: Vec<&RunEntry> = runs
        .iter()
        .filter(|r| {
            r.device == "cpu" && at_sind_density(r) && r.k == TARGET_K && on_target_cores(r, m)
        })
        .collect();
    let mut out = Vec::new();
    if eligible.is_empty() {
        out.push(Target {
            target: name.clone(),
            model: None,
            verdict: "not evaluated".into(),
            why: format!("no run at SinD density with K = {TARGET_K} on {TARGET_CORES} cores"),
        });
    }
    let mut models: Vec<&str> = Vec::new();
    for r in &eligible {
        if !models.contains(&r.model.as_str()) {
            models.push(&r.model);
        }
    }
    for model in models {
        let mine: Vec<&&RunEntry> = eligible.iter().filter(|r| r.model == model).collect();
        let max: Vec<&&&RunEntry> = mine.iter().filter(|r| r.speed == "max").collect();
        let paced: Vec<&&&RunEntry> = mine.iter().filter(|r| r.speed == "1").collect();
        let mut why = Vec::new();
        let mut verdicts = Vec::new();
        for r in &max {
            let ok = r.realtime_factor >= 1.0 && r.rates.dropped == 0;
            verdicts.push(ok);
            why.push(format!(
                "throughput ({}, max speed): {:.1} frames/s against {:.1} Hz = {:.1}× real time{} → {}",
                r.label,
                r.rates.frames_per_s,
                r.recording_info.frame_hz,
                r.realtime_factor,
                if r.rates.dropped > 0 {
                    format!(", {} dropped", r.rates.dropped)
                } else {
                    String::new()
                },
                if ok { "keeps up" } else { "falls behind" }
            ));
        }
        for r in &paced {
            let ok = r.rates.latency_ms.p99 <= TARGET_P99_MS && r.rates.dropped == 0;
            verdicts.push(ok);
            why.push(format!(
                "latency ({}, 1× real time): end-to-end p99 {:.1} ms (p50 {:.1}), dropped {} → {}",
                r.label,
                r.rates.latency_ms.p99,
                r.rates.latency_ms.p50,
                r.rates.dropped,
                if ok { "within 50 ms" } else { "over 50 ms" }
            ));
        }
        if paced.is_empty() {
            why.push("latency: no run at 1× real time, p99 under real pacing not measured".into());
        }
        if max.is_empty() {
            why.push("throughput: no run at max speed".into());
        }
        let cv = model == "cv";
        if cv {
            why.push(
                "model: constant-velocity baseline, not KI-GAN — this is the pipeline's own cost, \
                 not the target's K = 20 KI-GAN load"
                    .into(),
            );
        }
        let all_ok = verdicts.iter().all(|&v| v);
        let complete = !max.is_empty() && !paced.is_empty();
        let verdict = match (all_ok, complete, cv) {
            (false, _, _) => "missed",
            (true, true, false) => "met",
            (true, true, true) => "met with the CV baseline only",
            (true, false, _) => "partly evaluated (no failure seen)",
        };
        out.push(Target {
            target: name.clone(),
            model: Some(model.to_owned()),
            verdict: verdict.into(),
            why: why.join("; "),
        });
    }
    let gpu_name = format!("GPU end-to-end p99 ≤ {GPU_TARGET_P99_MS} ms per frame");
    let gpu: Vec<&RunEntry> = runs
        .iter()
        .filter(|r| r.device == "cuda" && r.speed == "1" && !r.model.starts_with("cv"))
        .collect();
    if gpu.is_empty() {
        out.push(Target {
            target: gpu_name.clone(),
            model: None,
            verdict: "not evaluated".into(),
            why: "no KI-GAN run on --device cuda at 1× real time here; the GPU run comes later"
                .into(),
        });
    }
    for r in gpu {
        let ok = r.rates.latency_ms.p99 <= GPU_TARGET_P99_MS && r.rates.dropped == 0;
        out.push(Target {
            target: gpu_name.clone(),
            model: Some(r.model.clone()),
            verdict: if ok { "met" } else { "missed" }.into(),
            why: format!(
                "{}: end-to-end p99 {:.2} ms (p50 {:.2}), dropped {}",
                r.label, r.rates.latency_ms.p99, r.rates.latency_ms.p50, r.rates.dropped
            ),
        });
    }
    out
}
