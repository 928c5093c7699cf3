//! Whether CLOCK_MONOTONIC agrees between two cores, including right after the host stops a
//! vCPU. The runtime subtracts a timestamp taken on one core from one taken on the other
//! (observation -> policy, command -> simulator, the misses' causes), which is only sound if
//! a read on one core is never earlier than a read the other core has already made.
//!
//! Two threads, one pinned to each core, spin: each reads the clock, publishes the read, and
//! checks its own next read against the last read the other thread published (which was
//! taken before it was loaded, so causality demands own >= other's). It counts violations,
//! the largest one, and the gaps between a thread's own reads (a gap of milliseconds is the
//! thread's vCPU stopped), so the check covers the moments around the host's stops.
//!
//! Run: `cargo run --release -p rally-benches --bin cross_core_clock [-- SECONDS [CORE_A CORE_B]]`

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

#[derive(Debug, Default)]
struct CoreResult {
    reads: u64,
    violations: u64,
    max_behind_ns: u64,
    longest_gap_ns: u64,
    gaps_over_1ms: u64,
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let parse = |i: usize, default: u64| -> u64 {
        args.get(i).map_or(default, |a| {
            a.parse().unwrap_or_else(|_| {
                eprintln!(
                    "cross_core_clock: argument {} ({a}) is not a whole number",
                    i + 1
                );
                std::process::exit(2)
            })
        })
    };
    let seconds = parse(0, 60);
    let cores = [parse(1, 0) as usize, parse(2, 1) as usize];
    let available = core_affinity::get_core_ids().unwrap_or_default();
    for core in cores {
        if !available.iter().any(|c| c.id == core) {
            eprintln!("cross_core_clock: core {core} is not available to this process");
            std::process::exit(2);
        }
    }

    let base = Instant::now();
    let published = Arc::new([AtomicU64::new(0), AtomicU64::new(0)]);
    let stop = Arc::new(AtomicBool::new(false));
    let threads: Vec<_> = (0..2)
        .map(|me| {
            let published = published.clone();
            let stop = stop.clone();
            let core = cores[me];
            std::thread::spawn(move || {
                core_affinity::set_for_current(core_affinity::CoreId { id: core });
                let now = || base.elapsed().as_nanos() as u64;
                let mut result = CoreResult::default();
                let mut last = now();
                while !stop.load(Ordering::Relaxed) {
                    let other = published[1 - me].load(Ordering::Acquire);
                    let t = now();
                    result.reads += 1;
                    let gap = t - last;
                    result.longest_gap_ns = result.longest_gap_ns.max(gap);
                    result.gaps_over_1ms += u64::from(gap >= 1_000_000);
                    last = t;
                    if t < other {
                        result.violations += 1;
                        result.max_behind_ns = result.max_behind_ns.max(other - t);
                    }
                    published[me].store(t, Ordering::Release);
                }
                result
            })
        })
        .collect();
    std::thread::sleep(Duration::from_secs(seconds));
    stop.store(true, Ordering::Relaxed);
    println!(
        "cross-core CLOCK_MONOTONIC check, cores {cores:?}, {seconds} s, both threads spinning"
    );
    for (me, thread) in threads.into_iter().enumerate() {
        let r = thread.join().expect("checker thread");
        println!(
            "core {}: {} reads, {} earlier than a read core {} had already published (largest {} ns); \
             longest gap between own reads {:.3} ms, {} gaps of 1 ms or more",
            cores[me],
            r.reads,
            r.violations,
            cores[1 - me],
            r.max_behind_ns,
            r.longest_gap_ns as f64 / 1e6,
            r.gaps_over_1ms
        );
    }
}
