//! The simulator's link to a hot-standby policy (`policy-process serve --standby`): a second
//! answerer on the simulator's own core for the ticks whose policy core the machine has
//! taken away.
//!
//! Why: on a VM (this project's machine among them) the host stops a vCPU for 2-20 ms
//! several times a minute. A 2 ms command deadline cannot absorb a stop of the policy's core,
//! however the policy waits, so every such stop was a missed tick and the safe command. The
//! standby runs on the other core, which the host rarely stops at the same time.
//!
//! How it stays out of the way: the standby sleeps on an event at a lower SCHED_FIFO priority
//! than the simulator on the same core. After each tick's answer the simulator wakes it
//! ([`StandbyLink::wake`]; one notify, outside the end-to-end window) and it reads the
//! observation while the simulator sleeps, so that its history is the whole stream. Only when
//! the policy has not answered `--standby-after-us` after the observation went out does the
//! simulator wake it at once and block on its "answered" event: blocking is what lets the
//! standby run on this core. Those ticks alone make syscalls beyond the transport's spin.

use std::time::Duration;

use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use shm_schemas::frames::{Channel, CommandFrame, InstanceName, command_flags};

use crate::accounting::misses::MissLog;
use crate::plumbing::ipc::{self, Ipc, IpcError, TransportError};

/// The event id of a `standby-wake` that hands the tick over: the standby raises
/// `standby-answered` only after such a wake. Were it to raise it after every answer, the
/// simulator, which waits on it only on handed-over ticks, would find hundreds of stale
/// notifications queued in the event's socket and drain them, one receive each, before it
/// could block (the plain wake is id 0).
pub const HAND_OVER_EVENT_ID: usize = 1;

/// A standby counts as answering while at most this many ticks that gave it its chance have
/// gone by since its newest answer: it answers every observation while the simulator
/// sleeps, so a standby that has not is stopped or dead, and waiting for it would only delay
/// a late policy answer.
const ANSWERING_WITHIN_TICKS: u64 = 3;

/// A tick the simulator woke this late gave the standby no chance: the simulator's core,
/// which is the standby's, was stopped, or the simulator was catching up without sleeping.
/// The standby's silence over such ticks says nothing of it, and right after them is when
/// the policy's core, stopped by the same host, needs it: counting them, a standby left a
/// few ticks behind by the stop was taken for dead and the tick after it not handed over.
/// 1 ms is far above the simulator's usual lateness and below that of such a stop.
pub const NO_CHANCE_LATENESS_NS: u64 = 1_000_000;

/// Whether the standby keeps up: its newest answer, and which of the latest ticks gave it
/// no chance to answer ([`NO_CHANCE_LATENESS_NS`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StandbyLiveness {
    last_answered: Option<u64>,
    /// Bit i: the tick i before the current one woke too late to give the standby a chance.
    no_chance: u64,
}

impl StandbyLiveness {
    /// A new tick, and whether the simulator woke for it too late to have let the standby
    /// run before it.
    pub fn new_tick(&mut self, woke_too_late: bool) {
        self.no_chance = (self.no_chance << 1) | u64::from(woke_too_late);
    }

    /// The standby answered observation `sequence`.
    pub fn answered(&mut self, sequence: u64) {
        self.last_answered = Some(self.last_answered.map_or(sequence, |s| s.max(sequence)));
    }

    /// The newest observation sequence the standby has been seen to answer (`None` before its first
    /// answer).
    pub fn last_answered(&self) -> Option<u64> {
        self.last_answered
    }

    /// Whether tick `sequence` (the current one) may be handed over: at most
    /// [`ANSWERING_WITHIN_TICKS`] ticks that gave the standby its chance since its newest
    /// answer (before any answer: since the start), and none more than 63 ticks back.
    pub fn answering(&self, sequence: u64) -> bool {
        let since = match self.last_answered {
            Some(last) => sequence.saturating_sub(last),
            None => sequence + 1,
        };
        if since >= u64::BITS as u64 {
            return false;
        }
        let excused = (self.no_chance & ((1u64 << since) - 1)).count_ones() as u64;
        since - excused <= ANSWERING_WITHIN_TICKS
    }
}

/// How long one blocking wait for the standby lasts at most: the simulator looks at the
/// policy's command service between two waits, so a policy answer that comes while the
/// standby is slow is taken within this.
const STANDBY_WAIT_SLICE: Duration = Duration::from_micros(200);

