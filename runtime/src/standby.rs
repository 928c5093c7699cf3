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

use crate::ipc::{self, Ipc, IpcError};
use crate::misses::MissLog;

/// The event id of a `standby-wake` that hands the tick over: the standby raises
/// `standby-answered` only after such a wake. Were it to raise it after every answer, the
/// simulator, which waits on it only on handed-over ticks, would find hundreds of stale
/// notifications queued in the event's socket and drain them, one receive each, before it
/// could block (the plain wake is id 0).
pub const HAND_OVER_EVENT_ID: usize = 1;

/// A standby counts as answering while its newest answer is to one of this many latest
/// observations: it answers every observation while the simulator sleeps, so a standby that
/// has not is stopped or dead, and waiting for it would only delay a late policy answer.
const ANSWERING_WITHIN_TICKS: u64 = 3;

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
    /// The newest observation the standby has answered.
    last_answered: Option<u64>,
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
            .map_err(|e| ipc::port_error(instance, Channel::StandbyCommand, "subscriber", e))?;
        let wake_service = ipc::event_service(node, instance, Channel::StandbyWake)?;
        let wake = wake_service
            .notifier_builder()
            .create()
            .map_err(|e| ipc::port_error(instance, Channel::StandbyWake, "notifier", e))?;
        let answered = ipc::event_service(node, instance, Channel::StandbyAnswered)?
            .listener_builder()
            .create()
            .map_err(|e| ipc::port_error(instance, Channel::StandbyAnswered, "listener", e))?;
        Ok(Self {
            commands,
            command_service,
            wake,
            wake_service,
            answered,
            after_ns,
            woken: false,
            handed_over: false,
            last_answered: None,
            early_answer: None,
            hand_overs: 0,
        })
    }

    /// Whether a standby is there to hand tick `sequence` over to: it has answered one of
    /// the last [`ANSWERING_WITHIN_TICKS`] observations (a dead or stopped one has not, so no
    /// shared-memory port count is read here, inside the end-to-end window). Without one the
    /// simulator does not block: nothing would answer before the deadline. The first ticks,
    /// before it can have answered anything, are its too: the simulator starts its clock
    /// only once the standby is connected ([`StandbyLink::is_connected`]), and a policy
    /// whose first poll came 6 ms late had cost the first tick of a soak (2026-12-13 19:12).
    pub fn answering(&self, sequence: u64) -> bool {
        match self.last_answered {
            Some(last) => last + ANSWERING_WITHIN_TICKS >= sequence,
            None => sequence < ANSWERING_WITHIN_TICKS,
        }
    }

    /// Whether a standby process is connected: it publishes commands and waits for wakes
    /// (its listener is the last port it creates).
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
        self.last_answered = Some(self.last_answered.map_or(sequence, |s| s.max(sequence)));
        if sequence == current {
            command.flags & command_flags::STANDBY != 0
        } else {
            misses.late_standby_answer(command);
            false
        }
    }

    /// A new tick: its observation has not been announced yet.
    pub fn new_tick(&mut self) {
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
        self.last_answered
    }

    /// Announces the tick's observation to the standby, once per tick (or hands it over,
    /// [`StandbyLink::hand_over`]). Skipped without a listener (iceoryx2's notify walks every
    /// listener slot, 1.5 us here); a failed notify only leaves the standby to its wait
    /// timeout.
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
    ) -> Result<Option<CommandFrame>, String> {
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
                Err(e) => return Err(format!("receive standby command: {e:?}")),
            }
        }
    }

    /// Blocks until the standby says it answered, for at most `remaining` (and at most a
    /// slice, see [`STANDBY_WAIT_SLICE`]). Notifications of earlier answers are consumed
    /// with it: the caller looks at the commands themselves.
    pub fn wait_answered(&self, remaining: Duration) -> Result<(), String> {
        match self
            .answered
            .timed_wait(|_| {}, remaining.min(STANDBY_WAIT_SLICE))
        {
            // A signal during the wait only ends it early.
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => Ok(()),
            Err(e) => Err(format!("wait for the standby: {e:?}")),
        }
    }
}
