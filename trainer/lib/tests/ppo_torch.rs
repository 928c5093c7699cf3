//! PPO's candle gradient against PyTorch (docs/check_ppo_torch.py) to 1e-5, for the three
//! paper sizes. Needs a python with torch: `RALLY_PYTHON` (default `python3`). Without
//! torch the test fails, unless `RALLY_SKIP_TORCH=1` says to skip it (it then prints so).

mod common;

use candle_core::{Device, Tensor};
use rally_contract::robot::{JOINT_COUNT, OBS_LEN};
use rally_policy::{CnnSpec, HISTORY_LEN};
use rally_trainer::ppo::model::{self, Layout, LossCoefficients, MinibatchTensors, Model};
use rally_trainer::ppo::orthogonal_init;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn uniform(rng: &mut ChaCha8Rng, n: usize, scale: f32) -> Vec<f32> {
    (0..n)
        .map(|_| scale * (2.0 * ((rng.next_u64() >> 11) as f32 / (1u64 << 53) as f32) - 1.0))
        .collect()
}

#[test]
fn ppo_gradient_matches_pytorch() {
    let python = std::env::var("RALLY_PYTHON").unwrap_or_else(|_| "python3".into());
    let has_torch = std::process::Command::new(&python)
        .args(["-c", "import torch"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !has_torch {
        if std::env::var("RALLY_SKIP_TORCH").as_deref() == Ok("1") {
            eprintln!("SKIPPED: {python} has no torch and RALLY_SKIP_TORCH=1");
            return;
        }
        panic!(
            "{python} cannot import torch: install it (pip install torch --index-url https://download.pytorch.org/whl/cpu), point RALLY_PYTHON at a python that has it, or set RALLY_SKIP_TORCH=1 to skip this check"
        );
    }
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../../docs/check_ppo_torch.py");
    let dir = common::scratch_dir("ppo-torch");
    for (case, channels) in [[8, 12, 8], [16, 32, 16], [32, 64, 32]].iter().enumerate() {
        let spec = CnnSpec::new(channels, &[true; 3]).unwrap();
        let layout = Layout::new(spec, spec);
        let mut rng = ChaCha8Rng::seed_from_u64(case as u64);
        let mut flat = orthogonal_init(&layout, -0.7, case as u64);
        for (x, d) in flat.iter_mut().zip(uniform(&mut rng, layout.total, 0.2)) {
            *x += d;
        }
        let model = Model::new(layout.clone(), &flat).unwrap();
        let n = 64;
        let windows = uniform(&mut rng, n * HISTORY_LEN * OBS_LEN, 2.0);
        let actions = uniform(&mut rng, n * JOINT_COUNT, 1.2);
        let old_value = uniform(&mut rng, n, 0.5);
        let advantages = uniform(&mut rng, n, 1.5);
        let returns = uniform(&mut rng, n, 1.0);
        // Old log-probs near the new ones, so some ratios are clipped and some are not.
        let cpu = &Device::Cpu;
        let x = Model::windows(&windows, n).unwrap();
        let a = Tensor::from_slice(&actions, (n, JOINT_COUNT), cpu).unwrap();
        let out = model.forward(&x).unwrap();
        let current = model::log_prob(&out.mean, &out.log_std, &a)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let old_log_prob: Vec<f32> = current
            .iter()
            .zip(uniform(&mut rng, n, 0.4))
            .map(|(c, d)| c + d)
            .collect();
        let t = |v: &[f32]| Tensor::from_slice(v, n, cpu).unwrap();
        let batch = MinibatchTensors {
            windows: x,
            actions: a,
            old_log_prob: t(&old_log_prob),
            old_value: t(&old_value),
            advantages: t(&advantages),
            returns: t(&returns),
        };
        let value_clip = if case == 1 { None } else { Some(0.2) };
        let c = LossCoefficients {
            clip: 0.2,
            value_clip,
            value_coef: 0.5,
            entropy_coef: 0.01,
        };
        let (gradient, parts) = model::gradient(&model, &batch, c).unwrap();
        let json = serde_json::json!({
            "policy_channels": channels,
            "value_channels": channels,
            "gated": [true, true, true],
            "params": flat,
            "windows": windows,
            "actions": actions,
            "old_log_prob": old_log_prob,
            "old_value": old_value,
            "advantages": advantages,
            "returns": returns,
            "coefficients": {
                "clip": 0.2,
                "value_clip": value_clip,
                "value_coef": 0.5,
                "entropy_coef": 0.01,
            },
            "loss": parts.total,
            "gradient": gradient,
        });
        let path = dir.join(format!("case-{case}.json"));
        std::fs::write(&path, json.to_string()).unwrap();
        let output = std::process::Command::new(&python)
            .arg(script)
            .arg(&path)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&output.stdout);
        eprintln!("{channels:?}: {stdout}");
        assert!(
            output.status.success(),
            "{channels:?}: {stdout}{}",
            String::from_utf8_lossy(&output.stderr)
        );
    }
}
