//! Facts about the machine a bench runs on, as every bench report states them: the CPU
//! model, the cores this process may use, and any one-line file of `/proc` or `/sys`.
//! One reading for all reports, so that they describe a machine the same way.

/// The trimmed contents of a one-line file (`/proc/loadavg`, …), `"unknown"` when it
/// cannot be read.
pub fn read_trim(path: &str) -> String {
    std::fs::read_to_string(path)
        .map(|s| s.trim().to_owned())
        .unwrap_or_else(|_| "unknown".into())
}

/// The CPU's model name from `/proc/cpuinfo`, `"unknown"` when it has none.
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_owned())
        })
        .unwrap_or_else(|| "unknown".into())
}

/// Cores this process may run on (0 when unknown).
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(0, |n| n.get())
}

/// The name of the first GPU as `nvidia-smi` reports it (`"NVIDIA H100 80GB HBM3"`),
/// `None` where there is no NVIDIA driver or it does not answer.
pub fn gpu_name() -> Option<String> {
    let out = std::process::Command::new("nvidia-smi")
        .args(["--query-gpu=name", "--format=csv,noheader"])
        .stderr(std::process::Stdio::null())
        .output()
        .ok()?;
    let text = String::from_utf8(out.stdout).ok()?;
    let name = text.lines().next()?.trim();
    (out.status.success() && !name.is_empty()).then(|| name.to_owned())
}
