//! The intersection the generator drives on: SinD's Tianjin crossing in SinD's ground
//! frame (x east, y north, metres), idealised to axis-aligned arms. Every number below
//! was read off `maps/tianjin_lanelet2.osm` (nodes converted from the map's local
//! lat/lon with 6 378 137 m · rad, which puts the named lane-boundary nodes `W_0..6`,
//! `E_0..6`, `N_0..4`, `S_0..4` on the crosswalk edges) and rounded to 0.1 m:
//!
//! * east–west road: three lanes each way (boundaries y = 6.6 / 10.1 / 13.1 / 16.1 |
//!   16.5 / 19.4 / 22.5 / 26.0 on the west and east arms), north–south road two each
//!   way (x = 5.2 / 9.3 / 12.7 | 12.8 / 16.9 / 20.7 north, 6.9 / 10.9 / 14.6 | 14.6 /
//!   18.2 / 22.1 south — the south arm sits 1.8 m east of the north arm);
//! * stop lines at x = −4.4 (west), x = 33.5 (east), y = 34.7 (north), y = −2.4 (south);
//! * crosswalks 6.1–6.3 m wide just inside the box whose edges are x = −1.7 / 31.1,
//!   y = −0.3 / 32.6 (the outer zebra lines);
//! * the mapped area, which is the recorded field of view: x −26.4..58.0, y −10.1..44.0.
//!
//! On top of the map: a 1.2 m non-motorised strip along each curb (bicycles, tricycles
//! and the electric two-wheelers SinD labels motorcycles ride there), lane use
//! EW inner = left, middle = straight, outer = straight + right; NS inner = left +
//! straight, outer = straight + right. Routes (lane → movement → exit lane) are lines
//! joined by G2 blends through the box; their pairwise interactions (shared start,
//! merge into one exit lane, crossing points) and crosswalk crossings are precomputed
//! here so the simulation only looks things up.

use glam::DVec2;

use super::geom::{Path, PathBuilder};

/// Width of the non-motorised strip along each curb (m).
pub const BIKE_STRIP_WIDTH: f64 = 1.2;
/// Simulated road before each stop line (m); vehicles queue here out of view.
const UPSTREAM: f64 = 150.0;
/// Simulated road past the view edge on each exit (m).
const EXIT_OVERRUN: f64 = 30.0;
/// Paths closer than this are one lane: bodies on them would touch (m).
const SAME_LANE: f64 = 2.0;

/// An arm of the intersection, named by compass direction. For a vehicle it is the arm
/// it arrives from: `West` traffic drives east.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Approach {
    North,
    East,
    South,
    West,
}

impl Approach {
    /// All arms, in index order.
    pub const ALL: [Approach; 4] = [
        Approach::North,
        Approach::East,
        Approach::South,
        Approach::West,
    ];

    /// 0..4 in [`Approach::ALL`] order.
    pub fn index(self) -> usize {
        self as usize
    }

    /// Direction of travel of vehicles arriving from this arm.
    pub fn inbound_dir(self) -> DVec2 {
        match self {
            Approach::North => DVec2::new(0.0, -1.0),
            Approach::East => DVec2::new(-1.0, 0.0),
            Approach::South => DVec2::new(0.0, 1.0),
            Approach::West => DVec2::new(1.0, 0.0),
        }
    }

    /// The arm a vehicle from here leaves by when it makes `m`.
    pub fn exit_for(self, m: Movement) -> Approach {
        use Approach::*;
        match (self, m) {
            (North, Movement::Straight) => South,
            (South, Movement::Straight) => North,
            (East, Movement::Straight) => West,
            (West, Movement::Straight) => East,
            (West, Movement::Left) => North,
            (North, Movement::Left) => East,
            (East, Movement::Left) => South,
            (South, Movement::Left) => West,
            (West, Movement::Right) => South,
            (South, Movement::Right) => East,
            (East, Movement::Right) => North,
            (North, Movement::Right) => West,
        }
    }

    /// True for the north and south arms (the NS signal group).
    pub fn is_north_south(self) -> bool {
        matches!(self, Approach::North | Approach::South)
    }

    /// The 1-based SinD light number (`Traffic light N` column) facing this
    /// approach: the far-side head ahead of its lanes (`tianjin_traffic_lights.png`;
    /// 1, 4, 5, 8 are the NS group, 2, 3, 6, 7 the EW group). The generator writes
    /// every head of a group with the group's state.
    pub fn light(self) -> usize {
        match self {
            Approach::North => 4,
            Approach::South => 8,
            Approach::West => 6,
            Approach::East => 2,
        }
    }

