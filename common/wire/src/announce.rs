//! Checkpoint announcements between the trainer and the inference stage.
//!
//! The trainer is a separate process that writes checkpoints into a folder; the
//! inference stage must learn of a new one without polling the disk in a hot loop. After
//! each checkpoint (and its `latest` pointer) is on disk, the trainer notifies the
//! iceoryx2 event service `<prefix>/model`; the inference stage's loader thread waits on
//! that event (with a long timeout, so that checkpoints copied in by hand are found too)
//! and then reads the folder's `latest` pointer. The event carries no data: the folder
//! is the single source of truth, the event only says "look now".
//!
//! Both sides open the service through this module, so its settings agree by
//! construction (iceoryx2 refuses to open a service with different settings).

use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;

/// The iceoryx2 service flavour (inter-process, shared memory).
pub type Ipc = ipc::Service;

/// The one event id on the service: "a new checkpoint is on disk".
pub const NEW_CHECKPOINT: EventId = EventId::new(0);

/// Name of the announcement service under a pipeline prefix.
pub fn model_service(prefix: &str) -> String {
    format!("{}/model", prefix.trim_end_matches('/'))
}

/// The iceoryx2 error behind an [`AnnounceError`], kept as its source.
pub type Cause = Box<dyn std::error::Error + Send + Sync + 'static>;

/// Why an announcement port could not be opened or used.
#[derive(Debug, thiserror::Error)]
pub enum AnnounceError {
    /// The node, service or port could not be created.
    #[error("checkpoint announcements on {service}: {what}: {source}")]
    Open {
        service: String,
        what: &'static str,
        source: Cause,
    },
    /// Notifying or waiting failed.
    #[error("checkpoint announcements on {service}: {what}: {source}")]
    Io {
        service: String,
        what: &'static str,
        source: Cause,
    },
}

fn open_service(
    node_name: &str,
    service: &str,
) -> Result<
    (
        Node<Ipc>,
        iceoryx2::service::port_factory::event::PortFactory<Ipc>,
    ),
    AnnounceError,
> {
    let err = |what: &'static str| {
        move |e: Cause| AnnounceError::Open {
            service: service.to_string(),
            what,
            source: e,
        }
    };
    let name = NodeName::new(node_name).map_err(|e| err("node name")(e.into()))?;
    let node = NodeBuilder::new()
        .name(&name)
        .config(crate::iox::iceoryx2_config().map_err(|e| err("domain")(e.into()))?)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|e| err("node")(e.into()))?;
    let sname = ServiceName::new(service).map_err(|e| err("service name")(e.into()))?;
    let factory = node
        .service_builder(&sname)
        .event()
        .max_notifiers(8)
        .max_listeners(8)
        .event_id_max_value(1)
        .open_or_create()
        .map_err(|e| err("event service")(e.into()))?;
    Ok((node, factory))
}

/// The trainer's side: notifies after every checkpoint.
pub struct Announcer {
    service: String,
    notifier: Notifier<Ipc>,
    _node: Node<Ipc>,
}

impl std::fmt::Debug for Announcer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Announcer")
            .field("service", &self.service)
            .finish()
    }
}

impl Announcer {
    /// Opens (creating if needed) `<prefix>/model` for notifying.
    pub fn open(prefix: &str) -> Result<Announcer, AnnounceError> {
        let service = model_service(prefix);
        let (node, factory) = open_service("kigan-train", &service)?;
        let notifier = factory
            .notifier_builder()
            .default_event_id(NEW_CHECKPOINT)
            .create()
            .map_err(|e| AnnounceError::Open {
                service: service.clone(),
                what: "notifier",
                source: e.into(),
            })?;
        Ok(Announcer {
            service,
            notifier,
            _node: node,
        })
    }

    /// The service name.
    pub fn service(&self) -> &str {
        &self.service
    }

    /// Announces a checkpoint; returns how many listeners were notified (0 when no
    /// inference stage runs, which is fine: it finds the checkpoint when it starts).
    pub fn announce(&self) -> Result<usize, AnnounceError> {
        self.notifier.notify().map_err(|e| AnnounceError::Io {
            service: self.service.clone(),
            what: "notify",
            source: e.into(),
        })
    }
}

/// The inference side: waits for announcements.
pub struct ModelListener {
    service: String,
    listener: Listener<Ipc>,
    _node: Node<Ipc>,
}

impl std::fmt::Debug for ModelListener {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ModelListener")
            .field("service", &self.service)
            .finish()
    }
}

impl ModelListener {
    /// Opens (creating if needed) `<prefix>/model` for listening.
    pub fn open(prefix: &str) -> Result<ModelListener, AnnounceError> {
        let service = model_service(prefix);
        let (node, factory) = open_service("kigan-infer-loader", &service)?;
        let listener = factory
            .listener_builder()
            .create()
            .map_err(|e| AnnounceError::Open {
                service: service.clone(),
                what: "listener",
                source: e.into(),
            })?;
        Ok(ModelListener {
            service,
            listener,
            _node: node,
        })
    }

    /// The service name.
    pub fn service(&self) -> &str {
        &self.service
    }

    /// Blocks until an announcement arrives or `timeout` passes, then takes every
    /// pending one. Returns whether any arrived.
    pub fn wait(&self, timeout: Duration) -> Result<bool, AnnounceError> {
        let io = |e: Cause| AnnounceError::Io {
            service: self.service.clone(),
            what: "wait",
            source: e,
        };
        let n = self
            .listener
            .timed_wait(|_| {}, timeout)
            .map_err(|e| io(e.into()))?;
        Ok(n > 0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_announcement_wakes_the_listener() {
        let prefix = format!("kigan-test-announce/{}", std::process::id());
        let l = ModelListener::open(&prefix).expect("listener");
        let a = Announcer::open(&prefix).expect("announcer");
        assert!(!l.wait(Duration::from_millis(10)).expect("wait"));
        assert_eq!(a.announce().expect("notify"), 1);
        a.announce().expect("notify");
        assert!(l.wait(Duration::from_secs(5)).expect("wait"));
        // Both pending notifications were drained by the first wait.
        assert!(!l.wait(Duration::from_millis(10)).expect("wait"));
        assert_eq!(l.service(), format!("{prefix}/model"));
    }
}
