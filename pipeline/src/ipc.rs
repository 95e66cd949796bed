//! The iceoryx2 plumbing every pipeline stage shares: service names under a per-run
//! prefix, the quality of service of each channel, typed [`Outlet`]s (publisher + wake-up
//! notifier) and [`Inlet`]s (subscriber + wake-up listener + drop counting), the
//! ready/done handshakes, the per-stage [`StageReport`] and dead-node cleanup.
//!
//! It exists so that the four stage processes agree on names and settings by
//! construction (an iceoryx2 service opened with different settings fails), and so that
//! the rules below live in one place:
//!
//! * **Names.** `<prefix>/frames`, `<prefix>/windows`, `<prefix>/predictions` and
//!   `<prefix>/stats` are publish-subscribe services; each has an event service of the
//!   same name that its publisher notifies after sending (the subscribers' wake-up), and
//!   an event service `<name>/done` on which its subscribers announce that they have
//!   consumed the stream. `<prefix>/ready` carries "subscribed" notices to the launcher.
//!   The prefix defaults to `$KIGAN_PREFIX`, else `kigan/<pid>`.
//! * **QoS.** No data service overflows (`enable_safe_overflow(false)`): a full subscriber
//!   buffer is the publisher's problem, settled per sample by a backpressure handler.
//!   [`Delivery::Lossy`] (the default) discards the sample for that subscriber, so a slow
//!   stage never stalls replay; [`Delivery::Lossless`] retries until delivered, so
//!   backpressure propagates up to replay. End-of-stream markers are always retried. A
//!   stop request (SIGINT/SIGTERM) aborts a retrying send.
//! * **Drops.** Every payload carries a per-publisher `seq`; an [`Inlet`] counts the gaps
//!   of each publisher apart (iceoryx2 names the publisher of every sample), so a second
//!   publisher on a service — a restarted upstream, a tool injecting payloads — is
//!   neither a loss nor hides one. What a publisher had sent before an inlet first heard
//!   from it (a restarted consumer joining mid-stream) is counted apart, as
//!   `joined_after`, not as a drop.
//! * **End of stream.** Frames and windows have an `end_of_stream` field. A
//!   [`Prediction`] marks it with `parts == 0 && agent_count == 0` (a real prediction
//!   has at least one part) — see [`Sequenced::is_eos`]. An end-of-stream payload is a
//!   marker only and carries no data.
//! * **Resending.** A lossless run with restarts (`kigan run --lossless --restart
//!   on-failure`) adds `<prefix>/acks`, metrics → assemble: cumulative acknowledgements
//!   of the windows answered ([`Ack`]). Assemble keeps a copy of every window not yet
//!   acknowledged and, when a new infer process announces itself on `<prefix>/ready`,
//!   sends those again with their own sequence numbers ([`Outlet::resend`]);
//!   metrics scores each window once ([`Prediction::window_seq`]). Acknowledgements are
//!   the one channel that overflows ([`ChannelSpec::overflow`]): a later one supersedes
//!   an earlier one, so a full buffer gives up its oldest and the newest always arrives.
//! * **Shutdown.** A consumer that has seen the end of stream drops its subscriber and
//!   notifies `<name>/done`; the producer waits ([`Outlet::finish`]) until no subscriber
//!   is left before it exits, so it never tears down a segment that is still being read.

pub mod stop;

use std::cell::{Cell, RefCell};
use std::collections::HashMap;
use std::fmt::Debug;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use bytemuck::{Pod, Zeroable};
use iceoryx2::identifiers::UniquePublisherId;
use iceoryx2::node::NodeView;
use iceoryx2::port::BackpressureAction;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::sample_mut::SampleMut;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use kigan_wire::msg::{Ack, Frame, Prediction, Window};

/// The iceoryx2 service flavour of the pipeline (inter-process, shared memory).
pub type Ipc = ipc::Service;

/// Environment variable that sets the default service prefix.
pub const PREFIX_ENV: &str = "KIGAN_PREFIX";

/// The iceoryx2 node name of a tunnel process (`kigan-link`): its subscribers stand for
/// another domain's consumers ([`Outlet::tunnel_subscribers`]).
pub const TUNNEL_NODE: &str = "kigan-link";

/// Most windows the inference stage may hold (borrow) at once, and the most
/// predictions it may loan at once: the upper bound of `--max-batch`.
pub const MAX_BATCH: usize = 32;

/// Version of the [`StageReport`] layout.
pub const REPORT_VERSION: u32 = 8;

const EVENT_DATA: EventId = EventId::new(0);
const EVENT_DONE: EventId = EventId::new(1);
const EVENT_DONE_DROPPED: EventId = EventId::new(2);
/// Producer → consumers on the wake-up service: "I am here, attach to me".
const EVENT_HELLO: EventId = EventId::new(3);
/// Consumer → producer on the done service: "attached".
const EVENT_ATTACHED: EventId = EventId::new(4);

/// The default prefix: `$KIGAN_PREFIX`, else `kigan/<pid>`.
pub fn default_prefix() -> String {
    match std::env::var(PREFIX_ENV) {
        Ok(p) if !p.is_empty() => p,
        _ => format!("kigan/{}", std::process::id()),
    }
}

/// Delivery guarantee of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Delivery {
    /// A full subscriber buffer drops the sample for that subscriber (counted).
    Lossy,
    /// A full subscriber buffer blocks the publisher until there is room.
    Lossless,
}

impl Delivery {
    /// From the `--lossless` flag.
    pub fn from_flag(lossless: bool) -> Delivery {
        if lossless {
            Delivery::Lossless
        } else {
            Delivery::Lossy
        }
    }
}

/// How a stage ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ending {
    /// It processed its whole input up to the end of stream.
    Complete,
    /// A stop was requested (the signal number).
    Stopped(i32),
}

impl Ending {
    /// The process exit code for this ending: 0, or 128 + the signal.
    pub fn exit_code(self) -> u8 {
        match self {
            Ending::Complete => 0,
            Ending::Stopped(s) => (128 + s).clamp(1, 255) as u8,
        }
    }
}

/// How long [`Outlet::connect`] waits for consumers behind a tunnel once the local ones
/// have answered: a tunnel may bridge a service nobody consumes on the far side.
pub const TUNNEL_GRACE: Duration = Duration::from_secs(2);

/// How long a producer waits after its end of stream for its subscribers to finish.
pub const LINGER: Duration = Duration::from_secs(120);

/// How long a producer waits for its subscribers to attach before its first sample.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(10);

/// The pipeline stages, as named in logs, reports and the ready handshake.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
#[repr(u32)]
pub enum Stage {
    Replay = 0,
    Assemble = 1,
    Infer = 2,
    Metrics = 3,
    /// An edge box's stand-in for a remote infer stage (`crate::guard`); not part of a
    /// one-host run, so not in [`Stage::ALL`].
    Guard = 4,
}

impl Stage {
    /// All stages, upstream first.
    pub const ALL: [Stage; 4] = [Stage::Replay, Stage::Assemble, Stage::Infer, Stage::Metrics];

    /// The subcommand / log name.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Replay => "replay",
            Stage::Assemble => "assemble",
            Stage::Infer => "infer",
            Stage::Metrics => "metrics",
            Stage::Guard => "guard",
        }
    }

    /// Inverse of `as u32`.
    pub fn from_code(code: u32) -> Option<Stage> {
        match code {
            4 => Some(Stage::Guard),
            c => Stage::ALL.get(c as usize).copied(),
        }
    }
}

impl std::fmt::Display for Stage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Settings of one publish-subscribe channel. Every process opens a channel with the
/// same spec, so `open_or_create` never meets incompatible settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChannelSpec {
    /// Last path element of the service name.
    pub name: &'static str,
    /// Subscriber queue depth (the bounded buffer).
    pub buffer: usize,
    /// Samples a subscriber may hold at once.
    pub borrowed: usize,
    /// Samples the publisher may loan at once.
    pub loaned: usize,
    pub max_publishers: usize,
    pub max_subscribers: usize,
    /// A full subscriber buffer drops its oldest sample for the new one (iceoryx2's
    /// safe overflow): only for payloads a later one supersedes.
    pub overflow: bool,
}

