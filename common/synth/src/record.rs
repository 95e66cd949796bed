//! Writes what the simulation produced in SinD's file formats. A track is buffered
//! while its agent is in view and written when it ends; tracks are written in id order
//! (ids are given by first appearance) through a small reorder buffer, so memory stays
//! bounded for hour-long recordings. Velocities and accelerations are not taken from
//! the simulator state but derived from the written positions with central differences
//! (one-sided at the two ends of a track), so every file is self-consistent:
//! `vx = (x[k+1] − x[k−1]) / 2Δt`, `ax` the same operator applied to `vx`, and the
//! longitudinal/lateral components are projections on the yaw axis.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::fs::File;
use std::path::{Path, PathBuf};

use kigan_data::AgentClass;
use kigan_data::sind::{CrossType, LightState, Violation};

use super::SynthError;
use super::signal::{
    FRAME_DT, LIGHTS, RAW_FPS, RAW_PER_FRAME, SignalPlan, frame_timestamp_ms, raw_timestamp_ms,
};

/// Samples of one track: positions (and yaw for vehicles) at consecutive data frames.
#[derive(Debug, Clone, Default)]
pub(crate) struct TrackBuf {
    pub id: u64,
    pub first_frame: i64,
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    pub yaw: Vec<f64>,
}

impl TrackBuf {
    pub(crate) fn new(id: u64, first_frame: i64) -> TrackBuf {
        TrackBuf {
            id,
            first_frame,
            ..TrackBuf::default()
        }
    }

    pub(crate) fn last_frame(&self) -> i64 {
        self.first_frame + self.x.len() as i64 - 1
    }
}

/// What the vehicle metadata row says besides the frames.
#[derive(Debug, Clone, Copy)]
pub(crate) struct VehInfo {
    pub class: AgentClass,
    pub length: f64,
    pub width: f64,
    pub cross: CrossType,
    pub violation: Violation,
}

/// Central differences (one-sided at the ends); zero for a single sample.
pub(crate) fn derivative(v: &[f64], dt: f64) -> Vec<f64> {
    let n = v.len();
    if n < 2 {
        return vec![0.0; n];
    }
    let mut d = Vec::with_capacity(n);
    d.push((v[1] - v[0]) / dt);
    for k in 1..n - 1 {
        d.push((v[k + 1] - v[k - 1]) / (2.0 * dt));
    }
    d.push((v[n - 1] - v[n - 2]) / dt);
    d
}

/// Appends `x` in Rust's shortest round-trip form (never `-0`).
fn put_f64(buf: &mut String, x: f64) {
    let x = if x == 0.0 { 0.0 } else { x };
    // Writing to a String cannot fail.
    let _ = write!(buf, "{x}");
}

struct Out {
    path: PathBuf,
    w: csv::Writer<File>,
    field: String,
}

impl Out {
    fn create(path: PathBuf, header: &[&str]) -> Result<Out, SynthError> {
        let mut w = csv::Writer::from_path(&path).map_err(|source| SynthError::Csv {
            path: path.clone(),
            source,
        })?;
        w.write_record(header).map_err(|source| SynthError::Csv {
            path: path.clone(),
            source,
        })?;
        Ok(Out {
            path,
            w,
            field: String::new(),
        })
    }

    fn str(&mut self, s: &str) -> Result<(), SynthError> {
        self.w.write_field(s).map_err(|source| SynthError::Csv {
            path: self.path.clone(),
            source,
        })
    }

    fn f64(&mut self, x: f64) -> Result<(), SynthError> {
        self.field.clear();
        put_f64(&mut self.field, x);
        self.w
            .write_field(self.field.as_bytes())
            .map_err(|source| SynthError::Csv {
                path: self.path.clone(),
                source,
            })
    }

    fn int(&mut self, x: i64) -> Result<(), SynthError> {
        self.field.clear();
        let _ = write!(self.field, "{x}");
        self.w
            .write_field(self.field.as_bytes())
            .map_err(|source| SynthError::Csv {
                path: self.path.clone(),
                source,
            })
    }

    fn end(&mut self) -> Result<(), SynthError> {
        self.w
            .write_record(None::<&[u8]>)
            .map_err(|source| SynthError::Csv {
                path: self.path.clone(),
                source,
            })
    }

