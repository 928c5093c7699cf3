//! Core pinning, SCHED_FIFO and mlockall, each of which degrades to a warning when the
//! system does not permit it (a development machine without CAP_SYS_NICE still runs).

use std::fmt;
use std::ops::RangeInclusive;

/// The SCHED_FIFO priority of a loop thread unless told otherwise (the simulator's and the
/// policy's; the hot standby runs one below the simulator on its core).
pub const DEFAULT_FIFO_PRIORITY: i32 = 80;

/// The SCHED_FIFO priorities there are (as the command lines' ranges take them).
pub const FIFO_PRIORITY_RANGE: RangeInclusive<i64> = 1..=99;

/// What a process asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RealtimeRequest {
    /// Core to pin the calling thread to (None: leave the affinity alone).
    pub core: Option<usize>,
    /// SCHED_FIFO priority (1..=99; None: keep the normal scheduler).
    pub fifo_priority: Option<i32>,
    /// Lock current and future pages in memory so that no page fault hits the hot loop.
    pub lock_memory: bool,
}

impl Default for RealtimeRequest {
    /// A loop thread's request unless told otherwise: no pinning, SCHED_FIFO at
    /// [`DEFAULT_FIFO_PRIORITY`], memory locked.
    fn default() -> Self {
        Self {
            core: None,
            fifo_priority: Some(DEFAULT_FIFO_PRIORITY),
            lock_memory: true,
        }
    }
}

impl RealtimeRequest {
    /// Refuses a priority SCHED_FIFO does not have.
    pub fn validate(&self) -> Result<(), RealtimeRequestError> {
        match self.fifo_priority {
            Some(priority) if !FIFO_PRIORITY_RANGE.contains(&i64::from(priority)) => {
                Err(RealtimeRequestError::FifoPriority(priority))
            }
            _ => Ok(()),
        }
    }
}

/// Why a [`RealtimeRequest`] is refused ([`RealtimeRequest::validate`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RealtimeRequestError {
    /// `--fifo-priority` is outside [`FIFO_PRIORITY_RANGE`].
    FifoPriority(i32),
}

impl fmt::Display for RealtimeRequestError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::FifoPriority(priority) => write!(
                f,
                "--fifo-priority {priority} is not in {}..={}",
                FIFO_PRIORITY_RANGE.start(),
                FIFO_PRIORITY_RANGE.end()
            ),
        }
    }
}

impl std::error::Error for RealtimeRequestError {}

/// What was actually granted; `warnings` lists what was asked for but refused.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RealtimeSetup {
    /// Core the thread is pinned to.
    pub pinned_core: Option<usize>,
    /// SCHED_FIFO priority in effect.
    pub fifo_priority: Option<i32>,
    /// Whether mlockall succeeded.
    pub memory_locked: bool,
    /// One line per refused request.
    pub warnings: Vec<String>,
}

impl fmt::Display for RealtimeSetup {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let core = self
            .pinned_core
            .map_or_else(|| "unpinned".to_owned(), |c| format!("core {c}"));
        let sched = self
            .fifo_priority
            .map_or_else(|| "SCHED_OTHER".to_owned(), |p| format!("SCHED_FIFO {p}"));
        let mem = if self.memory_locked {
            "memory locked"
        } else {
            "memory not locked"
        };
        write!(f, "{core}, {sched}, {mem}")
    }
}

