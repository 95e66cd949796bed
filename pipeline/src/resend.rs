//! The windows assemble has published and metrics has not yet acknowledged, kept so
//! that a restarted infer process can be sent them again: what makes `--lossless`
//! survive a SIGKILL of infer. Everything the dead process had queued, held in a batch,
//! or answered with a prediction metrics never received is in here; what metrics
//! acknowledged is forgotten (acknowledgements are cumulative, [`Ack`]).
//!
//! A pure component: the assemble stage copies each window in before sending it,
//! feeds it the acknowledgements it receives, and, when a new infer announces itself,
//! sends [`Unanswered::iter`] again with [`crate::ipc::Outlet::resend`]. The bound
//! ([`Unanswered::is_full`]) is backpressure: assemble waits for acknowledgements
//! before it publishes more. Under credits alone ([`Unanswered::counting`]) only that
//! bound is kept, not the windows.
//!
//! Metrics' side is [`Answers`]: which windows it has had an answer for, each counted
//! once in whatever order they come (a restarted infer may get a new window before the
//! ones sent again), and the cumulative acknowledgement that follows from it.
//!
//! [`Ack`]: kigan_wire::msg::Ack

use std::collections::{BTreeSet, VecDeque};

use crate::ipc::Sequenced;

/// Windows kept by default: more than the pipeline holds between assemble and metrics
/// (the windows buffer, a whole infer batch, the predictions buffer), so that the bound
/// throttles nothing in a healthy run. 128 windows are 10 MB.
pub const DEFAULT_CAPACITY: usize = 128;

/// Unacknowledged payloads in the order sent, oldest first: copies of them
/// ([`Unanswered::new`], to send again), or only their sequence numbers
/// ([`Unanswered::counting`], the bound alone: credits).
#[derive(Debug)]
pub struct Unanswered<T: Sequenced> {
    /// The sequence numbers of the unacknowledged payloads, oldest first.
    seqs: VecDeque<u64>,
    /// Their copies, in the same order, where kept.
    kept: VecDeque<Box<T>>,
    copies: bool,
    /// Boxes of acknowledged payloads, reused (no allocation in a steady run).
    spare: Vec<Box<T>>,
    capacity: usize,
    /// Every sequence number below it has been acknowledged.
    answered_below: u64,
}

impl<T: Sequenced> Unanswered<T> {
    /// Keeps at most `capacity` payloads (at least 1).
    pub fn new(capacity: usize) -> Unanswered<T> {
        Unanswered {
            seqs: VecDeque::new(),
            kept: VecDeque::new(),
            copies: true,
            spare: Vec::new(),
            capacity: capacity.max(1),
            answered_below: 0,
        }
    }

    /// Bounds at most `capacity` payloads out (at least 1) without copying them:
    /// [`Unanswered::iter`] yields nothing.
    pub fn counting(capacity: usize) -> Unanswered<T> {
        Unanswered {
            copies: false,
            ..Unanswered::new(capacity)
        }
    }

    /// Keeps a copy of `value`, which must carry the sequence number it is sent with.
    /// The bound is the caller's to respect ([`Unanswered::is_full`]); past it, this
    /// keeps the payload anyway rather than lose it.
    pub fn keep(&mut self, value: &T) {
        self.seqs.push_back(value.seq());
        if self.copies {
            let mut b = self.spare.pop().unwrap_or_else(bytemuck::zeroed_box);
            *b = *value;
            self.kept.push_back(b);
        }
    }

    /// Forgets every payload with a sequence number below `below`; an older
    /// acknowledgement than one seen already changes nothing. Returns how many went.
    pub fn acknowledge(&mut self, below: u64) -> usize {
        self.answered_below = self.answered_below.max(below);
        let mut n = 0;
        while let Some(&front) = self.seqs.front()
            && front < self.answered_below
        {
            self.seqs.pop_front();
            if let Some(b) = self.kept.pop_front() {
                self.spare.push(b);
            }
            n += 1;
        }
        n
    }

    /// Whether no more may be sent before an acknowledgement.
    pub fn is_full(&self) -> bool {
        self.seqs.len() >= self.capacity
    }

    pub fn is_empty(&self) -> bool {
        self.seqs.is_empty()
    }

    pub fn len(&self) -> usize {
        self.seqs.len()
    }

    /// The highest acknowledgement seen.
    pub fn answered_below(&self) -> u64 {
        self.answered_below
    }

