//! Absolute-deadline pacing for the 100 Hz loop.

use std::ops::RangeInclusive;

use clap::ValueEnum;
use serde::{Deserialize, Serialize};

use crate::plumbing::clock::{monotonic_ns, sleep_until_ns};

/// How the simulator paces ticks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Absolute 100 Hz deadlines on the monotonic clock; a command later than the command
    /// deadline is a miss.
    Realtime,
    /// Step as soon as each command arrives (no wall clock): fast and deterministic.
    Lockstep,
}

impl Mode {
    /// The mode's command-line spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Realtime => "realtime",
            Mode::Lockstep => "lockstep",
        }
    }
}

/// The longest spin window (of either serve loop), microseconds: the longest period the
/// simulator runs (1 s); a window of half the period or more already polls all the time.
pub const MAX_SPIN_WINDOW_US: u64 = 1_000_000;

/// The spin windows either serve loop takes, microseconds.
pub const SPIN_WINDOW_US_RANGE: RangeInclusive<u64> = 0..=MAX_SPIN_WINDOW_US;

/// Wakes up at `start + k * period` for k = 1, 2, ...: the deadlines are computed from the
/// start, never from the previous wake-up, so lateness does not accumulate into drift.
///
/// Each wait sleeps (absolute `clock_nanosleep`) until `spin_window_ns` before the deadline
/// and then spins on the clock, because a sleep alone wakes up tens of microseconds late
/// while the spin reaches the deadline within the clock's read time.
#[derive(Debug, Clone)]
pub struct Pacer {
    period_ns: u64,
    spin_window_ns: u64,
    next_deadline_ns: u64,
}

/// What one [`Pacer::wait`] observed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Wakeup {
    /// The deadline that was waited for.
    pub deadline_ns: u64,
    /// When the wait returned.
    pub woke_ns: u64,
    /// Deadlines skipped because the caller was already past them (an overrun).
    pub skipped: u64,
}

impl Wakeup {
    /// Wake-up minus deadline.
    pub fn lateness_ns(&self) -> u64 {
        self.woke_ns - self.deadline_ns
    }
}

impl Pacer {
    /// A pacer whose first deadline is one period from now.
    pub fn new(period_ns: u64, spin_window_ns: u64) -> Self {
        Self::starting_at(monotonic_ns() + period_ns, period_ns, spin_window_ns)
    }

    /// A pacer whose first deadline is `first_deadline_ns`.
    pub fn starting_at(first_deadline_ns: u64, period_ns: u64, spin_window_ns: u64) -> Self {
        assert!(period_ns > 0, "a pacer needs a positive period");
        Self {
            period_ns,
            spin_window_ns: spin_window_ns.min(period_ns),
            next_deadline_ns: first_deadline_ns,
        }
    }

    /// The deadline the next [`Pacer::wait`] waits for.
    pub fn next_deadline_ns(&self) -> u64 {
        self.next_deadline_ns
    }

    /// Waits for the next deadline. If the caller overran one or more whole periods, the
    /// missed deadlines are skipped (counted in [`Wakeup::skipped`]) and the wait returns at
    /// once with the lateness against the latest deadline that has passed, so the schedule
    /// keeps its phase.
    pub fn wait(&mut self) -> Wakeup {
        self.wait_warming(|| {})
    }

    /// [`Pacer::wait`], calling `warm` between clock reads of the spin phase: the caller
    /// keeps the data its deadline work touches (the loaned sample, the ports) in this
    /// core's cache, since a sleep of most of a period lets other tasks evict it. `warm`
    /// must be short (the deadline is seen at most one `warm` call late) and must not
    /// allocate or block.
    pub fn wait_warming(&mut self, mut warm: impl FnMut()) -> Wakeup {
        let now = monotonic_ns();
        let mut skipped = 0;
        if now > self.next_deadline_ns + self.period_ns {
            skipped = (now - self.next_deadline_ns) / self.period_ns;
            self.next_deadline_ns += skipped * self.period_ns;
        }
        let deadline = self.next_deadline_ns;
        if deadline > now + self.spin_window_ns {
            sleep_until_ns(deadline - self.spin_window_ns);
        }
        let woke_ns = loop {
            let now = monotonic_ns();
            if now >= deadline {
                break now;
            }
            warm();
            core::hint::spin_loop();
        };
        self.next_deadline_ns += self.period_ns;
        Wakeup {
            deadline_ns: deadline,
            woke_ns,
            skipped,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plumbing::clock::spin_until_ns;

    #[test]
    fn deadlines_are_absolute_multiples_of_the_period() {
        let period = 1_000_000;
        let start = monotonic_ns() + period;
        let mut pacer = Pacer::starting_at(start, period, 200_000);
        let mut expected = start;
        for _ in 0..5 {
            let wake = pacer.wait();
            // A loaded machine may delay the caller past whole periods; those are skipped,
            // never shifted.
            expected += wake.skipped * period;
            assert_eq!(wake.deadline_ns, expected);
            assert!(wake.woke_ns >= wake.deadline_ns);
            expected += period;
        }
    }

    #[test]
    fn an_overrun_skips_whole_periods_and_keeps_the_phase() {
        let start = monotonic_ns();
        let mut pacer = Pacer::starting_at(start, 1_000_000, 100_000);
        spin_until_ns(start + 3_500_000);
        let wake = pacer.wait();
        assert!(wake.skipped >= 3, "skipped {}", wake.skipped);
        assert_eq!((wake.deadline_ns - start) % 1_000_000, 0);
        assert_eq!(pacer.next_deadline_ns(), wake.deadline_ns + 1_000_000);
    }
}
