//! HdrHistogram interval logs (the format of the Java `HistogramLogWriter`, readable by
//! `HistogramLogProcessor` and the other HdrHistogram tools), written by a helper thread.
//!
//! The control loop records into the current interval's histograms; at an interval boundary
//! it hands them to the writer thread through a [`SwapSlot`] and continues with the spare set
//! the writer handed back, so the loop neither allocates nor does file I/O. If the writer is
//! still busy with the previous interval, the current one simply grows until it is free.
//!
//! The same thread prints the optional status line of long runs (`rally soak`) and keeps an
//! [`IntervalRecord`] of every interval for the run's report: counters come from
//! [`LoopCounters`], which the loop updates with relaxed atomic stores, and the host's steal
//! time from /proc/stat, read here rather than on the loop's thread.
//!
//! With a [`ProgressReport`] the same thread also keeps the run's JSON report current on
//! disk: every `--report-every-s` (at the end of the first interval past it) it rewrites
//! the report, marked in progress, from the counters, the faults the loop sent it, the
//! interval records and the latency of the intervals so far, atomically (a temporary file
//! renamed over it). A simulator killed mid-run loses at most that long of its report.

use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::Receiver;
use std::sync::{Arc, OnceLock};
use std::thread::JoinHandle;
use std::time::{Duration, SystemTime};

use hdrhistogram::serialization::V2DeflateSerializer;
use hdrhistogram::serialization::interval_log::{IntervalLogWriterBuilder, Tag};

use crate::accounting::latency::{LatencySet, Metric};
use crate::accounting::report::{Fault, IntervalRecord, ReportState, RunReport, unix_now_s};
use crate::accounting::steal::{StealSnapshot, steal_summary};
use crate::plumbing::swap_slot::SwapSlot;

/// Why an interval log could not be written.
#[derive(Debug)]
pub enum IntervalLogError {
    /// The log file could not be created.
    Create(PathBuf, io::Error),
    /// Writing failed.
    Write(PathBuf, String),
}

impl std::fmt::Display for IntervalLogError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Create(path, e) => {
                write!(f, "cannot create interval log {}: {e}", path.display())
            }
            Self::Write(path, e) => write!(f, "cannot write interval log {}: {e}", path.display()),
        }
    }
}

impl std::error::Error for IntervalLogError {}

/// Counters the control loop publishes for the status line.
#[derive(Debug, Default)]
pub struct LoopCounters {
    /// Ticks run.
    pub cycles: AtomicU64,
    /// Deadline misses.
    pub misses: AtomicU64,
    /// Deadline misses by cause, in [`crate::accounting::misses::MissCause::ALL`]'s order.
    pub miss_causes: [AtomicU64; crate::accounting::misses::CAUSE_COUNT],
    /// Episodes finished.
    pub throws: AtomicU64,
    /// Ticks the hot standby answered for the policy.
    pub standby_answers: AtomicU64,
    /// Ticks handed over to the standby.
    pub standby_hand_overs: AtomicU64,
    /// Episodes in which the paddle hit the ball.
    pub hits: AtomicU64,
    /// Episodes returned onto the opponent's side.
    pub successes: AtomicU64,
    /// Episodes returned by the rules.
    pub legal_successes: AtomicU64,
    /// Commands that came after their deadline.
    pub late_commands: AtomicU64,
    /// Commands with non-finite velocities.
    pub invalid_commands: AtomicU64,
    /// Commands the policy process replaced by the safe command.
    pub replaced_outputs: AtomicU64,
    /// Parameter swaps seen.
    pub param_swaps: AtomicU64,
    /// Rehearsal frames sent.
    pub rehearsals: AtomicU64,
    /// Answers to them.
    pub rehearsal_answers: AtomicU64,
    /// Wake-ups at least the command budget late.
    pub late_wakeups: AtomicU64,
    /// Ticks whose work ran past the next deadline.
    pub overrun_ticks: AtomicU64,
    /// Deadlines that got no tick.
    pub skipped_periods: AtomicU64,
    /// Faults beyond the report's capacity.
    pub faults_dropped: AtomicU64,
}

