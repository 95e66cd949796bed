//! Opt-in realism for the generator. Out of the box the simulation is an idealised
//! world: every driver of a class drives the same IDM, reacts instantly, accepts gaps
//! by one rule, follows the lane centre exactly and is recorded without error, so its
//! tracks are smooth enough that constant-acceleration extrapolation is nearly perfect.
//! Drone-tracked traffic is not like that. [`Realism`] switches on, one by one, the
//! things that make real tracks harder to forecast:
//!
//! * [`DriverSpread`]: per-driver IDM parameters (desired speed, time headway, maximum
//!   acceleration, comfortable deceleration, standstill gap) drawn from lognormal
//!   distributions, so that vehicles of one class differ;
//! * [`ReactionTime`]: each driver reacts to its leader and to the green with its own
//!   delay, so a queue discharges with a start-up wave;
//! * [`GapAcceptance`]: left turners (and right turners on red) accept a gap in
//!   conflicting traffic only if it exceeds their own critical gap; some creep
//!   forward while they wait, some hesitate once the gap is there;
//! * [`Wander`]: a low-frequency lateral offset from the lane centre;
//! * [`SpeedNoise`]: an Ornstein–Uhlenbeck term on the desired acceleration;
//! * [`TrackingNoise`]: white detection noise on the written positions, smoothed by a
//!   constant-acceleration Kalman filter and RTS smoother as SinD's tracks are.
//!
//! [`Realism::default`] has everything off and reproduces the idealised output byte for
//! byte (no random number is drawn for a behaviour that is off); [`Realism::drone`] has
//! everything on with the values documented on each struct. Where the values come from
//! is written down in `bench/results/synth-realism.md`.

use std::collections::VecDeque;
use std::str::FromStr;

use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

use super::SynthError;
use super::population::Dynamics;
use super::signal::FRAME_DT;

/// The realism profile of a recording: each behaviour is on when its field is `Some`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Realism {
    /// Per-driver IDM parameters.
    pub drivers: Option<DriverSpread>,
    /// Per-driver reaction delays to the leader and the green.
    pub reaction: Option<ReactionTime>,
    /// Per-driver critical gaps of turners, creeping and hesitation.
    pub gaps: Option<GapAcceptance>,
    /// Lateral wander about the lane centre.
    pub wander: Option<Wander>,
    /// Fluctuation of the desired acceleration.
    pub speed_noise: Option<SpeedNoise>,
    /// Smoothed measurement noise on the written positions.
    pub tracking: Option<TrackingNoise>,
}

/// Spread of the IDM parameters between drivers of one class. Each parameter is the
/// class value ([`Dynamics::of`]) times a lognormal factor of median 1 (of median
/// `a_max_median` for the maximum acceleration) and coefficient of variation `*_cv`
/// (dimensionless), truncated as documented per field.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriverSpread {
    /// Desired speed: coefficient of variation around the class mean; the speed is
    /// kept in `[v0_min, v0_max − 0.3 m/s]` of the class, so measurement noise on top
    /// stays under the class's top speed. (Off: a normal of the class's sd.)
    pub v0_cv: f64,
    /// IDM time headway T; factor truncated to [0.5, 2].
    pub headway_cv: f64,
    /// IDM maximum acceleration a: median factor (dimensionless, of the class value).
    pub a_max_median: f64,
    /// IDM maximum acceleration a; factor truncated to [0.5, 0.9], so no driver
    /// reaches the class limit and measurement noise on top of it stays inside.
    pub a_max_cv: f64,
    /// IDM comfortable deceleration b; factor truncated to [0.6, 1.6].
    pub b_comf_cv: f64,
    /// IDM standstill gap s0; factor truncated to [0.5, 2].
    pub s0_cv: f64,
}

impl Default for DriverSpread {
    fn default() -> DriverSpread {
        DriverSpread {
            v0_cv: 0.2,
            headway_cv: 0.3,
            a_max_median: 0.85,
            a_max_cv: 0.2,
            b_comf_cv: 0.2,
            s0_cv: 0.3,
        }
    }
}

