//! The MPI transport's costs on this machine, for the scaling model (docs/TRAINER.md,
//! "Beyond one machine"): rank 0 broadcasts a message of each size and gathers one answer
//! of each size from every other rank, over the trainer's own link (two MPI_Ibcast, one
//! MPI_Isend a rank, polled); prints the median round trips as JSON.
//!
//!     cargo build --release -p trainer --features mpi
//!     mpirun -n 2 target/release/mpi_bench

#[path = "../mpi_link.rs"]
#[allow(dead_code)]
mod mpi_link;

use std::time::Instant;

use rally_trainer::distributed::{Coordinator, Follower};

const ROUNDS: usize = 400;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let mut mpi = mpi_link::Mpi::initialize().expect("MPI starts");
    let rank = mpi.rank();
    let ranks = Coordinator::ranks(&mpi);
    // The update-weights alternative (top_directions x 8 + key), the forehand order, a
    // bigger network's order; answers: nothing, and one rank's share of a forehand update
    // over 2 ranks (750 episodes x 193 bytes).
    let broadcasts = [488usize, 4054, 40_000];
    let answers = [1usize, 144_750];
    let mut rows = Vec::new();
    for &down in &broadcasts {
        for &up in &answers {
            let message = vec![7u8; down];
            let answer = vec![3u8; up];
            let mut times = Vec::with_capacity(ROUNDS);
            for _ in 0..ROUNDS {
                if rank == 0 {
                    let started = Instant::now();
                    mpi.broadcast(&message).unwrap();
                    let got = mpi.gather().unwrap();
                    times.push(started.elapsed().as_secs_f64());
                    assert!(got.iter().all(|g| g.len() == up));
                } else {
                    let got = mpi.receive().unwrap();
                    assert_eq!(got.len(), down);
                    mpi.reply(&answer).unwrap();
                }
            }
            if rank == 0 {
                rows.push(serde_json::json!({
                    "broadcast_bytes": down,
                    "answer_bytes": up,
                    "round_trip_s": median(times),
                }));
            }
        }
    }
    if rank == 0 {
        println!(
            "{}",
            serde_json::json!({ "ranks": ranks, "rounds": ROUNDS, "round_trips": rows })
        );
    }
}
