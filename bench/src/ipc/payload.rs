//! What the benchmark sends: the pipeline's payload types (and a bare `u64`, and raw byte
//! slices), how a producer fills one, what a consumer checks before using one, and the
//! field-wise little-endian wire encoding used by the Unix-socket baseline.
//!
//! Every message is filled at full capacity (`agent_count = MAX_AGENTS`, `k = MAX_K`,
//! `pred_len = MAX_PRED`, `obs_len = MAX_OBS`): the worst case, and the case in which the
//! socket encoding (which carries the header and the *valid* entries only) carries as much
//! data as the in-memory struct.

use std::fmt::Debug;

use anyhow::{Result, bail, ensure};
use bytemuck::Pod;
use iceoryx2::prelude::ZeroCopySend;
use kigan_wire::msg::{
    AgentRecord, Frame, Header, LAYOUT_VERSION, MAX_AGENTS, MAX_K, MAX_OBS, MAX_PRED, Prediction,
    Stamps, Window, WindowAgentRecord,
};

/// Smallest raw byte payload: the send stamp (8 B) and the sequence number (8 B).
pub const MIN_RAW_BYTES: usize = 16;

/// A fixed-size payload type the benchmark can move.
pub trait Payload: Copy + Debug + Pod + ZeroCopySend + 'static {
    /// Writes every byte of `*p` as message `seq`, with a zero send stamp. Writing through a
    /// raw pointer lets a producer build the message in a loaned, uninitialised sample.
    ///
    /// # Safety
    ///
    /// `p` must be valid for writes of one `Self` and aligned.
    // SAFETY: an unsafe contract, not an unsafe operation: callers uphold `# Safety`.
    unsafe fn fill(p: *mut Self, seq: u64);
    /// Stores the send stamp (ns, [`kigan_wire::msg::now_ns`] clock).
    fn set_stamp(&mut self, ns: u64);
    /// The send stamp.
    fn stamp(&self) -> u64;
    /// What a consumer does before it uses a received payload: the payload's own header
    /// checks (layout version, counts against capacities), then that it is message `seq` and
    /// that its last valid element holds what [`Payload::fill`] wrote (catches torn, stale or
    /// mis-decoded data without reading the whole payload).
    fn check(&self, seq: u64) -> Result<()>;
    /// Appends the field-wise little-endian encoding (header and valid entries only).
    fn encode(&self, out: &mut Vec<u8>);
    /// Decodes one [`Payload::encode`]d message into a fresh, heap-allocated struct.
    fn decode(buf: &[u8]) -> Result<Box<Self>>;
}

// ---------------------------------------------------------------------------------------
// Wire encoding helpers.

/// Little-endian field writer.
struct Enc<'a>(&'a mut Vec<u8>);

impl Enc<'_> {
    fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    fn u16(&mut self, v: u16) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f32(&mut self, v: f32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn header(&mut self, h: &Header) {
        self.u32(h.layout_version);
        self.u32(h.recording);
        self.u64(h.seq);
        self.u32(h.frame);
        self.u32(h.agent_count);
        self.f64(h.timestamp_ms);
    }
    fn stamps(&mut self, s: &Stamps) {
        self.u64(s.replay_ns);
        self.u64(s.assemble_ns);
        self.u64(s.infer_start_ns);
        self.u64(s.infer_end_ns);
    }
}

