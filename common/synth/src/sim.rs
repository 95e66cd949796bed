//! The time loop: Poisson arrivals per approach queue at the upstream end of their lane
//! (a backlog holds them while the lane is full, so an over-saturated demand simply
//! queues), vehicles and pedestrians advance in 0.1001 s steps (SinD's data frame),
//! and every agent whose centre is inside the field of view is recorded. A warm-up
//! before frame 0 fills the roads so the recording starts mid-traffic like SinD's.
//!
//! Each step: spawn, index (per-route order, pedestrians on crosswalks), plan all
//! vehicles from the same snapshot, integrate (ballistic, exact stop within a step,
//! never past the hard limit), label stop-line crossings, move pedestrians, record.
//! A [`Realism`] profile adds its per-driver draws at arrival, keeps the state its
//! behaviours need (recent positions for reaction delays, the speed-noise process),
//! offsets the written positions by the lateral wander and adds tracking noise to each
//! track as it is closed.

use std::collections::VecDeque;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

use kigan_data::AgentClass;
use kigan_data::sind::{CrossType, LightState, Violation};

use super::layout::{Intersection, LaneId, LaneKind, Movement};
use super::population::{Dynamics, Population};
use super::realism::{
    HISTORY_FRAMES, History, LateralWander, Realism, V0_MARGIN, gap_traits, ou_step,
    reaction_frames, smoothed_noise, spread_driver,
};
use super::record::{Recorder, TrackBuf, VehInfo};
use super::signal::{FRAME_DT, SignalPlan};
use super::traffic::{
    Control, Ctx, Decision, Driver, GoReason, PedOnWalk, Snap, Vehicle, Violations, control,
    profile_at, speed_profile,
};
use super::walkers::Walker;
use super::{SynthConfig, SynthError};

/// An arrival waiting to enter its lane.
#[derive(Debug, Clone)]
struct Pending {
    t: f64,
    class_idx: usize,
    route: usize,
    length: f64,
    width: f64,
    drv: Driver,
}

/// Counters the summary reports.
#[derive(Debug, Clone, Default)]
pub(crate) struct SimStats {
    pub arrivals: u64,
    pub spawned: u64,
    pub walkers: u64,
    pub max_backlog: usize,
    pub hard_stops: u64,
}

pub(crate) struct World<'a> {
    x: &'a Intersection,
    plan: &'a SignalPlan,
    pop: &'a Population,
    right_on_red: bool,
    realism: Realism,
    approach_rate: [f64; 4],
    ped_rate: f64,
    rng: StdRng,
    vehicles: Vec<Vehicle>,
    walkers: Vec<Walker>,
    /// Inbound lanes (index = backlog index) and each route's inbound-lane index.
    in_lanes: Vec<LaneId>,
    route_lane: Vec<usize>,
    backlog: Vec<VecDeque<Pending>>,
    profiles: Vec<Vec<Vec<f64>>>,
    red_w: Vec<f64>,
    ctrl: Violations,
    next_arrival: [f64; 4],
    next_walker: f64,
    next_vehicle_id: u64,
    next_walker_id: u64,
    pub stats: SimStats,
}

fn exp_gap(rng: &mut StdRng, rate: f64) -> f64 {
    if rate <= 0.0 {
        return f64::INFINITY;
    }
    let u: f64 = rng.random();
    -(1.0 - u).ln() / rate
}

/// An angle in (−π, π].
fn wrap_angle(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let w = (a + std::f64::consts::PI).rem_euclid(t) - std::f64::consts::PI;
    if w <= -std::f64::consts::PI { w + t } else { w }
}

/// Adds a profile's smoothed tracking noise to a finished track (nothing when off).
fn add_tracking_noise(t: &mut TrackBuf, realism: &Realism, rng: &mut StdRng) {
    let Some(noise) = &realism.tracking else {
        return;
    };
    let n = t.x.len();
    for (c, e) in t.x.iter_mut().zip(smoothed_noise(n, noise, rng)) {
        *c += e;
    }
    for (c, e) in t.y.iter_mut().zip(smoothed_noise(n, noise, rng)) {
        *c += e;
    }
}

fn is_two_wheeler(c: AgentClass) -> bool {
    matches!(
        c,
        AgentClass::Motorcycle | AgentClass::Bicycle | AgentClass::Tricycle
    )
}

