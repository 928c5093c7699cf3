//! The distributed rollouts (what `mpirun` runs) over an in-process transport: ranks are
//! threads that exchange the same bytes MPI carries. Results must not depend on the rank
//! count, including a resume on another one; a rank's failure names it; the split is
//! balanced. trainer/tests/mpi.rs runs the same over real MPI processes.

mod common;

use std::collections::BTreeMap;
use std::sync::atomic::AtomicBool;
use std::sync::mpsc::{Receiver, Sender, channel};

use common::{ToyEnv, scratch_dir, toy_experiment};
use rally_trainer::checkpoint::Checkpoint;
use rally_trainer::config::Experiment;
use rally_trainer::distributed::{
    Context, Coordinator, DistributedError, Distribution, Follower, Setting, handshake_coordinator,
    handshake_follower, serve, share,
};
use rally_trainer::metrics_log::{UpdateMetrics, read_metrics};
use rally_trainer::rollout::{EnvironmentError, Worker, WorkerPool};
use rally_trainer::train::{Trainer, initial_params};

struct ChannelCoordinator {
    to: Vec<Sender<Vec<u8>>>,
    from: Receiver<(usize, Vec<u8>)>,
}

impl Coordinator for ChannelCoordinator {
    fn ranks(&self) -> usize {
        self.to.len() + 1
    }
    fn broadcast(&mut self, message: &[u8]) -> Result<(), DistributedError> {
        for to in &self.to {
            to.send(message.to_vec())
                .map_err(|_| DistributedError::Transport("a rank is gone".into()))?;
        }
        Ok(())
    }
    fn gather(&mut self) -> Result<Vec<Vec<u8>>, DistributedError> {
        let mut got = BTreeMap::new();
        while got.len() < self.to.len() {
            let (rank, bytes) = self
                .from
                .recv_timeout(std::time::Duration::from_secs(60))
                .map_err(|_| DistributedError::Transport("a rank sent nothing for 60 s".into()))?;
            assert!(
                got.insert(rank, bytes).is_none(),
                "rank {rank} answered twice"
            );
        }
        Ok(got.into_values().collect())
    }
}

struct ChannelFollower {
    rank: usize,
    ranks: usize,
    from: Receiver<Vec<u8>>,
    to: Sender<(usize, Vec<u8>)>,
}

impl Follower for ChannelFollower {
    fn rank(&self) -> usize {
        self.rank
    }
    fn ranks(&self) -> usize {
        self.ranks
    }
    fn receive(&mut self) -> Result<Vec<u8>, DistributedError> {
        self.from
            .recv()
            .map_err(|_| DistributedError::Transport("rank 0 is gone".into()))
    }
    fn reply(&mut self, message: &[u8]) -> Result<(), DistributedError> {
        self.to
            .send((self.rank, message.to_vec()))
            .map_err(|_| DistributedError::Transport("rank 0 is gone".into()))
    }
}

/// A coordinator and `ranks - 1` followers.
fn link(ranks: usize) -> (ChannelCoordinator, Vec<ChannelFollower>) {
    let (to_zero, from) = channel();
    let mut to = Vec::new();
    let mut followers = Vec::new();
    for rank in 1..ranks {
        let (tx, rx) = channel();
        to.push(tx);
        followers.push(ChannelFollower {
            rank,
            ranks,
            from: rx,
            to: to_zero.clone(),
        });
    }
    (ChannelCoordinator { to, from }, followers)
}

fn make() -> Result<ToyEnv, EnvironmentError> {
    Ok(ToyEnv::new())
}

/// Serves `experiment` on a follower thread until rank 0 says stop; `fail_at_stage`
/// makes this rank fail its setting of that stage.
fn follow(
    mut follower: ChannelFollower,
    experiment: Experiment,
    fail_at_stage: Option<u32>,
) -> std::thread::JoinHandle<Result<(), DistributedError>> {
    std::thread::spawn(move || {
        handshake_follower(
            &mut follower,
            Ok(&rally_trainer::distributed::digest(&experiment.to_toml())),
        )?;
        serve(
            &mut follower,
            1,
            &mut |context| match *context {
                Context::Stage { stage, .. } if Some(stage) == fail_at_stage => {
                    Err("this rank cannot run that stage".to_string())
                }
                Context::Stage { stage, .. } => {
                    Setting::of_stage(&experiment, stage as usize).map_err(|e| e.to_string())
                }
                Context::Eval { .. } => {
                    let policy = initial_params(&experiment).map_err(|e| e.to_string())?;
                    Ok(Setting::evaluation(
                        experiment
                            .sim_config(rally_sim::BallDistribution::Forehand)
                            .map_err(|e| e.to_string())?,
                        &policy,
                    ))
                }
            },
            &|_| make(),
        )
    })
}

/// Trains the toy for `run_for` more updates (of 6) on `ranks` ranks, 2 threads on rank 0.
fn train(dir: &std::path::Path, run_for: Option<u64>, resume: bool, ranks: usize) -> Checkpoint {
    train_experiment(toy_experiment(6), dir, run_for, resume, ranks)
}

