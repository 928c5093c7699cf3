//! Why each deadline miss happened. A miss count says how often the loop failed; a soak on a
//! shared machine also needs to know whose failure it was: the policy's code, the transport,
//! or a core that the machine took away. Each miss is put in one [`MissCause`] from what the
//! two processes stamped on their frames, so no cause is guessed from timing alone:
//!
//! - the observation's send time (simulator clock) and the command's receive and send times
//!   (policy clock; both are `CLOCK_MONOTONIC`, one clock for all cores);
//! - the command's `poll_gap_ns`: how long before receiving the observation the policy had
//!   last looked for one (or was due to wake up and look). A normal poll loop looks every
//!   ~100 ns; a gap of milliseconds is its thread not running.
//!
//! A late command is usually read one step after its tick was judged (by the next tick's
//! spin or wait), so a miss is first logged as [`MissCause::NoAnswer`] and re-classified when
//! its answer turns up.

use serde::{Deserialize, Serialize};
use shm_schemas::frames::CommandFrame;

/// How many misses a run's report lists one by one (all are counted by cause): more than any
/// 10-minute soak on the project's VM has had (at most 86).
pub const MISSES_KEPT: usize = 256;

/// Why a tick's command was not in the simulator's hands by its command deadline.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MissCause {
    /// No answer to the tick ever arrived (the policy was dead, stopped or lost, or answered
    /// only a newer observation).
    #[default]
    NoAnswer,
    /// The simulator's own core stopped: the command left the policy before the deadline but
    /// was read after it, or the observation's send itself took most of its wait.
    SimulatorLate,
    /// The observation arrived while the policy was not polling (its core was taken away, or
    /// its wake-up came late) and waited there for most of its delay.
    PolicyNotPolling,
    /// The observation took longer to reach a polling policy than the policy took to answer:
    /// the transport's delay.
    ObservationDelivery,
    /// The policy saw the observation and its answer left after the deadline: its
    /// computation, or its core stopped in the middle of it.
    PolicySlow,
}

/// How many causes there are.
pub const CAUSE_COUNT: usize = 5;

impl MissCause {
    /// Every cause, in report order.
    pub const ALL: [MissCause; CAUSE_COUNT] = [
        MissCause::NoAnswer,
        MissCause::SimulatorLate,
        MissCause::PolicyNotPolling,
        MissCause::ObservationDelivery,
        MissCause::PolicySlow,
    ];

    /// The cause's report key.
    pub fn key(self) -> &'static str {
        match self {
            MissCause::NoAnswer => "no_answer",
            MissCause::SimulatorLate => "simulator_late",
            MissCause::PolicyNotPolling => "policy_not_polling",
            MissCause::ObservationDelivery => "observation_delivery",
            MissCause::PolicySlow => "policy_slow",
        }
    }
}

/// The simulator's side of a missed tick: when its observation was stamped, how long the
/// send took after the stamp, and the command deadline.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MissedPublish {
    /// When the simulator stamped the tick's observation (ns, `CLOCK_MONOTONIC`).
    pub published_ns: u64,
    /// From that stamp to the return of the observation's send (ns).
    pub send_took_ns: u64,
    /// The tick's command deadline (ns, `CLOCK_MONOTONIC`).
    pub deadline_ns: u64,
}

/// Classifies the late answer `command` to the observation of `publish`. The rules, in
/// order: an answer sent in time was read late by the simulator; an answer that took longer
/// than the observation's wait was the policy's; a wait mostly spent in the simulator's own
/// send was the simulator's core; one mostly spent while the policy was not polling was the
/// policy's core; the rest is the transport's.
pub fn classify_late_answer(publish: &MissedPublish, command: &CommandFrame) -> MissCause {
    if command.send_ns <= publish.deadline_ns {
        return MissCause::SimulatorLate;
    }
    let observation_wait = command.receive_ns.saturating_sub(publish.published_ns);
    let answering = command.send_ns.saturating_sub(command.receive_ns);
    if answering > observation_wait {
        MissCause::PolicySlow
    } else if publish.send_took_ns >= observation_wait / 2 {
        MissCause::SimulatorLate
    } else if u64::from(command.poll_gap_ns) >= observation_wait / 2 {
        MissCause::PolicyNotPolling
    } else {
        MissCause::ObservationDelivery
    }
}

