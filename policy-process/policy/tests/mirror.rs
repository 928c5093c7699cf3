//! The mirrored policy acts on the mirror image of any observation history as the original
//! does on the history, mirrored: for every architecture (gated or not in the last layer,
//! with or without a head, the MLP), with random weights, normalizer, clip and filter.

use rally_policy::mirror::{mirror_joints, mirror_observation, mirrored};
use rally_policy::robot::OBS_LEN;
use rally_policy::{Architecture, CnnSpec, MlpSpec, Normalizer, Policy, PolicyParams};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn random_params(architecture: Architecture, rng: &mut ChaCha8Rng) -> PolicyParams {
    let mut params = PolicyParams::initialize(architecture, rng.random());
    let flat: Vec<f32> = params.flat().iter().map(|w| w * 2.0 + 0.01).collect();
    params.set_flat(&flat).unwrap();
    let normalizer = Normalizer::new(
        std::array::from_fn(|_| rng.random_range(-0.5f32..0.5)),
        std::array::from_fn(|_| rng.random_range(0.2f32..2.0)),
        rng.random_bool(0.5).then_some(3.0),
    )
    .unwrap();
    params.set_normalizer(normalizer);
    params
        .set_action_filter_hz(rng.random_bool(0.5).then_some(5.0))
        .unwrap();
    params
}

#[test]
fn the_mirrored_policy_mirrors_every_action_of_every_architecture() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let architectures = [
        Architecture::Cnn(CnnSpec::ES),
        Architecture::Cnn(CnnSpec::new(&[16, 32, 16], &[true, true, true]).unwrap()),
        Architecture::Cnn(CnnSpec::new(&[8, 12, 8], &[true, true, true]).unwrap()),
        Architecture::Mlp(MlpSpec::baseline()),
    ];
    for architecture in architectures {
        let params = random_params(architecture.clone(), &mut rng);
        let mirror = mirrored(&params);
        assert_eq!(mirror.architecture(), params.architecture());
        assert_ne!(mirror.content_hash(), params.content_hash());
        // The mirror of the mirror is the original, bit for bit.
        assert_eq!(mirrored(&mirror), params, "{architecture:?}");
        let (mut original, mut reflected) = (Policy::new(&params), Policy::new(&mirror));
        let mut largest = 0.0f32;
        for step in 0..120 {
            if step == 60 {
                original.reset();
                reflected.reset();
            }
            let observation: [f32; OBS_LEN] = std::array::from_fn(|_| rng.random_range(-2.0..2.0));
            let expected = mirror_joints(&original.act(&observation).unwrap());
            let got = reflected.act(&mirror_observation(&observation)).unwrap();
            for (a, b) in expected.iter().zip(got) {
                largest = largest.max((a - b).abs());
            }
        }
        // Exact up to the activations' fast exp, which is not exactly odd.
        assert!(largest < 1e-5, "{architecture:?}: {largest}");
    }
}
