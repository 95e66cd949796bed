//! Arc-length parametrised planar paths for the generator: straight lines joined by
//! quintic Bézier blends. A quintic whose first three and last three control points are
//! collinear with the adjoining lines has zero curvature at both ends, so a path is
//! continuous in position, direction and curvature — no lateral-acceleration jumps where
//! a turn starts or ends. Agents move by arc length `s`, so a simulated speed is exactly
//! the speed along the drawn curve.

use glam::DVec2;

/// Gauss–Legendre nodes and weights (5 points on [-1, 1]).
const GL_X: [f64; 5] = [
    0.0,
    -0.538_469_310_105_683_1,
    0.538_469_310_105_683_1,
    -0.906_179_845_938_664,
    0.906_179_845_938_664,
];
const GL_W: [f64; 5] = [
    0.568_888_888_888_888_9,
    0.478_628_670_499_366_5,
    0.478_628_670_499_366_5,
    0.236_926_885_056_189_1,
    0.236_926_885_056_189_1,
];

/// Intervals of the arc-length table of one quintic.
const QUINTIC_SAMPLES: usize = 64;

/// Handle lengths of a turn blend, as fractions of the distance to the corner where the
/// entry and exit lines meet. 0.3 / 0.65 gives a left-turn radius of about 15 m and a
/// right-turn radius of about 6 m on the Tianjin geometry.
const HANDLE_NEAR: f64 = 0.3;
const HANDLE_FAR: f64 = 0.65;

/// A quintic Bézier curve with an arc-length table.
#[derive(Debug, Clone)]
struct Quintic {
    p: [DVec2; 6],
    /// Cumulative arc length at t = i / QUINTIC_SAMPLES.
    cum: Vec<f64>,
}

impl Quintic {
    fn new(p: [DVec2; 6]) -> Quintic {
        let mut q = Quintic {
            p,
            cum: Vec::with_capacity(QUINTIC_SAMPLES + 1),
        };
        q.cum.push(0.0);
        let mut acc = 0.0;
        for i in 0..QUINTIC_SAMPLES {
            let a = i as f64 / QUINTIC_SAMPLES as f64;
            let b = (i + 1) as f64 / QUINTIC_SAMPLES as f64;
            acc += q.arc(a, b);
            q.cum.push(acc);
        }
        q
    }

    fn len(&self) -> f64 {
        self.cum[QUINTIC_SAMPLES]
    }

    fn point(&self, t: f64) -> DVec2 {
        let u = 1.0 - t;
        let b = [
            u * u * u * u * u,
            5.0 * t * u * u * u * u,
            10.0 * t * t * u * u * u,
            10.0 * t * t * t * u * u,
            5.0 * t * t * t * t * u,
            t * t * t * t * t,
        ];
        let mut out = DVec2::ZERO;
        for (bi, pi) in b.iter().zip(self.p.iter()) {
            out += *pi * *bi;
        }
        out
    }

    fn d1(&self, t: f64) -> DVec2 {
        let u = 1.0 - t;
        let b = [
            u * u * u * u,
            4.0 * t * u * u * u,
            6.0 * t * t * u * u,
            4.0 * t * t * t * u,
            t * t * t * t,
        ];
        let mut out = DVec2::ZERO;
        for (i, bi) in b.iter().enumerate() {
            out += (self.p[i + 1] - self.p[i]) * (5.0 * bi);
        }
        out
    }

    fn d2(&self, t: f64) -> DVec2 {
        let u = 1.0 - t;
        let b = [u * u * u, 3.0 * t * u * u, 3.0 * t * t * u, t * t * t];
        let mut out = DVec2::ZERO;
        for (i, bi) in b.iter().enumerate() {
            out += (self.p[i + 2] - self.p[i + 1] * 2.0 + self.p[i]) * (20.0 * bi);
        }
        out
    }

    /// Arc length between parameters `a` and `b` (Gauss–Legendre).
    fn arc(&self, a: f64, b: f64) -> f64 {
        let h = 0.5 * (b - a);
        let m = 0.5 * (a + b);
        GL_X.iter()
            .zip(GL_W.iter())
            .map(|(x, w)| w * self.d1(m + h * x).length())
            .sum::<f64>()
            * h
    }

