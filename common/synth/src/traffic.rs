//! How a vehicle decides its acceleration each 0.1 s step: IDM car following along its
//! route (leader in its own lane, in a lane it shares with another route before they
//! part, and in the exit lane it merges into), curve speeds from the path curvature,
//! the stop line (stop on red and yellow, with the dilemma-zone rule and the share of
//! red and yellow runners), gap acceptance where its path crosses or merges with a
//! route of higher priority (straight before left before right; on equal rank the
//! approach with green), keeping out of conflict points another vehicle occupies, and
//! yielding to pedestrians on crosswalks.
//!
//! With a [`Realism`] profile drivers differ (their own IDM parameters), react late
//! to their leader and to the green, accept gaps by their own critical gap, creep and
//! hesitate, and their desired acceleration fluctuates; all of it sits on top of the
//! rules above and is inert when the profile is off.
//!
//! Violations are steered so that the labelled shares match the configured ones: a
//! vehicle gets an opportunity to run a red when it is first in its lane facing red
//! (and again every 2 s while it waits there), and takes it with its class's relative
//! propensity while the labelled count is below `share × eligible crossings`.

use rand::Rng;
use rand::rngs::StdRng;

use kigan_data::AgentClass;
use kigan_data::sind::{LightState, Violation};

use super::layout::{Conflict, ConflictKind, Intersection, Movement, Route};
use super::population::Dynamics;
use super::realism::{History, LateralWander, Realism, V0_MARGIN};
use super::record::TrackBuf;
use super::signal::{FRAME_DT, SignalPlan};

/// Standstill distance kept to a stop line or a yield line (m).
const LINE_S0: f64 = 0.5;
/// How far ahead conflicts and crosswalks are looked at (m).
const LOOKAHEAD: f64 = 60.0;
/// Maximum rate at which acceleration may rise (m/s³); braking may rise at once.
const JERK: f64 = 8.0;
/// A vehicle that would need more than this share of its hard braking limit to stop
/// at the yellow onset is in the dilemma zone and goes on without a violation.
const DILEMMA_SHARE: f64 = 0.6;
/// Grid of the curve-speed profiles (m).
pub(crate) const PROFILE_STEP: f64 = 0.5;

/// Why a vehicle goes at a yellow or red.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum GoReason {
    /// Could not stop comfortably at yellow onset (legal).
    Dilemma,
    /// Could have stopped but ran the yellow (labelled).
    YellowRun,
    /// Ran the red on purpose (labelled).
    RedRun,
    /// Could not stop any more even braking hard (labelled if it crosses on red).
    Forced,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Decision {
    Undecided,
    Stop,
    Go(GoReason),
}

/// One driver's parameters.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Driver {
    pub v0: f64,
    pub dynamics: Dynamics,
    /// Reaction delay in frames (0: instantaneous).
    pub delay: usize,
    /// Critical gap of a turner that gives way (s; 0: the built-in rule alone).
    pub critical_gap: f64,
    /// How far past the yield line the driver creeps while waiting (m).
    pub creep: f64,
    /// How long an acceptable gap must have lasted before a stopped driver goes (s).
    pub hesitation: f64,
    /// Lateral offset from the path as written.
    pub wander: Option<LateralWander>,
}

impl Driver {
    /// The idealised driver of a class: its dynamics, no delay, no traits.
    pub(crate) fn plain(v0: f64, dynamics: Dynamics) -> Driver {
        Driver {
            v0,
            dynamics,
            delay: 0,
            critical_gap: 0.0,
            creep: 0.0,
            hesitation: 0.0,
            wander: None,
        }
    }
}

#[derive(Debug, Clone)]
pub(crate) struct Vehicle {
    pub class: AgentClass,
    pub class_idx: usize,
    pub route: usize,
    pub s: f64,
    pub v: f64,
    pub a: f64,
    pub length: f64,
    pub width: f64,
    pub drv: Driver,
    pub decision: Decision,
    pub decision_run: usize,
    pub next_red_try: f64,
    pub crossed: bool,
    pub cross_frame: Option<i64>,
    pub label: Violation,
    /// Yield checks are waived for conflicts up to this arc length (gap accepted).
    pub yield_commit: f64,
    pub stopped_since: Option<f64>,
    /// Pushing through the box after being stuck there (see `control`).
    pub forcing: bool,
    /// Ornstein–Uhlenbeck acceleration noise (m/s²; 0 without speed noise).
    pub a_noise: f64,
    /// Since when a stopped yielding driver has seen an acceptable gap.
    pub gap_ok_since: Option<f64>,
    /// Creeping forward while waiting for a gap.
    pub creeping: bool,
    /// (s, v) over the last frames, newest last (kept only with reaction delays).
    pub past: History,
    pub track: Option<TrackBuf>,
    pub track_done: bool,
}

