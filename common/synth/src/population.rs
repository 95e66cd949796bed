//! Who arrives at the intersection: the class mix, body sizes, turn shares and
//! signal-violation propensities of SinD's vehicle classes, and each class's driving
//! dynamics. The statistics come from a `Veh_tracks_meta.csv` (the real Tianjin file
//! when given) or from built-in numbers measured from that file, so a generated
//! recording has the real recording's mix without copying any of its rows.
//!
//! Measured from `tianjin_8_2_1/Veh_tracks_meta.csv` (611 tracks in 1201.6 s):
//!
//! | class | n | length m (mean, sd, min, max) | width m | ρ(l,w) | S / L / R / O | red / yellow |
//! |---|---|---|---|---|---|---|
//! | car | 268 | 4.545 0.387 2.836 5.826 | 1.795 0.110 1.312 2.078 | 0.77 | 115/66/79/8 | 2/8 |
//! | truck | 4 | 5.433 0.875 4.233 6.412 | 2.007 0.351 1.542 2.358 | 0.99 | 1/3/0/0 | 0/0 |
//! | bus | 4 | 9.463 1.666 7.223 11.100 | 2.458 0.071 2.353 2.552 | −0.62 | 0/2/1/1 | 0/0 |
//! | motorcycle | 171 | 1.744 0.225 1.186 2.408 | 0.776 0.106 0.552 1.209 | 0.54 | 82/45/39/5 | 59/3 |
//! | bicycle | 131 | 1.622 0.118 1.294 1.911 | 0.681 0.064 0.519 0.901 | 0.52 | 67/20/33/11 | 34/3 |
//! | tricycle | 33 | 2.400 0.380 1.687 3.049 | 1.097 0.224 0.768 1.707 | 0.36 | 17/5/8/3 | 6/1 |
//!
//! Red-light running is 101 of the 423 straight and left tracks (23.9 %), yellow-light
//! running 15 (3.5 %); nearly all red runners are two- and three-wheelers.
//!
//! The dynamics (desired speeds, IDM parameters, braking and lateral-acceleration
//! limits) are not in SinD's metadata; they are assumptions typical of urban mixed
//! traffic and are documented on [`Dynamics::of`].

use std::path::Path;

use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

use kigan_data::AgentClass;
use kigan_data::sind::{CrossType, Violation};

use super::SynthError;
use super::layout::Movement;

/// Mean, standard deviation and observed range of one size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SizeStats {
    pub mean: f64,
    pub sd: f64,
    pub min: f64,
    pub max: f64,
}

/// What a metadata file says about one vehicle class.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClassStats {
    pub class: AgentClass,
    pub n: u32,
    pub length: SizeStats,
    pub width: SizeStats,
    /// Correlation of length and width.
    pub rho: f64,
    pub straight: u32,
    pub left: u32,
    pub right: u32,
    pub others: u32,
    /// Tracks labelled `red-light running` / `yellow-light running`.
    pub red: u32,
    pub yellow: u32,
}

impl ClassStats {
    /// Straight plus left tracks: the ones SinD labels for violations.
    pub fn eligible(&self) -> u32 {
        self.straight + self.left
    }
}

/// The statistics of a whole `Veh_tracks_meta.csv`.
#[derive(Debug, Clone, PartialEq)]
pub struct MetaStats {
    /// One entry per vehicle class (all six, zero counts where absent).
    pub classes: Vec<ClassStats>,
    /// Vehicle tracks in the file.
    pub tracks: u32,
    /// Span of the recording in seconds (last frame + 1 at 10 Hz).
    pub span_s: f64,
}

const fn sz(mean: f64, sd: f64, min: f64, max: f64) -> SizeStats {
    SizeStats { mean, sd, min, max }
}

#[allow(clippy::too_many_arguments)]
const fn cs(
    class: AgentClass,
    n: u32,
    length: SizeStats,
    width: SizeStats,
    rho: f64,
    sl: [u32; 4],
    red: u32,
    yellow: u32,
) -> ClassStats {
    ClassStats {
        class,
        n,
        length,
        width,
        rho,
        straight: sl[0],
        left: sl[1],
        right: sl[2],
        others: sl[3],
        red,
        yellow,
    }
}

