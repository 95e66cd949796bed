//! The iceoryx2 transports: zero-copy (busy or event-woken) and copy-on-each-side, for the
//! fixed-size payload types and for raw `[u8]` slices.
//!
//! Per row the parent creates, under a prefix unique to its pid and the row:
//! `<prefix>/data` (publish-subscribe of the payload, one publisher, one subscriber, no
//! history, no overflow: a full subscriber buffer makes the publisher retry, so the
//! throughput phase loses nothing), `<prefix>/ack` (publish-subscribe of [`Ack`], peer →
//! parent) and, when event-woken, the event services `<prefix>/data-event` and
//! `<prefix>/ack-event`, notified after every send on the matching data service. The peer
//! opens them. Dropping the ports, services and node (in that order, reverse declaration)
//! removes the shared memory; after a failure the parent kills the peer and cleans up the
//! dead node's stale resources.

use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use kigan_wire::msg::now_ns;

use super::payload::{self, Payload};
use super::{
    Ack, Alive, Case, Measured, ParentLink, ParentWatch, Patience, Peer, PeerLink, PeerSpec,
    SendTimes, Transport, Wake,
};

type Svc = ipc::Service;

/// Subscriber queue depth: how far the throughput phase's publisher may run ahead.
const BUFFER: usize = 8;
/// How long a WaitSet blocks before the waiting side checks its counterpart.
const WAIT_SLICE: Duration = Duration::from_millis(100);

/// iceoryx2 logs at info level by default (and warns that no config file was found);
/// keep stderr for real problems unless `IOX2_LOG_LEVEL` says otherwise.
pub fn quiet_logs() {
    set_log_level_from_env_or(LogLevel::Error);
}

struct Names {
    data: String,
    ack: String,
    data_event: String,
    ack_event: String,
}

impl Names {
    fn new(prefix: &str) -> Names {
        Names {
            data: format!("{prefix}/data"),
            ack: format!("{prefix}/ack"),
            data_event: format!("{prefix}/data-event"),
            ack_event: format!("{prefix}/ack-event"),
        }
    }
}

fn service_name(name: &str) -> Result<ServiceName> {
    ServiceName::new(name).map_err(|e| anyhow!("invalid iceoryx2 service name '{name}': {e:?}"))
}

fn node() -> Result<Node<Svc>> {
    NodeBuilder::new()
        // Ctrl-C must end a spinning benchmark; nothing here waits on the node.
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(|e| anyhow!("cannot create an iceoryx2 node: {e:?}"))
}

fn waitset() -> Result<WaitSet<Svc>> {
    WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(|e| anyhow!("cannot create an iceoryx2 WaitSet: {e:?}"))
}

/// Gives up on a subscriber that stays full (a stuck or dead peer) instead of retrying
/// forever.
fn give_up_when_stuck(info: &BackpressureInfo) -> BackpressureAction {
    if info.elapsed_time > super::MESSAGE_TIMEOUT {
        BackpressureAction::DiscardDataAndFail
    } else {
        BackpressureAction::Retry
    }
}

macro_rules! pubsub {
    ($node:expr, $name:expr, $ty:ty, $how:ident) => {{
        let name: &str = $name;
        $node
            .service_builder(&service_name(name)?)
            .publish_subscribe::<$ty>()
            .max_publishers(1)
            .max_subscribers(1)
            .max_nodes(2)
            .history_size(0)
            .subscriber_max_buffer_size(BUFFER)
            .subscriber_max_borrowed_samples(1)
            .enable_safe_overflow(false)
            .$how()
            .map_err(|e| {
                anyhow!(
                    concat!("cannot ", stringify!($how), " iceoryx2 service '{}': {:?}"),
                    name,
                    e
                )
            })?
    }};
}

macro_rules! event {
    ($node:expr, $name:expr, $how:ident) => {{
        let name: &str = $name;
        $node
            .service_builder(&service_name(name)?)
            .event()
            .max_notifiers(1)
            .max_listeners(1)
            .max_nodes(2)
            .$how()
            .map_err(|e| {
                anyhow!(
                    concat!(
                        "cannot ",
                        stringify!($how),
                        " iceoryx2 event service '{}': {:?}"
                    ),
                    name,
                    e
                )
            })?
    }};
}