    /// Lower-case name.
    pub fn as_str(self) -> &'static str {
        match self {
            Approach::North => "north",
            Approach::East => "east",
            Approach::South => "south",
            Approach::West => "west",
        }
    }

    /// Sign of the inbound direction along the arm's axis (x for E/W, y for N/S).
    fn along_sign(self) -> f64 {
        match self {
            Approach::West | Approach::South => 1.0,
            Approach::East | Approach::North => -1.0,
        }
    }

    /// The point at (along, lateral) in this arm's axes.
    fn point(self, along: f64, lateral: f64) -> DVec2 {
        if self.is_north_south() {
            DVec2::new(lateral, along)
        } else {
            DVec2::new(along, lateral)
        }
    }

    /// (along, lateral) of a point in this arm's axes.
    fn coords(self, p: DVec2) -> (f64, f64) {
        if self.is_north_south() {
            (p.y, p.x)
        } else {
            (p.x, p.y)
        }
    }
}

/// A movement through the intersection.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Movement {
    Straight,
    Left,
    Right,
}

impl Movement {
    /// All movements.
    pub const ALL: [Movement; 3] = [Movement::Straight, Movement::Left, Movement::Right];

    /// 0..3 in [`Movement::ALL`] order.
    pub fn index(self) -> usize {
        self as usize
    }

    /// Priority rank at a conflict: straight before left before right.
    pub(crate) fn rank(self) -> u8 {
        match self {
            Movement::Straight => 0,
            Movement::Left => 1,
            Movement::Right => 2,
        }
    }
}

/// Motor lane or the non-motorised curb strip.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum LaneKind {
    Motor,
    Bike,
}

/// One lane of one arm. Motor lanes count from the road centre (`index` 0 = inner);
/// the curb strip is `kind: Bike, index: 0`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct LaneId {
    pub arm: Approach,
    /// Towards the intersection (before a stop line) or away from it.
    pub inbound: bool,
    pub kind: LaneKind,
    pub index: u8,
}

/// A lane of an arm: a band across the arm and a centreline that every vehicle of the
/// lane follows exactly.
#[derive(Debug, Clone)]
pub struct Lane {
    pub id: LaneId,
    /// The band (min, max) in the arm's lateral coordinate (x for N/S arms, y for E/W).
    pub band: (f64, f64),
    /// Centreline from its upstream end to its downstream end: for inbound lanes from
    /// the simulated start to the stop line, for outbound lanes from the box edge to
    /// past the view edge.
    pub centreline: (DVec2, DVec2),
    /// Movements allowed from an inbound lane (empty for outbound lanes).
    pub movements: Vec<Movement>,
}

/// A stop line across the inbound lanes of one approach.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StopBar {
    pub approach: Approach,
    /// End points of the line (centre-line side first, curb side second).
    pub a: DVec2,
    pub b: DVec2,
    /// Direction of travel of the approach.
    pub dir: DVec2,
}

impl StopBar {
    /// Signed distance of `p` past the line along the direction of travel
    /// (negative before the line).
    pub fn signed_distance(&self, p: DVec2) -> f64 {
        (p - self.a).dot(self.dir)
    }

    /// True when `p` lies within the lateral extent of the line (± `margin`).
    pub fn covers(&self, p: DVec2, margin: f64) -> bool {
        let across = (self.b - self.a).normalize();
        let u = (p - self.a).dot(across);
        u >= -margin && u <= self.a.distance(self.b) + margin
    }

    /// Midpoint of the line.
    pub fn midpoint(&self) -> DVec2 {
        0.5 * (self.a + self.b)
    }
}

/// A crosswalk across one arm: pedestrians walk its axis from `a` to `b` or back.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Crosswalk {
    pub arm: Approach,
    /// Waiting points on the two kerbs (ends of the axis).
    pub a: DVec2,
    pub b: DVec2,
    /// Half the zebra width (m).
    pub half_width: f64,
    /// Corner indices (into the walkway corners) at `a` and at `b`.
    pub(crate) corners: (usize, usize),
}

impl Crosswalk {
    /// Unit vector from `a` to `b`.
    pub fn axis(&self) -> DVec2 {
        (self.b - self.a).normalize()
    }

    /// Length of the axis (m).
    pub fn length(&self) -> f64 {
        self.a.distance(self.b)
    }

    /// (along-axis from `a`, signed offset from the axis) of `p`.
    pub fn coords(&self, p: DVec2) -> (f64, f64) {
        let ax = self.axis();
        let d = p - self.a;
        (d.dot(ax), ax.perp_dot(d))
    }

    /// True when `p` is on the zebra.
    pub fn contains(&self, p: DVec2) -> bool {
        let (u, w) = self.coords(p);
        w.abs() <= self.half_width && u >= 0.0 && u <= self.length()
    }

    /// An approach whose green is this crosswalk's walk phase: pedestrians cross an arm
    /// while the traffic parallel to them has green.
    pub fn walk_with(&self) -> Approach {
        if self.arm.is_north_south() {
            Approach::West
        } else {
            Approach::North
        }
    }
}