/// The built-in Tianjin statistics (see the module documentation).
const TIANJIN: [ClassStats; 6] = [
    cs(
        AgentClass::Car,
        268,
        sz(4.545, 0.387, 2.836, 5.826),
        sz(1.795, 0.110, 1.312, 2.078),
        0.765,
        [115, 66, 79, 8],
        2,
        8,
    ),
    cs(
        AgentClass::Truck,
        4,
        sz(5.433, 0.875, 4.233, 6.412),
        sz(2.007, 0.351, 1.542, 2.358),
        0.994,
        [1, 3, 0, 0],
        0,
        0,
    ),
    cs(
        AgentClass::Bus,
        4,
        sz(9.463, 1.666, 7.223, 11.100),
        sz(2.458, 0.071, 2.353, 2.552),
        -0.617,
        [0, 2, 1, 1],
        0,
        0,
    ),
    cs(
        AgentClass::Motorcycle,
        171,
        sz(1.744, 0.225, 1.186, 2.408),
        sz(0.776, 0.106, 0.552, 1.209),
        0.543,
        [82, 45, 39, 5],
        59,
        3,
    ),
    cs(
        AgentClass::Bicycle,
        131,
        sz(1.622, 0.118, 1.294, 1.911),
        sz(0.681, 0.064, 0.519, 0.901),
        0.518,
        [67, 20, 33, 11],
        34,
        3,
    ),
    cs(
        AgentClass::Tricycle,
        33,
        sz(2.400, 0.380, 1.687, 3.049),
        sz(1.097, 0.224, 0.768, 1.707),
        0.355,
        [17, 5, 8, 3],
        6,
        1,
    ),
];

/// The six vehicle classes in code order.
pub const VEHICLE_CLASSES: [AgentClass; 6] = [
    AgentClass::Car,
    AgentClass::Truck,
    AgentClass::Bus,
    AgentClass::Motorcycle,
    AgentClass::Bicycle,
    AgentClass::Tricycle,
];

/// SinD Tianjin: 66 pedestrians in 1201.6 s.
pub const TIANJIN_PED_RATE: f64 = 66.0 / 1201.6;

impl MetaStats {
    /// The built-in numbers measured from the Tianjin recording.
    pub fn tianjin() -> MetaStats {
        MetaStats {
            classes: TIANJIN.to_vec(),
            tracks: 611,
            span_s: 1201.6,
        }
    }

    /// Statistics of a `Veh_tracks_meta.csv` (read with [`kigan_data::sind::read_veh_meta`]).
    pub fn from_file(path: &Path) -> Result<MetaStats, SynthError> {
        let rows = kigan_data::sind::read_veh_meta(path).map_err(|source| SynthError::Meta {
            path: path.to_path_buf(),
            source: Box::new(source),
        })?;
        let mut classes = Vec::new();
        for class in VEHICLE_CLASSES {
            let rs: Vec<&kigan_data::sind::VehMeta> =
                rows.iter().filter(|r| r.class == class).collect();
            let l: Vec<f64> = rs.iter().map(|r| r.length).collect();
            let w: Vec<f64> = rs.iter().map(|r| r.width).collect();
            let count = |f: &dyn Fn(&kigan_data::sind::VehMeta) -> bool| {
                rs.iter().filter(|r| f(r)).count() as u32
            };
            classes.push(ClassStats {
                class,
                n: rs.len() as u32,
                length: size_stats(&l),
                width: size_stats(&w),
                rho: correlation(&l, &w),
                straight: count(&|r| r.cross_type == CrossType::StraightCross),
                left: count(&|r| r.cross_type == CrossType::LeftTurn),
                right: count(&|r| r.cross_type == CrossType::RightTurn),
                others: count(&|r| r.cross_type == CrossType::Others),
                red: count(&|r| r.violation == Violation::RedLightRunning),
                yellow: count(&|r| r.violation == Violation::YellowLightRunning),
            });
        }
        let last = rows.iter().map(|r| r.final_frame).max().unwrap_or(0);
        let vehicles = classes.iter().map(|c| c.n).sum::<u32>();
        if vehicles == 0 {
            return Err(SynthError::MetaContent {
                path: path.to_path_buf(),
                reason: "no vehicle track of a known vehicle class".into(),
            });
        }
        Ok(MetaStats {
            classes,
            tracks: vehicles,
            span_s: f64::from(last + 1) * super::signal::FRAME_DT,
        })
    }

    /// Labelled red runners among straight and left tracks.
    pub fn red_share(&self) -> f64 {
        let e: u32 = self.classes.iter().map(ClassStats::eligible).sum();
        if e == 0 {
            0.0
        } else {
            f64::from(self.classes.iter().map(|c| c.red).sum::<u32>()) / f64::from(e)
        }
    }

    /// Labelled yellow runners among straight and left tracks.
    pub fn yellow_share(&self) -> f64 {
        let e: u32 = self.classes.iter().map(ClassStats::eligible).sum();
        if e == 0 {
            0.0
        } else {
            f64::from(self.classes.iter().map(|c| c.yellow).sum::<u32>()) / f64::from(e)
        }
    }
}