/// `<prefix>/frames`: replay → assemble, metrics. 10 KB payloads.
pub const FRAMES: ChannelSpec = ChannelSpec {
    name: "frames",
    buffer: 64,
    borrowed: 2,
    loaned: 2,
    max_publishers: 2,
    max_subscribers: 4,
    overflow: false,
};

/// `<prefix>/windows`: assemble → infer. 78 KB payloads; infer borrows a whole batch.
pub const WINDOWS: ChannelSpec = ChannelSpec {
    name: "windows",
    buffer: 32,
    borrowed: MAX_BATCH,
    loaned: 2,
    max_publishers: 2,
    max_subscribers: 4,
    overflow: false,
};

/// `<prefix>/predictions`: infer → metrics. 739 KB payloads; infer loans a whole batch.
pub const PREDICTIONS: ChannelSpec = ChannelSpec {
    name: "predictions",
    buffer: 16,
    borrowed: 2,
    loaned: MAX_BATCH,
    max_publishers: 2,
    max_subscribers: 3,
    overflow: false,
};

/// `<prefix>/forecasts`: a remote infer stage → the edge box's guard (`crate::guard`),
/// which passes them on as the run's predictions. The predictions' settings.
pub const FORECASTS: ChannelSpec = ChannelSpec {
    name: "forecasts",
    ..PREDICTIONS
};

/// `<prefix>/stats`: every stage's [`StageReport`] → metrics.
pub const STATS: ChannelSpec = ChannelSpec {
    name: "stats",
    buffer: 16,
    borrowed: 2,
    loaned: 2,
    max_publishers: 8,
    max_subscribers: 4,
    overflow: false,
};

/// `<prefix>/acks`: metrics → assemble, only under resending delivery (see the module
/// documentation). 24-byte payloads. Cumulative, so the one channel that overflows: the
/// newest acknowledgement always gets in, and metrics never waits on assemble.
pub const ACKS: ChannelSpec = ChannelSpec {
    name: "acks",
    buffer: 16,
    borrowed: 2,
    loaned: 2,
    max_publishers: 2,
    max_subscribers: 2,
    overflow: true,
};

/// The data channels of a run, by name: what a tunnel between two domains may carry
/// (`kigan-link --channels`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Channel {
    Frames,
    Windows,
    Predictions,
    Stats,
    Acks,
    Forecasts,
}

impl Channel {
    /// Every channel, in pipeline order.
    pub const ALL: [Channel; 6] = [
        Channel::Frames,
        Channel::Windows,
        Channel::Forecasts,
        Channel::Predictions,
        Channel::Stats,
        Channel::Acks,
    ];

    /// The channel's settings.
    pub fn spec(self) -> &'static ChannelSpec {
        match self {
            Channel::Frames => &FRAMES,
            Channel::Windows => &WINDOWS,
            Channel::Predictions => &PREDICTIONS,
            Channel::Stats => &STATS,
            Channel::Acks => &ACKS,
            Channel::Forecasts => &FORECASTS,
        }
    }

    /// The channel named `name` (`frames`, `windows`, …).
    pub fn from_name(name: &str) -> Option<Channel> {
        Channel::ALL.into_iter().find(|c| c.spec().name == name)
    }
}

/// A run's services opened (created where missing) with the pipeline's settings and
/// held open, without ports: the publish-subscribe service of each channel, its wake-up
/// event service and its done service, and the run's `ready` event service. A tunnel process holds them so that it exports
/// the services as the stages create them; a service the tunnel mirrored from a peer
/// would carry iceoryx2's default settings, which the stages then could not open.
pub struct HeldServices {
    names: Vec<String>,
    _pubsub: Vec<Box<dyn std::any::Any>>,
    _events: Vec<EventFactory<Ipc>>,
}

impl Debug for HeldServices {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HeldServices")
            .field("names", &self.names)
            .finish()
    }
}

impl HeldServices {
    /// Opens the services of `channels` under `names`.
    pub fn open(
        node: &Node<Ipc>,
        names: &Names,
        channels: &[Channel],
    ) -> Result<HeldServices, IpcError> {
        let mut held = HeldServices {
            names: Vec::new(),
            _pubsub: Vec::new(),
            _events: Vec::new(),
        };
        for &c in channels {
            let spec = c.spec();
            let name = names.channel(spec);
            let service: Box<dyn std::any::Any> = match c {
                Channel::Frames => Box::new(pubsub_service::<Frame>(node, &name, spec)?),
                Channel::Windows => Box::new(pubsub_service::<Window>(node, &name, spec)?),
                Channel::Predictions | Channel::Forecasts => {
                    Box::new(pubsub_service::<Prediction>(node, &name, spec)?)
                }
                Channel::Stats => Box::new(pubsub_service::<StageReport>(node, &name, spec)?),
                Channel::Acks => Box::new(pubsub_service::<Ack>(node, &name, spec)?),
            };
            held._pubsub.push(service);
            held._events.push(event_service(node, &name)?);
            let done = names.done(spec);
            held._events.push(event_service(node, &done)?);
            held.names.push(name);
            held.names.push(done);
        }
        // The stages' ready announcements, so that a launcher in one domain hears the
        // stages of another.
        let ready = names.ready();
        held._events.push(event_service(node, &ready)?);
        held.names.push(ready);
        Ok(held)
    }

    /// The names of the services held (a channel and its event service share one).
    pub fn names(&self) -> &[String] {
        &self.names
    }
}

/// Service names of one run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Names {
    prefix: String,
}

impl Names {
    /// Names under `prefix` (no trailing slash).
    pub fn new(prefix: &str) -> Names {
        Names {
            prefix: prefix.trim_end_matches('/').to_string(),
        }
    }

    /// The prefix.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// `<prefix>/<channel>` (the pub/sub service and its wake-up event service).
    pub fn channel(&self, spec: &ChannelSpec) -> String {
        format!("{}/{}", self.prefix, spec.name)
    }

    /// `<prefix>/<channel>/done`.
    pub fn done(&self, spec: &ChannelSpec) -> String {
        format!("{}/{}/done", self.prefix, spec.name)
    }

    /// `<prefix>/ready`.
    pub fn ready(&self) -> String {
        format!("{}/ready", self.prefix)
    }
}

/// The iceoryx2 error behind an [`IpcError`], kept as its source.
pub type Cause = Box<dyn std::error::Error + Send + Sync + 'static>;