/// An axis-aligned rectangle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rect {
    pub min: DVec2,
    pub max: DVec2,
}

impl Rect {
    /// True when `p` is inside (edges included).
    pub fn contains(&self, p: DVec2) -> bool {
        p.x >= self.min.x && p.x <= self.max.x && p.y >= self.min.y && p.y <= self.max.y
    }
}

/// What kind of interaction a conflict point is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ConflictKind {
    /// The two paths cross.
    Cross,
    /// The two paths join into one exit lane here.
    Merge,
}

/// A point where this route meets another one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Conflict {
    pub other: usize,
    pub my_s: f64,
    pub other_s: f64,
    pub kind: ConflictKind,
    /// Half-length of the conflict area along either path (m): longer for shallow
    /// crossings, where bodies overlap over a longer stretch.
    pub zone: f64,
}

/// Another route ending in the same exit lane: past the merge, a position `s` on the
/// other route is `s - offset` on this one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Suffix {
    pub other: usize,
    pub offset: f64,
    pub other_merge: f64,
}

/// Where a route crosses a crosswalk.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct CrosswalkHit {
    pub crosswalk: usize,
    pub s_in: f64,
    pub s_out: f64,
    /// Along-axis coordinate of the crossing.
    pub u: f64,
}

/// One way through the intersection: an inbound lane, a movement, an outbound lane and
/// the path joining them (line to the stop line, blend through the box, line out).
#[derive(Debug, Clone)]
pub struct Route {
    pub id: usize,
    pub approach: Approach,
    pub movement: Movement,
    pub kind: LaneKind,
    pub in_lane: LaneId,
    pub out_lane: LaneId,
    pub path: Path,
    /// Arc length of the stop line.
    pub s_bar: f64,
    /// Arc length of the box edge on the exit arm.
    pub s_exit: f64,
    /// Other routes from the same inbound lane and the arc length up to which the two
    /// paths coincide.
    pub(crate) prefix: Vec<(usize, f64)>,
    pub(crate) suffix: Vec<Suffix>,
    /// Crossing and merge points, sorted by `my_s`.
    pub(crate) conflicts: Vec<Conflict>,
    pub(crate) crosswalks: Vec<CrosswalkHit>,
}

/// A corner of the walkway network: the two sidewalks that meet there, each as
/// (far end at the view edge, near end at the corner), 2 m behind the curb.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Corner {
    pub legs: [(DVec2, DVec2); 2],
}

struct ArmSpec {
    arm: Approach,
    /// Inbound lane boundaries, road centre → curb, in the lateral coordinate.
    inbound: &'static [f64],
    /// Along-coordinate of the stop line.
    bar: f64,
    /// Outbound lane boundaries, road centre → curb.
    outbound: &'static [f64],
    /// Along-coordinate of the box edge (outer zebra line).
    edge: f64,
    /// Along-coordinate of the view edge.
    view: f64,
}

const ARMS: [ArmSpec; 4] = [
    ArmSpec {
        arm: Approach::North,
        inbound: &[12.7, 9.3, 5.2],
        bar: 34.7,
        outbound: &[12.8, 16.9, 20.7],
        edge: 32.6,
        view: 44.0,
    },
    ArmSpec {
        arm: Approach::East,
        inbound: &[16.5, 19.4, 22.5, 26.0],
        bar: 33.5,
        outbound: &[16.5, 13.4, 10.2, 6.7],
        edge: 31.1,
        view: 58.0,
    },
    ArmSpec {
        arm: Approach::South,
        inbound: &[14.6, 18.2, 22.1],
        bar: -2.4,
        outbound: &[14.6, 10.9, 6.9],
        edge: -0.3,
        view: -10.1,
    },
    ArmSpec {
        arm: Approach::West,
        inbound: &[16.1, 13.1, 10.1, 6.6],
        bar: -4.4,
        outbound: &[16.2, 19.1, 22.1, 25.8],
        edge: -1.7,
        view: -26.4,
    },
];

/// Lane bands (centre → curb order) of one side of an arm: motor lanes, the outermost
/// narrowed by the curb strip, then the strip.
fn bands(bounds: &[f64]) -> (Vec<(f64, f64)>, (f64, f64)) {
    let n = bounds.len();
    let curb = bounds[n - 1];
    let towards_curb = (curb - bounds[0]).signum();
    let strip_inner = curb - towards_curb * BIKE_STRIP_WIDTH;
    let mut motor = Vec::new();
    for i in 0..n - 1 {
        let (a, b) = (
            bounds[i],
            if i == n - 2 {
                strip_inner
            } else {
                bounds[i + 1]
            },
        );
        motor.push((a.min(b), a.max(b)));
    }
    (motor, (strip_inner.min(curb), strip_inner.max(curb)))
}

