//! `policy-process serve`: the policy end of the 100 Hz loop. The runtime's serve loop owns
//! the transport and the parameter swaps; this module only adapts [`AnyPolicy`] (a single
//! network or the hierarchical baseline) to its [`PolicyBackend`] and validates blobs with
//! [`PolicyBlob::parse`].

use rally_policy::{ActError, AnyPolicy, BlobError, PolicyBlob, actions_to_velocities};
use rally_runtime::cli::PolicyServeArgs;
use rally_runtime::loops::policy_loop::{PolicyBackend, PolicyLoopConfig, serve_policy};
use shm_schemas::frames::ObservationFrame;
use shm_schemas::robot::JOINT_COUNT;

/// A running policy and the parsed blob it was built from. The blob travels with it so
/// that, at a swap, the running policy can adopt it in place ([`AnyPolicy::adopt`]) instead
/// of being replaced by a policy with an empty history.
struct ServedPolicy {
    policy: AnyPolicy,
    blob: PolicyBlob,
    hash: u64,
    /// A second policy of the same blob that [`PolicyBackend::warm`] steps on the last
    /// observation, so that the whole act path (conversion, normalizer, network, filter) is
    /// in the instruction cache and the branch predictors when the next observation comes;
    /// the running policy is never stepped outside `act`.
    understudy: AnyPolicy,
    last_observation: ObservationFrame,
}

/// Parses and validates a blob and builds the ready-to-act policy (runs on the runtime's
/// parameter thread, never on the control thread). The complete policy is built even though
/// a same-architecture swap only uses `blob`: a blob of another kind or architecture
/// replaces the running policy whole.
fn build(bytes: &[u8]) -> Result<ServedPolicy, BlobError> {
    let blob = PolicyBlob::parse(bytes)?;
    let policy = AnyPolicy::new(&blob);
    Ok(ServedPolicy {
        understudy: policy.clone(),
        policy,
        hash: blob.hash_u64(),
        blob,
        last_observation: ObservationFrame::ZERO,
    })
}

impl PolicyBackend for ServedPolicy {
    fn param_hash(&self) -> u64 {
        self.hash
    }

    fn reset(&mut self) {
        self.policy.reset();
    }

    type ActError = ActError;

    fn act(
        &mut self,
        observation: &ObservationFrame,
        velocities: &mut [f64; JOINT_COUNT],
    ) -> Result<(), ActError> {
        self.last_observation = *observation;
        act_on(&mut self.policy, observation, velocities)
    }

    /// Same kind and architecture(s): the running policy takes the new weights,
    /// normalizers, filter cutoffs (and rule) in place (no allocation) and keeps its
    /// 8-observation history(ies) and action-filter state, so from the next step its output
    /// is the one a policy that had the new parameters all along would give. The old blob
    /// goes back to the parameter thread inside `incoming`. Another kind or architecture
    /// cannot keep the history: `false`, the loop swaps the new policy in whole and the
    /// episode continues from a fresh history.
    fn adopt(&mut self, incoming: &mut Self) -> bool {
        if !self.policy.adopt(&incoming.blob) {
            return false;
        }
        std::mem::swap(&mut self.blob, &mut incoming.blob);
        std::mem::swap(&mut self.hash, &mut incoming.hash);
        true
    }

    /// Re-adopts the running blob: that rebuilds the caches from the observation window
    /// through the same layers `act` runs, so weights, caches and code are hot when the
    /// observation comes, and (as for any same-architecture swap) the actions that follow
    /// are bit-identical. No allocation.
    fn warm(&mut self) {
        let _ = self.policy.adopt(&self.blob);
        let mut velocities = [0.0; JOINT_COUNT];
        let acted = act_on(
            &mut self.understudy,
            &self.last_observation,
            &mut velocities,
        )
        .is_ok();
        std::hint::black_box((acted, velocities));
    }
}

/// One step of `policy` on `observation`; if the policy refuses the step, its reason (and a
/// reset policy), which tells the loop to send the safe command (flagged).
#[inline(never)]
fn act_on(
    policy: &mut AnyPolicy,
    observation: &ObservationFrame,
    velocities: &mut [f64; JOINT_COUNT],
) -> Result<(), ActError> {
    match policy.act(&observation.observation().to_f32()) {
        Ok(actions) => {
            *velocities = actions_to_velocities(&actions);
            Ok(())
        }
        Err(e) => {
            policy.reset();
            Err(e)
        }
    }
}