/// Why an iceoryx2 operation failed. Every message names the iceoryx2 service; the
/// iceoryx2 error is the source.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    #[error("ipc: invalid service name {service:?}: {source}")]
    Name { service: String, source: Cause },
    #[error("ipc: cannot create the iceoryx2 node {node:?}: {source}")]
    Node { node: String, source: Cause },
    #[error("ipc: cannot open or create service {service} ({pattern}): {source}")]
    Service {
        service: String,
        pattern: &'static str,
        source: Cause,
    },
    #[error("ipc: cannot create the {port} port on service {service}: {source}")]
    Port {
        service: String,
        port: &'static str,
        source: Cause,
    },
    #[error("ipc: cannot loan a sample on service {service}: {source}")]
    Loan { service: String, source: Cause },
    #[error("ipc: cannot send on service {service}: {source}")]
    Send { service: String, source: Cause },
    #[error("ipc: cannot connect to the subscribers of service {service}: {source}")]
    Connect { service: String, source: Cause },
    #[error("ipc: cannot receive on service {service}: {source}")]
    Receive { service: String, source: Cause },
    #[error("ipc: cannot attach to the publisher of service {service}: {source}")]
    Attach { service: String, source: Cause },
    #[error("ipc: event on service {service} failed: {source}")]
    Event { service: String, source: Cause },
    #[error("ipc: waitset failed: {0}")]
    WaitSet(#[source] Cause),
    #[error("ipc: {0}")]
    Stop(#[from] stop::StopError),
    #[error("ipc: stopped by signal {0} while sending on service {1}")]
    Stopped(i32, String),
    #[error("ipc: cannot list iceoryx2 nodes or services: {0}")]
    List(#[source] Cause),
    #[error("ipc: {0}")]
    Domain(#[from] kigan_wire::iox::DomainError),
}

fn service_name(s: &str) -> Result<ServiceName, IpcError> {
    ServiceName::new(s).map_err(|e| IpcError::Name {
        service: s.to_string(),
        source: e.into(),
    })
}

pub use kigan_wire::iox::{iceoryx2_config, quiet_iceoryx2};

/// Creates this process's iceoryx2 node (named `kigan-<stage>`), removing the stale
/// resources of dead nodes first. iceoryx2 is told not to handle signals: [`stop`] does.
pub fn node(name: &str) -> Result<Node<Ipc>, IpcError> {
    let config = iceoryx2_config()?;
    let node_name = NodeName::new(name).map_err(|e| IpcError::Node {
        node: name.to_string(),
        source: e.into(),
    })?;
    let node = NodeBuilder::new()
        .name(&node_name)
        .config(config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|e| IpcError::Node {
            node: name.to_string(),
            source: e.into(),
        })?;
    let c = node.try_cleanup_dead_nodes();
    if c.cleanups > 0 || c.failed_cleanups > 0 {
        tracing::info!(
            node = name,
            removed = c.cleanups,
            failed = c.failed_cleanups,
            "removed stale resources of dead iceoryx2 nodes"
        );
    }
    Ok(node)
}

/// A waitset that leaves signals to [`stop`].
pub fn waitset() -> Result<WaitSet<Ipc>, IpcError> {
    WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|e| IpcError::WaitSet(e.into()))
}

/// What one wait on a waitset ended with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wake {
    /// Something was handled (or the wait timed out, or a harmless signal woke it).
    Ran,
    /// A stop was requested.
    Stop(i32),
}

/// Waits once (at most `timeout`, `None` = no limit) and runs `f` for each attachment
/// that fired. Returns [`Wake::Stop`] as soon as a stop was requested.
pub fn wait_once<F: FnMut(WaitSetAttachmentId<Ipc>) -> CallbackProgression>(
    ws: &WaitSet<Ipc>,
    timeout: Option<Duration>,
    f: F,
) -> Result<Wake, IpcError> {
    if let Some(s) = stop::requested() {
        return Ok(Wake::Stop(s));
    }
    let r = match timeout {
        Some(t) => ws.wait_and_process_once_with_timeout(f, t),
        None => ws.wait_and_process_once(f),
    };
    match r {
        // `Interrupt`: some signal interrupted the wait; a stop is visible below.
        Ok(_) => {}
        Err(e) => return Err(IpcError::WaitSet(e.into())),
    }
    Ok(match stop::requested() {
        Some(s) => Wake::Stop(s),
        None => Wake::Ran,
    })
}

fn event_service(node: &Node<Ipc>, name: &str) -> Result<EventFactory<Ipc>, IpcError> {
    node.service_builder(&service_name(name)?)
        .event()
        .max_notifiers(16)
        .max_listeners(16)
        .event_id_max_value(15)
        .notifier_dropped_event(EVENT_DONE_DROPPED)
        .open_or_create()
        .map_err(|e| IpcError::Service {
            service: name.to_string(),
            pattern: "event",
            source: e.into(),
        })
}

fn pubsub_service<T: Debug + ZeroCopySend + 'static>(
    node: &Node<Ipc>,
    name: &str,
    spec: &ChannelSpec,
) -> Result<PubSubFactory<Ipc, T, ()>, IpcError> {
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<T>()
        .enable_safe_overflow(spec.overflow)
        .history_size(0)
        .subscriber_max_buffer_size(spec.buffer)
        .subscriber_max_borrowed_samples(spec.borrowed)
        .max_publishers(spec.max_publishers)
        .max_subscribers(spec.max_subscribers)
        .open_or_create()
        .map_err(|e| IpcError::Service {
            service: name.to_string(),
            pattern: "publish-subscribe",
            source: e.into(),
        })
}

/// A payload with a per-publisher sequence number and an end-of-stream marker.
pub trait Sequenced: Pod + Debug + ZeroCopySend + 'static {
    fn seq(&self) -> u64;
    fn set_seq(&mut self, seq: u64);
    fn is_eos(&self) -> bool;
}

/// Frames and windows carry an explicit end-of-stream flag.
macro_rules! sequenced_with_eos_flag {
    ($($ty:ty),*) => {$(
        impl Sequenced for $ty {
            fn seq(&self) -> u64 {
                self.header.seq
            }
            fn set_seq(&mut self, seq: u64) {
                self.header.seq = seq;
            }
            fn is_eos(&self) -> bool {
                self.end_of_stream != 0
            }
        }
    )*};
}
sequenced_with_eos_flag!(Frame, Window);

impl Sequenced for Prediction {
    fn seq(&self) -> u64 {
        self.header.seq
    }
    fn set_seq(&mut self, seq: u64) {
        self.header.seq = seq;
    }
    /// A prediction end-of-stream marker has no parts and no agents.
    fn is_eos(&self) -> bool {
        self.parts == 0 && self.header.agent_count == 0
    }
}

impl Sequenced for Ack {
    fn seq(&self) -> u64 {
        self.seq
    }
    fn set_seq(&mut self, seq: u64) {
        self.seq = seq;
    }
    fn is_eos(&self) -> bool {
        self.end_of_stream != 0
    }
}

/// Marks `p` as the prediction end-of-stream marker.
pub fn mark_prediction_eos(p: &mut Prediction) {
    p.parts = 0;
    p.part = 0;
    p.header.agent_count = 0;
}

/// Sends the prediction end-of-stream marker on `predictions`: the recording and
/// sequence number of the windows' end of stream (`eos`; zeros when the stage stopped
/// before it), the serving model's `version`. After a stop (`stopped`) a marker that
/// cannot be delivered is only logged; `stage` names the sender in that log.
pub fn send_prediction_eos(
    predictions: &mut Outlet<Prediction>,
    eos: Option<(u32, u64)>,
    version: u64,
    stopped: bool,
    stage: &str,
) -> Result<(), IpcError> {
    let mut p = predictions.loan()?;
    {
        let p = p.payload_mut();
        p.header.layout_version = kigan_wire::msg::LAYOUT_VERSION;
        p.header.recording = eos.map_or(0, |(r, _)| r);
        p.window_seq = eos.map_or(0, |(_, s)| s);
        p.model_version = version;
        mark_prediction_eos(p);
        p.stamps.infer_end_ns = kigan_wire::msg::now_ns();
    }
    match predictions.send(p) {
        Ok(_) => Ok(()),
        Err(e) if stopped => {
            tracing::debug!(error = %e, "{stage}: end of stream not delivered after stop");
            Ok(())
        }
        Err(e) => Err(e),
    }
}

/// Marks `p` as an answer without a forecast: a window infer passed over (rejected,
/// or in a batch the forecaster failed on), answered under resending delivery so that
/// metrics can acknowledge it. One part, no agents (an end of stream has no parts).
pub fn mark_prediction_passed_over(p: &mut Prediction) {
    p.parts = p.parts.max(1);
    p.header.agent_count = 0;
}

/// Whether `p` answers a window without a forecast ([`mark_prediction_passed_over`]).
pub fn is_passed_over(p: &Prediction) -> bool {
    p.parts != 0 && p.header.agent_count == 0
}

