//! Evaluation of a fixed policy: the paper's columns S, H, J, A, V, JR, S-F, H-F, S-B, H-B.
//!
//! Episode seeds come from `seeds::eval_episode`, which lives in the half of the seed space
//! that training never touches, so no evaluation throw was seen in training whatever seeds
//! the two used.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use rally_policy::{AnyPolicy, ObsSums, PolicyParams, actions_to_velocities};
use serde::Serialize;

use crate::rewards::{RewardThresholds, RewardWeights};
use crate::rollout::{Environment, EnvironmentError, EpisodeOutcome, Job, WorkerPool};
use crate::seeds;
use crate::smoothness::JointRange;
use crate::stroke::Stroke;
use crate::trace::Side;
use rally_contract::robot::CONTROL_DT;

/// Rates are fractions in [0, 1]. `jerk`, `accel`, `vel` and `joint_range` are the paper's
/// J, A, V and JR in the reading that reproduces its Random-8-12-8 rows (docs/TRAINER.md,
/// "The paper's metrics"): per control step the maximum over the 8 joints of |v|,
/// |a| = |dv| / dt, and |da| (the step's change of that acceleration, i.e. jerk x dt),
/// averaged over each episode's steps and then over episodes; `joint_range` is the sum over
/// joints of max - min position over all episodes (m for the linear axes plus rad for
/// J1..J6). `jerk_si` is J in rad/s^3 (|da| / dt). Side rates are `None` when no throw
/// went to that side.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EvalReport {
    /// Evaluation throws run.
    pub episodes: usize,
    /// S: fraction of throws hit with the first bounce after the hit on the opponent's half.
    pub success: f64,
    /// H: fraction of throws the paddle hit.
    pub hit: f64,
    /// Returns by the rules (`rally_sim::EpisodeRecord::legal_success`).
    pub legal_success: f64,
    /// J: mean per-step max joint |da| (jerk x control dt, so rad/s^2), the paper's reading.
    pub jerk: f64,
    /// J in rad/s^3 (mean per-step max joint |da| / dt).
    pub jerk_si: f64,
    /// A: mean per-step max joint |acceleration| (rad/s^2; m/s^2 for the linear axes).
    pub accel: f64,
    /// V: mean per-step max joint |velocity| (rad/s; m/s for the linear axes).
    pub vel: f64,
    /// JR: sum over joints of max - min position over all episodes (m plus rad).
    pub joint_range: f64,
    /// The largest realised |acceleration| / limit over all joints, steps and episodes
    /// (at most 1 with the motor model on).
    pub max_accel_ratio: f64,
    /// Ball-link contacts over all episodes, and the episodes that had one.
    pub arm_contacts: u64,
    /// Episodes with at least one ball-link contact.
    pub arm_contact_episodes: usize,
    /// S of the forehand-side throws.
    pub success_forehand: Option<f64>,
    /// H of the forehand-side throws.
    pub hit_forehand: Option<f64>,
    /// S of the backhand-side throws.
    pub success_backhand: Option<f64>,
    /// H of the backhand-side throws.
    pub hit_backhand: Option<f64>,
    /// Throws that went to the forehand side (by landing x).
    pub forehand_episodes: usize,
    /// Throws that went to the backhand side (by landing x).
    pub backhand_episodes: usize,
    /// Bimodality: of the returned forehand-side (backhand-side) throws, the fraction
    /// returned with a forehand (backhand) stroke (`crate::stroke`); `None` when that side
    /// returned none.
    pub forehand_strokes_forehand_side: Option<f64>,
    /// Of the returned backhand-side throws, the fraction returned with a backhand stroke.
    pub backhand_strokes_backhand_side: Option<f64>,
    /// Hits by stroke over all episodes.
    pub forehand_stroke_hits: usize,
    /// Hits played with a backhand stroke, over all episodes.
    pub backhand_stroke_hits: usize,
    /// Episodes the simulator ended with an invalid ball state (counted as unsuccessful).
    pub invalid_episodes: usize,
    /// S and H by throw parameter (where the misses are): `THROW_BINS` equal-width bins of
    /// each parameter over the range the episodes span.
    pub by_throw: Vec<ThrowBin>,
}

