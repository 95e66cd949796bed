//! What an agent does over its window — stands, stops, starts, turns or goes
//! straight — read from its observed track and its true future, so that errors can be
//! broken down by the situations where a learned model should differ from a kinematic
//! one (stop and start at the line, turns) rather than only by class and phase.
//!
//! The classification uses positions only (speeds as two-frame finite differences,
//! which averages out tracking jitter), the same way for every predictor; it looks at
//! the truth, so it is a property of the agent-window, not of a forecast.

use crate::window::WindowAgent;

/// Below this speed (m/s) an agent counts as standing.
pub const STILL_M_S: f64 = 0.5;
/// A heading change between the anchor and the end of the horizon of at least this
/// many degrees (both ends moving) counts as a turn.
pub const TURN_DEG: f64 = 15.0;

/// The manoeuvre of one agent-window.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Manoeuvre {
    /// Slower than [`STILL_M_S`] at the anchor and at the end of the horizon.
    Standing,
    /// Moving at the anchor, standing at the end of the horizon.
    Stopping,
    /// Standing at the anchor, moving at the end of the horizon.
    Starting,
    /// Moving at both ends, heading changed by at least [`TURN_DEG`].
    Turning,
    /// Moving at both ends, heading changed by less than [`TURN_DEG`].
    Straight,
}

impl Manoeuvre {
    /// Every manoeuvre, in report order.
    pub const ALL: [Manoeuvre; 5] = [
        Manoeuvre::Standing,
        Manoeuvre::Stopping,
        Manoeuvre::Starting,
        Manoeuvre::Turning,
        Manoeuvre::Straight,
    ];

    /// Lower-case name used in reports.
    pub fn name(self) -> &'static str {
        match self {
            Manoeuvre::Standing => "standing",
            Manoeuvre::Stopping => "stopping",
            Manoeuvre::Starting => "starting",
            Manoeuvre::Turning => "turning",
            Manoeuvre::Straight => "straight",
        }
    }

    /// Classifies an agent-window from its last observed positions and its true
    /// future (`dt_s` seconds per frame). `None` when the agent has fewer than two
    /// observed steps or no future.
    pub fn of(agent: &WindowAgent, dt_s: f64) -> Option<Manoeuvre> {
        let obs: Vec<[f64; 2]> = agent
            .obs
            .iter()
            .map(|o| [o[0] as f64, o[1] as f64])
            .collect();
        if obs.len() < 2 || agent.future.is_empty() || !dt_s.is_finite() || dt_s <= 0.0 {
            return None;
        }
        let mut path = obs.clone();
        path.extend(agent.future.iter().map(|p| [p[0] as f64, p[1] as f64]));
        // Velocity over (up to) two frames ending at index `end` of `path`, never
        // reaching back before `start`.
        let velocity = |end: usize, start: usize| -> [f64; 2] {
            let back = (end - start).min(2);
            let (a, b) = (path[end - back], path[end]);
            let t = back as f64 * dt_s;
            [(b[0] - a[0]) / t, (b[1] - a[1]) / t]
        };
        let anchor = obs.len() - 1;
        let v0 = velocity(anchor, 0);
        // The horizon's end velocity uses future frames (and the anchor) only.
        let v1 = velocity(path.len() - 1, anchor);
        let (s0, s1) = (v0[0].hypot(v0[1]), v1[0].hypot(v1[1]));
        Some(match (s0 >= STILL_M_S, s1 >= STILL_M_S) {
            (false, false) => Manoeuvre::Standing,
            (true, false) => Manoeuvre::Stopping,
            (false, true) => Manoeuvre::Starting,
            (true, true) => {
                let turn = (v0[0] * v1[1] - v0[1] * v1[0])
                    .atan2(v0[0] * v1[0] + v0[1] * v1[1])
                    .abs()
                    .to_degrees();
                if turn >= TURN_DEG {
                    Manoeuvre::Turning
                } else {
                    Manoeuvre::Straight
                }
            }
        })
    }
}