/// Bounds-checked little-endian field reader.
struct Dec<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Dec<'a> {
    fn new(buf: &'a [u8]) -> Self {
        Dec { buf, pos: 0 }
    }
    fn take<const N: usize>(&mut self) -> Result<[u8; N]> {
        let Some(bytes) = self.buf.get(self.pos..self.pos + N) else {
            bail!(
                "truncated message: need {N} bytes at offset {} of {}",
                self.pos,
                self.buf.len()
            );
        };
        self.pos += N;
        Ok(bytes.try_into().expect("slice of length N"))
    }
    fn u8(&mut self) -> Result<u8> {
        Ok(self.take::<1>()?[0])
    }
    fn u16(&mut self) -> Result<u16> {
        Ok(u16::from_le_bytes(self.take()?))
    }
    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take()?))
    }
    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take()?))
    }
    fn f32(&mut self) -> Result<f32> {
        Ok(f32::from_le_bytes(self.take()?))
    }
    fn f64(&mut self) -> Result<f64> {
        Ok(f64::from_le_bytes(self.take()?))
    }
    /// Decodes a header and rejects a foreign layout or an agent count over capacity before
    /// any agent is read.
    fn header(&mut self) -> Result<Header> {
        let h = Header {
            layout_version: self.u32()?,
            recording: self.u32()?,
            seq: self.u64()?,
            frame: self.u32()?,
            agent_count: self.u32()?,
            timestamp_ms: self.f64()?,
        };
        ensure!(
            h.layout_version == LAYOUT_VERSION,
            "payload layout version {}, expected {LAYOUT_VERSION}",
            h.layout_version
        );
        ensure!(
            h.agent_count as usize <= MAX_AGENTS,
            "payload claims {} agents, capacity is {MAX_AGENTS}",
            h.agent_count
        );
        Ok(h)
    }
    fn stamps(&mut self) -> Result<Stamps> {
        Ok(Stamps {
            replay_ns: self.u64()?,
            assemble_ns: self.u64()?,
            infer_start_ns: self.u64()?,
            infer_end_ns: self.u64()?,
        })
    }
    fn finish(&self) -> Result<()> {
        ensure!(
            self.pos == self.buf.len(),
            "{} trailing bytes after the message",
            self.buf.len() - self.pos
        );
        Ok(())
    }
}

fn check_seq(h: &Header, seq: u64) -> Result<()> {
    ensure!(
        h.seq == seq,
        "received message #{} while expecting #{seq}",
        h.seq
    );
    Ok(())
}

fn header_for(seq: u64) -> Header {
    Header::new(7, seq, seq as u32, MAX_AGENTS as u32, seq as f64 * 40.0)
}

// ---------------------------------------------------------------------------------------
// u64: iceoryx2's minimal case. The value *is* the send stamp.

impl Payload for u64 {
    // SAFETY: the contract is `Payload::fill`'s; the body writes only through `p`.
    unsafe fn fill(p: *mut Self, _seq: u64) {
        // SAFETY: the caller guarantees `p` is valid for writes and aligned.
        unsafe { p.write(0) }
    }
    fn set_stamp(&mut self, ns: u64) {
        *self = ns;
    }
    fn stamp(&self) -> u64 {
        *self
    }
    fn check(&self, _seq: u64) -> Result<()> {
        ensure!(*self != 0, "u64 message without a send stamp");
        Ok(())
    }
    fn encode(&self, out: &mut Vec<u8>) {
        Enc(out).u64(*self);
    }
    fn decode(buf: &[u8]) -> Result<Box<Self>> {
        let mut d = Dec::new(buf);
        let v = d.u64()?;
        d.finish()?;
        Ok(Box::new(v))
    }
}

// ---------------------------------------------------------------------------------------
// Frame

fn frame_agent(seq: u64, i: usize) -> AgentRecord {
    let base = (seq % 10_000) as f32 * 0.04 + i as f32;
    AgentRecord {
        id: i as u32,
        class: (i % 6) as u8,
        _pad: [0; 3],
        x: base,
        y: -base,
        vx: 1.0 + i as f32 * 0.01,
        vy: -0.5,
        ax: 0.1,
        ay: -0.1,
        length: 4.5,
        width: 1.8,
    }
}