/// Per-driver reaction delay (s), drawn from a normal of `mean_s` and `sd_s`
/// truncated to `[min_s, max_s]` and rounded to whole data frames (0.1001 s).
///
/// A driver sees its leader as it was one delay ago, extrapolated over the delay at the
/// speed it had then (the anticipation of Treiber, Kesting and Helbing's human driver
/// model), and never accelerates more than the undelayed IDM allows: a leader pulling
/// away is noticed late, braking for one is never late, so the simulation stays free of
/// collisions. A driver stopped at a red starts its delay after the green onset.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReactionTime {
    pub mean_s: f64,
    pub sd_s: f64,
    pub min_s: f64,
    /// At most [`ReactionTime::LIMIT_S`].
    pub max_s: f64,
}

impl ReactionTime {
    /// The largest delay a configuration may ask for (s).
    pub const LIMIT_S: f64 = 3.0;
}

impl Default for ReactionTime {
    fn default() -> ReactionTime {
        ReactionTime {
            mean_s: 1.0,
            sd_s: 0.3,
            min_s: 0.5,
            max_s: 1.5,
        }
    }
}

/// Gap acceptance of turners that give way (left turns, and right turns on red).
///
/// The driver's critical gap t_c (s) is drawn from a normal of `mean_s` and `sd_s`
/// truncated to `[min_s, max_s]`: it goes only when every conflicting vehicle with
/// priority is at least t_c (and at least the time it needs to clear the conflict plus
/// the built-in margin) away from the conflict area. A share `creep_share` of drivers,
/// once stopped at the yield line for 1 s, creeps forward by a distance drawn uniformly
/// from [0.3 m, `creep_max_m`] (never into the conflict area); a share `hesitant_share`,
/// once stopped, waits until the gap has stayed acceptable for a time drawn uniformly
/// from (0, `hesitation_max_s`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GapAcceptance {
    pub mean_s: f64,
    pub sd_s: f64,
    pub min_s: f64,
    pub max_s: f64,
    /// Share of drivers who creep (0..1).
    pub creep_share: f64,
    /// Longest creep (m, 0.3..=1.2).
    pub creep_max_m: f64,
    /// Share of drivers who hesitate (0..1).
    pub hesitant_share: f64,
    /// Longest hesitation (s, 0..=3).
    pub hesitation_max_s: f64,
}

impl Default for GapAcceptance {
    fn default() -> GapAcceptance {
        GapAcceptance {
            mean_s: 5.0,
            sd_s: 0.8,
            min_s: 4.0,
            max_s: 7.0,
            creep_share: 0.4,
            creep_max_m: 1.0,
            hesitant_share: 0.3,
            hesitation_max_s: 1.0,
        }
    }
}

/// Lateral wander about the lane centre: a smooth offset along the path, the sum of
/// three sinusoids of arc length with wavelengths drawn log-uniformly from
/// `[wavelength_min_m, wavelength_max_m]` and random phases, scaled to a standard
/// deviation of `sd_m` (m; halved for two- and three-wheelers in their 1.2 m strips).
/// A function of distance, not time, so a stopped vehicle does not drift; the written
/// yaw turns with the offset's slope.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Wander {
    /// Standard deviation of the lateral offset (m, at most 0.25).
    pub sd_m: f64,
    pub wavelength_min_m: f64,
    pub wavelength_max_m: f64,
}

impl Default for Wander {
    fn default() -> Wander {
        Wander {
            sd_m: 0.15,
            wavelength_min_m: 60.0,
            wavelength_max_m: 200.0,
        }
    }
}

/// Speed fluctuation: an Ornstein–Uhlenbeck process of standard deviation `sd_mps2`
/// (m/s²) and correlation time `tau_s` (s), one per vehicle, added to the free-road
/// term of the IDM. It only ever lowers what the leader, the light and the conflicts
/// allow, and never lifts the speed closer than 0.3 m/s to the class's top speed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpeedNoise {
    pub sd_mps2: f64,
    pub tau_s: f64,
}