fn mid(b: (f64, f64)) -> f64 {
    0.5 * (b.0 + b.1)
}

/// The generator's intersection: lanes, stop lines, crosswalks, routes and their
/// precomputed interactions.
#[derive(Debug, Clone)]
pub struct Intersection {
    lanes: Vec<Lane>,
    stop_bars: [StopBar; 4],
    crosswalks: Vec<Crosswalk>,
    routes: Vec<Route>,
    corners: Vec<Corner>,
    view: Rect,
    conflict_zone: Rect,
}

impl Intersection {
    /// SinD's Tianjin intersection (see the module documentation for the numbers).
    pub fn tianjin() -> Intersection {
        let mut lanes = Vec::new();
        let mut stop_bars = Vec::new();
        for spec in &ARMS {
            let arm = spec.arm;
            let sign = arm.along_sign();
            let start = spec.bar - sign * UPSTREAM;
            let (motor_in, strip_in) = bands(spec.inbound);
            let nm = motor_in.len();
            for (i, b) in motor_in.iter().enumerate() {
                let movements = match (arm.is_north_south(), i) {
                    (false, 0) => vec![Movement::Left],
                    (false, i) if i + 1 < nm => vec![Movement::Straight],
                    (false, _) => vec![Movement::Straight, Movement::Right],
                    (true, 0) => vec![Movement::Left, Movement::Straight],
                    (true, _) => vec![Movement::Straight, Movement::Right],
                };
                lanes.push(Lane {
                    id: LaneId {
                        arm,
                        inbound: true,
                        kind: LaneKind::Motor,
                        index: i as u8,
                    },
                    band: *b,
                    centreline: (arm.point(start, mid(*b)), arm.point(spec.bar, mid(*b))),
                    movements,
                });
            }
            lanes.push(Lane {
                id: LaneId {
                    arm,
                    inbound: true,
                    kind: LaneKind::Bike,
                    index: 0,
                },
                band: strip_in,
                centreline: (
                    arm.point(start, mid(strip_in)),
                    arm.point(spec.bar, mid(strip_in)),
                ),
                movements: vec![Movement::Straight, Movement::Left, Movement::Right],
            });
            let end = spec.view - sign * EXIT_OVERRUN;
            let (motor_out, strip_out) = bands(spec.outbound);
            for (i, b) in motor_out.iter().enumerate() {
                lanes.push(Lane {
                    id: LaneId {
                        arm,
                        inbound: false,
                        kind: LaneKind::Motor,
                        index: i as u8,
                    },
                    band: *b,
                    centreline: (arm.point(spec.edge, mid(*b)), arm.point(end, mid(*b))),
                    movements: Vec::new(),
                });
            }
            lanes.push(Lane {
                id: LaneId {
                    arm,
                    inbound: false,
                    kind: LaneKind::Bike,
                    index: 0,
                },
                band: strip_out,
                centreline: (
                    arm.point(spec.edge, mid(strip_out)),
                    arm.point(end, mid(strip_out)),
                ),
                movements: Vec::new(),
            });
            let (lo, hi) = (spec.inbound[0], spec.inbound[spec.inbound.len() - 1]);
            stop_bars.push(StopBar {
                approach: arm,
                a: arm.point(spec.bar, lo),
                b: arm.point(spec.bar, hi),
                dir: arm.inbound_dir(),
            });
        }
        let stop_bars = [stop_bars[0], stop_bars[1], stop_bars[2], stop_bars[3]];

        let corners = vec![
            // NW, NE, SE, SW; each sidewalk 2 m behind its curb.
            Corner {
                legs: [
                    (DVec2::new(-26.4, 27.8), DVec2::new(-2.5, 27.8)),
                    (DVec2::new(3.0, 44.0), DVec2::new(3.0, 34.0)),
                ],
            },
            Corner {
                legs: [
                    (DVec2::new(22.2, 44.0), DVec2::new(22.2, 34.0)),
                    (DVec2::new(58.0, 28.2), DVec2::new(32.5, 28.2)),
                ],
            },
            Corner {
                legs: [
                    (DVec2::new(58.0, 4.7), DVec2::new(32.5, 4.7)),
                    (DVec2::new(24.3, -10.1), DVec2::new(24.3, -1.5)),
                ],
            },
            Corner {
                legs: [
                    (DVec2::new(5.2, -10.1), DVec2::new(5.2, -1.5)),
                    (DVec2::new(-26.4, 4.6), DVec2::new(-2.5, 4.6)),
                ],
            },
        ];
        let crosswalks = vec![
            Crosswalk {
                arm: Approach::North,
                a: DVec2::new(2.9, 29.45),
                b: DVec2::new(23.5, 29.45),
                half_width: 3.1,
                corners: (0, 1),
            },
            Crosswalk {
                arm: Approach::East,
                a: DVec2::new(28.05, 27.2),
                b: DVec2::new(28.05, 5.15),
                half_width: 3.1,
                corners: (1, 2),
            },
            Crosswalk {
                arm: Approach::South,
                a: DVec2::new(5.05, 2.75),
                b: DVec2::new(24.95, 2.75),
                half_width: 3.0,
                corners: (3, 2),
            },
            Crosswalk {
                arm: Approach::West,
                a: DVec2::new(1.35, 27.8),
                b: DVec2::new(1.35, 5.45),
                half_width: 3.0,
                corners: (0, 3),
            },
        ];

        let mut me = Intersection {
            lanes,
            stop_bars,
            crosswalks,
            routes: Vec::new(),
            corners,
            view: Rect {
                min: DVec2::new(-26.4, -10.1),
                max: DVec2::new(58.0, 44.0),
            },
            conflict_zone: Rect {
                min: DVec2::new(-1.7, -0.3),
                max: DVec2::new(31.1, 32.6),
            },
        };
        me.build_routes();
        me.build_interactions();
        me
    }