/// Success and hit rate of the throws whose `parameter` lies in [low, high].
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ThrowBin {
    /// `landing_x`, `landing_y` (m) or `vy` (initial velocity along y, m/s).
    pub parameter: &'static str,
    /// Lower edge of the bin (unit of `parameter`).
    pub low: f64,
    /// Upper edge of the bin (included for the last bin).
    pub high: f64,
    /// Throws in the bin.
    pub episodes: usize,
    /// Success rate of the bin's throws, fraction in [0, 1].
    pub success: f64,
    /// Hit rate of the bin's throws, fraction in [0, 1].
    pub hit: f64,
}

/// Bins per throw parameter in [`EvalReport::by_throw`].
pub const THROW_BINS: usize = 5;

/// [`ThrowBin`]s of `bins` equal-width bins per parameter; the last bin includes its upper
/// edge, and a parameter that does not vary gets a single bin.
pub fn by_throw(outcomes: &[EpisodeOutcome], bins: usize) -> Vec<ThrowBin> {
    type Parameter = (&'static str, fn(&EpisodeOutcome) -> f64);
    let parameters: [Parameter; 3] = [
        ("landing_x", |o| o.landing_x),
        ("landing_y", |o| o.landing_y),
        ("vy", |o| o.throw_vy),
    ];
    let mut rows = Vec::new();
    if outcomes.is_empty() || bins == 0 {
        return rows;
    }
    for (parameter, value) in parameters {
        let low = outcomes.iter().map(value).fold(f64::INFINITY, f64::min);
        let high = outcomes.iter().map(value).fold(f64::NEG_INFINITY, f64::max);
        let count = if high > low { bins } else { 1 };
        let width = (high - low) / count as f64;
        let mut episodes = vec![0usize; count];
        let mut successes = vec![0usize; count];
        let mut hits = vec![0usize; count];
        for o in outcomes {
            let bin = if width > 0.0 {
                (((value(o) - low) / width) as usize).min(count - 1)
            } else {
                0
            };
            episodes[bin] += 1;
            successes[bin] += usize::from(o.success);
            hits[bin] += usize::from(o.hit);
        }
        for bin in 0..count {
            let n = episodes[bin].max(1) as f64;
            rows.push(ThrowBin {
                parameter,
                low: low + bin as f64 * width,
                high: if bin + 1 == count {
                    high
                } else {
                    low + (bin + 1) as f64 * width
                },
                episodes: episodes[bin],
                success: successes[bin] as f64 / n,
                hit: hits[bin] as f64 / n,
            });
        }
    }
    rows
}

/// The [`EvalReport`] of `outcomes` (all zero rates when there are none).
pub fn report(outcomes: &[EpisodeOutcome]) -> EvalReport {
    let n = outcomes.len();
    let mean = |f: &dyn Fn(&EpisodeOutcome) -> f64| {
        if n == 0 {
            0.0
        } else {
            outcomes.iter().map(f).sum::<f64>() / n as f64
        }
    };
    let mut range = JointRange::default();
    for o in outcomes {
        range.merge(&o.joint_range);
    }
    let side = |side: Side| {
        let of_side: Vec<&EpisodeOutcome> = outcomes
            .iter()
            .filter(|o| Side::of_landing_x(o.landing_x) == side)
            .collect();
        let count = of_side.len();
        let rate = |f: fn(&EpisodeOutcome) -> bool| {
            (count > 0).then(|| of_side.iter().filter(|o| f(o)).count() as f64 / count as f64)
        };
        (count, rate(|o| o.success), rate(|o| o.hit))
    };
    // Of a side's returned throws, the fraction returned with that side's stroke.
    let own_stroke = |side: Side, stroke: Stroke| {
        let returned: Vec<&EpisodeOutcome> = outcomes
            .iter()
            .filter(|o| o.success && Side::of_landing_x(o.landing_x) == side)
            .collect();
        let own = returned.iter().filter(|o| o.stroke == Some(stroke)).count();
        (!returned.is_empty()).then(|| own as f64 / returned.len() as f64)
    };
    let stroke_hits = |stroke: Stroke| outcomes.iter().filter(|o| o.stroke == Some(stroke)).count();
    let (forehand_episodes, success_forehand, hit_forehand) = side(Side::Forehand);
    let (backhand_episodes, success_backhand, hit_backhand) = side(Side::Backhand);
    EvalReport {
        episodes: n,
        success: mean(&|o| f64::from(u8::from(o.success))),
        hit: mean(&|o| f64::from(u8::from(o.hit))),
        legal_success: mean(&|o| f64::from(u8::from(o.legal_success))),
        jerk: mean(&|o| o.smoothness.jerk) * CONTROL_DT,
        jerk_si: mean(&|o| o.smoothness.jerk),
        max_accel_ratio: outcomes
            .iter()
            .map(|o| o.max_acceleration_ratio)
            .fold(0.0, f64::max),
        arm_contacts: outcomes.iter().map(|o| u64::from(o.arm_contacts)).sum(),
        arm_contact_episodes: outcomes.iter().filter(|o| o.arm_contacts > 0).count(),
        accel: mean(&|o| o.smoothness.acceleration),
        vel: mean(&|o| o.smoothness.velocity),
        joint_range: range.sum_of_ranges(),
        success_forehand,
        hit_forehand,
        success_backhand,
        hit_backhand,
        forehand_episodes,
        backhand_episodes,
        forehand_strokes_forehand_side: own_stroke(Side::Forehand, Stroke::Forehand),
        backhand_strokes_backhand_side: own_stroke(Side::Backhand, Stroke::Backhand),
        forehand_stroke_hits: stroke_hits(Stroke::Forehand),
        backhand_stroke_hits: stroke_hits(Stroke::Backhand),
        invalid_episodes: outcomes.iter().filter(|o| o.invalid_state).count(),
        by_throw: by_throw(outcomes, THROW_BINS),
    }
}

/// Runs `episodes` evaluation throws of `params` on the pool (whose environments already
/// have the wanted ball distribution).
pub fn evaluate<E: Environment>(
    pool: &mut WorkerPool<E>,
    params: &PolicyParams,
    episodes: usize,
    eval_seed: u64,
) -> Result<EvalReport, EnvironmentError> {
    let jobs: Vec<Job> = (0..episodes as u64)
        .map(|i| Job {
            direction: None,
            episode_seed: seeds::eval_episode(eval_seed, i),
        })
        .collect();
    let mut outcomes = Vec::with_capacity(episodes);
    run_fixed_policy(pool, params, &jobs, &mut outcomes)?;
    Ok(report(&outcomes))
}

/// [`evaluate`] with the throws split over every rank of `distribution` (the other ranks
/// resolve `context` to the same simulator and policy). The report is the same as
/// [`evaluate`]'s on one process.
pub fn evaluate_distributed<E: Environment>(
    pool: &mut WorkerPool<E>,
    distribution: Option<&mut crate::distributed::Distribution>,
    context: crate::distributed::Context,
    params: &PolicyParams,
    episodes: usize,
    eval_seed: u64,
) -> Result<EvalReport, crate::distributed::BatchError> {
    use crate::distributed::{Detail, JobPlan, Order, run_batch};
    use std::borrow::Cow;
    let plan = JobPlan::Eval {
        eval_seed,
        episodes: episodes as u64,
    };
    let mut jobs = Vec::with_capacity(episodes);
    plan.jobs(0..plan.groups(), &mut jobs);
    let order = Order {
        context,
        plan: Cow::Owned(plan),
        key: None,
        theta: Cow::Borrowed(params.flat()),
        normalizer: *params.normalizer(),
        detail: Detail::Full,
    };
    let mut outcomes = Vec::with_capacity(episodes);
    run_batch(
        distribution,
        &order,
        &jobs,
        pool,
        &|_| &[],
        &RewardWeights::default(),
        &RewardThresholds::default(),
        &mut outcomes,
    )?;
    Ok(report(&outcomes))
}

/// Runs `jobs` (unperturbed) with `params` as they are, normalizer included, into
/// `outcomes`. Returns are not looked at, so the reward weights are all off.
pub fn run_fixed_policy<E: Environment>(
    pool: &mut WorkerPool<E>,
    params: &PolicyParams,
    jobs: &[Job],
    outcomes: &mut Vec<EpisodeOutcome>,
) -> Result<(), EnvironmentError> {
    for worker in pool.workers_mut() {
        worker.set_normalizer(*params.normalizer());
    }
    pool.run(
        jobs,
        params.flat(),
        &|_| &[],
        &RewardWeights::default(),
        &RewardThresholds::default(),
        outcomes,
    )
}

/// Runs `episodes` evaluation throws of `policy` (either kind of blob, the hierarchical
/// baseline included), one environment and one copy of the policy per thread; the same
/// episode seeds as [`evaluate`], and, for a single network, the same report. Outcomes are
/// kept by episode index, so the report does not depend on the thread count.
pub fn evaluate_policy<E: Environment>(
    environments: Vec<E>,
    policy: &AnyPolicy,
    episodes: usize,
    eval_seed: u64,
) -> Result<EvalReport, EnvironmentError> {
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let per_thread: Vec<Vec<(usize, Result<EpisodeOutcome, EnvironmentError>)>> =
        std::thread::scope(|scope| {
            let handles: Vec<_> = environments
                .into_iter()
                .map(|mut env| {
                    let (next, failed) = (&next, &failed);
                    let mut policy = policy.clone();
                    scope.spawn(move || {
                        let mut done = Vec::new();
                        loop {
                            let index = next.fetch_add(1, Ordering::Relaxed);
                            if index >= episodes || failed.load(Ordering::Relaxed) {
                                return done;
                            }
                            let seed = seeds::eval_episode(eval_seed, index as u64);
                            let result = run_policy_episode(&mut env, &mut policy, seed);
                            if result.is_err() {
                                failed.store(true, Ordering::Relaxed);
                            }
                            done.push((index, result));
                        }
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|handle| handle.join().expect("an evaluation thread panicked"))
                .collect()
        });
    let mut results: Vec<(usize, Result<EpisodeOutcome, EnvironmentError>)> =
        per_thread.into_iter().flatten().collect();
    results.sort_by_key(|(index, _)| *index);
    let mut outcomes = Vec::with_capacity(episodes);
    for (_, result) in results {
        outcomes.push(result?);
    }
    Ok(report(&outcomes))
}

/// One episode of `policy` from `episode_seed`, scored with the rewards off.
fn run_policy_episode<E: Environment>(
    env: &mut E,
    policy: &mut AnyPolicy,
    episode_seed: u64,
) -> Result<EpisodeOutcome, EnvironmentError> {
    let mut observation = env.reset(episode_seed)?;
    policy.reset();
    let mut obs_sums = ObsSums::new();
    loop {
        obs_sums
            .push(&observation.to_array())
            .map_err(EnvironmentError::Statistics)?;
        let input = observation.to_f32();
        let actions = policy.act(&input).map_err(EnvironmentError::Act)?;
        match env.step(&actions_to_velocities(&actions))? {
            Some(next) => observation = next,
            None => break,
        }
    }
    Ok(EpisodeOutcome::of(
        &env.trace(),
        &obs_sums,
        &RewardWeights::default(),
        &RewardThresholds::default(),
    ))
}

fn percent(rate: Option<f64>) -> String {
    rate.map_or_else(|| "-".into(), |r| format!("{:.1}", 100.0 * r))
}

impl EvalReport {
    /// S and H per throw-parameter bin, one line each (rates in %).
    pub fn throw_table(&self) -> String {
        let mut out = format!(
            "{:<10} {:>16} {:>8} {:>6} {:>6}\n",
            "throw", "range", "episodes", "S", "H"
        );
        for bin in &self.by_throw {
            out += &format!(
                "{:<10} {:>16} {:>8} {:>6} {:>6}\n",
                bin.parameter,
                format!("[{:.2}, {:.2}]", bin.low, bin.high),
                bin.episodes,
                percent(Some(bin.success)),
                percent(Some(bin.hit)),
            );
        }
        out
    }

    /// The paper's table row (rates in %), legal S, and the robot's honesty figures.
    pub fn table(&self) -> String {
        format!(
            "{:>6} {:>6} {:>8} {:>8} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>7}\n{:>6} {:>6} {:>8.2} {:>8.2} {:>6.2} {:>6.2} {:>6} {:>6} {:>6} {:>6} {:>7}\nmax acceleration / limit {:.3}; ball-arm contacts {} in {} episodes\nstrokes: {} forehand and {} backhand hits; returns with the side's own stroke: forehand side {}%, backhand side {}%\n",
            "S",
            "H",
            "J",
            "A",
            "V",
            "JR",
            "S-F",
            "H-F",
            "S-B",
            "H-B",
            "legal S",
            percent(Some(self.success)),
            percent(Some(self.hit)),
            self.jerk,
            self.accel,
            self.vel,
            self.joint_range,
            percent(self.success_forehand),
            percent(self.hit_forehand),
            percent(self.success_backhand),
            percent(self.hit_backhand),
            percent(Some(self.legal_success)),
            self.max_accel_ratio,
            self.arm_contacts,
            self.arm_contact_episodes,
            self.forehand_stroke_hits,
            self.backhand_stroke_hits,
            percent(self.forehand_strokes_forehand_side),
            percent(self.backhand_strokes_backhand_side),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rewards::RewardTerms;
    use crate::smoothness::EpisodeSmoothness;
    use rally_policy::ObsStats;

    fn outcome(landing_x: f64, hit: bool, success: bool, v: f64, top: f64) -> EpisodeOutcome {
        thrown(landing_x, -0.6, -6.0, hit, success, v, top)
    }

    fn thrown(
        landing_x: f64,
        landing_y: f64,
        throw_vy: f64,
        hit: bool,
        success: bool,
        v: f64,
        top: f64,
    ) -> EpisodeOutcome {
        let mut joint_range = JointRange::default();
        let mut p = [[0.0; 8]; 2];
        p[1][2] = top;
        joint_range.extend(&p);
        EpisodeOutcome {
            episode_return: 0.0,
            hit,
            success,
            legal_success: success,
            arm_contacts: 0,
            max_acceleration_ratio: 0.0,
            steps: 10,
            landing_x,
            landing_y,
            throw_vy,
            invalid_state: false,
            stroke: hit.then_some(if landing_x >= 0.0 {
                Stroke::Forehand
            } else {
                Stroke::Backhand
            }),
            terms: RewardTerms::default(),
            smoothness: EpisodeSmoothness {
                velocity: v,
                acceleration: 2.0 * v,
                jerk: 3.0 * v,
            },
            joint_range,
            obs_stats: ObsStats::default(),
        }
    }

    #[test]
    fn columns_follow_their_definitions() {
        let outcomes = [
            outcome(0.5, true, true, 1.0, 0.5),
            outcome(0.1, true, false, 2.0, 1.0),
            outcome(-0.1, false, false, 3.0, -0.5),
            outcome(-0.6, true, true, 6.0, 0.0),
        ];
        let r = report(&outcomes);
        assert_eq!(r.episodes, 4);
        assert_eq!(r.success, 0.5);
        assert_eq!(r.hit, 0.75);
        assert_eq!(r.vel, 3.0);
        assert_eq!(r.accel, 6.0);
        assert_eq!(r.jerk_si, 9.0);
        assert!((r.jerk - 0.09).abs() < 1e-15);
        // J1 spans -0.5..1.0 over all episodes.
        assert_eq!(r.joint_range, 1.5);
        assert_eq!((r.forehand_episodes, r.backhand_episodes), (2, 2));
        assert_eq!(r.success_forehand, Some(0.5));
        assert_eq!(r.hit_forehand, Some(1.0));
        assert_eq!(r.success_backhand, Some(0.5));
        assert_eq!(r.hit_backhand, Some(0.5));
        assert_eq!(r.invalid_episodes, 0);
        let mut with_invalid = outcomes;
        with_invalid[1].invalid_state = true;
        assert_eq!(report(&with_invalid).invalid_episodes, 1);
        let only_forehand = report(&outcomes[..2]);
        assert_eq!(only_forehand.success_backhand, None);
        assert_eq!(only_forehand.backhand_strokes_backhand_side, None);
        // Bimodality: each side's one return was played with that side's stroke; then the
        // backhand-side return played with a forehand stroke.
        assert_eq!(r.forehand_strokes_forehand_side, Some(1.0));
        assert_eq!(r.backhand_strokes_backhand_side, Some(1.0));
        assert_eq!((r.forehand_stroke_hits, r.backhand_stroke_hits), (2, 1));
        let mut reaching_across = outcomes;
        reaching_across[3].stroke = Some(Stroke::Forehand);
        let across = report(&reaching_across);
        assert_eq!(across.backhand_strokes_backhand_side, Some(0.0));
        assert_eq!(
            (across.forehand_stroke_hits, across.backhand_stroke_hits),
            (3, 0)
        );
        let json = serde_json::to_value(&r).unwrap();
        for key in [
            "success",
            "hit",
            "jerk",
            "accel",
            "vel",
            "joint_range",
            "success_forehand",
            "hit_forehand",
            "success_backhand",
            "hit_backhand",
            "backhand_strokes_backhand_side",
        ] {
            assert!(json.get(key).is_some(), "{key}");
        }
        assert!(r.table().contains("50.0"));
    }

    #[test]
    fn rates_by_throw_parameter_bin_locate_the_misses() {
        // Landing y spans [-1.0, -0.5]: the two throws nearest the net (y >= -0.6) are the
        // misses; landing x and vy do not vary (one bin each).
        let outcomes: Vec<EpisodeOutcome> = [-1.0, -0.88, -0.78, -0.68, -0.58, -0.5]
            .iter()
            .map(|&y| thrown(0.3, y, -6.0, y < -0.65, y < -0.85, 1.0, 0.0))
            .collect();
        let bins = by_throw(&outcomes, 5);
        let of = |name: &str| {
            bins.iter()
                .filter(|b| b.parameter == name)
                .collect::<Vec<_>>()
        };
        assert_eq!(of("landing_x").len(), 1);
        assert_eq!(of("landing_x")[0].episodes, 6);
        assert_eq!(of("vy").len(), 1);
        let y = of("landing_y");
        assert_eq!(y.len(), 5);
        assert_eq!(y.iter().map(|b| b.episodes).sum::<usize>(), 6);
        assert!((y[0].low + 1.0).abs() < 1e-12 && (y[4].high + 0.5).abs() < 1e-12);
        // [-1.0, -0.9) holds -1.0; the last bin [-0.6, -0.5] holds -0.58 and -0.5.
        assert_eq!((y[0].episodes, y[0].hit, y[0].success), (1, 1.0, 1.0));
        assert_eq!((y[4].episodes, y[4].hit), (2, 0.0));
        let report = report(&outcomes);
        assert_eq!(report.by_throw, bins);
        assert!(report.throw_table().contains("landing_y"));
        assert!(by_throw(&[], 5).is_empty());
    }
}
