//! The shipped architecture (`CnnSpec::ES`, incremental evaluation) with every size a
//! compile-time constant: weights and column histories are fixed arrays, so a step has
//! no slicing, no length checks and no runtime trip counts. The trainer's rollouts spend
//! most of their policy time here. Arithmetic, order and activations are those of
//! `ConvLayer::column_body` term for term, so the actions are bit-identical to the
//! generic path's (tested against it in `tests` below and in `policy.rs`).

use super::{Block, LANES, LoadMap, add, multiply_add, tanh, tanh_times_sigmoid};
use crate::arch::{DILATIONS, HISTORY_LEN, KERNEL_SIZE};
use crate::robot::{JOINT_COUNT, OBS_LEN};

const C1: usize = 8;
const C2: usize = 12;
const C3: usize = JOINT_COUNT;
/// The output widths padded to whole blocks.
const W1: usize = C1.div_ceil(LANES) * LANES;
const W2: usize = C2.div_ceil(LANES) * LANES;
const W3: usize = C3.div_ceil(LANES) * LANES;

/// One conv layer: `OUT` outputs over `CIN` inputs in `BLOCKS` blocks of [tap][input]
/// weight rows (the filter blocks, then the gate blocks when `GATED`), the layout of
/// `ConvLayer::weights`, so the same `LoadMap` fills both. Its output columns are
/// `WIDTH` wide, `OUT` padded to whole blocks: each block is stored as one copy (the
/// padding lanes hold the activation of 0, which no layer reads).
#[derive(Clone, Debug)]
struct FixedConv<
    const CIN: usize,
    const OUT: usize,
    const WIDTH: usize,
    const BLOCKS: usize,
    const GATED: bool,
> {
    weights: [[[Block; CIN]; KERNEL_SIZE]; BLOCKS],
    bias: [Block; BLOCKS],
    map: LoadMap,
}

impl<const CIN: usize, const OUT: usize, const WIDTH: usize, const BLOCKS: usize, const GATED: bool>
    FixedConv<CIN, OUT, WIDTH, BLOCKS, GATED>
{
    const PART_BLOCKS: usize = if GATED { BLOCKS / 2 } else { BLOCKS };

    fn new() -> Self {
        const {
            assert!(Self::PART_BLOCKS == OUT.div_ceil(LANES));
            assert!(WIDTH == Self::PART_BLOCKS * LANES);
            assert!(BLOCKS == Self::PART_BLOCKS * if GATED { 2 } else { 1 });
        }
        Self {
            weights: [[[[0.0; LANES]; CIN]; KERNEL_SIZE]; BLOCKS],
            bias: [[0.0; LANES]; BLOCKS],
            map: LoadMap::conv(CIN, OUT, GATED),
        }
    }

    fn load(&mut self, flat: &[f32]) -> usize {
        self.map.load(
            flat,
            self.weights
                .as_flattened_mut()
                .as_flattened_mut()
                .as_flattened_mut(),
            self.bias.as_flattened_mut(),
        )
    }

    /// The newest column of `N` networks' layers at once, their chains interleaved
    /// term by term (N = 2: the latency of one overlaps the other's). Each output is
    /// (bias + tap-0 terms in input order) + (0 + tap-1 terms in input order), then the
    /// activation: exactly `ConvLayer::column_body`. The outputs are returned rather
    /// than written through references so that the caller needs no array of mutable
    /// borrows (building one with `array::map` was an out-of-line call per layer).
    #[inline(always)]
    fn columns<const N: usize>(
        layers: [&Self; N],
        older: [&[f32; CIN]; N],
        newer: [&[f32; CIN]; N],
    ) -> [[f32; WIDTH]; N] {
        let mut out = [[0.0; WIDTH]; N];
        for block in 0..Self::PART_BLOCKS {
            let gate_block = Self::PART_BLOCKS + block;
            let mut f: [Block; N] = std::array::from_fn(|n| layers[n].bias[block]);
            let mut f_tap1 = [[0.0; LANES]; N];
            let mut activated = [[0.0; LANES]; N];
            if GATED {
                let mut g: [Block; N] = std::array::from_fn(|n| layers[n].bias[gate_block]);
                let mut g_tap1 = [[0.0; LANES]; N];
                for i in 0..CIN {
                    for n in 0..N {
                        let weights = &layers[n].weights;
                        let (filter, gate) = (&weights[block], &weights[gate_block]);
                        let (older, newer) = (older[n][i], newer[n][i]);
                        multiply_add(&mut f[n], &filter[0][i], older);
                        multiply_add(&mut f_tap1[n], &filter[1][i], newer);
                        multiply_add(&mut g[n], &gate[0][i], older);
                        multiply_add(&mut g_tap1[n], &gate[1][i], newer);
                    }
                }
                for n in 0..N {
                    let (f, g) = (add(f[n], f_tap1[n]), add(g[n], g_tap1[n]));
                    for lane in 0..LANES {
                        activated[n][lane] = tanh_times_sigmoid(f[lane], g[lane]);
                    }
                }
            } else {
                for i in 0..CIN {
                    for n in 0..N {
                        let filter = &layers[n].weights[block];
                        multiply_add(&mut f[n], &filter[0][i], older[n][i]);
                        multiply_add(&mut f_tap1[n], &filter[1][i], newer[n][i]);
                    }
                }
                for n in 0..N {
                    let f = add(f[n], f_tap1[n]);
                    for lane in 0..LANES {
                        activated[n][lane] = tanh(f[lane]);
                    }
                }
            }
            for n in 0..N {
                out[n].as_chunks_mut::<LANES>().0[block] = activated[n];
            }
        }
        out
    }
}