    fn build_routes(&mut self) {
        let mut routes = Vec::new();
        for lane in self.lanes.iter().filter(|l| l.id.inbound) {
            let arm = lane.id.arm;
            for &m in &lane.movements {
                let exit_arm = arm.exit_for(m);
                let n_out = self
                    .lanes
                    .iter()
                    .filter(|l| {
                        l.id.arm == exit_arm && !l.id.inbound && l.id.kind == LaneKind::Motor
                    })
                    .count();
                let out_index = match (lane.id.kind, m) {
                    (LaneKind::Bike, _) => 0,
                    (LaneKind::Motor, Movement::Straight) => lane.id.index.min(n_out as u8 - 1),
                    (LaneKind::Motor, Movement::Left) => 0,
                    (LaneKind::Motor, Movement::Right) => n_out as u8 - 1,
                };
                let out_id = LaneId {
                    arm: exit_arm,
                    inbound: false,
                    kind: lane.id.kind,
                    index: out_index,
                };
                let Some(out) = self.lanes.iter().find(|l| l.id == out_id) else {
                    continue;
                };
                let d_in = arm.inbound_dir();
                let d_out = -exit_arm.inbound_dir();
                // A turn whose corner is much farther from the stop line than from the
                // exit starts turning later, which keeps the blend round.
                let bar = lane.centreline.1;
                let r = out.centreline.0 - bar;
                let det = d_in.perp_dot(d_out);
                let mut turn_start = bar;
                if det.abs() > 0.5 {
                    let d1 = r.perp_dot(d_out) / det;
                    let d2 = d_in.perp_dot(r) / det;
                    if d1 > 1.3 * d2 && d2 > 0.0 {
                        turn_start = bar + d_in * (d1 - 1.3 * d2);
                    }
                }
                let path = PathBuilder::new(lane.centreline.0)
                    .line_to(bar)
                    .line_to(turn_start)
                    .blend_to(out.centreline.0, d_in, d_out)
                    .line_to(out.centreline.1)
                    .build();
                let s_bar = lane.centreline.0.distance(lane.centreline.1);
                let s_exit = path.len() - out.centreline.0.distance(out.centreline.1);
                routes.push(Route {
                    id: routes.len(),
                    approach: arm,
                    movement: m,
                    kind: lane.id.kind,
                    in_lane: lane.id,
                    out_lane: out_id,
                    path,
                    s_bar,
                    s_exit,
                    prefix: Vec::new(),
                    suffix: Vec::new(),
                    conflicts: Vec::new(),
                    crosswalks: Vec::new(),
                });
            }
        }
        self.routes = routes;
    }

