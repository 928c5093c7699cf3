//! What a thread that never yields sees of the machine: the gaps between its consecutive
//! clock reads, and the stalls among them (gaps of at least a threshold) with their times.
//! The stall probe and the deadline-phase calibration both record with it.

use hdrhistogram::Histogram;
use serde::Serialize;

use crate::plumbing::clock::NANOS_PER_SECOND;

/// A stretch of time one probe thread did not run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct Stall {
    /// Start, nanoseconds after the probe started.
    pub start_ns: u64,
    /// How long the thread did not run (ns).
    pub length_ns: u64,
}

/// What one probe thread saw: every gap into a histogram, the stalls (gaps of at least
/// the threshold) with their times, up to a preallocated capacity.
#[derive(Debug)]
pub struct GapRecorder {
    pub(super) origin_ns: u64,
    /// The previous read (none before the first).
    last_ns: Option<u64>,
    threshold_ns: u64,
    pub(super) reads: u64,
    /// Time between the first and the last read, deliberate pauses left out.
    pub(super) observed_ns: u64,
    pub(super) gaps: Histogram<u64>,
    pub(super) stalls: Vec<Stall>,
    stalls_not_kept: u64,
}

impl GapRecorder {
    /// Stall times are given from `origin_ns`; `capacity` stalls are kept with their times,
    /// later ones only counted.
    pub fn new(origin_ns: u64, threshold_ns: u64, capacity: usize) -> Self {
        Self {
            origin_ns,
            last_ns: None,
            threshold_ns,
            reads: 0,
            observed_ns: 0,
            gaps: Histogram::new_with_bounds(1, 3_600 * NANOS_PER_SECOND, 3)
                .expect("valid histogram bounds"),
            stalls: Vec::with_capacity(capacity),
            stalls_not_kept: 0,
        }
    }

    /// One clock read. Allocates nothing once built.
    #[inline]
    pub fn observe(&mut self, now_ns: u64) {
        self.reads += 1;
        let Some(last_ns) = self.last_ns.replace(now_ns) else {
            return;
        };
        let gap = now_ns.saturating_sub(last_ns);
        self.observed_ns += gap;
        // Gaps below 1 ns are two reads of the same clock tick.
        if gap > 0 {
            self.gaps.saturating_record(gap);
        }
        if gap >= self.threshold_ns {
            if self.stalls.len() < self.stalls.capacity() {
                self.stalls.push(Stall {
                    start_ns: last_ns.saturating_sub(self.origin_ns),
                    length_ns: gap,
                });
            } else {
                self.stalls_not_kept += 1;
            }
        }
    }

    /// Forgets the previous read, so that a deliberate pause is not a stall.
    pub fn restart(&mut self) {
        self.last_ns = None;
    }

    /// The kept stalls, in time order (at most the recorder's capacity).
    pub fn stalls(&self) -> &[Stall] {
        &self.stalls
    }

    /// Every stall seen, kept or not.
    pub fn stall_count(&self) -> u64 {
        self.stalls.len() as u64 + self.stalls_not_kept
    }

    /// Total time lost in stalls that were kept.
    pub fn stalled_ns(&self) -> u64 {
        self.stalls.iter().map(|s| s.length_ns).sum()
    }
}