/// Misses counted by cause (the report's `miss_causes`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct MissCauseCounts {
    /// Misses with no answer ([`MissCause::NoAnswer`]).
    pub no_answer: u64,
    /// Misses put on the simulator's core ([`MissCause::SimulatorLate`]).
    pub simulator_late: u64,
    /// Misses put on the policy's core not polling ([`MissCause::PolicyNotPolling`]).
    pub policy_not_polling: u64,
    /// Misses put on the transport ([`MissCause::ObservationDelivery`]).
    pub observation_delivery: u64,
    /// Misses put on the policy's computation ([`MissCause::PolicySlow`]).
    pub policy_slow: u64,
}

impl MissCauseCounts {
    fn slot(&mut self, cause: MissCause) -> &mut u64 {
        match cause {
            MissCause::NoAnswer => &mut self.no_answer,
            MissCause::SimulatorLate => &mut self.simulator_late,
            MissCause::PolicyNotPolling => &mut self.policy_not_polling,
            MissCause::ObservationDelivery => &mut self.observation_delivery,
            MissCause::PolicySlow => &mut self.policy_slow,
        }
    }

    /// The count of `cause`.
    pub fn get(&self, cause: MissCause) -> u64 {
        match cause {
            MissCause::NoAnswer => self.no_answer,
            MissCause::SimulatorLate => self.simulator_late,
            MissCause::PolicyNotPolling => self.policy_not_polling,
            MissCause::ObservationDelivery => self.observation_delivery,
            MissCause::PolicySlow => self.policy_slow,
        }
    }

    /// The counts in [`MissCause::ALL`]'s order.
    pub fn to_array(&self) -> [u64; CAUSE_COUNT] {
        MissCause::ALL.map(|cause| self.get(cause))
    }

    /// Counts given in [`MissCause::ALL`]'s order.
    pub fn from_array(counts: [u64; CAUSE_COUNT]) -> Self {
        let mut all = Self::default();
        for (cause, count) in MissCause::ALL.into_iter().zip(counts) {
            *all.slot(cause) = count;
        }
        all
    }

    /// All misses.
    pub fn total(&self) -> u64 {
        MissCause::ALL.iter().map(|&cause| self.get(cause)).sum()
    }

    /// "12 policy not polling, 3 no answer" (causes with no miss left out; "none" if empty).
    pub fn summary(&self) -> String {
        let parts: Vec<String> = MissCause::ALL
            .iter()
            .filter(|&&cause| self.get(cause) > 0)
            .map(|&cause| format!("{} {}", self.get(cause), cause.key().replace('_', " ")))
            .collect();
        if parts.is_empty() {
            "none".into()
        } else {
            parts.join(", ")
        }
    }
}

/// One missed tick, nanoseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct MissedTick {
    /// The tick's sequence number.
    pub tick: u64,
    /// Why the tick missed (`NoAnswer` until a late answer re-classifies it).
    pub cause: MissCause,
    /// Realtime: the simulator's wake-up minus the tick's deadline (0 in lockstep).
    pub tick_lateness_ns: u64,
    /// From the observation's send stamp to the return of its send.
    #[serde(default)]
    pub send_took_ns: u64,
    /// The late answer, if one arrived: observation publish -> policy receive, policy
    /// receive -> command send, and command send -> command deadline (negative: sent in
    /// time), and the policy's poll gap before it received the observation.
    pub observation_to_policy_ns: Option<u64>,
    /// Policy receive to command send of the late answer (ns); `None` without one.
    pub inference_ns: Option<u64>,
    /// The late answer's command send minus the command deadline (ns); negative when sent in
    /// time but read late.
    pub sent_after_deadline_ns: Option<i64>,
    /// How long before receiving the observation the policy had last polled for one (ns).
    pub poll_gap_ns: Option<u32>,
    /// The tick was handed over to the hot standby (in `misses`: it did not answer in time
    /// either; in `standby_covered`: it did).
    #[serde(default)]
    pub handed_over: bool,
    /// With a hot standby: the newest observation it had been seen to answer when the tick
    /// was decided, which says why a tick was not handed over (too far behind, counting the
    /// ticks that gave it its chance: `standby::StandbyLiveness`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub standby_last_answered: Option<u64>,
    /// A handed-over tick's late answer from the standby, if it came: observation publish
    /// -> standby receive, and standby send -> command deadline (negative: sent in time,
    /// read late). Says whether the standby was given its core late or was slow.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub standby_observation_to_standby_ns: Option<u64>,
    /// Standby send minus command deadline (ns); negative when sent in time but read late.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub standby_sent_after_deadline_ns: Option<i64>,
    /// `--inject` put a fault on this tick (a policy delay, stall or dropped command, or a
    /// late simulator wake-up): the miss is the injection's, not the machine's.
    #[serde(default)]
    pub injected: bool,
}