    fn build_interactions(&mut self) {
        let n = self.routes.len();
        let samples: Vec<Vec<(f64, DVec2)>> = self
            .routes
            .iter()
            .map(|r| sample_between(&r.path, r.s_bar - 2.0, r.s_exit + 2.0, 0.5))
            .collect();
        let mut prefix = vec![Vec::new(); n];
        let mut suffix = vec![Vec::new(); n];
        let mut conflicts = vec![Vec::new(); n];
        for a in 0..n {
            for b in 0..n {
                if a == b {
                    continue;
                }
                let (ra, rb) = (&self.routes[a], &self.routes[b]);
                let mut lo_a = ra.s_bar - 2.0;
                let mut hi_a = ra.s_exit + 2.0;
                let mut lo_b = rb.s_bar - 2.0;
                let mut hi_b = rb.s_exit + 2.0;
                if ra.in_lane == rb.in_lane {
                    // Same start point and direction: the same s is the same place until
                    // the paths part.
                    let mut s = ra.s_bar;
                    let end = ra.s_exit.min(rb.s_exit);
                    while s < end && ra.path.point(s).distance(rb.path.point(s)) < SAME_LANE {
                        s += 0.25;
                    }
                    prefix[a].push((b, s));
                    lo_a = s + 0.5;
                    lo_b = s + 0.5;
                }
                if ra.out_lane == rb.out_lane {
                    // Computed on the lower-numbered route so that both directions of
                    // the pair agree exactly (a position ahead of the other is then
                    // ahead from both sides).
                    let (s, sb) = if a < b {
                        merge_point(ra, &samples[b])
                    } else {
                        let (x, y) = merge_point(rb, &samples[a]);
                        (y, x)
                    };
                    // One coordinate per exit lane (distance past the box edge) keeps the
                    // "who is ahead" relation transitive among all routes merging there.
                    suffix[a].push(Suffix {
                        other: b,
                        offset: rb.s_exit - ra.s_exit,
                        other_merge: sb,
                    });
                    conflicts[a].push(Conflict {
                        other: b,
                        my_s: s,
                        other_s: sb,
                        kind: ConflictKind::Merge,
                        zone: 2.0,
                    });
                    hi_a = s - 0.5;
                    hi_b = sb - 0.5;
                }
                let mut last: Option<f64> = None;
                for wa in samples[a].windows(2) {
                    if wa[1].0 < lo_a || wa[0].0 > hi_a {
                        continue;
                    }
                    for wb in samples[b].windows(2) {
                        if wb[1].0 < lo_b || wb[0].0 > hi_b {
                            continue;
                        }
                        if let Some((ta, tb)) = seg_intersection(wa[0].1, wa[1].1, wb[0].1, wb[1].1)
                        {
                            let sa = wa[0].0 + ta * (wa[1].0 - wa[0].0);
                            let sb = wb[0].0 + tb * (wb[1].0 - wb[0].0);
                            if last.is_none_or(|l| (sa - l).abs() > 2.0) {
                                let sin = ra.path.at(sa).dir.perp_dot(rb.path.at(sb).dir).abs();
                                conflicts[a].push(Conflict {
                                    other: b,
                                    my_s: sa,
                                    other_s: sb,
                                    kind: ConflictKind::Cross,
                                    zone: (1.6 / sin.max(1e-3)).clamp(1.5, 8.0),
                                });
                                last = Some(sa);
                            }
                        }
                    }
                }
            }
        }
        for (i, r) in self.routes.iter_mut().enumerate() {
            r.prefix = std::mem::take(&mut prefix[i]);
            r.suffix = std::mem::take(&mut suffix[i]);
            let mut c = std::mem::take(&mut conflicts[i]);
            c.sort_by(|x, y| x.my_s.total_cmp(&y.my_s).then(x.other.cmp(&y.other)));
            r.conflicts = c;
            let mut hits = Vec::new();
            for (ci, cw) in self.crosswalks.iter().enumerate() {
                let mut inside: Option<(f64, f64)> = None;
                for (s, p) in sample_between(&r.path, r.s_bar - 8.0, r.s_exit + 8.0, 0.2) {
                    if cw.contains(p) {
                        inside = Some(match inside {
                            None => (s, s),
                            Some((a, _)) => (a, s),
                        });
                    }
                }
                if let Some((s_in, s_out)) = inside {
                    let u = cw.coords(r.path.point(0.5 * (s_in + s_out))).0;
                    hits.push(CrosswalkHit {
                        crosswalk: ci,
                        s_in,
                        s_out,
                        u,
                    });
                }
            }
            r.crosswalks = hits;
        }
    }

    /// The stop line of an approach.
    pub fn stop_bar(&self, approach: Approach) -> StopBar {
        self.stop_bars[approach.index()]
    }

    /// All four stop lines, in [`Approach::ALL`] order.
    pub fn stop_bars(&self) -> &[StopBar; 4] {
        &self.stop_bars
    }

    /// Every lane of every arm.
    pub fn lanes(&self) -> &[Lane] {
        &self.lanes
    }

    /// One lane by id.
    pub fn lane(&self, id: LaneId) -> Option<&Lane> {
        self.lanes.iter().find(|l| l.id == id)
    }

    /// The lane whose band contains `p`, for points on an arm outside the area between
    /// the stop lines and the box edges (`None` there and off the road).
    pub fn lane_at(&self, p: DVec2) -> Option<LaneId> {
        for spec in &ARMS {
            let arm = spec.arm;
            let sign = arm.along_sign();
            let (along, lat) = arm.coords(p);
            let inbound = (along - spec.bar) * sign < 0.0;
            let outbound = (along - spec.edge) * sign < 0.0;
            for l in self.lanes.iter().filter(|l| l.id.arm == arm) {
                let on_side = if l.id.inbound { inbound } else { outbound };
                if on_side && lat >= l.band.0 && lat < l.band.1 {
                    return Some(l.id);
                }
            }
        }
        None
    }