impl Default for SpeedNoise {
    fn default() -> SpeedNoise {
        SpeedNoise {
            sd_mps2: 0.2,
            tau_s: 2.0,
        }
    }
}

/// Tracking noise: each written position (x and y alike, vehicles and pedestrians)
/// carries white detection noise of `detection_sd_m` (m) per frame, passed through the
/// smoother SinD's pipeline applies: a constant-acceleration Kalman filter with white
/// jerk of spectral density `jerk_psd` (m²/s⁵) and a Rauch–Tung–Striebel smoother over
/// the whole track. What is left is a residual of a few cm that is correlated over
/// about a second; velocities and accelerations are still derived from the written
/// positions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackingNoise {
    pub detection_sd_m: f64,
    pub jerk_psd: f64,
}

impl Default for TrackingNoise {
    fn default() -> TrackingNoise {
        TrackingNoise {
            detection_sd_m: 0.08,
            jerk_psd: 0.5,
        }
    }
}

/// The names [`Realism::from_str`] accepts.
pub const REALISM_PROFILES: [&str; 2] = ["off", "drone"];

impl Realism {
    /// Everything off: the idealised generator (same as `Realism::default()`).
    pub fn off() -> Realism {
        Realism::default()
    }

    /// Everything on with the default values of each behaviour.
    pub fn drone() -> Realism {
        Realism {
            drivers: Some(DriverSpread::default()),
            reaction: Some(ReactionTime::default()),
            gaps: Some(GapAcceptance::default()),
            wander: Some(Wander::default()),
            speed_noise: Some(SpeedNoise::default()),
            tracking: Some(TrackingNoise::default()),
        }
    }

    /// True when every behaviour is off.
    pub fn is_off(&self) -> bool {
        *self == Realism::default()
    }

    /// Checks every value; the error names the field (`realism.<behaviour>.<field>`).
    pub fn validate(&self) -> Result<(), SynthError> {
        fn check(field: &'static str, v: f64, lo: f64, hi: f64) -> Result<(), SynthError> {
            if v.is_finite() && (lo..=hi).contains(&v) {
                Ok(())
            } else {
                Err(SynthError::Config {
                    field,
                    reason: format!("{v} is not in [{lo}, {hi}]"),
                })
            }
        }
        fn order(field: &'static str, lo: f64, hi: f64) -> Result<(), SynthError> {
            if lo <= hi {
                Ok(())
            } else {
                Err(SynthError::Config {
                    field,
                    reason: format!("{hi} is below the minimum {lo}"),
                })
            }
        }
        if let Some(d) = &self.drivers {
            check("realism.drivers.v0_cv", d.v0_cv, 0.0, 1.0)?;
            check("realism.drivers.headway_cv", d.headway_cv, 0.0, 1.0)?;
            check("realism.drivers.a_max_median", d.a_max_median, 0.5, 0.9)?;
            check("realism.drivers.a_max_cv", d.a_max_cv, 0.0, 1.0)?;
            check("realism.drivers.b_comf_cv", d.b_comf_cv, 0.0, 1.0)?;
            check("realism.drivers.s0_cv", d.s0_cv, 0.0, 1.0)?;
        }
        if let Some(r) = &self.reaction {
            check(
                "realism.reaction.min_s",
                r.min_s,
                0.0,
                ReactionTime::LIMIT_S,
            )?;
            check(
                "realism.reaction.max_s",
                r.max_s,
                0.0,
                ReactionTime::LIMIT_S,
            )?;
            order("realism.reaction.max_s", r.min_s, r.max_s)?;
            check("realism.reaction.mean_s", r.mean_s, r.min_s, r.max_s)?;
            check("realism.reaction.sd_s", r.sd_s, 0.0, ReactionTime::LIMIT_S)?;
        }
        if let Some(g) = &self.gaps {
            check("realism.gaps.min_s", g.min_s, 0.0, 20.0)?;
            check("realism.gaps.max_s", g.max_s, 0.0, 20.0)?;
            order("realism.gaps.max_s", g.min_s, g.max_s)?;
            check("realism.gaps.mean_s", g.mean_s, g.min_s, g.max_s)?;
            check("realism.gaps.sd_s", g.sd_s, 0.0, 20.0)?;
            check("realism.gaps.creep_share", g.creep_share, 0.0, 1.0)?;
            check("realism.gaps.creep_max_m", g.creep_max_m, 0.3, 1.2)?;
            check("realism.gaps.hesitant_share", g.hesitant_share, 0.0, 1.0)?;
            check(
                "realism.gaps.hesitation_max_s",
                g.hesitation_max_s,
                0.0,
                3.0,
            )?;
        }
        if let Some(w) = &self.wander {
            check("realism.wander.sd_m", w.sd_m, 0.0, 0.25)?;
            check(
                "realism.wander.wavelength_min_m",
                w.wavelength_min_m,
                10.0,
                1000.0,
            )?;
            check(
                "realism.wander.wavelength_max_m",
                w.wavelength_max_m,
                10.0,
                1000.0,
            )?;
            order(
                "realism.wander.wavelength_max_m",
                w.wavelength_min_m,
                w.wavelength_max_m,
            )?;
        }
        if let Some(s) = &self.speed_noise {
            check("realism.speed_noise.sd_mps2", s.sd_mps2, 0.0, 1.0)?;
            check("realism.speed_noise.tau_s", s.tau_s, 0.1, 60.0)?;
        }
        if let Some(t) = &self.tracking {
            check(
                "realism.tracking.detection_sd_m",
                t.detection_sd_m,
                0.0,
                0.5,
            )?;
            check("realism.tracking.jerk_psd", t.jerk_psd, 1e-3, 100.0)?;
        }
        Ok(())
    }
}