/// What the writer thread needs to keep the run's report current on disk.
pub struct ProgressReport {
    /// The report's path (`--report`).
    pub path: PathBuf,
    /// How often to rewrite it (`--report-every-s`); it is rewritten at the end of the first
    /// interval at least this long after the last write.
    pub every: Duration,
    /// The report's fixed part (instance, mode, scheduling...), set once the run has
    /// started (the scheduling is known only then); nothing is written before.
    pub template: Arc<OnceLock<RunReport>>,
    /// The faults, in order, as the control thread records them (a bounded channel that
    /// holds every fault the report keeps, so that the loop's send never waits).
    pub faults: Receiver<Fault>,
}

/// The report in progress: the template with what the writer thread knows of the run now.
fn progress_report(
    template: &RunReport,
    counters: &LoopCounters,
    faults: &[Fault],
    latency: &LatencySet,
    records: &[IntervalRecord],
    run_start_ns: u64,
    steal_at_start: &StealSnapshot,
) -> RunReport {
    let load = |counter: &AtomicU64| counter.load(Ordering::Relaxed);
    let throws = load(&counters.throws);
    let rate = |n: u64| {
        if throws == 0 {
            0.0
        } else {
            n as f64 / throws as f64
        }
    };
    let mut report = template.clone();
    report.state = ReportState::InProgress;
    report.written_unix_s = unix_now_s();
    report.cycles = load(&counters.cycles);
    report.throws = throws;
    report.hits = load(&counters.hits);
    report.successes = load(&counters.successes);
    report.legal_successes = load(&counters.legal_successes);
    report.success_rate = rate(report.successes);
    report.legal_success_rate = rate(report.legal_successes);
    report.hit_rate = rate(report.hits);
    report.deadline_misses = load(&counters.misses);
    report.miss_causes = crate::accounting::misses::MissCauseCounts::from_array(
        counters.miss_causes.each_ref().map(load),
    );
    report.late_commands = load(&counters.late_commands);
    report.rehearsals = load(&counters.rehearsals);
    report.rehearsal_answers = load(&counters.rehearsal_answers);
    report.standby_answers = load(&counters.standby_answers);
    report.standby_hand_overs = load(&counters.standby_hand_overs);
    report.invalid_commands = load(&counters.invalid_commands);
    report.replaced_outputs = load(&counters.replaced_outputs);
    report.skipped_periods = load(&counters.skipped_periods);
    report.overrun_ticks = load(&counters.overrun_ticks);
    report.late_wakeups = load(&counters.late_wakeups);
    report.param_swaps = load(&counters.param_swaps);
    report.faults = faults.to_vec();
    report.faults_dropped = load(&counters.faults_dropped);
    report.latency_ns = latency.summary();
    report.duration_s =
        crate::plumbing::clock::monotonic_ns().saturating_sub(run_start_ns) as f64 / 1e9;
    report.host_steal = StealSnapshot::read().since(steal_at_start);
    report.intervals = records.to_vec();
    report
}

/// The writer thread's side of a [`ProgressReport`].
struct ProgressWriter {
    progress: ProgressReport,
    faults: Vec<Fault>,
    latency: LatencySet,
    last_written: std::time::Instant,
    steal_at_start: StealSnapshot,
    warned: bool,
}

impl ProgressWriter {
    fn new(progress: ProgressReport) -> Self {
        Self {
            progress,
            faults: Vec::new(),
            latency: LatencySet::default(),
            last_written: std::time::Instant::now(),
            steal_at_start: StealSnapshot::read(),
            warned: false,
        }
    }