    /// Every route, indexed by `Route::id`.
    pub fn routes(&self) -> &[Route] {
        &self.routes
    }

    /// The route from `lane` making `movement`, if that lane allows it.
    pub fn route_for(&self, lane: LaneId, movement: Movement) -> Option<&Route> {
        self.routes
            .iter()
            .find(|r| r.in_lane == lane && r.movement == movement)
    }

    /// The crosswalks (north, east, south, west arm).
    pub fn crosswalks(&self) -> &[Crosswalk] {
        &self.crosswalks
    }

    pub(crate) fn corners(&self) -> &[Corner] {
        &self.corners
    }

    /// The recorded field of view (the mapped area); tracks are written while an
    /// agent's centre is inside.
    pub fn view(&self) -> Rect {
        self.view
    }

    /// The box between the outer zebra lines, where paths cross.
    pub fn conflict_zone(&self) -> Rect {
        self.conflict_zone
    }
}

fn sample_between(path: &Path, from: f64, to: f64, step: f64) -> Vec<(f64, DVec2)> {
    let from = from.max(0.0);
    let to = to.min(path.len());
    let n = ((to - from) / step).ceil().max(1.0) as usize;
    (0..=n)
        .map(|i| {
            let s = (from + i as f64 * step).min(to);
            (s, path.point(s))
        })
        .collect()
}

/// Where route `r` joins the sampled path of another route ending in the same exit
/// lane: walking back from the box edge, the last point closer than [`SAME_LANE`], as
/// (arc length on `r`, arc length on the other).
fn merge_point(r: &Route, other: &[(f64, DVec2)]) -> (f64, f64) {
    let mut best = (r.s_exit, nearest_on(other, r.path.point(r.s_exit)).0);
    let mut s = r.s_exit;
    while s > r.s_bar {
        let (so, d) = nearest_on(other, r.path.point(s));
        if d >= SAME_LANE {
            break;
        }
        best = (s, so);
        s -= 0.25;
    }
    best
}