    fn finish(mut self) -> Result<PathBuf, SynthError> {
        self.w.flush().map_err(|source| SynthError::Io {
            path: self.path.clone(),
            source,
        })?;
        Ok(self.path)
    }
}

/// Counts of what was written.
#[derive(Debug, Clone, Default)]
pub(crate) struct Written {
    pub vehicle_tracks: usize,
    pub pedestrian_tracks: usize,
    pub vehicle_rows: usize,
    pub pedestrian_rows: usize,
    pub per_class: BTreeMap<AgentClass, usize>,
    pub cross: BTreeMap<&'static str, usize>,
    pub red: usize,
    pub yellow: usize,
}

/// The four track files, written as tracks end.
pub(crate) struct Recorder {
    veh: Out,
    veh_meta: Out,
    ped: Out,
    ped_meta: Out,
    pending_veh: BTreeMap<u64, (TrackBuf, VehInfo)>,
    pending_ped: BTreeMap<u64, TrackBuf>,
    next_veh: u64,
    next_ped: u64,
    pub written: Written,
}

pub(crate) const VEH_TRACKS: &str = "Veh_smoothed_tracks.csv";
pub(crate) const VEH_META: &str = "Veh_tracks_meta.csv";
pub(crate) const PED_TRACKS: &str = "Ped_smoothed_tracks.csv";
pub(crate) const PED_META: &str = "Ped_tracks_meta.csv";
pub(crate) const RECORDING_META: &str = "recording_metas.csv";

impl Recorder {
    pub(crate) fn create(dir: &Path) -> Result<Recorder, SynthError> {
        Ok(Recorder {
            veh: Out::create(
                dir.join(VEH_TRACKS),
                &[
                    "track_id",
                    "frame_id",
                    "timestamp_ms",
                    "agent_type",
                    "x",
                    "y",
                    "vx",
                    "vy",
                    "yaw_rad",
                    "heading_rad",
                    "length",
                    "width",
                    "ax",
                    "ay",
                    "v_lon",
                    "v_lat",
                    "a_lon",
                    "a_lat",
                ],
            )?,
            veh_meta: Out::create(
                dir.join(VEH_META),
                &[
                    "trackId",
                    "initialFrame",
                    "finalFrame",
                    "Frame_nums",
                    "width",
                    "length",
                    "class",
                    "CrossType",
                    "Signal_Violation_Behavior",
                ],
            )?,
            ped: Out::create(
                dir.join(PED_TRACKS),
                &[
                    "track_id",
                    "frame_id",
                    "timestamp_ms",
                    "agent_type",
                    "x",
                    "y",
                    "vx",
                    "vy",
                    "ax",
                    "ay",
                ],
            )?,
            ped_meta: Out::create(
                dir.join(PED_META),
                &[
                    "trackId",
                    "initialFrame",
                    "finalFrame",
                    "Frame_nums",
                    "class",
                ],
            )?,
            pending_veh: BTreeMap::new(),
            pending_ped: BTreeMap::new(),
            next_veh: 1,
            next_ped: 1,
            written: Written::default(),
        })
    }

    /// Queues a finished vehicle track; writes every track that is now next in id order.
    pub(crate) fn vehicle(&mut self, t: TrackBuf, info: VehInfo) -> Result<(), SynthError> {
        self.pending_veh.insert(t.id, (t, info));
        while let Some((t, info)) = self.pending_veh.remove(&self.next_veh) {
            self.next_veh += 1;
            self.write_vehicle(&t, &info)?;
        }
        Ok(())
    }

    /// Queues a finished pedestrian track.
    pub(crate) fn pedestrian(&mut self, t: TrackBuf) -> Result<(), SynthError> {
        self.pending_ped.insert(t.id, t);
        while let Some(t) = self.pending_ped.remove(&self.next_ped) {
            self.next_ped += 1;
            self.write_pedestrian(&t)?;
        }
        Ok(())
    }