/// Blocks in `waitset` (attached to `listener`) for up to [`WAIT_SLICE`] and consumes the
/// listener's pending notifications.
fn block_once(waitset: &WaitSet<Svc>, listener: &Listener<Svc>, what: &str) -> Result<()> {
    let mut failed = None;
    let r = waitset
        .wait_and_process_once_with_timeout(
            |_| {
                if let Err(e) = listener.try_wait(|_| {}) {
                    failed = Some(e);
                }
                CallbackProgression::Continue
            },
            WAIT_SLICE,
        )
        .map_err(|e| anyhow!("WaitSet on {what} failed: {e:?}"))?;
    if let Some(e) = failed {
        bail!("listener of {what} failed: {e:?}");
    }
    match r {
        WaitSetRunResult::Interrupt | WaitSetRunResult::TerminationRequest => {
            bail!("interrupted while waiting on {what}")
        }
        _ => Ok(()),
    }
}

/// Receives the next item from `try_get`, busy-polling or blocking in the WaitSet.
fn wait_for<T>(
    mut try_get: impl FnMut() -> Result<Option<T>>,
    wake: Option<(&WaitSet<Svc>, &Listener<Svc>)>,
    alive: &mut dyn Alive,
    what: &str,
) -> Result<T> {
    let mut patience = Patience::new();
    loop {
        if let Some(v) = try_get()? {
            return Ok(v);
        }
        match wake {
            Some((ws, l)) => {
                block_once(ws, l, what)?;
                patience.idle(alive, &|| what.to_owned(), true)?;
            }
            None => patience.idle(alive, &|| what.to_owned(), false)?,
        }
    }
}

fn notify(notifier: Option<&Notifier<Svc>>, what: &str) -> Result<()> {
    if let Some(n) = notifier {
        n.notify()
            .map_err(|e| anyhow!("cannot notify {what}: {e:?}"))?;
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------
// Parent side

struct AckRx<'a> {
    sub: &'a Subscriber<Svc, Ack, ()>,
    wake: Option<(&'a WaitSet<Svc>, &'a Listener<Svc>)>,
    what: String,
}

impl AckRx<'_> {
    fn next(&self, peer: &mut Peer) -> Result<Ack> {
        let what = &self.what;
        wait_for(
            || {
                Ok(self
                    .sub
                    .receive()
                    .map_err(|e| anyhow!("cannot receive from iceoryx2 service '{what}': {e:?}"))?
                    .map(|s| *s.payload()))
            },
            self.wake,
            peer,
            what,
        )
    }
}

struct TypedParent<'a, P: Payload> {
    publisher: &'a Publisher<Svc, P, ()>,
    notifier: Option<&'a Notifier<Svc>>,
    acks: AckRx<'a>,
    local: Box<P>,
    zero_copy: bool,
    what: String,
}