/// The violation controller (see the module documentation).
#[derive(Debug, Clone, Default)]
pub(crate) struct Violations {
    pub red_share: f64,
    pub yellow_share: f64,
    pub eligible: u64,
    pub red: u64,
    pub yellow: u64,
    pub red_pending: i64,
    pub yellow_pending: i64,
    /// Diagnostics: red opportunities, how many were wanted, how many were not safe.
    pub red_chances: u64,
    pub red_wanted: u64,
    pub red_not_safe: u64,
    pub yellow_chances: u64,
}

impl Violations {
    fn deficit(share: f64, eligible: u64, done: u64, pending: i64) -> f64 {
        share * (eligible + 1) as f64 - (done as f64 + pending as f64)
    }

    /// Whether this opportunity is taken: never without a deficit, otherwise with the
    /// class's relative propensity, raised (at most threefold) as the deficit grows.
    fn take(deficit: f64, w: f64, rng: &mut StdRng) -> bool {
        if deficit <= 0.0 {
            return false;
        }
        let p = (w * (1.0 + (deficit - 1.0).max(0.0)).min(3.0)).min(1.0);
        rng.random::<f64>() < p
    }

    /// Clears the decision of a vehicle that has just crossed its stop line.
    pub(crate) fn set_crossed(&mut self, v: &mut Vehicle) {
        self.set(v, Decision::Undecided);
    }

    fn set(&mut self, v: &mut Vehicle, d: Decision) {
        match v.decision {
            Decision::Go(GoReason::RedRun) => self.red_pending -= 1,
            Decision::Go(GoReason::YellowRun) => self.yellow_pending -= 1,
            _ => {}
        }
        match d {
            Decision::Go(GoReason::RedRun) => self.red_pending += 1,
            Decision::Go(GoReason::YellowRun) => self.yellow_pending += 1,
            _ => {}
        }
        v.decision = d;
    }
}

/// What the rest of the world looks like to one vehicle during a step.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Snap {
    pub s: f64,
    pub v: f64,
    pub len: f64,
    pub route: usize,
}

/// A pedestrian on a crosswalk, as drivers see it.
#[derive(Debug, Clone, Copy)]
pub(crate) struct PedOnWalk {
    pub u: f64,
    pub dir: f64,
    pub v: f64,
}

pub(crate) struct Ctx<'a> {
    pub x: &'a Intersection,
    pub plan: &'a SignalPlan,
    pub snaps: &'a [Snap],
    /// Vehicle indices per route, sorted by `s`.
    pub by_route: &'a [Vec<usize>],
    /// Position of each vehicle in its route's list.
    pub rank: &'a [usize],
    pub peds: &'a [Vec<PedOnWalk>],
    /// Curve-speed profile per route and class index.
    pub profiles: &'a [Vec<Vec<f64>>],
    /// Relative red-running propensity per class index.
    pub red_w: &'a [f64],
    pub frame: i64,
    pub t: f64,
    pub right_on_red: bool,
    pub realism: &'a Realism,
    /// (s, v) history per vehicle (empty without reaction delays).
    pub past: &'a [History],
}

/// The control of one step: acceleration, and the largest centre position allowed at
/// the end of the step (a hard guarantee against running into a leader or a stop line
/// the vehicle has decided to stop at).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Control {
    pub a: f64,
    pub limit: f64,
}

pub(crate) fn idm(d: &Dynamics, v: f64, v0: f64, gap: f64, dv: f64, s0: f64) -> f64 {
    let s_star = s0 + (v * d.headway + v * dv / (2.0 * (d.a_max * d.b_comf).sqrt())).max(0.0);
    let g = gap.max(0.01);
    d.a_max * (1.0 - (v / v0.max(0.1)).powi(4) - (s_star / g).powi(2))
}

