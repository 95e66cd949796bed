//! The observation-window assembler: one pure, incremental state machine used by
//! training, evaluation and the live pipeline alike, so that all three see exactly the
//! same windows.
//!
//! Frames go in in time order. Every `stride` frames the assembler emits a scene window
//! holding each agent that has `obs_len` consecutive frames up to the window's anchor
//! (its last observed frame) and — when `with_future` is set, for training and
//! evaluation — the next `pred_len` frames as ground truth. A gap in a track (the agent
//! missing from a frame, or frames missing from the stream) restarts that agent's
//! history. A window with the future is emitted `pred_len` frames after its anchor;
//! a live window (no future) at its anchor.
//!
//! Capacity: a scene window holds at most `max_agents` agents ([`MAX_AGENTS`] = 256 by
//! default — about ten times the simultaneous road users of SinD's Tianjin recording,
//! so that 10× density generated recordings fit, and the fixed size of the IPC
//! payloads). A scene with more qualifying agents is split into several parts of at most
//! `max_agents` agents each (`part`/`parts` on the window) and the overflow is counted in
//! [`AssemblerStats`] and logged: no agent is silently dropped.

use std::collections::{HashMap, HashSet, VecDeque};

use crate::agent::AgentClass;

/// Scene capacity shared by the assembler, the model batches and the IPC payloads.
pub const MAX_AGENTS: usize = 256;

/// The kinematic state of one agent in one frame (the assembler's input).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AgentState {
    /// Track id, unique within a recording.
    pub id: u32,
    pub class: AgentClass,
    pub x: f32,
    pub y: f32,
    pub vx: f32,
    pub vy: f32,
    pub ax: f32,
    pub ay: f32,
    pub length: f32,
    pub width: f32,
}

impl AgentState {
    /// The six per-step features of a window: x, y, vx, vy, ax, ay.
    pub fn features(&self) -> [f32; 6] {
        [self.x, self.y, self.vx, self.vy, self.ax, self.ay]
    }

    fn is_finite(&self) -> bool {
        self.features().iter().all(|v| v.is_finite())
            && self.length.is_finite()
            && self.width.is_finite()
    }
}

/// One data frame: every agent visible at it, and the phase code.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FrameData {
    pub frame: u32,
    pub timestamp_ms: f64,
    pub phase: u8,
    pub agents: Vec<AgentState>,
}

/// Assembler settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct WindowConfig {
    /// Observed frames per window (12 for SinD, 8 for ETH/UCY).
    pub obs_len: usize,
    /// Future frames (12 or 18 for SinD, 12 for ETH/UCY).
    pub pred_len: usize,
    /// Emit a window at anchors `t` with `t % stride == 0`.
    pub stride: u32,
    /// Agents per scene window; more are split into parts.
    pub max_agents: usize,
    /// Include the future (training, evaluation) or not (live inference).
    pub with_future: bool,
}

impl Default for WindowConfig {
    fn default() -> Self {
        WindowConfig {
            obs_len: 12,
            pred_len: 12,
            stride: 1,
            max_agents: MAX_AGENTS,
            with_future: true,
        }
    }
}

/// One agent of a scene window.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowAgent {
    pub id: u32,
    pub class: AgentClass,
    pub length: f32,
    pub width: f32,
    /// `obs_len` steps of x, y, vx, vy, ax, ay, oldest first.
    pub obs: Vec<[f32; 6]>,
    /// `pred_len` future positions (empty for live windows).
    pub future: Vec<[f32; 2]>,
}

impl WindowAgent {
    /// Last observed position.
    pub fn last_pos(&self) -> [f32; 2] {
        let l = self.obs[self.obs.len() - 1];
        [l[0], l[1]]
    }
}

/// One scene window (or one part of an oversized scene).
#[derive(Debug, Clone, PartialEq)]
pub struct SceneWindow {
    /// The anchor: the last observed data frame.
    pub frame: u32,
    /// Timestamp of the anchor frame.
    pub timestamp_ms: f64,
    /// Part index and count (`0`/`1` unless the scene overflowed).
    pub part: u16,
    pub parts: u16,
    /// Phase code of each observed frame, oldest first.
    pub phases: Vec<u8>,
    pub agents: Vec<WindowAgent>,
}