/// Counters and timing of one stage, published on `<prefix>/stats` before the stage
/// forwards its end of stream (and read by metrics into the final report).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Pod, Zeroable, ZeroCopySend)]
#[type_name("kigan::StageReport")]
pub struct StageReport {
    pub layout_version: u32,
    /// [`Stage`] code.
    pub stage: u32,
    pub pid: u32,
    /// 1 when the stage saw its input's end of stream, 0 when it stopped early.
    pub complete: u32,
    /// Payloads received (data only; replay: frames read from the recording).
    pub received: u64,
    /// Payloads missing from the input (sequence gaps).
    pub dropped: u64,
    /// Payloads received but rejected (bad layout, capacity, order, values): the sum of
    /// `rejected_by`.
    pub rejected: u64,
    /// Payloads published (data only).
    pub published: u64,
    /// Times the backpressure handler discarded a sample for a full subscriber (an upper
    /// bound of what the subscribers then miss; they count the exact gaps).
    pub discarded: u64,
    /// Assemble: scene windows (a split scene counts once). Infer: batches.
    pub groups: u64,
    /// Assemble / infer: agent-windows.
    pub agents: u64,
    /// Assemble: scenes split for capacity. Infer: largest batch.
    pub extra: u64,
    pub started_ns: u64,
    pub ended_ns: u64,
    /// Infer: checkpoints taken into service while running / rejected.
    pub reloads: u64,
    pub reload_failures: u64,
    /// Infer: windows received but not forecast because a newer window of the same
    /// recording was waiting (live delivery only; see `InferConfig::serve_stale`).
    pub superseded: u64,
    /// Infer: checkpoints found but not promoted (a worse validation score than the
    /// serving one's; see `infer::reload::Promote`).
    pub reload_skipped: u64,
    /// Payloads the upstream publishers had sent before this process received its first
    /// one from each (the sum of those first sequence numbers): 0 for a stage that was
    /// there from the start; for a stage the launcher restarted, what its predecessors
    /// took or what was lost in between (see `Inlet::joined_after`).
    pub joined_after: u64,
    /// Assemble, under resending delivery: windows sent again to a restarted infer
    /// process (up to the stage report, which assemble publishes before its end of
    /// stream).
    pub resent: u64,
    /// The rejected payloads by what was wrong with them.
    pub rejected_by: Rejections,
}

/// Rejected payloads by what was wrong with them (see [`crate::reject`]).
#[repr(C)]
#[derive(
    Debug,
    Clone,
    Copy,
    Default,
    PartialEq,
    Eq,
    Pod,
    Zeroable,
    ZeroCopySend,
    serde::Serialize,
    serde::Deserialize,
)]
#[type_name("kigan::Rejections")]
pub struct Rejections {
    /// A payload layout version other than this build's.
    pub layout_version: u64,
    /// A count (agents, observed or predicted steps, samples) beyond the capacity.
    pub over_capacity: u64,
    /// A NaN or infinite number.
    pub non_finite: u64,
    /// A phase code outside KI-GAN's table (0..6).
    pub phase_code: u64,
    /// An agent class code outside the class table (0..7).
    pub class_code: u64,
    /// Infer: a window whose observation length the forecaster does not take (or
    /// shorter than 2 steps).
    pub observation_length: u64,
    /// Assemble: a frame not after the previous one of its recording.
    pub out_of_order: u64,
    /// Assemble: a frame listing one agent twice.
    pub duplicate_agent: u64,
    /// Infer: windows of a batch the forecaster failed on (after every check passed).
    pub forecast_failed: u64,
    /// Infer, under resending delivery: windows from a publisher other than the first
    /// one it heard from (assemble).
    #[serde(default)]
    pub foreign_publisher: u64,
}

impl Rejections {
    /// The counter of `reason`.
    pub fn counter(&mut self, reason: crate::reject::Reason) -> &mut u64 {
        use crate::reject::Reason as R;
        match reason {
            R::LayoutVersion => &mut self.layout_version,
            R::OverCapacity => &mut self.over_capacity,
            R::NonFinite => &mut self.non_finite,
            R::PhaseCode => &mut self.phase_code,
            R::ClassCode => &mut self.class_code,
            R::ObservationLength => &mut self.observation_length,
            R::OutOfOrder => &mut self.out_of_order,
            R::DuplicateAgent => &mut self.duplicate_agent,
            R::ForecastFailed => &mut self.forecast_failed,
            R::ForeignPublisher => &mut self.foreign_publisher,
        }
    }

    /// All rejections.
    pub fn total(&self) -> u64 {
        self.layout_version
            + self.over_capacity
            + self.non_finite
            + self.phase_code
            + self.class_code
            + self.observation_length
            + self.out_of_order
            + self.duplicate_agent
            + self.forecast_failed
            + self.foreign_publisher
    }
}

impl StageReport {
    /// An empty report for `stage` of this process.
    pub fn new(stage: Stage) -> StageReport {
        StageReport {
            layout_version: REPORT_VERSION,
            stage: stage as u32,
            pid: std::process::id(),
            started_ns: kigan_wire::msg::now_ns(),
            ..Default::default()
        }
    }
}

impl Sequenced for StageReport {
    fn seq(&self) -> u64 {
        0
    }
    fn set_seq(&mut self, _seq: u64) {}
    fn is_eos(&self) -> bool {
        false
    }
}

/// The publishing end of a channel: a publisher, the wake-up notifier and the listener
/// on which subscribers announce they are done.
pub struct Outlet<T: Sequenced> {
    service: PubSubFactory<Ipc, T, ()>,
    publisher: Publisher<Ipc, T, ()>,
    wake: Notifier<Ipc>,
    done: Listener<Ipc>,
    _wake_service: EventFactory<Ipc>,
    _done_service: EventFactory<Ipc>,
    name: String,
    next_seq: Cell<u64>,
    critical: Arc<AtomicBool>,
    discarded: Arc<AtomicU64>,
    /// A copy of the end of stream once sent, repeated by [`Outlet::finish`] under lossy
    /// delivery.
    eos: RefCell<Option<Box<T>>>,
    lossless: bool,
    /// When [`Outlet::drop_stale_connections`] last looked.
    refreshed: Cell<Instant>,
    /// Whether [`Outlet::finish`] has seen a done notice: how a tunnel's consumers tell.
    done_seen: Cell<bool>,
}

impl<T: Sequenced> Debug for Outlet<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Outlet")
            .field("service", &self.name)
            .field("next_seq", &self.next_seq)
            .finish()
    }
}

impl<T: Sequenced> Outlet<T> {
    /// Opens (or creates) the channel and its event services, and a publisher with the
    /// backpressure policy of `delivery`.
    pub fn open(
        node: &Node<Ipc>,
        names: &Names,
        spec: &ChannelSpec,
        delivery: Delivery,
    ) -> Result<Outlet<T>, IpcError> {
        let name = names.channel(spec);
        let service = pubsub_service::<T>(node, &name, spec)?;
        let critical = Arc::new(AtomicBool::new(false));
        let discarded = Arc::new(AtomicU64::new(0));
        let (c, d) = (critical.clone(), discarded.clone());
        let lossless = delivery == Delivery::Lossless;
        let publisher = service
            .publisher_builder()
            .max_loaned_samples(spec.loaned)
            .backpressure_strategy(if lossless {
                BackpressureStrategy::RetryUntilDelivered
            } else {
                BackpressureStrategy::DiscardData
            })
            .set_backpressure_handler(move |info: &iceoryx2::port::BackpressureInfo| {
                if stop::requested().is_some() {
                    BackpressureAction::DiscardDataAndFail
                } else if lossless || c.load(Ordering::Relaxed) {
                    BackpressureAction::Retry
                } else {
                    if info.retries == 0 {
                        d.fetch_add(1, Ordering::Relaxed);
                    }
                    BackpressureAction::DiscardData
                }
            })
            .create()
            .map_err(|e| IpcError::Port {
                service: name.clone(),
                port: "publisher",
                source: e.into(),
            })?;
        let wake_service = event_service(node, &name)?;
        let wake = wake_service
            .notifier_builder()
            .default_event_id(EVENT_DATA)
            .create()
            .map_err(|e| IpcError::Port {
                service: name.clone(),
                port: "notifier",
                source: e.into(),
            })?;
        let done_name = names.done(spec);
        let done_service = event_service(node, &done_name)?;
        let done = done_service
            .listener_builder()
            .create()
            .map_err(|e| IpcError::Port {
                service: done_name.clone(),
                port: "listener",
                source: e.into(),
            })?;
        Ok(Outlet {
            service,
            publisher,
            wake,
            done,
            _wake_service: wake_service,
            _done_service: done_service,
            name,
            next_seq: Cell::new(0),
            critical,
            discarded,
            eos: RefCell::new(None),
            lossless,
            refreshed: Cell::new(Instant::now()),
            done_seen: Cell::new(false),
        })
    }

