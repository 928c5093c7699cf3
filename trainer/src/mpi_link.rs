//! The MPI transport of the distributed trainer (cargo feature `mpi`, rsmpi over the
//! system's Open MPI): rank 0 broadcasts each order with MPI_Ibcast (its length, then its
//! bytes), every other rank answers with one MPI_Isend. No call blocks without a bound:
//! every wait polls its request against a deadline, and a rank that stays silent past it
//! ends the whole job with MPI_Abort and a message naming the silent rank. (A rank that
//! dies is reported by `mpirun` itself, which then ends the job.)

use std::time::{Duration, Instant};

use mpi::environment::Universe;
use mpi::request::{Request, Scope};
use mpi::topology::SimpleCommunicator;
use mpi::traits::*;
use rally_trainer::distributed::{Coordinator, DistributedError, Follower};

/// The tag of a follower's answers.
const TAG_REPLY: i32 = 21;
/// Rank 0 asks the ranks that did not take its broadcast whether they are there, and a
/// waiting rank answers; so a broadcast that times out names the rank that hangs.
const TAG_PING: i32 = 22;
const TAG_PONG: i32 = 23;
/// How long rank 0 waits for the answers to its pings.
const PING_WINDOW: Duration = Duration::from_secs(5);

/// How long a rank may stay silent by default (`RALLY_MPI_TIMEOUT_S` overrides it).
pub const DEFAULT_TIMEOUT_S: f64 = 300.0;

/// Whether an MPI launcher (mpirun, srun, hydra) started this process. Without one the MPI
/// build runs exactly as the default build and never initializes MPI.
pub fn launched() -> bool {
    [
        "OMPI_COMM_WORLD_SIZE",
        "PMIX_RANK",
        "PMI_SIZE",
        "PMI_RANK",
        "MPI_LOCALNRANKS",
    ]
    .iter()
    .any(|name| std::env::var_os(name).is_some())
}

/// Why [`Mpi::initialize`] could not join the MPI job.
#[derive(Debug)]
pub enum InitializeError {
    /// `RALLY_MPI_TIMEOUT_S` is not seconds in (0, 86400].
    Timeout(String),
    /// rsmpi refused to initialize MPI: this process already did.
    InitializedTwice,
}

impl std::fmt::Display for InitializeError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            InitializeError::Timeout(text) => write!(
                f,
                "RALLY_MPI_TIMEOUT_S must be seconds in (0, 86400], got {text:?}"
            ),
            InitializeError::InitializedTwice => f.write_str("MPI was initialized twice"),
        }
    }
}

impl std::error::Error for InitializeError {}

pub struct Mpi {
    world: SimpleCommunicator,
    rank: usize,
    size: usize,
    timeout: Duration,
    // Dropped last: MPI_Finalize.
    _universe: Universe,
}

impl Mpi {
    /// MPI_Init (only the main thread calls MPI; the rollout threads never do).
    pub fn initialize() -> Result<Mpi, InitializeError> {
        let timeout_s = match std::env::var("RALLY_MPI_TIMEOUT_S") {
            Ok(text) => text
                .parse::<f64>()
                .ok()
                .filter(|s| s.is_finite() && *s > 0.0 && *s <= 86_400.0)
                .ok_or_else(|| InitializeError::Timeout(text.clone()))?,
            Err(_) => DEFAULT_TIMEOUT_S,
        };
        let (universe, _) = mpi::initialize_with_threading(mpi::Threading::Funneled)
            .ok_or(InitializeError::InitializedTwice)?;
        let world = universe.world();
        Ok(Mpi {
            rank: world.rank() as usize,
            size: world.size() as usize,
            world,
            timeout: Duration::from_secs_f64(timeout_s),
            _universe: universe,
        })
    }

    pub fn rank(&self) -> usize {
        self.rank
    }

    /// Ends every rank of the job, after saying why on this one's stderr.
    fn abort(&self, message: &str) -> ! {
        eprintln!("trainer: rank {}: {message}; ending the job", self.rank);
        self.world.abort(1)
    }

    /// Waits for `request` until `deadline`, then aborts with `silent()`'s message;
    /// `idle` runs between polls.
    fn wait<'a, B: ?Sized, S: Scope<'a>>(
        &self,
        mut request: Request<'a, B, S>,
        deadline: Instant,
        silent: &dyn Fn() -> String,
        idle: &dyn Fn(),
    ) {
        let mut pause = Pause::new();
        loop {
            match request.test() {
                Ok(_) => return,
                Err(pending) => request = pending,
            }
            if Instant::now() > deadline {
                self.abort(&silent());
            }
            idle();
            pause.pause();
        }
    }

    /// On a follower waiting for rank 0: answers rank 0's question whether it is there.
    fn answer_ping(&self) {
        let root = self.world.process_at_rank(0);
        if root.immediate_probe_with_tag(TAG_PING).is_some() {
            let _ = root.receive_vec_with_tag::<u8>(TAG_PING);
            root.send_with_tag(&[1u8][..], TAG_PONG);
        }
    }

