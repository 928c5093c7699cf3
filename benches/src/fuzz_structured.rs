//! Structured (property-based) inputs for the fuzzer: instead of mutating bytes, each input
//! is built from a corpus entry's structure by `arbitrary`'s [`Unstructured`] reading seeded
//! random bytes. A blob stays a well-formed safetensors file (its header is valid JSON and
//! its offsets match its data unless an edit breaks them on purpose) whose tensors get other
//! dtypes, shapes, names, values and metadata; an experiment stays valid TOML whose values
//! change kind and size, whose keys vanish or appear, whose sections move between files; a
//! frame is a sequence of fields each drawn from the values that break arithmetic. Byte
//! mutation rarely gets past the JSON or TOML syntax; these inputs all do, and so test the
//! checks behind it.
//!
//! Input `i` of a run depends only on the run's seed and `i`, as with the mutations.

use arbitrary::{Result, Unstructured};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::fuzz::Target;

/// Raw bytes `Unstructured` draws one input's choices from (far more than an input uses;
/// when they run out, every later choice is its range's first value).
const RAW_BYTES: usize = 4096;

/// Mixed into the input seed so that structured input `i` is not mutation input `i`'s
/// random stream.
const STRUCTURED_STREAM: u64 = 0x5354_5255_4354;

/// Input `index` of a structured run seeded `seed`, from `corpus` (the mutation fuzzer's).
pub fn input(target: Target, corpus: &[Vec<u8>], seed: u64, index: u64) -> Vec<u8> {
    let mut rng = ChaCha8Rng::seed_from_u64(shm_schemas::seeds::derive(&[
        seed,
        index,
        STRUCTURED_STREAM,
    ]));
    let mut raw = vec![0u8; RAW_BYTES];
    rng.fill_bytes(&mut raw);
    let mut u = Unstructured::new(&raw);
    let built = match target {
        Target::Blob => blob(&mut u, corpus),
        Target::Experiment => experiment(&mut u, corpus),
        Target::Frames => frames(&mut u),
    };
    // Every generator returns an input whatever bytes it read; the fallback is never taken
    // but keeps the function total.
    built.unwrap_or_else(|_| corpus[0].clone())
}

/// Floats that break arithmetic and checks.
const INTERESTING_F64: [f64; 14] = [
    0.0,
    -0.0,
    1.0,
    -1.0,
    f64::NAN,
    f64::INFINITY,
    f64::NEG_INFINITY,
    f64::MAX,
    f64::MIN,
    f64::MIN_POSITIVE,
    5e-324,
    1e300,
    3.2,
    100.0,
];

const INTERESTING_F32: [f32; 10] = [
    0.0,
    -0.0,
    f32::NAN,
    f32::INFINITY,
    f32::NEG_INFINITY,
    f32::MAX,
    f32::MIN,
    1e-45,
    1e30,
    -1.0,
];

const INTERESTING_I64: [i64; 12] = [
    0,
    1,
    -1,
    2,
    255,
    256,
    65_536,
    i32::MAX as i64,
    u32::MAX as i64,
    i64::MAX,
    i64::MIN,
    1 << 40,
];

const DTYPES: [&str; 11] = [
    "F32", "F64", "F16", "BF16", "I32", "I64", "U8", "I8", "BOOL", "F8_E4M3", "XYZ",
];

fn interesting_f64(u: &mut Unstructured) -> Result<f64> {
    Ok(if u.ratio(1, 2)? {
        *u.choose(&INTERESTING_F64)?
    } else {
        f64::from_bits(u.arbitrary()?)
    })
}

fn small_string(u: &mut Unstructured) -> Result<String> {
    let len = u.int_in_range(0..=24)?;
    let mut text = String::new();
    for _ in 0..len {
        let c = match u.int_in_range(0..=9)? {
            0 => '\0',
            1 => '"',
            2 => '\n',
            3 => '.',
            4 => 'é',
            _ => char::from(u.int_in_range(b'a'..=b'z')?),
        };
        text.push(c);
    }
    Ok(text)
}

/// One tensor of a safetensors file.
struct Tensor {
    name: String,
    dtype: String,
    shape: Vec<u64>,
    data: Vec<u8>,
}