impl<'a> World<'a> {
    pub(crate) fn new(
        x: &'a Intersection,
        plan: &'a SignalPlan,
        pop: &'a Population,
        cfg: &SynthConfig,
        t0: f64,
    ) -> World<'a> {
        let mut rng = StdRng::seed_from_u64(cfg.seed);
        let total: f64 = cfg.approach_shares.iter().sum();
        let rate = pop.vehicle_rate * cfg.density;
        let approach_rate = cfg
            .approach_shares
            .map(|s| if total > 0.0 { rate * s / total } else { 0.0 });
        let ped_rate = pop.pedestrian_rate * cfg.density;
        let in_lanes: Vec<LaneId> = x
            .lanes()
            .iter()
            .filter(|l| l.id.inbound)
            .map(|l| l.id)
            .collect();
        let route_lane = x
            .routes()
            .iter()
            .map(|r| in_lanes.iter().position(|l| *l == r.in_lane).unwrap_or(0))
            .collect();
        let profiles = x
            .routes()
            .iter()
            .map(|r| {
                pop.classes
                    .iter()
                    .map(|c| speed_profile(&r.path, &Dynamics::of(c.class)))
                    .collect()
            })
            .collect();
        let mut next_arrival = [f64::INFINITY; 4];
        for (n, r) in next_arrival.iter_mut().zip(approach_rate) {
            *n = t0 + exp_gap(&mut rng, r);
        }
        let next_walker = t0 + exp_gap(&mut rng, ped_rate);
        World {
            x,
            plan,
            pop,
            right_on_red: cfg.right_on_red,
            realism: cfg.realism.clone(),
            approach_rate,
            ped_rate,
            rng,
            vehicles: Vec::new(),
            walkers: Vec::new(),
            backlog: vec![VecDeque::new(); in_lanes.len()],
            in_lanes,
            route_lane,
            profiles,
            red_w: pop.classes.iter().map(|c| c.red_w).collect(),
            ctrl: Violations {
                red_share: cfg.red_runner_share,
                yellow_share: cfg.yellow_runner_share,
                ..Violations::default()
            },
            next_arrival,
            next_walker,
            next_vehicle_id: 1,
            next_walker_id: 1,
            stats: SimStats::default(),
        }
    }

    /// Runs frames `first..=last` (recording from frame 0) and flushes every track.
    pub(crate) fn run(
        &mut self,
        first: i64,
        last: i64,
        rec: &mut Recorder,
    ) -> Result<(), SynthError> {
        for k in first..=last {
            if k >= 0 {
                self.record(k, rec)?;
            }
            self.step(k);
            self.remove_finished(rec)?;
        }
        for i in 0..self.vehicles.len() {
            self.close_vehicle(i, rec)?;
        }
        for i in 0..self.walkers.len() {
            if let Some(mut t) = self.walkers[i].track.take() {
                add_tracking_noise(&mut t, &self.realism, &mut self.rng);
                rec.pedestrian(t)?;
            }
        }
        Ok(())
    }

    /// Arrivals still waiting to enter at the end.
    pub(crate) fn controller(&self) -> &Violations {
        &self.ctrl
    }

    pub(crate) fn unserved(&self) -> usize {
        self.backlog.iter().map(VecDeque::len).sum()
    }

    fn arrive(&mut self, approach: usize, t: f64) {
        let arm = super::layout::Approach::ALL[approach];
        let class_idx = self.pop.sample_class(&mut self.rng);
        let class = self.pop.classes[class_idx].class;
        let movement = self.pop.sample_movement(class_idx, &mut self.rng);
        let kind = if is_two_wheeler(class) {
            LaneKind::Bike
        } else {
            LaneKind::Motor
        };
        let options: Vec<usize> = self
            .in_lanes
            .iter()
            .enumerate()
            .filter(|(_, l)| l.arm == arm && l.kind == kind)
            .filter(|(_, l)| self.x.route_for(**l, movement).is_some())
            .map(|(i, _)| i)
            .collect();
        let load = |i: usize| {
            let lane = self.in_lanes[i];
            let on_road = self
                .vehicles
                .iter()
                .filter(|v| {
                    let r = &self.x.routes()[v.route];
                    r.in_lane == lane && v.s < r.s_bar
                })
                .count();
            self.backlog[i].len() + on_road
        };
        let loads: Vec<usize> = options.iter().map(|&i| load(i)).collect();
        let Some(min) = loads.iter().copied().min() else {
            return;
        };
        let best: Vec<usize> = options
            .iter()
            .zip(&loads)
            .filter(|(_, l)| **l == min)
            .map(|(i, _)| *i)
            .collect();
        let lane_idx = best[self.rng.random_range(0..best.len())];
        let Some(route) = self.x.route_for(self.in_lanes[lane_idx], movement) else {
            return;
        };
        let (length, width) = self.pop.sample_size(class_idx, &mut self.rng);
        let dynamics = Dynamics::of(class);
        let mut drv = match &self.realism.drivers {
            None => Driver::plain(dynamics.sample_v0(&mut self.rng), dynamics),
            Some(spread) => {
                let (v0, d) = spread_driver(dynamics, spread, &mut self.rng);
                Driver::plain(v0, d)
            }
        };
        if let Some(r) = &self.realism.reaction {
            drv.delay = reaction_frames(r, &mut self.rng);
        }
        if let Some(g) = &self.realism.gaps {
            (drv.critical_gap, drv.creep, drv.hesitation) = gap_traits(g, &mut self.rng);
        }
        if let Some(w) = &self.realism.wander {
            let scale = if is_two_wheeler(class) { 0.5 } else { 1.0 };
            drv.wander = Some(LateralWander::sample(w, scale, &mut self.rng));
        }
        self.backlog[lane_idx].push_back(Pending {
            t,
            class_idx,
            route: route.id,
            length,
            width,
            drv,
        });
        self.stats.arrivals += 1;
        self.stats.max_backlog = self.stats.max_backlog.max(self.backlog[lane_idx].len());
    }

    fn spawn(&mut self, t: f64) {
        // Rear-most vehicle of each inbound lane: (rear, speed).
        let mut tail: Vec<Option<(f64, f64)>> = vec![None; self.in_lanes.len()];
        for v in &self.vehicles {
            let li = self.route_lane[v.route];
            let rear = v.s - 0.5 * v.length;
            if tail[li].is_none_or(|(r, _)| rear < r) {
                tail[li] = Some((rear, v.v));
            }
        }
        for (li, lane_tail) in tail.iter().enumerate() {
            let Some(p) = self.backlog[li].front() else {
                continue;
            };
            if p.t > t {
                continue;
            }
            let class = self.pop.classes[p.class_idx].class;
            let d = p.drv.dynamics;
            let mut v = p
                .drv
                .v0
                .min(profile_at(&self.profiles[p.route][p.class_idx], 0.0));
            if let Some((rear, v_tail)) = *lane_tail {
                let gap = rear - p.length;
                if gap < d.s0 + 0.5 {
                    continue;
                }
                v = v.min(v_tail + 2.0).min(((gap - d.s0) / d.headway).max(0.0));
            }
            let Some(p) = self.backlog[li].pop_front() else {
                continue;
            };
            let a_noise = match &self.realism.speed_noise {
                Some(n) => {
                    let z: f64 = StandardNormal.sample(&mut self.rng);
                    n.sd_mps2 * z
                }
                None => 0.0,
            };
            self.vehicles.push(Vehicle {
                class,
                class_idx: p.class_idx,
                route: p.route,
                s: 0.5 * p.length,
                v,
                a: 0.0,
                length: p.length,
                width: p.width,
                drv: p.drv,
                decision: Decision::Undecided,
                decision_run: usize::MAX,
                next_red_try: t,
                crossed: false,
                cross_frame: None,
                label: Violation::None,
                yield_commit: f64::NEG_INFINITY,
                stopped_since: None,
                forcing: false,
                a_noise,
                gap_ok_since: None,
                creeping: false,
                past: History::new(),
                track: None,
                track_done: false,
            });
            self.stats.spawned += 1;
        }
    }

    fn step(&mut self, k: i64) {
        let t = k as f64 * FRAME_DT;
        let horizon = t + FRAME_DT;
        for a in 0..4 {
            while self.next_arrival[a] <= horizon {
                let at = self.next_arrival[a];
                self.arrive(a, at);
                self.next_arrival[a] = at + exp_gap(&mut self.rng, self.approach_rate[a]);
            }
        }
        while self.next_walker <= horizon {
            let top = Dynamics::of(AgentClass::Pedestrian).v0_max;
            let cap = if self.realism.tracking.is_some() {
                top - V0_MARGIN
            } else {
                top
            };
            let w = Walker::new(self.x, &mut self.rng, cap);
            self.walkers.push(w);
            self.stats.walkers += 1;
            self.next_walker += exp_gap(&mut self.rng, self.ped_rate);
        }
        self.spawn(t);
        if let Some(n) = &self.realism.speed_noise {
            for v in &mut self.vehicles {
                v.a_noise = ou_step(v.a_noise, n, &mut self.rng);
            }
        }
        let pasts: Vec<History> = if self.realism.reaction.is_some() {
            for v in &mut self.vehicles {
                v.past.push_back((v.s, v.v));
                while v.past.len() > HISTORY_FRAMES {
                    v.past.pop_front();
                }
            }
            self.vehicles.iter().map(|v| v.past.clone()).collect()
        } else {
            Vec::new()
        };

        // Index.
        let snaps: Vec<Snap> = self
            .vehicles
            .iter()
            .map(|v| Snap {
                s: v.s,
                v: v.v,
                len: v.length,
                route: v.route,
            })
            .collect();
        let mut by_route: Vec<Vec<usize>> = vec![Vec::new(); self.x.routes().len()];
        for (i, v) in self.vehicles.iter().enumerate() {
            by_route[v.route].push(i);
        }
        let mut rank = vec![0usize; snaps.len()];
        for list in &mut by_route {
            list.sort_by(|&a, &b| snaps[a].s.total_cmp(&snaps[b].s).then(a.cmp(&b)));
            for (r, &i) in list.iter().enumerate() {
                rank[i] = r;
            }
        }
        let mut peds: Vec<Vec<PedOnWalk>> = vec![Vec::new(); self.x.crosswalks().len()];
        for w in &self.walkers {
            if let Some((cw, p)) = w.on_crosswalk(self.x) {
                peds[cw].push(p);
            }
        }

        // Plan.
        let ctx = Ctx {
            x: self.x,
            plan: self.plan,
            snaps: &snaps,
            by_route: &by_route,
            rank: &rank,
            peds: &peds,
            profiles: &self.profiles,
            red_w: &self.red_w,
            frame: k,
            t,
            right_on_red: self.right_on_red,
            realism: &self.realism,
            past: &pasts,
        };
        let mut controls: Vec<Control> = Vec::with_capacity(self.vehicles.len());
        for (i, v) in self.vehicles.iter_mut().enumerate() {
            controls.push(control(i, v, &ctx, &mut self.ctrl, &mut self.rng));
        }

        // Integrate and label.
        let next_frame = k + 1;
        for (v, c) in self.vehicles.iter_mut().zip(&controls) {
            let r = &self.x.routes()[v.route];
            let front_old = v.s + 0.5 * v.length;
            let a = c.a;
            let dt = FRAME_DT;
            let (mut s, mut vel) = if v.v + a * dt < 0.0 {
                (
                    v.s + if a < 0.0 { -v.v * v.v / (2.0 * a) } else { 0.0 },
                    0.0,
                )
            } else {
                (v.s + v.v * dt + 0.5 * a * dt * dt, v.v + a * dt)
            };
            if s > c.limit + 1e-9 {
                s = c.limit.max(v.s);
                vel = 0.0;
                self.stats.hard_stops += 1;
            }
            v.s = s;
            v.v = vel;
            v.a = a;
            if v.v < 0.1 {
                if v.stopped_since.is_none() {
                    v.stopped_since = Some(t);
                }
            } else {
                v.stopped_since = None;
            }
            let front = v.s + 0.5 * v.length;
            if !v.crossed && front_old < r.s_bar && front >= r.s_bar {
                v.crossed = true;
                v.cross_frame = Some(next_frame);
                let eligible = r.movement != Movement::Right;
                let st = self.plan.approach_state(r.approach, next_frame);
                v.label = match (eligible, st) {
                    (true, LightState::Red) => Violation::RedLightRunning,
                    (true, LightState::Yellow)
                        if v.decision == Decision::Go(GoReason::YellowRun) =>
                    {
                        Violation::YellowLightRunning
                    }
                    _ => Violation::None,
                };
                if eligible {
                    self.ctrl.eligible += 1;
                    match v.label {
                        Violation::RedLightRunning => self.ctrl.red += 1,
                        Violation::YellowLightRunning => self.ctrl.yellow += 1,
                        Violation::None => {}
                    }
                }
                self.ctrl.set_crossed(v);
            }
        }
        for w in &mut self.walkers {
            w.step(self.x, self.plan, k);
        }
    }

    fn record(&mut self, k: i64, rec: &mut Recorder) -> Result<(), SynthError> {
        let view = self.x.view();
        for i in 0..self.vehicles.len() {
            let v = &mut self.vehicles[i];
            if v.track_done {
                continue;
            }
            let path = &self.x.routes()[v.route].path;
            let p = path.at(v.s);
            if view.contains(p.pos) {
                let t = v.track.get_or_insert_with(|| {
                    let id = self.next_vehicle_id;
                    self.next_vehicle_id += 1;
                    TrackBuf::new(id, k)
                });
                let (pos, yaw) = match &v.drv.wander {
                    None => (p.pos, p.dir.y.atan2(p.dir.x)),
                    Some(w) => {
                        let (off, slope) = w.at(v.s);
                        let left = glam::DVec2::new(-p.dir.y, p.dir.x);
                        let yaw = p.dir.y.atan2(p.dir.x) + slope.atan();
                        (p.pos + left * off, wrap_angle(yaw))
                    }
                };
                t.x.push(pos.x);
                t.y.push(pos.y);
                t.yaw.push(yaw);
            } else if v.track.is_some() {
                self.close_vehicle(i, rec)?;
            }
        }
        for w in &mut self.walkers {
            if w.track_done {
                continue;
            }
            let p = w.pos();
            if view.contains(p) {
                let t = w.track.get_or_insert_with(|| {
                    let id = self.next_walker_id;
                    self.next_walker_id += 1;
                    TrackBuf::new(id, k)
                });
                t.x.push(p.x);
                t.y.push(p.y);
            } else if let Some(mut t) = w.track.take() {
                w.track_done = true;
                add_tracking_noise(&mut t, &self.realism, &mut self.rng);
                rec.pedestrian(t)?;
            }
        }
        Ok(())
    }

    fn close_vehicle(&mut self, i: usize, rec: &mut Recorder) -> Result<(), SynthError> {
        let v = &mut self.vehicles[i];
        v.track_done = true;
        let Some(mut t) = v.track.take() else {
            return Ok(());
        };
        add_tracking_noise(&mut t, &self.realism, &mut self.rng);
        let r = &self.x.routes()[v.route];
        let inside = v
            .cross_frame
            .is_some_and(|f| f >= t.first_frame && f <= t.last_frame());
        let cross = if inside {
            match r.movement {
                Movement::Straight => CrossType::StraightCross,
                Movement::Left => CrossType::LeftTurn,
                Movement::Right => CrossType::RightTurn,
            }
        } else {
            CrossType::Others
        };
        let violation = if inside { v.label } else { Violation::None };
        rec.vehicle(
            t,
            VehInfo {
                class: v.class,
                length: v.length,
                width: v.width,
                cross,
                violation,
            },
        )
    }

    fn remove_finished(&mut self, rec: &mut Recorder) -> Result<(), SynthError> {
        let mut i = 0;
        while i < self.vehicles.len() {
            let v = &self.vehicles[i];
            if v.s - 0.5 * v.length > self.x.routes()[v.route].path.len() {
                self.close_vehicle(i, rec)?;
                self.vehicles.remove(i);
            } else {
                i += 1;
            }
        }
        let mut i = 0;
        while i < self.walkers.len() {
            if self.walkers[i].finished() {
                if let Some(mut t) = self.walkers[i].track.take() {
                    add_tracking_noise(&mut t, &self.realism, &mut self.rng);
                    rec.pedestrian(t)?;
                }
                self.walkers.remove(i);
            } else {
                i += 1;
            }
        }
        Ok(())
    }
}