    /// Takes in an interval, and rewrites the report if it is due (`slack`: the writer's
    /// poll, so that a due time falling between two intervals is not put off by one).
    fn absorb(
        &mut self,
        set: &LatencySet,
        counters: &LoopCounters,
        records: &[IntervalRecord],
        run_start_ns: u64,
        slack: Duration,
    ) {
        self.latency.add(set);
        self.faults.extend(self.progress.faults.try_iter());
        if self.last_written.elapsed() + slack < self.progress.every {
            return;
        }
        let Some(template) = self.progress.template.get() else {
            return;
        };
        self.last_written = std::time::Instant::now();
        let report = progress_report(
            template,
            counters,
            &self.faults,
            &self.latency,
            records,
            run_start_ns,
            &self.steal_at_start,
        );
        if let Err(e) = report.write_json(&self.progress.path)
            && !self.warned
        {
            // The run goes on; the final report is written (or refused) at the end.
            self.warned = true;
            eprintln!(
                "sim-process: warning: cannot keep the report {} current: {e}",
                self.progress.path.display()
            );
        }
    }
}

struct IntervalBatch {
    start_ns: u64,
    end_ns: u64,
    set: LatencySet,
}

/// Records latencies per interval and streams the intervals to a log file.
pub struct IntervalLogger {
    current: Option<Box<IntervalBatch>>,
    to_writer: Arc<SwapSlot<IntervalBatch>>,
    from_writer: Arc<SwapSlot<IntervalBatch>>,
    stop: Arc<AtomicBool>,
    writer: Option<JoinHandle<Result<Vec<IntervalRecord>, IntervalLogError>>>,
    interval_ns: u64,
}

impl IntervalLogger {
    /// Creates the log at `path` (if given) and starts the writer thread, which keeps a record
    /// of each interval from `counters` and also prints it as a status line to stderr if
    /// `print_status`. Interval timestamps in the log are seconds since `run_start_ns`
    /// (CLOCK_MONOTONIC), which the log's BaseTime maps to wall time.
    pub fn create(
        path: Option<&Path>,
        interval: Duration,
        run_start_ns: u64,
        counters: Arc<LoopCounters>,
        print_status: bool,
        progress: Option<ProgressReport>,
    ) -> Result<Self, IntervalLogError> {
        let file = path
            .map(|p| File::create(p).map_err(|e| IntervalLogError::Create(p.into(), e)))
            .transpose()?;
        let path = path.map(Path::to_path_buf).unwrap_or_default();
        let to_writer = Arc::new(SwapSlot::new());
        let from_writer = Arc::new(SwapSlot::new());
        from_writer.put(Box::new(IntervalBatch {
            start_ns: run_start_ns,
            end_ns: run_start_ns,
            set: LatencySet::default(),
        }));
        let stop = Arc::new(AtomicBool::new(false));
        let writer = {
            let (to_writer, from_writer, stop) =
                (to_writer.clone(), from_writer.clone(), stop.clone());
            let thread_path = path.clone();
            std::thread::Builder::new()
                .name("interval-log".into())
                .spawn(move || {
                    let sink = Sink {
                        file,
                        path: &thread_path,
                        counters,
                        print_status,
                        run_start_ns,
                        progress: progress.map(ProgressWriter::new),
                    };
                    write_intervals(sink, &to_writer, &from_writer, &stop, writer_poll(interval))
                })
                .map_err(|e| IntervalLogError::Create(path.clone(), e))?
        };
        Ok(Self {
            current: Some(Box::new(IntervalBatch {
                start_ns: run_start_ns,
                end_ns: run_start_ns,
                set: LatencySet::default(),
            })),
            to_writer,
            from_writer,
            stop,
            writer: Some(writer),
            interval_ns: interval.as_nanos() as u64,
        })
    }

    /// Records into the current interval (never allocates).
    #[inline]
    pub fn record(&mut self, metric: Metric, value_ns: u64) {
        if let Some(batch) = self.current.as_mut() {
            batch.set.record(metric, value_ns);
        }
    }