/// Why a frame was rejected. A rejected frame changes no state: everything accepted
/// before it is kept.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WindowError {
    /// Frames must arrive in strictly increasing order.
    #[error(
        "window assembler: frame {frame} arrived after frame {last} (frames must be strictly increasing)"
    )]
    OutOfOrder { frame: u32, last: u32 },
    /// The same agent twice in one frame.
    #[error("window assembler: agent {id} appears twice in frame {frame}")]
    DuplicateAgent { frame: u32, id: u32 },
    /// A NaN or infinite value in an agent state.
    #[error("window assembler: agent {id} in frame {frame} has a non-finite value")]
    NonFinite { frame: u32, id: u32 },
    /// An invalid configuration.
    #[error("window assembler: invalid configuration: {0}")]
    Config(String),
}

/// Counters of what the assembler did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct AssemblerStats {
    pub frames: u64,
    /// Scene windows (an overflowing scene counts once).
    pub windows: u64,
    /// Window parts emitted (`windows` plus the extra parts of split scenes).
    pub parts: u64,
    /// Agent-windows emitted.
    pub agent_windows: u64,
    /// Scenes that had more than `max_agents` qualifying agents.
    pub overflow_windows: u64,
    /// Agents beyond `max_agents` in those scenes (carried in extra parts).
    pub overflow_agents: u64,
    pub rejected_frames: u64,
    /// Histories restarted because of a gap.
    pub gaps: u64,
}

struct History {
    /// (frame, state), consecutive frames, oldest first; at most `obs_len + pred_len`
    /// (or `obs_len` without future).
    steps: VecDeque<(u32, AgentState)>,
}

/// The incremental window assembler.
pub struct Assembler {
    cfg: WindowConfig,
    hist: HashMap<u32, History>,
    phases: VecDeque<(u32, u8, f64)>,
    last_frame: Option<u32>,
    stats: AssemblerStats,
    seen: HashSet<u32>,
}

impl std::fmt::Debug for Assembler {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Assembler")
            .field("cfg", &self.cfg)
            .field("agents", &self.hist.len())
            .field("last_frame", &self.last_frame)
            .field("stats", &self.stats)
            .finish()
    }
}

