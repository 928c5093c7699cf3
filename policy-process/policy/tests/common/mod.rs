//! Helpers the policy library's test binaries share: a blob taken apart into its tensors and
//! metadata, and put back together, so a test can change one piece.
#![allow(dead_code)]

use std::collections::{BTreeMap, HashMap};

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

pub type Tensors = BTreeMap<String, (Dtype, Vec<usize>, Vec<u8>)>;
pub type Metadata = HashMap<String, String>;

pub fn decompose(bytes: &[u8]) -> (Tensors, Metadata) {
    let (_, header) = SafeTensors::read_metadata(bytes).unwrap();
    let tensors = SafeTensors::deserialize(bytes).unwrap();
    let map = tensors
        .iter()
        .map(|(name, view)| {
            (
                name.to_string(),
                (view.dtype(), view.shape().to_vec(), view.data().to_vec()),
            )
        })
        .collect();
    (map, header.metadata().clone().unwrap_or_default())
}

pub fn compose(tensors: &Tensors, metadata: Metadata) -> Vec<u8> {
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .map(|(name, (dtype, shape, data))| {
            (
                name.clone(),
                TensorView::new(*dtype, shape.clone(), data).unwrap(),
            )
        })
        .collect();
    safetensors::serialize(views, Some(metadata)).unwrap()
}