    /// The unacknowledged payloads, oldest first (none when [`Unanswered::counting`]).
    pub fn iter(&self) -> impl Iterator<Item = &T> {
        self.kept.iter().map(|b| b.as_ref())
    }
}

/// The windows answered, by sequence number.
#[derive(Debug, Default, Clone)]
pub struct Answers {
    /// Every sequence number below it is answered.
    below: u64,
    /// Answered sequence numbers above `below` (out of order).
    above: BTreeSet<u64>,
}

impl Answers {
    /// Records an answer to window `seq`; false if it had one already (a duplicate).
    pub fn record(&mut self, seq: u64) -> bool {
        if seq < self.below || !self.above.insert(seq) {
            return false;
        }
        while self.above.remove(&self.below) {
            self.below += 1;
        }
        true
    }

    /// The cumulative acknowledgement: every window below it is answered.
    pub fn answered_below(&self) -> u64 {
        self.below
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use kigan_wire::msg::Window;

    fn window(seq: u64) -> Window {
        let mut w: Window = bytemuck::Zeroable::zeroed();
        w.header.seq = seq;
        w.header.frame = seq as u32 * 10;
        w
    }

    fn seqs(u: &Unanswered<Window>) -> Vec<u64> {
        u.iter().map(|w| w.header.seq).collect()
    }

    #[test]
    fn acknowledged_windows_go_and_the_rest_stay_in_order() {
        let mut u = Unanswered::new(4);
        for s in 0..3 {
            u.keep(&window(s));
        }
        assert_eq!(seqs(&u), [0, 1, 2]);
        assert_eq!(u.iter().nth(1).unwrap().header.frame, 10, "copied whole");
        assert_eq!(u.acknowledge(2), 2);
        assert_eq!(seqs(&u), [2]);
        // An older acknowledgement (a late one) changes nothing.
        assert_eq!(u.acknowledge(1), 0);
        assert_eq!(u.answered_below(), 2);
        u.keep(&window(3));
        assert_eq!(seqs(&u), [2, 3]);
        assert_eq!(u.acknowledge(10), 2);
        assert!(u.is_empty());
    }

    #[test]
    fn the_bound_is_the_capacity_and_boxes_are_reused() {
        let mut u = Unanswered::new(2);
        u.keep(&window(0));
        assert!(!u.is_full());
        u.keep(&window(1));
        assert!(u.is_full());
        u.acknowledge(1);
        assert!(!u.is_full());
        assert_eq!(u.spare.len(), 1);
        u.keep(&window(2));
        assert_eq!(u.spare.len(), 0, "the acknowledged box was reused");
        assert_eq!(seqs(&u), [1, 2]);
        assert_eq!(u.len(), 2);
    }

    #[test]
    fn counting_bounds_the_same_without_copies() {
        let mut u = Unanswered::counting(2);
        u.keep(&window(0));
        u.keep(&window(1));
        assert!(u.is_full());
        assert_eq!(u.iter().count(), 0, "nothing copied");
        assert_eq!(u.acknowledge(1), 1);
        assert!(!u.is_full());
        assert_eq!(u.len(), 1);
        assert_eq!(u.acknowledge(5), 1);
        assert!(u.is_empty() && u.spare.is_empty());
    }

    /// A window passed over by infer (rejected, never answered) goes with the next
    /// acknowledgement that covers it.
    #[test]
    fn a_window_never_answered_goes_with_a_later_acknowledgement() {
        let mut u = Unanswered::new(8);
        for s in 5..9 {
            u.keep(&window(s));
        }
        // 5 answered, 6 rejected by infer, 7 answered: metrics acknowledges below 8.
        assert_eq!(u.acknowledge(8), 3);
        assert_eq!(seqs(&u), [8]);
    }

    #[test]
    fn answers_count_each_window_once_in_any_order() {
        let mut a = Answers::default();
        assert!(a.record(0));
        assert!(a.record(1));
        assert_eq!(a.answered_below(), 2);
        // A restarted infer answers 5 before 2..4 come again.
        assert!(a.record(5));
        assert_eq!(a.answered_below(), 2, "3 and 4 are still open");
        assert!(a.record(2));
        assert!(!a.record(1), "answered by the dead process");
        assert!(!a.record(5), "twice");
        assert!(a.record(4));
        assert!(a.record(3));
        assert_eq!(a.answered_below(), 6);
        assert!(a.above.is_empty());
    }
}