    /// Parameter at arc length `s` (clamped to the curve): table lookup, then Newton.
    fn t_at(&self, s: f64) -> f64 {
        let len = self.len();
        if s <= 0.0 {
            return 0.0;
        }
        if s >= len {
            return 1.0;
        }
        let i = self
            .cum
            .partition_point(|&c| c <= s)
            .saturating_sub(1)
            .min(QUINTIC_SAMPLES - 1);
        let t0 = i as f64 / QUINTIC_SAMPLES as f64;
        let t1 = (i + 1) as f64 / QUINTIC_SAMPLES as f64;
        let (c0, c1) = (self.cum[i], self.cum[i + 1]);
        let mut t = if c1 > c0 {
            t0 + (t1 - t0) * (s - c0) / (c1 - c0)
        } else {
            t0
        };
        for _ in 0..3 {
            let f = c0 + self.arc(t0, t) - s;
            let d = self.d1(t).length();
            if d < 1e-12 {
                break;
            }
            t = (t - f / d).clamp(t0, t1);
        }
        t
    }

    fn eval(&self, s: f64) -> PathPoint {
        let t = self.t_at(s);
        let d1 = self.d1(t);
        let d2 = self.d2(t);
        let n = d1.length();
        let dir = if n > 1e-12 {
            d1 / n
        } else {
            (self.p[5] - self.p[0]).normalize_or(DVec2::X)
        };
        let curvature = if n > 1e-9 {
            d1.perp_dot(d2) / (n * n * n)
        } else {
            0.0
        };
        PathPoint {
            pos: self.point(t),
            dir,
            curvature,
        }
    }
}

#[derive(Debug, Clone)]
enum Segment {
    Line { a: DVec2, dir: DVec2, len: f64 },
    Curve(Quintic),
}

impl Segment {
    fn len(&self) -> f64 {
        match self {
            Segment::Line { len, .. } => *len,
            Segment::Curve(q) => q.len(),
        }
    }

    fn eval(&self, s: f64) -> PathPoint {
        match self {
            Segment::Line { a, dir, .. } => PathPoint {
                pos: *a + *dir * s,
                dir: *dir,
                curvature: 0.0,
            },
            Segment::Curve(q) => q.eval(s),
        }
    }
}

/// Position, unit direction of travel and signed curvature (1/m, positive = turning
/// left) at one arc length of a [`Path`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PathPoint {
    pub pos: DVec2,
    pub dir: DVec2,
    pub curvature: f64,
}

/// A planar path parametrised by arc length. Beyond either end it continues as the
/// tangent line, so an agent a little past the end still has a position.
#[derive(Debug, Clone)]
pub struct Path {
    segs: Vec<Segment>,
    starts: Vec<f64>,
    len: f64,
}

impl Path {
    fn from_segments(segs: Vec<Segment>) -> Path {
        let mut starts = Vec::with_capacity(segs.len());
        let mut acc = 0.0;
        for s in &segs {
            starts.push(acc);
            acc += s.len();
        }
        Path {
            segs,
            starts,
            len: acc,
        }
    }

    /// Total arc length in metres.
    pub fn len(&self) -> f64 {
        self.len
    }

    /// True for a path without any segment.
    pub fn is_empty(&self) -> bool {
        self.segs.is_empty()
    }

    /// Position, direction and curvature at arc length `s`.
    pub fn at(&self, s: f64) -> PathPoint {
        let Some(first) = self.segs.first() else {
            return PathPoint {
                pos: DVec2::ZERO,
                dir: DVec2::X,
                curvature: 0.0,
            };
        };
        if s <= 0.0 {
            let p = first.eval(0.0);
            return PathPoint {
                pos: p.pos + p.dir * s,
                dir: p.dir,
                curvature: 0.0,
            };
        }
        if s >= self.len {
            let last = &self.segs[self.segs.len() - 1];
            let p = last.eval(last.len());
            return PathPoint {
                pos: p.pos + p.dir * (s - self.len),
                dir: p.dir,
                curvature: 0.0,
            };
        }
        let i = self.starts.partition_point(|&a| a <= s).saturating_sub(1);
        self.segs[i].eval(s - self.starts[i])
    }