impl Assembler {
    /// A new assembler.
    pub fn new(cfg: WindowConfig) -> Result<Assembler, WindowError> {
        if cfg.obs_len < 2 {
            return Err(WindowError::Config("obs_len must be at least 2".into()));
        }
        if cfg.with_future && cfg.pred_len == 0 {
            return Err(WindowError::Config("pred_len must be positive".into()));
        }
        if cfg.stride == 0 {
            return Err(WindowError::Config("stride must be positive".into()));
        }
        if cfg.max_agents == 0 {
            return Err(WindowError::Config("max_agents must be positive".into()));
        }
        Ok(Assembler {
            cfg,
            hist: HashMap::new(),
            phases: VecDeque::new(),
            last_frame: None,
            stats: AssemblerStats::default(),
            seen: HashSet::new(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &WindowConfig {
        &self.cfg
    }

    /// What has been done so far.
    pub fn stats(&self) -> AssemblerStats {
        self.stats
    }

    fn span(&self) -> usize {
        self.cfg.obs_len
            + if self.cfg.with_future {
                self.cfg.pred_len
            } else {
                0
            }
    }

    /// Feeds one frame; appends the windows it completes to `out`.
    pub fn push(
        &mut self,
        frame: &FrameData,
        out: &mut Vec<SceneWindow>,
    ) -> Result<(), WindowError> {
        // Validate first so that a rejected frame changes nothing.
        if let Some(last) = self.last_frame
            && frame.frame <= last
        {
            self.stats.rejected_frames += 1;
            return Err(WindowError::OutOfOrder {
                frame: frame.frame,
                last,
            });
        }
        self.seen.clear();
        for a in &frame.agents {
            if !self.seen.insert(a.id) {
                self.stats.rejected_frames += 1;
                return Err(WindowError::DuplicateAgent {
                    frame: frame.frame,
                    id: a.id,
                });
            }
            if !a.is_finite() {
                self.stats.rejected_frames += 1;
                return Err(WindowError::NonFinite {
                    frame: frame.frame,
                    id: a.id,
                });
            }
        }

        let f = frame.frame;
        let span = self.span();
        self.last_frame = Some(f);
        self.stats.frames += 1;

        // Phase ring: only consecutive frames ending at f matter.
        if self.phases.back().is_some_and(|&(pf, _, _)| pf + 1 != f) {
            self.phases.clear();
        }
        self.phases.push_back((f, frame.phase, frame.timestamp_ms));
        while self.phases.len() > span {
            self.phases.pop_front();
        }

        // Histories: drop agents not in this frame (their tracks have a gap now).
        let seen = &self.seen;
        self.hist.retain(|id, _| seen.contains(id));
        for a in &frame.agents {
            let h = self.hist.entry(a.id).or_insert_with(|| History {
                steps: VecDeque::with_capacity(span),
            });
            if h.steps.back().is_some_and(|&(pf, _)| pf + 1 != f) {
                h.steps.clear();
                self.stats.gaps += 1;
            }
            h.steps.push_back((f, *a));
            while h.steps.len() > span {
                h.steps.pop_front();
            }
        }

        // Anchor of the window this frame completes.
        let lag = if self.cfg.with_future {
            self.cfg.pred_len as u32
        } else {
            0
        };
        let Some(anchor) = f.checked_sub(lag) else {
            return Ok(());
        };
        if anchor % self.cfg.stride != 0 || self.phases.len() < span {
            return Ok(());
        }
        let obs = self.cfg.obs_len;
        let mut agents: Vec<WindowAgent> = Vec::new();
        for a in &frame.agents {
            let h = &self.hist[&a.id];
            if h.steps.len() < span {
                continue;
            }
            let (_, first) = h.steps[0];
            let mut wa = WindowAgent {
                id: a.id,
                class: first.class,
                length: h.steps[obs - 1].1.length,
                width: h.steps[obs - 1].1.width,
                obs: Vec::with_capacity(obs),
                future: Vec::with_capacity(span - obs),
            };
            for (i, (_, s)) in h.steps.iter().enumerate() {
                if i < obs {
                    wa.obs.push(s.features());
                } else {
                    wa.future.push([s.x, s.y]);
                }
            }
            agents.push(wa);
        }
        if agents.is_empty() {
            return Ok(());
        }
        let phases: Vec<u8> = self.phases.iter().take(obs).map(|&(_, p, _)| p).collect();
        let timestamp_ms = self.phases[obs - 1].2;
        let max = self.cfg.max_agents;
        let parts = agents.len().div_ceil(max);
        self.stats.windows += 1;
        self.stats.parts += parts as u64;
        self.stats.agent_windows += agents.len() as u64;
        if parts > 1 {
            self.stats.overflow_windows += 1;
            self.stats.overflow_agents += (agents.len() - max) as u64;
            tracing::warn!(
                frame = anchor,
                agents = agents.len(),
                max_agents = max,
                parts,
                "scene exceeds window capacity; split into parts"
            );
        }
        let mut rest = agents;
        let mut part = 0u16;
        while !rest.is_empty() {
            let tail = if rest.len() > max {
                rest.split_off(max)
            } else {
                Vec::new()
            };
            out.push(SceneWindow {
                frame: anchor,
                timestamp_ms,
                part,
                parts: parts as u16,
                phases: phases.clone(),
                agents: rest,
            });
            rest = tail;
            part += 1;
        }
        Ok(())
    }

    /// Runs the assembler over a whole sequence of frames.
    pub fn run_all(
        cfg: WindowConfig,
        frames: &[FrameData],
    ) -> Result<(Vec<SceneWindow>, AssemblerStats), WindowError> {
        let mut a = Assembler::new(cfg)?;
        let mut out = Vec::new();
        for f in frames {
            a.push(f, &mut out)?;
        }
        Ok((out, a.stats()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::collections::BTreeSet;

    fn agent(id: u32, x: f32) -> AgentState {
        AgentState {
            id,
            class: AgentClass::Car,
            x,
            y: 0.0,
            vx: 1.0,
            vy: 0.0,
            ax: 0.0,
            ay: 0.0,
            length: 4.5,
            width: 1.8,
        }
    }

    fn frames_from(tracks: &BTreeSet<(u32, u32)>) -> Vec<FrameData> {
        // tracks: (frame, id)
        let mut frames: Vec<FrameData> = Vec::new();
        for &(f, id) in tracks {
            if frames.last().is_none_or(|l| l.frame != f) {
                frames.push(FrameData {
                    frame: f,
                    timestamp_ms: f as f64 * 100.0,
                    phase: (f % 6) as u8,
                    agents: vec![],
                });
            }
            frames.last_mut().unwrap().agents.push(agent(id, f as f32));
        }
        frames
    }

    /// Independent count: for each agent, anchors t with t % stride == 0 and every
    /// frame t-obs+1 ..= t+pred present for that agent (and in the stream).
    fn brute(tracks: &BTreeSet<(u32, u32)>, obs: u32, pred: u32, stride: u32) -> (u64, u64) {
        let mut agent_windows = 0;
        let mut anchors = BTreeSet::new();
        let ids: BTreeSet<u32> = tracks.iter().map(|&(_, id)| id).collect();
        let max_f = tracks.iter().map(|&(f, _)| f).max().unwrap_or(0);
        for id in ids {
            for t in (obs - 1)..=max_f {
                if t % stride != 0 {
                    continue;
                }
                if (t + 1 - obs..=t + pred).all(|g| tracks.contains(&(g, id))) {
                    agent_windows += 1;
                    anchors.insert(t);
                }
            }
        }
        (anchors.len() as u64, agent_windows)
    }

    #[test]
    fn emits_after_future_and_restarts_on_gap() {
        let cfg = WindowConfig {
            obs_len: 3,
            pred_len: 2,
            stride: 1,
            max_agents: 8,
            with_future: true,
        };
        let mut a = Assembler::new(cfg).unwrap();
        let mut out = Vec::new();
        for f in 0..5 {
            a.push(
                &FrameData {
                    frame: f,
                    agents: vec![agent(1, f as f32)],
                    ..Default::default()
                },
                &mut out,
            )
            .unwrap();
        }
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].frame, 2);
        assert_eq!(
            out[0].agents[0]
                .obs
                .iter()
                .map(|o| o[0])
                .collect::<Vec<_>>(),
            vec![0.0, 1.0, 2.0]
        );
        assert_eq!(out[0].agents[0].future, vec![[3.0, 0.0], [4.0, 0.0]]);
        // agent missing from frame 5 → history restarts at 6
        a.push(
            &FrameData {
                frame: 5,
                ..Default::default()
            },
            &mut out,
        )
        .unwrap();
        for f in 6..10 {
            a.push(
                &FrameData {
                    frame: f,
                    agents: vec![agent(1, f as f32)],
                    ..Default::default()
                },
                &mut out,
            )
            .unwrap();
        }
        assert_eq!(out.len(), 1, "only 4 consecutive frames since the gap");
        a.push(
            &FrameData {
                frame: 10,
                agents: vec![agent(1, 10.0)],
                ..Default::default()
            },
            &mut out,
        )
        .unwrap();
        assert_eq!(out.len(), 2);
        assert_eq!(out[1].frame, 8);
    }

    #[test]
    fn rejected_frames_change_nothing() {
        let mut a = Assembler::new(WindowConfig {
            obs_len: 2,
            pred_len: 1,
            ..Default::default()
        })
        .unwrap();
        let mut out = Vec::new();
        a.push(
            &FrameData {
                frame: 3,
                agents: vec![agent(1, 0.0)],
                ..Default::default()
            },
            &mut out,
        )
        .unwrap();
        assert!(matches!(
            a.push(
                &FrameData {
                    frame: 3,
                    ..Default::default()
                },
                &mut out
            ),
            Err(WindowError::OutOfOrder { .. })
        ));
        let mut nan = agent(1, f32::NAN);
        nan.x = f32::NAN;
        assert!(matches!(
            a.push(
                &FrameData {
                    frame: 4,
                    agents: vec![nan],
                    ..Default::default()
                },
                &mut out
            ),
            Err(WindowError::NonFinite { .. })
        ));
        assert!(matches!(
            a.push(
                &FrameData {
                    frame: 4,
                    agents: vec![agent(1, 0.0), agent(1, 1.0)],
                    ..Default::default()
                },
                &mut out
            ),
            Err(WindowError::DuplicateAgent { .. })
        ));
        a.push(
            &FrameData {
                frame: 4,
                agents: vec![agent(1, 1.0)],
                ..Default::default()
            },
            &mut out,
        )
        .unwrap();
        a.push(
            &FrameData {
                frame: 5,
                agents: vec![agent(1, 2.0)],
                ..Default::default()
            },
            &mut out,
        )
        .unwrap();
        assert_eq!(
            out.len(),
            1,
            "history from frame 3 survived the rejected frames"
        );
        assert_eq!(a.stats().rejected_frames, 3);
    }

    #[test]
    fn overflow_is_split_and_counted() {
        let cfg = WindowConfig {
            obs_len: 2,
            pred_len: 1,
            stride: 1,
            max_agents: 4,
            with_future: true,
        };
        let frames: Vec<FrameData> = (0..3)
            .map(|f| FrameData {
                frame: f,
                agents: (0..10).map(|i| agent(i, f as f32)).collect(),
                ..Default::default()
            })
            .collect();
        let (w, s) = Assembler::run_all(cfg, &frames).unwrap();
        assert_eq!(w.len(), 3);
        assert_eq!(w.iter().map(|p| p.agents.len()).sum::<usize>(), 10);
        assert!(w.iter().all(|p| p.parts == 3 && p.agents.len() <= 4));
        assert_eq!(s.overflow_windows, 1);
        assert_eq!(s.overflow_agents, 6);
        assert_eq!(s.windows, 1);
        assert_eq!(s.parts, 3);
    }

    #[test]
    fn live_windows_have_no_future() {
        let cfg = WindowConfig {
            obs_len: 3,
            pred_len: 5,
            stride: 2,
            max_agents: 8,
            with_future: false,
        };
        let frames: Vec<FrameData> = (0..10)
            .map(|f| FrameData {
                frame: f,
                phase: 1,
                agents: vec![agent(7, f as f32)],
                ..Default::default()
            })
            .collect();
        let (w, _) = Assembler::run_all(cfg, &frames).unwrap();
        assert_eq!(
            w.iter().map(|w| w.frame).collect::<Vec<_>>(),
            vec![2, 4, 6, 8]
        );
        assert!(
            w.iter()
                .all(|w| w.agents[0].future.is_empty() && w.phases == vec![1, 1, 1])
        );
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn counts_match_brute_force(
            cells in proptest::collection::btree_set((0u32..60, 0u32..6), 0..250),
            obs in 2u32..5, pred in 1u32..4, stride in 1u32..4,
        ) {
            let frames = frames_from(&cells);
            let cfg = WindowConfig { obs_len: obs as usize, pred_len: pred as usize, stride, max_agents: MAX_AGENTS, with_future: true };
            let (w, s) = Assembler::run_all(cfg, &frames).unwrap();
            let (scenes, agent_windows) = brute(&cells, obs, pred, stride);
            prop_assert_eq!(s.windows, scenes);
            prop_assert_eq!(s.agent_windows, agent_windows);
            prop_assert_eq!(w.iter().map(|w| w.agents.len() as u64).sum::<u64>(), agent_windows);
            // Every emitted agent's observation is exactly its track at t-obs+1..=t.
            for win in &w {
                for a in &win.agents {
                    let xs: Vec<f32> = a.obs.iter().map(|o| o[0]).collect();
                    let want: Vec<f32> = (win.frame + 1 - obs..=win.frame).map(|g| g as f32).collect();
                    prop_assert_eq!(xs, want);
                    prop_assert_eq!(a.future.len(), pred as usize);
                }
            }
        }

        #[test]
        fn shuffled_frames_are_rejected_without_loss(
            n in 5u32..30, swap in 1u32..29,
        ) {
            let swap = swap.min(n - 2);
            let mut frames: Vec<FrameData> = (0..n).map(|f| FrameData { frame: f, agents: vec![agent(1, f as f32)], ..Default::default() }).collect();
            frames.swap(swap as usize, swap as usize + 1);
            let cfg = WindowConfig { obs_len: 2, pred_len: 1, stride: 1, max_agents: 8, with_future: true };
            let mut a = Assembler::new(cfg).unwrap();
            let mut out = Vec::new();
            let mut errors = 0;
            for f in &frames {
                if a.push(f, &mut out).is_err() { errors += 1; }
            }
            prop_assert_eq!(errors, 1);
            prop_assert_eq!(a.stats().frames, n as u64 - 1);
        }
    }
}