impl Payload for Frame {
    // SAFETY: the contract is `Payload::fill`'s; the body writes only through `p`.
    unsafe fn fill(p: *mut Self, seq: u64) {
        // Every field (padding arrays included, and `Frame` has no implicit padding: it is
        // `Pod`) is written exactly once through raw places; no reference to uninitialised
        // memory is formed.
        // SAFETY: the caller guarantees `p` is valid for writes and aligned.
        unsafe {
            (&raw mut (*p).header).write(header_for(seq));
            (&raw mut (*p).stamps).write(Stamps::default());
            (&raw mut (*p).phase).write((seq % 8) as u8);
            (&raw mut (*p).end_of_stream).write(0);
            (&raw mut (*p)._pad).write([0; 6]);
            let agents = (&raw mut (*p).agents).cast::<AgentRecord>();
            for i in 0..MAX_AGENTS {
                agents.add(i).write(frame_agent(seq, i));
            }
        }
    }
    fn set_stamp(&mut self, ns: u64) {
        self.stamps.replay_ns = ns;
    }
    fn stamp(&self) -> u64 {
        self.stamps.replay_ns
    }
    fn check(&self, seq: u64) -> Result<()> {
        let agents = self.agents()?;
        check_seq(&self.header, seq)?;
        let n = agents.len();
        ensure!(n > 0, "frame without agents");
        ensure!(
            agents[n - 1] == frame_agent(seq, n - 1),
            "frame #{seq}: last agent corrupt"
        );
        Ok(())
    }
    fn encode(&self, out: &mut Vec<u8>) {
        let n = (self.header.agent_count as usize).min(MAX_AGENTS);
        out.reserve(64 + 2 + n * 37);
        let mut e = Enc(out);
        e.header(&self.header);
        e.stamps(&self.stamps);
        e.u8(self.phase);
        e.u8(self.end_of_stream);
        for a in &self.agents[..n] {
            e.u32(a.id);
            e.u8(a.class);
            for v in [a.x, a.y, a.vx, a.vy, a.ax, a.ay, a.length, a.width] {
                e.f32(v);
            }
        }
    }
    fn decode(buf: &[u8]) -> Result<Box<Self>> {
        let mut d = Dec::new(buf);
        let header = d.header()?;
        let mut f: Box<Frame> = bytemuck::zeroed_box();
        f.header = header;
        f.stamps = d.stamps()?;
        f.phase = d.u8()?;
        f.end_of_stream = d.u8()?;
        for a in &mut f.agents[..header.agent_count as usize] {
            a.id = d.u32()?;
            a.class = d.u8()?;
            a.x = d.f32()?;
            a.y = d.f32()?;
            a.vx = d.f32()?;
            a.vy = d.f32()?;
            a.ax = d.f32()?;
            a.ay = d.f32()?;
            a.length = d.f32()?;
            a.width = d.f32()?;
        }
        d.finish()?;
        Ok(f)
    }
}

// ---------------------------------------------------------------------------------------
// Window

fn window_agent(seq: u64, i: usize) -> WindowAgentRecord {
    let base = (seq % 10_000) as f32 * 0.04 + i as f32;
    let mut obs = [[0.0f32; 6]; MAX_OBS];
    for (t, o) in obs.iter_mut().enumerate() {
        let x = base + t as f32 * 0.4;
        *o = [x, -x, 1.0, -0.5, 0.1, -0.1];
    }
    WindowAgentRecord {
        id: i as u32,
        class: (i % 6) as u8,
        _pad: [0; 3],
        length: 4.5,
        width: 1.8,
        obs,
    }
}

