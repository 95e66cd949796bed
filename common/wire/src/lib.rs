//! kigan-wire: what crosses between the processes — the `#[repr(C)]` payloads the
//! stages loan and write in place ([`msg`]), the checkpoint announcement the trainer
//! sends and infer listens to ([`announce`]) and the one iceoryx2 configuration every
//! process opens its node with ([`iox`]). No Burn: a payload is plain data.

pub mod announce;
pub mod iox;
pub mod msg;