/// Distance covered in `t` seconds accelerating at `a` up to `vmax`.
fn coverable(t: f64, v: f64, a: f64, vmax: f64) -> f64 {
    if t <= 0.0 {
        return 0.0;
    }
    let vmax = vmax.max(v);
    let t1 = ((vmax - v) / a).min(t);
    v * t1 + 0.5 * a * t1 * t1 + vmax * (t - t1)
}

/// Time to cover `d` metres accelerating at `a` up to `vmax`.
pub(crate) fn time_to_cover(d: f64, v: f64, a: f64, vmax: f64) -> f64 {
    if d <= 0.0 {
        return 0.0;
    }
    let vmax = vmax.max(v).max(0.5);
    let t1 = (vmax - v) / a;
    let d1 = v * t1 + 0.5 * a * t1 * t1;
    if d1 >= d {
        (-v + (v * v + 2.0 * a * d).sqrt()) / a
    } else {
        t1 + (d - d1) / vmax
    }
}

pub(crate) fn profile_at(p: &[f64], s: f64) -> f64 {
    if p.is_empty() {
        return f64::INFINITY;
    }
    let i = ((s / PROFILE_STEP).floor().max(0.0) as usize).min(p.len() - 1);
    let j = (i + 1).min(p.len() - 1);
    p[i].min(p[j])
}

/// Curve-speed profile of a path for one class: the lateral-acceleration speed
/// (85 % of the limit) braked back at the comfortable deceleration.
pub(crate) fn speed_profile(path: &super::geom::Path, d: &Dynamics) -> Vec<f64> {
    let n = (path.len() / PROFILE_STEP).ceil() as usize + 2;
    let a_lat = 0.85 * d.a_lat_max;
    let mut v: Vec<f64> = (0..n)
        .map(|i| {
            let s = i as f64 * PROFILE_STEP;
            let k = path
                .at(s)
                .curvature
                .abs()
                .max(path.at(s + 0.5 * PROFILE_STEP).curvature.abs());
            if k > 1e-6 {
                (a_lat / k).sqrt().min(d.v0_max)
            } else {
                d.v0_max
            }
        })
        .collect();
    for i in (0..n - 1).rev() {
        let lim = (v[i + 1] * v[i + 1] + 2.0 * d.b_comf * PROFILE_STEP).sqrt();
        if lim < v[i] {
            v[i] = lim;
        }
    }
    v
}

struct Leader {
    /// Index of the leader and what its arc length is shifted by to be on this route.
    idx: usize,
    offset: f64,
    gap: f64,
    v: f64,
    rear: f64,
    same_lane_before_bar: bool,
    /// Found through a merge (another route into the same exit lane).
    merged: bool,
}

fn find_leader(i: usize, r: &Route, ctx: &Ctx) -> Option<Leader> {
    let me = ctx.snaps[i];
    let front = me.s + 0.5 * me.len;
    let mut best: Option<Leader> = None;
    let mut consider = |j: usize, s_proj: f64, same_lane: bool, merged: bool| {
        let o = ctx.snaps[j];
        let rear = s_proj - 0.5 * o.len;
        let gap = rear - front;
        if best.as_ref().is_none_or(|b| gap < b.gap) {
            let before_bar = same_lane && o.s + 0.5 * o.len < r.s_bar;
            best = Some(Leader {
                idx: j,
                offset: s_proj - o.s,
                gap,
                v: o.v,
                rear,
                same_lane_before_bar: before_bar,
                merged,
            });
        }
    };
    let own = &ctx.by_route[me.route];
    if let Some(&j) = own.get(ctx.rank[i] + 1) {
        consider(j, ctx.snaps[j].s, true, false);
    }
    for &(b, until) in &r.prefix {
        let list = &ctx.by_route[b];
        let k = list.partition_point(|&j| ctx.snaps[j].s <= me.s);
        if let Some(&j) = list.get(k) {
            let o = ctx.snaps[j];
            if o.s - 0.5 * o.len < until {
                consider(j, o.s, true, false);
            }
        }
    }
    for sf in &r.suffix {
        let list = &ctx.by_route[sf.other];
        let k = list.partition_point(|&j| ctx.snaps[j].s - sf.offset <= me.s);
        for &j in list.iter().skip(k).take(4) {
            let o = ctx.snaps[j];
            if o.s + 0.5 * o.len >= sf.other_merge - 2.0 {
                consider(j, o.s - sf.offset, false, true);
                break;
            }
        }
    }
    best
}

