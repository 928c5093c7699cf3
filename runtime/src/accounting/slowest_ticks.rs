//! The slowest answered ticks of a run and where their time went. The percentiles say how
//! long the tail is; these say what it is made of: a slow tick whose time is all
//! observation -> policy while the simulator woke on time is the policy's core stalled (or
//! its wake-up late), one spread over every phase is a slow machine, one at an episode's
//! first tick is the policy's reset path.

use serde::{Deserialize, Serialize};

/// How many of the slowest ticks a run keeps: enough that a 30 s `rally bench` loop's p99
/// (its 30th slowest tick) and its neighbours are among them.
pub const SLOWEST_KEPT: usize = 64;

/// One answered tick's latencies, nanoseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SlowTick {
    /// The tick's sequence number.
    pub tick: u64,
    /// Its index in its episode (0: the episode's first observation).
    pub tick_in_episode: u64,
    /// Observation publish -> command receive.
    pub end_to_end_ns: u64,
    /// Observation publish -> policy receive.
    pub observation_to_policy_ns: u64,
    /// Policy receive -> command publish.
    pub inference_ns: u64,
    /// Command publish -> simulator receive.
    pub command_to_simulator_ns: u64,
    /// Realtime: the simulator's wake-up minus the tick's deadline (0 in lockstep).
    pub tick_lateness_ns: u64,
}

/// The [`SLOWEST_KEPT`] ticks with the longest end-to-end time offered so far. Offering is
/// allocation-free and, once full, one comparison for a tick faster than all kept ones.
#[derive(Debug, Clone)]
pub struct SlowestTicks {
    kept: [SlowTick; SLOWEST_KEPT],
    len: usize,
    /// Index of the fastest kept tick (the one a slower offer replaces), once full.
    fastest: usize,
}

impl Default for SlowestTicks {
    fn default() -> Self {
        Self {
            kept: [SlowTick::default(); SLOWEST_KEPT],
            len: 0,
            fastest: 0,
        }
    }
}

impl SlowestTicks {
    /// Keeps `tick` if it is among the slowest so far.
    #[inline]
    pub fn offer(&mut self, tick: SlowTick) {
        if self.len < SLOWEST_KEPT {
            self.kept[self.len] = tick;
            self.len += 1;
            if self.len == SLOWEST_KEPT {
                self.fastest = self.index_of_fastest();
            }
        } else if tick.end_to_end_ns > self.kept[self.fastest].end_to_end_ns {
            self.kept[self.fastest] = tick;
            self.fastest = self.index_of_fastest();
        }
    }

    fn index_of_fastest(&self) -> usize {
        (0..self.len)
            .min_by_key(|&i| self.kept[i].end_to_end_ns)
            .unwrap_or(0)
    }

    /// The kept ticks, slowest first (equal times: earlier tick first).
    pub fn slowest_first(&self) -> Vec<SlowTick> {
        let mut ticks = self.kept[..self.len].to_vec();
        ticks.sort_by(|a, b| {
            b.end_to_end_ns
                .cmp(&a.end_to_end_ns)
                .then(a.tick.cmp(&b.tick))
        });
        ticks
    }
}

/// A table of `ticks` in microseconds, for the run summary.
pub fn slowest_ticks_table(ticks: &[SlowTick]) -> String {
    let us = |ns: u64| ns as f64 / 1000.0;
    let mut text = format!(
        "{:<20} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}\n",
        "slowest ticks (us)", "in ep.", "e2e", "obs->pol", "inference", "cmd->sim", "woke late"
    );
    for tick in ticks {
        text.push_str(&format!(
            "{:<20} {:>9} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>9.2}\n",
            format!("tick {}", tick.tick),
            tick.tick_in_episode,
            us(tick.end_to_end_ns),
            us(tick.observation_to_policy_ns),
            us(tick.inference_ns),
            us(tick.command_to_simulator_ns),
            us(tick.tick_lateness_ns),
        ));
    }
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tick(tick: u64, end_to_end_ns: u64) -> SlowTick {
        SlowTick {
            tick,
            end_to_end_ns,
            ..SlowTick::default()
        }
    }

    #[test]
    fn keeps_exactly_the_slowest_ticks_slowest_first() {
        let mut slowest = SlowestTicks::default();
        // A deterministic shuffle of 1..=1000 us.
        let times: Vec<u64> = (0..1000u64).map(|i| (i * 617) % 1000 + 1).collect();
        for (index, &t) in times.iter().enumerate() {
            slowest.offer(tick(index as u64, t * 1000));
        }
        let kept: Vec<u64> = slowest
            .slowest_first()
            .iter()
            .map(|t| t.end_to_end_ns / 1000)
            .collect();
        let expected: Vec<u64> = (0..SLOWEST_KEPT as u64).map(|i| 1000 - i).collect();
        assert_eq!(kept, expected);
        for kept in slowest.slowest_first() {
            assert_eq!(times[kept.tick as usize] * 1000, kept.end_to_end_ns);
        }
    }

    #[test]
    fn a_short_run_keeps_every_tick_and_ties_keep_the_first() {
        let mut slowest = SlowestTicks::default();
        for i in 0..5 {
            slowest.offer(tick(i, 10 + i % 2));
        }
        let ticks: Vec<u64> = slowest.slowest_first().iter().map(|t| t.tick).collect();
        assert_eq!(ticks, [1, 3, 0, 2, 4]);
        let mut full = SlowestTicks::default();
        for i in 0..SLOWEST_KEPT as u64 + 5 {
            full.offer(tick(i, 7));
        }
        // An equal time does not displace a kept tick.
        let ticks: Vec<u64> = full.slowest_first().iter().map(|t| t.tick).collect();
        assert_eq!(ticks, (0..SLOWEST_KEPT as u64).collect::<Vec<_>>());
    }

    #[test]
    fn the_table_has_a_row_per_tick_in_microseconds() {
        let table = slowest_ticks_table(&[SlowTick {
            tick: 42,
            tick_in_episode: 3,
            end_to_end_ns: 12_340,
            observation_to_policy_ns: 10_000,
            inference_ns: 1_500,
            command_to_simulator_ns: 840,
            tick_lateness_ns: 60,
        }]);
        let lines: Vec<&str> = table.lines().collect();
        assert_eq!(lines.len(), 2);
        assert!(lines[1].starts_with("tick 42 "), "{table}");
        for field in ["3", "12.34", "10.00", "1.50", "0.84", "0.06"] {
            assert!(
                lines[1].split_whitespace().any(|f| f == field),
                "{field}: {table}"
            );
        }
    }
}
