//! The fixed-time signal plan the generator obeys and writes: the real Tianjin
//! timeline (`TrafficLight_8_2_1.csv`) when one is given, otherwise a built-in cycle
//! measured from that file. Either way the plan is a list of change rows on the raw
//! 29.97 Hz clock — exactly what `TrafficLight_<name>.csv` holds — extended cyclically
//! before and after the file's span so warm-up and long recordings have signals too.
//!
//! Measured from `TrafficLight_8_2_1.csv` (20 complete cycles, raw frames at 29.97 Hz):
//! NS green 779.6 (26.01 s), NS yellow 89.7 (2.99 s), all red 30.0 (1.00 s), EW green
//! 779.4 (26.01 s), EW yellow 89.95 (3.00 s), all red 29.6 (0.99 s); cycle 1798.25 raw
//! frames = 60.00 s; the file starts with NS green at raw frame −489.

use std::collections::BTreeMap;
use std::path::Path;

use kigan_data::sind::LightState;

use super::SynthError;
use super::layout::Approach;

/// Raw video frame rate of SinD (Hz).
pub const RAW_FPS: f64 = 29.97;
/// Raw frames per data frame (data is 29.97 Hz / 3 ≈ 10 Hz).
pub const RAW_PER_FRAME: i64 = 3;
/// Seconds between data frames (3 / 29.97 s = 100.1001… ms).
pub const FRAME_DT: f64 = 3.0 / 29.97;

/// Timestamp of a data frame as SinD writes it (ms).
pub fn frame_timestamp_ms(frame: i64) -> f64 {
    frame as f64 * 3000.0 / RAW_FPS
}

/// Timestamp of a raw frame (ms), the `timestamp(ms)` column of the light file.
pub fn raw_timestamp_ms(raw: i64) -> f64 {
    raw as f64 * 1000.0 / RAW_FPS
}

/// Number of light heads (`Traffic light 1..8`).
pub const LIGHTS: usize = 8;
/// Lights of the north–south group (1-based).
pub const NS_LIGHTS: [usize; 4] = [1, 4, 5, 8];
/// Lights of the east–west group (1-based).
pub const EW_LIGHTS: [usize; 4] = [2, 3, 6, 7];

/// One change row of the plan: from `raw_frame` on the heads show `states`
/// (index 0 = `Traffic light 1`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlanChange {
    pub raw_frame: i64,
    pub states: [LightState; LIGHTS],
}

/// Built-in cycle: (NS state, EW state, duration in raw frames), NS green first.
const TIANJIN_CYCLE: [(LightState, LightState, i64); 6] = [
    (LightState::Green, LightState::Red, 779),
    (LightState::Yellow, LightState::Red, 90),
    (LightState::Red, LightState::Red, 30),
    (LightState::Red, LightState::Green, 780),
    (LightState::Red, LightState::Yellow, 90),
    (LightState::Red, LightState::Red, 29),
];
/// Raw frame at which the built-in plan's NS green starts (as in the real file).
const TIANJIN_START_RAW: i64 = -489;

fn group_states(ns: LightState, ew: LightState) -> [LightState; LIGHTS] {
    let mut s = [LightState::Red; LIGHTS];
    for l in NS_LIGHTS {
        s[l - 1] = ns;
    }
    for l in EW_LIGHTS {
        s[l - 1] = ew;
    }
    s
}

/// A fixed-time plan covering a span of raw frames.
#[derive(Debug, Clone, PartialEq)]
pub struct SignalPlan {
    changes: Vec<PlanChange>,
    /// For each change and light: index of the change where that light's current
    /// state began.
    run_start: Vec<[usize; LIGHTS]>,
}

