//! How each tick of the simulator's loop is judged: the command deadline (the policy's
//! budget) and the cadence probe (the simulator's own timing), counted apart so that a tick
//! the simulator started late is not blamed on the policy.
//!
//! For tick k with deadline `D_k = start + k * period` (realtime):
//!
//! - **tick lateness** = wake-up - `D_k` (a histogram);
//! - **command deadline** = observation publish time + `command_deadline` (2 ms by default).
//!   The publish time is `D_k` plus the lateness plus a few hundred nanoseconds, so for an
//!   on-time tick this is `D_k + 2 ms`; for a tick the simulator started late the policy still
//!   gets its whole budget from the moment it could first see the observation;
//! - **deadline miss** = the simulator had not received the matching command at the command
//!   deadline (none arrived, or it was first seen after it): the world steps with the safe
//!   command. Exactly one of "answered" (an end-to-end sample) and "miss" holds per tick;
//! - **late wake-up** = lateness >= `command_deadline`: the simulator itself woke so late that
//!   a command deadline counted from `D_k` would already have passed. A cadence fault of the
//!   simulator (or the host), not a miss; it can exceed the number of misses;
//! - **overrun tick** = the tick's work (wake-up to the next observation prepared) ended after
//!   `D_{k+1}`, so the next tick necessarily starts late;
//! - **skipped periods** = deadlines that got no tick at all because the loop was more than a
//!   whole period behind (the pacer keeps the phase and skips them).

/// One realtime tick's timestamps (CLOCK_MONOTONIC ns).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TickTimes {
    /// The tick's deadline `D_k`.
    pub deadline_ns: u64,
    /// When the pacer returned.
    pub woke_ns: u64,
    /// Deadlines the pacer skipped before this tick.
    pub skipped_periods: u64,
    /// When the observation was published.
    pub published_ns: u64,
    /// When the simulator received the matching command, if it did.
    pub command_received_ns: Option<u64>,
    /// When the tick's work ended.
    pub finished_ns: u64,
}

/// What [`Cadence::account`] decided about one tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TickVerdict {
    /// The command missed the command deadline: the world gets the safe command.
    pub deadline_miss: bool,
    /// The simulator woke at least a whole command budget after the tick deadline.
    pub late_wakeup: bool,
    /// The tick's work ran past the next tick's deadline.
    pub overrun: bool,
}

/// The command budget and the counts of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Cadence {
    period_ns: u64,
    command_deadline_ns: u64,
    /// Ticks accounted.
    pub ticks: u64,
    /// Ticks whose command missed its deadline.
    pub deadline_misses: u64,
    /// Ticks that woke at least `command_deadline` after their deadline.
    pub late_wakeups: u64,
    /// Ticks whose work ran past the next tick's deadline.
    pub overrun_ticks: u64,
    /// Deadlines that got no tick.
    pub skipped_periods: u64,
}

impl Cadence {
    /// A probe for a loop of `period_ns` whose commands are due `command_deadline_ns` after
    /// each observation is published.
    pub fn new(period_ns: u64, command_deadline_ns: u64) -> Self {
        Self {
            period_ns,
            command_deadline_ns,
            ticks: 0,
            deadline_misses: 0,
            late_wakeups: 0,
            overrun_ticks: 0,
            skipped_periods: 0,
        }
    }

    /// The command deadline of an observation published at `published_ns`.
    #[inline]
    pub fn command_deadline(&self, published_ns: u64) -> u64 {
        published_ns + self.command_deadline_ns
    }

    /// Whether a command received at `received_ns` (None: not at all) answers an observation
    /// published at `published_ns` in time.
    #[inline]
    pub fn on_time(&self, published_ns: u64, received_ns: Option<u64>) -> bool {
        received_ns.is_some_and(|r| r <= self.command_deadline(published_ns))
    }

    /// Judges one realtime tick and counts it.
    pub fn account(&mut self, tick: &TickTimes) -> TickVerdict {
        let verdict = TickVerdict {
            deadline_miss: !self.on_time(tick.published_ns, tick.command_received_ns),
            late_wakeup: tick.woke_ns.saturating_sub(tick.deadline_ns) >= self.command_deadline_ns,
            overrun: tick.finished_ns > tick.deadline_ns + self.period_ns,
        };
        self.ticks += 1;
        self.skipped_periods += tick.skipped_periods;
        self.deadline_misses += u64::from(verdict.deadline_miss);
        self.late_wakeups += u64::from(verdict.late_wakeup);
        self.overrun_ticks += u64::from(verdict.overrun);
        verdict
    }

