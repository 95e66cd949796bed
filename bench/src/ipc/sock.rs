//! The Unix-domain-socket baseline: what a user would write without iceoryx2. The
//! publisher fills a local struct, encodes it field by field (little endian, header and
//! valid entries only, [`Payload::encode`]) behind a `u32` length prefix and writes it; the
//! subscriber reads the prefix and the message and decodes it into a freshly allocated
//! struct ([`Payload::decode`]). Raw byte payloads are sent as they are (there are no fields
//! to encode) behind the prefix, with one vectored write, and read into a fresh `Vec`.
//! Acks travel back on the same stream.
//!
//! Wake: `event` (the default `socket` variant) is what users write: blocking reads, the
//! kernel wakes the reader. `busy` (`socket-busy`) sets both ends non-blocking and spins on
//! `EAGAIN`, isolating the cost of copying and (de)serialising from the wake-up.
//!
//! The socket lives in the temporary directory under a name unique to the parent's pid and
//! the row, and is removed when the row ends.

use std::io::{ErrorKind, IoSlice, Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::time::Duration;

use anyhow::{Context, Result, bail, ensure};
use kigan_wire::msg::now_ns;

use super::payload::{self, Payload};
use super::{
    Ack, Alive, Case, Measured, ParentLink, ParentWatch, Patience, Peer, PeerLink, PeerSpec,
    SendTimes, Wake,
};

/// Blocking reads and writes return after this long so that the waiting side can check
/// its counterpart.
const IO_SLICE: Duration = Duration::from_millis(100);
/// Largest message a reader accepts (the largest payload encodes to < 1 MiB).
const MAX_MESSAGE: usize = 64 << 20;

fn is_timeout(e: &std::io::Error) -> bool {
    matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut)
}

/// One end of the stream. Blocking (`busy == false`): reads and writes sleep in the
/// kernel, with [`IO_SLICE`] timeouts for liveness checks. Busy: the socket is non-blocking
/// and the caller spins on `EAGAIN`.
struct Conn {
    stream: UnixStream,
    busy: bool,
    what: String,
}

impl Conn {
    fn new(stream: UnixStream, busy: bool, what: String) -> Result<Conn> {
        let ctx = || format!("configuring {what}");
        stream.set_nonblocking(busy).with_context(ctx)?;
        if !busy {
            stream.set_read_timeout(Some(IO_SLICE)).with_context(ctx)?;
            stream.set_write_timeout(Some(IO_SLICE)).with_context(ctx)?;
        }
        Ok(Conn { stream, busy, what })
    }

    fn write_all_vectored(
        &mut self,
        mut bufs: &mut [IoSlice<'_>],
        alive: &mut dyn Alive,
    ) -> Result<()> {
        let mut patience = Patience::new();
        while !bufs.is_empty() {
            match self.stream.write_vectored(bufs) {
                Ok(0) => bail!("{}: connection closed by the other side", self.what),
                Ok(n) => IoSlice::advance_slices(&mut bufs, n),
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) if is_timeout(&e) => {
                    patience.idle(alive, &|| format!("writing to {}", self.what), !self.busy)?
                }
                Err(e) => return Err(e).with_context(|| format!("cannot write to {}", self.what)),
            }
        }
        Ok(())
    }

    fn write_all(&mut self, buf: &[u8], alive: &mut dyn Alive) -> Result<()> {
        self.write_all_vectored(&mut [IoSlice::new(buf)], alive)
    }

