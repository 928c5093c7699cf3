//! SIGINT/SIGTERM turn into a flag the loops poll (one atomic load per tick), so a stopped
//! process still finishes its tick, sends its shutdown frame and writes its report.
//!
//! A launcher's children are tied to it: the kernel sends them SIGTERM when the launcher
//! dies (`PR_SET_PDEATHSIG`, set between fork and exec), so no run outlives its launcher,
//! and each child stops through the same flag, with its report written.

pub use rally_cli::stop::requested;

/// Installs the handlers for SIGINT and SIGTERM; a second signal changes nothing, so a
/// process always ends through its shutdown path.
pub fn install_handlers() {
    rally_cli::stop::install(
        &[libc::SIGINT, libc::SIGTERM],
        rally_cli::stop::SecondSignal::Ignored,
    );
}

/// The environment variable through which a launcher gives its children its pid, so that a
/// child stopped by the launcher's death can say so.
pub const LAUNCHER_PID_ENV: &str = "RALLY_LAUNCHER_PID";

/// Asks the kernel for SIGTERM when the process that forked this one (`launcher`) dies.
/// For `CommandExt::pre_exec`: it runs in the child between fork and exec and calls only
/// async-signal-safe functions. The death signal follows the thread that forked, so a
/// launcher spawns its children from its main thread. Fails if the launcher has already
/// died, when the signal would never come.
pub fn end_with_launcher(launcher: u32) -> std::io::Result<()> {
    // SAFETY: prctl and getppid are async-signal-safe system calls with no pointers.
    unsafe {
        if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM as libc::c_ulong) != 0 {
            return Err(std::io::Error::last_os_error());
        }
        if libc::getppid() as u32 != launcher {
            return Err(std::io::Error::other(
                "the launcher ended before its child started",
            ));
        }
    }
    Ok(())
}

/// The launcher (named by [`LAUNCHER_PID_ENV`]) if it has ended: this process has been
/// re-parented, so a stop now was the launcher's death.
pub fn launcher_ended() -> Option<u32> {
    let launcher: u32 = std::env::var(LAUNCHER_PID_ENV).ok()?.parse().ok()?;
    // SAFETY: getppid has no preconditions.
    let parent = unsafe { libc::getppid() } as u32;
    (parent != launcher).then_some(launcher)
}

/// One line for a process that stopped on a signal: why, if the launcher's death was it.
/// Written without `eprintln!`, which panics on a closed pipe: the standard error of a
/// launcher's child is a pipe to the launcher, closed when it died.
pub fn say_if_launcher_ended(process: &str) {
    if let Some(launcher) = launcher_ended() {
        use std::io::Write;
        let _ = writeln!(
            std::io::stderr(),
            "{process}: stopping: its launcher (pid {launcher}) ended"
        );
    }
}