/// True when route `a` must give way to route `b` at a conflict.
fn yields_to(a: &Route, b: &Route, ctx: &Ctx) -> bool {
    let (ra, rb) = (a.movement.rank(), b.movement.rank());
    if ra != rb {
        return ra > rb;
    }
    let ga = ctx.plan.approach_state(a.approach, ctx.frame) == LightState::Green;
    let gb = ctx.plan.approach_state(b.approach, ctx.frame) == LightState::Green;
    !ga && gb && a.approach != b.approach
}

/// Vehicles of route `c.other` near the conflict area (`c.other_s` ± `c.zone`), with
/// the distance of their front to the area (negative inside it); vehicles whose rear
/// has left the area are skipped.
fn around<'c>(c: &'c Conflict, ctx: &'c Ctx<'c>) -> impl Iterator<Item = (Snap, f64)> + 'c {
    let list = &ctx.by_route[c.other];
    let k = list.partition_point(|&j| ctx.snaps[j].s < c.other_s - 80.0);
    list[k..]
        .iter()
        .map(move |&j| {
            let o = ctx.snaps[j];
            (o, c.other_s - c.zone - (o.s + 0.5 * o.len))
        })
        .filter(move |(o, _)| o.s - 0.5 * o.len <= c.other_s + c.zone)
}

/// What is going on at a conflict point of another route.
struct ConflictView {
    /// A vehicle's body is in the conflict area.
    occupied: bool,
    /// Earliest arrival (s) of a vehicle not yet through; stopped vehicles away from
    /// the point do not count.
    eta: f64,
    /// Earliest arrival of a vehicle already past its stop line (committed).
    boxed_eta: f64,
}

fn conflict_state(c: &Conflict, ctx: &Ctx) -> ConflictView {
    let s_bar = ctx.x.routes()[c.other].s_bar;
    let mut view = ConflictView {
        occupied: false,
        eta: f64::INFINITY,
        boxed_eta: f64::INFINITY,
    };
    for (o, dist) in around(c, ctx) {
        if dist <= 0.0 {
            view.occupied = true;
            view.eta = 0.0;
            view.boxed_eta = 0.0;
            continue;
        }
        if o.v < 0.1 && dist > 2.0 {
            continue;
        }
        let eta = dist / o.v.max(0.1);
        view.eta = view.eta.min(eta);
        if o.s > s_bar {
            view.boxed_eta = view.boxed_eta.min(eta);
        }
    }
    view
}

/// Whether pedestrians on a crosswalk hit keep a vehicle that needs `t_clear` to pass.
fn peds_block(peds: &[PedOnWalk], u: f64, t_clear: f64) -> bool {
    peds.iter().any(|p| {
        let du = u - p.u;
        du.abs() < 2.5 || (du * p.dir > 0.0 && du.abs() < p.v * t_clear + 2.5)
    })
}

/// How far past its front a red runner checks its way before it goes (m); beyond, it
/// gives way conflict by conflict like any vehicle without priority.
const RUN_CHECK: f64 = 12.0;

/// True when a vehicle may run the light now: nothing is in its way, and every vehicle
/// with right of way that would reach one of its conflict areas while it is there
/// could still stop firmly (5 m/s²) when it arrives.
fn safe_to_run(me: &Vehicle, r: &Route, ctx: &Ctx) -> bool {
    let front = me.s + 0.5 * me.length;
    let d = &me.drv.dynamics;
    for c in r
        .conflicts
        .iter()
        .filter(|c| c.my_s + c.zone > front && c.my_s - c.zone - front < RUN_CHECK)
    {
        let reach = time_to_cover(c.my_s - c.zone - front, me.v, d.a_max, me.drv.v0);
        let clear = time_to_cover(
            c.my_s + c.zone + me.length - front,
            me.v,
            d.a_max,
            me.drv.v0,
        );
        // Routes that give way to this one only matter if something is in the way.
        let gives_way = yields_to(&ctx.x.routes()[c.other], r, ctx);
        for (o, dist) in around(c, ctx) {
            if dist <= 0.0 {
                return false;
            }
            if gives_way || dist / o.v.max(0.1) > clear + 0.5 {
                continue;
            }
            let then = dist - o.v * reach;
            if then < o.v * o.v / 10.0 + 2.0 {
                return false;
            }
        }
    }
    for h in &r.crosswalks {
        if h.s_out > front && h.s_in - front < RUN_CHECK {
            let clear = time_to_cover(h.s_out - front + me.length, me.v, d.a_max, me.drv.v0);
            if peds_block(&ctx.peds[h.crosswalk], h.u, clear) {
                return false;
            }
        }
    }
    true
}