    /// Lets go, at most once a second, of the connections to subscribers that are gone
    /// (a dead node's, once a restarted process's dead-node cleanup has taken its ports
    /// off the service). A publisher does that only when it sends, so one that seldom
    /// sends (a stage's report goes out at its end) would keep a dead subscriber's
    /// connection segment in shared memory until then. Stage loops call it each turn.
    pub fn drop_stale_connections(&self) {
        if self.refreshed.get().elapsed() < Duration::from_secs(1) {
            return;
        }
        self.refreshed.set(Instant::now());
        if let Err(e) = self.publisher.update_connections() {
            tracing::debug!(service = %self.name, error = ?e, "cannot update connections");
        }
    }

    /// The service name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Subscribers currently registered on the service.
    pub fn subscribers(&self) -> usize {
        self.service.dynamic_config().number_of_subscribers()
    }

    /// The subscribers of [`Outlet::subscribers`] that a tunnel process holds (nodes
    /// named [`TUNNEL_NODE`]): each stands for the consumers of another domain, which
    /// say that they attached and that they are done through it.
    pub fn tunnel_subscribers(&self) -> usize {
        tunnel_ports(|each| {
            self.service.dynamic_config().list_subscribers(|d| {
                each(d.node_id);
                CallbackProgression::Continue
            })
        })
    }

    /// Samples discarded for full subscribers so far (lossy delivery).
    pub fn discarded(&self) -> u64 {
        self.discarded.load(Ordering::Relaxed)
    }

    /// Loans a sample, zeroed in place (no large value ever crosses the stack).
    pub fn loan(&mut self) -> Result<SampleMut<Ipc, T, ()>, IpcError> {
        self.loan_prefix_zeroed(size_of::<T>())
    }

    /// Loans a sample whose first `prefix` bytes are zeroed and whose rest keeps what
    /// the slot last carried: for a payload with a large array of which a header says
    /// how much is valid (a [`Prediction`] at 12 agents and K = 20 uses 23 KB of its
    /// 739 KB), so a producer that writes every valid entry pays for nothing else.
    /// Readers must read only what the header declares valid.
    pub fn loan_prefix_zeroed(&mut self, prefix: usize) -> Result<SampleMut<Ipc, T, ()>, IpcError> {
        let mut s = self.publisher.loan_uninit().map_err(|e| IpcError::Loan {
            service: self.name.clone(),
            source: e.into(),
        })?;
        let prefix = prefix.min(size_of::<T>());
        // SAFETY: `write_bytes` stays within the payload (`prefix <= size_of::<T>()`), and
        // all-zero bytes are valid for any `T: Pod`. The bytes beyond `prefix` (none when
        // `prefix` is the whole payload) lie in the service's shared-memory data segment,
        // which the kernel zero-fills when it is mapped and which is only ever written with
        // whole `T` values or their fields (`T: Pod`, no padding): they are initialised
        // memory, and every bit pattern is a valid `T`. So `assume_init` is sound.
        let s = unsafe {
            std::ptr::write_bytes(s.payload_mut().as_mut_ptr().cast::<u8>(), 0, prefix);
            s.assume_init()
        };
        Ok(s)
    }

    /// Sends a loaned sample without waking the subscribers (see [`Outlet::wake`]),
    /// stamped with the next sequence number: numbers are given out at sending, so a
    /// loan given back unsent (a batch the forecaster failed on) leaves no gap.
    /// Returns the number of subscribers it reached.
    pub fn send_quiet(&self, mut sample: SampleMut<Ipc, T, ()>) -> Result<usize, IpcError> {
        sample.payload_mut().set_seq(self.next_seq.get());
        self.next_seq.set(self.next_seq.get() + 1);
        let eos = sample.payload().is_eos();
        if eos {
            self.critical.store(true, Ordering::Relaxed);
            let mut copy: Box<T> = bytemuck::zeroed_box();
            bytemuck::bytes_of_mut(copy.as_mut())
                .copy_from_slice(bytemuck::bytes_of(sample.payload()));
            self.eos.replace(Some(copy));
        }
        let r = sample.send();
        if eos {
            self.critical.store(false, Ordering::Relaxed);
        }
        r.map_err(|e| match stop::requested() {
            Some(s) => IpcError::Stopped(s, self.name.clone()),
            None => IpcError::Send {
                service: self.name.clone(),
                source: e.into(),
            },
        })
    }

    /// The sequence number the next sample sent will carry.
    pub fn next_seq(&self) -> u64 {
        self.next_seq.get()
    }

    /// Sends a copy of `value` again, with the sequence number it carries (sent before),
    /// without giving out a new number, and wakes the subscribers: for a restarted
    /// consumer that joins mid-stream, which then sees one contiguous run of numbers, and
    /// for the end of stream repeated while lingering. Woken per sample, so a lossless
    /// burst longer than a subscriber's buffer cannot stall on a sleeping consumer.
    /// Returns the number of subscribers it reached.
    pub fn resend(&self, value: &T) -> Result<usize, IpcError> {
        let mut s = self.publisher.loan_uninit().map_err(|e| IpcError::Loan {
            service: self.name.clone(),
            source: e.into(),
        })?;
        // SAFETY: `T: Pod`; copying every byte of a valid `T` into the payload initialises
        // it completely, so `assume_init` is sound.
        let s = unsafe {
            std::ptr::copy_nonoverlapping(value, s.payload_mut().as_mut_ptr(), 1);
            s.assume_init()
        };
        let n = s.send().map_err(|e| match stop::requested() {
            Some(sig) => IpcError::Stopped(sig, self.name.clone()),
            None => IpcError::Send {
                service: self.name.clone(),
                source: e.into(),
            },
        })?;
        self.wake()?;
        Ok(n)
    }

    /// Wakes the subscribers.
    pub fn wake(&self) -> Result<(), IpcError> {
        self.wake.notify().map(|_| ()).map_err(|e| IpcError::Event {
            service: self.name.clone(),
            source: e.into(),
        })
    }

    /// Sends and wakes.
    pub fn send(&self, sample: SampleMut<Ipc, T, ()>) -> Result<usize, IpcError> {
        let n = self.send_quiet(sample)?;
        self.wake()?;
        Ok(n)
    }

    /// Copies a small payload into a loaned sample and sends it (for [`StageReport`]).
    pub fn send_value(&mut self, value: &T) -> Result<usize, IpcError> {
        let mut s = self.loan()?;
        *s.payload_mut() = *value;
        self.send(s)
    }