    /// Hands the current interval to the writer if it is at least one interval long and the
    /// writer has a spare set ready. Lock-free and allocation-free.
    pub fn rotate_if_due(&mut self, now_ns: u64) {
        let due = self
            .current
            .as_ref()
            .is_some_and(|b| now_ns.saturating_sub(b.start_ns) >= self.interval_ns);
        if !due {
            return;
        }
        if let Some(mut spare) = self.from_writer.take() {
            spare.start_ns = now_ns;
            spare.end_ns = now_ns;
            if let Some(mut full) = self.current.replace(spare) {
                full.end_ns = now_ns;
                // Two batches exist and the writer handed one back, so its inbox is empty.
                let _ = self.to_writer.put(full);
            }
        }
    }

    /// Writes the last interval, stops the writer thread and gives the record of every
    /// interval, or the write error.
    pub fn finish(mut self, now_ns: u64) -> Result<Vec<IntervalRecord>, IntervalLogError> {
        self.flush_and_stop(now_ns)
    }

    fn flush_and_stop(&mut self, now_ns: u64) -> Result<Vec<IntervalRecord>, IntervalLogError> {
        let Some(writer) = self.writer.take() else {
            return Ok(Vec::new());
        };
        if let Some(mut last) = self.current.take() {
            // Wait until the writer is done with the previous interval (off the hot path).
            while self.to_writer.is_occupied() && !writer.is_finished() {
                std::thread::sleep(Duration::from_millis(1));
            }
            last.end_ns = now_ns;
            let _ = self.to_writer.put(last);
        }
        self.stop.store(true, Ordering::Release);
        writer.join().unwrap_or_else(|_| {
            Err(IntervalLogError::Write(
                PathBuf::new(),
                "writer panicked".into(),
            ))
        })
    }
}

impl Drop for IntervalLogger {
    fn drop(&mut self) {
        let _ = self.flush_and_stop(crate::plumbing::clock::monotonic_ns());
    }
}

struct Sink<'p> {
    file: Option<File>,
    path: &'p Path,
    counters: Arc<LoopCounters>,
    print_status: bool,
    run_start_ns: u64,
    progress: Option<ProgressWriter>,
}

fn resident_memory_mib() -> f64 {
    // statm's second field is the resident set in pages.
    let pages = std::fs::read_to_string("/proc/self/statm")
        .ok()
        .and_then(|s| s.split_whitespace().nth(1)?.parse::<u64>().ok())
        .unwrap_or(0);
    // SAFETY: sysconf has no preconditions.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) }.max(1) as u64;
    (pages * page) as f64 / (1024.0 * 1024.0)
}

fn print_status(counters: &LoopCounters, record: &IntervalRecord) {
    eprintln!(
        "[{:>7.1} s] cycles {} misses {} ({}){} throws {} | last {:.1} s: end-to-end p99 {} us, tick lateness p99 {} us, host steal {} | rss {:.1} MiB",
        record.end_s,
        counters.cycles.load(Ordering::Relaxed),
        counters.misses.load(Ordering::Relaxed),
        crate::accounting::misses::MissCauseCounts::from_array(
            counters
                .miss_causes
                .each_ref()
                .map(|c| c.load(Ordering::Relaxed))
        )
        .summary(),
        match counters.standby_answers.load(Ordering::Relaxed) {
            0 => String::new(),
            n => format!(" standby answered {n}"),
        },
        counters.throws.load(Ordering::Relaxed),
        record.length_s,
        crate::accounting::latency::micros(record.end_to_end_p99_ns),
        crate::accounting::latency::micros(record.tick_lateness_p99_ns),
        steal_summary(&record.host_steal, None),
        resident_memory_mib(),
    );
}

/// Keeps the counters' values at the previous interval's end, so that a record gives the
/// interval's own.
struct IntervalRecorder {
    cycles: u64,
    misses: u64,
    steal: StealSnapshot,
}

