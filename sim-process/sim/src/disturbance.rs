//! The paper's observation and action disturbances: uniform noise on the
//! observed ball position every step, and per-episode random delays of the
//! ball observation, the robot observation and the action, all kept in
//! fixed-size rings so that stepping allocates nothing.

use rand::RngExt;
use rand_chacha::ChaCha8Rng;

use crate::config::{Disturbances, MAX_DELAY_STEPS};

const RING: usize = MAX_DELAY_STEPS + 1;

/// The last RING values pushed; `delayed(d)` is the one pushed d pushes ago.
#[derive(Clone, Copy, Debug)]
pub struct DelayLine<T: Copy> {
    values: [T; RING],
    newest: usize,
}

impl<T: Copy> DelayLine<T> {
    /// A line whose every delayed value is `fill`.
    pub fn new(fill: T) -> Self {
        DelayLine {
            values: [fill; RING],
            newest: 0,
        }
    }

    /// Forgets the past: every delayed value becomes `fill`.
    pub fn reset(&mut self, fill: T) {
        self.values = [fill; RING];
        self.newest = 0;
    }

    /// Adds the newest value; the oldest of the ring is dropped.
    pub fn push(&mut self, value: T) {
        self.newest = (self.newest + 1) % RING;
        self.values[self.newest] = value;
    }

    /// Value pushed `delay` pushes ago (delay <= MAX_DELAY_STEPS, checked
    /// by config validation).
    pub fn delayed(&self, delay: usize) -> T {
        self.values[(self.newest + RING - delay) % RING]
    }
}

/// Delays drawn for one episode.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeDelays {
    /// Ball-observation delay (control steps).
    pub ball: usize,
    /// Joint-observation delay (control steps).
    pub robot: usize,
    /// Action delay (control steps): a command takes effect this many steps late.
    pub action: usize,
}

impl EpisodeDelays {
    /// Draws each delay uniformly from 0 to its configured maximum.
    pub fn draw(settings: &Disturbances, rng: &mut ChaCha8Rng) -> EpisodeDelays {
        EpisodeDelays {
            ball: rng.random_range(0..=settings.max_ball_delay_steps),
            robot: rng.random_range(0..=settings.max_robot_delay_steps),
            action: rng.random_range(0..=settings.max_action_delay_steps),
        }
    }
}

/// Uniform noise in [-half_width, half_width] on each coordinate.
pub fn ball_noise(half_width: f64, rng: &mut ChaCha8Rng) -> [f64; 3] {
    if half_width == 0.0 {
        return [0.0; 3];
    }
    std::array::from_fn(|_| rng.random_range(-half_width..=half_width))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn delay_line_returns_older_values_and_the_fill_before_them() {
        let mut line = DelayLine::new(-1);
        for value in 0..5 {
            line.push(value);
        }
        assert_eq!(line.delayed(0), 4);
        assert_eq!(line.delayed(3), 1);
        assert_eq!(line.delayed(6), -1);
        for value in 5..100 {
            line.push(value);
        }
        assert_eq!(line.delayed(MAX_DELAY_STEPS), 99 - MAX_DELAY_STEPS as i32);
    }
}