fn size_stats(v: &[f64]) -> SizeStats {
    if v.is_empty() {
        return sz(0.0, 0.0, 0.0, 0.0);
    }
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let sd = (v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n).sqrt();
    let min = v.iter().copied().fold(f64::INFINITY, f64::min);
    let max = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    sz(mean, sd, min, max)
}

fn correlation(a: &[f64], b: &[f64]) -> f64 {
    let (sa, sb) = (size_stats(a), size_stats(b));
    if a.len() < 2 || sa.sd <= 0.0 || sb.sd <= 0.0 {
        return 0.0;
    }
    let n = a.len() as f64;
    let cov = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - sa.mean) * (y - sb.mean))
        .sum::<f64>()
        / n;
    (cov / (sa.sd * sb.sd)).clamp(-1.0, 1.0)
}

/// Driving dynamics of one class (SI units). Vehicles follow the Intelligent Driver
/// Model with these parameters; desired speeds are drawn per agent from a normal
/// distribution clipped to `[v0_min, v0_max]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dynamics {
    pub v0_mean: f64,
    pub v0_sd: f64,
    pub v0_min: f64,
    pub v0_max: f64,
    /// IDM time headway T (s).
    pub headway: f64,
    /// IDM standstill gap s0 (m).
    pub s0: f64,
    /// IDM maximum acceleration a (m/s²).
    pub a_max: f64,
    /// IDM comfortable deceleration b (m/s²); also the dilemma-zone threshold.
    pub b_comf: f64,
    /// Hard braking limit (m/s²), never exceeded in normal driving.
    pub b_max: f64,
    /// Lateral-acceleration limit (m/s²); curve speeds are planned at 85 % of it.
    pub a_lat_max: f64,
}

impl Dynamics {
    /// Assumed dynamics per class (urban intersection, 40 km/h road): cars 11.1 ± 1.5
    /// m/s desired, T 1.3 s, s0 2 m, a 2.0, b 2.5, b_max 7 m/s²; trucks and buses
    /// 9 ± 1 m/s, sluggish; (electric) motorcycles 8 ± 1.5 m/s; bicycles 4.5 ± 0.8;
    /// tricycles 4.8 ± 1.0; pedestrians 1.35 ± 0.2 m/s.
    pub fn of(class: AgentClass) -> Dynamics {
        let d = |v0_mean, v0_sd, v0_min, v0_max, headway, s0, a_max, b_comf, b_max, a_lat_max| {
            Dynamics {
                v0_mean,
                v0_sd,
                v0_min,
                v0_max,
                headway,
                s0,
                a_max,
                b_comf,
                b_max,
                a_lat_max,
            }
        };
        match class {
            AgentClass::Car => d(11.1, 1.5, 7.0, 15.0, 1.3, 2.0, 2.0, 2.5, 7.0, 3.5),
            AgentClass::Truck => d(9.0, 1.0, 6.0, 12.0, 1.6, 2.5, 1.2, 2.0, 5.5, 2.5),
            AgentClass::Bus => d(9.0, 1.0, 6.0, 12.0, 1.6, 2.5, 1.0, 1.8, 5.0, 2.0),
            AgentClass::Motorcycle => d(8.0, 1.5, 4.0, 12.0, 1.0, 1.0, 2.0, 2.5, 6.0, 3.5),
            AgentClass::Bicycle => d(4.5, 0.8, 2.5, 7.0, 1.0, 0.8, 1.0, 1.5, 4.0, 2.5),
            AgentClass::Tricycle => d(4.8, 1.0, 2.5, 7.5, 1.2, 1.0, 1.0, 1.5, 4.0, 2.0),
            AgentClass::Pedestrian => d(1.35, 0.2, 0.8, 2.0, 0.5, 0.3, 0.8, 1.0, 2.0, 1.5),
        }
    }

    /// Speed and acceleration bounds every generated track of the class keeps.
    pub fn limits(&self) -> ClassLimits {
        ClassLimits {
            v_max: self.v0_max,
            a_max: self.a_max,
            b_max: self.b_max,
            a_lat_max: self.a_lat_max,
        }
    }

    pub(crate) fn sample_v0<R: Rng>(&self, rng: &mut R) -> f64 {
        let z: f64 = StandardNormal.sample(rng);
        (self.v0_mean + self.v0_sd * z).clamp(self.v0_min, self.v0_max)
    }
}