impl Payload for Window {
    // SAFETY: the contract is `Payload::fill`'s; the body writes only through `p`.
    unsafe fn fill(p: *mut Self, seq: u64) {
        // SAFETY: as for `Frame::fill`: every field written once through raw places.
        unsafe {
            (&raw mut (*p).header).write(header_for(seq));
            (&raw mut (*p).stamps).write(Stamps::default());
            (&raw mut (*p).obs_len).write(MAX_OBS as u16);
            (&raw mut (*p).part).write(0);
            (&raw mut (*p).parts).write(1);
            (&raw mut (*p).end_of_stream).write(0);
            (&raw mut (*p)._pad).write(0);
            (&raw mut (*p).phases).write(std::array::from_fn(|t| ((seq as usize + t) % 8) as u8));
            (&raw mut (*p)._pad2).write([0; 4]);
            let agents = (&raw mut (*p).agents).cast::<WindowAgentRecord>();
            for i in 0..MAX_AGENTS {
                agents.add(i).write(window_agent(seq, i));
            }
        }
    }
    fn set_stamp(&mut self, ns: u64) {
        self.stamps.assemble_ns = ns;
    }
    fn stamp(&self) -> u64 {
        self.stamps.assemble_ns
    }
    fn check(&self, seq: u64) -> Result<()> {
        let agents = self.agents()?;
        check_seq(&self.header, seq)?;
        let n = agents.len();
        ensure!(n > 0, "window without agents");
        ensure!(
            bytemuck::bytes_of(&agents[n - 1]) == bytemuck::bytes_of(&window_agent(seq, n - 1)),
            "window #{seq}: last agent corrupt"
        );
        Ok(())
    }
    fn encode(&self, out: &mut Vec<u8>) {
        let n = (self.header.agent_count as usize).min(MAX_AGENTS);
        let obs_len = (self.obs_len as usize).min(MAX_OBS);
        out.reserve(64 + 7 + obs_len + n * (13 + obs_len * 24));
        let mut e = Enc(out);
        e.header(&self.header);
        e.stamps(&self.stamps);
        e.u16(self.obs_len);
        e.u16(self.part);
        e.u16(self.parts);
        e.u8(self.end_of_stream);
        for &ph in &self.phases[..obs_len] {
            e.u8(ph);
        }
        for a in &self.agents[..n] {
            e.u32(a.id);
            e.u8(a.class);
            e.f32(a.length);
            e.f32(a.width);
            for step in &a.obs[..obs_len] {
                for &v in step {
                    e.f32(v);
                }
            }
        }
    }
    fn decode(buf: &[u8]) -> Result<Box<Self>> {
        let mut d = Dec::new(buf);
        let header = d.header()?;
        let mut w: Box<Window> = bytemuck::zeroed_box();
        w.header = header;
        w.stamps = d.stamps()?;
        w.obs_len = d.u16()?;
        let obs_len = w.obs_len as usize;
        ensure!(
            obs_len <= MAX_OBS,
            "window claims {obs_len} observed steps, capacity is {MAX_OBS}"
        );
        w.part = d.u16()?;
        w.parts = d.u16()?;
        w.end_of_stream = d.u8()?;
        for t in 0..obs_len {
            w.phases[t] = d.u8()?;
        }
        for a in &mut w.agents[..header.agent_count as usize] {
            a.id = d.u32()?;
            a.class = d.u8()?;
            a.length = d.f32()?;
            a.width = d.f32()?;
            for step in &mut a.obs[..obs_len] {
                for v in step {
                    *v = d.f32()?;
                }
            }
        }
        d.finish()?;
        Ok(w)
    }
}

// ---------------------------------------------------------------------------------------
// Prediction

fn prediction_position(seq: u64, s: usize, a: usize, t: usize) -> [f32; 2] {
    let x = (seq % 10_000) as f32 * 0.04 + a as f32 + t as f32 * 0.4;
    [x + s as f32 * 0.01, -x]
}