    /// Connection handshake, before the first sample: creates the connections to every
    /// subscriber present, says hello on the wake-up service and waits (at most
    /// `timeout`) until each has attached and acknowledged. Without it a burst sent
    /// before a subscriber has attached is lost even with lossless delivery (iceoryx2
    /// does not block on a connection whose receiver has not attached yet). Returns the
    /// number of subscribers that acknowledged. A tunnel's subscriber stands for the
    /// consumers of another domain, if there are any: their acknowledgements are waited
    /// for [`TUNNEL_GRACE`] at most once the local ones are in.
    pub fn connect(&self, timeout: Duration) -> Result<usize, IpcError> {
        self.publisher
            .update_connections()
            .map_err(|e| IpcError::Connect {
                service: self.name.clone(),
                source: e.into(),
            })?;
        let expected = self.subscribers();
        if expected == 0 {
            return Ok(0);
        }
        let local = expected.saturating_sub(self.tunnel_subscribers());
        let ws = waitset()?;
        // Without stop handlers (a library user that did not install them) only the
        // done notices and the timeout end the wait.
        let stop_waker = stop::waker().ok();
        let _g1 = ws
            .attach_notification(&self.done)
            .map_err(|e| IpcError::WaitSet(e.into()))?;
        let _g2 = match &stop_waker {
            Some(w) => Some(
                ws.attach_notification(w)
                    .map_err(|e| IpcError::WaitSet(e.into()))?,
            ),
            None => None,
        };
        self.wake
            .notify_with_custom_event_id(EVENT_HELLO)
            .map_err(|e| IpcError::Event {
                service: self.name.clone(),
                source: e.into(),
            })?;
        let start = Instant::now();
        let mut acked = 0u64;
        loop {
            self.done
                .try_wait(|a| {
                    if a.id == EVENT_ATTACHED {
                        acked += a.count.max(1);
                    }
                })
                .map_err(|e| IpcError::Event {
                    service: self.name.clone(),
                    source: e.into(),
                })?;
            if acked as usize >= expected {
                return Ok(acked as usize);
            }
            let elapsed = start.elapsed();
            if local < expected && acked as usize >= local && elapsed >= TUNNEL_GRACE {
                tracing::debug!(
                    service = %self.name,
                    acked,
                    "no (further) consumer answered through the tunnel"
                );
                return Ok(acked as usize);
            }
            if elapsed >= timeout {
                tracing::warn!(
                    service = %self.name,
                    expected,
                    acked,
                    "not every subscriber acknowledged the connection; the first samples may be lost"
                );
                return Ok(acked as usize);
            }
            let mut wait = timeout - elapsed;
            if local < expected && acked as usize >= local {
                wait = wait.min(TUNNEL_GRACE.saturating_sub(elapsed));
            }
            if let Wake::Stop(_) = wait_once(&ws, Some(wait), |_| CallbackProgression::Continue)? {
                return Ok(acked as usize);
            }
        }
    }

    /// After the end of stream: waits until every subscriber has let go of the service
    /// (they drop their subscriber after consuming the end of stream), at most
    /// `timeout`. Subscribers of dead processes are removed along the way (a one-second
    /// housekeeping tick runs iceoryx2's dead-node cleanup). Under lossy delivery each
    /// tick also sends the end of stream again (the same sequence number; a full buffer
    /// drops it) for a subscriber that came after it: a consumer the launcher restarted
    /// just then. A subscriber that has its end of stream already reads no further, and
    /// lossless runs restart nothing. A tunnel's subscriber (another domain's consumers,
    /// [`Outlet::tunnel_subscribers`]) stays while the tunnel runs: once it is all that
    /// is left, the wait ends when a consumer has said it is done and a second has
    /// passed. Returns how many were still there when it gave up (0 = clean).
    pub fn finish(&self, node: &Node<Ipc>, timeout: Duration) -> Result<usize, IpcError> {
        let ws = waitset()?;
        // Without stop handlers (a library user that did not install them) only the
        // done notices and the timeout end the wait.
        let stop_waker = stop::waker().ok();
        let _g1 = ws
            .attach_notification(&self.done)
            .map_err(|e| IpcError::WaitSet(e.into()))?;
        let _g2 = match &stop_waker {
            Some(w) => Some(
                ws.attach_notification(w)
                    .map_err(|e| IpcError::WaitSet(e.into()))?,
            ),
            None => None,
        };
        let tick = ws
            .attach_interval(Duration::from_secs(1))
            .map_err(|e| IpcError::WaitSet(e.into()))?;
        let start = Instant::now();
        loop {
            // Consume the notices before looking, so none is missed in between.
            // Only done notices count here: an attached notice now answers another
            // publisher's hello on the same service (the stats have several).
            let mut done = false;
            self.done
                .try_wait(|a| done |= a.id == EVENT_DONE)
                .map_err(|e| IpcError::Event {
                    service: self.name.clone(),
                    source: e.into(),
                })?;
            self.done_seen.set(self.done_seen.get() || done);
            let left = self.subscribers();
            if left == 0 {
                return Ok(0);
            }
            // A tunnel's subscriber stays as long as the tunnel runs. Once it is all that
            // is left, a consumer has said done (it read the end of stream, which crossed
            // behind every sample) and a housekeeping tick has passed (the tunnel relays
            // as soon as a send wakes it), nothing here is still to be read.
            let tunnels = self.tunnel_subscribers();
            if tunnels > 0
                && left == tunnels
                && self.done_seen.get()
                && start.elapsed() >= Duration::from_secs(1)
            {
                return Ok(0);
            }
            let elapsed = start.elapsed();
            if elapsed >= timeout {
                tracing::warn!(
                    service = %self.name,
                    subscribers = left,
                    tunnels,
                    done_seen = self.done_seen.get(),
                    "gave up waiting for subscribers to finish"
                );
                return Ok(left);
            }
            let mut ticked = false;
            let w = wait_once(&ws, Some(timeout - elapsed), |id| {
                if id.has_event_from(&tick) {
                    ticked = true;
                }
                CallbackProgression::Continue
            })?;
            if let Wake::Stop(_) = w {
                return Ok(self.subscribers());
            }
            if ticked {
                node.try_cleanup_dead_nodes();
                // Behind a tunnel, delivery is the tunnel's (it drops for a full buffer
                // on the far side), so the end of stream is sent again there too.
                if (!self.lossless || tunnels > 0) && self.subscribers() > 0 {
                    self.repeat_eos()?;
                }
            }
        }
    }

    /// Sends the copy of the end of stream again (same sequence number; a full
    /// subscriber buffer drops it under lossy delivery) and wakes the subscribers.
    fn repeat_eos(&self) -> Result<(), IpcError> {
        match self.eos.borrow().as_ref() {
            Some(eos) => self.resend(eos).map(|_| ()),
            None => Ok(()),
        }
    }
}

/// Counts sequence gaps of one input, per publisher (`P`: how publishers are told apart).
#[derive(Debug)]
struct SeqTracker<P = UniquePublisherId> {
    next: RefCell<HashMap<P, u64>>,
    /// Publishers in the order they were first seen, with the first sequence number
    /// seen of each.
    order: RefCell<Vec<(P, u64)>>,
    dropped: Cell<u64>,
    resets: Cell<u64>,
    joined_after: Cell<u64>,
}

impl<P> Default for SeqTracker<P> {
    fn default() -> Self {
        SeqTracker {
            next: RefCell::new(HashMap::new()),
            order: RefCell::new(Vec::new()),
            dropped: Cell::new(0),
            resets: Cell::new(0),
            joined_after: Cell::new(0),
        }
    }
}

impl<P: std::hash::Hash + Eq + Clone> SeqTracker<P> {
    /// Per publisher, in the order first seen: the sequence numbers it covered from the
    /// first one seen here to the last (received or counted as dropped).
    fn spans(&self) -> Vec<u64> {
        let next = self.next.borrow();
        self.order
            .borrow()
            .iter()
            .map(|(p, first)| next.get(p).map_or(0, |n| n.saturating_sub(*first)))
            .collect()
    }

    fn see(&self, publisher: P, seq: u64) {
        let mut next = self.next.borrow_mut();
        match next.get(&publisher) {
            Some(&n) if seq > n => self.dropped.set(self.dropped.get() + (seq - n)),
            Some(&n) if seq < n => {
                tracing::debug!(seq, expected = n, "sequence went backwards");
            }
            Some(_) => {}
            None => {
                // A publisher that came after the first (a restarted upstream, a second
                // producer); what it sent before we saw it is not a drop.
                if !next.is_empty() {
                    self.resets.set(self.resets.get() + 1);
                }
                if seq > 0 {
                    tracing::debug!(seq, "first sample of a publisher has seq > 0");
                }
                self.joined_after.set(self.joined_after.get() + seq);
                self.order.borrow_mut().push((publisher.clone(), seq));
            }
        }
        next.insert(publisher, seq + 1);
    }
}

/// How many of the ports `list` names (by calling its argument with each port's node)
/// a tunnel process holds.
fn tunnel_ports(list: impl FnOnce(&mut dyn FnMut(iceoryx2::identifiers::UniqueNodeId))) -> usize {
    let tunnels = tunnel_nodes();
    if tunnels.is_empty() {
        return 0;
    }
    let mut n = 0;
    list(&mut |id| {
        if tunnels.contains(&id) {
            n += 1;
        }
    });
    n
}