/// A realism profile name that is not one of [`REALISM_PROFILES`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown realism profile {given:?} (expected one of: {})", REALISM_PROFILES.join(", "))]
pub struct UnknownRealism {
    pub given: String,
}

/// `off` or `drone`.
impl FromStr for Realism {
    type Err = UnknownRealism;

    fn from_str(s: &str) -> Result<Realism, UnknownRealism> {
        match s {
            "off" => Ok(Realism::off()),
            "drone" => Ok(Realism::drone()),
            _ => Err(UnknownRealism {
                given: s.to_string(),
            }),
        }
    }
}

fn std_normal<R: Rng>(rng: &mut R) -> f64 {
    StandardNormal.sample(rng)
}

/// A normal of `mean` and `sd` truncated to `[lo, hi]` (by rejection, clamped after
/// 16 tries).
pub(crate) fn truncated_normal<R: Rng>(rng: &mut R, mean: f64, sd: f64, lo: f64, hi: f64) -> f64 {
    for _ in 0..16 {
        let x = mean + sd * std_normal(rng);
        if (lo..=hi).contains(&x) {
            return x;
        }
    }
    mean.clamp(lo, hi)
}

/// A lognormal factor of median `median` and coefficient of variation `cv`, truncated
/// to `[lo, hi]`.
fn lognormal_factor<R: Rng>(rng: &mut R, median: f64, cv: f64, lo: f64, hi: f64) -> f64 {
    let sigma = (1.0 + cv * cv).ln().sqrt();
    for _ in 0..16 {
        let x = median * (sigma * std_normal(rng)).exp();
        if (lo..=hi).contains(&x) {
            return x;
        }
    }
    median.clamp(lo, hi)
}

/// How far under the class's top speed spread desired speeds and the speed noise stay
/// (m/s).
pub(crate) const V0_MARGIN: f64 = 0.3;

