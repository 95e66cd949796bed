//! The SinD-format generator (`kigan_common::synth`) end to end: every property is
//! checked on the files it writes, read back with the project's SinD reader (which
//! parses them with the csv crate), never on the simulator's internal state:
//! physics (no overlaps within a lane, class limits, derivatives consistent with the
//! positions), signals (red crossings only by labelled violators and right turns,
//! labelled shares as configured, pedestrians on their phase), determinism, that the
//! light visibly matters for a constant-velocity forecast, the round trip through
//! `kigan_common::sind`, the real Tianjin light file and metadata as inputs, and the
//! errors.

use std::collections::BTreeMap;
use std::path::Path;

use kigan_common::AgentClass;
use kigan_common::sind::{CrossType, LightKind, PedRow, Recording, VehRow, Violation};
use kigan_common::synth::{
    self, Approach, DVec2, FRAME_DT, Intersection, SynthConfig, SynthError, SynthSummary,
    class_limits, frame_timestamp_ms,
};
use kigan_tests::data_or_skip;

fn generate(cfg: &SynthConfig) -> (tempfile::TempDir, SynthSummary, Recording) {
    let dir = tempfile::tempdir().unwrap();
    let summary = synth::generate(cfg, dir.path()).unwrap();
    let rec = Recording::load(dir.path()).unwrap();
    (dir, summary, rec)
}

fn cfg(seed: u64, minutes: f64) -> SynthConfig {
    SynthConfig {
        seed,
        minutes,
        ..SynthConfig::default()
    }
}

/// Rows of each vehicle track (the file is sorted by track, then frame).
fn veh_tracks(rec: &Recording) -> Vec<&[VehRow]> {
    split(&rec.vehicles, |r| r.track)
}

fn ped_tracks(rec: &Recording) -> Vec<&[PedRow]> {
    split(&rec.pedestrians, |r| r.track)
}

fn split<T>(rows: &[T], key: impl Fn(&T) -> u32) -> Vec<&[T]> {
    let mut out = Vec::new();
    let mut start = 0;
    for i in 1..=rows.len() {
        if i == rows.len() || key(&rows[i]) != key(&rows[start]) {
            out.push(&rows[start..i]);
            start = i;
        }
    }
    out
}

/// Central differences, one-sided at the ends (what the generator promises).
fn diff(v: &[f64]) -> Vec<f64> {
    let n = v.len();
    if n < 2 {
        return vec![0.0; n];
    }
    (0..n)
        .map(|k| {
            if k == 0 {
                (v[1] - v[0]) / FRAME_DT
            } else if k == n - 1 {
                (v[n - 1] - v[n - 2]) / FRAME_DT
            } else {
                (v[k + 1] - v[k - 1]) / (2.0 * FRAME_DT)
            }
        })
        .collect()
}

fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    (a + std::f64::consts::PI).rem_euclid(t) - std::f64::consts::PI
}

/// State (0 red, 1 green, 3 yellow) of `Traffic light n` at data frame `f`.
fn light_state(rec: &Recording, n: usize, f: i64) -> u8 {
    let lights = rec.lights.as_ref().expect("light file");
    let col = lights
        .columns
        .iter()
        .position(|c| c.number as usize == n && c.kind == LightKind::Generic)
        .expect("light column");
    let raw = 3 * f;
    let i = lights.changes.partition_point(|c| c.raw_frame <= raw);
    assert!(i > 0, "no light state at frame {f}");
    lights.changes[i - 1].states[col] as u8
}

fn meta_by_name(rec: &Recording) -> BTreeMap<&str, &kigan_common::sind::VehMeta> {
    rec.veh_meta
        .iter()
        .map(|m| (m.track_id.as_str(), m))
        .collect()
}

fn front(r: &VehRow) -> DVec2 {
    DVec2::new(r.x, r.y) + DVec2::new(r.yaw_rad.cos(), r.yaw_rad.sin()) * (0.5 * r.length)
}

