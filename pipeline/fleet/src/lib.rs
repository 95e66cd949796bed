//! kigan-fleet: several hosts (an edge box per intersection, a GPU host, a fleet host)
//! as iceoryx2 domains, joined by iceoryx2's tunnel over Zenoh. Inside a domain nothing
//! changes — loans, in-place writes, WaitSets on shared memory; between domains a
//! [`tunnel::TunnelProcess`] relays the services of one run, byte for byte.
//!
//! A domain is what `KIGAN_DOMAIN` names (`kigan_wire::iox`): on one machine two domains
//! see none of each other's services, which is how the tests and benchmarks play a fleet
//! on one host, over the loopback interface ([`split::SplitRun`]: one run's stages over
//! two domains, the launcher of the fleet benchmark and tests).

pub mod split;
pub mod tunnel;