impl SignalPlan {
    /// The built-in Tianjin cycle, covering raw frames `from_raw..=to_raw`.
    pub fn tianjin(from_raw: i64, to_raw: i64) -> SignalPlan {
        let cycle: i64 = TIANJIN_CYCLE.iter().map(|c| c.2).sum();
        let mut k = (from_raw - TIANJIN_START_RAW).div_euclid(cycle) - 1;
        let mut changes = Vec::new();
        'outer: loop {
            let mut t = TIANJIN_START_RAW + k * cycle;
            for (ns, ew, d) in TIANJIN_CYCLE {
                if t > to_raw {
                    break 'outer;
                }
                changes.push(PlanChange {
                    raw_frame: t,
                    states: group_states(ns, ew),
                });
                t += d;
            }
            k += 1;
        }
        SignalPlan::from_changes(trim(changes, from_raw))
    }

    /// The plan of a SinD light file (`TrafficLight_*.csv` with `Traffic light 1..8`),
    /// extended cyclically to cover `from_raw..=to_raw`: the file's phase sequence is
    /// continued with each phase's mean measured duration.
    pub fn from_file(path: &Path, from_raw: i64, to_raw: i64) -> Result<SignalPlan, SynthError> {
        let tl = kigan_data::sind::read_lights(path).map_err(|source| SynthError::Lights {
            path: path.to_path_buf(),
            source: Box::new(source),
        })?;
        let mut cols = [None; LIGHTS];
        for (i, c) in tl.columns.iter().enumerate() {
            let n = c.number as usize;
            if c.kind != kigan_data::sind::LightKind::Pedestrian
                && (1..=LIGHTS).contains(&n)
                && cols[n - 1].is_none()
            {
                cols[n - 1] = Some(i);
            }
        }
        if let Some(missing) = cols.iter().position(Option::is_none) {
            return Err(SynthError::LightsLayout {
                path: path.to_path_buf(),
                reason: format!(
                    "no column for Traffic light {} (the generator needs lights 1..8 of the Tianjin layout)",
                    missing + 1
                ),
            });
        }
        let mut changes: Vec<PlanChange> = Vec::new();
        for c in &tl.changes {
            let mut states = [LightState::Red; LIGHTS];
            for (l, col) in cols.iter().enumerate() {
                // Checked above: every light has a column.
                states[l] = col
                    .and_then(|i| c.states.get(i).copied())
                    .unwrap_or(LightState::Red);
            }
            match changes.last() {
                Some(last) if last.states == states => {}
                Some(last) if last.raw_frame == c.raw_frame => {
                    let n = changes.len();
                    changes[n - 1].states = states;
                }
                _ => changes.push(PlanChange {
                    raw_frame: c.raw_frame,
                    states,
                }),
            }
        }
        if changes.len() < 3 {
            return Err(SynthError::LightsLayout {
                path: path.to_path_buf(),
                reason: format!(
                    "{} distinct light states; at least three change rows are needed to extend the plan",
                    changes.len()
                ),
            });
        }
        Ok(SignalPlan::from_changes(trim(
            extend(changes, from_raw, to_raw),
            from_raw,
        )))
    }

    fn from_changes(changes: Vec<PlanChange>) -> SignalPlan {
        let mut run_start = Vec::with_capacity(changes.len());
        for (i, c) in changes.iter().enumerate() {
            let mut r = [i; LIGHTS];
            if i > 0 {
                let prev: &[usize; LIGHTS] = &run_start[i - 1];
                for l in 0..LIGHTS {
                    if changes[i - 1].states[l] == c.states[l] {
                        r[l] = prev[l];
                    }
                }
            }
            run_start.push(r);
        }
        SignalPlan { changes, run_start }
    }

    /// The change rows.
    pub fn changes(&self) -> &[PlanChange] {
        &self.changes
    }

    /// Index of the change in force at data frame `frame` (raw frame 3·frame).
    pub fn index_at(&self, frame: i64) -> usize {
        let raw = frame * RAW_PER_FRAME;
        self.changes
            .partition_point(|c| c.raw_frame <= raw)
            .saturating_sub(1)
    }

    /// State of light `light` (1-based) at data frame `frame`.
    pub fn state(&self, light: usize, frame: i64) -> LightState {
        let i = self.index_at(frame);
        self.changes
            .get(i)
            .map(|c| c.states[(light.clamp(1, LIGHTS)) - 1])
            .unwrap_or(LightState::Red)
    }

    /// State shown to vehicles of `approach` at data frame `frame`.
    pub fn approach_state(&self, approach: Approach, frame: i64) -> LightState {
        self.state(approach.light(), frame)
    }

    /// Identifies the current run of one light's state (the index of the change where
    /// it began), so decisions can be tied to one yellow or one red.
    pub fn run_id(&self, light: usize, frame: i64) -> usize {
        let i = self.index_at(frame);
        self.run_start
            .get(i)
            .map(|r| r[(light.clamp(1, LIGHTS)) - 1])
            .unwrap_or(0)
    }

    /// Seconds light `light` has shown its current state at data frame `frame`
    /// (infinite when the state began before the plan).
    pub fn time_in_state(&self, light: usize, frame: i64) -> f64 {
        let start = self.run_id(light, frame);
        if start == 0 {
            return f64::INFINITY;
        }
        match self.changes.get(start) {
            Some(c) => (frame * RAW_PER_FRAME - c.raw_frame) as f64 / RAW_FPS,
            None => f64::INFINITY,
        }
    }

    /// Seconds from data frame `frame` until light `light` changes state (infinite when
    /// it does not change within the plan).
    pub fn time_to_change(&self, light: usize, frame: i64) -> f64 {
        let l = light.clamp(1, LIGHTS) - 1;
        let i = self.index_at(frame);
        let Some(cur) = self.changes.get(i) else {
            return f64::INFINITY;
        };
        let raw = frame * RAW_PER_FRAME;
        for c in &self.changes[i + 1..] {
            if c.states[l] != cur.states[l] {
                return (c.raw_frame - raw) as f64 / RAW_FPS;
            }
        }
        f64::INFINITY
    }

    /// Mean duration (s) of each distinct phase (state of all heads) in the plan,
    /// counting only phases whose end is in the plan.
    pub fn phase_durations(&self) -> Vec<([LightState; LIGHTS], f64, usize)> {
        let mut acc: Vec<([LightState; LIGHTS], f64, usize)> = Vec::new();
        for w in self.changes.windows(2) {
            let d = (w[1].raw_frame - w[0].raw_frame) as f64 / RAW_FPS;
            match acc.iter_mut().find(|e| e.0 == w[0].states) {
                Some(e) => {
                    e.1 += d;
                    e.2 += 1;
                }
                None => acc.push((w[0].states, d, 1)),
            }
        }
        for e in &mut acc {
            e.1 /= e.2 as f64;
        }
        acc
    }
}