/// The tensors and metadata of a safetensors file (None if `bytes` is not one).
fn split_safetensors(
    bytes: &[u8],
) -> Option<(Vec<Tensor>, serde_json::Map<String, serde_json::Value>)> {
    let header_len = u64::from_le_bytes(bytes.get(..8)?.try_into().ok()?) as usize;
    let header: serde_json::Value =
        serde_json::from_slice(bytes.get(8..8usize.checked_add(header_len)?)?).ok()?;
    let body = &bytes[8 + header_len..];
    let mut metadata = serde_json::Map::new();
    let mut tensors = Vec::new();
    for (name, entry) in header.as_object()? {
        if name == "__metadata__" {
            metadata = entry.as_object()?.clone();
            continue;
        }
        let offsets = entry.get("data_offsets")?.as_array()?;
        let (start, end) = (offsets.first()?.as_u64()?, offsets.get(1)?.as_u64()?);
        tensors.push(Tensor {
            name: name.clone(),
            dtype: entry.get("dtype")?.as_str()?.to_owned(),
            shape: entry
                .get("shape")?
                .as_array()?
                .iter()
                .map(serde_json::Value::as_u64)
                .collect::<Option<_>>()?,
            data: body.get(start as usize..end as usize)?.to_vec(),
        });
    }
    Some((tensors, metadata))
}

/// A safetensors file from a corpus blob's tensors, 1-4 structured edits applied.
fn blob(u: &mut Unstructured, corpus: &[Vec<u8>]) -> Result<Vec<u8>> {
    let base = u.choose(corpus)?;
    let Some((mut tensors, mut metadata)) = split_safetensors(base) else {
        return Ok(base.clone());
    };
    let names: Vec<String> = tensors.iter().map(|t| t.name.clone()).collect();
    let mut break_offsets = false;
    for _ in 0..u.int_in_range(1..=4)? {
        let count = tensors.len();
        let at = if count == 0 {
            None
        } else {
            Some(u.choose_index(count)?)
        };
        match (u.int_in_range(0..=10)?, at) {
            (0, Some(i)) => tensors[i].dtype = u.choose(&DTYPES)?.to_string(),
            (1, Some(i)) if !tensors[i].shape.is_empty() => {
                let dim = u.choose_index(tensors[i].shape.len())?;
                tensors[i].shape[dim] = if u.ratio(1, 2)? {
                    *u.choose(&[0, 1, 2, 3, u32::MAX as u64, u64::MAX, 1 << 62])?
                } else {
                    u.int_in_range(0..=64)?
                };
            }
            (2, Some(i)) => {
                if u.ratio(1, 2)? {
                    tensors[i].shape.push(u.int_in_range(0..=4)?);
                } else {
                    tensors[i].shape.pop();
                }
            }
            (3, Some(i)) if tensors[i].data.len() >= 4 => {
                // An element as f32 (the blobs' dtype) or the raw bytes of one.
                let element = u.choose_index(tensors[i].data.len() / 4)? * 4;
                let value = if u.ratio(3, 4)? {
                    *u.choose(&INTERESTING_F32)?
                } else {
                    f32::from_bits(u.arbitrary()?)
                };
                tensors[i].data[element..element + 4].copy_from_slice(&value.to_le_bytes());
            }
            (4, Some(i)) => {
                tensors.remove(i);
            }
            (5, Some(i)) => {
                let copy = Tensor {
                    name: format!("{}{}", tensors[i].name, small_string(u)?),
                    dtype: tensors[i].dtype.clone(),
                    shape: tensors[i].shape.clone(),
                    data: tensors[i].data.clone(),
                };
                tensors.push(copy);
            }
            (6, Some(i)) => {
                tensors[i].name = if u.ratio(1, 2)? {
                    u.choose(&names)?.clone()
                } else {
                    small_string(u)?
                };
            }
            (7, _) => {
                let key = if !metadata.is_empty() && u.ratio(2, 3)? {
                    let keys: Vec<String> = metadata.keys().cloned().collect();
                    u.choose(&keys)?.clone()
                } else {
                    small_string(u)?
                };
                let value = match u.int_in_range(0..=3)? {
                    0 => format!("{}", interesting_f64(u)?),
                    1 => format!("{}", u.choose(&INTERESTING_I64)?),
                    2 => small_string(u)?,
                    _ => format!("[{}, {}]", interesting_f64(u)?, u.int_in_range(0..=9)?),
                };
                metadata.insert(key, serde_json::Value::String(value));
            }
            (8, Some(i)) => {
                let data = &mut tensors[i].data;
                if u.ratio(1, 2)? {
                    data.truncate(u.int_in_range(0..=data.len())?);
                } else {
                    let extra = u.int_in_range(1..=64)?;
                    for _ in 0..extra {
                        data.push(u.arbitrary()?);
                    }
                }
            }
            (9, _) if !metadata.is_empty() => {
                let keys: Vec<String> = metadata.keys().cloned().collect();
                metadata.remove(u.choose(&keys)?);
            }
            (10, _) => break_offsets = true,
            _ => {}
        }
    }
    let mut header = serde_json::Map::new();
    let mut body = Vec::new();
    for tensor in &tensors {
        let start = body.len() as u64;
        body.extend_from_slice(&tensor.data);
        let mut offsets = [start, body.len() as u64];
        if break_offsets && u.ratio(1, 2)? {
            offsets[u.int_in_range(0..=1)?] = *u.choose(&[0, 1, u64::MAX, start + 3])?;
        }
        header.insert(
            tensor.name.clone(),
            serde_json::json!({
                "dtype": tensor.dtype,
                "shape": tensor.shape,
                "data_offsets": offsets,
            }),
        );
    }
    if !metadata.is_empty() {
        header.insert(
            "__metadata__".into(),
            serde_json::Value::Object(metadata.clone()),
        );
    }
    let header = serde_json::to_vec(&serde_json::Value::Object(header)).expect("JSON");
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(&header);
    bytes.extend_from_slice(&body);
    Ok(bytes)
}