    fn write_vehicle(&mut self, t: &TrackBuf, info: &VehInfo) -> Result<(), SynthError> {
        let n = t.x.len();
        if n == 0 {
            return Ok(());
        }
        let vx = derivative(&t.x, FRAME_DT);
        let vy = derivative(&t.y, FRAME_DT);
        let ax = derivative(&vx, FRAME_DT);
        let ay = derivative(&vy, FRAME_DT);
        let id = t.id as i64;
        let class = info.class.as_str();
        for k in 0..n {
            let frame = t.first_frame + k as i64;
            let yaw = t.yaw[k];
            let (c, s) = (yaw.cos(), yaw.sin());
            let speed = vx[k].hypot(vy[k]);
            let heading = if speed > 0.05 {
                vy[k].atan2(vx[k])
            } else {
                yaw
            };
            let o = &mut self.veh;
            o.int(id)?;
            o.int(frame)?;
            o.f64(frame_timestamp_ms(frame))?;
            o.str(class)?;
            o.f64(t.x[k])?;
            o.f64(t.y[k])?;
            o.f64(vx[k])?;
            o.f64(vy[k])?;
            o.f64(yaw)?;
            o.f64(heading)?;
            o.f64(info.length)?;
            o.f64(info.width)?;
            o.f64(ax[k])?;
            o.f64(ay[k])?;
            o.f64(vx[k] * c + vy[k] * s)?;
            o.f64(-vx[k] * s + vy[k] * c)?;
            o.f64(ax[k] * c + ay[k] * s)?;
            o.f64(-ax[k] * s + ay[k] * c)?;
            o.end()?;
        }
        let m = &mut self.veh_meta;
        m.int(id)?;
        m.int(t.first_frame)?;
        m.int(t.last_frame())?;
        m.int(n as i64)?;
        m.f64(info.width)?;
        m.f64(info.length)?;
        m.str(class)?;
        m.str(info.cross.as_str())?;
        m.str(info.violation.as_str())?;
        m.end()?;
        let w = &mut self.written;
        w.vehicle_tracks += 1;
        w.vehicle_rows += n;
        *w.per_class.entry(info.class).or_default() += 1;
        *w.cross.entry(info.cross.as_str()).or_default() += 1;
        match info.violation {
            Violation::RedLightRunning => w.red += 1,
            Violation::YellowLightRunning => w.yellow += 1,
            Violation::None => {}
        }
        Ok(())
    }

    fn write_pedestrian(&mut self, t: &TrackBuf) -> Result<(), SynthError> {
        let n = t.x.len();
        if n == 0 {
            return Ok(());
        }
        let vx = derivative(&t.x, FRAME_DT);
        let vy = derivative(&t.y, FRAME_DT);
        let ax = derivative(&vx, FRAME_DT);
        let ay = derivative(&vy, FRAME_DT);
        let name = format!("P{}", t.id);
        for k in 0..n {
            let frame = t.first_frame + k as i64;
            let o = &mut self.ped;
            o.str(&name)?;
            o.int(frame)?;
            o.f64(frame_timestamp_ms(frame))?;
            o.str(AgentClass::Pedestrian.as_str())?;
            o.f64(t.x[k])?;
            o.f64(t.y[k])?;
            o.f64(vx[k])?;
            o.f64(vy[k])?;
            o.f64(ax[k])?;
            o.f64(ay[k])?;
            o.end()?;
        }
        let m = &mut self.ped_meta;
        m.str(&name)?;
        m.int(t.first_frame)?;
        m.int(t.last_frame())?;
        m.int(n as i64)?;
        m.str(AgentClass::Pedestrian.as_str())?;
        m.end()?;
        let w = &mut self.written;
        w.pedestrian_tracks += 1;
        w.pedestrian_rows += n;
        *w.per_class.entry(AgentClass::Pedestrian).or_default() += 1;
        Ok(())
    }

    /// Writes whatever is still queued (in id order) and closes the files.
    pub(crate) fn finish(mut self) -> Result<(Vec<PathBuf>, Written), SynthError> {
        let veh: Vec<(TrackBuf, VehInfo)> = std::mem::take(&mut self.pending_veh)
            .into_values()
            .collect();
        for (t, info) in &veh {
            self.write_vehicle(t, info)?;
        }
        let ped: Vec<TrackBuf> = std::mem::take(&mut self.pending_ped)
            .into_values()
            .collect();
        for t in &ped {
            self.write_pedestrian(t)?;
        }
        let files = vec![
            self.veh.finish()?,
            self.veh_meta.finish()?,
            self.ped.finish()?,
            self.ped_meta.finish()?,
        ];
        Ok((files, self.written))
    }
}

