//! `policy-process serve`: the policy end of the 100 Hz loop. The runtime's serve loop owns
//! the transport and the parameter swaps; this module only adapts [`Policy`] to its
//! [`PolicyBackend`] and validates blobs with [`parse_blob`].

use rally_policy::{Policy, actions_to_velocities, parse_blob};
use rally_runtime::policy_loop::{PolicyBackend, PolicyServeArgs, serve_policy};
use shm_schemas::frames::ObservationFrame;
use shm_schemas::robot::{JOINT_COUNT, OBS_LEN};

struct ServedPolicy {
    policy: Policy,
    hash: u64,
}

/// Parses and validates a blob and builds the ready-to-act policy (runs on the runtime's
/// parameter thread, never on the control thread).
fn build(blob: &[u8]) -> Result<ServedPolicy, String> {
    let params = parse_blob(blob).map_err(|e| e.to_string())?;
    Ok(ServedPolicy {
        policy: Policy::new(&params),
        hash: params.content_hash().as_u64(),
    })
}

impl PolicyBackend for ServedPolicy {
    fn param_hash(&self) -> u64 {
        self.hash
    }

    fn reset(&mut self) {
        self.policy.reset();
    }

    fn act(&mut self, observation: &ObservationFrame, velocities: &mut [f64; JOINT_COUNT]) {
        let input: [f32; OBS_LEN] = std::array::from_fn(|i| {
            if i < JOINT_COUNT {
                observation.joints[i] as f32
            } else {
                observation.ball[i - JOINT_COUNT] as f32
            }
        });
        match self.policy.act(&input) {
            Ok(actions) => *velocities = actions_to_velocities(&actions),
            Err(_) => {
                // Non-finite values tell the loop to send the safe command (flagged); the
                // policy must start afresh after a failed step.
                *velocities = [f64::NAN; JOINT_COUNT];
                self.policy.reset();
            }
        }
    }
}

/// Runs the loop; the error is the one-line message and whether it was bad input.
fn serve(args: &PolicyServeArgs) -> Result<(), (String, bool)> {
    serve_policy(args, build)
        .map(|_| ())
        .map_err(|e| (e.to_string(), e.is_bad_input()))
}

/// Runs the loop and maps its outcome to the exit code (2 for bad input, 1 for a failed run).
pub fn run(args: &PolicyServeArgs) -> std::process::ExitCode {
    match serve(args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err((message, bad_input)) => {
            eprintln!("policy-process: {message}");
            std::process::ExitCode::from(if bad_input { 2 } else { 1 })
        }
    }
}
