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

/// The longest value an option in seconds takes (`--timeout-s`, `--connect-timeout-s`,
/// `--interval-s`, `--status-every-s`): one hour. Waits and intervals longer than that are
/// typing errors, and the wait deadlines are computed in nanoseconds on this clock.
pub const MAX_SECONDS_OPTION: f64 = 3600.0;

/// `seconds` of the option `flag` as a [`std::time::Duration`], refused (naming the flag, the
/// value and the bound) unless it is a number in (0, [`MAX_SECONDS_OPTION`]]: NaN, infinite
/// and huge values would otherwise panic in `Duration::from_secs_f64` or overflow a deadline.
pub fn seconds_option(
    flag: &'static str,
    seconds: f64,
) -> Result<std::time::Duration, SecondsOptionError> {
    if seconds.is_finite() && seconds > 0.0 && seconds <= MAX_SECONDS_OPTION {
        Ok(std::time::Duration::from_secs_f64(seconds))
    } else {
        Err(SecondsOptionError { flag, seconds })
    }
}

/// An option in seconds outside (0, [`MAX_SECONDS_OPTION`]] ([`seconds_option`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SecondsOptionError {
    /// The option.
    pub flag: &'static str,
    /// The value it was given.
    pub seconds: f64,
}

impl std::fmt::Display for SecondsOptionError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} must be positive and at most {MAX_SECONDS_OPTION} seconds, got {:?}",
            self.flag, self.seconds
        )
    }
}

impl std::error::Error for SecondsOptionError {}

/// `value` of the option `flag`, refused (naming the flag, the value and the range) unless
/// it is in `range`.
pub fn range_option(
    flag: &'static str,
    value: u64,
    range: &std::ops::RangeInclusive<u64>,
) -> Result<(), RangeOptionError> {
    if range.contains(&value) {
        Ok(())
    } else {
        Err(RangeOptionError {
            flag,
            value,
            range: range.clone(),
        })
    }
}

/// An integer option outside its range ([`range_option`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RangeOptionError {
    /// The option.
    pub flag: &'static str,
    /// The value it was given.
    pub value: u64,
    /// The values it takes.
    pub range: std::ops::RangeInclusive<u64>,
}

impl std::fmt::Display for RangeOptionError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} {} is not in {}..={}",
            self.flag,
            self.value,
            self.range.start(),
            self.range.end()
        )
    }
}

impl std::error::Error for RangeOptionError {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seconds_options_are_bounded() {
        assert_eq!(
            seconds_option("--timeout-s", 2.5),
            Ok(std::time::Duration::from_millis(2500))
        );
        assert!(seconds_option("--timeout-s", 3600.0).is_ok());
        for bad in [0.0, -1.0, 3600.5, 1e300, f64::NAN, f64::INFINITY] {
            let message = seconds_option("--timeout-s", bad).unwrap_err().to_string();
            assert!(
                message.starts_with("--timeout-s must be positive and at most 3600 seconds, got"),
                "{message}"
            );
        }
    }
}
