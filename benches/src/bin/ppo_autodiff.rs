//! The PPO update step's cost on candle (CPU): forward + backward of the policy and value
//! networks (the paper's three PPO sizes, gating Y,Y,Y) on minibatches of 64 and 512
//! windows, the gradient copied out as the trainer does. Prints one line per case.
//!
//!     cargo run --release -p rally-benches --bin ppo_autodiff [-- SECONDS]

use std::time::Instant;

use candle_core::{Device, Tensor};
use rally_contract::robot::{JOINT_COUNT, OBS_LEN};
use rally_policy::{CnnSpec, HISTORY_LEN};
use rally_trainer::ppo::model::{self, Layout, LossCoefficients, MinibatchTensors, Model};
use rally_trainer::ppo::orthogonal_init;

fn main() {
    let seconds: f64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(1.0);
    println!(
        "candle 0.11 CPU, threads {}",
        candle_core::utils::get_num_threads()
    );
    for channels in [[8, 12, 8], [16, 32, 16], [32, 64, 32]] {
        let spec = CnnSpec::new(&channels, &[true; 3]).unwrap();
        let layout = Layout::new(spec, spec);
        let total = layout.total;
        let model = Model::new(layout.clone(), &orthogonal_init(&layout, -0.5, 1)).unwrap();
        for batch in [64usize, 512] {
            let cpu = &Device::Cpu;
            let windows: Vec<f32> = (0..batch * HISTORY_LEN * OBS_LEN)
                .map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0)
                .collect();
            let actions: Vec<f32> = (0..batch * JOINT_COUNT)
                .map(|i| ((i * 104_729) % 1000) as f32 / 500.0 - 1.0)
                .collect();
            let v = |k: f32| Tensor::from_vec(vec![k; batch], batch, cpu).unwrap();
            let tensors = MinibatchTensors {
                windows: Model::windows(&windows, batch).unwrap(),
                actions: Tensor::from_vec(actions, (batch, JOINT_COUNT), cpu).unwrap(),
                old_log_prob: v(-5.0),
                old_value: v(0.1),
                advantages: v(0.5),
                returns: v(0.3),
            };
            let c = LossCoefficients {
                clip: 0.2,
                value_clip: None,
                value_coef: 0.5,
                entropy_coef: 0.0,
            };
            // Warm up, then time whole steps.
            for _ in 0..5 {
                model::gradient(&model, &tensors, c).unwrap();
            }
            let started = Instant::now();
            let mut steps = 0u64;
            while started.elapsed().as_secs_f64() < seconds {
                let (grad, _) = model::gradient(&model, &tensors, c).unwrap();
                std::hint::black_box(grad);
                steps += 1;
            }
            let per_step = started.elapsed().as_secs_f64() / steps as f64;
            println!(
                "cnn {:>8} ({total:>5} params) batch {batch:>3}: {:>8.1} us per forward+backward, {:>9.0} samples/s",
                channels.map(|c| c.to_string()).join("-"),
                per_step * 1e6,
                batch as f64 / per_step
            );
        }
    }
}
