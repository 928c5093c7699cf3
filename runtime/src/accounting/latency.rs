//! Latency accounting with HdrHistogram: preallocated histograms (recording never
//! allocates), summaries as a table and as JSON.

use std::fmt::Write as _;

use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};

/// Largest value a histogram records exactly (10 s); larger values saturate to it.
pub const MAX_TRACKED_NS: u64 = 10_000_000_000;
/// Significant decimal digits kept by every histogram.
pub const SIGNIFICANT_DIGITS: u8 = 3;

/// The latencies of the 100 Hz loop, all measured by the simulator from the timestamps in
/// the frames (CLOCK_MONOTONIC is system-wide).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Metric {
    /// Observation send -> policy receive.
    ObservationToPolicy,
    /// Policy receive -> command send (inference and checks).
    Inference,
    /// Command send -> simulator receive.
    CommandToSimulator,
    /// Observation send -> command receive at the simulator.
    EndToEnd,
    /// Tick wake-up minus tick deadline.
    TickLateness,
    /// Time the policy's control thread spent installing new parameters.
    ParamSwap,
    /// Observation send -> the hot standby's command at the simulator, on the ticks it
    /// answered (`--standby-after-us`).
    StandbyEndToEnd,
}

impl Metric {
    /// Every metric, in table order.
    pub const ALL: [Metric; 7] = [
        Metric::ObservationToPolicy,
        Metric::Inference,
        Metric::CommandToSimulator,
        Metric::EndToEnd,
        Metric::TickLateness,
        Metric::ParamSwap,
        Metric::StandbyEndToEnd,
    ];

    /// The metric's key in JSON reports and its tag in interval logs.
    pub fn key(self) -> &'static str {
        match self {
            Metric::ObservationToPolicy => "observation_to_policy",
            Metric::Inference => "inference",
            Metric::CommandToSimulator => "command_to_simulator",
            Metric::EndToEnd => "end_to_end",
            Metric::TickLateness => "tick_lateness",
            Metric::ParamSwap => "param_swap",
            Metric::StandbyEndToEnd => "standby_end_to_end",
        }
    }

    fn index(self) -> usize {
        self as usize
    }
}

/// A histogram with the fixed bounds used throughout Rally.
pub fn new_histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, MAX_TRACKED_NS, SIGNIFICANT_DIGITS)
        .expect("constant histogram bounds are valid")
}

/// One histogram per [`Metric`].
#[derive(Debug, Clone)]
pub struct LatencySet {
    histograms: [Histogram<u64>; Metric::ALL.len()],
}

impl Default for LatencySet {
    fn default() -> Self {
        Self {
            histograms: std::array::from_fn(|_| new_histogram()),
        }
    }
}

impl LatencySet {
    /// Records `value_ns` (clamped to 1..=MAX_TRACKED_NS; never allocates).
    #[inline]
    pub fn record(&mut self, metric: Metric, value_ns: u64) {
        self.histograms[metric.index()].saturating_record(value_ns.clamp(1, MAX_TRACKED_NS));
    }

    /// The histogram of `metric`.
    pub fn histogram(&self, metric: Metric) -> &Histogram<u64> {
        &self.histograms[metric.index()]
    }

    /// Empties every histogram (keeps the memory).
    pub fn reset(&mut self) {
        self.histograms.iter_mut().for_each(Histogram::reset);
    }

    /// Adds every histogram of `other` into this set's (same bounds, so it cannot fail; off
    /// the control thread: it may grow nothing, but it walks every bucket).
    pub fn add(&mut self, other: &LatencySet) {
        for (mine, theirs) in self.histograms.iter_mut().zip(&other.histograms) {
            let _ = mine.add(theirs);
        }
    }

    /// The percentile summary of every metric.
    pub fn summary(&self) -> LatencySummary {
        let of = |m| Percentiles::of(self.histogram(m));
        LatencySummary {
            observation_to_policy: of(Metric::ObservationToPolicy),
            inference: of(Metric::Inference),
            command_to_simulator: of(Metric::CommandToSimulator),
            end_to_end: of(Metric::EndToEnd),
            tick_lateness: of(Metric::TickLateness),
            param_swap: of(Metric::ParamSwap),
            standby_end_to_end: of(Metric::StandbyEndToEnd),
        }
    }
}

/// Percentiles of one histogram, in nanoseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Percentiles {
    /// Number of samples.
    pub count: u64,
    /// Mean.
    pub mean: f64,
    /// Median.
    pub p50: u64,
    /// 90th percentile.
    pub p90: u64,
    /// 99th percentile.
    pub p99: u64,
    /// 99.9th percentile.
    pub p999: u64,
    /// 99.99th percentile.
    pub p9999: u64,
    /// Maximum.
    pub max: u64,
}