/// Bounds a class keeps: speed, longitudinal acceleration and braking, lateral
/// acceleration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClassLimits {
    pub v_max: f64,
    pub a_max: f64,
    pub b_max: f64,
    pub a_lat_max: f64,
}

/// The limits of a class (shorthand for `Dynamics::of(class).limits()`).
pub fn class_limits(class: AgentClass) -> ClassLimits {
    Dynamics::of(class).limits()
}

/// Per-class model fitted from [`MetaStats`].
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ClassModel {
    pub class: AgentClass,
    /// Share of all vehicle arrivals.
    pub weight: f64,
    pub length: SizeStats,
    pub width: SizeStats,
    pub rho: f64,
    /// P(straight), P(left), P(right).
    pub turn: [f64; 3],
    /// Relative propensity (0..1, the most prone class 1) to run a red / a yellow.
    pub red_w: f64,
    pub yellow_w: f64,
}

/// The arrival model: class mix, sizes, turn shares and violation propensities.
#[derive(Debug, Clone, PartialEq)]
pub struct Population {
    pub(crate) classes: Vec<ClassModel>,
    /// Vehicle arrivals per second at density 1.
    pub vehicle_rate: f64,
    /// Pedestrian arrivals per second at density 1.
    pub pedestrian_rate: f64,
}

/// Prior strength (pseudo-tracks) pulling small classes towards pooled shares.
const PRIOR: f64 = 10.0;

impl Population {
    /// Fits the arrival model. Turn shares and violation rates of classes with few
    /// tracks are shrunk towards the pooled values (10 pseudo-tracks; violations pooled
    /// separately for cars/trucks/buses and for two- and three-wheelers); sizes of a
    /// class with fewer than two tracks fall back to the built-in Tianjin numbers.
    pub fn from_stats(stats: &MetaStats) -> Population {
        let total: f64 = stats
            .classes
            .iter()
            .map(|c| f64::from(c.n))
            .sum::<f64>()
            .max(1.0);
        let turned =
            |c: &ClassStats| [f64::from(c.straight), f64::from(c.left), f64::from(c.right)];
        let mut pooled = [0.0; 3];
        for c in &stats.classes {
            for (p, t) in pooled.iter_mut().zip(turned(c)) {
                *p += t;
            }
        }
        let ps: f64 = pooled.iter().sum();
        let pooled = if ps > 0.0 {
            pooled.map(|p| p / ps)
        } else {
            [0.5, 0.25, 0.25]
        };
        let motor =
            |c: AgentClass| matches!(c, AgentClass::Car | AgentClass::Truck | AgentClass::Bus);
        let group_rate = |is_motor: bool, f: &dyn Fn(&ClassStats) -> u32| {
            let (num, den) = stats
                .classes
                .iter()
                .filter(|c| motor(c.class) == is_motor)
                .fold((0.0, 0.0), |(n, d), c| {
                    (n + f64::from(f(c)), d + f64::from(c.eligible()))
                });
            if den > 0.0 { num / den } else { 0.0 }
        };
        let mut classes = Vec::new();
        for c in &stats.classes {
            let builtin = TIANJIN.iter().find(|b| b.class == c.class).copied();
            let sizes_ok = c.n >= 2 && c.length.sd > 0.0 && c.width.sd > 0.0;
            let (length, width, rho) = match (sizes_ok, builtin) {
                (true, _) => (c.length, c.width, c.rho),
                (false, Some(b)) => (b.length, b.width, b.rho),
                (false, None) => (c.length, c.width, 0.0),
            };
            let t = turned(c);
            let n: f64 = t.iter().sum();
            let mut turn = [0.0; 3];
            for k in 0..3 {
                turn[k] = (t[k] + PRIOR * pooled[k]) / (n + PRIOR);
            }
            let e = f64::from(c.eligible());
            let red =
                (f64::from(c.red) + PRIOR * group_rate(motor(c.class), &|c| c.red)) / (e + PRIOR);
            let yellow = (f64::from(c.yellow) + PRIOR * group_rate(motor(c.class), &|c| c.yellow))
                / (e + PRIOR);
            classes.push(ClassModel {
                class: c.class,
                weight: f64::from(c.n) / total,
                length,
                width,
                rho,
                turn,
                red_w: red,
                yellow_w: yellow,
            });
        }
        let max_red = classes
            .iter()
            .filter(|c| c.weight > 0.0)
            .map(|c| c.red_w)
            .fold(0.0, f64::max);
        let max_yellow = classes
            .iter()
            .filter(|c| c.weight > 0.0)
            .map(|c| c.yellow_w)
            .fold(0.0, f64::max);
        for c in &mut classes {
            c.red_w = if max_red > 0.0 {
                c.red_w / max_red
            } else {
                1.0
            };
            c.yellow_w = if max_yellow > 0.0 {
                c.yellow_w / max_yellow
            } else {
                1.0
            };
        }
        let vehicle_rate = if stats.span_s > 0.0 {
            f64::from(stats.tracks) / stats.span_s
        } else {
            611.0 / 1201.6
        };
        Population {
            classes,
            vehicle_rate,
            pedestrian_rate: TIANJIN_PED_RATE,
        }
    }