/// The signal's stop target for the front of the vehicle, if it must stop.
fn signal_stop(
    me: &mut Vehicle,
    r: &Route,
    lane_front: bool,
    ctx: &Ctx,
    ctrl: &mut Violations,
    rng: &mut StdRng,
) -> Option<f64> {
    if me.crossed || (r.movement == Movement::Right && ctx.right_on_red) {
        return None;
    }
    let light = r.approach.light();
    let st = ctx.plan.state(light, ctx.frame);
    let run = ctx.plan.run_id(light, ctx.frame);
    let d = me.drv.dynamics;
    let front = me.s + 0.5 * me.length;
    let dist = r.s_bar - front;
    let stop_at = r.s_bar - 0.05;
    let b_need = if dist > 0.3 {
        me.v * me.v / (2.0 * (dist - 0.3))
    } else if me.v > 0.3 {
        f64::INFINITY
    } else {
        0.0
    };
    if st == LightState::Green {
        // A driver stopping for the red notices the green one reaction delay late (the
        // run is marked as seen once it has, so a driver released once stays so).
        if me.drv.delay > 0
            && me.decision_run != run
            && !matches!(me.decision, Decision::Go(_))
            && ctx.plan.time_in_state(light, ctx.frame) < me.drv.delay as f64 * FRAME_DT
        {
            return Some(stop_at);
        }
        ctrl.set(me, Decision::Undecided);
        me.decision_run = run;
        return None;
    }
    if me.decision_run != run {
        ctrl.set(me, Decision::Undecided);
        me.decision_run = run;
        me.next_red_try = ctx.t;
    }
    let eligible = r.movement != Movement::Right;
    match st {
        LightState::Yellow => {
            let t_left = ctx.plan.time_to_change(light, ctx.frame);
            let reach = coverable(t_left - 0.15, me.v, d.a_max, me.drv.v0) > dist + 0.2;
            // Dilemma zone: stopping would take more than firm braking (60 % of the
            // hard limit), so going on is legal.
            let dilemma = DILEMMA_SHARE * d.b_max;
            // Chances are scarce (the window between firm stopping and reaching the line
            // in time is short), so every one is taken while there is a deficit; who
            // is in the window decides the class mix.
            let w = 1.0;
            let chance = move |ctrl: &mut Violations, rng: &mut StdRng| {
                ctrl.yellow_chances += 1;
                Violations::take(
                    Violations::deficit(
                        ctrl.yellow_share,
                        ctrl.eligible,
                        ctrl.yellow,
                        ctrl.yellow_pending,
                    ),
                    w,
                    rng,
                )
            };
            match me.decision {
                Decision::Undecided => {
                    me.next_red_try = ctx.t + 0.5;
                    let dec = if b_need > dilemma {
                        if reach {
                            Decision::Go(GoReason::Dilemma)
                        } else if b_need <= d.b_max {
                            Decision::Stop
                        } else {
                            Decision::Go(GoReason::Forced)
                        }
                    } else if eligible && reach && chance(ctrl, rng) {
                        Decision::Go(GoReason::YellowRun)
                    } else {
                        Decision::Stop
                    };
                    ctrl.set(me, dec);
                }
                // A vehicle that meant to stop may still decide to run while it can.
                Decision::Stop
                    if eligible && reach && b_need <= dilemma && ctx.t >= me.next_red_try =>
                {
                    me.next_red_try = ctx.t + 0.5;
                    if chance(ctrl, rng) {
                        ctrl.set(me, Decision::Go(GoReason::YellowRun));
                    }
                }
                _ => {}
            }
        }
        _ => {
            if !matches!(
                me.decision,
                Decision::Go(GoReason::RedRun | GoReason::Forced)
            ) {
                if b_need > d.b_max && dist > -0.5 {
                    ctrl.set(me, Decision::Go(GoReason::Forced));
                } else {
                    let range = (me.v * me.v / (2.0 * d.b_comf) + 5.0).max(15.0);
                    if eligible && lane_front && dist < range && ctx.t >= me.next_red_try {
                        let waiting = me.v < 0.5;
                        me.next_red_try = ctx.t + 2.0;
                        let w = ctx.red_w[me.class_idx] * if waiting { 0.5 } else { 1.0 };
                        let want = Violations::take(
                            Violations::deficit(
                                ctrl.red_share,
                                ctrl.eligible,
                                ctrl.red,
                                ctrl.red_pending,
                            ),
                            w,
                            rng,
                        );
                        ctrl.red_chances += 1;
                        ctrl.red_wanted += u64::from(want);
                        let safe = want && safe_to_run(me, r, ctx);
                        ctrl.red_not_safe += u64::from(want && !safe);
                        if want && !safe {
                            // Wants to go: watches for a gap.
                            me.next_red_try = ctx.t + 0.5;
                        }
                        if safe {
                            ctrl.set(me, Decision::Go(GoReason::RedRun));
                        } else {
                            ctrl.set(me, Decision::Stop);
                        }
                    } else if me.decision == Decision::Go(GoReason::Dilemma)
                        || me.decision == Decision::Go(GoReason::YellowRun)
                    {
                        ctrl.set(me, Decision::Stop);
                    }
                }
            }
        }
    }
    match me.decision {
        Decision::Go(_) => None,
        _ => Some(stop_at),
    }
}