/// (approach, frame) of the stop-line crossings of a track: the first frame at which
/// the vehicle's front is past the line, moving along the approach.
fn bar_crossings(x: &Intersection, t: &[VehRow]) -> Vec<(Approach, i64)> {
    let mut out = Vec::new();
    for a in Approach::ALL {
        let bar = x.stop_bar(a);
        for w in t.windows(2) {
            let (p0, p1) = (front(&w[0]), front(&w[1]));
            let along = DVec2::new(w[1].yaw_rad.cos(), w[1].yaw_rad.sin()).dot(bar.dir) > 0.7;
            if along
                && bar.signed_distance(p0) < 0.0
                && bar.signed_distance(p1) >= 0.0
                && bar.covers(p1, 0.5)
            {
                out.push((a, i64::from(w[1].frame_id)));
            }
        }
    }
    out
}

#[test]
fn physics_lanes_limits_and_derivatives() {
    let (_dir, s, rec) = generate(&cfg(11, 10.0));
    assert_eq!(s.hard_stops, 0, "{s:?}");
    let x = Intersection::tianjin();

    // Derivatives, projections, timestamps and class limits, track by track.
    let mut checked = 0usize;
    for t in veh_tracks(&rec) {
        let xs: Vec<f64> = t.iter().map(|r| r.x).collect();
        let ys: Vec<f64> = t.iter().map(|r| r.y).collect();
        let (vx, vy) = (diff(&xs), diff(&ys));
        let vxs: Vec<f64> = t.iter().map(|r| r.vx).collect();
        let vys: Vec<f64> = t.iter().map(|r| r.vy).collect();
        let (ax, ay) = (diff(&vxs), diff(&vys));
        let lim = class_limits(t[0].agent_type);
        for (k, r) in t.iter().enumerate() {
            assert!(
                k == 0 || r.frame_id == t[k - 1].frame_id + 1,
                "frames not consecutive"
            );
            assert!((r.timestamp_ms - frame_timestamp_ms(i64::from(r.frame_id))).abs() < 1e-6);
            assert!(
                (r.vx - vx[k]).abs() < 1e-3 && (r.vy - vy[k]).abs() < 1e-3,
                "v at {r:?}"
            );
            assert!(
                (r.ax - ax[k]).abs() < 1e-3 && (r.ay - ay[k]).abs() < 1e-3,
                "a at {r:?}"
            );
            let (c, sn) = (r.yaw_rad.cos(), r.yaw_rad.sin());
            assert!((r.v_lon - (r.vx * c + r.vy * sn)).abs() < 1e-9);
            assert!((r.v_lat - (-r.vx * sn + r.vy * c)).abs() < 1e-9);
            assert!((r.a_lon - (r.ax * c + r.ay * sn)).abs() < 1e-9);
            assert!((r.a_lat - (-r.ax * sn + r.ay * c)).abs() < 1e-9);
            let speed = r.vx.hypot(r.vy);
            if speed > 0.05 {
                assert!(wrap(r.heading_rad - r.vy.atan2(r.vx)).abs() < 1e-9);
            }
            if speed > 1.0 {
                assert!(
                    wrap(r.heading_rad - r.yaw_rad).abs() < 0.15,
                    "heading vs yaw {r:?}"
                );
            }
            assert!(
                speed <= lim.v_max + 0.05,
                "{:?} too fast: {speed}",
                r.agent_type
            );
            assert!(
                r.a_lon <= lim.a_max + 0.3 && r.a_lon >= -(lim.b_max + 0.3),
                "{:?} a_lon {}",
                r.agent_type,
                r.a_lon
            );
            assert!(
                r.a_lat.abs() <= lim.a_lat_max + 0.3,
                "{:?} a_lat {}",
                r.agent_type,
                r.a_lat
            );
            checked += 1;
        }
    }
    assert_eq!(checked, s.vehicle_rows);

    let ped = class_limits(AgentClass::Pedestrian);
    for t in ped_tracks(&rec) {
        let xs: Vec<f64> = t.iter().map(|r| r.x).collect();
        let ys: Vec<f64> = t.iter().map(|r| r.y).collect();
        let (vx, vy) = (diff(&xs), diff(&ys));
        for (k, r) in t.iter().enumerate() {
            assert!((r.vx - vx[k]).abs() < 1e-3 && (r.vy - vy[k]).abs() < 1e-3);
            assert!(r.vx.hypot(r.vy) <= ped.v_max + 0.05);
            assert!(
                r.ax.hypot(r.ay) <= ped.a_max + ped.a_lat_max + 0.2,
                "pedestrian a {r:?}"
            );
        }
    }

    // No two vehicles of one lane overlap (bumper gaps from the lengths), on every arm.
    let mut by_frame: BTreeMap<u32, Vec<&VehRow>> = BTreeMap::new();
    for r in &rec.vehicles {
        by_frame.entry(r.frame_id).or_default().push(r);
    }
    let mut pairs = 0usize;
    let mut min_gap = f64::INFINITY;
    for (f, rows) in &by_frame {
        let mut lanes: BTreeMap<_, Vec<(f64, f64)>> = BTreeMap::new();
        for r in rows {
            let p = DVec2::new(r.x, r.y);
            if let Some(id) = x.lane_at(p) {
                let lane = x.lane(id).unwrap();
                let dir = (lane.centreline.1 - lane.centreline.0).normalize();
                lanes
                    .entry(id)
                    .or_default()
                    .push(((p - lane.centreline.0).dot(dir), r.length));
            }
        }
        for (id, mut v) in lanes {
            v.sort_by(|a, b| a.0.total_cmp(&b.0));
            for w in v.windows(2) {
                let gap = w[1].0 - w[0].0 - 0.5 * (w[0].1 + w[1].1);
                min_gap = min_gap.min(gap);
                pairs += 1;
                assert!(gap > 0.0, "frame {f}, lane {id:?}: bumper gap {gap}");
            }
        }
    }
    assert!(pairs > 5000, "too few same-lane pairs checked: {pairs}");
    eprintln!("same-lane pairs {pairs}, smallest bumper gap {min_gap:.3} m");
}

