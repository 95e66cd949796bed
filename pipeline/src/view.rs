//! The live view: what the metrics stage sees, drawn in a browser while the run goes on.
//!
//! An operator would rather look than read: `kigan run --view 127.0.0.1:8080` (or
//! `kigan metrics --view …`) serves a page with the intersection — its lanelet map
//! (`--map`) where there is one, else the extent of the tracks — each agent's recent
//! track, its K predicted futures, the signal phase and each model version's and each
//! agent class's minADE next to shadow constant velocity, updated a few times a second
//! over server-sent events. A fleet host serves one such page per intersection and an
//! [`OverviewServer`] of them all.
//!
//! Split as the stages are: [`ViewState`] is the pure part (fed the frames and
//! predictions metrics receives, it keeps the latest picture and renders it as JSON),
//! [`ViewServer`] the thin wrapper that serves it over HTTP (axum on a tokio runtime of
//! its own thread, so that the metrics loop never waits on a browser). The metrics loop
//! holds the state's lock only to copy a payload in.

use std::collections::{BTreeMap, VecDeque};
use std::net::SocketAddr;
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use axum::Router;
use axum::extract::State;
use axum::http::header;
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{Html, IntoResponse};
use axum::routing::get;
use futures_util::stream;
use kigan_data::AgentClass;
use kigan_data::lanelet::{LaneletMap, MapLine};
use kigan_data::signal::phase;
use kigan_wire::msg::{AgentRecord, Frame, Prediction};
use serde::Serialize;

/// Observed positions kept per agent for its trail.
pub const TRAIL: usize = 30;
/// How often the page is sent a new picture (when there is one).
pub const PUSH_EVERY: Duration = Duration::from_millis(250);

/// One agent as drawn.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AgentView {
    pub id: u32,
    /// The class's name (`car`, `pedestrian`, …).
    pub class: &'static str,
    /// Recent positions, oldest first; the last is where the agent is now.
    pub trail: VecDeque<[f32; 2]>,
    /// The latest forecast of this agent: K futures of `pred_len` positions.
    pub futures: Vec<Vec<[f32; 2]>>,
    /// The model version of that forecast (0 = constant velocity).
    pub version: Option<u64>,
    /// The frame the forecast is anchored at.
    pub anchor: Option<u32>,
}

/// The picture the page draws, as JSON.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Snapshot {
    /// Changes whenever a frame or a prediction came in.
    pub updates: u64,
    pub recording: u32,
    pub frame: u32,
    /// Phase code of KI-GAN Table 1 and its name.
    pub phase: u8,
    pub phase_name: &'static str,
    /// `[min x, min y, max x, max y]` of every position seen (metres).
    pub extent: [f32; 4],
    pub agents: Vec<AgentView>,
    /// Each model version's minADE beside shadow CV on its own agent-windows.
    pub versions: String,
    /// Each agent class's minADE (every version) beside shadow CV on the same ones.
    pub classes: String,
    pub frames: u64,
    pub predictions: u64,
}

/// The latest picture of a run, fed by the metrics stage.
#[derive(Debug, Clone, Default)]
pub struct ViewState {
    agents: BTreeMap<u32, AgentView>,
    updates: u64,
    recording: u32,
    frame: u32,
    phase: u8,
    extent: Option<[f32; 4]>,
    versions: String,
    classes: String,
    frames: u64,
    predictions: u64,
}

fn class_name(code: u8) -> &'static str {
    AgentClass::from_code(code).map_or("unknown", AgentClass::as_str)
}