    /// Position at arc length `s`.
    pub fn point(&self, s: f64) -> DVec2 {
        self.at(s).pos
    }

    /// Direction of travel at `s` as an angle from +x (radians, −π..π].
    pub fn heading(&self, s: f64) -> f64 {
        let d = self.at(s).dir;
        d.y.atan2(d.x)
    }

    /// Points every `step` metres from 0 to the end (the end included).
    pub fn sample(&self, step: f64) -> Vec<(f64, DVec2)> {
        let n = (self.len / step).ceil().max(1.0) as usize;
        (0..=n)
            .map(|i| {
                let s = (i as f64 * step).min(self.len);
                (s, self.point(s))
            })
            .collect()
    }

    /// Arc length of the path point nearest to `p` and its distance (brute force on a
    /// 0.25 m sampling refined by a local search; for setup code, not per step).
    pub fn project(&self, p: DVec2) -> (f64, f64) {
        let mut best = (0.0, f64::INFINITY);
        for (s, q) in self.sample(0.25) {
            let d = q.distance(p);
            if d < best.1 {
                best = (s, d);
            }
        }
        let (mut lo, mut hi) = ((best.0 - 0.25).max(0.0), (best.0 + 0.25).min(self.len));
        for _ in 0..40 {
            let m1 = lo + (hi - lo) / 3.0;
            let m2 = hi - (hi - lo) / 3.0;
            if self.point(m1).distance(p) < self.point(m2).distance(p) {
                hi = m2;
            } else {
                lo = m1;
            }
        }
        let s = 0.5 * (lo + hi);
        (s, self.point(s).distance(p))
    }
}

/// Builds a [`Path`] piece by piece from a start point.
#[derive(Debug, Clone)]
pub(crate) struct PathBuilder {
    segs: Vec<Segment>,
    cursor: DVec2,
}

impl PathBuilder {
    pub(crate) fn new(start: DVec2) -> PathBuilder {
        PathBuilder {
            segs: Vec::new(),
            cursor: start,
        }
    }

    /// A straight line from the cursor to `p` (skipped when shorter than 1 mm).
    pub(crate) fn line_to(mut self, p: DVec2) -> PathBuilder {
        let d = p - self.cursor;
        let len = d.length();
        if len > 1e-3 {
            self.segs.push(Segment::Line {
                a: self.cursor,
                dir: d / len,
                len,
            });
        }
        self.cursor = p;
        self
    }

    /// A G2 blend from the cursor (leaving along `d_in`) to `p` (arriving along `d_out`).
    /// When the two lines meet ahead of both points the handles are placed towards that
    /// corner; for (nearly) parallel lines — a straight crossing with a lateral shift —
    /// they split the distance in fifths.
    pub(crate) fn blend_to(mut self, p: DVec2, d_in: DVec2, d_out: DVec2) -> PathBuilder {
        let p0 = self.cursor;
        let r = p - p0;
        let det = d_in.perp_dot(d_out);
        let ctrl = if det.abs() > 0.05 {
            let t = r.perp_dot(d_out) / det;
            let u = d_in.perp_dot(r) / det;
            if t > 0.1 && u > 0.1 {
                [
                    p0,
                    p0 + d_in * (HANDLE_NEAR * t),
                    p0 + d_in * (HANDLE_FAR * t),
                    p - d_out * (HANDLE_FAR * u),
                    p - d_out * (HANDLE_NEAR * u),
                    p,
                ]
            } else {
                fifths(p0, d_in, p, d_out, r.length())
            }
        } else {
            fifths(
                p0,
                d_in,
                p,
                d_out,
                r.dot(d_in).abs().max(r.length() * 0.5).max(0.5),
            )
        };
        let q = Quintic::new(ctrl);
        if q.len() > 1e-3 {
            self.segs.push(Segment::Curve(q));
        }
        self.cursor = p;
        self
    }

    pub(crate) fn build(self) -> Path {
        Path::from_segments(self.segs)
    }
}

fn fifths(p0: DVec2, d_in: DVec2, p: DVec2, d_out: DVec2, l: f64) -> [DVec2; 6] {
    [
        p0,
        p0 + d_in * (0.2 * l),
        p0 + d_in * (0.4 * l),
        p - d_out * (0.4 * l),
        p - d_out * (0.2 * l),
        p,
    ]
}

