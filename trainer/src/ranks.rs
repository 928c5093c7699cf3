//! How this process takes part in a job: alone (the default build, or no MPI launcher), or
//! as one rank of an MPI job (`--features mpi` under `mpirun`), rank 0 leading and the
//! others serving its orders (rally_trainer::distributed).

use rally_trainer::distributed::Distribution;
#[cfg(feature = "mpi")]
use rally_trainer::distributed::{Follower, handshake_coordinator, handshake_follower};

use crate::Failure;

pub enum Part {
    /// The whole job.
    Alone,
    /// Rank 0 of an MPI job: its output is the job's.
    #[cfg_attr(not(feature = "mpi"), allow(dead_code))]
    Lead(Distribution),
    /// Another rank: serves rank 0's orders and prints nothing.
    #[cfg(feature = "mpi")]
    Follow(crate::mpi_link::Mpi),
}

impl Part {
    /// The distribution of a leading rank with other ranks to lead.
    pub fn distribution(self) -> Option<Distribution> {
        match self {
            Part::Lead(d) => Some(d),
            _ => None,
        }
    }
}

/// The ranks of the MPI job that started this process, by the launcher's environment
/// (before, or without, MPI): None when no launcher did.
fn launcher_size() -> Option<usize> {
    ["OMPI_COMM_WORLD_SIZE", "PMI_SIZE"]
        .iter()
        .find_map(|name| std::env::var(name).ok()?.parse().ok())
}

/// This process's rank by the launcher's environment.
fn launcher_rank() -> usize {
    ["OMPI_COMM_WORLD_RANK", "PMIX_RANK", "PMI_RANK"]
        .iter()
        .find_map(|name| std::env::var(name).ok()?.parse().ok())
        .unwrap_or(0)
}

/// Whether an MPI launcher started this process as one of several ranks.
pub fn several_ranks() -> bool {
    launcher_size().is_some_and(|n| n > 1)
}

/// Whether this process is one rank of an MPI job that is not rank 0: commands that do not
/// run over MPI run on rank 0 alone, and the other ranks leave at once.
pub fn idle_rank() -> bool {
    launcher_size().is_some_and(|n| n > 1) && launcher_rank() != 0
}

/// Joins the job: under an MPI launcher (MPI builds) initializes MPI and checks that every
/// rank loaded the same `what` (`loaded`: its digest, or why this rank could not load
/// it), refusing the job on every rank otherwise. Alone, a failure to load is returned as
/// it is.
pub fn join(loaded: Result<String, Failure>, what: &str) -> Result<Part, Failure> {
    #[cfg(feature = "mpi")]
    if crate::mpi_link::launched() {
        let mut mpi = crate::mpi_link::Mpi::initialize().map_err(crate::failed)?;
        let own = loaded
            .as_ref()
            .map(String::as_str)
            .map_err(|f| f.message.as_str());
        if mpi.rank() == 0 {
            let refused = handshake_coordinator(&mut mpi, own, what);
            let failure = match (refused, loaded) {
                (Ok(()), Ok(_)) => return Ok(Part::Lead(Distribution::new(Box::new(mpi)))),
                (Err(e), Err(own)) => Failure {
                    code: own.code,
                    message: e.to_string(),
                },
                (Err(e), Ok(_)) => crate::bad_input(e),
                (Ok(()), Err(own)) => own,
            };
            // Said now, before MPI_Finalize: the other ranks leave (non-zero) once rank 0
            // reaches it, and mpirun then ends this process too, maybe before main prints.
            eprintln!("trainer: {}", failure.message);
            return Err(Failure {
                code: failure.code,
                message: String::new(),
            });
        }
        return match handshake_follower(&mut mpi, own) {
            Ok(()) => Ok(Part::Follow(mpi)),
            // Rank 0 says why.
            Err(_) => Err(Failure {
                code: loaded.err().map_or(2, |f| f.code),
                message: String::new(),
            }),
        };
    }
    let _ = what;
    // A build without MPI under mpirun -n N would run N copies of the job into one run
    // directory: refused, rank 0 saying why.
    if let Some(ranks) = launcher_size().filter(|&n| n > 1) {
        return Err(Failure {
            code: 2,
            message: if launcher_rank() == 0 {
                format!(
                    "started as one of {ranks} MPI ranks, but this trainer was built without MPI: build it with `cargo build --release -p trainer --features mpi`"
                )
            } else {
                String::new()
            },
        });
    }
    loaded.map(|_| Part::Alone)
}

/// The line rank 0 adds to a distributed run's summary: what crossed the wire and where
/// its time went, per update.
pub fn traffic_line(distribution: &Distribution, updates: u64) -> String {
    let t = distribution.traffic();
    let ranks = distribution.ranks();
    if updates == 0 {
        return String::new();
    }
    let per = |v: f64| v / updates as f64;
    if ranks == 1 {
        return format!(
            "\non 1 rank, per update ({} batches in {updates} updates): rollouts {:.1} ms",
            t.batches,
            1e3 * per(t.own_rollouts_s)
        );
    }
    format!(
        "\nover {ranks} ranks, per update ({} batches in {updates} updates): broadcast {:.0} bytes to each rank, each other rank sent {:.0} bytes; rank 0's own rollouts {:.1} ms, waiting for the others {:.1} ms, encoding and decoding {:.2} ms, broadcast {:.2} ms",
        t.batches,
        per(t.broadcast_bytes as f64),
        per(t.gathered_bytes as f64) / (ranks - 1) as f64,
        1e3 * per(t.own_rollouts_s),
        1e3 * per(t.wait_s),
        1e3 * per(t.serialize_s),
        1e3 * per(t.broadcast_s),
    )
}

/// A follower's loop, with its failures as rank `rank`'s.
#[cfg(feature = "mpi")]
pub fn follow(
    mut mpi: crate::mpi_link::Mpi,
    threads: usize,
    resolve: &mut dyn FnMut(
        &rally_trainer::distributed::Context,
    ) -> Result<
        rally_trainer::distributed::Setting,
        rally_trainer::distributed::ResolveError,
    >,
) -> Result<String, Failure> {
    let rank = mpi.rank();
    rally_trainer::distributed::serve(&mut mpi as &mut dyn Follower, threads, resolve, &|s| {
        rally_trainer::sim_env::SimEnvironment::new(s.sim.clone())
    })
    .map_err(|e| crate::failed(format!("rank {rank}: {e}")))?;
    Ok(String::new())
}
