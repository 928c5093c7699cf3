//! Ctrl-C: the first SIGINT asks the run to stop after the current update (which then
//! writes a checkpoint); a second one kills the process as usual.

use std::sync::atomic::{AtomicBool, Ordering};

static STOP_REQUESTED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_sigint(_signal: libc::c_int) {
    STOP_REQUESTED.store(true, Ordering::Relaxed);
    // Async-signal-safe: restore the default so a second Ctrl-C terminates.
    unsafe {
        libc::signal(libc::SIGINT, libc::SIG_DFL);
    }
}

/// Installs the handler and returns the flag it sets.
pub fn install_sigint_handler() -> &'static AtomicBool {
    let handler: extern "C" fn(libc::c_int) = on_sigint;
    // Safety: the handler only stores to an atomic and calls signal(2), both
    // async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, handler as libc::sighandler_t);
    }
    &STOP_REQUESTED
}