/// The ids of the live tunnel processes' nodes of this domain ([`TUNNEL_NODE`]); none
/// when the nodes cannot be listed.
fn tunnel_nodes() -> Vec<iceoryx2::identifiers::UniqueNodeId> {
    let Ok(config) = iceoryx2_config() else {
        return Vec::new();
    };
    let mut tunnels = Vec::new();
    let listed = Node::<Ipc>::list(config, |state| {
        if let NodeState::Alive(view) = &state
            && view
                .details()
                .as_ref()
                .is_some_and(|d| d.name().as_str() == TUNNEL_NODE)
        {
            tunnels.push(*view.id());
        }
        CallbackProgression::Continue
    });
    if listed.is_err() {
        return Vec::new();
    }
    tunnels
}

/// The subscribing end of a channel: a subscriber with a bounded buffer, the wake-up
/// listener, and the notifier that announces "done" to the producer.
pub struct Inlet<T: Sequenced> {
    // Field order matters: the subscriber is dropped before the done notifier, so the
    // producer's "done" wake-up (sent on drop) finds the subscriber count already lower.
    subscriber: RefCell<Option<Subscriber<Ipc, T, ()>>>,
    listener: Listener<Ipc>,
    done: Notifier<Ipc>,
    service: PubSubFactory<Ipc, T, ()>,
    _wake_service: EventFactory<Ipc>,
    _done_service: EventFactory<Ipc>,
    name: String,
    seq: SeqTracker,
}

impl<T: Sequenced> Debug for Inlet<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Inlet")
            .field("service", &self.name)
            .field("dropped", &self.seq.dropped.get())
            .finish()
    }
}

impl<T: Sequenced> Inlet<T> {
    /// Opens (or creates) the channel and subscribes with the channel's buffer depth.
    pub fn open(node: &Node<Ipc>, names: &Names, spec: &ChannelSpec) -> Result<Inlet<T>, IpcError> {
        let name = names.channel(spec);
        let service = pubsub_service::<T>(node, &name, spec)?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(spec.buffer)
            .create()
            .map_err(|e| IpcError::Port {
                service: name.clone(),
                port: "subscriber",
                source: e.into(),
            })?;
        let wake_service = event_service(node, &name)?;
        let listener = wake_service
            .listener_builder()
            .create()
            .map_err(|e| IpcError::Port {
                service: name.clone(),
                port: "listener",
                source: e.into(),
            })?;
        let done_name = names.done(spec);
        let done_service = event_service(node, &done_name)?;
        let done = done_service
            .notifier_builder()
            .default_event_id(EVENT_DONE)
            .create()
            .map_err(|e| IpcError::Port {
                service: done_name.clone(),
                port: "notifier",
                source: e.into(),
            })?;
        Ok(Inlet {
            subscriber: RefCell::new(Some(subscriber)),
            listener,
            done,
            service,
            _wake_service: wake_service,
            _done_service: done_service,
            name,
            seq: SeqTracker::default(),
        })
    }

    /// The service name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The wake-up listener, to attach to a waitset.
    pub fn listener(&self) -> &Listener<Ipc> {
        &self.listener
    }

    /// Consumes pending wake-ups (call before draining with [`Inlet::receive`]). A
    /// producer's hello is answered here: the subscriber attaches to the producer's
    /// connection and acknowledges on the done service.
    pub fn clear_wakeups(&self) -> Result<(), IpcError> {
        let mut hello = false;
        self.listener
            .try_wait(|a| hello |= a.id == EVENT_HELLO)
            .map_err(|e| IpcError::Event {
                service: self.name.clone(),
                source: e.into(),
            })?;
        if hello && let Some(sub) = self.subscriber.borrow().as_ref() {
            sub.update_connections().map_err(|e| IpcError::Attach {
                service: self.name.clone(),
                source: e.into(),
            })?;
            self.done
                .notify_with_custom_event_id(EVENT_ATTACHED)
                .map_err(|e| IpcError::Event {
                    service: self.name.clone(),
                    source: e.into(),
                })?;
        }
        Ok(())
    }

    /// The next sample, if any; counts sequence gaps.
    pub fn receive(&self) -> Result<Option<Sample<Ipc, T, ()>>, IpcError> {
        let guard = self.subscriber.borrow();
        let Some(sub) = guard.as_ref() else {
            return Ok(None);
        };
        let s = sub.receive().map_err(|e| IpcError::Receive {
            service: self.name.clone(),
            source: e.into(),
        })?;
        if let Some(s) = &s {
            self.seq.see(s.header().publisher_id(), s.payload().seq());
        }
        Ok(s)
    }

    /// Payloads missing so far (sequence gaps).
    pub fn dropped(&self) -> u64 {
        self.seq.dropped.get()
    }

    /// Publishers seen after the first (a restarted upstream, a second producer).
    pub fn resets(&self) -> u64 {
        self.seq.resets.get()
    }

    /// Payloads the publishers had sent before this inlet received its first one from
    /// each: the sum of every publisher's first sequence number seen here. 0 when this
    /// process was subscribed before its producers started (the launcher's start-up
    /// order); for a restarted stage, the payloads that went to its predecessor or were
    /// lost while no one was subscribed.
    pub fn joined_after(&self) -> u64 {
        self.seq.joined_after.get()
    }

    /// Per publisher, in the order they were first seen: how many payloads it sent from
    /// the first one seen here to the last (received or counted as dropped; an end of
    /// stream counts too).
    pub fn publisher_spans(&self) -> Vec<u64> {
        self.seq.spans()
    }

    /// The publishers of the channel that a tunnel process holds: each stands for
    /// producers in another domain, whose samples on different services may arrive in
    /// another order than they were sent in.
    pub fn tunnel_publishers(&self) -> usize {
        tunnel_ports(|each| {
            self.service.dynamic_config().list_publishers(|d| {
                each(d.node_id);
                CallbackProgression::Continue
            })
        })
    }

    /// Lets go of the channel (unsubscribes) and tells the producer.
    pub fn finish(&self) -> Result<(), IpcError> {
        self.subscriber.borrow_mut().take();
        self.done.notify().map(|_| ()).map_err(|e| IpcError::Event {
            service: self.name.clone(),
            source: e.into(),
        })
    }
}

/// Event id of a ready announcement of stage code `c` (4 + c).
const READY_BASE: usize = 4;
/// Event id of a presence announcement of stage code `c` (10 + c): ids 4..=8 are the
/// ready announcements, the ready service's ids go up to 15.
const PRESENT_BASE: usize = 10;

/// Announces on `<prefix>/ready` that `stage` has subscribed to its inputs.
pub fn announce_ready(node: &Node<Ipc>, names: &Names, stage: Stage) -> Result<(), IpcError> {
    ReadyNotifier::open(node, names)?.ready(stage)
}

/// A notifier on `<prefix>/ready`, kept open for repeated announcements.
///
/// Two kinds: *ready* (a stage has subscribed to its inputs; sent once by the stage
/// itself) and *present* (a stage of this run stands on this host; repeated by a host
/// launcher, `crate::host`, while the stage runs). A ready announcement is an edge in
/// time: a listener in another domain that came up after it never hears it. Presence is
/// repeated so that such a listener learns within one period that the stage is there.
pub struct ReadyNotifier {
    notifier: Notifier<Ipc>,
    _service: EventFactory<Ipc>,
    name: String,
}

impl Debug for ReadyNotifier {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ReadyNotifier")
            .field("service", &self.name)
            .finish()
    }
}

impl ReadyNotifier {
    /// Opens `<prefix>/ready` for announcing.
    pub fn open(node: &Node<Ipc>, names: &Names) -> Result<ReadyNotifier, IpcError> {
        let name = names.ready();
        let svc = event_service(node, &name)?;
        let notifier = svc
            .notifier_builder()
            .create()
            .map_err(|e| IpcError::Port {
                service: name.clone(),
                port: "notifier",
                source: e.into(),
            })?;
        Ok(ReadyNotifier {
            notifier,
            _service: svc,
            name,
        })
    }