/// How many of the latest misses can still be matched with a late answer. A policy that was
/// stopped or slow answers its backlog in order, so an answer can come after one or more later
/// ticks were judged (seen in CI: the answer to a tick after the next tick had missed too).
pub const MISSES_AWAITING: usize = 8;

/// A miss still waiting for its answer: its tick, its publish and its index in `kept` if kept.
type AwaitingAnswer = Option<(u64, MissedPublish, Option<usize>)>;

/// The misses of a run: counted by cause, the first [`MISSES_KEPT`] listed. Allocation-free.
#[derive(Debug, Clone)]
pub struct MissLog {
    kept: [MissedTick; MISSES_KEPT],
    len: usize,
    counts: MissCauseCounts,
    /// The latest [`MISSES_AWAITING`] misses still waiting for their answers, at
    /// `tick % MISSES_AWAITING`.
    awaiting_answer: [AwaitingAnswer; MISSES_AWAITING],
    /// The same for the hot standby's late answers to handed-over ticks.
    awaiting_standby: [AwaitingAnswer; MISSES_AWAITING],
    /// The latest miss's tick and publish.
    last_missed: (u64, MissedPublish),
    /// Late answers sent no later than this after their deadline are counted apart
    /// ([`MissLog::answered_within_grace`]).
    grace_ns: u64,
    answered_within_grace: u64,
}

impl Default for MissLog {
    fn default() -> Self {
        Self::with_grace(0)
    }
}

impl MissLog {
    /// A log that also counts the late answers sent within `grace_ns` after their deadline.
    /// The standby's log uses it: its ticks' deadline is the hand-over to the standby, and
    /// an answer sent before the command deadline would have been in time without it.
    pub fn with_grace(grace_ns: u64) -> Self {
        Self {
            kept: [MissedTick::default(); MISSES_KEPT],
            len: 0,
            counts: MissCauseCounts::default(),
            awaiting_answer: [None; MISSES_AWAITING],
            awaiting_standby: [None; MISSES_AWAITING],
            last_missed: (u64::MAX, MissedPublish::default()),
            grace_ns,
            answered_within_grace: 0,
        }
    }

    /// Late answers that left within the grace after their deadline.
    pub fn answered_within_grace(&self) -> u64 {
        self.answered_within_grace
    }

    /// Logs a miss of `tick` (stamped at `published_ns`, its send returned at
    /// `send_returned_ns`, due by `deadline_ns`), with its late answer if the simulator
    /// already holds it.
    pub fn missed(
        &mut self,
        tick: u64,
        published_ns: u64,
        send_returned_ns: u64,
        deadline_ns: u64,
        tick_lateness_ns: u64,
        late_answer: Option<&CommandFrame>,
    ) {
        let publish = MissedPublish {
            published_ns,
            send_took_ns: send_returned_ns.saturating_sub(published_ns),
            deadline_ns,
        };
        let index = (self.len < MISSES_KEPT).then(|| {
            self.kept[self.len] = MissedTick {
                tick,
                tick_lateness_ns,
                send_took_ns: publish.send_took_ns,
                ..MissedTick::default()
            };
            self.len += 1;
            self.len - 1
        });
        *self.counts.slot(MissCause::NoAnswer) += 1;
        self.awaiting_answer[awaiting_slot(tick)] = Some((tick, publish, index));
        self.awaiting_standby[awaiting_slot(tick)] = None;
        self.last_missed = (tick, publish);
        if let Some(command) = late_answer {
            self.late_answer(command);
        }
    }