/// The simulator's ports to the hot standby.
pub struct StandbyLink {
    commands: Subscriber<Ipc, CommandFrame, ()>,
    /// Kept for the run, like the simulator's own services.
    command_service: ipc::CommandService,
    wake: Notifier<Ipc>,
    wake_service: ipc::EventService,
    answered: Listener<Ipc>,
    /// How long after the observation's send the policy has before the standby is asked.
    pub after_ns: u64,
    /// Whether this tick's observation has been announced to the standby, and whether it
    /// was handed over.
    woken: bool,
    handed_over: bool,
    /// The standby's newest answer, and the ticks that gave it no chance.
    liveness: StandbyLiveness,
    /// Its answer to the current tick, if [`StandbyLink::note_answers`] read it
    /// before the hand-over.
    early_answer: Option<CommandFrame>,
    /// Ticks handed over to it.
    pub hand_overs: u64,
}

impl StandbyLink {
    /// Opens the standby's services on `instance` (a standby may connect at any time).
    pub fn open(
        node: &Node<Ipc>,
        instance: &InstanceName,
        after_ns: u64,
    ) -> Result<Self, IpcError> {
        let command_service = ipc::standby_command_service(node, instance)?;
        let commands = command_service
            .subscriber_builder()
            .create()
            .map_err(|e| ipc::port_error(instance, Channel::StandbyCommand, e))?;
        let wake_service = ipc::event_service(node, instance, Channel::StandbyWake)?;
        let wake = wake_service
            .notifier_builder()
            .create()
            .map_err(|e| ipc::port_error(instance, Channel::StandbyWake, e))?;
        let answered = ipc::event_service(node, instance, Channel::StandbyAnswered)?
            .listener_builder()
            .create()
            .map_err(|e| ipc::port_error(instance, Channel::StandbyAnswered, e))?;
        Ok(Self {
            commands,
            command_service,
            wake,
            wake_service,
            answered,
            after_ns,
            woken: false,
            handed_over: false,
            liveness: StandbyLiveness::default(),
            early_answer: None,
            hand_overs: 0,
        })
    }

    /// Whether a standby is there to hand tick `sequence` over to: it has answered one of
    /// the last [`ANSWERING_WITHIN_TICKS`] observations, not counting the ticks that gave
    /// it no chance ([`StandbyLiveness`]; a dead or stopped one has not, so no shared-memory
    /// port count is read here, inside the end-to-end window). Without one the simulator
    /// does not block: nothing would answer before the deadline. The first ticks, before it
    /// can have answered anything, are its too: the simulator starts its clock only once the
    /// standby is connected ([`StandbyLink::is_connected`]), since a policy whose first poll
    /// comes late would otherwise cost the first tick of a run.
    pub fn answering(&self, sequence: u64) -> bool {
        self.liveness.answering(sequence)
    }

    /// Whether a standby process is connected: it publishes commands and waits for wakes
    /// (ports it creates only once pinned and locked, `PolicyLoop::new`).
    pub fn is_connected(&self) -> bool {
        self.command_service.dynamic_config().number_of_publishers() > 0
            && self.wake_service.dynamic_config().number_of_listeners() > 0
    }

    /// Reads the standby's answers, which say it is alive: called while the simulator spins
    /// before a deadline (off the end-to-end path) and on the late path before a hand-over.
    /// An answer to `current` is kept for [`StandbyLink::take_answer`] (a standby that is not
    /// pinned below the simulator can answer a tick before it is handed over); a late one
    /// to a handed-over miss goes to `misses`.
    pub fn note_answers(&mut self, current: u64, misses: &mut MissLog) {
        while let Ok(Some(sample)) = self.commands.receive() {
            let command = *sample.payload();
            if self.saw_answer(&command, current, misses) {
                self.early_answer = Some(command);
            }
        }
    }

    /// Notes `command`; returns whether it is the standby's answer to `current`.
    fn saw_answer(&mut self, command: &CommandFrame, current: u64, misses: &mut MissLog) -> bool {
        let sequence = command.answers_sequence;
        self.liveness.answered(sequence);
        if sequence == current {
            command.flags & command_flags::STANDBY != 0
        } else {
            misses.late_standby_answer(command);
            false
        }
    }

    /// A new tick: its observation has not been announced yet; the simulator woke for it
    /// `lateness_ns` after its deadline.
    pub fn new_tick(&mut self, lateness_ns: u64) {
        self.liveness.new_tick(lateness_ns >= NO_CHANCE_LATENESS_NS);
        self.woken = false;
        self.handed_over = false;
        self.early_answer = None;
    }

    /// Whether this tick was handed over to the standby.
    pub fn handed_over(&self) -> bool {
        self.handed_over
    }

