//! Blob round trips and every way a blob is refused.

mod common;

use common::{Metadata, Tensors, compose, decompose};
use rally_policy::robot::OBS_LEN;
use rally_policy::{
    Architecture, BlobError, CnnSpec, ContentHash, MAX_BLOB_BYTES, MlpSpec, Normalizer,
    PolicyParams, Provenance, load, parse_blob,
};
use safetensors::tensor::Dtype;

fn sample_params() -> PolicyParams {
    let mut params = PolicyParams::initialize(Architecture::Cnn(CnnSpec::ES), 21);
    let mean = std::array::from_fn(|i| i as f32 * 0.1);
    let std = std::array::from_fn(|i| 1.0 + i as f32);
    params.set_normalizer(Normalizer::new(mean, std, Some(5.0)).unwrap());
    params.set_action_filter_hz(Some(2.5)).unwrap();
    params.set_provenance(Provenance {
        training_step: Some(15_000),
        parent: Some(ContentHash::from_bytes([0xab; 32])),
    });
    params
}

/// A valid blob changed by `edit`, then parsed.
fn parse_edited(edit: impl FnOnce(&mut Tensors, &mut Metadata)) -> Result<PolicyParams, BlobError> {
    let (mut tensors, mut metadata) = decompose(&sample_params().to_bytes());
    edit(&mut tensors, &mut metadata);
    parse_blob(&compose(&tensors, metadata))
}

fn set_f32(tensors: &mut Tensors, name: &str, index: usize, value: f32) {
    let data = &mut tensors.get_mut(name).unwrap().2;
    data[index * 4..index * 4 + 4].copy_from_slice(&value.to_le_bytes());
}

#[test]
fn bytes_round_trip_exactly() {
    let params = sample_params();
    let bytes = params.to_bytes();
    let parsed = parse_blob(&bytes).unwrap();
    assert_eq!(parsed, params);
    assert_eq!(parsed.content_hash(), params.content_hash());
    assert_eq!(parsed.to_bytes(), bytes);
    assert_eq!(parsed.action_filter_hz(), Some(2.5));
    assert_eq!(parsed.normalizer().clip(), Some(5.0));
    assert_eq!(parsed.provenance().training_step, Some(15_000));
}