impl Percentiles {
    /// The summary of `histogram` (all zero if it is empty).
    pub fn of(histogram: &Histogram<u64>) -> Self {
        if histogram.is_empty() {
            return Self::default();
        }
        Self {
            count: histogram.len(),
            mean: histogram.mean(),
            p50: histogram.value_at_quantile(0.50),
            p90: histogram.value_at_quantile(0.90),
            p99: histogram.value_at_quantile(0.99),
            p999: histogram.value_at_quantile(0.999),
            p9999: histogram.value_at_quantile(0.9999),
            max: histogram.max(),
        }
    }
}

/// The summary of a [`LatencySet`], with the JSON keys of the run report.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct LatencySummary {
    /// See [`Metric::ObservationToPolicy`].
    pub observation_to_policy: Percentiles,
    /// See [`Metric::Inference`].
    pub inference: Percentiles,
    /// See [`Metric::CommandToSimulator`].
    pub command_to_simulator: Percentiles,
    /// See [`Metric::EndToEnd`].
    pub end_to_end: Percentiles,
    /// See [`Metric::TickLateness`].
    pub tick_lateness: Percentiles,
    /// See [`Metric::ParamSwap`].
    pub param_swap: Percentiles,
    /// See [`Metric::StandbyEndToEnd`].
    #[serde(default)]
    pub standby_end_to_end: Percentiles,
}

impl LatencySummary {
    /// Rows in [`Metric::ALL`] order.
    pub fn rows(&self) -> [(&'static str, Percentiles); Metric::ALL.len()] {
        [
            (
                Metric::ObservationToPolicy.key(),
                self.observation_to_policy,
            ),
            (Metric::Inference.key(), self.inference),
            (Metric::CommandToSimulator.key(), self.command_to_simulator),
            (Metric::EndToEnd.key(), self.end_to_end),
            (Metric::TickLateness.key(), self.tick_lateness),
            (Metric::ParamSwap.key(), self.param_swap),
            (Metric::StandbyEndToEnd.key(), self.standby_end_to_end),
        ]
    }
}

/// Formats nanoseconds as microseconds with two decimals.
pub fn micros(ns: u64) -> String {
    format!("{:.2}", ns as f64 / 1000.0)
}

/// A fixed-width table (microseconds) of `rows`.
pub fn format_table<'a>(rows: impl IntoIterator<Item = (&'a str, Percentiles)>) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{:<24}{:>10}{:>10}{:>10}{:>10}{:>10}{:>10}{:>10}",
        "latency (us)", "count", "p50", "p90", "p99", "p99.9", "p99.99", "max"
    );
    for (name, p) in rows {
        let _ = writeln!(
            out,
            "{:<24}{:>10}{:>10}{:>10}{:>10}{:>10}{:>10}{:>10}",
            name,
            p.count,
            micros(p.p50),
            micros(p.p90),
            micros(p.p99),
            micros(p.p999),
            micros(p.p9999),
            micros(p.max)
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_follow_the_recorded_values() {
        let mut set = LatencySet::default();
        for v in 1..=1000u64 {
            set.record(Metric::EndToEnd, v * 1000);
        }
        let p = set.summary().end_to_end;
        assert_eq!(p.count, 1000);
        // 3 significant digits: values are exact to 0.1 %.
        assert!((p.p50 as f64 - 500_000.0).abs() <= 500.0, "{p:?}");
        assert!((p.p99 as f64 - 990_000.0).abs() <= 990.0, "{p:?}");
        assert!((p.max as f64 - 1_000_000.0).abs() <= 1000.0, "{p:?}");
        assert_eq!(set.summary().inference, Percentiles::default());
    }

    #[test]
    fn out_of_range_values_saturate_instead_of_failing() {
        let mut set = LatencySet::default();
        set.record(Metric::TickLateness, 0);
        set.record(Metric::TickLateness, u64::MAX);
        let p = set.summary().tick_lateness;
        assert_eq!(p.count, 2);
        assert!(p.max >= MAX_TRACKED_NS);
    }

    #[test]
    fn the_table_has_a_row_per_metric() {
        let table = format_table(LatencySet::default().summary().rows());
        assert_eq!(table.lines().count(), 1 + Metric::ALL.len());
        assert!(table.contains("end_to_end"));
        assert!(table.contains("p99.99"));
    }
}