impl std::fmt::Display for Manoeuvre {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agent::AgentClass;

    /// An agent whose observed positions are `obs` and true future `future`.
    fn agent(obs: &[[f32; 2]], future: &[[f32; 2]]) -> WindowAgent {
        WindowAgent {
            id: 1,
            class: AgentClass::Car,
            length: 4.0,
            width: 2.0,
            obs: obs
                .iter()
                .map(|p| [p[0], p[1], 0.0, 0.0, 0.0, 0.0])
                .collect(),
            future: future.to_vec(),
        }
    }

    /// Positions x = x0 + v·t (t = 1, 2, … frames) along the x axis.
    fn line(x0: f32, v_per_frame: f32, n: usize) -> Vec<[f32; 2]> {
        (1..=n)
            .map(|t| [x0 + v_per_frame * t as f32, 0.0])
            .collect()
    }

    #[test]
    fn hand_made_tracks_get_their_manoeuvre() {
        let dt = 0.1;
        // 1 m/s (0.1 m a frame) throughout: straight.
        let obs = line(0.0, 0.1, 4);
        let go = agent(&obs, &line(0.4, 0.1, 4));
        assert_eq!(Manoeuvre::of(&go, dt), Some(Manoeuvre::Straight));
        // Still (0.01 m a frame = 0.1 m/s) throughout: standing.
        let still = line(0.0, 0.01, 4);
        let stand = agent(&still, &line(0.04, 0.01, 4));
        assert_eq!(Manoeuvre::of(&stand, dt), Some(Manoeuvre::Standing));
        // 1 m/s, then halted at 0.4: the last two future frames do not move.
        let stop = agent(&obs, &[[0.45, 0.0], [0.48, 0.0], [0.48, 0.0], [0.48, 0.0]]);
        assert_eq!(Manoeuvre::of(&stop, dt), Some(Manoeuvre::Stopping));
        // Still, then 1 m/s by the end of the horizon.
        let start = agent(
            &still,
            &[[0.04, 0.0], [0.05, 0.0], [0.15, 0.0], [0.25, 0.0]],
        );
        assert_eq!(Manoeuvre::of(&start, dt), Some(Manoeuvre::Starting));
        // 1 m/s along x, then 1 m/s at 45° by the end: a turn; at 10°: straight.
        let deg = |d: f64| -> Vec<[f32; 2]> {
            let (s, c) = (d.to_radians().sin() as f32, d.to_radians().cos() as f32);
            (1..=4)
                .map(|t| [0.4 + 0.1 * c * t as f32, 0.1 * s * t as f32])
                .collect()
        };
        assert_eq!(
            Manoeuvre::of(&agent(&obs, &deg(45.0)), dt),
            Some(Manoeuvre::Turning)
        );
        assert_eq!(
            Manoeuvre::of(&agent(&obs, &deg(10.0)), dt),
            Some(Manoeuvre::Straight)
        );
        // The same track at 2.5 Hz is 4× slower per second: 0.25 m/s, standing.
        assert_eq!(Manoeuvre::of(&go, 0.4), Some(Manoeuvre::Standing));
    }

    #[test]
    fn no_future_or_no_time_step_is_no_manoeuvre() {
        let obs = line(0.0, 0.1, 4);
        assert_eq!(Manoeuvre::of(&agent(&obs, &[]), 0.1), None);
        assert_eq!(Manoeuvre::of(&agent(&obs[..1], &[[1.0, 0.0]]), 0.1), None);
        assert_eq!(Manoeuvre::of(&agent(&obs, &[[1.0, 0.0]]), 0.0), None);
        // One future frame: the end velocity is the step from the anchor.
        assert_eq!(
            Manoeuvre::of(&agent(&obs, &[[0.5, 0.0]]), 0.1),
            Some(Manoeuvre::Straight)
        );
    }
}
