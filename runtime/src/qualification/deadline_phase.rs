//! Where on the clock to put the loop's deadlines: away from the periodic stalls.
//!
//! A spinning thread on this project's VM loses its core ~380 times a second for a median
//! 35 us (`rally probe`), and most of those stalls are periodic: the guest's timer tick
//! (250 Hz, every CPU at the same moment, on the same CLOCK_MONOTONIC the loop paces by) and
//! host work at a fixed rate. A deadline grid started at an arbitrary moment lands in them
//! in some runs and not in others, which is why tick lateness p99 swung from 0.2 to 140 us
//! between otherwise identical runs. Folding the stalls seen while spinning onto one control
//! period shows where in the period they fall; the deadlines then go where the fewest came
//! within [`GUARD_NS`] (on a quiet machine: the middle of the longest stall-free stretch).
//!
//! Periodic stalls on the guest's own clock stay where they are; host stalls on the host's
//! clock drift slowly against it (a few microseconds per second here), so they still cross
//! the deadlines now and then. Random interrupts are not avoided by any phase.

use serde::Serialize;

use crate::plumbing::clock::monotonic_ns;
use crate::qualification::gaps::{GapRecorder, Stall};

/// Resolution of the folded stall map.
pub const PHASE_BIN_NS: u64 = 10_000;

/// How far on either side of a deadline the loop's work reaches: the rehearsal before it,
/// the exchange and the step after it, with a margin.
pub const GUARD_NS: u64 = 100_000;

/// Gaps between two clock reads of at least this long count as stalls while calibrating.
pub const CALIBRATION_THRESHOLD_NS: u64 = 10_000;

/// Most stalls kept while calibrating (~380 per second expected here).
const CALIBRATION_CAPACITY: usize = 16_384;

/// The chosen phase and what it was chosen from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PhaseChoice {
    /// Deadlines fall at `phase_ns` modulo the period on CLOCK_MONOTONIC.
    pub phase_ns: u64,
    /// Stall hits (stalls x bins of [`PHASE_BIN_NS`]) within [`GUARD_NS`] of `phase_ns`
    /// during the calibration: 0 when a stall-free stretch of twice the guard exists.
    pub stalls_near: u64,
    /// Stalls seen while calibrating.
    pub stalls: u64,
}

/// Stalls folded onto one period: per bin of [`PHASE_BIN_NS`], how many stalls covered it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FoldedStalls {
    period_ns: u64,
    bins: Vec<u32>,
    stalls: u64,
}

impl FoldedStalls {
    /// An empty map of one `period_ns` (at least two bins; a last partial bin counts whole).
    pub fn new(period_ns: u64) -> Self {
        assert!(
            period_ns >= 2 * PHASE_BIN_NS,
            "the period must span at least two {PHASE_BIN_NS} ns bins"
        );
        Self {
            period_ns,
            bins: vec![0; period_ns.div_ceil(PHASE_BIN_NS) as usize],
            stalls: 0,
        }
    }

    /// Adds one stall starting at `start_ns` on the clock the deadlines use.
    pub fn add(&mut self, start_ns: u64, length_ns: u64) {
        self.stalls += 1;
        let bins = self.bins.len() as u64;
        let phase = start_ns % self.period_ns;
        let first = phase / PHASE_BIN_NS;
        // A stall longer than the period covers every bin once.
        let covered = ((phase % PHASE_BIN_NS + length_ns) / PHASE_BIN_NS + 1).min(bins);
        for bin in first..first + covered {
            self.bins[(bin % bins) as usize] += 1;
        }
    }

    /// The phase whose neighbourhood (+-[`GUARD_NS`]) the fewest stalls touched: the middle
    /// of the longest (circular) run of such phases.
    ///
    /// Counting within a guard rather than asking for a bin no stall touched keeps the
    /// choice meaningful on a busy machine, where random stalls touch most bins once or
    /// twice while a periodic source touches the same bins in every period.
    pub fn quietest_phase(&self) -> PhaseChoice {
        let near = self.near_counts();
        let fewest = *near.iter().min().expect("at least two bins");
        let (start, len) = longest_circular_run(&near, fewest);
        PhaseChoice {
            phase_ns: ((2 * start + len) as u64 * PHASE_BIN_NS / 2) % self.period_ns,
            stalls_near: fewest,
            stalls: self.stalls,
        }
    }
}

impl FoldedStalls {
    /// Per bin, the counts of every bin within [`GUARD_NS`] of it (circularly).
    fn near_counts(&self) -> Vec<u64> {
        let n = self.bins.len();
        let guard = (GUARD_NS / PHASE_BIN_NS) as usize;
        // Offset by whole periods so that `b - guard` never goes below zero.
        let offset = n * (guard / n + 1) - guard;
        (0..n)
            .map(|b| {
                (0..=2 * guard)
                    .map(|j| u64::from(self.bins[(b + offset + j) % n]))
                    .sum()
            })
            .collect()
    }
}