/// One driver's parameters with a profile's spread (the class's own dynamics when the
/// spread is off).
pub(crate) fn spread_driver<R: Rng>(
    class: Dynamics,
    spread: &DriverSpread,
    rng: &mut R,
) -> (f64, Dynamics) {
    let mut d = class;
    let v0 = (class.v0_mean * lognormal_factor(rng, 1.0, spread.v0_cv, 0.0, f64::INFINITY))
        .clamp(class.v0_min, (class.v0_max - V0_MARGIN).max(class.v0_min));
    d.headway *= lognormal_factor(rng, 1.0, spread.headway_cv, 0.5, 2.0);
    d.a_max *= lognormal_factor(rng, spread.a_max_median, spread.a_max_cv, 0.5, 0.9);
    d.b_comf *= lognormal_factor(rng, 1.0, spread.b_comf_cv, 0.6, 1.6);
    d.b_comf = d.b_comf.min(0.6 * d.b_max);
    d.s0 *= lognormal_factor(rng, 1.0, spread.s0_cv, 0.5, 2.0);
    (v0, d)
}

/// A reaction delay in whole frames.
pub(crate) fn reaction_frames<R: Rng>(r: &ReactionTime, rng: &mut R) -> usize {
    let t = truncated_normal(rng, r.mean_s, r.sd_s, r.min_s, r.max_s);
    (t / FRAME_DT).round().max(0.0) as usize
}

/// A driver's gap-acceptance traits: (critical gap s, creep m, hesitation s).
pub(crate) fn gap_traits<R: Rng>(g: &GapAcceptance, rng: &mut R) -> (f64, f64, f64) {
    let tc = truncated_normal(rng, g.mean_s, g.sd_s, g.min_s, g.max_s);
    let creep = if rng.random::<f64>() < g.creep_share {
        rng.random_range(0.3..=g.creep_max_m)
    } else {
        0.0
    };
    let hesitation = if rng.random::<f64>() < g.hesitant_share {
        g.hesitation_max_s * (1.0 - rng.random::<f64>())
    } else {
        0.0
    };
    (tc, creep, hesitation)
}

/// Number of sinusoids of a lateral wander.
const WANDER_PARTS: usize = 3;

/// A vehicle's lateral wander: amplitude (m), wavenumber (rad/m) and phase of each part.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct LateralWander {
    parts: [(f64, f64, f64); WANDER_PARTS],
}

impl LateralWander {
    pub(crate) fn sample<R: Rng>(w: &Wander, scale: f64, rng: &mut R) -> LateralWander {
        let amp = w.sd_m * scale * (2.0 / WANDER_PARTS as f64).sqrt();
        let (lo, hi) = (w.wavelength_min_m.ln(), w.wavelength_max_m.ln());
        let mut parts = [(0.0, 0.0, 0.0); WANDER_PARTS];
        for p in &mut parts {
            let u: f64 = rng.random();
            let lambda = (lo + (hi - lo) * u).exp();
            let phase = rng.random::<f64>() * std::f64::consts::TAU;
            *p = (amp, std::f64::consts::TAU / lambda, phase);
        }
        LateralWander { parts }
    }

    /// Offset to the left of the direction of travel (m) and its slope d/ds at `s`.
    pub(crate) fn at(&self, s: f64) -> (f64, f64) {
        self.parts.iter().fold((0.0, 0.0), |(o, d), &(a, k, ph)| {
            let x = k * s + ph;
            (o + a * x.sin(), d + a * k * x.cos())
        })
    }
}

/// One step of an Ornstein–Uhlenbeck process of standard deviation `sd` and
/// correlation time `tau` over one frame.
pub(crate) fn ou_step<R: Rng>(x: f64, n: &SpeedNoise, rng: &mut R) -> f64 {
    let phi = (-FRAME_DT / n.tau_s).exp();
    x * phi + n.sd_mps2 * (1.0 - phi * phi).sqrt() * std_normal(rng)
}

type M3 = [[f64; 3]; 3];

fn mul(a: &M3, b: &M3) -> M3 {
    let mut c = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            c[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    c
}

fn transpose(a: &M3) -> M3 {
    let mut t = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            t[i][j] = a[j][i];
        }
    }
    t
}

