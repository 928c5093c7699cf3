//! What one rapier3d-f64 physics step of a table-tennis scene costs.
//!
//! The scene is the smallest one a rapier-based simulator would step: a fixed
//! table and net, a 40 mm dynamic ball with CCD, and a kinematic paddle that
//! sweeps sinusoidally through the ball's path; 1 kHz physics, so one 100 Hz
//! control step is ten of these. The arm itself is left out (it would only
//! add cost), which makes the implied control-step rate an upper bound.
//!
//! Run: `cargo run --release -p rally-benches --bin rapier_step_cost [-- STEPS]`

use rapier3d_f64::prelude::*;
use std::time::Instant;

const PHYSICS_DT: f64 = 0.001;
const PHYSICS_STEPS_PER_CONTROL_STEP: u64 = 10;
const DEFAULT_STEPS: usize = 200_000;

struct Scene {
    pipeline: PhysicsPipeline,
    parameters: IntegrationParameters,
    islands: IslandManager,
    broad_phase: BroadPhaseBvh,
    narrow_phase: NarrowPhase,
    bodies: RigidBodySet,
    colliders: ColliderSet,
    impulse_joints: ImpulseJointSet,
    multibody_joints: MultibodyJointSet,
    soft_bodies: SoftBodySet,
    ccd: CCDSolver,
    ball: RigidBodyHandle,
    paddle: RigidBodyHandle,
}

impl Scene {
    fn new() -> Scene {
        let mut bodies = RigidBodySet::new();
        let mut colliders = ColliderSet::new();
        // Table top: 2.74 x 1.525 m, 3 cm thick, surface at z = 0.
        colliders.insert(
            ColliderBuilder::cuboid(0.7625, 1.37, 0.015)
                .translation(Vector::new(0.0, 0.0, -0.015))
                .restitution(0.88)
                .friction(0.1),
        );
        // Net: 1.83 m wide, 15.25 cm high, 4 mm thick.
        colliders.insert(
            ColliderBuilder::cuboid(0.915, 0.002, 0.07625)
                .translation(Vector::new(0.0, 0.0, 0.07625))
                .restitution(0.2),
        );
        let ball = bodies.insert(
            RigidBodyBuilder::dynamic()
                .translation(Vector::new(0.0, 1.4, 0.3))
                .ccd_enabled(true)
                .build(),
        );
        colliders.insert_with_parent(
            ColliderBuilder::ball(0.02)
                .density(0.0027 / (4.0 / 3.0 * std::f64::consts::PI * 0.02f64.powi(3)))
                .restitution(0.88),
            ball,
            &mut bodies,
        );
        let paddle = bodies.insert(
            RigidBodyBuilder::kinematic_position_based()
                .translation(Vector::new(0.0, -1.5, 0.2))
                .build(),
        );
        colliders.insert_with_parent(
            ColliderBuilder::cylinder(0.0075, 0.076).restitution(0.78),
            paddle,
            &mut bodies,
        );
        let parameters = IntegrationParameters {
            dt: PHYSICS_DT,
            ..IntegrationParameters::default()
        };
        Scene {
            pipeline: PhysicsPipeline::new(),
            parameters,
            islands: IslandManager::new(),
            broad_phase: BroadPhaseBvh::new(),
            narrow_phase: NarrowPhase::new(),
            bodies,
            colliders,
            impulse_joints: ImpulseJointSet::new(),
            multibody_joints: MultibodyJointSet::new(),
            soft_bodies: SoftBodySet::new(),
            ccd: CCDSolver::new(),
            ball,
            paddle,
        }
    }

    /// Moves the paddle along its sweep and re-throws the ball once it has
    /// left the scene, so every measured step is a step of a live rally.
    fn prepare(&mut self, step: usize) {
        let t = step as f64 * PHYSICS_DT;
        let phase = 2.0 * std::f64::consts::PI * 1.5 * t;
        self.bodies[self.paddle].set_next_kinematic_translation(Vector::new(
            0.5 * phase.sin(),
            -1.5 + 0.2 * phase.cos(),
            0.2,
        ));
        let ball = &mut self.bodies[self.ball];
        if ball.translation().z < -0.7 || ball.translation().y < -2.5 {
            let lateral = 0.5 * (0.37 * step as f64).sin();
            ball.set_translation(Vector::new(lateral, 1.4, 0.3), true);
            ball.set_linvel(Vector::new(-0.3 * lateral, -5.5, 0.5), true);
        }
    }

    fn step(&mut self) {
        self.pipeline.step(
            Vector::new(0.0, 0.0, -9.81),
            &self.parameters,
            &mut self.islands,
            &mut self.broad_phase,
            &mut self.narrow_phase,
            &mut self.bodies,
            &mut self.colliders,
            &mut self.impulse_joints,
            &mut self.multibody_joints,
            &mut self.soft_bodies,
            &mut self.ccd,
            &(),
            &(),
        );
    }
}

fn main() {
    let steps = match std::env::args().nth(1) {
        None => DEFAULT_STEPS,
        Some(text) => match text.parse::<usize>() {
            Ok(n) if n > 0 => n,
            _ => {
                eprintln!("error: STEPS must be a positive integer, got {text:?}");
                std::process::exit(2);
            }
        },
    };
    let mut scene = Scene::new();
    let warmup = steps / 10;
    for step in 0..warmup {
        scene.prepare(step);
        scene.step();
    }
    let mut nanos = Vec::with_capacity(steps);
    let wall = Instant::now();
    for step in warmup..warmup + steps {
        scene.prepare(step);
        let start = Instant::now();
        scene.step();
        nanos.push(start.elapsed().as_nanos() as u64);
    }
    let wall_s = wall.elapsed().as_secs_f64();
    nanos.sort_unstable();
    let percentile = |p: f64| nanos[((nanos.len() - 1) as f64 * p).round() as usize];
    let mean = nanos.iter().sum::<u64>() as f64 / nanos.len() as f64;
    let control_steps_per_s = 1e9 / (mean * PHYSICS_STEPS_PER_CONTROL_STEP as f64);
    println!(
        "{}",
        serde_json::json!({
            "physics_steps": steps,
            "physics_dt_s": PHYSICS_DT,
            "step_ns_median": percentile(0.5),
            "step_ns_p99": percentile(0.99),
            "step_ns_p999": percentile(0.999),
            "step_ns_mean": mean,
            "implied_control_steps_per_s": control_steps_per_s,
            "wall_s": wall_s,
        })
    );
}
