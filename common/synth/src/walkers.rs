//! Pedestrians: they appear on a sidewalk of one corner, walk to a crosswalk, wait at
//! the kerb for their walk phase (the green of the traffic parallel to them, starting
//! only while at least half their crossing time of green is left), cross, and walk off
//! along a sidewalk of the far corner — one crossing, or two for 15 % who cross
//! diagonally. Walkways are polylines with rounded corners; walkers slow for tight
//! corners like vehicles do for curves.

use glam::DVec2;
use rand::Rng;
use rand::rngs::StdRng;

use kigan_data::AgentClass;
use kigan_data::sind::LightState;

use super::geom::{Path, smoothed_polyline};
use super::layout::Intersection;
use super::population::Dynamics;
use super::record::TrackBuf;
use super::signal::{FRAME_DT, SignalPlan};
use super::traffic::{PedOnWalk, idm, profile_at, speed_profile};

/// Share of pedestrians who cross two crosswalks.
const DIAGONAL_SHARE: f64 = 0.15;
/// Corner rounding of walkways (m).
const CORNER_RADIUS: f64 = 1.5;

#[derive(Debug, Clone, Copy)]
pub(crate) struct WalkCrossing {
    pub crosswalk: usize,
    pub s_start: f64,
    pub s_end: f64,
    /// +1 when walking from the crosswalk's `a` to its `b`.
    pub dir: f64,
    pub started: bool,
}

#[derive(Debug, Clone)]
pub(crate) struct Walker {
    pub path: Path,
    pub s: f64,
    pub v: f64,
    pub a: f64,
    pub v0: f64,
    pub crossings: Vec<WalkCrossing>,
    profile: Vec<f64>,
    pub track: Option<TrackBuf>,
    pub track_done: bool,
}

impl Walker {
    /// A new pedestrian with a random origin, route and destination, walking at most
    /// `v0_cap` (m/s; room under the class's top speed for tracking noise).
    pub(crate) fn new(x: &Intersection, rng: &mut StdRng, v0_cap: f64) -> Walker {
        let d = Dynamics::of(AgentClass::Pedestrian);
        let v0 = d.sample_v0(rng).min(v0_cap);
        let corners = x.corners();
        let cws = x.crosswalks();
        let c0 = rng.random_range(0..corners.len());
        let (far, near) = corners[c0].legs[rng.random_range(0..2)];
        let start = far + (near - far) * rng.random_range(0.0..0.9);
        let mut pts = vec![start, near];
        let mut plan: Vec<(usize, f64)> = Vec::new();
        let mut at = c0;
        let mut last_cw = usize::MAX;
        let crossings = if rng.random::<f64>() < DIAGONAL_SHARE {
            2
        } else {
            1
        };
        for _ in 0..crossings {
            let options: Vec<usize> = (0..cws.len())
                .filter(|&i| i != last_cw && (cws[i].corners.0 == at || cws[i].corners.1 == at))
                .collect();
            let Some(&cw) = options.get(rng.random_range(0..options.len().max(1))) else {
                break;
            };
            let c = &cws[cw];
            let (from, to, dir, next) = if c.corners.0 == at {
                (c.a, c.b, 1.0, c.corners.1)
            } else {
                (c.b, c.a, -1.0, c.corners.0)
            };
            pts.push(from);
            pts.push(to);
            plan.push((cw, dir));
            at = next;
            last_cw = cw;
        }
        let (far, near) = corners[at].legs[rng.random_range(0..2)];
        pts.push(near);
        pts.push(far + (near - far) * rng.random_range(0.0..0.9));
        let path = smoothed_polyline(&pts, CORNER_RADIUS);
        let crossings = plan
            .iter()
            .map(|&(cw, dir)| {
                let c = &cws[cw];
                let (from, to) = if dir > 0.0 { (c.a, c.b) } else { (c.b, c.a) };
                WalkCrossing {
                    crosswalk: cw,
                    s_start: path.project(from).0,
                    s_end: path.project(to).0,
                    dir,
                    started: false,
                }
            })
            .collect();
        let profile = speed_profile(&path, &d);
        Walker {
            path,
            s: 0.0,
            v: v0.min(profile_at(&profile, 0.0)),
            a: 0.0,
            v0,
            crossings,
            profile,
            track: None,
            track_done: false,
        }
    }

    pub(crate) fn pos(&self) -> DVec2 {
        self.path.point(self.s)
    }

    pub(crate) fn finished(&self) -> bool {
        self.s >= self.path.len()
    }

    /// Where this walker is on a crosswalk, if it is crossing one now.
    pub(crate) fn on_crosswalk(&self, x: &Intersection) -> Option<(usize, PedOnWalk)> {
        self.crossings
            .iter()
            .find(|c| c.started && self.s >= c.s_start - 0.3 && self.s <= c.s_end + 0.3)
            .map(|c| {
                let u = x.crosswalks()[c.crosswalk].coords(self.pos()).0;
                (
                    c.crosswalk,
                    PedOnWalk {
                        u,
                        dir: c.dir,
                        v: self.v,
                    },
                )
            })
    }

    /// One 0.1 s step.
    pub(crate) fn step(&mut self, x: &Intersection, plan: &SignalPlan, frame: i64) {
        let d = Dynamics::of(AgentClass::Pedestrian);
        let target = self.v0.min(profile_at(
            &self.profile,
            self.s + (self.v * FRAME_DT).max(0.05),
        ));
        let mut a = ((target - self.v) / 0.6).clamp(-d.b_comf, d.a_max);
        let s = self.s;
        let v = self.v;
        let v0 = self.v0;
        if let Some(c) = self.crossings.iter_mut().find(|c| !c.started) {
            let cw = &x.crosswalks()[c.crosswalk];
            let with = cw.walk_with();
            let green = plan.approach_state(with, frame) == LightState::Green;
            let left = plan.time_to_change(with.light(), frame);
            let allowed = green && left >= 0.5 * cw.length() / v0;
            if allowed && s >= c.s_start - 1.0 {
                c.started = true;
            } else if !allowed {
                a = a.min(idm(&d, v, v0, c.s_start - s, v, 0.05));
            }
        }
        let mut a = a.clamp(-d.b_max, d.a_max);
        if a > self.a {
            a = a.min(self.a + 4.0 * FRAME_DT);
        }
        let dt = FRAME_DT;
        if self.v + a * dt < 0.0 {
            self.s += if a < 0.0 {
                -self.v * self.v / (2.0 * a)
            } else {
                0.0
            };
            self.v = 0.0;
        } else {
            self.s += self.v * dt + 0.5 * a * dt * dt;
            self.v += a * dt;
        }
        // Never past the kerb while waiting.
        if let Some(c) = self.crossings.iter().find(|c| !c.started)
            && self.s > c.s_start
        {
            self.s = c.s_start;
            self.v = 0.0;
        }
        self.a = a;
    }
}
