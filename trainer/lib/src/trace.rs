//! The plain per-step data of one episode that rewards and evaluation metrics read.
//!
//! A view, so that rewards stay pure functions testable without a simulator; the rollout
//! fills it from the simulator's episode record.

use rally_contract::robot::JOINT_COUNT;

/// Which half of the table a throw is aimed at (by the landing point's x on the robot side).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Side {
    /// x >= 0 (the forehand distribution's x1 in [-0.2, 0.7] lies mostly here).
    Forehand,
    /// x < 0.
    Backhand,
}

impl Side {
    /// The side of a throw whose target landing point on the robot's half has this x (m).
    pub fn of_landing_x(x: f64) -> Side {
        if x >= 0.0 {
            Side::Forehand
        } else {
            Side::Backhand
        }
    }
}

/// The episode's per-step data and outcome, borrowed from the rollout's buffers.
#[derive(Clone, Copy, Debug)]
pub struct EpisodeTrace<'a> {
    /// Joint positions after each control step (m, rad), contract order.
    pub joint_positions: &'a [[f64; JOINT_COUNT]],
    /// Joint velocities after each control step (m/s, rad/s).
    pub joint_velocities: &'a [[f64; JOINT_COUNT]],
    /// Paddle-to-table-surface distance after each step (m).
    pub paddle_table_distance: &'a [f64],
    /// Whether the robot touched itself or the table during each step.
    pub collision: &'a [bool],
    /// Whether the paddle touched the ball.
    pub hit: bool,
    /// Hit, and the first bounce after the hit was on the opponent's half (the paper's
    /// success, looser than `legal_success`).
    pub success: bool,
    /// A return by the rules (one bounce on the robot's half, then the opponent's half
    /// first; `rally_sim::EpisodeRecord::legal_success`).
    pub legal_success: bool,
    /// Ball-link contacts in the episode.
    pub arm_contacts: u32,
    /// Largest realised |acceleration| / limit over joints and steps.
    pub max_acceleration_ratio: f64,
    /// The control step at which the paddle touched the ball.
    pub contact_step: Option<usize>,
    /// Minimum distance between the returned ball and the opponent's table surface (m);
    /// `None` when the ball was not hit.
    pub return_table_distance: Option<f64>,
    /// x of the throw's target landing point on the robot's side (m).
    pub landing_x: f64,
    /// y of that point (m; the net is at 0, the robot's end of the table at -1.37).
    pub landing_y: f64,
    /// The throw's initial velocity along y (m/s; negative, towards the robot).
    pub throw_vy: f64,
    /// The simulator ended the episode because the ball state became non-finite or
    /// trapped; the episode counts as unsuccessful and is reported, not propagated.
    pub invalid_state: bool,
}

impl EpisodeTrace<'_> {
    /// Control steps in the episode.
    pub fn steps(&self) -> usize {
        self.joint_positions.len()
    }

    /// The steps before (and including) ball contact; the whole episode without contact.
    pub fn steps_until_contact(&self) -> usize {
        match self.contact_step {
            Some(step) => (step + 1).min(self.steps()),
            None => self.steps(),
        }
    }
}