    /// A command that came after its tick's deadline: if it answers one of the latest
    /// [`MISSES_AWAITING`] misses, that miss gets its cause. Returns whether it did.
    pub fn late_answer(&mut self, command: &CommandFrame) -> bool {
        let slot = &mut self.awaiting_answer[awaiting_slot(command.answers_sequence)];
        let Some((tick, publish, index)) = *slot else {
            return false;
        };
        if command.answers_sequence != tick {
            return false;
        }
        *slot = None;
        let cause = classify_late_answer(&publish, command);
        self.answered_within_grace +=
            u64::from(command.send_ns <= publish.deadline_ns.saturating_add(self.grace_ns));
        let MissedPublish {
            published_ns,
            deadline_ns,
            ..
        } = publish;
        *self.counts.slot(MissCause::NoAnswer) -= 1;
        *self.counts.slot(cause) += 1;
        if let Some(i) = index {
            let missed = &mut self.kept[i];
            missed.cause = cause;
            missed.observation_to_policy_ns = Some(command.receive_ns.saturating_sub(published_ns));
            missed.inference_ns = Some(command.send_ns.saturating_sub(command.receive_ns));
            missed.sent_after_deadline_ns = Some(command.send_ns as i64 - deadline_ns as i64);
            missed.poll_gap_ns = Some(command.poll_gap_ns);
        }
        true
    }

    /// Adds the hot standby's part to the miss of `tick`, just logged: whether the tick was
    /// handed over to it, and the newest observation it had answered. A handed-over miss
    /// waits for the standby's late answer ([`MissLog::late_standby_answer`]).
    pub fn note_standby(&mut self, tick: u64, handed_over: bool, last_answered: Option<u64>) {
        if let Some(missed) = self.kept[..self.len].last_mut()
            && missed.tick == tick
        {
            missed.handed_over = handed_over;
            missed.standby_last_answered = last_answered;
        }
        let (last_tick, publish) = self.last_missed;
        let index = self.kept[..self.len]
            .last()
            .filter(|missed| missed.tick == tick)
            .map(|_| self.len - 1);
        self.awaiting_standby[awaiting_slot(tick)] =
            (handed_over && last_tick == tick).then_some((tick, publish, index));
    }

    /// Marks the miss of `tick`, just logged, as injected (`--inject`).
    pub fn note_injected(&mut self, tick: u64) {
        if let Some(missed) = self.kept[..self.len].last_mut()
            && missed.tick == tick
        {
            missed.injected = true;
        }
    }

    /// A late answer of the hot standby: if it answers one of the latest handed-over misses,
    /// that miss records when the standby received the observation and sent its answer.
    pub fn late_standby_answer(&mut self, command: &CommandFrame) {
        let slot = &mut self.awaiting_standby[awaiting_slot(command.answers_sequence)];
        let Some((tick, publish, index)) = *slot else {
            return;
        };
        if command.answers_sequence != tick {
            return;
        }
        *slot = None;
        if let Some(i) = index {
            let missed = &mut self.kept[i];
            missed.standby_observation_to_standby_ns =
                Some(command.receive_ns.saturating_sub(publish.published_ns));
            missed.standby_sent_after_deadline_ns =
                Some(command.send_ns as i64 - publish.deadline_ns as i64);
        }
    }

    /// Misses by cause.
    pub fn counts(&self) -> MissCauseCounts {
        self.counts
    }

    /// The listed misses, in tick order.
    pub fn kept(&self) -> &[MissedTick] {
        &self.kept[..self.len]
    }
}