/// A step on the way to a value inside a TOML document.
#[derive(Clone)]
enum Step {
    Key(String),
    Index(usize),
}

/// The path of every value under `value` (tables and arrays too), depth first.
fn paths(value: &toml::Value, here: &mut Vec<Step>, out: &mut Vec<Vec<Step>>) {
    match value {
        toml::Value::Table(table) => {
            for (key, child) in table {
                here.push(Step::Key(key.clone()));
                out.push(here.clone());
                paths(child, here, out);
                here.pop();
            }
        }
        toml::Value::Array(items) => {
            for (i, child) in items.iter().enumerate() {
                here.push(Step::Index(i));
                out.push(here.clone());
                paths(child, here, out);
                here.pop();
            }
        }
        _ => {}
    }
}

fn at_path<'v>(value: &'v mut toml::Value, path: &[Step]) -> Option<&'v mut toml::Value> {
    let mut here = value;
    for step in path {
        here = match (here, step) {
            (toml::Value::Table(table), Step::Key(key)) => table.get_mut(key)?,
            (toml::Value::Array(items), Step::Index(i)) => items.get_mut(*i)?,
            _ => return None,
        };
    }
    Some(here)
}

/// A TOML value of any kind, as a parser's checks would least expect.
fn toml_value(u: &mut Unstructured, words: &[String], depth: u32) -> Result<toml::Value> {
    Ok(match u.int_in_range(0..=6)? {
        0 => toml::Value::Integer(if u.ratio(2, 3)? {
            *u.choose(&INTERESTING_I64)?
        } else {
            u.arbitrary()?
        }),
        1 => toml::Value::Float(interesting_f64(u)?),
        2 => toml::Value::String(if !words.is_empty() && u.ratio(2, 3)? {
            u.choose(words)?.clone()
        } else {
            small_string(u)?
        }),
        3 => toml::Value::Boolean(u.arbitrary()?),
        4 if depth < 2 => {
            let len = u.int_in_range(0..=4)?;
            let mut items = Vec::new();
            for _ in 0..len {
                items.push(toml_value(u, words, depth + 1)?);
            }
            toml::Value::Array(items)
        }
        5 if depth < 2 => {
            let mut table = toml::Table::new();
            table.insert(small_string(u)?, toml_value(u, words, depth + 1)?);
            toml::Value::Table(table)
        }
        _ => toml::Value::Float(u.int_in_range(-1000..=1000)? as f64 / 7.0),
    })
}

/// The string values of a TOML document (the names a file uses: distributions, rewards,
/// architectures), for values that are valid somewhere.
fn string_values(value: &toml::Value, out: &mut Vec<String>) {
    match value {
        toml::Value::String(text) => out.push(text.clone()),
        toml::Value::Table(table) => table.values().for_each(|v| string_values(v, out)),
        toml::Value::Array(items) => items.iter().for_each(|v| string_values(v, out)),
        _ => {}
    }
}