    /// On rank 0 when a broadcast did not complete: the ranks that do not answer a ping
    /// within a few seconds (the broadcast waits for them), as "rank 2, 5".
    fn unanswering(&self) -> String {
        let window = self.timeout.min(PING_WINDOW);
        for rank in 1..self.size {
            // One byte: sent eagerly, so this returns even if the rank is stopped.
            self.world
                .process_at_rank(rank as i32)
                .send_with_tag(&[1u8][..], TAG_PING);
        }
        let deadline = Instant::now() + window;
        let mut answered = vec![false; self.size];
        answered[0] = true;
        let mut pause = Pause::new();
        while Instant::now() < deadline && answered.iter().any(|a| !a) {
            for (rank, done) in answered.iter_mut().enumerate().skip(1) {
                let process = self.world.process_at_rank(rank as i32);
                if !*done && process.immediate_probe_with_tag(TAG_PONG).is_some() {
                    let _ = process.receive_vec_with_tag::<u8>(TAG_PONG);
                    *done = true;
                }
            }
            pause.pause();
        }
        let silent: Vec<String> = (0..self.size)
            .filter(|&r| !answered[r])
            .map(|r| r.to_string())
            .collect();
        match silent.len() {
            0 => "a rank".into(),
            1 => format!("rank {}", silent[0]),
            _ => format!("ranks {}", silent.join(", ")),
        }
    }

    fn seconds(&self) -> String {
        format!("{:.0} s", self.timeout.as_secs_f64())
    }
}

/// Between polls: yield for the first 20 ms (an answer usually comes within that, and a
/// rank sleeping when it comes delays the transfer: a message beyond the eager limit
/// moves only while both ends poll), then sleep 200 us a time, so a rank that waits
/// long leaves its core to the ones still rolling out.
struct Pause {
    started: Instant,
}

impl Pause {
    fn new() -> Self {
        Self {
            started: Instant::now(),
        }
    }

    fn pause(&mut self) {
        if self.started.elapsed() < Duration::from_millis(20) {
            std::thread::yield_now();
        } else {
            std::thread::sleep(Duration::from_micros(200));
        }
    }
}

impl Coordinator for Mpi {
    fn ranks(&self) -> usize {
        self.size
    }

    fn broadcast(&mut self, message: &[u8]) -> Result<(), DistributedError> {
        let deadline = Instant::now() + self.timeout;
        let root = self.world.process_at_rank(0);
        let silent = || {
            format!(
                "{} did not take rank 0's order within {} and does not answer (hung or dead; RALLY_MPI_TIMEOUT_S sets the limit)",
                self.unanswering(),
                self.seconds()
            )
        };
        let mut length = message.len() as u64;
        mpi::request::scope(|scope| {
            self.wait(
                root.immediate_broadcast_into(scope, &mut length),
                deadline,
                &silent,
                &|| {},
            )
        });
        let mut bytes = message.to_vec();
        mpi::request::scope(|scope| {
            self.wait(
                root.immediate_broadcast_into(scope, &mut bytes[..]),
                deadline,
                &silent,
                &|| {},
            )
        });
        Ok(())
    }

    fn gather(&mut self) -> Result<Vec<Vec<u8>>, DistributedError> {
        let deadline = Instant::now() + self.timeout;
        let mut replies: Vec<Option<Vec<u8>>> = vec![None; self.size - 1];
        let mut pause = Pause::new();
        loop {
            for (index, slot) in replies.iter_mut().enumerate() {
                if slot.is_some() {
                    continue;
                }
                let process = self.world.process_at_rank(index as i32 + 1);
                if process.immediate_probe_with_tag(TAG_REPLY).is_some() {
                    *slot = Some(process.receive_vec_with_tag::<u8>(TAG_REPLY).0);
                }
            }
            let silent: Vec<String> = replies
                .iter()
                .enumerate()
                .filter(|(_, r)| r.is_none())
                .map(|(index, _)| (index + 1).to_string())
                .collect();
            if silent.is_empty() {
                return Ok(replies.into_iter().map(Option::unwrap).collect());
            }
            if Instant::now() > deadline {
                let ranks = if silent.len() == 1 { "rank" } else { "ranks" };
                self.abort(&format!(
                    "{ranks} {} sent no results within {} of rank 0's own (hung or dead; RALLY_MPI_TIMEOUT_S sets the limit)",
                    silent.join(", "),
                    self.seconds()
                ));
            }
            pause.pause();
        }
    }
}

impl Follower for Mpi {
    fn rank(&self) -> usize {
        self.rank
    }

    fn ranks(&self) -> usize {
        self.size
    }

    /// Waits up to twice the limit and a little: rank 0 itself waits up to the limit for
    /// the slowest rank before it sends the next order, and then for the answers to its
    /// pings, so when another rank hangs rank 0 says which first.
    fn receive(&mut self) -> Result<Vec<u8>, DistributedError> {
        let limit = 2 * self.timeout + PING_WINDOW + Duration::from_secs(5);
        let deadline = Instant::now() + limit;
        let root = self.world.process_at_rank(0);
        let silent = || {
            format!(
                "rank 0 sent nothing for {:.0} s (hung or dead; RALLY_MPI_TIMEOUT_S sets the limit)",
                limit.as_secs_f64()
            )
        };
        let mut length = 0u64;
        mpi::request::scope(|scope| {
            self.wait(
                root.immediate_broadcast_into(scope, &mut length),
                deadline,
                &silent,
                &|| self.answer_ping(),
            )
        });
        let mut bytes = vec![0u8; length as usize];
        mpi::request::scope(|scope| {
            self.wait(
                root.immediate_broadcast_into(scope, &mut bytes[..]),
                deadline,
                &silent,
                &|| self.answer_ping(),
            )
        });
        Ok(bytes)
    }

    fn reply(&mut self, message: &[u8]) -> Result<(), DistributedError> {
        let deadline = Instant::now() + 2 * self.timeout;
        let root = self.world.process_at_rank(0);
        mpi::request::scope(|scope| {
            self.wait(
                root.immediate_send_with_tag(scope, message, TAG_REPLY),
                deadline,
                &|| {
                    format!(
                        "rank 0 did not take this rank's results within {:.0} s",
                        2.0 * self.timeout.as_secs_f64()
                    )
                },
                &|| {},
            )
        });
        Ok(())
    }
}