impl IntervalRecorder {
    fn new() -> Self {
        Self {
            cycles: 0,
            misses: 0,
            steal: StealSnapshot::read(),
        }
    }

    fn record(
        &mut self,
        counters: &LoopCounters,
        batch: &IntervalBatch,
        run_start_ns: u64,
    ) -> IntervalRecord {
        let p99 = |m| batch.set.histogram(m).value_at_quantile(0.99);
        let cycles = counters.cycles.load(Ordering::Relaxed);
        let misses = counters.misses.load(Ordering::Relaxed);
        let steal = StealSnapshot::read();
        let record = IntervalRecord {
            end_s: batch.end_ns.saturating_sub(run_start_ns) as f64 / 1e9,
            length_s: batch.end_ns.saturating_sub(batch.start_ns) as f64 / 1e9,
            cycles: cycles.saturating_sub(self.cycles),
            deadline_misses: misses.saturating_sub(self.misses),
            end_to_end_p99_ns: p99(Metric::EndToEnd),
            tick_lateness_p99_ns: p99(Metric::TickLateness),
            host_steal: steal.since(&self.steal),
        };
        (self.cycles, self.misses, self.steal) = (cycles, misses, steal);
        record
    }
}

/// How often the writer looks for a finished interval: half an interval, at most 100 ms.
/// Each wake-up is a timer interrupt (a VM exit here) on a loop core (see
/// `ipc::DeadNodeCleaner`'s poll), so it does not wake more often than the intervals need.
fn writer_poll(interval: Duration) -> Duration {
    (interval / 2).clamp(Duration::from_millis(1), Duration::from_millis(100))
}

