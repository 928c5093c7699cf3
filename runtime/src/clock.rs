//! The monotonic clock every timestamp in Rally is taken from.
//!
//! `clock_gettime(CLOCK_MONOTONIC)` is served by the vDSO on Linux: reading it is not a
//! syscall, so the hot loops may read it freely. The clock is system-wide, so timestamps from
//! the simulator and the policy process can be subtracted.

/// Nanoseconds per second.
pub const NANOS_PER_SECOND: u64 = 1_000_000_000;

/// `CLOCK_MONOTONIC` now, in nanoseconds.
#[inline]
pub fn monotonic_ns() -> u64 {
    let mut now = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `now` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut now) };
    now.tv_sec as u64 * NANOS_PER_SECOND + now.tv_nsec as u64
}

/// Sleeps until the absolute `CLOCK_MONOTONIC` time `deadline_ns` (returns at once if it has
/// passed). Absolute sleeps do not accumulate drift the way relative sleeps do; an
/// interrupted sleep is resumed towards the same deadline.
pub fn sleep_until_ns(deadline_ns: u64) {
    let deadline = libc::timespec {
        tv_sec: (deadline_ns / NANOS_PER_SECOND) as libc::time_t,
        tv_nsec: (deadline_ns % NANOS_PER_SECOND) as libc::c_long,
    };
    loop {
        // SAFETY: `deadline` is a valid timespec; the remainder pointer may be null with
        // TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &deadline,
                core::ptr::null_mut(),
            )
        };
        if rc != libc::EINTR {
            return;
        }
    }
}

/// Spins until `deadline_ns`, returning the time it observed at or after the deadline.
#[inline]
pub fn spin_until_ns(deadline_ns: u64) -> u64 {
    loop {
        let now = monotonic_ns();
        if now >= deadline_ns {
            return now;
        }
        core::hint::spin_loop();
    }
}