/// The first `P` values of a padded column (the layer's real outputs).
#[inline(always)]
fn first_of<const P: usize, const W: usize>(column: &[f32; W]) -> &[f32; P] {
    const { assert!(P <= W) };
    column.first_chunk().expect("P <= W")
}

/// `ColumnHistory` with constant sizes: `C` columns of `W` values, a ring.
#[derive(Clone, Debug)]
struct Ring<const W: usize, const C: usize> {
    /// Slot of the newest column, always < C.
    newest: usize,
    data: [[f32; W]; C],
}

impl<const W: usize, const C: usize> Ring<W, C> {
    fn new() -> Self {
        Self {
            newest: C - 1,
            data: [[0.0; W]; C],
        }
    }

    #[inline(always)]
    fn newest_minus(&self, lag: usize) -> &[f32; W] {
        debug_assert!(lag < C);
        let slot = if self.newest >= lag {
            self.newest - lag
        } else {
            self.newest + C - lag
        };
        &self.data[slot]
    }

    /// Drops the oldest column and returns its slot as the newest.
    #[inline(always)]
    fn advance(&mut self) -> &mut [f32; W] {
        self.newest = if self.newest + 1 == C {
            0
        } else {
            self.newest + 1
        };
        &mut self.data[self.newest]
    }

    /// At an episode's start the history is the first column repeated.
    #[inline(always)]
    fn fill_with_newest(&mut self) {
        self.data = [self.data[self.newest]; C];
    }
}

/// The ES network in fixed arrays, incremental evaluation only (the full-window mode and
/// every other architecture use `CnnNet`).
#[derive(Clone, Debug)]
pub(crate) struct EsNet {
    layer1: FixedConv<OBS_LEN, C1, W1, { 2 * W1 / LANES }, true>,
    layer2: FixedConv<C1, C2, W2, { 2 * W2 / LANES }, true>,
    layer3: FixedConv<C2, C3, W3, { W3 / LANES }, false>,
    /// Layer i's input keeps its last dilation_i + 1 columns, as in `CnnNet`.
    recent_inputs: Ring<OBS_LEN, { DILATIONS[0] + 1 }>,
    recent_layer1: Ring<W1, { DILATIONS[1] + 1 }>,
    recent_layer2: Ring<W2, { DILATIONS[2] + 1 }>,
    features: [f32; W3],
}

impl EsNet {
    /// Zero weights; `load` fills them.
    pub(crate) fn new() -> Self {
        Self {
            layer1: FixedConv::new(),
            layer2: FixedConv::new(),
            layer3: FixedConv::new(),
            recent_inputs: Ring::new(),
            recent_layer1: Ring::new(),
            recent_layer2: Ring::new(),
            features: [0.0; W3],
        }
    }

    /// Copies a flat vector in the ES layout (its length already checked).
    pub(crate) fn load(&mut self, flat: &[f32]) {
        let mut cursor = self.layer1.load(flat);
        cursor += self.layer2.load(&flat[cursor..]);
        cursor += self.layer3.load(&flat[cursor..]);
        debug_assert_eq!(cursor, flat.len());
    }

    #[inline]
    pub(crate) fn step(&mut self, x: &[f32; OBS_LEN], first: bool) -> [f32; JOINT_COUNT] {
        Self::steps([self], [x], [first]);
        *first_of(&self.features)
    }