    fn notify(&self, id: usize) -> Result<(), IpcError> {
        self.notifier
            .notify_with_custom_event_id(EventId::new(id))
            .map(|_| ())
            .map_err(|e| IpcError::Event {
                service: self.name.clone(),
                source: e.into(),
            })
    }

    /// `stage` has subscribed to its inputs.
    pub fn ready(&self, stage: Stage) -> Result<(), IpcError> {
        self.notify(stage as usize + READY_BASE)
    }

    /// `stage` stands on this host (repeat it while the stage runs).
    pub fn present(&self, stage: Stage) -> Result<(), IpcError> {
        self.notify(stage as usize + PRESENT_BASE)
    }
}

/// One announcement heard on `<prefix>/ready` ([`ReadyNotifier`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Heard {
    Ready(Stage),
    Present(Stage),
}

impl Heard {
    fn of(id: usize) -> Option<Heard> {
        let stage = |base: usize| Stage::from_code(u32::try_from(id.checked_sub(base)?).ok()?);
        if id < PRESENT_BASE {
            stage(READY_BASE).map(Heard::Ready)
        } else {
            stage(PRESENT_BASE).map(Heard::Present)
        }
    }

    /// The stage announced, either way.
    pub fn stage(self) -> Stage {
        match self {
            Heard::Ready(s) | Heard::Present(s) => s,
        }
    }
}

/// The launcher's end of `<prefix>/ready`.
pub struct ReadyListener {
    listener: Listener<Ipc>,
    _service: EventFactory<Ipc>,
    name: String,
}

impl Debug for ReadyListener {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ReadyListener")
            .field("service", &self.name)
            .finish()
    }
}

impl ReadyListener {
    /// Opens `<prefix>/ready` for listening.
    pub fn open(node: &Node<Ipc>, names: &Names) -> Result<ReadyListener, IpcError> {
        let name = names.ready();
        let svc = event_service(node, &name)?;
        let listener = svc
            .listener_builder()
            .create()
            .map_err(|e| IpcError::Port {
                service: name.clone(),
                port: "listener",
                source: e.into(),
            })?;
        Ok(ReadyListener {
            listener,
            _service: svc,
            name,
        })
    }

    /// The listener, to attach to a waitset.
    pub fn listener(&self) -> &Listener<Ipc> {
        &self.listener
    }

    /// Stages that announced themselves ready since the last call (presence
    /// announcements are consumed and left out).
    pub fn take(&self) -> Result<Vec<Stage>, IpcError> {
        Ok(self
            .take_heard()?
            .into_iter()
            .filter_map(|h| match h {
                Heard::Ready(s) => Some(s),
                Heard::Present(_) => None,
            })
            .collect())
    }

    /// Every announcement since the last call, ready and present.
    pub fn take_heard(&self) -> Result<Vec<Heard>, IpcError> {
        let mut out = Vec::new();
        self.listener
            .try_wait(|a| out.extend(Heard::of(a.id.as_value())))
            .map_err(|e| IpcError::Event {
                service: self.name.clone(),
                source: e.into(),
            })?;
        Ok(out)
    }
}

/// What [`cleanup`] did.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct CleanupReport {
    /// Dead nodes whose stale resources were removed.
    pub dead_nodes_removed: u64,
    /// Dead nodes that could not be removed (permissions, another cleaner).
    pub dead_nodes_failed: u64,
    /// Services under the prefix that still exist afterwards, as `name (pattern)`.
    pub services_left: Vec<String>,
}

/// Removes the stale shared memory of every dead iceoryx2 node and lists the services
/// under `prefix` that remain (a service disappears with its last node).
pub fn cleanup(prefix: &str) -> Result<CleanupReport, IpcError> {
    let mut report = CleanupReport::default();
    let config = iceoryx2_config()?;
    let mut dead = Vec::new();
    Node::<Ipc>::list(config, |state| {
        if let NodeState::Dead(view) = state {
            dead.push(view);
        }
        CallbackProgression::Continue
    })
    .map_err(|e| IpcError::List(e.into()))?;
    for view in dead {
        match view.blocking_remove_stale_resources(Duration::from_secs(2)) {
            Ok(()) => report.dead_nodes_removed += 1,
            Err(e) => {
                tracing::warn!(error = ?e, "cannot remove the stale resources of a dead node");
                report.dead_nodes_failed += 1;
            }
        }
    }
    report.services_left = services_under(prefix)?;
    Ok(report)
}

/// Services whose name starts with `<prefix>/`, as `name (pattern)`.
pub fn services_under(prefix: &str) -> Result<Vec<String>, IpcError> {
    let want = format!("{}/", prefix.trim_end_matches('/'));
    let mut out = Vec::new();
    <Ipc as Service>::list(iceoryx2_config()?, |details| {
        let name = details.static_details.name().to_string();
        if name.starts_with(&want) {
            out.push(format!(
                "{name} ({})",
                details.static_details.messaging_pattern()
            ));
        }
        CallbackProgression::Continue
    })
    .map_err(|e| IpcError::List(e.into()))?;
    out.sort();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ready_and_presence_announcements_are_told_apart() {
        // Ready: 4 + the stage's code; present: 10 + it; the rest of the ready
        // service's ids (a dropped notifier's 2, 9, 15) are nobody's.
        assert_eq!(Heard::of(4), Some(Heard::Ready(Stage::Replay)));
        assert_eq!(Heard::of(6), Some(Heard::Ready(Stage::Infer)));
        assert_eq!(Heard::of(8), Some(Heard::Ready(Stage::Guard)));
        assert_eq!(Heard::of(12), Some(Heard::Present(Stage::Infer)));
        assert_eq!(Heard::of(13), Some(Heard::Present(Stage::Metrics)));
        assert_eq!(Heard::of(14), Some(Heard::Present(Stage::Guard)));
        for id in [0, 1, 2, 3, 9, 15] {
            assert_eq!(Heard::of(id), None, "{id}");
        }
        for s in [
            Stage::Replay,
            Stage::Assemble,
            Stage::Infer,
            Stage::Metrics,
            Stage::Guard,
        ] {
            assert_eq!(
                Heard::of(s as usize + PRESENT_BASE).map(Heard::stage),
                Some(s)
            );
            assert!(s as usize + PRESENT_BASE <= 15, "within the service's ids");
        }
    }

    #[test]
    fn names_and_eos() {
        let n = Names::new("kigan/42/");
        assert_eq!(n.channel(&FRAMES), "kigan/42/frames");
        assert_eq!(n.done(&WINDOWS), "kigan/42/windows/done");
        assert_eq!(n.ready(), "kigan/42/ready");
        let mut p: Box<Prediction> = bytemuck::zeroed_box();
        p.parts = 1;
        p.header.agent_count = 1;
        assert!(!p.is_eos());
        mark_prediction_eos(&mut p);
        assert!(p.is_eos());
    }

    #[test]
    fn seq_gaps_are_counted() {
        let t = SeqTracker::<u8>::default();
        for s in [0, 1, 2, 5, 6, 9] {
            t.see(1, s);
        }
        assert_eq!(t.dropped.get(), 4);
        // A second publisher, interleaved: its own sequence, no gap in either.
        t.see(2, 0);
        t.see(1, 10);
        t.see(2, 1);
        t.see(1, 11);
        assert_eq!(t.resets.get(), 1);
        assert_eq!(t.dropped.get(), 4);
        // A gap of the second publisher counts.
        t.see(2, 4);
        assert_eq!(t.dropped.get(), 6);
        assert_eq!(t.joined_after.get(), 0);
        assert_eq!(t.spans(), vec![12, 5]);
    }

    #[test]
    fn a_late_subscriber_counts_what_it_joined_after() {
        let t = SeqTracker::<u8>::default();
        // Joined a publisher that had sent 40 payloads, then a fresh one.
        for s in 40..45 {
            t.see(1, s);
        }
        t.see(2, 0);
        t.see(2, 1);
        assert_eq!(t.joined_after.get(), 40);
        assert_eq!(t.dropped.get(), 0);
        assert_eq!(t.spans(), vec![5, 2]);
    }
}
