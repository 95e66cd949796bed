//! The markdown rendering of the bench report (`bench/results/e2e.md`).

use super::*;

pub(super) fn opt(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(x) if x.is_finite() => format!("{x:.digits$}"),
        _ => "n/a".into(),
    }
}

pub(super) const STAGE_ORDER: [&str; 4] = ["replay", "assemble", "infer", "metrics"];

pub(super) fn cpu_cell(r: &RunEntry) -> String {
    match &r.rates.processes {
        None => "n/a".into(),
        Some(p) => {
            let mut names: Vec<&String> = p.keys().collect();
            names.sort_by_key(|n| {
                STAGE_ORDER
                    .iter()
                    .position(|s| s == n)
                    .unwrap_or(STAGE_ORDER.len())
            });
            names
                .iter()
                .map(|n| format!("{n} {}", opt(p[*n].cpu_s(), 1)))
                .collect::<Vec<_>>()
                .join(" · ")
        }
    }
}

pub(super) fn markdown(rep: &Report) -> String {
    let mut s = String::new();
    let m = &rep.machine;
    let _ = writeln!(s, "# kigan-bench e2e\n");
    if rep.commands.len() > 1 {
        let _ = writeln!(
            s,
            "Commands (runs of each, in order; `--append` adds to the file):
"
        );
        for c in &rep.commands {
            let _ = writeln!(s, "- `{c}`");
        }
        let _ = writeln!(s);
    } else {
        let _ = writeln!(
            s,
            "Command: `{}`{}  ",
            rep.command,
            match &rep.launched_by {
                Some(l) => format!(" (launched by {l})"),
                None => String::new(),
            }
        );
    }
    let _ = writeln!(
        s,
        "Commit: {}{}{}; the last invocation took {:.0} s  ",
        rep.commit.as_deref().unwrap_or("unknown"),
        if rep.git_worktree_dirty == Some(true) {
            " (work tree dirty)"
        } else {
            ""
        },
        {
            let mut c: Vec<&str> = Vec::new();
            for r in &rep.runs {
                let x = r.commit.as_deref().unwrap_or("unknown");
                if !c.contains(&x) {
                    c.push(x);
                }
            }
            if c.len() > 1 || c.first().copied() != rep.commit.as_deref() {
                format!(" (the runs: at {})", c.join(", "))
            } else {
                String::new()
            }
        },
        rep.duration_s
    );
    let _ = writeln!(
        s,
        "Machine: {} × {}, kernel {}; load average {} → {}\n",
        m.nproc, m.cpu_model, m.kernel, m.loadavg_start, m.loadavg_end
    );
    for n in &rep.notes {
        let _ = writeln!(s, "**Note:** {n}\n");
    }
    let load = |l: &str| {
        l.split_whitespace()
            .next()
            .and_then(|v| v.parse::<f64>().ok())
    };
    let busiest = [&m.loadavg_start, &m.loadavg_end]
        .into_iter()
        .chain(
            rep.runs
                .iter()
                .flat_map(|r| [&r.loadavg_before, &r.loadavg_after]),
        )
        .filter_map(|l| load(l))
        .fold(0.0, f64::max);
    if busiest > m.nproc as f64 * 0.5 {
        let _ = writeln!(
            s,
            "The 1-minute load average reached {busiest:.1} on {} CPUs around this run: other work \
             competed for the cores, so rates are lower and tail latencies higher than on an idle box.\n",
            m.nproc
        );
    }
    let _ = writeln!(s, "Method: {}\n", rep.method);
    let _ = writeln!(
        s,
        "| run | model | K | cores | speed | agents/frame | agents/window | frames/s | × real time | windows/s | agent preds/s | e2e p50 ms | e2e p99 ms | dropped | CPU s per process | CPU s tree (cores busy) | wall s | load 1m |"
    );
    let _ = writeln!(
        s,
        "|---|---|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|---|"
    );
    for r in &rep.runs {
        let _ = writeln!(
            s,
            "| {} | {}{}{} | {} | {} | {} | {:.1} | {} | {:.1} | {:.1} | {:.1} | {:.0} | {:.2} | {:.2} | {} | {} | {:.1} ({:.2}) | {:.1} | {} → {} |",
            r.label,
            r.model,
            if r.rates.model_versions.is_empty() {
                String::new()
            } else {
                format!(" (v{})", r.rates.model_versions.join(","))
            },
            if r.device == "cpu" {
                String::new()
            } else {
                format!(" on {}", r.device)
            },
            r.k,
            r.cores
                .as_ref()
                .map(|c| Cores(c.clone()).to_string())
                .unwrap_or_else(|| "unpinned".into()),
            if r.speed == "max" {
                "max".to_owned()
            } else {
                format!("{}×", r.speed)
            },
            r.agents_per_frame,
            opt(r.rates.agents_per_window, 1),
            r.rates.frames_per_s,
            r.realtime_factor,
            r.rates.windows_per_s,
            r.rates.predictions_per_s,
            r.rates.latency_ms.p50,
            r.rates.latency_ms.p99,
            r.rates.dropped,
            cpu_cell(r),
            r.cpu_tree.user_s + r.cpu_tree.sys_s,
            r.cpu_tree.cores_busy,
            r.wall_s,
            load(&r.loadavg_before)
                .map(|l| format!("{l:.1}"))
                .unwrap_or_else(|| "?".into()),
            load(&r.loadavg_after)
                .map(|l| format!("{l:.1}"))
                .unwrap_or_else(|| "?".into()),
        );
    }
    let _ = writeln!(s, "\nPer-stage latency, ms (p50 / p99):\n");
    let names: Vec<String> = {
        let mut v: Vec<String> = rep
            .runs
            .iter()
            .flat_map(|r| r.rates.latency_ms.stages.keys().cloned())
            .filter(|n| n != "end_to_end")
            .collect();
        v.sort_unstable();
        v.dedup();
        let order = [
            "replay_to_assemble",
            "assemble_to_infer",
            "infer",
            "infer_to_metrics",
            "frame_transport",
        ];
        v.sort_by_key(|n| order.iter().position(|o| o == n).unwrap_or(order.len()));
        v
    };
    let _ = writeln!(s, "| run | {} |", names.join(" | "));
    let _ = writeln!(s, "|---|{}", "---:|".repeat(names.len()));
    for r in &rep.runs {
        let cells: Vec<String> = names
            .iter()
            .map(|n| match r.rates.latency_ms.stages.get(n) {
                Some(l) => format!("{:.2} / {:.2}", l.p50, l.p99),
                None => "n/a".into(),
            })
            .collect();
        let _ = writeln!(s, "| {} | {} |", r.label, cells.join(" | "));
    }
    let _ = writeln!(
        s,
        "\nRecordings and accuracy (the model's minADE / minFDE over the scored agent-predictions):\n"
    );
    let _ = writeln!(
        s,
        "| run | recording | frames | Hz | tracks | scene windows | agent predictions | scored | minADE m | minFDE m | complete |"
    );
    let _ = writeln!(s, "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|");
    for r in &rep.runs {
        let i = &r.recording_info;
        let _ = writeln!(
            s,
            "| {} | `{}` | {} | {:.1} | {} | {} | {} | {} | {} | {} | {} |",
            r.label,
            r.recording,
            i.frames,
            i.frame_hz,
            i.tracks,
            r.rates
                .scene_windows
                .map(|w| w.to_string())
                .unwrap_or_else(|| "n/a".into()),
            r.rates.agent_predictions,
            r.rates.scored,
            opt(r.rates.ade, 3),
            opt(r.rates.fde, 3),
            if r.rates.complete { "yes" } else { "**no**" }
        );
    }
    if rep.runs.iter().any(|r| r.model.starts_with("untrained")) {
        let _ = writeln!(
            s,
            "\nuntrained-* models are KI-GAN checkpoints after one training step: their cost is a \
             trained model's, their minADE / minFDE mean nothing."
        );
    }
    let warned: Vec<&RunEntry> = rep.runs.iter().filter(|r| !r.warnings.is_empty()).collect();
    if !warned.is_empty() {
        let _ = writeln!(s, "\nWarnings:\n");
        for r in warned {
            let _ = writeln!(s, "- {}: {}", r.label, r.warnings.join("; "));
        }
    }
    if rep.runs.iter().any(|r| r.rates.processes.is_none()) {
        let _ = writeln!(
            s,
            "\nCPU s per process is n/a where the run report has no `processes` key (the launcher's \
             per-stage rusage); the tree column (launcher + all stages) is measured by this bench."
        );
    }
    let _ = writeln!(s, "\n## Targets\n");
    for t in &rep.targets {
        let _ = writeln!(
            s,
            "- {}{}: **{}** — {}",
            t.target,
            t.model
                .as_ref()
                .map(|m| format!(", model {m}"))
                .unwrap_or_default(),
            t.verdict,
            t.why
        );
    }
    let _ = writeln!(s, "\nThe exact command of each run:\n");
    for r in &rep.runs {
        let _ = writeln!(s, "- {}: `{}`", r.label, r.command);
    }
    s
}