    /// Share of arrivals of each class.
    pub fn mix(&self) -> Vec<(AgentClass, f64)> {
        self.classes.iter().map(|c| (c.class, c.weight)).collect()
    }

    /// Relative (red, yellow) running propensities of a class (1 = the most prone
    /// class). Red running is drawn with the red propensity; yellow chances are rare
    /// and always taken while the yellow share is short.
    pub fn violation_propensity(&self, class: AgentClass) -> Option<(f64, f64)> {
        self.classes
            .iter()
            .find(|c| c.class == class)
            .map(|c| (c.red_w, c.yellow_w))
    }

    /// P(straight), P(left), P(right) of a class.
    pub fn turn_shares(&self, class: AgentClass) -> Option<[f64; 3]> {
        self.classes
            .iter()
            .find(|c| c.class == class)
            .map(|c| c.turn)
    }

    pub(crate) fn sample_class<R: Rng>(&self, rng: &mut R) -> usize {
        let u: f64 = rng.random();
        let mut acc = 0.0;
        for (i, c) in self.classes.iter().enumerate() {
            acc += c.weight;
            if u < acc {
                return i;
            }
        }
        self.classes
            .iter()
            .rposition(|c| c.weight > 0.0)
            .unwrap_or(0)
    }

    pub(crate) fn sample_movement<R: Rng>(&self, class: usize, rng: &mut R) -> Movement {
        let t = self.classes[class].turn;
        let u: f64 = rng.random::<f64>() * (t[0] + t[1] + t[2]);
        if u < t[0] {
            Movement::Straight
        } else if u < t[0] + t[1] {
            Movement::Left
        } else {
            Movement::Right
        }
    }

    /// (length, width) from a truncated bivariate normal.
    pub(crate) fn sample_size<R: Rng>(&self, class: usize, rng: &mut R) -> (f64, f64) {
        let c = &self.classes[class];
        let (l, w) = (c.length, c.width);
        let rho = c.rho.clamp(-0.99, 0.99);
        for _ in 0..16 {
            let z1: f64 = StandardNormal.sample(rng);
            let z2: f64 = StandardNormal.sample(rng);
            let len = l.mean + l.sd * z1;
            let wid = w.mean + w.sd * (rho * z1 + (1.0 - rho * rho).sqrt() * z2);
            if (l.min..=l.max).contains(&len) && (w.min..=w.max).contains(&wid) {
                return (len, wid);
            }
        }
        (l.mean, w.mean)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn builtin_mix_and_shares_match_the_measured_file() {
        let s = MetaStats::tianjin();
        assert_eq!(s.classes.iter().map(|c| c.n).sum::<u32>(), 611);
        assert!((s.red_share() - 101.0 / 423.0).abs() < 1e-12);
        assert!((s.yellow_share() - 15.0 / 423.0).abs() < 1e-12);
        let p = Population::from_stats(&s);
        let car = p
            .classes
            .iter()
            .find(|c| c.class == AgentClass::Car)
            .unwrap();
        assert!((car.weight - 268.0 / 611.0).abs() < 1e-12);
        assert!((car.turn.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        let moto = p
            .classes
            .iter()
            .find(|c| c.class == AgentClass::Motorcycle)
            .unwrap();
        assert!((moto.red_w - 1.0).abs() < 1e-12 && car.red_w < 0.05);
        assert!((p.vehicle_rate - 611.0 / 1201.6).abs() < 1e-12);
    }

    #[test]
    fn sizes_stay_in_the_observed_range() {
        let p = Population::from_stats(&MetaStats::tianjin());
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        for (i, c) in p.classes.iter().enumerate() {
            let mut sum = 0.0;
            for _ in 0..2000 {
                let (l, w) = p.sample_size(i, &mut rng);
                assert!(
                    l >= c.length.min && l <= c.length.max && w >= c.width.min && w <= c.width.max
                );
                sum += l;
            }
            assert!(
                (sum / 2000.0 - c.length.mean).abs() < 0.25 * c.length.sd + 0.02,
                "{:?}",
                c.class
            );
        }
    }
}