fn train_experiment(
    experiment: Experiment,
    dir: &std::path::Path,
    run_for: Option<u64>,
    resume: bool,
    ranks: usize,
) -> Checkpoint {
    let mut trainer = Trainer::start(experiment.clone(), dir, resume, 2, &make).unwrap();
    let (mut coordinator, followers) = link(ranks);
    let handles: Vec<_> = followers
        .into_iter()
        .map(|f| follow(f, experiment.clone(), None))
        .collect();
    let digest = rally_trainer::distributed::digest(&experiment.to_toml());
    if ranks > 1 {
        handshake_coordinator(&mut coordinator, Ok(&digest), "the experiment").unwrap();
    }
    trainer.distribute(Distribution::new(Box::new(coordinator)), 0);
    trainer
        .run(run_for, &AtomicBool::new(false), &mut |_| {})
        .unwrap();
    let mut distribution = trainer.take_distribution().unwrap();
    if ranks > 1 {
        let traffic = distribution.traffic();
        assert!(
            traffic.batches > 0 && traffic.gathered_bytes > 0,
            "{traffic:?}"
        );
        distribution.stop().unwrap();
    }
    for handle in handles {
        handle.join().unwrap().unwrap();
    }
    Checkpoint::load(&dir.join("checkpoints/latest.json")).unwrap()
}

/// The metrics without the wall-clock fields.
fn untimed(dir: &std::path::Path) -> Vec<UpdateMetrics> {
    read_metrics(&dir.join("metrics.jsonl"))
        .unwrap()
        .into_iter()
        .map(|m| UpdateMetrics {
            wall_s: 0.0,
            episodes_per_s: 0.0,
            ..m
        })
        .collect()
}

#[test]
fn results_do_not_depend_on_the_rank_count() {
    let one = scratch_dir("dist-one");
    let reference = {
        let experiment = toy_experiment(6);
        let mut trainer = Trainer::start(experiment, &one, false, 3, &make).unwrap();
        trainer
            .run(None, &AtomicBool::new(false), &mut |_| {})
            .unwrap();
        Checkpoint::load(&one.join("checkpoints/latest.json")).unwrap()
    };
    assert_eq!(reference.stage, 1, "the run crosses a stage change");
    // 6 directions over 4 ranks: shares of 1, 2, 1, 2.
    for ranks in [1, 2, 3, 4] {
        let dir = scratch_dir(&format!("dist-{ranks}"));
        let got = train(&dir, None, false, ranks);
        assert_eq!(
            got.es, reference.es,
            "{ranks} ranks: theta, moments, statistics"
        );
        assert_eq!(
            (got.stage, got.stage_start_update, got.episodes, &got.best),
            (
                reference.stage,
                reference.stage_start_update,
                reference.episodes,
                &reference.best
            ),
            "{ranks} ranks"
        );
        assert_eq!(untimed(&dir), untimed(&one), "{ranks} ranks: metrics");
    }
}

#[test]
fn a_resume_on_another_rank_count_continues_bit_identically() {
    let straight = scratch_dir("dist-straight");
    let reference = train(&straight, None, false, 1);
    let split = scratch_dir("dist-split");
    assert_eq!(train(&split, Some(2), false, 3).es.update, 2);
    assert_eq!(train(&split, Some(2), true, 2).es.update, 4);
    let resumed = train(&split, None, true, 4);
    assert_eq!(resumed.es, reference.es);
    assert_eq!(untimed(&split), untimed(&straight));
}

#[test]
fn plain_gaussian_directions_do_not_depend_on_the_rank_count() {
    // Without orthogonalization each rank (and rank 0's step) generates only the
    // directions it needs.
    let mut experiment = toy_experiment(6);
    experiment.es.orthogonal = false;
    let one = scratch_dir("dist-plain-1");
    let reference = train_experiment(experiment.clone(), &one, None, false, 1);
    for ranks in [2, 3, 4] {
        let dir = scratch_dir(&format!("dist-plain-{ranks}"));
        let got = train_experiment(experiment.clone(), &dir, None, false, ranks);
        assert_eq!(got.es, reference.es, "{ranks} ranks");
        assert_eq!(untimed(&dir), untimed(&one), "{ranks} ranks");
    }
}

#[test]
fn missed_throw_replay_does_not_depend_on_the_rank_count() {
    let mut experiment = toy_experiment(6);
    for stage in &mut experiment.stages {
        stage.replay = Some(rally_trainer::replay::ReplayConfig {
            fraction: 0.5,
            capacity: 16,
        });
    }
    let one = scratch_dir("dist-replay-1");
    let three = scratch_dir("dist-replay-3");
    let a = train_experiment(experiment.clone(), &one, None, false, 1);
    let b = train_experiment(experiment, &three, None, false, 3);
    assert!(!a.replay.is_empty() || untimed(&one).iter().any(|m| m.replayed > Some(0)));
    assert_eq!((a.es, a.replay), (b.es, b.replay));
    assert_eq!(untimed(&one), untimed(&three));
}

