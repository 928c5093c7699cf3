//! The hierarchical policy (two sub-networks and a rule in one blob): round trips, every
//! way its blob is refused, the rule's choice, in-place swaps, and an allocation-free act.

mod common;

use common::{Metadata, Tensors, compose, decompose};
use rally_policy::robot::{JOINT_COUNT, OBS_LEN};
use rally_policy::{
    AnyPolicy, Architecture, BlobError, CnnSpec, HierarchicalParams, HierarchicalPolicy, MlpSpec,
    Normalizer, Policy, PolicyBlob, PolicyParams, SelectionRule, SubPolicy,
};

#[global_allocator]
static GLOBAL: rally_test_kit::CountingAllocator = rally_test_kit::CountingAllocator;

fn network(architecture: Architecture, seed: u64) -> PolicyParams {
    let mut params = PolicyParams::initialize(architecture, seed);
    let mean = std::array::from_fn(|i| i as f32 * 0.05);
    let std = std::array::from_fn(|i| 0.5 + i as f32 * 0.1);
    params.set_normalizer(Normalizer::new(mean, std, Some(5.0)).unwrap());
    params
}

fn sample() -> HierarchicalParams {
    let mut backhand = network(Architecture::Cnn(CnnSpec::ES), 8);
    backhand.set_action_filter_hz(Some(3.0)).unwrap();
    HierarchicalParams {
        forehand: network(Architecture::Cnn(CnnSpec::ES), 7),
        backhand,
        rule: SelectionRule {
            threshold_x: 0.05,
            samples: 6,
            ..SelectionRule::default()
        },
    }
}

/// The sample blob changed by `edit`, parsed as any blob; the error's one line.
fn refused(edit: impl FnOnce(&mut Tensors, &mut Metadata)) -> String {
    let (mut tensors, mut metadata) = decompose(&sample().to_bytes());
    edit(&mut tensors, &mut metadata);
    let error: BlobError = PolicyBlob::parse(&compose(&tensors, metadata)).unwrap_err();
    let line = error.to_string();
    assert!(!line.contains('\n'), "{line}");
    line
}