    /// `a.step(x[0], first[0])` and `b.step(x[1], first[1])`, bit for bit, side by side.
    #[inline]
    pub(crate) fn step_pair(
        a: &mut EsNet,
        b: &mut EsNet,
        x: [&[f32; OBS_LEN]; 2],
        first: [bool; 2],
    ) -> [[f32; JOINT_COUNT]; 2] {
        Self::steps([&mut *a, &mut *b], x, first);
        [*first_of(&a.features), *first_of(&b.features)]
    }

    /// Re-derives the column histories from a window of normalized observations, as if
    /// the current weights had stepped through it from an episode's start: the kept
    /// columns of every layer depend only on observations inside the window, so this
    /// equals `CnnNet::rebuild`'s full-window recomputation bit for bit.
    pub(crate) fn rebuild(&mut self, window: &[[f32; OBS_LEN]; HISTORY_LEN]) {
        const { assert!(DILATIONS[0] + DILATIONS[1] + DILATIONS[2] < HISTORY_LEN) };
        for (t, observation) in window.iter().enumerate() {
            self.step(observation, t == 0);
        }
    }

    /// Detects AVX2 once per step, as `CnnNet::step_incremental` does.
    #[inline(always)]
    fn steps<const N: usize>(nets: [&mut EsNet; N], x: [&[f32; OBS_LEN]; N], first: [bool; N]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the running CPU supports AVX2, checked just above.
            unsafe { Self::steps_avx2(nets, x, first) };
            return;
        }
        Self::steps_body(nets, x, first);
    }

    /// See `ConvLayer::column_avx2`: AVX2 without FMA, so the same bits.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn steps_avx2<const N: usize>(
        nets: [&mut EsNet; N],
        x: [&[f32; OBS_LEN]; N],
        first: [bool; N],
    ) {
        Self::steps_body(nets, x, first);
    }

    #[inline(always)]
    fn steps_body<const N: usize>(
        nets: [&mut EsNet; N],
        x: [&[f32; OBS_LEN]; N],
        first: [bool; N],
    ) {
        for n in 0..N {
            *nets[n].recent_inputs.advance() = *x[n];
            if first[n] {
                nets[n].recent_inputs.fill_with_newest();
            }
        }
        let layer1 = FixedConv::columns::<N>(
            std::array::from_fn(|n| &nets[n].layer1),
            std::array::from_fn(|n| nets[n].recent_inputs.newest_minus(DILATIONS[0])),
            std::array::from_fn(|n| nets[n].recent_inputs.newest_minus(0)),
        );
        for n in 0..N {
            *nets[n].recent_layer1.advance() = layer1[n];
            if first[n] {
                nets[n].recent_layer1.fill_with_newest();
            }
        }
        let layer2 = FixedConv::columns::<N>(
            std::array::from_fn(|n| &nets[n].layer2),
            std::array::from_fn(|n| first_of(nets[n].recent_layer1.newest_minus(DILATIONS[1]))),
            std::array::from_fn(|n| first_of(nets[n].recent_layer1.newest_minus(0))),
        );
        for n in 0..N {
            *nets[n].recent_layer2.advance() = layer2[n];
            if first[n] {
                nets[n].recent_layer2.fill_with_newest();
            }
        }
        let features = FixedConv::columns::<N>(
            std::array::from_fn(|n| &nets[n].layer3),
            std::array::from_fn(|n| first_of(nets[n].recent_layer2.newest_minus(DILATIONS[2]))),
            std::array::from_fn(|n| first_of(nets[n].recent_layer2.newest_minus(0))),
        );
        for n in 0..N {
            nets[n].features = features[n];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx2_build_of_the_fixed_path_is_bit_identical_to_the_baseline_one() {
        if !std::arch::is_x86_feature_detected!("avx2") {
            eprintln!("no AVX2 on this CPU: the baseline path is the only one");
            return;
        }
        let flat: Vec<f32> = (0..976)
            .map(|i| ((i * 7919 % 1009) as f32 - 504.0) * 0.006)
            .collect();
        let (mut baseline, mut wide) = (EsNet::new(), EsNet::new());
        baseline.load(&flat);
        wide.load(&flat);
        for step in 0..2_000usize {
            let x: [f32; OBS_LEN] = std::array::from_fn(|i| {
                (((i + step * 13) * 104_729 % 2003) as f32 - 1001.0) * 0.004
            });
            let first = step % 150 == 0;
            EsNet::steps_body([&mut baseline], [&x], [first]);
            // SAFETY: AVX2 is present (checked at the top).
            unsafe { EsNet::steps_avx2([&mut wide], [&x], [first]) };
            assert_eq!(
                baseline.features.map(f32::to_bits),
                wide.features.map(f32::to_bits),
                "step {step}"
            );
        }
    }
}