impl<P: Payload> ParentLink for TypedParent<'_, P> {
    fn send(&mut self, seq: u64, _peer: &mut Peer, timed: bool) -> Result<SendTimes> {
        let what = &self.what;
        let clock = |on: bool| if on { now_ns() } else { 0 };
        let times = if self.zero_copy {
            let t_loan = clock(timed);
            let mut sample = self
                .publisher
                .loan_uninit()
                .map_err(|e| anyhow!("cannot loan a sample on iceoryx2 service '{what}': {e:?}"))?;
            let t_loaned = clock(timed);
            // SAFETY: the loaned payload is valid for writes and aligned; `fill` writes every
            // byte of it.
            let mut sample = unsafe {
                P::fill(sample.payload_mut().as_mut_ptr(), seq);
                sample.assume_init()
            };
            let t0 = now_ns();
            // The loan is part of the hop (as it is inside `send_copy`), the in-place
            // writing is not: back-date the stamp by the loan's duration.
            sample.payload_mut().set_stamp(t0 - (t_loaned - t_loan));
            sample
                .send()
                .map_err(|e| anyhow!("cannot send on iceoryx2 service '{what}': {e:?}"))?;
            SendTimes {
                fill_ns: t0.saturating_sub(t_loaned),
                loan_ns: Some(t_loaned - t_loan),
            }
        } else {
            let t_fill = clock(timed);
            payload::fill_local(&mut *self.local, seq);
            let t0 = now_ns();
            self.local.set_stamp(t0);
            self.publisher
                .send_copy(*self.local)
                .map_err(|e| anyhow!("cannot send_copy on iceoryx2 service '{what}': {e:?}"))?;
            SendTimes {
                fill_ns: t0.saturating_sub(t_fill),
                loan_ns: None,
            }
        };
        notify(self.notifier, what)?;
        Ok(times)
    }

    fn ack(&mut self, peer: &mut Peer) -> Result<Ack> {
        self.acks.next(peer)
    }
}

struct BytesParent<'a> {
    publisher: &'a Publisher<Svc, [u8], ()>,
    notifier: Option<&'a Notifier<Svc>>,
    acks: AckRx<'a>,
    local: Vec<u8>,
    zero_copy: bool,
    what: String,
}

impl ParentLink for BytesParent<'_> {
    fn send(&mut self, seq: u64, _peer: &mut Peer, timed: bool) -> Result<SendTimes> {
        let what = &self.what;
        let len = self.local.len();
        let clock = |on: bool| if on { now_ns() } else { 0 };
        let times = if self.zero_copy {
            let t_loan = clock(timed);
            let mut sample = self.publisher.loan_slice_uninit(len).map_err(|e| {
                anyhow!("cannot loan a {len} B slice on iceoryx2 service '{what}': {e:?}")
            })?;
            let t_loaned = clock(timed);
            // SAFETY: the loaned slice has `len` writable bytes; `fill_bytes` writes them all.
            let mut sample = unsafe {
                payload::fill_bytes(sample.payload_mut().as_mut_ptr().cast::<u8>(), len, seq);
                sample.assume_init()
            };
            let t0 = now_ns();
            // The loan is part of the hop, the in-place writing is not (see above).
            payload::set_stamp_bytes(sample.payload_mut(), t0 - (t_loaned - t_loan));
            sample
                .send()
                .map_err(|e| anyhow!("cannot send on iceoryx2 service '{what}': {e:?}"))?;
            SendTimes {
                fill_ns: t0.saturating_sub(t_loaned),
                loan_ns: Some(t_loaned - t_loan),
            }
        } else {
            let t_fill = clock(timed);
            // SAFETY: `local` has `len` initialised, writable bytes.
            unsafe { payload::fill_bytes(self.local.as_mut_ptr(), len, seq) };
            let t0 = now_ns();
            payload::set_stamp_bytes(&mut self.local, t0);
            self.publisher
                .loan_slice_uninit(len)
                .map_err(|e| {
                    anyhow!("cannot loan a {len} B slice on iceoryx2 service '{what}': {e:?}")
                })?
                .write_from_slice(&self.local)
                .send()
                .map_err(|e| anyhow!("cannot send on iceoryx2 service '{what}': {e:?}"))?;
            SendTimes {
                fill_ns: t0.saturating_sub(t_fill),
                loan_ns: None,
            }
        };
        notify(self.notifier, what)?;
        Ok(times)
    }

    fn ack(&mut self, peer: &mut Peer) -> Result<Ack> {
        self.acks.next(peer)
    }
}

/// Ends a parent run: on success waits for the peer's clean exit; on failure kills the
/// peer and removes what its node left behind.
fn conclude(result: Result<Measured>, peer: Peer, node: &Node<Svc>) -> Result<Measured> {
    match result {
        Ok(m) => {
            peer.finish()?;
            Ok(m)
        }
        Err(e) => {
            drop(peer);
            let _ = node.try_cleanup_dead_nodes();
            Err(e)
        }
    }
}