/// Runs the loop; the error is the one-line message and whether it was bad input.
fn serve(args: &PolicyServeArgs) -> Result<(), (String, bool)> {
    serve_policy(&PolicyLoopConfig::from(args), build)
        .map(|_| ())
        .map_err(|e| (e.to_string(), e.is_bad_input()))
}

/// Runs the loop and maps its outcome to the exit code (2 for bad input, 1 for a failed run).
pub fn run(args: &PolicyServeArgs) -> std::process::ExitCode {
    match serve(args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err((message, bad_input)) => rally_cli::fail(
            "policy-process",
            message,
            if bad_input {
                rally_cli::BAD_INPUT
            } else {
                rally_cli::RUN_FAILED
            },
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rally_policy::{
        Architecture, CnnSpec, HierarchicalParams, MlpSpec, PolicyParams, SelectionRule,
    };
    use rally_runtime::loops::policy_loop::{SwapKind, install_backend};

    fn observation(step: usize) -> ObservationFrame {
        let mut frame = ObservationFrame::ZERO;
        let t = step as f64 * 0.01;
        for (i, joint) in frame.joints.iter_mut().enumerate() {
            *joint = (t * (1.0 + i as f64) + 0.3 * i as f64).sin() * 0.5;
        }
        frame.ball = [1.5 - t, 0.2 * (3.0 * t).cos(), 0.3 + 0.1 * (5.0 * t).sin()];
        frame
    }

    fn blob(architecture: Architecture, seed: u64) -> Vec<u8> {
        PolicyParams::initialize(architecture, seed).to_bytes()
    }

    fn run(policy: &mut ServedPolicy, steps: std::ops::Range<usize>) -> Vec<[f64; JOINT_COUNT]> {
        steps
            .map(|step| {
                let mut velocities = [0.0; JOINT_COUNT];
                policy.act(&observation(step), &mut velocities).unwrap();
                velocities
            })
            .collect()
    }

    /// Acts 20 steps with `before`, swaps in `after` the way the control thread does, acts
    /// 20 more; returns the swap's kind, the policy and the actions after the swap.
    fn swap_mid_episode(before: &[u8], after: &[u8]) -> (SwapKind, ServedPolicy, Vec<[f64; 8]>) {
        let mut running = build(before).unwrap();
        running.reset();
        run(&mut running, 0..20);
        let mut incoming = build(after).unwrap();
        let kind = install_backend(&mut running, &mut incoming);
        // What goes back to the parameter thread carries the old parameters.
        assert_eq!(incoming.param_hash(), build(before).unwrap().param_hash());
        let actions = run(&mut running, 20..40);
        (kind, running, actions)
    }

    #[test]
    fn a_mid_episode_swap_acts_like_the_new_parameters_from_the_episode_start() {
        for architecture in [
            Architecture::Cnn(CnnSpec::ES),
            Architecture::Mlp(MlpSpec::baseline()),
        ] {
            let (old, new) = (blob(architecture.clone(), 1), blob(architecture.clone(), 2));
            let (kind, running, after_swap) = swap_mid_episode(&old, &new);
            assert_eq!(kind, SwapKind::InPlace, "{architecture:?}");
            assert_eq!(running.param_hash(), build(&new).unwrap().param_hash());

            let mut all_along = build(&new).unwrap();
            all_along.reset();
            let reference = run(&mut all_along, 0..40).split_off(20);
            // Bit for bit, from the first action after the swap on.
            let bits = |actions: &[[f64; 8]]| -> Vec<[u64; 8]> {
                actions.iter().map(|a| a.map(f64::to_bits)).collect()
            };
            assert_eq!(bits(&after_swap), bits(&reference), "{architecture:?}");

            // A fresh policy with the new parameters (what the swap used to install) does not
            // give these actions: the test would catch a history lost at the swap.
            let mut fresh = build(&new).unwrap();
            assert_ne!(bits(&run(&mut fresh, 20..21)), bits(&reference[..1]));
        }
    }

    #[test]
    fn warming_between_steps_leaves_every_action_bit_identical() {
        for architecture in [
            Architecture::Cnn(CnnSpec::ES),
            Architecture::Mlp(MlpSpec::baseline()),
        ] {
            let blob = blob(architecture.clone(), 5);
            let mut plain = build(&blob).unwrap();
            let mut warmed = build(&blob).unwrap();
            plain.reset();
            warmed.reset();
            for step in 0..30 {
                // A new episode after warming on the last one's observation.
                if step == 17 {
                    plain.reset();
                    warmed.reset();
                }
                let mut expected = [0.0; JOINT_COUNT];
                plain.act(&observation(step), &mut expected).unwrap();
                warmed.warm();
                if step % 3 == 0 {
                    warmed.warm();
                }
                let mut got = [0.0; JOINT_COUNT];
                warmed.act(&observation(step), &mut got).unwrap();
                assert_eq!(
                    got.map(f64::to_bits),
                    expected.map(f64::to_bits),
                    "{architecture:?} step {step}"
                );
            }
        }
    }

    #[test]
    fn a_blob_of_another_architecture_replaces_the_policy_with_a_fresh_history() {
        let cnn = blob(Architecture::Cnn(CnnSpec::ES), 1);
        let mlp = blob(Architecture::Mlp(MlpSpec::baseline()), 3);
        let (kind, running, after_swap) = swap_mid_episode(&cnn, &mlp);
        assert_eq!(kind, SwapKind::Replaced);
        assert_eq!(running.param_hash(), build(&mlp).unwrap().param_hash());
        assert!(matches!(&running.blob, PolicyBlob::Single(p)
            if p.architecture() == &Architecture::Mlp(MlpSpec::baseline())));
        // The episode goes on from a history filled with the first observation after the swap.
        let mut fresh = build(&mlp).unwrap();
        assert_eq!(after_swap, run(&mut fresh, 20..40));
    }

    #[test]
    fn a_refused_step_returns_the_policy_s_reason_instead_of_nan_velocities() {
        let mut policy = build(&blob(Architecture::Cnn(CnnSpec::ES), 1)).unwrap();
        policy.reset();
        let mut bad = observation(0);
        bad.ball[1] = f64::NAN;
        let mut velocities = [0.25; JOINT_COUNT];
        let refused = policy.act(&bad, &mut velocities).unwrap_err();
        assert!(
            matches!(
                refused,
                ActError::NonFiniteObservation {
                    feature,
                    ..
                } if feature == JOINT_COUNT + 1
            ),
            "{refused:?}"
        );
        // Nothing was written: the loop, not the backend, puts the safe command in.
        assert_eq!(velocities, [0.25; JOINT_COUNT]);
        // The next finite observation is acted on.
        policy.act(&observation(1), &mut velocities).unwrap();
        assert!(velocities.iter().all(|v| v.is_finite()));
    }

    fn hierarchical_blob(seed: u64) -> Vec<u8> {
        HierarchicalParams {
            forehand: PolicyParams::initialize(Architecture::Cnn(CnnSpec::ES), seed),
            backhand: PolicyParams::initialize(Architecture::Cnn(CnnSpec::ES), seed + 1),
            rule: SelectionRule::default(),
        }
        .to_bytes()
    }

    #[test]
    fn single_and_hierarchical_blobs_swap_both_ways_and_hierarchical_ones_in_place() {
        let single = blob(Architecture::Cnn(CnnSpec::ES), 1);
        let (first, second) = (hierarchical_blob(10), hierarchical_blob(20));
        // Single -> hierarchical and back: another kind, replaced whole.
        let (kind, running, after) = swap_mid_episode(&single, &first);
        assert_eq!(kind, SwapKind::Replaced);
        assert_eq!(running.param_hash(), build(&first).unwrap().param_hash());
        let mut fresh = build(&first).unwrap();
        assert_eq!(after, run(&mut fresh, 20..40));
        let (kind, _, _) = swap_mid_episode(&first, &single);
        assert_eq!(kind, SwapKind::Replaced);
        // Hierarchical -> hierarchical of the same architectures: in place, acting from the
        // swap on as the new blob would have all along.
        let (kind, running, after) = swap_mid_episode(&first, &second);
        assert_eq!(kind, SwapKind::InPlace);
        assert_eq!(running.param_hash(), build(&second).unwrap().param_hash());
        let mut all_along = build(&second).unwrap();
        all_along.reset();
        assert_eq!(after, run(&mut all_along, 0..40).split_off(20));
    }
}