#[test]
fn red_crossings_are_labelled_violators_or_right_turns() {
    let (_dir, s, rec) = generate(&cfg(3, 20.0));
    let x = Intersection::tianjin();
    let meta = meta_by_name(&rec);
    let (mut on_red, mut on_yellow, mut crossings) = (0, 0, 0);
    for t in veh_tracks(&rec) {
        let m = meta[rec.track_name(t[0].track)];
        let cx = bar_crossings(&x, t);
        assert!(
            cx.len() <= 1,
            "track {} crosses {} stop lines",
            m.track_id,
            cx.len()
        );
        for (a, f) in cx {
            crossings += 1;
            match light_state(&rec, a.light(), f) {
                0 => {
                    on_red += 1;
                    assert!(
                        m.violation == Violation::RedLightRunning
                            || m.cross_type == CrossType::RightTurn,
                        "track {} crossed the {a:?} line on red at frame {f} unlabelled: {m:?}",
                        m.track_id
                    );
                }
                3 => on_yellow += 1,
                _ => {}
            }
            match m.violation {
                Violation::RedLightRunning => {
                    assert_eq!(light_state(&rec, a.light(), f), 0, "{m:?}")
                }
                Violation::YellowLightRunning => {
                    assert_eq!(light_state(&rec, a.light(), f), 3, "{m:?}")
                }
                Violation::None => {}
            }
        }
        if m.violation != Violation::None {
            assert!(
                matches!(m.cross_type, CrossType::StraightCross | CrossType::LeftTurn),
                "{m:?}"
            );
        }
    }
    assert!(
        crossings > 400 && on_red > 50 && on_yellow > 5,
        "{crossings} {on_red} {on_yellow}"
    );
    assert_eq!(
        rec.veh_meta
            .iter()
            .filter(|m| m.violation == Violation::RedLightRunning)
            .count(),
        s.red_runners
    );
}