/// A data publisher on `$factory` that retries a full subscriber until
/// [`give_up_when_stuck`]; `$($extra)*` adds builder calls.
macro_rules! publisher {
    ($factory:expr, $name:expr, { $($extra:tt)* }) => {
        $factory
            .publisher_builder()
            $($extra)*
            .max_loaned_samples(1)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(give_up_when_stuck)
            .create()
            .map_err(|e| anyhow!("cannot create a publisher on iceoryx2 service '{}': {e:?}", $name))?
    };
}

/// A subscriber on `$factory` with a [`BUFFER`]-deep queue.
macro_rules! subscriber {
    ($factory:expr, $name:expr) => {
        $factory
            .subscriber_builder()
            .buffer_size(BUFFER)
            .create()
            .map_err(|e| {
                anyhow!(
                    "cannot create a subscriber on iceoryx2 service '{}': {e:?}",
                    $name
                )
            })?
    };
}

/// `$port` (`notifier_builder` or `listener_builder`) on an optional event service.
macro_rules! event_port {
    ($event:expr, $port:ident, $what:literal, $name:expr) => {
        match &$event {
            Some(s) => Some(s.$port().create().map_err(|e| {
                anyhow!(
                    concat!(
                        "cannot create a ",
                        $what,
                        " on iceoryx2 event service '{}': {:?}"
                    ),
                    $name,
                    e
                )
            })?),
            None => None,
        }
    };
}

/// The parent's ports: created services, data publisher (`$($publisher)*` adds builder
/// calls), ack subscriber and, when event-woken, the data notifier and the ack listener
/// attached to a WaitSet.
macro_rules! parent_ports {
    ($node:ident, $names:ident, $case:ident, $ty:ty, publisher { $($publisher:tt)* },
     $publisher_port:ident, $ack_sub:ident, $notifier:ident, $listener:ident, $ws:ident) => {
        // Remove leftovers of earlier runs that were killed.
        let _ = $node.try_cleanup_dead_nodes();
        let data = pubsub!($node, &$names.data, $ty, create);
        let ack = pubsub!($node, &$names.ack, Ack, create);
        let event = $case.wake == Wake::Event;
        let data_event = if event {
            Some(event!($node, &$names.data_event, create))
        } else {
            None
        };
        let ack_event = if event {
            Some(event!($node, &$names.ack_event, create))
        } else {
            None
        };
        let $publisher_port = publisher!(data, $names.data, { $($publisher)* });
        let $ack_sub = subscriber!(ack, $names.ack);
        let $notifier = event_port!(data_event, notifier_builder, "notifier", $names.data_event);
        let $listener = event_port!(ack_event, listener_builder, "listener", $names.ack_event);
        let $ws = waitset()?;
        let _guard = match &$listener {
            Some(l) => Some(
                $ws.attach_notification(l)
                    .map_err(|e| anyhow!("cannot attach to a WaitSet: {e:?}"))?,
            ),
            None => None,
        };
    };
}

/// Spawns the peer process for `case`; its errors name the data service.
fn spawn_peer(case: &Case, prefix: &str, names: &Names) -> Result<Peer> {
    let spec = PeerSpec {
        case: case.clone(),
        endpoint: prefix.to_owned(),
    };
    Peer::spawn(&spec, format!("iceoryx2 service '{}'", names.data))
}

pub fn parent_typed<P: Payload>(case: &Case, prefix: &str) -> Result<Measured> {
    let names = Names::new(prefix);
    let node = node()?;
    parent_ports!(
        node,
        names,
        case,
        P,
        publisher {},
        publisher,
        ack_sub,
        notifier,
        listener,
        ws
    );
    let mut peer = spawn_peer(case, prefix, &names)?;
    let mut link = TypedParent {
        publisher: &publisher,
        notifier: notifier.as_ref(),
        acks: AckRx {
            sub: &ack_sub,
            wake: listener.as_ref().map(|l| (&ws, l)),
            what: names.ack.clone(),
        },
        local: payload::local_box::<P>(),
        zero_copy: case.transport == Transport::Iceoryx2ZeroCopy,
        what: names.data.clone(),
    };
    let result = super::drive(&mut link, &mut peer, case);
    conclude(result, peer, &node)
}