/// Drops changes superseded before `from_raw` (keeps the one in force at `from_raw`).
fn trim(changes: Vec<PlanChange>, from_raw: i64) -> Vec<PlanChange> {
    let first = changes
        .partition_point(|c| c.raw_frame <= from_raw)
        .saturating_sub(1);
    changes.into_iter().skip(first).collect()
}

/// The states of all heads as plain codes (orderable map keys).
type Code = [u8; LIGHTS];
/// (previous, current) phase → following (or preceding) phase → (count, states).
type Transitions = BTreeMap<(Code, Code), BTreeMap<Code, (usize, [LightState; LIGHTS])>>;

fn code(s: &[LightState; LIGHTS]) -> Code {
    let mut c = [0u8; LIGHTS];
    for (o, v) in c.iter_mut().zip(s.iter()) {
        *o = *v as u8;
    }
    c
}

/// Continues a periodic change sequence backwards to `from_raw` and forwards past
/// `to_raw`. Transitions are keyed on (previous, current) phase so that the two
/// all-red phases of a cycle continue differently; each phase lasts its mean measured
/// duration (keyed on the phase and its successor). Where a transition was never seen
/// the sequence stops and the last state holds.
fn extend(mut changes: Vec<PlanChange>, from_raw: i64, to_raw: i64) -> Vec<PlanChange> {
    let mut next: Transitions = BTreeMap::new();
    let mut prev: Transitions = BTreeMap::new();
    let mut dur: BTreeMap<(Code, Code), (i64, i64)> = BTreeMap::new();
    for w in changes.windows(3) {
        let k = (w[0].states, w[1].states);
        let e = next
            .entry((code(&k.0), code(&k.1)))
            .or_default()
            .entry(code(&w[2].states))
            .or_insert((0, w[2].states));
        e.0 += 1;
        let k2 = (w[1].states, w[2].states);
        let e = prev
            .entry((code(&k2.0), code(&k2.1)))
            .or_default()
            .entry(code(&w[0].states))
            .or_insert((0, w[0].states));
        e.0 += 1;
    }
    for w in changes.windows(2) {
        let e = dur
            .entry((code(&w[0].states), code(&w[1].states)))
            .or_insert((0, 0));
        e.0 += w[1].raw_frame - w[0].raw_frame;
        e.1 += 1;
    }
    let most = |m: &BTreeMap<[u8; LIGHTS], (usize, [LightState; LIGHTS])>| {
        m.values().max_by_key(|v| v.0).map(|v| v.1)
    };
    let mean = |a: &[LightState; LIGHTS], b: &[LightState; LIGHTS]| {
        dur.get(&(code(a), code(b)))
            .map(|(s, n)| ((*s as f64) / (*n as f64)).round() as i64)
    };
    // Forwards.
    while changes.last().is_some_and(|c| c.raw_frame <= to_raw) {
        let n = changes.len();
        let (a, b) = (changes[n - 2].states, changes[n - 1].states);
        let Some(c) = next.get(&(code(&a), code(&b))).and_then(most) else {
            break;
        };
        let Some(d) = mean(&b, &c).filter(|d| *d > 0) else {
            break;
        };
        let raw = changes[n - 1].raw_frame + d;
        changes.push(PlanChange {
            raw_frame: raw,
            states: c,
        });
    }
    // Backwards.
    let mut front: Vec<PlanChange> = Vec::new();
    let mut first = (changes[0], changes[1]);
    while first.0.raw_frame > from_raw {
        let Some(p) = prev
            .get(&(code(&first.0.states), code(&first.1.states)))
            .and_then(most)
        else {
            break;
        };
        let Some(d) = mean(&p, &first.0.states).filter(|d| *d > 0) else {
            break;
        };
        let c = PlanChange {
            raw_frame: first.0.raw_frame - d,
            states: p,
        };
        front.push(c);
        first = (c, first.0);
    }
    front.reverse();
    front.extend(changes);
    front
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_cycle_is_sixty_seconds_and_starts_like_the_file() {
        let p = SignalPlan::tianjin(-3000, 40_000);
        assert!(p.changes()[0].raw_frame <= -3000);
        let c = p
            .changes()
            .iter()
            .find(|c| c.raw_frame == TIANJIN_START_RAW)
            .expect("NS green at -489");
        assert_eq!(c.states[0], LightState::Green);
        assert_eq!(c.states[1], LightState::Red);
        let d = p.phase_durations();
        let ns_green = d.iter().find(|e| e.0[0] == LightState::Green).unwrap();
        assert!((ns_green.1 - 25.99).abs() < 0.01);
        let total: i64 = TIANJIN_CYCLE.iter().map(|c| c.2).sum();
        assert!(((total as f64) / RAW_FPS - 60.0).abs() < 0.05);
        // NS turns yellow at raw 290 as in the real file: data frame 97 (raw 291).
        assert_eq!(p.approach_state(Approach::North, 96), LightState::Green);
        assert_eq!(p.approach_state(Approach::North, 97), LightState::Yellow);
        assert_eq!(p.approach_state(Approach::West, 97), LightState::Red);
    }

    #[test]
    fn run_ids_and_time_to_change() {
        let p = SignalPlan::tianjin(-2000, 10_000);
        // NS is red through all-red, EW green, EW yellow and all-red: one run.
        let red_start = 127; // raw 381 > 380 (NS red from raw 380)
        let a = p.run_id(4, red_start);
        assert_eq!(p.state(4, red_start), LightState::Red);
        assert_eq!(p.run_id(4, red_start + 100), a);
        assert!((p.time_to_change(4, 0) - (290.0 / RAW_FPS)).abs() < 1e-9);
    }

    #[test]
    fn extension_continues_a_periodic_sequence() {
        let base = SignalPlan::tianjin(-489, 6000);
        let cut: Vec<PlanChange> = base
            .changes()
            .iter()
            .copied()
            .filter(|c| c.raw_frame <= 4000)
            .collect();
        let ext = extend(cut, -5000, 12_000);
        let reference = SignalPlan::tianjin(-5000, 12_000);
        // Phase order is reproduced and the times agree within the rounding of means.
        for c in ext
            .iter()
            .filter(|c| c.raw_frame > -5000 && c.raw_frame < 12_000)
        {
            let r = reference
                .changes()
                .iter()
                .min_by_key(|r| (r.raw_frame - c.raw_frame).abs())
                .unwrap();
            assert_eq!(r.states, c.states);
            assert!(
                (r.raw_frame - c.raw_frame).abs() <= 10,
                "{} vs {}",
                c.raw_frame,
                r.raw_frame
            );
        }
    }
}
