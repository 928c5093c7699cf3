//! The hot path allocates nothing: a counting global allocator wrapped around
//! act(), reset(), set_flat(), set_params() and set_normalizer() (the last
//! three in mid-episode), for every architecture and evaluation mode.

use rally_policy::robot::OBS_LEN;
use rally_policy::{
    ActionFilter, Architecture, CnnSpec, Evaluation, MlpSpec, ObsStats, ObsSums, Policy,
    PolicyParams,
};

#[global_allocator]
static GLOBAL: rally_test_kit::CountingAllocator = rally_test_kit::CountingAllocator;

fn allocations_during(work: impl FnOnce()) -> usize {
    rally_test_kit::during(work).1.allocations as usize
}

#[test]
fn act_reset_and_parameter_swaps_never_allocate() {
    // The counter sees allocations at all.
    assert!(allocations_during(|| drop(std::hint::black_box(vec![0u8; 16]))) > 0);
    let architectures = [
        Architecture::Cnn(CnnSpec::ES),
        Architecture::Cnn(CnnSpec::new(&[32, 64, 32], &[true; 3]).unwrap()),
        Architecture::Mlp(MlpSpec::baseline()),
    ];
    for architecture in architectures {
        let mut params = PolicyParams::initialize(architecture.clone(), 3);
        params.set_action_filter_hz(Some(5.0)).unwrap();
        let other = PolicyParams::initialize(architecture.clone(), 4);
        for evaluation in [Evaluation::Incremental, Evaluation::FullWindow] {
            let mut policy = Policy::with_evaluation(&params, evaluation);
            let mut partner = Policy::with_evaluation(&other, evaluation);
            let mut stats = ObsStats::new();
            let mut checksum = 0.0f32;
            let count = allocations_during(|| {
                for step in 0..500 {
                    if step % 100 == 0 {
                        policy.reset();
                    }
                    if step == 250 {
                        policy.set_flat(other.flat()).unwrap();
                        policy.set_action_filter(Some(ActionFilter::new(2.0).unwrap()));
                    }
                    if step == 333 {
                        policy.set_params(&params).unwrap();
                        policy.set_normalizer(*other.normalizer());
                    }
                    let observation: [f32; OBS_LEN] =
                        std::array::from_fn(|i| (step as f32 * 0.01 + i as f32).sin());
                    stats.push(&observation).unwrap();
                    checksum += policy.act(&observation).unwrap().iter().sum::<f32>();
                }
                // Two policies stepped together (the trainer's paired rollouts).
                let mut sums = ObsSums::new();
                for step in 0..300 {
                    if step % 70 == 0 {
                        partner.reset();
                    }
                    let observation: [f32; OBS_LEN] =
                        std::array::from_fn(|i| (step as f32 * 0.02 - i as f32).cos());
                    sums.push(&observation.map(f64::from)).unwrap();
                    for result in Policy::act_pair(&mut policy, &mut partner, [&observation; 2]) {
                        checksum += result.unwrap().iter().sum::<f32>();
                    }
                }
                checksum += sums.to_stats().mean()[0] as f32;
            });
            assert_eq!(
                count,
                0,
                "{} {evaluation:?} allocated",
                architecture.describe()
            );
            assert!(checksum.is_finite());
        }
    }
}