    /// Counts a tick that has no wall-clock deadline (lockstep): only the command matters.
    pub fn account_unpaced(&mut self, published_ns: u64, received_ns: Option<u64>) -> bool {
        let miss = !self.on_time(published_ns, received_ns);
        self.ticks += 1;
        self.deadline_misses += u64::from(miss);
        miss
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;
    const US: u64 = 1_000;

    /// A tick of a 10 ms loop with a 2 ms command budget whose deadline is at 100 ms, woken
    /// `late` after it, publishing 300 ns later, answered `answer` after publishing.
    fn tick(late: u64, answer: Option<u64>, work: u64) -> TickTimes {
        let deadline_ns = 100 * MS;
        let woke_ns = deadline_ns + late;
        let published_ns = woke_ns + 300;
        TickTimes {
            deadline_ns,
            woke_ns,
            skipped_periods: 0,
            published_ns,
            command_received_ns: answer.map(|a| published_ns + a),
            finished_ns: woke_ns + work,
        }
    }

    #[test]
    fn a_late_wakeup_answered_within_the_budget_is_not_a_deadline_miss() {
        let mut cadence = Cadence::new(10 * MS, 2 * MS);
        // Woke 3 ms late (past D + 2 ms), answered 10 us after the observation went out.
        let verdict = cadence.account(&tick(3 * MS, Some(10 * US), 50 * US));
        assert_eq!(
            verdict,
            TickVerdict {
                deadline_miss: false,
                late_wakeup: true,
                overrun: false
            }
        );
        // Woke on time, answered after 2.5 ms: the policy's miss, not a cadence fault.
        let verdict = cadence.account(&tick(20, Some(2500 * US), 2600 * US));
        assert!(verdict.deadline_miss && !verdict.late_wakeup && !verdict.overrun);
        // No answer at all.
        assert!(cadence.account(&tick(20, None, 2100 * US)).deadline_miss);
        // Answered exactly at the deadline is in time.
        assert!(
            !cadence
                .account(&tick(20, Some(2 * MS), 2100 * US))
                .deadline_miss
        );
        assert_eq!(cadence.ticks, 4);
        assert_eq!(cadence.deadline_misses, 2);
        assert_eq!(cadence.late_wakeups, 1);
        assert_eq!(cadence.overrun_ticks, 0);
    }

    #[test]
    fn late_wakeups_and_deadline_misses_count_different_things() {
        let mut cadence = Cadence::new(10 * MS, 2 * MS);
        // Five ticks the simulator started 2-6 ms late, every one answered in 8 us.
        for late in [2, 3, 4, 5, 6] {
            cadence.account(&tick(late * MS, Some(8 * US), 30 * US));
        }
        assert_eq!(cadence.late_wakeups, 5);
        assert_eq!(cadence.deadline_misses, 0);
        // A late wake-up whose answer then exceeds the budget is both.
        let verdict = cadence.account(&tick(3 * MS, Some(2001 * US), 2100 * US));
        assert!(verdict.deadline_miss && verdict.late_wakeup);
        assert_eq!((cadence.late_wakeups, cadence.deadline_misses), (6, 1));
    }

    #[test]
    fn a_tick_ending_past_the_next_deadline_is_an_overrun_and_skips_are_counted() {
        let mut cadence = Cadence::new(10 * MS, 2 * MS);
        // 9 ms late plus 1.5 ms of work ends 0.5 ms past the next deadline.
        let verdict = cadence.account(&tick(9 * MS, Some(5 * US), 1500 * US));
        assert!(verdict.overrun && verdict.late_wakeup && !verdict.deadline_miss);
        // Work ending exactly at the next deadline is not an overrun.
        assert!(!cadence.account(&tick(9 * MS, Some(5 * US), MS)).overrun);
        let mut skipping = tick(0, Some(5 * US), 30 * US);
        skipping.skipped_periods = 3;
        cadence.account(&skipping);
        assert_eq!(cadence.skipped_periods, 3);
        assert_eq!(cadence.overrun_ticks, 1);
    }

    #[test]
    fn unpaced_ticks_only_judge_the_command() {
        let mut cadence = Cadence::new(10 * MS, 1000 * MS);
        assert!(!cadence.account_unpaced(5 * MS, Some(6 * MS)));
        assert!(cadence.account_unpaced(5 * MS, None));
        assert!(cadence.account_unpaced(5 * MS, Some(1006 * MS)));
        assert_eq!(
            (cadence.ticks, cadence.deadline_misses, cadence.late_wakeups),
            (3, 2, 0)
        );
    }
}