/// Applies `request` to the calling thread (and, for mlockall, the process).
pub fn apply(request: RealtimeRequest) -> RealtimeSetup {
    let mut setup = RealtimeSetup::default();
    if let Some(core) = request.core {
        let available = core_affinity::get_core_ids().unwrap_or_default();
        match available.iter().find(|c| c.id == core) {
            Some(id) if core_affinity::set_for_current(*id) => setup.pinned_core = Some(core),
            Some(_) => setup
                .warnings
                .push(format!("could not pin to core {core}; running unpinned")),
            None => setup.warnings.push(format!(
                "core {core} is not available (this machine offers {} cores); running unpinned",
                available.len()
            )),
        }
    }
    if let Some(priority) = request.fifo_priority {
        let param = libc::sched_param {
            sched_priority: priority,
        };
        // SAFETY: pid 0 is the calling thread; `param` is a valid sched_param.
        let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
        if rc == 0 {
            setup.fifo_priority = Some(priority);
        } else {
            setup.warnings.push(format!(
                "SCHED_FIFO priority {priority} refused ({}); running under SCHED_OTHER",
                std::io::Error::last_os_error()
            ));
        }
    }
    if request.lock_memory {
        // SAFETY: mlockall takes flags only.
        let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        if rc == 0 {
            setup.memory_locked = true;
        } else {
            setup.warnings.push(format!(
                "mlockall refused ({}); pages may fault in the hot loop",
                std::io::Error::last_os_error()
            ));
        }
    }
    setup
}

const RT_RUNTIME_SYSCTL: &str = "/proc/sys/kernel/sched_rt_runtime_us";
const RT_PERIOD_SYSCTL: &str = "/proc/sys/kernel/sched_rt_period_us";

/// A one-line warning for a run in which `who` (a SCHED_FIFO thread that may spin without
/// sleeping) would be throttled by the kernel: None when `kernel.sched_rt_runtime_us` is -1
/// (no limit) or cannot be read. Only reads the setting; changing it is the operator's call.
pub fn rt_throttling_warning(who: &str) -> Option<String> {
    let runtime = std::fs::read_to_string(RT_RUNTIME_SYSCTL).ok()?;
    let period = std::fs::read_to_string(RT_PERIOD_SYSCTL).unwrap_or_default();
    throttling_warning(who, &runtime, &period)
}

fn throttling_warning(who: &str, runtime_text: &str, period_text: &str) -> Option<String> {
    let runtime: i64 = runtime_text.trim().parse().ok()?;
    if runtime < 0 {
        return None;
    }
    let period: i64 = period_text.trim().parse().unwrap_or(1_000_000);
    Some(format!(
        "{who} spins under SCHED_FIFO but kernel.sched_rt_runtime_us is {runtime} (period {period}): the kernel stops SCHED_FIFO threads for {} ms of every {} ms; `sysctl -w kernel.sched_rt_runtime_us=-1` lifts that limit (see docs/RUNTIME.md, machine tuning)",
        (period - runtime).max(0) / 1000,
        period / 1000
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_throttling_warning_names_the_sysctl_unless_the_limit_is_off() {
        let line = throttling_warning("the policy", "950000\n", "1000000\n").unwrap();
        assert!(
            line.contains("kernel.sched_rt_runtime_us is 950000"),
            "{line}"
        );
        assert!(line.contains("for 50 ms of every 1000 ms"), "{line}");
        assert!(!line.contains('\n'));
        assert_eq!(throttling_warning("the policy", "-1\n", "1000000"), None);
        assert_eq!(throttling_warning("the policy", "garbage", "1000000"), None);
    }

    #[test]
    fn an_unavailable_core_is_a_warning_not_an_error() {
        let setup = apply(RealtimeRequest {
            core: Some(100_000),
            fifo_priority: None,
            lock_memory: false,
        });
        assert_eq!(setup.pinned_core, None);
        assert_eq!(setup.warnings.len(), 1);
        assert!(setup.warnings[0].contains("core 100000"));
    }

    #[test]
    fn an_invalid_priority_is_refused_with_a_warning() {
        // 1000 is outside SCHED_FIFO's range for every user, root included.
        let setup = apply(RealtimeRequest {
            core: None,
            fifo_priority: Some(1000),
            lock_memory: false,
        });
        assert_eq!(setup.fifo_priority, None);
        assert!(setup.warnings[0].contains("SCHED_FIFO priority 1000 refused"));
    }
}