impl ViewState {
    /// A data frame and its agents as [`Frame::validate`] returned them (the metrics
    /// stage passes what its scorer accepted): the agents in it are the ones drawn (the
    /// others left the scene), each trail grows by its position.
    pub fn frame(&mut self, f: &Frame, agents: &[AgentRecord]) {
        if f.header.recording != self.recording {
            self.agents.clear();
            self.recording = f.header.recording;
        }
        self.frame = f.header.frame;
        self.phase = f.phase;
        self.agents
            .retain(|id, _| agents.iter().any(|a| a.id == *id));
        for a in agents {
            let v = self.agents.entry(a.id).or_insert_with(|| AgentView {
                id: a.id,
                class: class_name(a.class),
                trail: VecDeque::with_capacity(TRAIL),
                futures: Vec::new(),
                version: None,
                anchor: None,
            });
            if v.trail.len() == TRAIL {
                v.trail.pop_front();
            }
            v.trail.push_back([a.x, a.y]);
            self.grow([a.x, a.y]);
        }
        self.frames += 1;
        self.updates += 1;
    }

    /// A prediction and its `(agents, K, pred_len)` as [`Prediction::validate`]
    /// returned them: each of its agents still in the scene gets these futures.
    pub fn prediction(&mut self, p: &Prediction, (n, k, pred_len): (usize, usize, usize)) {
        if p.header.recording != self.recording {
            return;
        }
        for a in 0..n {
            let Some(v) = self.agents.get_mut(&p.ids[a]) else {
                continue;
            };
            v.futures = (0..k)
                .map(|s| p.positions[s][a][..pred_len].to_vec())
                .collect();
            v.version = Some(p.model_version);
            v.anchor = Some(p.header.frame);
        }
        self.predictions += 1;
        self.updates += 1;
    }

    /// The per-version accuracy line (`Scorer::versions_line`).
    pub fn set_versions(&mut self, line: String) {
        if line != self.versions {
            self.versions = line;
            self.updates += 1;
        }
    }

    /// The per-class accuracy line (`Scorer::classes_line`).
    pub fn set_classes(&mut self, line: String) {
        if line != self.classes {
            self.classes = line;
            self.updates += 1;
        }
    }

    fn grow(&mut self, [x, y]: [f32; 2]) {
        let e = self.extent.get_or_insert([x, y, x, y]);
        *e = [e[0].min(x), e[1].min(y), e[2].max(x), e[3].max(y)];
    }

    /// The picture as it is now.
    pub fn snapshot(&self) -> Snapshot {
        Snapshot {
            updates: self.updates,
            recording: self.recording,
            frame: self.frame,
            phase: self.phase,
            phase_name: phase::name(self.phase),
            extent: self.extent.unwrap_or([0.0, 0.0, 1.0, 1.0]),
            agents: self.agents.values().cloned().collect(),
            versions: self.versions.clone(),
            classes: self.classes.clone(),
            frames: self.frames,
            predictions: self.predictions,
        }
    }

    /// Changes whenever the picture does.
    pub fn updates(&self) -> u64 {
        self.updates
    }
}

/// The view's state as the metrics loop and the server share it.
pub type SharedView = Arc<Mutex<ViewState>>;