impl Payload for Prediction {
    // SAFETY: the contract is `Payload::fill`'s; the body writes only through `p`.
    unsafe fn fill(p: *mut Self, seq: u64) {
        // As for `Frame::fill`: every field written once through raw places; the positions
        // array is `MAX_K * MAX_AGENTS * MAX_PRED` contiguous `[f32; 2]`, written in memory
        // order.
        // SAFETY: the caller guarantees `p` is valid for writes and aligned.
        unsafe {
            (&raw mut (*p).header).write(header_for(seq));
            (&raw mut (*p).stamps).write(Stamps::default());
            (&raw mut (*p).model_version).write(1);
            (&raw mut (*p).k).write(MAX_K as u16);
            (&raw mut (*p).pred_len).write(MAX_PRED as u16);
            (&raw mut (*p).part).write(0);
            (&raw mut (*p).parts).write(1);
            (&raw mut (*p).ids).write(std::array::from_fn(|i| i as u32));
            (&raw mut (*p).classes).write(std::array::from_fn(|i| (i % 6) as u8));
            let pos = (&raw mut (*p).positions).cast::<[f32; 2]>();
            let mut idx = 0;
            for s in 0..MAX_K {
                for a in 0..MAX_AGENTS {
                    for t in 0..MAX_PRED {
                        pos.add(idx).write(prediction_position(seq, s, a, t));
                        idx += 1;
                    }
                }
            }
        }
    }
    fn set_stamp(&mut self, ns: u64) {
        self.stamps.infer_end_ns = ns;
    }
    fn stamp(&self) -> u64 {
        self.stamps.infer_end_ns
    }
    fn check(&self, seq: u64) -> Result<()> {
        let (n, k, pred_len) = self.checked_dims()?;
        check_seq(&self.header, seq)?;
        ensure!(n > 0, "prediction without agents");
        let (s, a, t) = (k - 1, n - 1, pred_len - 1);
        ensure!(
            self.ids[a] == a as u32 && self.positions[s][a][t] == prediction_position(seq, s, a, t),
            "prediction #{seq}: last position corrupt"
        );
        Ok(())
    }
    fn encode(&self, out: &mut Vec<u8>) {
        let n = (self.header.agent_count as usize).min(MAX_AGENTS);
        let k = (self.k as usize).min(MAX_K);
        let pred_len = (self.pred_len as usize).min(MAX_PRED);
        out.reserve(64 + 16 + n * 5 + k * n * pred_len * 8);
        let mut e = Enc(out);
        e.header(&self.header);
        e.stamps(&self.stamps);
        e.u64(self.model_version);
        e.u16(self.k);
        e.u16(self.pred_len);
        e.u16(self.part);
        e.u16(self.parts);
        for &id in &self.ids[..n] {
            e.u32(id);
        }
        for &c in &self.classes[..n] {
            e.u8(c);
        }
        for sample in &self.positions[..k] {
            for agent in &sample[..n] {
                for &[x, y] in &agent[..pred_len] {
                    e.f32(x);
                    e.f32(y);
                }
            }
        }
    }
    fn decode(buf: &[u8]) -> Result<Box<Self>> {
        let mut d = Dec::new(buf);
        let header = d.header()?;
        let n = header.agent_count as usize;
        let mut p: Box<Prediction> = bytemuck::zeroed_box();
        p.header = header;
        p.stamps = d.stamps()?;
        p.model_version = d.u64()?;
        p.k = d.u16()?;
        p.pred_len = d.u16()?;
        p.part = d.u16()?;
        p.parts = d.u16()?;
        let (k, pred_len) = (p.k as usize, p.pred_len as usize);
        ensure!(
            k <= MAX_K,
            "prediction claims {k} samples, capacity is {MAX_K}"
        );
        ensure!(
            pred_len <= MAX_PRED,
            "prediction claims {pred_len} steps, capacity is {MAX_PRED}"
        );
        for id in &mut p.ids[..n] {
            *id = d.u32()?;
        }
        for c in &mut p.classes[..n] {
            *c = d.u8()?;
        }
        for sample in &mut p.positions[..k] {
            for agent in &mut sample[..n] {
                for xy in &mut agent[..pred_len] {
                    *xy = [d.f32()?, d.f32()?];
                }
            }
        }
        d.finish()?;
        Ok(p)
    }
}

// ---------------------------------------------------------------------------------------
// Raw bytes: [stamp u64 LE][seq u64 LE][fill byte = seq as u8 ...]. "Encoding" a raw byte
// payload for the socket is the identity: it is sent as is behind a length prefix.

