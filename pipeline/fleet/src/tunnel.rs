//! The tunnel process of one domain: iceoryx2's `Link` running the `Tunnel` backend over
//! a Zenoh session, restricted to one run's services.
//!
//! Why a process of its own: the stages stay as they are — they loan, write in place and
//! wake each other on shared memory inside their domain — and only this process copies
//! bytes onto the network. It exports the run's services of its domain to the peers and
//! mirrors theirs, so a subscriber on one host receives what a publisher on another
//! loaned and sent.
//!
//! Three rules, each for a reason:
//!
//! * **The run's services are opened here first, with the pipeline's settings**
//!   ([`HeldServices`], on a node of their own). A service the tunnel mirrors from a
//!   peer gets iceoryx2's default settings, and a stage opening it with the pipeline's
//!   (no overflow, its buffer depth) would be refused. Held here, every service exists
//!   in both domains as the stages expect it, is exported from the start, and stays
//!   exported when a stage exits (a consumer in the other domain may still be reading).
//! * **Only the chosen channels cross** (`--channels`, a filter on the service names):
//!   a bridged service has the tunnel's subscriber on it, so a channel whose consumers
//!   all live in this domain must not be bridged.
//! * **The peers are trusted for shape only** (the tunnel checks a frame's length, not
//!   its content): what arrives is validated where it is consumed, as a window from a
//!   local process is (infer's window checks, metrics' prediction checks).
//!
//! Zenoh is set up for a closed fleet: peer mode, no multicast scouting unless asked for
//! (`scout`), listening only on the endpoints given (never Zenoh's default of every
//! interface), connecting to the endpoints given. Its publications of the carrier's
//! keys block when the send queue is full instead of dropping (Zenoh's default for a
//! put is to drop after a millisecond): a `Window` (78 KB) is larger than one Zenoh
//! batch (64 KB), and with dropping a busy moment lost the odd window or frame.
//! What the tunnel cannot hold back is the far side: the carrier's inbox keeps 64
//! arrivals per service and drops beyond, so a consumer that falls that far behind in
//! another domain loses samples (counted where it reads them, as gaps). A lossless run
//! is held back above the tunnel instead: assemble spends credits (at most N windows out
//! that metrics has not acknowledged, `kigan assemble --credits`), so no queue between
//! them ever holds more than N.

use std::collections::HashSet;
use std::time::{Duration, Instant};

use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use iceoryx2_integrations_zenoh_link_carrier::{CreationError, ZenohCarrier};
use iceoryx2_link::{DiscoveryError, Link, PropagateError, WakeCreationError};
use iceoryx2_link_backend::WakeService;
use iceoryx2_link_tunnel::Tunnel;
use kigan_pipeline::ipc::{self, Channel, HeldServices, Ipc, IpcError, Names};

/// What a tunnel process joins, and how.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TunnelSpec {
    /// Zenoh endpoints this side listens on, e.g. `tcp/127.0.0.1:7447`.
    pub listen: Vec<String>,
    /// Zenoh endpoints of the peers to connect to.
    pub connect: Vec<String>,
    /// The runs' service prefixes (one per intersection): only their services cross.
    pub prefixes: Vec<String>,
    /// The channels that cross (their publish-subscribe, wake-up and done services).
    pub channels: Vec<Channel>,
    /// Let Zenoh find peers by multicast scouting on the local network.
    pub scout: bool,
}

/// The iceoryx2 or Zenoh error behind a [`TunnelError`], kept as its source.
pub type Cause = Box<dyn std::error::Error + Send + Sync + 'static>;