/// An experiment file from a corpus entry's TOML, 1-4 structured edits applied.
fn experiment(u: &mut Unstructured, corpus: &[Vec<u8>]) -> Result<Vec<u8>> {
    let parse = |bytes: &[u8]| {
        std::str::from_utf8(bytes)
            .ok()
            .and_then(|text| text.parse::<toml::Table>().ok())
    };
    let base = u.choose(corpus)?;
    let Some(table) = parse(base) else {
        return Ok(base.clone());
    };
    let mut document = toml::Value::Table(table);
    let mut words = Vec::new();
    string_values(&document, &mut words);
    for _ in 0..u.int_in_range(1..=4)? {
        let mut all = Vec::new();
        paths(&document, &mut Vec::new(), &mut all);
        if all.is_empty() {
            break;
        }
        let path = u.choose(&all)?.clone();
        match u.int_in_range(0..=5)? {
            // Another value, of the same kind or not.
            0 | 1 => {
                let value = toml_value(u, &words, 0)?;
                if let Some(slot) = at_path(&mut document, &path) {
                    *slot = value;
                }
            }
            // The same kind, nudged: a number scaled or negated, a string from the file.
            2 => {
                if let Some(slot) = at_path(&mut document, &path) {
                    match slot {
                        toml::Value::Integer(n) => {
                            *n = n.saturating_mul(*u.choose(&[-1, 0, 2, 1000, i64::MAX])?)
                        }
                        toml::Value::Float(x) => *x *= *u.choose(&[-1.0, 0.0, 1e-9, 1e9])?,
                        toml::Value::String(text) if !words.is_empty() => {
                            *text = u.choose(&words)?.clone()
                        }
                        _ => {}
                    }
                }
            }
            // Removed.
            3 => {
                let (last, parent) = path.split_last().expect("a path has a step");
                match (at_path(&mut document, parent), last) {
                    (Some(toml::Value::Table(table)), Step::Key(key)) => {
                        table.remove(key);
                    }
                    (Some(toml::Value::Array(items)), Step::Index(i)) if *i < items.len() => {
                        items.remove(*i);
                    }
                    _ => {}
                }
            }
            // A key added beside it: a known word or a new one.
            4 => {
                let key = if u.ratio(1, 2)? && !words.is_empty() {
                    u.choose(&words)?.clone()
                } else {
                    small_string(u)?
                };
                let value = toml_value(u, &words, 0)?;
                let parent = &path[..path.len() - 1];
                if let Some(toml::Value::Table(table)) = at_path(&mut document, parent) {
                    table.insert(key, value);
                }
            }
            // A section of another file in place of this one's.
            _ => {
                let donor = u.choose(corpus)?;
                if let (Some(donor), Step::Key(key)) = (parse(donor), &path[0])
                    && let Some(section) = donor.get(key)
                    && let toml::Value::Table(table) = &mut document
                {
                    table.insert(key.clone(), section.clone());
                }
            }
        }
    }
    Ok(toml::to_string(&document).unwrap_or_default().into_bytes())
}

/// The bytes of a frame: 8-byte fields each an interesting float, an interesting integer,
/// a plausible joint value, or any bits.
fn frames(u: &mut Unstructured) -> Result<Vec<u8>> {
    use shm_schemas::frames::{CommandFrame, ObservationFrame, ParamVerdict};
    let size = [
        std::mem::size_of::<ObservationFrame>(),
        std::mem::size_of::<CommandFrame>(),
        std::mem::size_of::<ParamVerdict>(),
    ]
    .into_iter()
    .max()
    .expect("three sizes");
    let mut bytes = Vec::with_capacity(size + 8);
    while bytes.len() < size {
        let word: u64 = match u.int_in_range(0..=3)? {
            0 => u.choose(&INTERESTING_F64)?.to_bits(),
            1 => *u.choose(&INTERESTING_I64)? as u64,
            2 => (u.int_in_range(-4000..=4000)? as f64 / 1000.0).to_bits(),
            _ => u.arbitrary()?,
        };
        bytes.extend_from_slice(&word.to_le_bytes());
    }
    Ok(bytes)
}