fn inverse(m: &M3) -> M3 {
    let [[a, b, c], [d, e, f], [g, h, i]] = *m;
    let (ca, cb, cc) = (e * i - f * h, f * g - d * i, d * h - e * g);
    let det = a * ca + b * cb + c * cc;
    let k = if det.abs() > 1e-300 { 1.0 / det } else { 0.0 };
    [
        [ca * k, (c * h - b * i) * k, (b * f - c * e) * k],
        [cb * k, (a * i - c * g) * k, (c * d - a * f) * k],
        [cc * k, (b * g - a * h) * k, (a * e - b * d) * k],
    ]
}

fn mv(a: &M3, x: &[f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|i| a[i][0] * x[0] + a[i][1] * x[1] + a[i][2] * x[2])
}

/// Frames smoothed before and after a track, so every frame of it carries the
/// smoother's interior residual (a filter started or stopped at the track's own ends
/// would leave its ends, and whole short tracks, far rougher).
const NOISE_PAD: usize = 30;

/// What a constant-acceleration Kalman filter and RTS smoother leave of white
/// measurement noise on one coordinate of an `n`-frame track (m). The smoother is
/// linear, so smoothing the noise alone and adding it to the true positions equals
/// smoothing noisy measurements, without blurring the simulated motion.
pub(crate) fn smoothed_noise<R: Rng>(n: usize, t: &TrackingNoise, rng: &mut R) -> Vec<f64> {
    if n == 0 || t.detection_sd_m <= 0.0 {
        return vec![0.0; n];
    }
    let mut v = rts_smoothed_noise(n + 2 * NOISE_PAD, t, rng);
    v.truncate(n + NOISE_PAD);
    v.drain(..NOISE_PAD);
    v
}

fn rts_smoothed_noise<R: Rng>(n: usize, t: &TrackingNoise, rng: &mut R) -> Vec<f64> {
    let (dt, q) = (FRAME_DT, t.jerk_psd);
    let r2 = t.detection_sd_m * t.detection_sd_m;
    let f: M3 = [[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]];
    let ft = transpose(&f);
    let qm: M3 = [
        [
            q * dt.powi(5) / 20.0,
            q * dt.powi(4) / 8.0,
            q * dt.powi(3) / 6.0,
        ],
        [
            q * dt.powi(4) / 8.0,
            q * dt.powi(3) / 3.0,
            q * dt.powi(2) / 2.0,
        ],
        [q * dt.powi(3) / 6.0, q * dt.powi(2) / 2.0, q * dt],
    ];
    let z: Vec<f64> = (0..n).map(|_| t.detection_sd_m * std_normal(rng)).collect();
    // Forward filter: predicted and filtered states and covariances.
    let mut x = [z[0], 0.0, 0.0];
    let mut p: M3 = [[r2, 0.0, 0.0], [0.0, 4.0, 0.0], [0.0, 0.0, 4.0]];
    let mut xp = Vec::with_capacity(n);
    let mut pp = Vec::with_capacity(n);
    let mut xf = Vec::with_capacity(n);
    let mut pf = Vec::with_capacity(n);
    for (k, &zk) in z.iter().enumerate() {
        if k > 0 {
            x = mv(&f, &x);
            let fp = mul(&mul(&f, &p), &ft);
            for i in 0..3 {
                for j in 0..3 {
                    p[i][j] = fp[i][j] + qm[i][j];
                }
            }
        }
        xp.push(x);
        pp.push(p);
        let s = p[0][0] + r2;
        let gain = [p[0][0] / s, p[1][0] / s, p[2][0] / s];
        let y = zk - x[0];
        for i in 0..3 {
            x[i] += gain[i] * y;
        }
        let row0 = p[0];
        for i in 0..3 {
            for j in 0..3 {
                p[i][j] -= gain[i] * row0[j];
            }
        }
        xf.push(x);
        pf.push(p);
    }
    // Backward pass.
    let mut out = vec![0.0; n];
    let mut xs = xf[n - 1];
    out[n - 1] = xs[0];
    for k in (0..n - 1).rev() {
        let c = mul(&mul(&pf[k], &ft), &inverse(&pp[k + 1]));
        let d = [0, 1, 2].map(|i| xs[i] - xp[k + 1][i]);
        let cd = mv(&c, &d);
        xs = [0, 1, 2].map(|i| xf[k][i] + cd[i]);
        out[k] = xs[0];
    }
    out
}