/// Start and length of the longest circular run of `values` equal to `target` (which must
/// occur). A run covering everything starts at 0.
fn longest_circular_run(values: &[u64], target: u64) -> (usize, usize) {
    let n = values.len();
    let Some(other) = values.iter().position(|&v| v != target) else {
        return (0, n);
    };
    // Walk once around, starting after a bin off the target so that no run is split.
    let mut best = (0, 0);
    let mut run_start = None;
    for step in 1..=n {
        let bin = (other + step) % n;
        match (values[bin] == target, run_start) {
            (true, None) => run_start = Some(step),
            (false, Some(start)) => {
                if step - start > best.1 {
                    best = ((other + start) % n, step - start);
                }
                run_start = None;
            }
            _ => {}
        }
    }
    best
}

/// How strongly stall starts cluster at one phase of a period.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct PhaseConcentration {
    /// The period (us).
    pub period_us: f64,
    /// The phase (on CLOCK_MONOTONIC, modulo the period) with the most stall starts within
    /// [`GUARD_NS`].
    pub peak_phase_us: f64,
    /// Their share of all stalls (1/period x 200 us for stalls at random moments).
    pub share_near_peak: f64,
}

/// Where the starts of `stalls` (relative to `origin_ns`) cluster modulo `period_ns`.
pub fn concentration(stalls: &[Stall], origin_ns: u64, period_ns: u64) -> PhaseConcentration {
    let mut starts = FoldedStalls::new(period_ns);
    for stall in stalls {
        // A start, not the stretch the stall covers.
        starts.add(origin_ns + stall.start_ns, 0);
    }
    let (peak, most) = starts
        .near_counts()
        .into_iter()
        .enumerate()
        .max_by_key(|&(b, near)| (near, std::cmp::Reverse(b)))
        .expect("at least two bins");
    PhaseConcentration {
        period_us: period_ns as f64 / 1e3,
        peak_phase_us: ((2 * peak + 1) as u64 * PHASE_BIN_NS / 2) as f64 / 1e3,
        share_near_peak: if stalls.is_empty() {
            0.0
        } else {
            most.min(stalls.len() as u64) as f64 / stalls.len() as f64
        },
    }
}

/// Folds `stalls` (start times relative to `origin_ns` on CLOCK_MONOTONIC) onto `period_ns`.
pub fn fold(stalls: &[Stall], origin_ns: u64, period_ns: u64) -> FoldedStalls {
    let mut folded = FoldedStalls::new(period_ns);
    for stall in stalls {
        folded.add(origin_ns + stall.start_ns, stall.length_ns);
    }
    folded
}

/// Spins on the calling thread for `duration_ns`, recording its stalls, and returns the
/// quietest phase of `period_ns`. Call it on the thread and core that will run the loop,
/// with its scheduling already applied.
pub fn calibrate(period_ns: u64, duration_ns: u64) -> PhaseChoice {
    let origin = monotonic_ns();
    let mut recorder = GapRecorder::new(origin, CALIBRATION_THRESHOLD_NS, CALIBRATION_CAPACITY);
    loop {
        let now = monotonic_ns();
        recorder.observe(now);
        if now >= origin + duration_ns {
            break;
        }
        core::hint::spin_loop();
    }
    let mut choice = fold(recorder.stalls(), origin, period_ns).quietest_phase();
    choice.stalls = recorder.stall_count();
    choice
}

/// The first deadline at least one period after `now_ns` that falls on `phase_ns`.
pub fn first_deadline_on_phase(now_ns: u64, period_ns: u64, phase_ns: u64) -> u64 {
    let earliest = now_ns + period_ns;
    let offset = (phase_ns % period_ns + period_ns - earliest % period_ns) % period_ns;
    earliest + offset
}

#[cfg(test)]
mod tests {
    use super::*;

    const PERIOD: u64 = 10_000_000;

    /// Circular distance from `phase` to the nearest multiple of `every` shifted by `at`.
    fn distance_to(phase: u64, at: u64, every: u64) -> u64 {
        let d = (phase + every - at % every) % every;
        d.min(every - d)
    }

    #[test]
    fn ticks_every_4_ms_put_the_deadlines_midway_between_their_folded_images() {
        // 250 Hz ticks of 35 us at 1.3 ms mod 4 ms, for 200 ms: folded on 10 ms they fall
        // every 2 ms, so the best phase is ~1 ms from them.
        let mut folded = FoldedStalls::new(PERIOD);
        for k in 0..50 {
            folded.add(1_000_000_000 + 1_300_000 + k * 4_000_000, 35_000);
        }
        let choice = folded.quietest_phase();
        assert_eq!((choice.stalls, choice.stalls_near), (50, 0));
        assert!(
            distance_to(choice.phase_ns, 1_300_000, 2_000_000) >= 950_000,
            "{choice:?}"
        );
    }