    fn read_exact(&mut self, mut buf: &mut [u8], alive: &mut dyn Alive) -> Result<()> {
        let mut patience = Patience::new();
        while !buf.is_empty() {
            match self.stream.read(buf) {
                Ok(0) => bail!("{}: connection closed by the other side", self.what),
                Ok(n) => buf = &mut buf[n..],
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) if is_timeout(&e) => {
                    patience.idle(alive, &|| format!("reading from {}", self.what), !self.busy)?
                }
                Err(e) => return Err(e).with_context(|| format!("cannot read from {}", self.what)),
            }
        }
        Ok(())
    }

    fn read_len(&mut self, alive: &mut dyn Alive) -> Result<usize> {
        let mut prefix = [0u8; 4];
        self.read_exact(&mut prefix, alive)?;
        let len = u32::from_le_bytes(prefix) as usize;
        ensure!(
            len <= MAX_MESSAGE,
            "{}: message of {len} bytes announced, limit is {MAX_MESSAGE}",
            self.what
        );
        Ok(len)
    }

    fn read_ack(&mut self, alive: &mut dyn Alive) -> Result<Ack> {
        let mut b = [0u8; Ack::WIRE];
        self.read_exact(&mut b, alive)?;
        Ok(Ack::from_bytes(&b))
    }
}

/// Removes the socket file when the row ends, however it ends.
struct SocketFile(String);

impl Drop for SocketFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// Binds, starts the peer and accepts its connection.
fn connect_peer(case: &Case, path: &str) -> Result<(SocketFile, Peer, Conn)> {
    let what = format!("unix socket {path}");
    let _ = std::fs::remove_file(path);
    let listener = UnixListener::bind(path).with_context(|| format!("cannot create {what}"))?;
    let file = SocketFile(path.to_owned());
    listener
        .set_nonblocking(true)
        .with_context(|| format!("configuring {what}"))?;
    let spec = PeerSpec {
        case: case.clone(),
        endpoint: path.to_owned(),
    };
    let mut peer = Peer::spawn(&spec, what.clone())?;
    let mut patience = Patience::new();
    let stream = loop {
        match listener.accept() {
            Ok((s, _)) => break s,
            Err(e) if is_timeout(&e) || e.kind() == ErrorKind::Interrupted => {
                std::thread::sleep(Duration::from_millis(1));
                patience.idle(
                    &mut peer,
                    &|| format!("the peer to connect to {what}"),
                    true,
                )?;
            }
            Err(e) => return Err(e).with_context(|| format!("cannot accept on {what}")),
        }
    };
    let conn = Conn::new(stream, case.wake == Wake::Busy, what)?;
    Ok((file, peer, conn))
}

fn conclude(result: Result<Measured>, peer: Peer) -> Result<Measured> {
    // On error, dropping `peer` kills it.
    let m = result?;
    peer.finish()?;
    Ok(m)
}

struct TypedParent<P: Payload> {
    conn: Conn,
    local: Box<P>,
    buf: Vec<u8>,
}

impl<P: Payload> ParentLink for TypedParent<P> {
    fn send(&mut self, seq: u64, peer: &mut Peer, timed: bool) -> Result<SendTimes> {
        let t_fill = if timed { now_ns() } else { 0 };
        payload::fill_local(&mut *self.local, seq);
        let t0 = now_ns();
        self.local.set_stamp(t0);
        self.buf.clear();
        self.buf.extend_from_slice(&[0; 4]);
        self.local.encode(&mut self.buf);
        let len = (self.buf.len() - 4) as u32;
        self.buf[..4].copy_from_slice(&len.to_le_bytes());
        self.conn.write_all(&self.buf, peer)?;
        Ok(SendTimes {
            fill_ns: t0.saturating_sub(t_fill),
            loan_ns: None,
        })
    }

    fn ack(&mut self, peer: &mut Peer) -> Result<Ack> {
        self.conn.read_ack(peer)
    }

    fn wire_bytes(&self) -> Option<usize> {
        Some(self.buf.len())
    }
}

pub fn parent_typed<P: Payload>(case: &Case, path: &str) -> Result<Measured> {
    let (_file, mut peer, conn) = connect_peer(case, path)?;
    let mut link = TypedParent {
        conn,
        local: payload::local_box::<P>(),
        buf: Vec::new(),
    };
    let result = super::drive(&mut link, &mut peer, case);
    conclude(result, peer)
}

struct BytesParent {
    conn: Conn,
    local: Vec<u8>,
}