/// Why the view could not be served.
#[derive(Debug, thiserror::Error)]
pub enum ViewError {
    #[error("--view {addr}: not an address to listen on (e.g. 127.0.0.1:8080)")]
    Address {
        addr: String,
        #[source]
        source: std::net::AddrParseError,
    },
    #[error("--view {addr}: cannot listen there")]
    Bind {
        addr: SocketAddr,
        #[source]
        source: std::io::Error,
    },
    #[error("--view: cannot start the web server's runtime")]
    Runtime(#[source] std::io::Error),
}

/// Serves a [`SharedView`] over HTTP on its own thread until the process ends:
/// `/` the page, `/state.json` one snapshot, `/events` a snapshot whenever it changed
/// (server-sent events, at most every [`PUSH_EVERY`]), `/map.json` the intersection's
/// lanelet map (no lines without one), `/view.js` the drawing code. The JSON and the
/// events may be read from any origin: an [`OverviewServer`]'s page on another port
/// draws them too.
#[derive(Debug)]
pub struct ViewServer {
    addr: SocketAddr,
    state: SharedView,
}

/// The map as the page draws it: its lines and their extent.
#[derive(Debug, Clone, Default, Serialize)]
struct MapJson {
    lines: Vec<MapLine>,
    extent: Option<[f32; 4]>,
}

/// Binds `addr` before returning (a bad address or a taken port is an error here, not
/// in the background), then serves `app` on a thread of its own.
fn serve(addr: &str, app: Router) -> Result<SocketAddr, ViewError> {
    let want: SocketAddr = addr.parse().map_err(|source| ViewError::Address {
        addr: addr.to_string(),
        source,
    })?;
    let listener = std::net::TcpListener::bind(want)
        .map_err(|source| ViewError::Bind { addr: want, source })?;
    let bound = listener
        .local_addr()
        .map_err(|source| ViewError::Bind { addr: want, source })?;
    listener
        .set_nonblocking(true)
        .map_err(|source| ViewError::Bind { addr: want, source })?;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_io()
        .enable_time()
        .build()
        .map_err(ViewError::Runtime)?;
    std::thread::Builder::new()
        .name("kigan-view".into())
        .spawn(move || {
            runtime.block_on(async move {
                match tokio::net::TcpListener::from_std(listener) {
                    Ok(l) => {
                        if let Err(e) = axum::serve(l, app).await {
                            tracing::warn!(error = %e, "the live view stopped");
                        }
                    }
                    Err(e) => tracing::warn!(error = %e, "the live view cannot listen"),
                }
            })
        })
        .map_err(ViewError::Runtime)?;
    Ok(bound)
}

/// Lets a page of another origin (the overview's port) read a response.
const ANY_ORIGIN: [(header::HeaderName, &str); 1] = [(header::ACCESS_CONTROL_ALLOW_ORIGIN, "*")];

impl ViewServer {
    /// Listens on `addr` (port 0: any free one) and serves the picture of one
    /// intersection, drawn over `map` when there is one.
    pub fn start(addr: &str, map: Option<LaneletMap>) -> Result<ViewServer, ViewError> {
        let map = map.unwrap_or_default();
        let map = Arc::new(MapJson {
            extent: map.extent(),
            lines: map.lines,
        });
        let state = SharedView::default();
        let app = Router::new()
            .route("/", get(|| async { Html(PAGE) }))
            .route("/view.js", get(script))
            .route("/state.json", get(state_json))
            .route("/events", get(events))
            .route(
                "/map.json",
                get(move || async move { (ANY_ORIGIN, axum::Json(map.as_ref().clone())) }),
            )
            .with_state(state.clone());
        let addr = serve(addr, app)?;
        Ok(ViewServer { addr, state })
    }

    /// Where it listens.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The state it serves, for the metrics loop to feed.
    pub fn state(&self) -> SharedView {
        self.state.clone()
    }
}

/// One intersection on the overview: its name (the service prefix) and the port of its
/// own [`ViewServer`] on the overview's host.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Tile {
    pub name: String,
    pub port: u16,
}

/// Serves the overview of several intersections, each served by its own
/// [`ViewServer`] on the same host: `/` a page with a live tile per intersection (its
/// picture, phase, agents and scores, linking to its own page), `/intersections.json`
/// the tiles, `/view.js` the drawing code. The browser reads each intersection's
/// events from its port directly; this server holds no state of theirs.
#[derive(Debug)]
pub struct OverviewServer {
    addr: SocketAddr,
}

impl OverviewServer {
    pub fn start(addr: &str, tiles: Vec<Tile>) -> Result<OverviewServer, ViewError> {
        let tiles = Arc::new(tiles);
        let app = Router::new()
            .route("/", get(|| async { Html(OVERVIEW) }))
            .route("/view.js", get(script))
            .route(
                "/intersections.json",
                get(move || async move { axum::Json(tiles.as_ref().clone()) }),
            );
        Ok(OverviewServer {
            addr: serve(addr, app)?,
        })
    }

    /// Where it listens.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }
}

fn snapshot_of(state: &SharedView) -> Snapshot {
    state
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .snapshot()
}