/// A polyline through `points` whose interior corners are rounded by G2 blends of at
/// most `radius` metres cut-back (less where the legs are short). Used for walkways.
pub(crate) fn smoothed_polyline(points: &[DVec2], radius: f64) -> Path {
    let pts: Vec<DVec2> = points
        .iter()
        .copied()
        .fold(Vec::new(), |mut acc: Vec<DVec2>, p| {
            if acc.last().is_none_or(|q| q.distance(p) > 1e-3) {
                acc.push(p);
            }
            acc
        });
    let Some(&first) = pts.first() else {
        return Path::from_segments(Vec::new());
    };
    let mut b = PathBuilder::new(first);
    for i in 1..pts.len().saturating_sub(1) {
        let (a, v, c) = (pts[i - 1], pts[i], pts[i + 1]);
        let d1 = (v - a).normalize();
        let d2 = (c - v).normalize();
        let cut = radius.min(0.45 * v.distance(a)).min(0.45 * v.distance(c));
        if d1.dot(d2) > 0.9999 || cut < 0.05 {
            b = b.line_to(v);
            continue;
        }
        b = b.line_to(v - d1 * cut).blend_to(v + d2 * cut, d1, d2);
    }
    if pts.len() > 1 {
        b = b.line_to(pts[pts.len() - 1]);
    }
    b.build()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn turn() -> Path {
        PathBuilder::new(DVec2::new(-50.0, 0.0))
            .line_to(DVec2::new(0.0, 0.0))
            .blend_to(DVec2::new(18.0, 18.0), DVec2::X, DVec2::Y)
            .line_to(DVec2::new(18.0, 60.0))
            .build()
    }

    #[test]
    fn arc_length_is_exact_along_the_path() {
        let p = turn();
        // Chord lengths over small steps sum to the parametrised length.
        let mut chord = 0.0;
        let n = 20_000;
        for i in 0..n {
            let a = p.len() * i as f64 / n as f64;
            let b = p.len() * (i + 1) as f64 / n as f64;
            chord += p.point(a).distance(p.point(b));
        }
        assert!(
            (chord - p.len()).abs() < 1e-3,
            "chord {chord} len {}",
            p.len()
        );
        // Equal steps in s give equal chords (speed along the path is the simulated speed).
        for k in 0..200 {
            let s = 40.0 + k as f64 * 0.2;
            let d = p.point(s + 0.1).distance(p.point(s));
            assert!((d - 0.1).abs() < 1e-5, "step at {s}: {d}");
        }
    }

    #[test]
    fn blend_is_g2_and_turns_left() {
        let p = turn();
        let a = p.at(49.99);
        let b = p.at(50.01);
        assert!(
            a.curvature.abs() < 1e-3 && b.curvature.abs() < 2e-3,
            "{a:?} {b:?}"
        );
        let end = p.at(p.len() - 42.0 - 0.01);
        assert!(end.curvature.abs() < 2e-3 && (end.dir - DVec2::Y).length() < 1e-3);
        let kmax = (0..1000)
            .map(|i| p.at(50.0 + i as f64 * 0.03).curvature)
            .fold(0.0, f64::max);
        assert!(kmax > 0.0 && 1.0 / kmax > 10.0, "min radius {}", 1.0 / kmax);
    }

    #[test]
    fn extrapolates_beyond_the_ends_and_projects() {
        let p = turn();
        assert!((p.point(-5.0) - DVec2::new(-55.0, 0.0)).length() < 1e-9);
        assert!((p.point(p.len() + 2.0) - DVec2::new(18.0, 62.0)).length() < 1e-9);
        let (s, d) = p.project(DVec2::new(-20.0, 1.0));
        assert!((s - 30.0).abs() < 1e-3 && (d - 1.0).abs() < 1e-3);
    }

    #[test]
    fn smoothed_polyline_rounds_corners() {
        let p = smoothed_polyline(
            &[DVec2::ZERO, DVec2::new(10.0, 0.0), DVec2::new(10.0, 10.0)],
            2.0,
        );
        assert!(p.len() < 20.0 && p.len() > 19.0);
        assert!(p.point(p.len()).distance(DVec2::new(10.0, 10.0)) < 1e-9);
    }
}