    #[test]
    fn a_second_periodic_source_narrows_the_choice_to_the_longest_gap() {
        let mut folded = FoldedStalls::new(PERIOD);
        for k in 0..50 {
            folded.add(k * 4_000_000, 30_000);
            // Host work every 2 ms at 0.5 ms mod 2 ms.
            folded.add(500_000 + k * 2_000_000, 30_000);
        }
        let choice = folded.quietest_phase();
        // Quiet stretches are [0.54, 2.0) and [0.04, 0.5) mod 2 ms: the long one wins.
        let within = choice.phase_ns % 2_000_000;
        assert!((1_200_000..1_350_000).contains(&within), "{choice:?}");
        assert_eq!(choice.stalls_near, 0);
    }

    #[test]
    fn random_stalls_everywhere_do_not_hide_a_periodic_source() {
        // 20 periods; a tick every 2 ms (folded) in every period, and random stalls that
        // touch every bin about once.
        let mut folded = FoldedStalls::new(PERIOD);
        let mut state = 0x2545_f491_4f6c_dd1du64;
        for period in 0..20u64 {
            for tick in 0..5 {
                folded.add(period * PERIOD + 700_000 + tick * 2_000_000, 35_000);
            }
            for _ in 0..50 {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                folded.add(period * PERIOD + state % PERIOD, 20_000);
            }
        }
        let choice = folded.quietest_phase();
        assert!(choice.stalls_near > 0, "random stalls reach every phase");
        assert!(
            distance_to(choice.phase_ns, 700_000, 2_000_000) >= 150_000,
            "{choice:?}"
        );
    }

    #[test]
    fn a_quiet_stretch_across_the_period_boundary_is_found_whole() {
        let mut folded = FoldedStalls::new(PERIOD);
        // One stall source at 3 ms mod 10 ms only: the quiet stretch wraps around 0.
        for k in 0..20 {
            folded.add(3_000_000 + k * PERIOD, 40_000);
        }
        let choice = folded.quietest_phase();
        assert!(
            distance_to(choice.phase_ns, 3_000_000, PERIOD) >= 4_900_000,
            "{choice:?}"
        );
    }

    #[test]
    fn stalls_at_one_phase_of_4_ms_concentrate_there_and_random_ones_do_not() {
        let origin = 7_000_000_123;
        let ticks: Vec<Stall> = (0..100)
            .map(|k| Stall {
                start_ns: 2_500_000 + k * 4_000_000 - origin % 4_000_000 + 4_000_000,
                length_ns: 30_000,
            })
            .collect();
        let at_4ms = concentration(&ticks, origin, 4_000_000);
        assert_eq!(at_4ms.share_near_peak, 1.0);
        assert!(
            (at_4ms.peak_phase_us - 2_500.0).abs() <= 100.0,
            "{at_4ms:?}"
        );
        // Modulo 3.3 ms the same stalls spread over 33 phases 100 us apart.
        assert!(concentration(&ticks, origin, 3_300_000).share_near_peak < 0.2);
        assert_eq!(concentration(&[], origin, 4_000_000).share_near_peak, 0.0);
    }

    #[test]
    fn without_stalls_any_phase_will_do() {
        let choice = FoldedStalls::new(PERIOD).quietest_phase();
        assert_eq!((choice.stalls, choice.stalls_near), (0, 0));
        assert!(choice.phase_ns < PERIOD);
    }

    #[test]
    fn a_period_that_is_not_a_whole_number_of_bins_folds_by_the_period() {
        let period = 305_000;
        let mut folded = FoldedStalls::new(period);
        assert_eq!(folded.bins.len(), 31);
        for k in 0..30 {
            folded.add(20_000 + k * period, 15_000);
        }
        // Always the same phase: bins 2 and 3 only.
        assert_eq!(folded.bins.iter().filter(|&&c| c > 0).count(), 2);
        assert_eq!((folded.bins[2], folded.bins[3]), (30, 30));
        let choice = folded.quietest_phase();
        assert!(choice.phase_ns < period, "{choice:?}");
        assert!(
            distance_to(choice.phase_ns, 25_000, period) >= 100_000,
            "{choice:?}"
        );
    }

    #[test]
    fn a_stall_longer_than_the_period_covers_each_bin_once() {
        let mut folded = FoldedStalls::new(100_000);
        folded.add(5_000, 1_000_000);
        assert!(folded.bins.iter().all(|&c| c == 1), "{:?}", folded.bins);
    }

    #[test]
    fn the_first_deadline_is_on_the_phase_and_at_least_a_period_away() {
        for now in [0, 1, 9_999_999, 10_000_000, 123_456_789_012] {
            for phase in [0, 1_000_000, 9_999_999] {
                let first = first_deadline_on_phase(now, PERIOD, phase);
                assert_eq!(first % PERIOD, phase, "now {now} phase {phase}");
                assert!(first >= now + PERIOD && first < now + 2 * PERIOD);
            }
        }
    }

    #[test]
    fn calibration_spins_for_its_duration_and_returns_a_phase_within_the_period() {
        let started = monotonic_ns();
        let choice = calibrate(PERIOD, 20_000_000);
        assert!(monotonic_ns() - started >= 20_000_000);
        assert!(choice.phase_ns < PERIOD);
    }
}