#[test]
fn a_hierarchical_blob_round_trips_and_its_sub_networks_load_as_single_blobs() {
    let params = sample();
    let bytes = params.to_bytes();
    assert_eq!(bytes, sample().to_bytes(), "the bytes are deterministic");
    let PolicyBlob::Hierarchical(parsed) = PolicyBlob::parse(&bytes).unwrap() else {
        panic!("parsed as a single network");
    };
    assert_eq!(*parsed, params);
    assert_eq!(parsed.to_bytes(), bytes);
    assert_eq!(parsed.content_hash(), params.content_hash());
    // Its hash is neither sub-network's, and changes with the rule.
    assert_ne!(params.content_hash(), params.forehand.content_hash());
    let mut moved = params.clone();
    moved.rule.threshold_x = 0.1;
    assert_ne!(moved.content_hash(), params.content_hash());
    // Each sub-network's tensors, the prefix stripped, are a single blob's (what PyTorch's
    // load_state_dict gets in trainer/python/tests).
    let (tensors, _) = decompose(&bytes);
    for (side, sub) in [
        ("forehand.", &params.forehand),
        ("backhand.", &params.backhand),
    ] {
        let (single, _) = decompose(&sub.to_bytes());
        let stripped: Tensors = tensors
            .iter()
            .filter_map(|(name, t)| Some((name.strip_prefix(side)?.to_string(), t.clone())))
            .collect();
        assert_eq!(stripped, single, "{side}");
    }
    // A single blob still parses as one through the same entry point.
    let single = params.forehand.to_bytes();
    assert_eq!(
        PolicyBlob::parse(&single).unwrap(),
        PolicyBlob::Single(params.forehand.clone())
    );
    // Saved and loaded from a file.
    let dir = std::env::temp_dir().join(format!("rally-hierarchical-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("h.safetensors");
    params.save(&path).unwrap();
    assert_eq!(
        PolicyBlob::load(&path).unwrap(),
        PolicyBlob::Hierarchical(Box::new(params))
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn malformed_hierarchical_blobs_are_refused_with_the_problem_named() {
    let line = refused(|_, m| {
        m.remove("rule.samples");
    });
    assert!(
        line.contains("rule.samples") && line.contains("missing"),
        "{line}"
    );
    let line = refused(|_, m| {
        m.insert("rule.samples".into(), "1".into());
    });
    assert!(line.contains("samples 1 is not in [2, 32]"), "{line}");
    let line = refused(|_, m| {
        m.insert("rule.threshold_x".into(), "5".into());
    });
    assert!(line.contains("threshold x 5"), "{line}");
    let line = refused(|_, m| {
        m.insert("rule.gravity".into(), "fast".into());
    });
    assert!(
        line.contains("rule.gravity") && line.contains("not a number"),
        "{line}"
    );
    let line = refused(|_, m| {
        m.insert("middle.arch".into(), "cnn".into());
    });
    assert!(
        line.contains("unknown metadata key `middle.arch`"),
        "{line}"
    );
    let line = refused(|_, m| {
        m.insert("format_version".into(), "9".into());
    });
    assert!(line.contains("format version `9`"), "{line}");
    let line = refused(|t, _| {
        t.remove("backhand.obs_norm.std");
    });
    assert_eq!(
        line,
        "sub-network `backhand`: tensor `backhand.obs_norm.std` is missing"
    );
    let line = refused(|_, m| {
        m.insert("forehand.channels".into(), "8,12".into());
    });
    assert!(
        line.starts_with("sub-network `forehand`: metadata `channels`"),
        "{line}"
    );
    let line = refused(|t, _| {
        let extra = t["forehand.obs_norm.mean"].clone();
        t.insert("forehand.extra".into(), extra);
    });
    assert!(line.contains("tensor `forehand.extra`"), "{line}");
    let line = refused(|t, _| {
        let data = &mut t.get_mut("backhand.obs_norm.mean").unwrap().2;
        data[..4].copy_from_slice(&f32::NAN.to_le_bytes());
    });
    assert!(
        line.starts_with("sub-network `backhand`: tensor") && line.contains("NaN"),
        "{line}"
    );
    // Truncation is found before the format is read.
    let bytes = sample().to_bytes();
    let error = PolicyBlob::parse(&bytes[..bytes.len() - 3]).unwrap_err();
    assert!(error.to_string().contains("truncated"), "{error}");
}

/// The ball's centre on a drag-free flight toward the robot landing at x = `landing_x`.
fn ball_at(landing_x: f64, step: usize) -> [f32; 3] {
    let (p0, v_y, v_z) = ([0.2, 1.3, 0.3], -6.0, 1.0);
    // Time to come down to one radius: z(t) = 0.02.
    let (a, b, c): (f64, f64, f64) = (-0.5 * 9.81, v_z, p0[2] - 0.02);
    let t_land = (-b - (b * b - 4.0 * a * c).sqrt()) / (2.0 * a);
    let v_x = (landing_x - p0[0]) / t_land;
    let t = step as f64 * 0.01;
    [
        (p0[0] + v_x * t) as f32,
        (p0[1] + v_y * t) as f32,
        (p0[2] + v_z * t - 0.5 * 9.81 * t * t) as f32,
    ]
}

fn observation(landing_x: f64, step: usize) -> [f32; OBS_LEN] {
    let ball = ball_at(landing_x, step);
    std::array::from_fn(|i| {
        if i < JOINT_COUNT {
            0.1 * i as f32 - 0.02 * step as f32
        } else {
            ball[i - JOINT_COUNT]
        }
    })
}

#[test]
fn the_rule_picks_the_predicted_side_and_that_sub_policy_acts_with_its_whole_window() {
    let params = sample();
    for (landing_x, side) in [(0.4, SubPolicy::Forehand), (-0.5, SubPolicy::Backhand)] {
        let mut hierarchical = HierarchicalPolicy::new(&params);
        let mut alone = Policy::new(params.sub_policy(side));
        let mut forehand = Policy::new(&params.forehand);
        for step in 0..30 {
            let o = observation(landing_x, step);
            let acted = hierarchical.act(&o).unwrap();
            let expected = alone.act(&o).unwrap();
            let forehand_action = forehand.act(&o).unwrap();
            // The first sample is where the ball starts, so the rule has a prediction from
            // the third observation and fixes it after `samples` moving ones.
            match step {
                0 | 1 => assert_eq!(acted, forehand_action, "step {step}: no prediction yet"),
                _ => assert_eq!(acted, expected, "x {landing_x} step {step}"),
            }
            let decided = step >= params.rule.samples;
            assert_eq!(
                hierarchical.chosen(),
                decided.then_some(side),
                "step {step}"
            );
        }
        // A new episode forgets the choice.
        hierarchical.reset();
        assert_eq!(hierarchical.chosen(), None);
    }
}

#[test]
fn swaps_in_place_keep_the_choice_and_other_architectures_are_refused_unchanged() {
    let params = sample();
    let mut policy = AnyPolicy::new(&PolicyBlob::Hierarchical(Box::new(params.clone())));
    for step in 0..10 {
        policy.act(&observation(-0.5, step)).unwrap();
    }
    let mut retrained = params.clone();
    retrained.backhand = network(Architecture::Cnn(CnnSpec::ES), 99);
    assert!(policy.adopt(&PolicyBlob::Hierarchical(Box::new(retrained.clone()))));
    // From now on it acts as a hierarchical policy that had the new weights all along.
    let mut reference = HierarchicalPolicy::new(&retrained);
    for step in 0..10 {
        reference.act(&observation(-0.5, step)).unwrap();
    }
    let AnyPolicy::Hierarchical(running) = &policy else {
        panic!("kind changed")
    };
    assert_eq!(running.chosen(), Some(SubPolicy::Backhand));
    for step in 10..20 {
        let o = observation(-0.5, step);
        assert_eq!(
            policy.act(&o).unwrap(),
            reference.act(&o).unwrap(),
            "step {step}"
        );
    }
    // Another sub-network architecture, or a single network: refused, nothing changed.
    let mut mlp = retrained.clone();
    mlp.forehand = network(Architecture::Mlp(MlpSpec::baseline()), 1);
    assert!(!policy.adopt(&PolicyBlob::Hierarchical(Box::new(mlp))));
    assert!(!policy.adopt(&PolicyBlob::Single(retrained.forehand.clone())));
    let o = observation(-0.5, 20);
    assert_eq!(policy.act(&o).unwrap(), reference.act(&o).unwrap());
}

#[test]
fn acting_resetting_and_swapping_allocate_nothing() {
    assert!(
        rally_test_kit::during(|| drop(std::hint::black_box(vec![0u8; 16])))
            .1
            .allocations
            > 0
    );
    let params = sample();
    let other = PolicyBlob::Hierarchical(Box::new(HierarchicalParams {
        forehand: network(Architecture::Cnn(CnnSpec::ES), 70),
        ..params.clone()
    }));
    let mut policy = AnyPolicy::new(&PolicyBlob::Hierarchical(Box::new(params)));
    let mut checksum = 0.0f32;
    let (_, counts) = rally_test_kit::during(|| {
        for episode in 0..4 {
            policy.reset();
            let landing_x = if episode % 2 == 0 { 0.3 } else { -0.3 };
            for step in 0..60 {
                if step == 30 {
                    assert!(policy.adopt(&other));
                }
                checksum += policy.act(&observation(landing_x, step)).unwrap()[0];
            }
        }
    });
    assert!(checksum.is_finite());
    assert_eq!(counts.allocations, 0);
}