#[test]
fn files_round_trip_for_every_architecture() {
    let dir = std::env::temp_dir().join(format!("rally-policy-blobs-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let _remove = RemoveDir(dir.clone());
    let architectures = [
        Architecture::Cnn(CnnSpec::ES),
        Architecture::Cnn(CnnSpec::new(&[16, 32, 16], &[true; 3]).unwrap()),
        Architecture::Cnn(CnnSpec::new(&[32, 64, 32], &[true; 3]).unwrap()),
        Architecture::Mlp(MlpSpec::baseline()),
        Architecture::Mlp(MlpSpec::new(&[64]).unwrap()),
    ];
    for (index, architecture) in architectures.into_iter().enumerate() {
        let params = PolicyParams::initialize(architecture, index as u64);
        let path = dir.join(format!("blob{index}.safetensors"));
        params.save(&path).unwrap();
        assert_eq!(load(&path).unwrap(), params);
    }
}

/// Removes the directory on drop, so a failing assertion does not leave it behind.
struct RemoveDir(std::path::PathBuf);

impl Drop for RemoveDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

#[test]
fn content_hash_follows_tensors_not_metadata() {
    let params = sample_params();
    let mut relabelled = params.clone();
    relabelled.set_action_filter_hz(None).unwrap();
    relabelled.set_provenance(Provenance::default());
    assert_eq!(relabelled.content_hash(), params.content_hash());
    let mut changed = params.clone();
    let mut flat = changed.flat().to_vec();
    flat[100] += 1e-3;
    changed.set_flat(&flat).unwrap();
    assert_ne!(changed.content_hash(), params.content_hash());
    let hash = params.content_hash();
    assert_eq!(
        format!("{:016x}", params.hash_u64()),
        hash.to_string()[..16]
    );
    assert_eq!(ContentHash::from_hex(&hash.to_string()), Some(hash));
}

#[test]
fn tensor_layout_is_the_torch_state_dict() {
    let params = sample_params();
    let (tensors, metadata) = decompose(&params.to_bytes());
    assert_eq!(tensors["conv1.filter.weight"].1, [8, 11, 2]);
    assert_eq!(tensors["conv3.filter.bias"].1, [8]);
    assert_eq!(tensors["obs_norm.std"].1, [OBS_LEN]);
    assert!(!tensors.contains_key("conv3.gate.weight"));
    // Row-major [out, in, k]: element (o=1, i=2, k=1) is index (1*11 + 2)*2 + 1.
    let weight = &tensors["conv1.filter.weight"].2;
    let index = (11 + 2) * 2 + 1;
    let stored = f32::from_le_bytes(weight[index * 4..index * 4 + 4].try_into().unwrap());
    assert_eq!(stored, params.flat()[index]);
    assert_eq!(metadata["format"], "rally-policy");
    assert_eq!(metadata["format_version"], "1");
    assert_eq!(metadata["arch"], "cnn");
    assert_eq!(metadata["channels"], "8,12,8");
    assert_eq!(metadata["gating"], "1,1,0");
    assert_eq!(metadata["action_filter_hz"], "2.5");
    assert_eq!(metadata["obs_clip"], "5");
    assert_eq!(metadata["training_step"], "15000");
    assert_eq!(metadata["parent"], "ab".repeat(32));
}

#[test]
fn missing_tensor_is_refused() {
    let result = parse_edited(|tensors, _| {
        tensors.remove("conv2.gate.bias");
    });
    assert_eq!(
        result,
        Err(BlobError::MissingTensor {
            name: "conv2.gate.bias".into()
        })
    );
    let result = parse_edited(|tensors, _| {
        tensors.remove("obs_norm.mean");
    });
    assert_eq!(
        result,
        Err(BlobError::MissingTensor {
            name: "obs_norm.mean".into()
        })
    );
}

#[test]
fn extra_tensor_is_refused() {
    let result = parse_edited(|tensors, _| {
        tensors.insert("conv3.gate.bias".into(), (Dtype::F32, vec![8], vec![0; 32]));
    });
    assert_eq!(
        result,
        Err(BlobError::UnexpectedTensor {
            name: "conv3.gate.bias".into()
        })
    );
}

#[test]
fn wrong_shape_is_refused() {
    let result = parse_edited(|tensors, _| {
        tensors.get_mut("conv1.filter.weight").unwrap().1 = vec![8, 22];
    });
    assert_eq!(
        result,
        Err(BlobError::WrongShape {
            name: "conv1.filter.weight".into(),
            expected: vec![8, 11, 2],
            found: vec![8, 22]
        })
    );
}

#[test]
fn wrong_dtype_is_refused() {
    let result = parse_edited(|tensors, _| {
        let entry = tensors.get_mut("conv2.filter.bias").unwrap();
        entry.0 = Dtype::F64;
        entry.2 = vec![0; 12 * 8];
    });
    assert_eq!(
        result,
        Err(BlobError::WrongDtype {
            name: "conv2.filter.bias".into(),
            found: "F64".into()
        })
    );
}

#[test]
fn nan_and_inf_are_refused() {
    let result = parse_edited(|tensors, _| set_f32(tensors, "conv1.filter.weight", 3, f32::NAN));
    assert!(matches!(
        result,
        Err(BlobError::NonFinite { ref name, index: 3, .. }) if name == "conv1.filter.weight"
    ));
    let result = parse_edited(|tensors, _| set_f32(tensors, "obs_norm.mean", 10, f32::INFINITY));
    assert_eq!(
        result,
        Err(BlobError::NonFinite {
            name: "obs_norm.mean".into(),
            index: 10,
            value: f32::INFINITY
        })
    );
}

#[test]
fn non_positive_std_is_refused() {
    for value in [0.0, -1.0] {
        let result = parse_edited(|tensors, _| set_f32(tensors, "obs_norm.std", 2, value));
        assert_eq!(result, Err(BlobError::NonPositiveStd { feature: 2, value }));
    }
}

#[test]
fn unknown_architecture_and_format_are_refused() {
    let result = parse_edited(|_, metadata| {
        metadata.insert("arch".into(), "transformer".into());
    });
    assert_eq!(
        result,
        Err(BlobError::UnknownArchitecture {
            found: "transformer".into()
        })
    );
    let result = parse_edited(|_, metadata| {
        metadata.insert("format_version".into(), "2".into());
    });
    assert_eq!(
        result,
        Err(BlobError::UnsupportedVersion { found: "2".into() })
    );
    let result = parse_edited(|_, metadata| {
        metadata.insert("format".into(), "other".into());
    });
    assert_eq!(
        result,
        Err(BlobError::UnknownFormat {
            found: "other".into()
        })
    );
}

#[test]
fn bad_metadata_is_refused() {
    let result = parse_edited(|_, metadata| {
        metadata.remove("gating");
    });
    assert_eq!(result, Err(BlobError::MissingMetadataKey { key: "gating" }));
    let result = parse_edited(|_, metadata| {
        metadata.insert("learning_rate".into(), "0.1".into());
    });
    assert_eq!(
        result,
        Err(BlobError::UnknownMetadataKey {
            key: "learning_rate".into()
        })
    );
    let cases = [
        ("channels", "8,twelve,8"),
        ("channels", "8,12"),
        ("gating", "1,1,2"),
        ("action_filter_hz", "60"),
        ("action_filter_hz", "NaN"),
        ("obs_clip", "0"),
        ("obs_clip", "-3"),
        ("training_step", "-1"),
        ("parent", "abc"),
    ];
    for (key, value) in cases {
        let result = parse_edited(|_, metadata| {
            metadata.insert(key.into(), value.into());
        });
        assert!(
            matches!(&result, Err(BlobError::InvalidMetadata { key: k, value: v, .. }) if *k == key && v == value),
            "{key}={value}: {result:?}"
        );
    }
    // Channels that disagree with the tensors: the tensors are then wrong.
    let result = parse_edited(|_, metadata| {
        metadata.insert("channels".into(), "8,12,16".into());
    });
    assert!(matches!(
        result,
        Err(BlobError::MissingTensor { .. } | BlobError::WrongShape { .. })
    ));
}

#[test]
fn truncated_and_padded_files_are_refused() {
    let bytes = sample_params().to_bytes();
    let n = bytes.len();
    assert_eq!(
        parse_blob(&bytes[..n - 10]),
        Err(BlobError::Truncated {
            expected: n as u64,
            found: n - 10
        })
    );
    // Cut inside the header.
    assert!(matches!(
        parse_blob(&bytes[..40]),
        Err(BlobError::Truncated { found: 40, .. })
    ));
    assert!(matches!(
        parse_blob(&bytes[..5]),
        Err(BlobError::Truncated {
            expected: 8,
            found: 5
        })
    ));
    let mut padded = bytes.clone();
    padded.extend_from_slice(&[0; 4]);
    assert_eq!(
        parse_blob(&padded),
        Err(BlobError::TrailingBytes {
            expected: n as u64,
            found: n + 4
        })
    );
    assert!(matches!(
        parse_blob(b"definitely not a safetensors file"),
        Err(BlobError::Malformed { .. } | BlobError::Truncated { .. })
    ));
}

#[test]
fn oversized_blobs_are_refused_in_memory_and_on_disk() {
    let mut oversized = sample_params().to_bytes();
    oversized.resize(MAX_BLOB_BYTES + 1, 0);
    assert_eq!(
        parse_blob(&oversized),
        Err(BlobError::TooLarge {
            size: MAX_BLOB_BYTES as u64 + 1,
            limit: MAX_BLOB_BYTES
        })
    );
    let path = std::env::temp_dir().join(format!("rally-policy-oversized-{}", std::process::id()));
    std::fs::write(&path, &oversized).unwrap();
    let result = load(&path);
    std::fs::remove_file(&path).unwrap();
    assert!(matches!(result, Err(BlobError::TooLarge { .. })));
    assert!(matches!(
        load("/nonexistent/rally/blob.safetensors"),
        Err(BlobError::Io { .. })
    ));
}

#[test]
fn every_error_is_one_line_naming_the_problem() {
    let result = parse_edited(|tensors, _| {
        tensors.remove("conv2.gate.bias");
    });
    let message = result.unwrap_err().to_string();
    assert!(message.contains("conv2.gate.bias"), "{message}");
    assert!(!message.contains('\n'));
}

/// Random corruption (byte flips, cuts, splices) gives an error or a valid
/// blob, never a panic.
#[test]
fn corrupted_blobs_never_panic() {
    use rand::{RngExt, SeedableRng};
    let bytes = sample_params().to_bytes();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(99);
    let mut refused = 0;
    for _ in 0..3000 {
        let mut corrupted = bytes.clone();
        match rng.random_range(0..3) {
            0 => {
                for _ in 0..rng.random_range(1..8) {
                    let index = rng.random_range(0..corrupted.len());
                    corrupted[index] = rng.random();
                }
            }
            1 => corrupted.truncate(rng.random_range(0..bytes.len())),
            _ => {
                let at = rng.random_range(0..corrupted.len());
                let junk: Vec<u8> = (0..rng.random_range(1..64)).map(|_| rng.random()).collect();
                corrupted.splice(at..at, junk);
            }
        }
        if parse_blob(&corrupted).is_err() {
            refused += 1;
        }
    }
    // Most corruptions hit the header or the data layout and are refused.
    assert!(refused > 1000, "only {refused} of 3000 refused");
}

/// A blob whose values are all finite but overflow inside the network (every weight
/// 3e38) is refused by the probe forward pass, naming it; the shipped policies and a
/// freshly initialized one pass.
#[test]
fn a_finite_blob_that_overflows_is_refused_by_the_probe() {
    let mut params = sample_params();
    let huge = vec![3e38_f32; params.num_params()];
    params.set_flat(&huge).unwrap();
    let refused = parse_blob(&params.to_bytes());
    let Err(BlobError::ProbeFailed(error)) = &refused else {
        panic!("expected the probe to refuse it, got {refused:?}");
    };
    assert!(matches!(
        error.error,
        rally_policy::ActError::NonFiniteAction { .. }
    ));
    let message = refused.unwrap_err().to_string();
    assert!(message.contains("probe forward pass"), "{message}");
    assert!(!message.contains('\n'));

    assert!(parse_blob(&sample_params().to_bytes()).is_ok());
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    for shipped in [
        "policies/default.safetensors",
        "policies/legacy-kinematic/forehand.safetensors",
    ] {
        let params = load(root.join(shipped)).unwrap_or_else(|e| panic!("{shipped}: {e}"));
        rally_policy::probe(&params).unwrap();
    }
}

/// The probe's observations stay inside the contract's position limits and are the same
/// on every call.
#[test]
fn the_probe_observations_are_fixed_and_in_range() {
    use rally_policy::probe::{PROBE_SEQUENCES, PROBE_STEPS, probe_observation};
    for sequence in 0..PROBE_SEQUENCES {
        for step in 0..PROBE_STEPS {
            let observation = probe_observation(sequence, step);
            assert_eq!(observation, probe_observation(sequence, step));
            for (joint, q) in observation.iter().take(8).enumerate() {
                let q = f64::from(*q);
                assert!(
                    q >= rally_contract::robot::POSITION_LOWER[joint] - 1e-6
                        && q <= rally_contract::robot::POSITION_UPPER[joint] + 1e-6
                );
            }
        }
    }
    assert_ne!(
        probe_observation(5, 0),
        probe_observation(5, PROBE_STEPS - 1)
    );
}