fn shares(rec: &Recording) -> (f64, f64, usize) {
    let eligible = rec
        .veh_meta
        .iter()
        .filter(|m| matches!(m.cross_type, CrossType::StraightCross | CrossType::LeftTurn))
        .count();
    let red = rec
        .veh_meta
        .iter()
        .filter(|m| m.violation == Violation::RedLightRunning)
        .count();
    let yellow = rec
        .veh_meta
        .iter()
        .filter(|m| m.violation == Violation::YellowLightRunning)
        .count();
    (
        red as f64 / eligible as f64,
        yellow as f64 / eligible as f64,
        eligible,
    )
}

#[test]
fn labelled_violator_shares_match_the_configuration() {
    for (seed, red, yellow) in [
        (5, synth::TIANJIN_RED_SHARE, synth::TIANJIN_YELLOW_SHARE),
        (6, 0.10, 0.02),
        (7, 0.0, 0.0),
    ] {
        let c = SynthConfig {
            red_runner_share: red,
            yellow_runner_share: yellow,
            ..cfg(seed, 20.0)
        };
        let (_dir, s, rec) = generate(&c);
        let (r, y, eligible) = shares(&rec);
        eprintln!(
            "configured red {red:.3} yellow {yellow:.3} → labelled {r:.3} {y:.3} of {eligible}"
        );
        assert!(eligible > 300, "{eligible}");
        assert!((r - red).abs() < 0.02, "red share {r} vs {red}");
        assert!((y - yellow).abs() < 0.02, "yellow share {y} vs {yellow}");
        assert!((s.red_share() - r).abs() < 1e-12 && (s.yellow_share() - y).abs() < 1e-12);
    }
}

#[test]
fn without_right_on_red_right_turns_wait_for_green() {
    let c = SynthConfig {
        right_on_red: false,
        ..cfg(8, 10.0)
    };
    let (_dir, _s, rec) = generate(&c);
    let x = Intersection::tianjin();
    let meta = meta_by_name(&rec);
    let mut rights = 0;
    for t in veh_tracks(&rec) {
        let m = meta[rec.track_name(t[0].track)];
        if m.cross_type != CrossType::RightTurn {
            continue;
        }
        for (a, f) in bar_crossings(&x, t) {
            rights += 1;
            assert_ne!(
                light_state(&rec, a.light(), f),
                0,
                "right turn {} on red",
                m.track_id
            );
        }
    }
    assert!(rights > 30, "{rights}");
}

#[test]
fn pedestrians_step_onto_crosswalks_on_their_phase() {
    let (_dir, s, rec) = generate(&cfg(9, 20.0));
    assert!(s.pedestrian_tracks > 40, "{s:?}");
    let x = Intersection::tianjin();
    let mut entries = 0;
    for t in ped_tracks(&rec) {
        for cw in x.crosswalks() {
            let on_road = |r: &PedRow| {
                let (u, w) = cw.coords(DVec2::new(r.x, r.y));
                w.abs() < cw.half_width && u > 1.0 && u < cw.length() - 1.0
            };
            for w in t.windows(2) {
                if !on_road(&w[0]) && on_road(&w[1]) {
                    entries += 1;
                    let light = cw.walk_with().light();
                    assert_eq!(
                        light_state(&rec, light, i64::from(w[1].frame_id)),
                        1,
                        "pedestrian off phase"
                    );
                }
            }
        }
    }
    assert!(entries > 30, "{entries}");
}