/// Fills `len` bytes at `p` as message `seq`, with a zero stamp.
///
/// # Safety
///
/// `p` must be valid for writes of `len >= MIN_RAW_BYTES` bytes.
// SAFETY: an unsafe fn only for its `# Safety` contract; the body checks it in debug.
pub unsafe fn fill_bytes(p: *mut u8, len: usize, seq: u64) {
    debug_assert!(len >= MIN_RAW_BYTES);
    // SAFETY: the caller guarantees `len` writable bytes at `p`.
    unsafe {
        p.cast::<[u8; 8]>().write_unaligned([0; 8]);
        p.add(8)
            .cast::<[u8; 8]>()
            .write_unaligned(seq.to_le_bytes());
        p.add(MIN_RAW_BYTES)
            .write_bytes(seq as u8, len - MIN_RAW_BYTES);
    }
}

pub fn set_stamp_bytes(b: &mut [u8], ns: u64) {
    b[..8].copy_from_slice(&ns.to_le_bytes());
}

pub fn stamp_bytes(b: &[u8]) -> u64 {
    u64::from_le_bytes(b[..8].try_into().expect("8 bytes"))
}

/// The consumer's check of a raw byte message: length, sequence number, last byte.
pub fn check_bytes(b: &[u8], len: usize, seq: u64) -> Result<()> {
    ensure!(
        b.len() == len,
        "raw message of {} bytes, expected {len}",
        b.len()
    );
    let got = u64::from_le_bytes(b[8..16].try_into().expect("8 bytes"));
    ensure!(
        got == seq,
        "received raw message #{got} while expecting #{seq}"
    );
    ensure!(
        len == MIN_RAW_BYTES || b[len - 1] == seq as u8,
        "raw message #{seq}: last byte corrupt"
    );
    Ok(())
}

/// A zeroed heap box of a payload, for producers that build in a local buffer.
pub fn local_box<P: Payload>() -> Box<P> {
    bytemuck::zeroed_box()
}

/// Fills a local (initialised) payload.
pub fn fill_local<P: Payload>(b: &mut P, seq: u64) {
    // SAFETY: `b` is a valid, aligned, exclusive reference.
    unsafe { P::fill(b, seq) }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn roundtrip<P: Payload>(has_seq: bool) {
        let mut p = local_box::<P>();
        fill_local(&mut *p, 12_345);
        p.set_stamp(987_654_321);
        p.check(12_345).unwrap();
        if has_seq {
            assert!(p.check(12_346).is_err(), "wrong sequence number accepted");
        }
        let mut buf = Vec::new();
        p.encode(&mut buf);
        let q = P::decode(&buf).unwrap();
        assert_eq!(bytemuck::bytes_of(&*p), bytemuck::bytes_of(&*q));
        assert_eq!(q.stamp(), 987_654_321);
        q.check(12_345).unwrap();
        assert!(P::decode(&buf[..buf.len() - 1]).is_err(), "truncated");
        buf.push(0);
        assert!(P::decode(&buf).is_err(), "trailing byte");
    }

    #[test]
    fn encodings_roundtrip() {
        roundtrip::<u64>(false);
        roundtrip::<Frame>(true);
        roundtrip::<Window>(true);
        roundtrip::<Prediction>(true);
    }

    #[test]
    fn encoding_carries_valid_agents_only() {
        let mut f = local_box::<Frame>();
        fill_local(&mut *f, 1);
        f.header.agent_count = 3;
        let mut buf = Vec::new();
        f.encode(&mut buf);
        assert_eq!(buf.len(), 64 + 2 + 3 * 37);
        // an agent count over capacity is rejected before any agent is read
        let mut bad = buf.clone();
        bad[20..24].copy_from_slice(&(MAX_AGENTS as u32 + 1).to_le_bytes());
        assert!(Frame::decode(&bad).is_err());
    }

    #[test]
    fn raw_bytes() {
        let mut b = vec![0u8; 100];
        // SAFETY: 100 writable bytes.
        unsafe { fill_bytes(b.as_mut_ptr(), 100, 258) };
        set_stamp_bytes(&mut b, 5);
        assert_eq!(stamp_bytes(&b), 5);
        check_bytes(&b, 100, 258).unwrap();
        assert!(check_bytes(&b, 100, 259).is_err());
        b[99] ^= 1;
        assert!(check_bytes(&b, 100, 258).is_err());
    }
}