#[test]
fn a_failing_rank_ends_the_run_with_its_error() {
    let dir = scratch_dir("dist-fail");
    let experiment = toy_experiment(6);
    let mut trainer = Trainer::start(experiment.clone(), &dir, false, 1, &make).unwrap();
    let (coordinator, followers) = link(3);
    let handles: Vec<_> = followers
        .into_iter()
        .map(|f| {
            let fail = (f.rank == 2).then_some(1);
            let experiment = experiment.clone();
            std::thread::spawn(move || {
                let mut f = f;
                serve(
                    &mut f,
                    1,
                    &mut |context| match *context {
                        Context::Stage { stage, .. } if Some(stage) == fail => {
                            Err("this rank cannot run that stage".to_string())
                        }
                        Context::Stage { stage, .. } => {
                            Setting::of_stage(&experiment, stage as usize)
                                .map_err(|e| e.to_string())
                        }
                        Context::Eval { .. } => Err("no evaluation here".to_string()),
                    },
                    &|_| make(),
                )
            })
        })
        .collect();
    trainer.distribute(Distribution::new(Box::new(coordinator)), 0);
    let error = trainer
        .run(None, &AtomicBool::new(false), &mut |_| {})
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("rank 2") && error.contains("cannot run that stage"),
        "{error}"
    );
    // The stage changed after update 3: the checkpoint of update 2 is the last.
    assert_eq!(
        Checkpoint::load(&dir.join("checkpoints/latest.json"))
            .unwrap()
            .es
            .update,
        2
    );
    trainer.take_distribution().unwrap().stop().unwrap();
    for handle in handles {
        handle.join().unwrap().unwrap();
    }
}

#[test]
fn a_rank_with_another_experiment_is_refused() {
    let experiment = toy_experiment(6);
    let mut other = experiment.clone();
    other.es.sigma *= 2.0;
    let (mut coordinator, followers) = link(3);
    let handles: Vec<_> = followers
        .into_iter()
        .map(|mut f| {
            let mine = if f.rank == 2 { &other } else { &experiment };
            let digest = rally_trainer::distributed::digest(&mine.to_toml());
            std::thread::spawn(move || handshake_follower(&mut f, Ok(&digest)))
        })
        .collect();
    let digest = rally_trainer::distributed::digest(&experiment.to_toml());
    let error = handshake_coordinator(&mut coordinator, Ok(&digest), "the experiment")
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("rank 2") && !error.contains("rank 1"),
        "{error}"
    );
    for handle in handles {
        let refused = handle.join().unwrap().unwrap_err().to_string();
        assert!(refused.contains("differs between ranks"), "{refused}");
    }
}

#[test]
fn a_distributed_evaluation_reports_what_one_process_does() {
    let experiment = toy_experiment(6);
    let policy = initial_params(&experiment).unwrap();
    let pool = || WorkerPool::new(vec![Worker::paired(ToyEnv::new(), ToyEnv::new(), &policy)]);
    let alone = rally_trainer::eval::evaluate(&mut pool(), &policy, 37, 5).unwrap();
    let (coordinator, followers) = link(3);
    let handles: Vec<_> = followers
        .into_iter()
        .map(|f| follow(f, experiment.clone(), None))
        .collect();
    let mut distribution = Distribution::new(Box::new(coordinator));
    // follow() starts with the handshake.
    handshake_coordinator(
        &mut DistributionLink(&mut distribution),
        Ok(&rally_trainer::distributed::digest(&experiment.to_toml())),
        "x",
    )
    .ok();
    let spread = rally_trainer::eval::evaluate_distributed(
        &mut pool(),
        Some(&mut distribution),
        Context::Eval {
            run: 0,
            disturbed: false,
        },
        &policy,
        37,
        5,
    )
    .unwrap();
    assert_eq!(spread, alone);
    distribution.stop().unwrap();
    for handle in handles {
        handle.join().unwrap().unwrap();
    }
}

/// Handshakes through a distribution's link (the test builds the distribution first).
struct DistributionLink<'a>(&'a mut Distribution);

impl Coordinator for DistributionLink<'_> {
    fn ranks(&self) -> usize {
        self.0.ranks()
    }
    fn broadcast(&mut self, message: &[u8]) -> Result<(), DistributedError> {
        self.0.link_mut().broadcast(message)
    }
    fn gather(&mut self) -> Result<Vec<Vec<u8>>, DistributedError> {
        self.0.link_mut().gather()
    }
}

#[test]
fn shares_are_contiguous_and_balanced() {
    for groups in [0, 1, 5, 125, 1000] {
        for ranks in 1..=17 {
            let shares: Vec<_> = (0..ranks).map(|r| share(groups, ranks, r)).collect();
            assert_eq!(shares[0].start, 0);
            assert_eq!(shares[ranks - 1].end, groups);
            for pair in shares.windows(2) {
                assert_eq!(pair[0].end, pair[1].start);
            }
            let sizes: Vec<usize> = shares.iter().map(|s| s.len()).collect();
            let (min, max) = (sizes.iter().min().unwrap(), sizes.iter().max().unwrap());
            assert!(max - min <= 1, "{groups} over {ranks}: {sizes:?}");
        }
    }
}
