//! `kigan inspect`: what is in a recording — tracks per class, frames, duration, share
//! of time per phase code, number of observation windows. The first thing a user runs
//! on new data, and a cheap end-to-end check of the readers, the phase coder and the
//! window assembler.

use std::collections::BTreeMap;
use std::path::Path;

use kigan_data::AgentClass;
use kigan_data::dataset::{Dataset, DatasetError, DatasetKind};
use kigan_data::signal::{SiteLights, phase};
use kigan_data::window::{Assembler, WindowConfig};

/// The report printed by `kigan inspect` (and its `--json` form).
#[derive(Debug, Clone, serde::Serialize)]
pub struct InspectReport {
    pub name: String,
    pub path: String,
    pub kind: DatasetKind,
    /// Tracks in all.
    pub tracks: usize,
    /// Where the track counts come from: `tracks` (track files) or `metadata`.
    pub tracks_source: &'static str,
    pub tracks_by_class: BTreeMap<String, usize>,
    /// Data frames (0 .. last frame of any file).
    pub frames: u64,
    pub duration_s: f64,
    /// Track rows (agent-frames).
    pub rows: usize,
    /// Share of frames per phase code, keyed `"<code> <name>"`.
    pub phase_share: BTreeMap<String, f64>,
    /// Contradictions found in the light timeline.
    pub signal_issues: Vec<String>,
    /// Scene windows with 12 observed + 12 future frames (stride 1).
    pub windows_12_12: u64,
    /// Agent-windows with 12 + 12 frames (stride 1).
    pub agent_windows_12_12: u64,
    /// For ETH/UCY: the literature's 8 + 12 scene and agent windows.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub windows_8_12: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub agent_windows_8_12: Option<u64>,
    /// Signal-violation labels in the vehicle metadata.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub violations: BTreeMap<String, usize>,
}

fn count_windows(ds: &Dataset, obs: usize, pred: usize) -> (u64, u64) {
    let cfg = WindowConfig {
        obs_len: obs,
        pred_len: pred,
        stride: 1,
        max_agents: kigan_data::MAX_AGENTS,
        with_future: true,
    };
    let Ok(mut a) = Assembler::new(cfg) else {
        return (0, 0);
    };
    let mut out = Vec::new();
    for f in &ds.frames {
        // Frames come from one reader in order; a rejection would be a reader bug.
        if a.push(f, &mut out).is_err() {
            break;
        }
        out.clear();
    }
    let s = a.stats();
    (s.windows, s.agent_windows)
}

/// Inspects a SinD recording folder or an ETH/UCY file/folder.
pub fn inspect(path: &Path, site: Option<&SiteLights>) -> Result<InspectReport, DatasetError> {
    let ds = Dataset::load_with_site(path, site)?;
    let mut by_class: BTreeMap<String, usize> = BTreeMap::new();
    let mut tracks_source = "tracks";
    let mut violations = BTreeMap::new();
    let mut frames = ds.frames.last().map(|f| f.frame as u64 + 1).unwrap_or(0);
    let has_rows = ds.rows() > 0;
    if has_rows {
        let mut seen = vec![false; ds.track_names.len()];
        for f in &ds.frames {
            for a in &f.agents {
                seen[a.id as usize] = true;
            }
        }
        for (i, s) in seen.iter().enumerate() {
            if *s {
                *by_class.entry(ds.track_class[i].to_string()).or_default() += 1;
            }
        }
    }
    if let Some(rec) = &ds.recording {
        frames = frames.max(rec.frame_end() as u64);
        if !has_rows {
            tracks_source = "metadata";
            for m in &rec.veh_meta {
                *by_class.entry(m.class.to_string()).or_default() += 1;
            }
            for m in &rec.ped_meta {
                *by_class.entry(m.class.to_string()).or_default() += 1;
            }
        }
        for m in &rec.veh_meta {
            *violations
                .entry(m.violation.as_str().to_string())
                .or_default() += 1;
        }
    }
    for c in AgentClass::ALL {
        by_class.entry(c.to_string()).or_default();
    }
    let share = ds.phases.share();
    let mut phase_share = BTreeMap::new();
    for (code, s) in share.iter().enumerate() {
        phase_share.insert(format!("{code} {}", phase::name(code as u8)), *s);
    }
    let (w12, aw12) = count_windows(&ds, 12, 12);
    let (w8, aw8) = if ds.kind == DatasetKind::EthUcy {
        let (a, b) = count_windows(&ds, 8, 12);
        (Some(a), Some(b))
    } else {
        (None, None)
    };
    Ok(InspectReport {
        name: ds.name.clone(),
        path: path.display().to_string(),
        kind: ds.kind,
        tracks: by_class.values().sum(),
        tracks_source,
        tracks_by_class: by_class,
        frames,
        duration_s: frames as f64 * ds.dt_s,
        rows: ds.rows(),
        phase_share,
        signal_issues: ds
            .phases
            .issues
            .iter()
            .map(|i| format!("line {} (frame {}): {}", i.line, i.frame, i.message))
            .collect(),
        windows_12_12: w12,
        agent_windows_12_12: aw12,
        windows_8_12: w8,
        agent_windows_8_12: aw8,
        violations,
    })
}

impl InspectReport {
    /// Human-readable form.
    pub fn to_text(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let _ = writeln!(s, "{} ({:?}) — {}", self.name, self.kind, self.path);
        let _ = writeln!(s, "  tracks: {} (from {})", self.tracks, self.tracks_source);
        for (c, n) in &self.tracks_by_class {
            if *n > 0 {
                let _ = writeln!(s, "    {c:<11} {n}");
            }
        }
        let _ = writeln!(
            s,
            "  frames: {}  duration: {:.1} s  rows: {}",
            self.frames, self.duration_s, self.rows
        );
        let _ = writeln!(s, "  phase share:");
        for (k, v) in &self.phase_share {
            let _ = writeln!(s, "    {k:<12} {:5.1} %", v * 100.0);
        }
        if !self.signal_issues.is_empty() {
            let _ = writeln!(s, "  signal issues: {}", self.signal_issues.len());
            for i in self.signal_issues.iter().take(5) {
                let _ = writeln!(s, "    {i}");
            }
        }
        let _ = writeln!(
            s,
            "  12/12 windows (stride 1): {} scenes, {} agent-windows",
            self.windows_12_12, self.agent_windows_12_12
        );
        if let (Some(a), Some(b)) = (self.windows_8_12, self.agent_windows_8_12) {
            let _ = writeln!(
                s,
                "  8/12 windows (stride 1): {a} scenes, {b} agent-windows"
            );
        }
        for (k, v) in &self.violations {
            let _ = writeln!(s, "  {k}: {v}");
        }
        s
    }
}