#[test]
fn same_seed_same_bytes_other_seed_other_bytes() {
    let files = |d: &Path| {
        let mut v: Vec<(String, Vec<u8>)> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| {
                let p = e.unwrap().path();
                (
                    p.file_name().unwrap().to_string_lossy().into_owned(),
                    std::fs::read(&p).unwrap(),
                )
            })
            .collect();
        v.sort();
        v
    };
    let (a, b, c) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    synth::generate(&cfg(42, 3.0), a.path()).unwrap();
    synth::generate(&cfg(42, 3.0), b.path()).unwrap();
    synth::generate(&cfg(43, 3.0), c.path()).unwrap();
    let (fa, fb, fc) = (files(a.path()), files(b.path()), files(c.path()));
    assert_eq!(fa.len(), 6);
    assert!(fa == fb, "same seed, different files");
    let veh = |f: &[(String, Vec<u8>)]| {
        f.iter()
            .find(|(n, _)| n == "Veh_smoothed_tracks.csv")
            .unwrap()
            .1
            .clone()
    };
    assert_ne!(veh(&fa), veh(&fc), "different seeds, same vehicle tracks");
}

/// Constant-velocity forecast (12 frames observed, 12 predicted: last position plus
/// last velocity × t) on windows where a vehicle approaching its stop line brakes
/// (loses more than 1.5 m/s in the predicted 1.2 s) or starts from standstill, versus
/// windows of free driving on an arm (above 5 m/s, speed varying less than 1 m/s).
/// In the first two the light, not the past motion, decides what happens next.
#[test]
fn the_light_matters_for_a_constant_velocity_forecast() {
    let (_dir, _s, rec) = generate(&cfg(13, 20.0));
    let x = Intersection::tianjin();
    let (obs, pred) = (12usize, 12usize);
    let (mut stop, mut start, mut free) = (Vec::new(), Vec::new(), Vec::new());
    for t in veh_tracks(&rec) {
        let mut k = 0;
        while k + obs + pred <= t.len() {
            let w = &t[k..k + obs + pred];
            k += 6;
            let speed = |r: &VehRow| r.vx.hypot(r.vy);
            let last = &w[obs - 1];
            let ade = (1..=pred)
                .map(|j| {
                    let p = DVec2::new(last.x, last.y)
                        + DVec2::new(last.vx, last.vy) * (j as f64 * FRAME_DT);
                    p.distance(DVec2::new(w[obs - 1 + j].x, w[obs - 1 + j].y))
                })
                .sum::<f64>()
                / pred as f64;
            let lane = x.lane_at(DVec2::new(last.x, last.y));
            let future = &w[obs..];
            let (lo, hi) = future
                .iter()
                .map(speed)
                .fold((f64::INFINITY, 0.0f64), |(a, b), v| (a.min(v), b.max(v)));
            if lane.is_some_and(|l| l.inbound)
                && x.stop_bar(lane.unwrap().arm)
                    .signed_distance(DVec2::new(last.x, last.y))
                    > -25.0
            {
                if speed(last) - lo > 1.5 && speed(&w[w.len() - 1]) < speed(last) - 1.5 {
                    stop.push(ade);
                } else if speed(last) < 0.5 && hi > 2.0 {
                    start.push(ade);
                }
            }
            let (wlo, whi) = w
                .iter()
                .map(speed)
                .fold((f64::INFINITY, 0.0f64), |(a, b), v| (a.min(v), b.max(v)));
            if wlo > 5.0
                && whi - wlo < 1.0
                && w.iter().all(|r| x.lane_at(DVec2::new(r.x, r.y)).is_some())
            {
                free.push(ade);
            }
        }
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    eprintln!(
        "CV ADE: stopping at the light {:.3} m ({} windows), starting {:.3} m ({}), free flow {:.3} m ({})",
        mean(&stop),
        stop.len(),
        mean(&start),
        start.len(),
        mean(&free),
        free.len()
    );
    assert!(
        stop.len() > 30 && start.len() > 30 && free.len() > 100,
        "{} {} {}",
        stop.len(),
        start.len(),
        free.len()
    );
    assert!(mean(&stop) > 3.0 * mean(&free) && mean(&start) > 3.0 * mean(&free));
}

#[test]
fn generated_recordings_load_with_the_sind_reader_and_match_the_summary() {
    let (dir, s, rec) = generate(&cfg(21, 3.0));
    assert_eq!(s.files.len(), 6);
    assert!(dir.path().join("TrafficLight_synth.csv").is_file());
    assert_eq!(rec.vehicles.len(), s.vehicle_rows);
    assert_eq!(rec.pedestrians.len(), s.pedestrian_rows);
    assert_eq!(rec.veh_meta.len(), s.vehicle_tracks);
    assert_eq!(rec.ped_meta.len(), s.pedestrian_tracks);
    assert_eq!(rec.track_count(), s.vehicle_tracks + s.pedestrian_tracks);
    assert_eq!(rec.lights.as_ref().unwrap().changes.len(), s.light_rows);
    let meta = rec.meta.as_ref().unwrap();
    assert_eq!(
        meta.tps_num as usize,
        s.vehicle_tracks + s.pedestrian_tracks
    );
    assert!((meta.raw_frame_rate - 29.97).abs() < 1e-12);
    assert!((meta.duration_s - s.duration_s).abs() < 0.051);
    for (class, n) in &meta.class_counts {
        assert_eq!(
            *n as usize,
            s.tracks_per_class.get(class).copied().unwrap_or(0),
            "{class:?}"
        );
    }
    let count = |c: CrossType| rec.veh_meta.iter().filter(|m| m.cross_type == c).count();
    assert_eq!(count(CrossType::StraightCross), s.straight);
    assert_eq!(count(CrossType::LeftTurn), s.left);
    assert_eq!(count(CrossType::RightTurn), s.right);
    assert_eq!(count(CrossType::Others), s.others);
    // Metadata frames agree with the rows; ids are 1.. (vehicles) and P1.. (pedestrians).
    let mut rows: BTreeMap<&str, (u32, u32, u32)> = BTreeMap::new();
    for r in &rec.vehicles {
        let e = rows
            .entry(rec.track_name(r.track))
            .or_insert((u32::MAX, 0, 0));
        *e = (e.0.min(r.frame_id), e.1.max(r.frame_id), e.2 + 1);
    }
    for (i, m) in rec.veh_meta.iter().enumerate() {
        assert_eq!(m.track_id, (i + 1).to_string());
        assert_eq!(
            rows[m.track_id.as_str()],
            (m.initial_frame, m.final_frame, m.frame_nums)
        );
        assert_eq!(m.frame_nums, m.final_frame - m.initial_frame + 1);
    }
    for (i, m) in rec.ped_meta.iter().enumerate() {
        assert_eq!(m.track_id, format!("P{}", i + 1));
        assert_eq!(m.class, AgentClass::Pedestrian);
    }
    // The first light row is the one in force at frame 0 (negative raw frame here).
    let first = &rec.lights.as_ref().unwrap().changes[0];
    assert!(first.raw_frame <= 0);
}

#[test]
fn real_tianjin_lights_and_metadata_drive_the_generator() {
    let Some(root) = data_or_skip("real_tianjin_lights_and_metadata_drive_the_generator") else {
        return;
    };
    let d = root.join("sind").join("tianjin_8_2_1");
    let lights = d.join("TrafficLight_8_2_1.csv");
    let c = SynthConfig {
        lights: Some(lights.clone()),
        meta: Some(d.join("Veh_tracks_meta.csv")),
        ..cfg(17, 25.0)
    };
    let (_dir, s, rec) = generate(&c);
    // Every real change row up to the end of the real file is reproduced exactly.
    let real = kigan_common::sind::read_lights(&lights).unwrap();
    let ours = rec.lights.as_ref().unwrap();
    let real_changes: Vec<_> = real.changes.iter().take(real.changes.len() - 1).collect();
    for rc in &real_changes {
        let oc = ours
            .changes
            .iter()
            .find(|c| c.raw_frame == rc.raw_frame)
            .unwrap_or_else(|| panic!("missing raw {}", rc.raw_frame));
        assert_eq!(oc.states, rc.states);
    }
    // Beyond the file the cycle continues with the measured phase lengths (≈ 60 s).
    let last_real = real_changes.last().unwrap().raw_frame;
    // (Our last row closes the file at its end, like the real file's: not a change.)
    let changes = &ours.changes[..ours.changes.len() - 1];
    let after: Vec<i64> = changes
        .iter()
        .map(|c| c.raw_frame)
        .filter(|r| *r > last_real)
        .collect();
    assert!(after.len() >= 6 * 4, "{}", after.len());
    for w in after.windows(7).step_by(6) {
        let cycle = (w[6] - w[0]) as f64 / 29.97;
        assert!((cycle - 60.0).abs() < 0.2, "cycle {cycle}");
    }
    // The class mix follows the metadata file.
    let text = std::fs::read_to_string(d.join("Veh_tracks_meta.csv")).unwrap();
    let real_cars = text
        .lines()
        .skip(1)
        .filter(|l| l.split(',').nth(6) == Some("car"))
        .count() as f64;
    let real_total = text
        .lines()
        .skip(1)
        .filter(|l| !l.trim().is_empty())
        .count() as f64;
    let cars = s
        .tracks_per_class
        .get(&AgentClass::Car)
        .copied()
        .unwrap_or(0) as f64;
    assert!(
        (cars / s.vehicle_tracks as f64 - real_cars / real_total).abs() < 0.06,
        "car share {cars}/{}",
        s.vehicle_tracks
    );
}

#[test]
fn bad_inputs_are_reported_with_their_files() {
    let dir = tempfile::tempdir().unwrap();
    // Missing light file.
    let missing = dir.path().join("nope.csv");
    let c = SynthConfig {
        lights: Some(missing.clone()),
        ..cfg(1, 1.0)
    };
    let e = synth::generate(&c, &dir.path().join("out")).unwrap_err();
    assert!(matches!(e, SynthError::Lights { .. }), "{e}");
    assert!(e.to_string().contains("nope.csv"), "{e}");
    // A light file without the Tianjin heads.
    let few = dir.path().join("TrafficLight_few.csv");
    std::fs::write(
        &few,
        "RawFrameID,timestamp(ms),Traffic light 1\n0,0,1\n300,10010,3\n390,13013,0\n",
    )
    .unwrap();
    let e = synth::generate(
        &SynthConfig {
            lights: Some(few),
            ..cfg(1, 1.0)
        },
        &dir.path().join("out"),
    )
    .unwrap_err();
    assert!(
        matches!(e, SynthError::LightsLayout { .. })
            && e.to_string().contains("TrafficLight_few.csv"),
        "{e}"
    );
    // A metadata file with a bad cell.
    let meta = dir.path().join("Veh_tracks_meta.csv");
    std::fs::write(
        &meta,
        "trackId,initialFrame,finalFrame,Frame_nums,width,length,class,CrossType,Signal_Violation_Behavior\n1,0,9,10,1.8,wide,car,StraightCross,No violation of traffic lights\n",
    )
    .unwrap();
    let e = synth::generate(
        &SynthConfig {
            meta: Some(meta),
            ..cfg(1, 1.0)
        },
        &dir.path().join("out"),
    )
    .unwrap_err();
    assert!(
        matches!(e, SynthError::Meta { .. }) && e.to_string().contains("Veh_tracks_meta.csv"),
        "{e}"
    );
    // An output folder that is a file.
    let file = dir.path().join("a_file");
    std::fs::write(&file, "x").unwrap();
    let e = synth::generate(&cfg(1, 1.0), &file).unwrap_err();
    assert!(
        matches!(e, SynthError::Io { .. }) && e.to_string().contains("a_file"),
        "{e}"
    );
    // Out-of-range configuration.
    let e = synth::generate(
        &SynthConfig {
            density: f64::NAN,
            ..cfg(1, 1.0)
        },
        dir.path(),
    )
    .unwrap_err();
    assert!(
        matches!(
            e,
            SynthError::Config {
                field: "density",
                ..
            }
        ),
        "{e}"
    );
}