fn awaiting_slot(tick: u64) -> usize {
    (tick % MISSES_AWAITING as u64) as usize
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_schemas::frames::command_flags;

    const US: u64 = 1_000;
    const MS: u64 = 1_000_000;
    /// Published at 100 ms with a 2 ms budget.
    const PUBLISHED: u64 = 100 * MS;
    const DEADLINE: u64 = PUBLISHED + 2 * MS;
    /// Its send returned 300 ns after the stamp.
    const SENT_AT_ONCE: MissedPublish = MissedPublish {
        published_ns: PUBLISHED,
        send_took_ns: 300,
        deadline_ns: DEADLINE,
    };

    /// Tick `tick` of a run whose ticks go out every 10 ms from `PUBLISHED`.
    fn published_at(tick: u64) -> u64 {
        PUBLISHED + tick * 10 * MS
    }

    /// Logs a miss of `tick` (sent 300 ns after its stamp, due 2 ms later), no answer yet.
    fn miss_without_answer(log: &mut MissLog, tick: u64) {
        let published = published_at(tick);
        log.missed(
            tick,
            published,
            published + 300,
            published + 2 * MS,
            0,
            None,
        );
    }

    fn answer(tick: u64, receive_ns: u64, send_ns: u64, poll_gap_ns: u32) -> CommandFrame {
        CommandFrame {
            receive_ns,
            send_ns,
            poll_gap_ns,
            ..CommandFrame::safe(tick, 0, command_flags::SAFE_COMMAND)
        }
    }

    #[test]
    fn late_answers_within_the_grace_are_counted_apart() {
        // The standby's log: deadline = the hand-over 0.5 ms after the publish, grace up to
        // the 2 ms command deadline.
        let mut log = MissLog::with_grace(3 * MS / 2);
        for tick in 0..3 {
            let published = published_at(tick);
            log.missed(
                tick,
                published,
                published + 300,
                published + MS / 2,
                0,
                None,
            );
        }
        // Tick 0 answered 1 ms after the publish (after the hand-over, within the grace),
        // tick 1 at 2.1 ms (after the command deadline), tick 2 never.
        let at = |tick, after_ns| published_at(tick) + after_ns;
        assert!(log.late_answer(&answer(0, at(0, 990 * US), at(0, MS), 700_000)));
        assert!(log.late_answer(&answer(
            1,
            at(1, 2 * MS),
            at(1, 2 * MS + 100 * US),
            1_800_000
        )));
        assert_eq!(log.answered_within_grace(), 1);
        // Each still gets its cause against the hand-over.
        assert_eq!(log.counts().policy_not_polling, 2);
        assert_eq!(log.counts().no_answer, 1);
        assert_eq!(MissLog::default().answered_within_grace(), 0);
    }

    #[test]
    fn an_answer_sent_in_time_but_read_late_is_the_simulators() {
        let command = answer(7, PUBLISHED + 2 * US, DEADLINE - 1, 100);
        assert_eq!(
            classify_late_answer(&SENT_AT_ONCE, &command),
            MissCause::SimulatorLate
        );
    }

    #[test]
    fn an_observation_that_waited_through_the_policys_absence_is_not_polling() {
        // Not polling for 4.8 ms, the observation seen 3 ms after its publish.
        let command = answer(
            7,
            PUBLISHED + 3 * MS,
            PUBLISHED + 3 * MS + 2 * US,
            4_800_000,
        );
        assert_eq!(
            classify_late_answer(&SENT_AT_ONCE, &command),
            MissCause::PolicyNotPolling
        );
    }

    #[test]
    fn an_observation_whose_own_send_took_its_wait_is_the_simulators() {
        // Stamped, then the simulator's core stopped 4 ms inside the send, with the policy
        // polling all along.
        let stalled_send = MissedPublish {
            send_took_ns: 4 * MS,
            ..SENT_AT_ONCE
        };
        let command = answer(
            7,
            PUBLISHED + 4 * MS + 2 * US,
            PUBLISHED + 4 * MS + 4 * US,
            150,
        );
        assert_eq!(
            classify_late_answer(&stalled_send, &command),
            MissCause::SimulatorLate
        );
        assert_eq!(
            classify_late_answer(&SENT_AT_ONCE, &command),
            MissCause::ObservationDelivery
        );
    }

    #[test]
    fn a_late_observation_reaching_a_polling_policy_is_the_transports() {
        let command = answer(7, PUBLISHED + 3 * MS, PUBLISHED + 3 * MS + 2 * US, 150);
        assert_eq!(
            classify_late_answer(&SENT_AT_ONCE, &command),
            MissCause::ObservationDelivery
        );
    }

    #[test]
    fn an_answer_that_took_longer_than_the_observations_wait_is_the_policys() {
        let command = answer(7, PUBLISHED + 2 * US, PUBLISHED + 3 * MS, 4_800_000);
        assert_eq!(
            classify_late_answer(&SENT_AT_ONCE, &command),
            MissCause::PolicySlow
        );
    }

    #[test]
    fn a_miss_waits_for_its_own_answer_and_is_reclassified_once() {
        let mut log = MissLog::default();
        log.missed(7, PUBLISHED, PUBLISHED + 300, DEADLINE, 3 * US, None);
        assert_eq!(log.counts().no_answer, 1);
        // An answer to another tick changes nothing.
        assert!(!log.late_answer(&answer(6, PUBLISHED, PUBLISHED + 3 * MS, 0)));
        assert_eq!(log.kept()[0].cause, MissCause::NoAnswer);

        let slow = answer(7, PUBLISHED + 2 * US, PUBLISHED + 3 * MS, 200);
        assert!(log.late_answer(&slow));
        // A second copy of the answer is not counted again.
        assert!(!log.late_answer(&slow));
        let counts = log.counts();
        assert_eq!(
            (counts.no_answer, counts.policy_slow, counts.total()),
            (0, 1, 1)
        );
        let missed = log.kept()[0];
        assert_eq!(missed.tick, 7);
        assert_eq!(missed.cause, MissCause::PolicySlow);
        assert_eq!(missed.tick_lateness_ns, 3 * US);
        assert_eq!(missed.send_took_ns, 300);
        assert_eq!(missed.observation_to_policy_ns, Some(2 * US));
        assert_eq!(missed.inference_ns, Some(3 * MS - 2 * US));
        assert_eq!(missed.sent_after_deadline_ns, Some(MS as i64));
        assert_eq!(missed.poll_gap_ns, Some(200));
    }

    #[test]
    fn a_late_answer_finds_any_of_the_latest_misses_but_not_older_ones() {
        let mut log = MissLog::default();
        for tick in 0..=MISSES_AWAITING as u64 + 2 {
            miss_without_answer(&mut log, tick);
        }
        let slow_answer = |tick: u64| {
            let published = published_at(tick);
            answer(tick, published + 2 * US, published + 12 * MS, 100)
        };
        // Tick 3 was judged, then 4..=10 missed too: its answer still finds it.
        assert!(log.late_answer(&slow_answer(3)));
        // Tick 2 is MISSES_AWAITING misses back: its slot belongs to tick 10 now.
        assert!(!log.late_answer(&slow_answer(2)));
        assert!(log.late_answer(&slow_answer(10)));
        let counts = log.counts();
        assert_eq!(counts.policy_slow, 2);
        assert_eq!(counts.no_answer, MISSES_AWAITING as u64 + 1);
        assert_eq!(log.kept()[3].cause, MissCause::PolicySlow);
        assert_eq!(log.kept()[2].cause, MissCause::NoAnswer);
    }

    #[test]
    fn a_miss_with_its_answer_in_hand_is_classified_at_once() {
        let mut log = MissLog::default();
        let in_time = answer(9, PUBLISHED + 2 * US, PUBLISHED + 4 * US, 100);
        log.missed(9, PUBLISHED, PUBLISHED + 300, DEADLINE, 0, Some(&in_time));
        assert_eq!(log.counts().simulator_late, 1);
        assert_eq!(
            log.kept()[0].sent_after_deadline_ns,
            Some(-((2 * MS - 4 * US) as i64))
        );
    }

    #[test]
    fn misses_past_the_list_are_still_counted_and_classified() {
        let mut log = MissLog::default();
        for tick in 0..MISSES_KEPT as u64 + 10 {
            miss_without_answer(&mut log, tick);
        }
        let last = MISSES_KEPT as u64 + 9;
        let published = published_at(last);
        assert!(log.late_answer(&answer(last, published + 2 * US, published + 3 * MS, 0)));
        assert_eq!(log.kept().len(), MISSES_KEPT);
        let counts = log.counts();
        assert_eq!(counts.total(), MISSES_KEPT as u64 + 10);
        assert_eq!(counts.policy_slow, 1);
        assert_eq!(
            counts.summary(),
            format!("{} no answer, 1 policy slow", MISSES_KEPT + 9)
        );
    }

    #[test]
    fn causes_have_distinct_keys_in_report_order() {
        let keys: Vec<&str> = MissCause::ALL.iter().map(|c| c.key()).collect();
        assert_eq!(
            keys,
            [
                "no_answer",
                "simulator_late",
                "policy_not_polling",
                "observation_delivery",
                "policy_slow"
            ]
        );
        for cause in MissCause::ALL {
            let json = serde_json::to_string(&cause).unwrap();
            assert_eq!(json, format!("\"{}\"", cause.key()));
        }
        assert_eq!(MissCauseCounts::default().summary(), "none");
        let counts = MissCauseCounts::from_array([1, 2, 3, 4, 5]);
        assert_eq!((counts.no_answer, counts.policy_slow), (1, 5));
        assert_eq!(counts.to_array(), [1, 2, 3, 4, 5]);
    }
}