    /// The newest observation the standby has been seen to answer.
    pub fn last_answered(&self) -> Option<u64> {
        self.liveness.last_answered()
    }

    /// Announces the tick's observation to the standby, once per tick (or hands it over,
    /// [`StandbyLink::hand_over`]). Skipped without a listener (iceoryx2's notify walks every
    /// listener slot, about 1.5 us on the project's VM); a failed notify only leaves the
    /// standby to its wait timeout.
    pub fn wake(&mut self) {
        if !self.woken && self.wake_service.dynamic_config().number_of_listeners() > 0 {
            let _ = self.wake.notify();
        }
        self.woken = true;
    }

    /// Hands the tick over: wakes the standby with [`HAND_OVER_EVENT_ID`], so that it says
    /// when its answer is out.
    pub fn hand_over(&mut self) {
        self.hand_overs += 1;
        self.handed_over = true;
        if !self.woken {
            let _ = self
                .wake
                .notify_with_custom_event_id(EventId::new(HAND_OVER_EVENT_ID));
        }
        self.woken = true;
    }

    /// The standby's answer to `sequence` if it has come; older answers (to ticks the
    /// policy answered, or late ones to handed-over misses, which go to `misses`) are
    /// dropped.
    pub fn take_answer(
        &mut self,
        sequence: u64,
        misses: &mut MissLog,
    ) -> Result<Option<CommandFrame>, TransportError> {
        if let Some(command) = self
            .early_answer
            .take()
            .filter(|c| c.answers_sequence == sequence)
        {
            return Ok(Some(command));
        }
        loop {
            match self.commands.receive() {
                Ok(Some(sample)) => {
                    let command = *sample.payload();
                    if self.saw_answer(&command, sequence, misses) {
                        return Ok(Some(command));
                    }
                }
                Ok(None) => return Ok(None),
                Err(e) => return Err(TransportError::new("receive standby command", e)),
            }
        }
    }

    /// Blocks until the standby says it answered, for at most `remaining` (and at most a
    /// slice, see [`STANDBY_WAIT_SLICE`]). Notifications of earlier answers are consumed
    /// with it: the caller looks at the commands themselves.
    pub fn wait_answered(&self, remaining: Duration) -> Result<(), TransportError> {
        match self
            .answered
            .timed_wait(|_| {}, remaining.min(STANDBY_WAIT_SLICE))
        {
            // A signal during the wait only ends it early.
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => Ok(()),
            Err(e) => Err(TransportError::new("wait for the standby", e)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn liveness(last_answered: Option<u64>, late_ticks: &[bool]) -> StandbyLiveness {
        let mut liveness = StandbyLiveness::default();
        if let Some(last) = last_answered {
            liveness.answered(last);
        }
        for &late in late_ticks {
            liveness.new_tick(late);
        }
        liveness
    }

    #[test]
    fn on_time_ticks_count_as_before() {
        let on_time = liveness(Some(10), &[false; 8]);
        assert!(on_time.answering(10), "an answer to the tick itself");
        assert!(on_time.answering(13), "3 ticks since its answer");
        assert!(
            !on_time.answering(14),
            "4 ticks since its answer: stopped or dead"
        );
        let never = liveness(None, &[false; 3]);
        assert!(
            never.answering(0) && never.answering(2),
            "the first ticks are its"
        );
        assert!(!never.answering(3));
    }

    #[test]
    fn ticks_that_gave_the_standby_no_chance_do_not_count_against_it() {
        // Answered tick 10; ticks 11-14 woke too late (the shared core stopped), 15 and 16
        // on time: 6 behind, but only 2 of those ticks let it run.
        let after_a_stop = liveness(Some(10), &[false, true, true, true, true, false, false]);
        assert!(after_a_stop.answering(16));
        // A standby stopped on its own while the simulator runs on time is left out as
        // before, whatever came before.
        let stopped_alone = liveness(Some(10), &[true, true, false, false, false, false]);
        assert!(!stopped_alone.answering(14));
        let late_start = liveness(None, &[true, true, false, false, false]);
        assert!(
            late_start.answering(4)
                && !liveness(None, &[true, false, false, false, false]).answering(4)
        );
    }

    #[test]
    fn a_standby_silent_for_64_ticks_is_not_answering_however_late_they_were() {
        let gone = liveness(Some(0), &[true; 70]);
        assert!(gone.answering(63));
        assert!(!gone.answering(64));
        assert!(!gone.answering(u64::MAX));
    }
}