/// Nearest point of a sampled polyline: (arc length, distance).
fn nearest_on(samples: &[(f64, DVec2)], p: DVec2) -> (f64, f64) {
    let mut best = (0.0, f64::INFINITY);
    for w in samples.windows(2) {
        let (a, b) = (w[0].1, w[1].1);
        let ab = b - a;
        let l2 = ab.length_squared();
        let t = if l2 > 0.0 {
            ((p - a).dot(ab) / l2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let d = (a + ab * t).distance(p);
        if d < best.1 {
            best = (w[0].0 + t * (w[1].0 - w[0].0), d);
        }
    }
    best
}

/// Parameters (t, u) in [0, 1) × [0, 1) where segments p0–p1 and q0–q1 cross.
fn seg_intersection(p0: DVec2, p1: DVec2, q0: DVec2, q1: DVec2) -> Option<(f64, f64)> {
    let r = p1 - p0;
    let s = q1 - q0;
    let den = r.perp_dot(s);
    if den.abs() < 1e-12 {
        return None;
    }
    let w = q0 - p0;
    let t = w.perp_dot(s) / den;
    let u = w.perp_dot(r) / den;
    ((0.0..1.0).contains(&t) && (0.0..1.0).contains(&u)).then_some((t, u))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lanes_and_routes_of_the_tianjin_layout() {
        let x = Intersection::tianjin();
        // 3+1 inbound and 3+1 outbound per EW arm, 2+1 / 2+1 per NS arm.
        assert_eq!(x.lanes().len(), 2 * 8 + 2 * 6);
        // EW: L, S, S, R + 3 bike; NS: L, S, S, R + 3 bike.
        assert_eq!(x.routes().len(), 4 * (4 + 3));
        for r in x.routes() {
            let a = r.path.at(r.s_bar);
            assert!((a.dir - r.approach.inbound_dir()).length() < 1e-9);
            let e = r.path.at(r.s_exit);
            assert!(
                (e.dir + r.approach.exit_for(r.movement).inbound_dir()).length() < 1e-6,
                "{r:?}"
            );
            // Every route starts before and ends after the view.
            assert!(
                !x.view().contains(r.path.point(0.0))
                    && !x.view().contains(r.path.point(r.path.len()))
            );
            // The stop line is where the route says it is.
            let bar = x.stop_bar(r.approach);
            assert!(
                bar.signed_distance(r.path.point(r.s_bar)).abs() < 1e-9
                    && bar.covers(r.path.point(r.s_bar), 0.0)
            );
            // Minimum radius is sane for the movement.
            let kmax = (0..400)
                .map(|i| {
                    r.path
                        .at(r.s_bar + (r.s_exit - r.s_bar) * i as f64 / 400.0)
                        .curvature
                        .abs()
                })
                .fold(0.0, f64::max);
            let rmin = 1.0 / kmax.max(1e-9);
            match r.movement {
                Movement::Left => assert!(rmin > 10.0, "{:?} {rmin}", r.in_lane),
                Movement::Right => assert!(rmin > 4.5, "{:?} {rmin}", r.in_lane),
                Movement::Straight => assert!(rmin > 50.0, "{:?} {rmin}", r.in_lane),
            }
        }
    }

    #[test]
    fn lane_lookup_matches_the_centrelines() {
        let x = Intersection::tianjin();
        for l in x.lanes() {
            let (a, b) = l.centreline;
            let p = a + (b - a) * 0.9;
            let p = if l.id.inbound { p } else { a + (b - a) * 0.2 };
            assert_eq!(x.lane_at(p), Some(l.id), "{:?}", l.id);
        }
        assert_eq!(x.lane_at(DVec2::new(15.0, 15.0)), None);
    }

    #[test]
    fn left_turns_cross_oncoming_straight_and_bikes_meet_right_turners() {
        let x = Intersection::tianjin();
        let left = x
            .routes()
            .iter()
            .find(|r| {
                r.approach == Approach::West
                    && r.movement == Movement::Left
                    && r.kind == LaneKind::Motor
            })
            .unwrap();
        let oncoming: Vec<usize> = x
            .routes()
            .iter()
            .filter(|r| r.approach == Approach::East && r.movement == Movement::Straight)
            .map(|r| r.id)
            .collect();
        for o in oncoming {
            assert!(
                left.conflicts
                    .iter()
                    .any(|c| c.other == o && c.kind == ConflictKind::Cross),
                "left misses {o}"
            );
        }
        let right = x
            .routes()
            .iter()
            .find(|r| {
                r.approach == Approach::West
                    && r.movement == Movement::Right
                    && r.kind == LaneKind::Motor
            })
            .unwrap();
        let bike = x
            .routes()
            .iter()
            .find(|r| {
                r.approach == Approach::West
                    && r.movement == Movement::Straight
                    && r.kind == LaneKind::Bike
            })
            .unwrap();
        assert!(right.conflicts.iter().any(|c| c.other == bike.id));
        // Straight and right share the outer lane up to the stop line and a little beyond.
        let straight = x.route_for(right.in_lane, Movement::Straight).unwrap();
        let until = right
            .prefix
            .iter()
            .find(|(o, _)| *o == straight.id)
            .unwrap()
            .1;
        assert!(
            until > right.s_bar && until < right.s_bar + 15.0,
            "{}",
            until - right.s_bar
        );
        // Every route crosses its own approach's crosswalk.
        for r in x.routes() {
            let own = x
                .crosswalks()
                .iter()
                .position(|c| c.arm == r.approach)
                .unwrap();
            assert!(
                r.crosswalks.iter().any(|h| h.crosswalk == own),
                "{:?}",
                r.in_lane
            );
        }
    }

    #[test]
    fn merge_coordinates_are_consistent_between_routes() {
        let x = Intersection::tianjin();
        for r in x.routes() {
            for sf in &r.suffix {
                let o = &x.routes()[sf.other];
                assert_eq!(o.out_lane, r.out_lane);
                let back = o
                    .suffix
                    .iter()
                    .find(|b| b.other == r.id)
                    .expect("symmetric suffix");
                // Antisymmetric offsets: "ahead of" is the same relation seen from both.
                assert!((sf.offset + back.offset).abs() < 1e-12);
                let m = r
                    .conflicts
                    .iter()
                    .find(|c| c.other == o.id && c.kind == ConflictKind::Merge)
                    .unwrap();
                let mb = o
                    .conflicts
                    .iter()
                    .find(|c| c.other == r.id && c.kind == ConflictKind::Merge)
                    .unwrap();
                assert!((m.my_s - mb.other_s).abs() < 1e-12 && (m.other_s - mb.my_s).abs() < 1e-12);
                // Past the merge point the two paths are within a lane width.
                for k in 0..20 {
                    let s = m.my_s + (r.s_exit - m.my_s) * k as f64 / 20.0;
                    let (_, d) = o.path.project(r.path.point(s));
                    assert!(
                        d < SAME_LANE + 0.05,
                        "{:?} vs {:?} at {s}: {d}",
                        r.in_lane,
                        o.in_lane
                    );
                }
            }
            for &(b, until) in &r.prefix {
                let back = x.routes()[b].prefix.iter().find(|p| p.0 == r.id).unwrap();
                assert!((back.1 - until).abs() < 1e-12);
            }
        }
    }
}
