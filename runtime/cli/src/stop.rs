//! Stopping on a signal: the signals set one flag that the running loop polls (one atomic
//! load per tick or update), so a stopped process still finishes what it is doing, writes
//! its report or checkpoint and exits normally.

use std::sync::atomic::{AtomicBool, Ordering};

static REQUESTED: AtomicBool = AtomicBool::new(false);

/// What a second signal does once a stop has been asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SecondSignal {
    /// Nothing more: the real-time processes always end through their shutdown path, so a
    /// peer is told and the report is written.
    Ignored,
    /// Kills the process as the signal's default does: a trainer stopping after its
    /// current update can be hurried by pressing Ctrl-C again.
    Kills,
}

extern "C" fn on_signal(_: libc::c_int) {
    REQUESTED.store(true, Ordering::Relaxed);
}

extern "C" fn on_signal_then_default(signal: libc::c_int) {
    REQUESTED.store(true, Ordering::Relaxed);
    // SAFETY: signal(2) is async-signal-safe.
    unsafe {
        libc::signal(signal, libc::SIG_DFL);
    }
}

/// Installs the handler for each of `signals` (SIGINT, SIGTERM) and returns the flag it
/// sets.
pub fn install(signals: &[libc::c_int], second: SecondSignal) -> &'static AtomicBool {
    let handler = match second {
        SecondSignal::Ignored => on_signal as extern "C" fn(libc::c_int),
        SecondSignal::Kills => on_signal_then_default as extern "C" fn(libc::c_int),
    } as libc::sighandler_t;
    for &signal in signals {
        // SAFETY: the handlers only store to an atomic and call signal(2), both
        // async-signal-safe.
        unsafe {
            libc::signal(signal, handler);
        }
    }
    &REQUESTED
}

/// Whether a stop was requested.
#[inline]
pub fn requested() -> bool {
    REQUESTED.load(Ordering::Relaxed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_signal_sets_the_flag_and_the_second_one_falls_to_the_default() {
        let flag = install(&[libc::SIGINT, libc::SIGTERM], SecondSignal::Kills);
        assert!(!flag.load(Ordering::Relaxed));
        // SAFETY: raise(3) on this process; the handler is installed.
        unsafe {
            libc::raise(libc::SIGTERM);
        }
        assert!(requested());
        // The handler put the default back: the current disposition is SIG_DFL.
        // SAFETY: reads the disposition by swapping in SIG_DFL, which it already is.
        let previous = unsafe { libc::signal(libc::SIGTERM, libc::SIG_DFL) };
        assert_eq!(previous, libc::SIG_DFL);
        // SIGINT still has the handler (its own first signal has not come).
        // SAFETY: as above, then restored.
        let int_handler = unsafe { libc::signal(libc::SIGINT, libc::SIG_DFL) };
        assert_ne!(int_handler, libc::SIG_DFL);
    }
}