/// The (s, v) of one vehicle over the last frames, newest last.
pub(crate) type History = VecDeque<(f64, f64)>;

/// Frames of history kept per vehicle (the longest delay plus one).
pub(crate) const HISTORY_FRAMES: usize = (ReactionTime::LIMIT_S / FRAME_DT) as usize + 2;

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand::rngs::StdRng;

    #[test]
    fn profiles_parse_and_validate() {
        assert!(Realism::default().is_off());
        assert_eq!("off".parse::<Realism>().unwrap(), Realism::off());
        assert_eq!("drone".parse::<Realism>().unwrap(), Realism::drone());
        assert!(
            "Drone"
                .parse::<Realism>()
                .unwrap_err()
                .to_string()
                .contains("off, drone")
        );
        Realism::drone().validate().unwrap();
        let mut r = Realism::drone();
        r.reaction = Some(ReactionTime {
            min_s: 1.2,
            max_s: 0.8,
            ..ReactionTime::default()
        });
        assert!(matches!(
            r.validate(),
            Err(SynthError::Config {
                field: "realism.reaction.max_s",
                ..
            })
        ));
        r.reaction = None;
        r.tracking = Some(TrackingNoise {
            jerk_psd: f64::NAN,
            ..TrackingNoise::default()
        });
        assert!(matches!(
            r.validate(),
            Err(SynthError::Config {
                field: "realism.tracking.jerk_psd",
                ..
            })
        ));
    }

    #[test]
    fn smoothed_noise_is_a_few_cm_and_smooth() {
        let mut rng = StdRng::seed_from_u64(3);
        let v = smoothed_noise(4000, &TrackingNoise::default(), &mut rng);
        let mid = &v[100..3900];
        let sd = (mid.iter().map(|x| x * x).sum::<f64>() / mid.len() as f64).sqrt();
        assert!((0.01..0.05).contains(&sd), "residual sd {sd}");
        let lag = |l: usize| {
            mid.windows(l + 1).map(|w| w[0] * w[l]).sum::<f64>()
                / (mid.len() - l) as f64
                / (sd * sd)
        };
        assert!(lag(3) > 0.7, "{}", lag(3));
        let acc: Vec<f64> = mid
            .windows(5)
            .map(|w| (w[4] - 2.0 * w[2] + w[0]) / (4.0 * FRAME_DT * FRAME_DT))
            .collect();
        let sa = (acc.iter().map(|x| x * x).sum::<f64>() / acc.len() as f64).sqrt();
        assert!(sa < 0.15, "acceleration noise {sa}");
    }

    #[test]
    fn wander_is_bounded_and_driver_draws_stay_in_range() {
        let mut rng = StdRng::seed_from_u64(5);
        let w = LateralWander::sample(&Wander::default(), 1.0, &mut rng);
        let bound = Wander::default().sd_m * (2.0 * WANDER_PARTS as f64).sqrt() + 1e-12;
        for i in 0..2000 {
            let (o, _) = w.at(i as f64 * 0.5);
            assert!(o.abs() <= bound);
        }
        let car = Dynamics::of(kigan_data::AgentClass::Car);
        for _ in 0..500 {
            let (v0, d) = spread_driver(car, &DriverSpread::default(), &mut rng);
            assert!(v0 >= car.v0_min && v0 <= car.v0_max - V0_MARGIN);
            assert!(d.a_max <= 0.9 * car.a_max + 1e-12 && d.a_max >= 0.5 * car.a_max - 1e-12);
            assert!(d.b_comf < d.b_max && d.headway > 0.0 && d.s0 > 0.0);
            let f = reaction_frames(&ReactionTime::default(), &mut rng);
            assert!((5..=15).contains(&f), "{f}");
        }
    }
}