async fn script() -> impl IntoResponse {
    ([(header::CONTENT_TYPE, "text/javascript")], SCRIPT)
}

async fn state_json(State(state): State<SharedView>) -> impl IntoResponse {
    (ANY_ORIGIN, axum::Json(snapshot_of(&state)))
}

async fn events(State(state): State<SharedView>) -> impl IntoResponse {
    let s = stream::unfold((state, None::<u64>), |(state, last)| async move {
        loop {
            let snap = {
                let g = state.lock().unwrap_or_else(PoisonError::into_inner);
                (Some(g.updates()) != last).then(|| g.snapshot())
            };
            match snap {
                Some(s) => {
                    let data = serde_json::to_string(&s).unwrap_or_else(|_| "{}".into());
                    let next = Some(s.updates);
                    let event: Result<Event, std::convert::Infallible> =
                        Ok(Event::default().data(data));
                    return Some((event, (state, next)));
                }
                None => tokio::time::sleep(PUSH_EVERY).await,
            }
        }
    });
    (ANY_ORIGIN, Sse::new(s).keep_alive(KeepAlive::default()))
}

/// One intersection's page: a canvas and a status line, drawn from each server-sent
/// snapshot.
const PAGE: &str = include_str!("view.html");
/// The overview page: one live tile per intersection.
const OVERVIEW: &str = include_str!("overview.html");
/// What both pages draw with: the map, the tracks, the futures.
const SCRIPT: &str = include_str!("view.js");

#[cfg(test)]
mod tests {
    use super::*;
    use bytemuck::Zeroable;
    use kigan_wire::msg::Header;

    fn frame(recording: u32, n: u32, agents: &[(u32, f32, f32)]) -> Frame {
        let mut f = Frame::zeroed();
        f.header = Header::new(recording, u64::from(n), n, agents.len() as u32, 0.0);
        f.phase = 4;
        for (slot, &(id, x, y)) in agents.iter().enumerate() {
            f.agents[slot] = AgentRecord {
                id,
                class: AgentClass::Car.code(),
                x,
                y,
                ..AgentRecord::zeroed()
            };
        }
        f
    }

    /// Feeds `f` as the metrics stage does: what validation accepted.
    fn feed(v: &mut ViewState, f: &Frame) {
        v.frame(f, f.validate().expect("a valid frame"));
    }

    /// Trails follow the frames (bounded by [`TRAIL`]), agents that left are dropped,
    /// a prediction's futures land on its agents, and the extent spans what was seen.
    #[test]
    fn frames_and_predictions_make_the_picture() {
        let mut v = ViewState::default();
        for t in 0..(TRAIL as u32 + 5) {
            feed(
                &mut v,
                &frame(1, t, &[(7, t as f32, 0.0), (9, 0.0, -(t as f32))]),
            );
        }
        feed(&mut v, &frame(1, 100, &[(7, 40.0, 0.0)]));
        let s = v.snapshot();
        assert_eq!(s.agents.len(), 1, "agent 9 left");
        let a = &s.agents[0];
        assert_eq!((a.id, a.class, a.trail.len()), (7, "car", TRAIL));
        assert_eq!(a.trail.back(), Some(&[40.0, 0.0]));
        assert_eq!(s.extent, [0.0, -(TRAIL as f32 + 4.0), 40.0, 0.0]);
        assert_eq!((s.phase, s.phase_name), (4, "EW green"));

        let mut p = Prediction::zeroed();
        p.header = Header::new(1, 0, 100, 2, 0.0);
        p.ids[0] = 7;
        p.ids[1] = 9; // gone: ignored
        (p.k, p.pred_len, p.model_version) = (2, 3, 5);
        for s in 0..2 {
            for t in 0..3 {
                p.positions[s][0][t] = [41.0 + t as f32, s as f32];
            }
        }
        let before = v.updates();
        v.prediction(&p, p.validate().expect("a valid prediction"));
        assert!(v.updates() > before);
        let a = &v.snapshot().agents[0];
        assert_eq!(a.version, Some(5));
        assert_eq!(a.anchor, Some(100));
        assert_eq!(
            a.futures,
            vec![
                vec![[41.0, 0.0], [42.0, 0.0], [43.0, 0.0]],
                vec![[41.0, 1.0], [42.0, 1.0], [43.0, 1.0]]
            ]
        );

        // A new recording starts a new picture.
        feed(&mut v, &frame(2, 0, &[(1, 5.0, 5.0)]));
        let s = v.snapshot();
        assert_eq!((s.recording, s.agents.len(), s.agents[0].id), (2, 1, 1));
    }