pub fn parent_bytes(case: &Case, prefix: &str) -> Result<Measured> {
    let names = Names::new(prefix);
    let len = case.payload_bytes;
    let node = node()?;
    parent_ports!(
        node, names, case, [u8], publisher { .initial_max_slice_len(len) },
        publisher, ack_sub, notifier, listener, ws
    );
    let mut peer = spawn_peer(case, prefix, &names)?;
    let mut link = BytesParent {
        publisher: &publisher,
        notifier: notifier.as_ref(),
        acks: AckRx {
            sub: &ack_sub,
            wake: listener.as_ref().map(|l| (&ws, l)),
            what: names.ack.clone(),
        },
        local: vec![0; len],
        zero_copy: case.transport == Transport::Iceoryx2ZeroCopy,
        what: names.data.clone(),
    };
    let result = super::drive(&mut link, &mut peer, case);
    conclude(result, peer, &node)
}

// ---------------------------------------------------------------------------------------
// Peer side

struct AckTx<'a> {
    publisher: &'a Publisher<Svc, Ack, ()>,
    notifier: Option<&'a Notifier<Svc>>,
    what: String,
}

impl AckTx<'_> {
    fn send(&self, ack: Ack) -> Result<()> {
        self.publisher
            .send_copy(ack)
            .map_err(|e| anyhow!("cannot send on iceoryx2 service '{}': {e:?}", self.what))?;
        notify(self.notifier, &self.what)
    }
}

struct TypedPeer<'a, P: Payload> {
    sub: &'a Subscriber<Svc, P, ()>,
    wake: Option<(&'a WaitSet<Svc>, &'a Listener<Svc>)>,
    acks: AckTx<'a>,
    parent: ParentWatch,
    zero_copy: bool,
    what: String,
}

impl<P: Payload> PeerLink for TypedPeer<'_, P> {
    fn recv(&mut self, seq: u64) -> Result<(u64, u64)> {
        let what = &self.what;
        let sub = self.sub;
        let sample = wait_for(
            || {
                sub.receive()
                    .map_err(|e| anyhow!("cannot receive from iceoryx2 service '{what}': {e:?}"))
            },
            self.wake,
            &mut self.parent,
            what,
        )?;
        if self.zero_copy {
            let p = sample.payload();
            p.check(seq)
                .with_context(|| format!("on iceoryx2 service '{what}'"))?;
            let t1 = now_ns();
            Ok((p.stamp(), t1))
        } else {
            let mut local = Box::<P>::new_uninit();
            // SAFETY: one `P` is copied from the received sample (initialised, aligned)
            // into the fresh, non-overlapping box, which is then fully initialised.
            let local = unsafe {
                std::ptr::copy_nonoverlapping(sample.payload() as *const P, local.as_mut_ptr(), 1);
                local.assume_init()
            };
            drop(sample);
            local
                .check(seq)
                .with_context(|| format!("on iceoryx2 service '{what}'"))?;
            let t1 = now_ns();
            Ok((local.stamp(), t1))
        }
    }

    fn ack(&mut self, ack: Ack) -> Result<()> {
        self.acks.send(ack)
    }
}

struct BytesPeer<'a> {
    sub: &'a Subscriber<Svc, [u8], ()>,
    wake: Option<(&'a WaitSet<Svc>, &'a Listener<Svc>)>,
    acks: AckTx<'a>,
    parent: ParentWatch,
    zero_copy: bool,
    len: usize,
    what: String,
}