impl ParentLink for BytesParent {
    fn send(&mut self, seq: u64, peer: &mut Peer, timed: bool) -> Result<SendTimes> {
        let len = self.local.len();
        let t_fill = if timed { now_ns() } else { 0 };
        // SAFETY: `local` has `len` initialised, writable bytes.
        unsafe { payload::fill_bytes(self.local.as_mut_ptr(), len, seq) };
        let t0 = now_ns();
        payload::set_stamp_bytes(&mut self.local, t0);
        let prefix = (len as u32).to_le_bytes();
        self.conn.write_all_vectored(
            &mut [IoSlice::new(&prefix), IoSlice::new(&self.local)],
            peer,
        )?;
        Ok(SendTimes {
            fill_ns: t0.saturating_sub(t_fill),
            loan_ns: None,
        })
    }

    fn ack(&mut self, peer: &mut Peer) -> Result<Ack> {
        self.conn.read_ack(peer)
    }

    fn wire_bytes(&self) -> Option<usize> {
        Some(4 + self.local.len())
    }
}

pub fn parent_bytes(case: &Case, path: &str) -> Result<Measured> {
    ensure!(
        case.payload_bytes <= MAX_MESSAGE,
        "raw payload over the socket message limit of {MAX_MESSAGE} B"
    );
    let (_file, mut peer, conn) = connect_peer(case, path)?;
    let mut link = BytesParent {
        conn,
        local: vec![0; case.payload_bytes],
    };
    let result = super::drive(&mut link, &mut peer, case);
    conclude(result, peer)
}

// ---------------------------------------------------------------------------------------
// Peer side

fn connect(case: &Case, path: &str) -> Result<Conn> {
    let what = format!("unix socket {path}");
    let stream = UnixStream::connect(path).with_context(|| format!("cannot connect to {what}"))?;
    Conn::new(stream, case.wake == Wake::Busy, what)
}

struct TypedPeer<P: Payload> {
    conn: Conn,
    buf: Vec<u8>,
    parent: ParentWatch,
    _p: std::marker::PhantomData<P>,
}

impl<P: Payload> PeerLink for TypedPeer<P> {
    fn recv(&mut self, seq: u64) -> Result<(u64, u64)> {
        let len = self.conn.read_len(&mut self.parent)?;
        self.buf.resize(len, 0);
        self.conn.read_exact(&mut self.buf, &mut self.parent)?;
        let what = &self.conn.what;
        let p = P::decode(&self.buf).with_context(|| format!("decoding a message from {what}"))?;
        p.check(seq).with_context(|| format!("on {what}"))?;
        let t1 = now_ns();
        Ok((p.stamp(), t1))
    }

    fn ack(&mut self, ack: Ack) -> Result<()> {
        self.conn.write_all(&ack.to_bytes(), &mut self.parent)
    }
}

pub fn peer_typed<P: Payload>(case: &Case, path: &str) -> Result<()> {
    let mut link = TypedPeer::<P> {
        conn: connect(case, path)?,
        buf: Vec::new(),
        parent: ParentWatch::new(),
        _p: std::marker::PhantomData,
    };
    super::peer_drive(&mut link, case)
}

struct BytesPeer {
    conn: Conn,
    parent: ParentWatch,
    len: usize,
}

impl PeerLink for BytesPeer {
    fn recv(&mut self, seq: u64) -> Result<(u64, u64)> {
        let len = self.conn.read_len(&mut self.parent)?;
        ensure!(
            len == self.len,
            "{}: raw message of {len} bytes, expected {}",
            self.conn.what,
            self.len
        );
        let mut b = vec![0u8; len];
        self.conn.read_exact(&mut b, &mut self.parent)?;
        payload::check_bytes(&b, self.len, seq)
            .with_context(|| format!("on {}", self.conn.what))?;
        let t1 = now_ns();
        Ok((payload::stamp_bytes(&b), t1))
    }

    fn ack(&mut self, ack: Ack) -> Result<()> {
        self.conn.write_all(&ack.to_bytes(), &mut self.parent)
    }
}

pub fn peer_bytes(case: &Case, path: &str) -> Result<()> {
    let mut link = BytesPeer {
        conn: connect(case, path)?,
        parent: ParentWatch::new(),
        len: case.payload_bytes,
    };
    super::peer_drive(&mut link, case)
}