/// Writes `TrafficLight_<name>.csv` like the real file: the change in force at frame 0
/// (its raw frame may be negative), every change up to the last data frame, and a
/// closing row at raw frame 3·last + 1 repeating the final state.
pub(crate) fn write_lights(
    path: &Path,
    plan: &SignalPlan,
    last_frame: i64,
) -> Result<usize, SynthError> {
    let mut header = vec!["RawFrameID".to_string(), "timestamp(ms)".to_string()];
    for l in 1..=LIGHTS {
        header.push(format!("Traffic light {l}"));
    }
    let header: Vec<&str> = header.iter().map(String::as_str).collect();
    let mut o = Out::create(path.to_path_buf(), &header)?;
    let last_raw = last_frame * RAW_PER_FRAME;
    let start = plan.index_at(0);
    let mut rows = 0;
    let mut row =
        |o: &mut Out, raw: i64, states: &[LightState; LIGHTS]| -> Result<(), SynthError> {
            o.int(raw)?;
            o.f64(raw_timestamp_ms(raw))?;
            for s in states {
                o.int(*s as i64)?;
            }
            rows += 1;
            o.end()
        };
    let mut last_states = None;
    for c in plan
        .changes()
        .iter()
        .skip(start)
        .take_while(|c| c.raw_frame <= last_raw)
    {
        row(&mut o, c.raw_frame, &c.states)?;
        last_states = Some(c.states);
    }
    if let Some(s) = last_states {
        row(&mut o, last_raw + 1, &s)?;
    }
    o.finish()?;
    Ok(rows)
}

/// The descriptive columns of `recording_metas.csv`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordingInfo {
    pub id: String,
    pub city: String,
    pub weekday: String,
    pub time_period: String,
    pub weather: String,
}

impl Default for RecordingInfo {
    /// The real Tianjin recording's values (the layout and plan are Tianjin's).
    fn default() -> RecordingInfo {
        RecordingInfo {
            id: "1".into(),
            city: "Tianjin".into(),
            weekday: "Monday".into(),
            time_period: "9:00-10:00".into(),
            weather: "sunny".into(),
        }
    }
}

/// Writes `recording_metas.csv` with the real file's columns.
pub(crate) fn write_recording_meta(
    path: &Path,
    info: &RecordingInfo,
    last_frame: i64,
    w: &Written,
) -> Result<(), SynthError> {
    let cols = [
        "car",
        "truck",
        "bus",
        "bicycle",
        "motorcycle",
        "tricycle",
        "pedestrian",
    ];
    let mut header = vec![
        "RecordingID",
        "City",
        "Record weekday",
        "Record time period",
        "Weather",
        "Raw frame rate",
        "Record duration",
        "Tps_num",
    ];
    header.extend(cols);
    let mut o = Out::create(path.to_path_buf(), &header)?;
    o.str(&info.id)?;
    o.str(&info.city)?;
    o.str(&info.weekday)?;
    o.str(&info.time_period)?;
    o.str(&info.weather)?;
    o.f64(RAW_FPS)?;
    o.str(&format!("{:.1}s", last_frame as f64 * FRAME_DT))?;
    o.int((w.vehicle_tracks + w.pedestrian_tracks) as i64)?;
    for c in cols {
        let class: AgentClass = c.parse().unwrap_or(AgentClass::Car);
        o.int(w.per_class.get(&class).copied().unwrap_or(0) as i64)?;
    }
    o.end()?;
    o.finish()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn central_differences_with_one_sided_ends() {
        let x = [0.0, 1.0, 4.0, 9.0];
        let d = derivative(&x, 0.5);
        assert_eq!(d, vec![2.0, 4.0, 8.0, 10.0]);
        assert_eq!(derivative(&[3.0], 0.1), vec![0.0]);
    }

    #[test]
    fn numbers_are_written_in_full_precision() {
        let mut s = String::new();
        put_f64(&mut s, -0.0);
        s.push(' ');
        put_f64(&mut s, 0.1 + 0.2);
        s.push(' ');
        put_f64(&mut s, frame_timestamp_ms(413));
        assert_eq!(s, "0 0.30000000000000004 41341.341341341344");
    }
}