    /// The server answers on the address it says, with the page and the state, and a
    /// bad address is an error naming the flag.
    #[test]
    fn serves_the_page_and_the_state() {
        let map = LaneletMap {
            lines: vec![MapLine {
                kind: "stop_line".into(),
                points: vec![[-1.0, 0.0], [3.0, 4.0]],
            }],
        };
        let server = ViewServer::start("127.0.0.1:0", Some(map)).expect("listens");
        feed(
            &mut server.state().lock().unwrap(),
            &frame(3, 12, &[(4, 1.0, 2.0)]),
        );
        let page = get(server.addr(), "/");
        assert!(page.starts_with("HTTP/1.1 200"), "{page}");
        assert!(page.contains("EventSource"), "the page listens for events");
        assert!(get(server.addr(), "/view.js").contains("function kiganDraw"));
        let state = get(server.addr(), "/state.json");
        assert!(
            state.contains("access-control-allow-origin: *"),
            "the overview's page may read it: {state}"
        );
        let v = json(&state);
        assert_eq!(v["frame"], 12);
        assert_eq!(v["agents"][0]["id"], 4);
        let map = json(&get(server.addr(), "/map.json"));
        assert_eq!(map["lines"][0]["kind"], "stop_line");
        assert_eq!(map["extent"], serde_json::json!([-1.0, 0.0, 3.0, 4.0]));
        let e = ViewServer::start("not an address", None).unwrap_err();
        assert!(e.to_string().contains("--view not an address"), "{e}");

        // Without a map: no lines, no extent (the page draws the tracks' extent).
        let bare = ViewServer::start("127.0.0.1:0", None).expect("listens");
        let map = json(&get(bare.addr(), "/map.json"));
        assert_eq!(map["lines"], serde_json::json!([]));
        assert!(map["extent"].is_null());
    }

    /// The overview lists its tiles and serves the page that draws them.
    #[test]
    fn the_overview_serves_its_tiles() {
        let tiles = vec![
            Tile {
                name: "city/a".into(),
                port: 8081,
            },
            Tile {
                name: "city/b".into(),
                port: 8082,
            },
        ];
        let o = OverviewServer::start("127.0.0.1:0", tiles).expect("listens");
        let page = get(o.addr(), "/");
        assert!(page.contains("/intersections.json") && page.contains("kiganDraw"));
        assert!(get(o.addr(), "/view.js").contains("text/javascript"));
        let v = json(&get(o.addr(), "/intersections.json"));
        assert_eq!(
            v,
            serde_json::json!([{"name": "city/a", "port": 8081}, {"name": "city/b", "port": 8082}])
        );
    }

    /// The whole response to `GET path`.
    fn get(addr: SocketAddr, path: &str) -> String {
        use std::io::{Read, Write};
        let mut s = std::net::TcpStream::connect(addr).expect("connects");
        write!(
            s,
            "GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
        )
        .unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).unwrap();
        assert!(out.starts_with("HTTP/1.1 200"), "{path}: {out}");
        out
    }

    /// The JSON body of a response.
    fn json(response: &str) -> serde_json::Value {
        let body = &response[response.find("\r\n\r\n").expect("a body") + 4..];
        serde_json::from_str(body).expect("JSON")
    }
}