impl PeerLink for BytesPeer<'_> {
    fn recv(&mut self, seq: u64) -> Result<(u64, u64)> {
        let what = &self.what;
        let sub = self.sub;
        let sample = wait_for(
            || {
                sub.receive()
                    .map_err(|e| anyhow!("cannot receive from iceoryx2 service '{what}': {e:?}"))
            },
            self.wake,
            &mut self.parent,
            what,
        )?;
        if self.zero_copy {
            let b = sample.payload();
            payload::check_bytes(b, self.len, seq)
                .with_context(|| format!("on iceoryx2 service '{what}'"))?;
            let t1 = now_ns();
            Ok((payload::stamp_bytes(b), t1))
        } else {
            let local: Vec<u8> = sample.payload().to_vec();
            drop(sample);
            payload::check_bytes(&local, self.len, seq)
                .with_context(|| format!("on iceoryx2 service '{what}'"))?;
            let t1 = now_ns();
            Ok((payload::stamp_bytes(&local), t1))
        }
    }

    fn ack(&mut self, ack: Ack) -> Result<()> {
        self.acks.send(ack)
    }
}

/// The peer's ports: opened services, ack publisher, and when event-woken its listener
/// and the ack notifier.
macro_rules! peer_ports {
    ($node:ident, $names:ident, $case:ident, $ty:ty,
     $data:ident, $ack:ident, $data_event:ident, $ack_event:ident,
     $ack_pub:ident, $listener:ident, $notifier:ident) => {
        let $data = pubsub!($node, &$names.data, $ty, open);
        let $ack = pubsub!($node, &$names.ack, Ack, open);
        let event = $case.wake == Wake::Event;
        let $data_event = if event {
            Some(event!($node, &$names.data_event, open))
        } else {
            None
        };
        let $ack_event = if event {
            Some(event!($node, &$names.ack_event, open))
        } else {
            None
        };
        let $ack_pub = publisher!($ack, $names.ack, {});
        let $listener = event_port!($data_event, listener_builder, "listener", $names.data_event);
        let $notifier = event_port!($ack_event, notifier_builder, "notifier", $names.ack_event);
    };
}

pub fn peer_typed<P: Payload>(case: &Case, prefix: &str) -> Result<()> {
    let names = Names::new(prefix);
    let node = node()?;
    peer_ports!(
        node, names, case, P, data, ack, data_event, ack_event, ack_pub, listener, notifier
    );
    let sub = subscriber!(data, names.data);
    let ws = waitset()?;
    let _guard = match &listener {
        Some(l) => Some(
            ws.attach_notification(l)
                .map_err(|e| anyhow!("cannot attach to a WaitSet: {e:?}"))?,
        ),
        None => None,
    };
    let mut link = TypedPeer {
        sub: &sub,
        wake: listener.as_ref().map(|l| (&ws, l)),
        acks: AckTx {
            publisher: &ack_pub,
            notifier: notifier.as_ref(),
            what: names.ack.clone(),
        },
        parent: ParentWatch::new(),
        zero_copy: case.transport == Transport::Iceoryx2ZeroCopy,
        what: names.data.clone(),
    };
    super::peer_drive(&mut link, case)
}

pub fn peer_bytes(case: &Case, prefix: &str) -> Result<()> {
    let names = Names::new(prefix);
    let node = node()?;
    peer_ports!(
        node,
        names,
        case,
        [u8],
        data,
        ack,
        data_event,
        ack_event,
        ack_pub,
        listener,
        notifier
    );
    let sub = subscriber!(data, names.data);
    let ws = waitset()?;
    let _guard = match &listener {
        Some(l) => Some(
            ws.attach_notification(l)
                .map_err(|e| anyhow!("cannot attach to a WaitSet: {e:?}"))?,
        ),
        None => None,
    };
    let mut link = BytesPeer {
        sub: &sub,
        wake: listener.as_ref().map(|l| (&ws, l)),
        acks: AckTx {
            publisher: &ack_pub,
            notifier: notifier.as_ref(),
            what: names.ack.clone(),
        },
        parent: ParentWatch::new(),
        zero_copy: case.transport == Transport::Iceoryx2ZeroCopy,
        len: case.payload_bytes,
        what: names.data.clone(),
    };
    super::peer_drive(&mut link, case)
}
