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