/// Why the tunnel could not be set up or failed while running.
#[derive(Debug, thiserror::Error)]
pub enum TunnelError {
    #[error("tunnel: zenoh setting {key} = {value}: {source}")]
    Config {
        key: &'static str,
        value: String,
        source: Cause,
    },
    #[error("tunnel: cannot open the zenoh session: {0}")]
    Carrier(#[source] CreationError),
    #[error("tunnel: {0}")]
    Ipc(#[from] IpcError),
    #[error("tunnel: cannot create the link's wake-up listener: {0}")]
    Wake(#[source] WakeCreationError),
    #[error("tunnel: discovering the services on both sides failed: {0}")]
    Discover(#[source] DiscoveryError),
    #[error("tunnel: relaying samples and notifications failed: {0}")]
    Propagate(#[source] PropagateError),
    #[error("tunnel: waiting for work failed: {0}")]
    Wait(#[source] Cause),
}

/// The Zenoh keys the carrier publishes on (its namespace).
const CARRIER_KEYS: &str = "iox2/**";

/// The Zenoh configuration of `spec` (module docs).
pub fn zenoh_config(spec: &TunnelSpec) -> Result<zenoh::Config, TunnelError> {
    let mut config = zenoh::Config::default();
    let mut set = |key: &'static str, value: String| {
        config
            .insert_json5(key, &value)
            .map_err(|e| TunnelError::Config {
                key,
                value,
                source: e.to_string().into(),
            })
    };
    let list = |endpoints: &[String]| {
        serde_json::to_string(endpoints).expect("a list of strings serialises")
    };
    set("mode", "\"peer\"".into())?;
    set("scouting/multicast/enabled", spec.scout.to_string())?;
    set("listen/endpoints", list(&spec.listen))?;
    set("connect/endpoints", list(&spec.connect))?;
    set(
        "qos/publication",
        format!(r#"[{{key_exprs: ["{CARRIER_KEYS}"], config: {{congestion_control: "block"}}}}]"#),
    )?;
    Ok(config)
}

/// The names of the services `spec` lets cross: the channels' and the run's ready
/// announcements.
pub fn crossing(spec: &TunnelSpec) -> HashSet<String> {
    let mut out = HashSet::new();
    for p in &spec.prefixes {
        let names = Names::new(p);
        out.extend(
            spec.channels
                .iter()
                .flat_map(|c| [names.channel(c.spec()), names.done(c.spec())]),
        );
        out.insert(names.ready());
    }
    out
}

/// A running tunnel: the link, the services it holds open, its wake-up listener.
pub struct TunnelProcess {
    link: Link<Ipc, Tunnel<ZenohCarrier>>,
    wake: Listener<WakeService>,
    held: Vec<HeldServices>,
    _holder: Node<Ipc>,
    discovered: Option<Instant>,
}

/// How often a tunnel looks for services that appeared or went on either side.
pub const DISCOVER_EVERY: Duration = Duration::from_millis(100);

/// The iceoryx2 node that holds the run's services in a tunnel process.
pub const HOLDER_NODE: &str = "kigan-link-services";

impl std::fmt::Debug for TunnelProcess {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TunnelProcess")
            .field("held", &self.held)
            .finish()
    }
}

impl TunnelProcess {
    /// Opens the run's services, the Zenoh session and the link (nothing crosses yet:
    /// [`TunnelProcess::step`] does the work).
    pub fn open(spec: &TunnelSpec) -> Result<TunnelProcess, TunnelError> {
        let zenoh = zenoh_config(spec)?;
        // The services are held by a node of their own: the link exports only services
        // that other nodes than its own hold, and mirrors a peer's service into one that
        // exists here with the settings it finds (so kigan's, not iceoryx2's defaults).
        let holder = ipc::node(HOLDER_NODE)?;
        let held = spec
            .prefixes
            .iter()
            .map(|p| HeldServices::open(&holder, &Names::new(p), &spec.channels))
            .collect::<Result<Vec<_>, _>>()?;
        let node = ipc::node(ipc::TUNNEL_NODE)?;
        let config = ipc::iceoryx2_config().map_err(IpcError::from)?;
        let carrier = ZenohCarrier::create(zenoh).map_err(TunnelError::Carrier)?;
        let wanted = crossing(spec);
        let mut link = Link::new(node, Tunnel::new(carrier, config))
            .with_filter(move |name: &ServiceName| wanted.contains(name.as_str()));
        let wake = link.listener().map_err(TunnelError::Wake)?;
        Ok(TunnelProcess {
            link,
            wake,
            held,
            _holder: holder,
            discovered: None,
        })
    }

    /// One turn: waits until the carrier has something or `poll` has passed, matches
    /// the bridges to what both sides offer (every [`DISCOVER_EVERY`]), then relays what
    /// is pending, in both directions.
    ///
    /// Only the carrier wakes the link: a local publisher does not know about it, so
    /// what is sent in this domain waits for the next turn. `poll` bounds that wait
    /// (the latency a local sample adds before it crosses) against the turns an idle
    /// tunnel spends.
    pub fn step(&mut self, poll: Duration) -> Result<(), TunnelError> {
        self.wake
            .timed_wait(|_| {}, poll)
            .map_err(|e| TunnelError::Wait(format!("{e:?}").into()))?;
        if self
            .discovered
            .is_none_or(|t| t.elapsed() >= DISCOVER_EVERY)
        {
            self.link.discover().map_err(TunnelError::Discover)?;
            self.discovered = Some(Instant::now());
        }
        self.link.propagate().map_err(TunnelError::Propagate)?;
        Ok(())
    }

    /// Whether any service is bridged now.
    pub fn bridging(&self) -> bool {
        !self.link.bridges().empty()
    }

    /// The names of the services held open (and so exported), every prefix's.
    pub fn held_names(&self) -> Vec<&str> {
        self.held
            .iter()
            .flat_map(|h| h.names().iter().map(String::as_str))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> TunnelSpec {
        TunnelSpec {
            listen: vec!["tcp/127.0.0.1:7447".into()],
            connect: vec![],
            prefixes: vec!["kigan/edge1/".into()],
            channels: vec![Channel::Frames, Channel::Windows],
            scout: false,
        }
    }

    #[test]
    fn only_the_chosen_channels_of_the_run_cross() {
        let mut want: Vec<String> = crossing(&spec()).into_iter().collect();
        want.sort();
        assert_eq!(
            want,
            [
                "kigan/edge1/frames",
                "kigan/edge1/frames/done",
                "kigan/edge1/ready",
                "kigan/edge1/windows",
                "kigan/edge1/windows/done"
            ]
        );
    }

    #[test]
    fn every_prefix_of_the_tunnel_crosses() {
        let mut s = spec();
        s.prefixes.push("kigan/edge2".into());
        s.channels = vec![Channel::Forecasts];
        let mut want: Vec<String> = crossing(&s).into_iter().collect();
        want.sort();
        assert_eq!(
            want,
            [
                "kigan/edge1/forecasts",
                "kigan/edge1/forecasts/done",
                "kigan/edge1/ready",
                "kigan/edge2/forecasts",
                "kigan/edge2/forecasts/done",
                "kigan/edge2/ready"
            ]
        );
    }

    #[test]
    fn zenoh_listens_only_where_told_and_does_not_scout() {
        let c = zenoh_config(&spec()).unwrap();
        let json = |key| c.get_json(key).unwrap();
        assert_eq!(json("listen/endpoints"), r#"["tcp/127.0.0.1:7447"]"#);
        assert_eq!(json("connect/endpoints"), "[]");
        assert_eq!(json("scouting/multicast/enabled"), "false");
        assert_eq!(json("mode"), r#""peer""#);
        let qos: serde_json::Value = serde_json::from_str(&json("qos/publication")).unwrap();
        assert_eq!(qos[0]["key_exprs"][0], "iox2/**");
        assert_eq!(qos[0]["config"]["congestion_control"], "block");
    }

    #[test]
    fn an_endpoint_zenoh_cannot_use_is_an_error_naming_it() {
        let mut s = spec();
        s.connect = vec!["no endpoint".into()];
        let e = zenoh_config(&s).unwrap_err().to_string();
        assert!(
            e.contains("connect/endpoints") && e.contains("no endpoint"),
            "{e}"
        );
    }
}