/// Plans one vehicle's step.
pub(crate) fn control(
    i: usize,
    me: &mut Vehicle,
    ctx: &Ctx,
    ctrl: &mut Violations,
    rng: &mut StdRng,
) -> Control {
    let r = &ctx.x.routes()[me.route];
    let d = me.drv.dynamics;
    let v = me.v;
    let v0 = me.drv.v0;
    let front = me.s + 0.5 * me.length;
    let mut a = d.a_max * (1.0 - (v / v0).powi(4));
    if ctx.realism.speed_noise.is_some() {
        // The fluctuation rides on the free-road term only, and stays under top speed.
        a = (a + me.a_noise).min((d.v0_max - V0_MARGIN - v) / FRAME_DT);
    }
    let mut limit = f64::INFINITY;
    // A vehicle stuck in the box for 20 s pushes through until it leaves the box,
    // ignoring vehicles met through merges and conflict points: this breaks the rare
    // circular waits (gridlock) that conflict rules alone can form.
    if me.s > r.s_exit {
        me.forcing = false;
    } else if me.s > r.s_bar && me.stopped_since.is_some_and(|t0| ctx.t - t0 > 20.0) {
        me.forcing = true;
    }
    let stuck = me.forcing;
    let leader = find_leader(i, r, ctx).filter(|l| !(stuck && l.merged));
    let mut lane_front = true;
    if let Some(l) = &leader {
        a = a.min(idm(&d, v, v0, l.gap, v - l.v, d.s0));
        if let Some(h) = ctx.past.get(l.idx).filter(|_| me.drv.delay > 0) {
            // The leader as seen one reaction delay ago, extrapolated over the delay.
            if let Some(&(s_then, v_then)) = h.get(h.len().saturating_sub(1 + me.drv.delay)) {
                let tau = me.drv.delay as f64 * FRAME_DT;
                let seen_rear = s_then + l.offset + v_then * tau - 0.5 * ctx.snaps[l.idx].len;
                a = a.min(idm(&d, v, v0, seen_rear - front, v - v_then, d.s0));
            }
        }
        // A leader met through a merge at (nearly) no gap — two vehicles reached the
        // merge side by side — is braked for but not turned into a wall: it pulls away.
        if !l.merged || l.gap >= 0.3 {
            limit = limit.min((l.rear - 0.05 - 0.5 * me.length).max(me.s));
        }
        lane_front = !l.same_lane_before_bar;
    }
    // Curve speeds.
    let prof = &ctx.profiles[me.route][me.class_idx];
    let ds = (v * FRAME_DT).max(0.05);
    let vp = profile_at(prof, me.s + ds);
    if vp < v + 2.0 {
        a = a.min((vp * vp - v * v) / (2.0 * ds));
    }
    let line = |a: &mut f64, at: f64| {
        *a = a.min(idm(&d, v, v0, at - front, v, LINE_S0));
    };
    // Signal.
    if let Some(stop) = signal_stop(me, r, lane_front, ctx, ctrl, rng) {
        line(&mut a, stop);
        // Never beyond the line; one already a hair past the stop target stays put.
        limit = limit.min((stop - 0.5 * me.length).max(me.s));
    }
    let can_stop = |at: f64| {
        let g = at - front - 0.1;
        g > 0.0 && v * v / (2.0 * g) <= d.b_max
    };
    // Conflicts: occupancy for everyone, gap acceptance for the yielding side, all gaps
    // of the box checked at the first yield line.
    if !stuck {
        let mut first_yield_line: Option<f64> = None;
        let mut first_zone = f64::INFINITY;
        let mut yield_blocked = false;
        let weaving =
            me.decision == Decision::Go(GoReason::RedRun) || me.label == Violation::RedLightRunning;
        let mut weave_blocked = false;
        let critical_gap = if me.drv.critical_gap > 0.0
            && (r.movement == Movement::Left
                || (r.movement == Movement::Right
                    && ctx.plan.approach_state(r.approach, ctx.frame) != LightState::Green))
        {
            me.drv.critical_gap
        } else {
            0.0
        };
        for c in r
            .conflicts
            .iter()
            .filter(|c| c.my_s + c.zone > front && c.my_s - front < LOOKAHEAD)
        {
            let other = &ctx.x.routes()[c.other];
            let start = c.my_s - c.zone;
            let yl = start
                - if c.kind == ConflictKind::Merge {
                    0.3
                } else {
                    1.0
                };
            let view = conflict_state(c, ctx);
            if view.occupied && front < start {
                let at = if front < yl { yl } else { start - 0.1 };
                if can_stop(at) {
                    line(&mut a, at);
                }
            } else if front < yl && view.boxed_eta.is_finite() {
                // First come, first served with vehicles already committed in the box.
                let mine = time_to_cover(start - front, v, d.a_max, v0);
                if view.boxed_eta + 0.3 < mine && can_stop(yl) {
                    line(&mut a, yl);
                }
            }
            if c.my_s > me.yield_commit && front < yl + 0.5 && yields_to(r, other, ctx) {
                if first_yield_line.is_none() {
                    first_yield_line = Some(yl);
                    first_zone = start;
                }
                let safety = if c.kind == ConflictKind::Merge {
                    1.5
                } else {
                    1.0
                };
                let clear = time_to_cover(c.my_s + c.zone + me.length - front, v, d.a_max, v0);
                let blocked = view.eta < (clear + safety).max(critical_gap);
                if weaving {
                    // A red runner works through the box one conflict at a time.
                    if blocked && can_stop(yl) {
                        line(&mut a, yl);
                        weave_blocked = true;
                    } else if !weave_blocked
                        && (blocked || yl - front < 1.0 + v * v / (2.0 * d.b_comf))
                    {
                        me.yield_commit = me.yield_commit.max(c.my_s);
                    }
                } else if blocked {
                    yield_blocked = true;
                }
            }
        }
        if let Some(first) = first_yield_line.filter(|_| !weaving) {
            let stopped = v < 0.5;
            if yield_blocked || !stopped {
                me.gap_ok_since = None;
            } else if me.drv.hesitation > 0.0 {
                // A hesitant driver goes only once the gap has lasted a while.
                let since = *me.gap_ok_since.get_or_insert(ctx.t);
                yield_blocked = ctx.t - since < me.drv.hesitation;
            }
            if yield_blocked
                && me.drv.creep > 0.0
                && !me.creeping
                && me.stopped_since.is_some_and(|t0| ctx.t - t0 >= 1.0)
            {
                me.creeping = true;
            }
            let target = if me.creeping {
                // Never so far that the front (0.5 m short of the target) enters the area.
                (first + me.drv.creep).min(first_zone - 0.3).max(first)
            } else {
                first
            };
            if yield_blocked {
                if can_stop(target) {
                    line(&mut a, target);
                } else {
                    me.yield_commit = r.s_exit + 5.0;
                }
            } else if first - front < 1.0 + v * v / (2.0 * d.b_comf) {
                me.yield_commit = r.s_exit + 5.0;
            }
        }
        // Pedestrians.
        for h in &r.crosswalks {
            let at = h.s_in - 1.0;
            if front < h.s_in - 0.3 && h.s_in - front < LOOKAHEAD {
                let clear = time_to_cover(h.s_out - front + me.length, v, d.a_max, v0);
                if peds_block(&ctx.peds[h.crosswalk], h.u, clear) && can_stop(at) {
                    line(&mut a, at);
                }
            }
        }
    }
    let mut a = a.clamp(-d.b_max, d.a_max);
    if a > me.a {
        a = a.min(me.a + JERK * FRAME_DT);
    }
    Control { a, limit }
}