fn write_intervals(
    sink: Sink<'_>,
    inbox: &SwapSlot<IntervalBatch>,
    outbox: &SwapSlot<IntervalBatch>,
    stop: &AtomicBool,
    poll: Duration,
) -> Result<Vec<IntervalRecord>, IntervalLogError> {
    let write_err = |e: String| IntervalLogError::Write(sink.path.to_path_buf(), e);
    let mut progress = sink.progress;
    let mut out = sink.file.map(BufWriter::new);
    let mut serializer = V2DeflateSerializer::new();
    let wall_start = SystemTime::now()
        - Duration::from_nanos(
            crate::plumbing::clock::monotonic_ns().saturating_sub(sink.run_start_ns),
        );
    let mut log = match out.as_mut() {
        Some(out) => Some(
            IntervalLogWriterBuilder::new()
                .add_comment("Rally latency intervals, values in nanoseconds (CLOCK_MONOTONIC)")
                .with_start_time(wall_start)
                .with_base_time(wall_start)
                .with_max_value_divisor(1.0)
                .begin_log_with(out, &mut serializer)
                .map_err(|e| write_err(e.to_string()))?,
        ),
        None => None,
    };
    let mut recorder = IntervalRecorder::new();
    let mut records = Vec::new();
    loop {
        if let Some(mut batch) = inbox.take() {
            // The closing batch of a run that ended on an interval boundary holds no tick.
            let empty = batch.set.histogram(Metric::TickLateness).is_empty()
                && batch.set.histogram(Metric::EndToEnd).is_empty();
            if !empty {
                let record = recorder.record(&sink.counters, &batch, sink.run_start_ns);
                if sink.print_status {
                    print_status(&sink.counters, &record);
                }
                records.push(record);
                if let Some(progress) = progress.as_mut() {
                    progress.absorb(
                        &batch.set,
                        &sink.counters,
                        &records,
                        sink.run_start_ns,
                        poll,
                    );
                }
            }
            if let Some(log) = log.as_mut() {
                let start = Duration::from_nanos(batch.start_ns.saturating_sub(sink.run_start_ns));
                let length = Duration::from_nanos(batch.end_ns.saturating_sub(batch.start_ns));
                for metric in Metric::ALL {
                    let histogram = batch.set.histogram(metric);
                    if histogram.is_empty() {
                        continue;
                    }
                    log.write_histogram(histogram, start, length, Tag::new(metric.key()))
                        .map_err(|e| write_err(e.to_string()))?;
                }
            }
            batch.set.reset();
            let _ = outbox.put(batch);
        } else if stop.load(Ordering::Acquire) {
            break;
        } else {
            std::thread::sleep(poll);
        }
    }
    drop(log);
    if let Some(mut out) = out {
        out.flush().map_err(|e| write_err(e.to_string()))?;
    }
    Ok(records)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plumbing::clock::monotonic_ns;
    use hdrhistogram::serialization::Deserializer;
    use hdrhistogram::serialization::interval_log::{IntervalLogIterator, LogEntry};

    #[test]
    fn intervals_are_written_tagged_and_read_back() {
        let dir = std::env::temp_dir().join(format!("rally-ilog-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("run.hlog");
        let start = monotonic_ns();
        let counters = Arc::new(LoopCounters::default());
        let mut logger = IntervalLogger::create(
            Some(&path),
            Duration::from_millis(1),
            start,
            counters.clone(),
            false,
            None,
        )
        .unwrap();
        let mut expected_total = 0u64;
        for round in 0..3u64 {
            for v in 0..100u64 {
                logger.record(Metric::EndToEnd, 1000 + v);
                expected_total += 1;
            }
            logger.record(Metric::TickLateness, 5000 + round);
            counters.cycles.fetch_add(1, Ordering::Relaxed);
            counters.misses.fetch_add(round, Ordering::Relaxed);
            std::thread::sleep(Duration::from_millis(30));
            logger.rotate_if_due(monotonic_ns());
        }
        let records = logger.finish(monotonic_ns()).unwrap();
        // One record per interval, each with the interval's own counts (the counters are
        // cumulative), whichever rotation the writer caught the counters at.
        assert!(!records.is_empty() && records.len() <= 4, "{records:?}");
        assert_eq!(records.iter().map(|r| r.cycles).sum::<u64>(), 3);
        // 0, 1 and 2 misses added in the three rounds.
        assert_eq!(records.iter().map(|r| r.deadline_misses).sum::<u64>(), 3);
        assert!(records.windows(2).all(|w| w[0].end_s <= w[1].end_s));
        assert!(records.iter().any(|r| r.tick_lateness_p99_ns >= 5000));

        let text = std::fs::read(&path).unwrap();
        let mut end_to_end = 0u64;
        let mut lateness = 0u64;
        let mut deserializer = Deserializer::new();
        for entry in IntervalLogIterator::new(&text) {
            if let Ok(LogEntry::Interval(h)) = entry {
                let bytes = base64_decode(h.encoded_histogram());
                let hist: hdrhistogram::Histogram<u64> =
                    deserializer.deserialize(&mut bytes.as_slice()).unwrap();
                match h.tag().map(|t| t.as_str()) {
                    Some("end_to_end") => end_to_end += hist.len(),
                    Some("tick_lateness") => lateness += hist.len(),
                    other => panic!("unexpected tag {other:?}"),
                }
            }
        }
        assert_eq!(end_to_end, expected_total);
        assert_eq!(lateness, 3);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    fn base64_decode(text: &str) -> Vec<u8> {
        const ALPHABET: &[u8] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
        let mut out = Vec::new();
        let mut acc = 0u32;
        let mut bits = 0;
        for c in text.bytes().filter(|c| *c != b'=') {
            let v = ALPHABET.iter().position(|a| *a == c).unwrap() as u32;
            acc = (acc << 6) | v;
            bits += 6;
            if bits >= 8 {
                bits -= 8;
                out.push((acc >> bits) as u8);
                acc &= (1 << bits) - 1;
            }
        }
        out
    }
}
