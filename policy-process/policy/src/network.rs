//! Inference engines: the network's layers, re-laid out for the hot path, and
//! the per-layer column caches that make a step cost one new column per layer.
//!
//! Weights are stored transposed relative to PyTorch (input-major, output
//! innermost) so that each input value is multiplied into every output with one
//! contiguous, vectorizable loop. Every output's sum still runs in one fixed
//! order (bias, then inputs in order), shared by the incremental and the
//! full-window evaluation, which is why the two give bit-identical results.

use crate::arch::{Architecture, CnnSpec, DILATIONS, HISTORY_LEN, KERNEL_SIZE};
use crate::robot::{JOINT_COUNT, OBS_LEN};

mod es;

/// How the CNN evaluates a step. Both give bit-identical actions.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Evaluation {
    /// Computes only the newest column of each layer from cached older columns.
    #[default]
    Incremental,
    /// Recomputes every column over the whole 8-step window, as the PyTorch module does.
    FullWindow,
}

/// Fixed number of equally wide columns in one buffer, used as a ring: a new
/// step overwrites the oldest slot instead of shifting every column down, so
/// advancing copies nothing (three histories advance on every CNN step).
#[derive(Clone, Debug)]
struct ColumnHistory {
    width: usize,
    columns: usize,
    /// Slot of the newest column.
    newest: usize,
    data: Vec<f32>,
}

impl ColumnHistory {
    fn new(width: usize, columns: usize) -> Self {
        Self {
            width,
            columns,
            newest: columns - 1,
            data: vec![0.0; width * columns],
        }
    }

    fn slot(&self, slot: usize) -> &[f32] {
        &self.data[slot * self.width..(slot + 1) * self.width]
    }

    /// The slot `lag` columns before the newest (lag < columns), without a
    /// division: the ring is a handful of columns long.
    #[inline(always)]
    fn slot_before_newest(&self, lag: usize) -> usize {
        debug_assert!(lag < self.columns);
        if self.newest >= lag {
            self.newest - lag
        } else {
            self.newest + self.columns - lag
        }
    }

    /// Column `index`, counted from the oldest.
    fn at(&self, index: usize) -> &[f32] {
        self.slot(self.slot_before_newest(self.columns - 1 - index))
    }

    fn at_mut(&mut self, index: usize) -> &mut [f32] {
        let slot = self.slot_before_newest(self.columns - 1 - index);
        &mut self.data[slot * self.width..(slot + 1) * self.width]
    }

    /// Column `lag` steps before the newest.
    fn newest_minus(&self, lag: usize) -> &[f32] {
        self.slot(self.slot_before_newest(lag))
    }

    /// Drops the oldest column and returns its (stale) slot as the newest.
    fn advance(&mut self) -> &mut [f32] {
        self.newest = if self.newest + 1 == self.columns {
            0
        } else {
            self.newest + 1
        };
        let start = self.newest * self.width;
        &mut self.data[start..start + self.width]
    }

    /// Copies the newest column into every older one: at an episode's start
    /// the history is the first observation repeated.
    fn fill_with_newest(&mut self) {
        let width = self.width;
        let start = self.newest * width;
        let (before, rest) = self.data.split_at_mut(start);
        let (newest, after) = rest.split_at_mut(width);
        for column in before
            .chunks_exact_mut(width)
            .chain(after.chunks_exact_mut(width))
        {
            column.copy_from_slice(newest);
        }
    }

    /// All columns oldest first, contiguous (the MLP's flattened window): rotates
    /// the ring in place so that the newest column is the last slot.
    fn ordered(&mut self) -> &[f32] {
        let oldest = self.slot_before_newest(self.columns - 1);
        self.data.rotate_left(oldest * self.width);
        self.newest = self.columns - 1;
        &self.data
    }
}

/// Lanes of the fixed-size accumulator blocks: each layer's outputs are padded
/// to a multiple of it so that every inner loop has a constant trip count the
/// compiler turns into SIMD without bounds checks.
const LANES: usize = 8;

type Block = [f32; LANES];

fn blocks_for(width: usize) -> usize {
    width.div_ceil(LANES)
}

/// NaN-preserving clamp (`f32::clamp` would too, but this form vectorizes).
#[inline(always)]
fn clamp_keep_nan(x: f32, low: f32, high: f32) -> f32 {
    if x > high {
        high
    } else if x < low {
        low
    } else {
        x
    }
}

/// e^x for |x| <= 80 (NaN in, NaN out), branch-free so that loops over it
/// vectorize. Range reduction x = n ln2 + r with |r| <= ln2 / 2 (Cody-Waite:
/// `LN2_HI` has 15 significant bits, so n * LN2_HI is exact for |n| <= 128),
/// then the degree-8 Taylor polynomial of e^r, whose truncation error is below
/// 0.35^9 / 9! * e^0.35 < 3e-10 relative (far below an f32 ulp), then the
/// scale 2^n built in the exponent bits.
/// (c_k = 1/k!: `low` holds the c0..c3 terms, the rest is c4..c8 over r^4.)
#[inline(always)]
fn exp_reduced(x: f32) -> f32 {
    exp_reduced_scaled(x, x * LOG2_E)
}

const LOG2_E: f32 = std::f32::consts::LOG2_E;

/// e^(2c), bit for bit `exp_reduced(2.0 * c)`: doubling is exact, so (2c) * LOG2_E and
/// c * (2 LOG2_E) are the same rounded product, and the latter does not wait for the
/// doubling (tanh's argument is on the network's critical path).
#[inline(always)]
fn exp_of_twice(c: f32) -> f32 {
    exp_reduced_scaled(2.0 * c, c * (2.0 * LOG2_E))
}

/// `exp_reduced(x)` given `x_log2e = x * LOG2_E` (however it was rounded to that value).
#[inline(always)]
fn exp_reduced_scaled(x: f32, x_log2e: f32) -> f32 {
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // Adding 1.5 * 2^23 rounds to an integer held in the low mantissa bits.
    const ROUNDER: f32 = 12_582_912.0;
    let shifted = x_log2e + ROUNDER;
    let n = shifted - ROUNDER;
    let n_bits = shifted.to_bits().wrapping_sub(ROUNDER.to_bits());
    let r = (x - n * LN2_HI) - n * LN2_LO;
    // Estrin's scheme: pairs of terms in parallel, so the chain of dependent
    // operations is 4 deep instead of Horner's 14 (activations are latency-bound).
    let r2 = r * r;
    let r4 = r2 * r2;
    let low = (1.0 + r) + r2 * (0.5 + r * (1.0 / 6.0));
    let high = (1.0 / 24.0 + r * (1.0 / 120.0)) + r2 * (1.0 / 720.0 + r * (1.0 / 5040.0));
    let p = low + r4 * (high + r4 * (1.0 / 40320.0));
    p * f32::from_bits(n_bits.wrapping_add(127).wrapping_shl(23))
}

/// tanh(x) = (e^2x - 1) / (e^2x + 1); beyond |x| = 10 it is +-1 in f32.
#[inline(always)]
fn tanh(x: f32) -> f32 {
    let e = exp_of_twice(clamp_keep_nan(x, -10.0, 10.0));
    (e - 1.0) / (e + 1.0)
}

/// tanh(f) * sigmoid(g) with one division: (e^2f - 1) / ((e^2f + 1)(1 + e^-g)).
/// g is clamped to +-40, where sigmoid is within 5e-18 of 0 or 1.
#[inline(always)]
fn tanh_times_sigmoid(f: f32, g: f32) -> f32 {
    let e = exp_of_twice(clamp_keep_nan(f, -10.0, 10.0));
    let d = exp_reduced(-clamp_keep_nan(g, -40.0, 40.0));
    (e - 1.0) / ((e + 1.0) * (1.0 + d))
}

#[inline(always)]
fn multiply_add(sum: &mut Block, weights: &Block, x: f32) {
    for lane in 0..LANES {
        sum[lane] += weights[lane] * x;
    }
}

#[inline(always)]
fn add(a: Block, b: Block) -> Block {
    std::array::from_fn(|lane| a[lane] + b[lane])
}

/// Writes `block[..out.len()]` into `out` (at most one block) as fixed-size copies: a
/// loop or a copy of a variable-length prefix becomes a memcpy call per block (LLVM
/// recognises the loop), ~1.5% of a rollout's time.
#[inline(always)]
fn store_prefix(out: &mut [f32], block: &Block) {
    if let Ok(whole) = <&mut Block>::try_from(&mut *out) {
        *whole = *block;
        return;
    }
    let (mut out, mut block) = (out, &block[..]);
    for size in [4, 2, 1] {
        if out.len() >= size {
            let (head, tail) = std::mem::take(&mut out).split_at_mut(size);
            head.copy_from_slice(&block[..size]);
            (out, block) = (tail, &block[size..]);
        }
    }
}

/// One Conv1d of kernel 2 evaluated at one output position: it sees the input
/// column `dilation` steps older (tap 0) and the current one (tap 1).
#[derive(Clone, Debug)]
struct ConvLayer {
    in_channels: usize,
    gated: bool,
    /// Blocks per part (filter, gate): out_channels padded to whole LANES.
    part_blocks: usize,
    /// [block][tap][input channel]: the blocks are the filter outputs, then
    /// (when gated) the gate outputs, each part padded with zero weights.
    weights: Vec<Block>,
    bias: Vec<Block>,
    map: LoadMap,
}

/// Where a conv layer's PyTorch-order parameters go in the padded [block][tap][input]
/// layout, shared by the generic layers and the fixed-size ones of `es`.
#[derive(Clone, Debug)]
struct LoadMap {
    /// (lane in the weights as f32s, index in the layer's PyTorch-order slice), in
    /// destination order: loading new parameters (every ES episode) is then one
    /// sequential pass instead of the transposition's index arithmetic.
    weight_sources: Vec<(u32, u32)>,
    /// The same for the bias.
    bias_sources: Vec<(u32, u32)>,
    /// Values the layer reads from a flat vector.
    flat_len: usize,
}

impl LoadMap {
    fn conv(in_channels: usize, out_channels: usize, gated: bool) -> Self {
        let part_blocks = blocks_for(out_channels);
        let blocks = part_blocks * if gated { 2 } else { 1 };
        let (cin, cout) = (in_channels, out_channels);
        let weight_len = cout * cin * KERNEL_SIZE;
        let mut weight_sources = Vec::with_capacity(blocks * weight_len);
        let mut bias_sources = Vec::with_capacity(blocks * cout);
        let mut cursor = 0;
        for part in 0..if gated { 2 } else { 1 } {
            for o in 0..cout {
                let (block, lane) = (part * part_blocks + o / LANES, o % LANES);
                for tap in 0..KERNEL_SIZE {
                    for i in 0..cin {
                        let destination = ((block * KERNEL_SIZE + tap) * cin + i) * LANES + lane;
                        let source = cursor + (o * cin + i) * KERNEL_SIZE + tap;
                        weight_sources.push((destination as u32, source as u32));
                    }
                }
                let bias_source = cursor + weight_len + o;
                bias_sources.push(((block * LANES + lane) as u32, bias_source as u32));
            }
            cursor += weight_len + cout;
        }
        weight_sources.sort_unstable();
        bias_sources.sort_unstable();
        Self {
            weight_sources,
            bias_sources,
            flat_len: cursor,
        }
    }

    /// Reads `filter.weight [out, in, 2]`, `filter.bias`, then the gate pair,
    /// from the front of `flat` into the padded layout; returns how many values
    /// it consumed. Padding lanes are never written and stay zero.
    fn load(&self, flat: &[f32], weights: &mut [f32], bias: &mut [f32]) -> usize {
        let flat = &flat[..self.flat_len];
        for &(destination, source) in &self.weight_sources {
            weights[destination as usize] = flat[source as usize];
        }
        for &(destination, source) in &self.bias_sources {
            bias[destination as usize] = flat[source as usize];
        }
        self.flat_len
    }
}

impl ConvLayer {
    fn new(in_channels: usize, out_channels: usize, gated: bool) -> Self {
        let part_blocks = blocks_for(out_channels);
        let blocks = part_blocks * if gated { 2 } else { 1 };
        Self {
            in_channels,
            gated,
            part_blocks,
            weights: vec![[0.0; LANES]; blocks * KERNEL_SIZE * in_channels],
            bias: vec![[0.0; LANES]; blocks],
            map: LoadMap::conv(in_channels, out_channels, gated),
        }
    }

    /// See [`LoadMap::load`].
    fn load(&mut self, flat: &[f32]) -> usize {
        self.map.load(
            flat,
            self.weights.as_flattened_mut(),
            self.bias.as_flattened_mut(),
        )
    }

    /// Tap 0 (older) and tap 1 (newer) weight rows of output block `block`.
    #[inline(always)]
    fn rows(&self, block: usize) -> (&[Block], &[Block]) {
        let cin = self.in_channels;
        self.weights[block * KERNEL_SIZE * cin..(block + 1) * KERNEL_SIZE * cin].split_at(cin)
    }

    /// y = tanh(filter) * sigmoid(gate) when gated, else tanh(filter).
    ///
    /// Each output's sum is (bias + tap-0 terms in input order) + (tap-1 terms
    /// in input order): two (four, gated) independent chains, so the adds'
    /// latency overlaps instead of serialising every term of a layer.
    fn column(&self, older: &[f32], newer: &[f32], out: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the running CPU supports AVX2, checked just above.
            unsafe { self.column_avx2(older, newer, out) };
            return;
        }
        self.column_body(older, newer, out);
    }

    /// The same code compiled for 8-wide registers. Only AVX2 is enabled,
    /// not FMA, and Rust never fuses a multiply and an add by itself, so
    /// every operation rounds exactly as in the baseline build: actions are
    /// bit-identical whichever path a machine takes.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn column_avx2(&self, older: &[f32], newer: &[f32], out: &mut [f32]) {
        self.column_body(older, newer, out);
    }

    /// Whether `column_pair_body` may evaluate `self` and `other` side by side.
    fn same_shape(&self, other: &ConvLayer) -> bool {
        self.in_channels == other.in_channels
            && self.part_blocks == other.part_blocks
            && self.gated == other.gated
            && self.map.flat_len == other.map.flat_len
    }

    /// `column_body` of two layers of the same shape (two networks' weights) in one
    /// pass, their chains interleaved term by term: each output still sums and
    /// activates in exactly `column_body`'s order, so both results are bit-identical
    /// to two separate calls, but the two latency-bound chains overlap instead of
    /// running one after the other.
    #[inline(always)]
    fn column_pair_body(
        layers: [&ConvLayer; 2],
        older: [&[f32]; 2],
        newer: [&[f32]; 2],
        out: [&mut [f32]; 2],
    ) {
        // The input widths of the shipped architecture as constants: fully unrolled
        // inner loops without index checks or counters (the arithmetic is the same).
        match layers[0].in_channels {
            8 => Self::column_pair_sized::<8>(layers, older, newer, out),
            11 => Self::column_pair_sized::<11>(layers, older, newer, out),
            12 => Self::column_pair_sized::<12>(layers, older, newer, out),
            _ => Self::column_pair_sized::<0>(layers, older, newer, out),
        }
    }

    /// `column_pair_body` for `CIN` inputs (0: as many as the layer has).
    #[inline(always)]
    fn column_pair_sized<const CIN: usize>(
        layers: [&ConvLayer; 2],
        older: [&[f32]; 2],
        newer: [&[f32]; 2],
        out: [&mut [f32]; 2],
    ) {
        let [a, b] = layers;
        debug_assert!(a.same_shape(b));
        let [out_a, out_b] = out;
        let cin = if CIN == 0 { a.in_channels } else { CIN };
        let (older_a, older_b) = (&older[0][..cin], &older[1][..cin]);
        let (newer_a, newer_b) = (&newer[0][..cin], &newer[1][..cin]);
        let mut activated: [Block; 2] = [[0.0; LANES]; 2];
        for (block, (out_a, out_b)) in out_a
            .chunks_mut(LANES)
            .zip(out_b.chunks_mut(LANES))
            .enumerate()
        {
            let (fa_older, fa_newer) = a.rows(block);
            let (fb_older, fb_newer) = b.rows(block);
            let (fa_older, fa_newer) = (&fa_older[..cin], &fa_newer[..cin]);
            let (fb_older, fb_newer) = (&fb_older[..cin], &fb_newer[..cin]);
            let mut f = [a.bias[block], b.bias[block]];
            let mut f_tap1 = [[0.0; LANES]; 2];
            if a.gated {
                let gate_block = a.part_blocks + block;
                let (ga_older, ga_newer) = a.rows(gate_block);
                let (gb_older, gb_newer) = b.rows(gate_block);
                let (ga_older, ga_newer) = (&ga_older[..cin], &ga_newer[..cin]);
                let (gb_older, gb_newer) = (&gb_older[..cin], &gb_newer[..cin]);
                let mut g = [a.bias[gate_block], b.bias[gate_block]];
                let mut g_tap1 = [[0.0; LANES]; 2];
                for i in 0..cin {
                    multiply_add(&mut f[0], &fa_older[i], older_a[i]);
                    multiply_add(&mut f[1], &fb_older[i], older_b[i]);
                    multiply_add(&mut f_tap1[0], &fa_newer[i], newer_a[i]);
                    multiply_add(&mut f_tap1[1], &fb_newer[i], newer_b[i]);
                    multiply_add(&mut g[0], &ga_older[i], older_a[i]);
                    multiply_add(&mut g[1], &gb_older[i], older_b[i]);
                    multiply_add(&mut g_tap1[0], &ga_newer[i], newer_a[i]);
                    multiply_add(&mut g_tap1[1], &gb_newer[i], newer_b[i]);
                }
                for n in 0..2 {
                    let (f, g) = (add(f[n], f_tap1[n]), add(g[n], g_tap1[n]));
                    for lane in 0..LANES {
                        activated[n][lane] = tanh_times_sigmoid(f[lane], g[lane]);
                    }
                }
            } else {
                for i in 0..cin {
                    multiply_add(&mut f[0], &fa_older[i], older_a[i]);
                    multiply_add(&mut f[1], &fb_older[i], older_b[i]);
                    multiply_add(&mut f_tap1[0], &fa_newer[i], newer_a[i]);
                    multiply_add(&mut f_tap1[1], &fb_newer[i], newer_b[i]);
                }
                for n in 0..2 {
                    let f = add(f[n], f_tap1[n]);
                    for lane in 0..LANES {
                        activated[n][lane] = tanh(f[lane]);
                    }
                }
            }
            store_prefix(out_a, &activated[0]);
            store_prefix(out_b, &activated[1]);
        }
    }

    #[inline(always)]
    fn column_body(&self, older: &[f32], newer: &[f32], out: &mut [f32]) {
        let mut activated: Block = [0.0; LANES];
        for (block, out) in out.chunks_mut(LANES).enumerate() {
            let (f_older, f_newer) = self.rows(block);
            let mut f = self.bias[block];
            let mut f_tap1 = [0.0; LANES];
            if self.gated {
                let gate_block = self.part_blocks + block;
                let (g_older, g_newer) = self.rows(gate_block);
                let mut g = self.bias[gate_block];
                let mut g_tap1 = [0.0; LANES];
                let rows = f_older.iter().zip(f_newer).zip(g_older.iter().zip(g_newer));
                for (((fo, fn_), (go, gn)), (&xo, &xn)) in rows.zip(older.iter().zip(newer)) {
                    multiply_add(&mut f, fo, xo);
                    multiply_add(&mut f_tap1, fn_, xn);
                    multiply_add(&mut g, go, xo);
                    multiply_add(&mut g_tap1, gn, xn);
                }
                let (f, g) = (add(f, f_tap1), add(g, g_tap1));
                for lane in 0..LANES {
                    activated[lane] = tanh_times_sigmoid(f[lane], g[lane]);
                }
            } else {
                let rows = f_older.iter().zip(f_newer);
                for ((fo, fn_), (&xo, &xn)) in rows.zip(older.iter().zip(newer)) {
                    multiply_add(&mut f, fo, xo);
                    multiply_add(&mut f_tap1, fn_, xn);
                }
                let f = add(f, f_tap1);
                for lane in 0..LANES {
                    activated[lane] = tanh(f[lane]);
                }
            }
            store_prefix(out, &activated);
        }
    }
}

/// nn.Linear followed by tanh.
#[derive(Clone, Debug)]
struct DenseLayer {
    in_features: usize,
    out_features: usize,
    /// [input][output].
    weights: Vec<f32>,
    bias: Vec<f32>,
}

impl DenseLayer {
    fn new(in_features: usize, out_features: usize) -> Self {
        Self {
            in_features,
            out_features,
            weights: vec![0.0; in_features * out_features],
            bias: vec![0.0; out_features],
        }
    }

    /// Reads `weight [out, in]` then `bias` from the front of `flat`.
    fn load(&mut self, flat: &[f32]) -> usize {
        let (inputs, outputs) = (self.in_features, self.out_features);
        for o in 0..outputs {
            for i in 0..inputs {
                self.weights[i * outputs + o] = flat[o * inputs + i];
            }
        }
        let weight_len = inputs * outputs;
        self.bias
            .copy_from_slice(&flat[weight_len..weight_len + outputs]);
        weight_len + outputs
    }

    fn forward(&self, input: &[f32], out: &mut [f32]) {
        out.copy_from_slice(&self.bias);
        for (row, &x) in self.weights.chunks_exact(out.len()).zip(input) {
            for (y, &w) in out.iter_mut().zip(row) {
                *y += w * x;
            }
        }
        for y in out.iter_mut() {
            *y = tanh(*y);
        }
    }
}

#[derive(Clone, Debug)]
pub(crate) struct CnnNet {
    layers: [ConvLayer; 3],
    head: Option<DenseLayer>,
    evaluation: Evaluation,
    /// Incremental evaluation: layer i's input keeps its last dilation_i + 1
    /// columns, exactly what the newest output column needs.
    recent_inputs: ColumnHistory,
    recent_layer1: ColumnHistory,
    recent_layer2: ColumnHistory,
    /// Full-window evaluation: the whole window and every column of layers 1, 2.
    window: ColumnHistory,
    layer1: ColumnHistory,
    layer2: ColumnHistory,
    /// Layer 3's single output column.
    features: Vec<f32>,
}

impl CnnNet {
    #[inline]
    fn step(&mut self, x: &[f32; OBS_LEN], first: bool) -> [f32; JOINT_COUNT] {
        match self.evaluation {
            Evaluation::Incremental => self.step_incremental(x, first),
            Evaluation::FullWindow => self.step_full(x, first),
        }
        self.actions()
    }

    /// The actions from layer 3's column (through the head, if any).
    #[inline]
    fn actions(&self) -> [f32; JOINT_COUNT] {
        let mut actions = [0.0; JOINT_COUNT];
        match &self.head {
            Some(head) => head.forward(&self.features, &mut actions),
            None => actions.copy_from_slice(&self.features),
        }
        actions
    }

    /// Whether `step_pair` may evaluate `self` and `other` together: both incremental,
    /// with layers of the same shapes (the weights may differ).
    fn pairable(&self, other: &CnnNet) -> bool {
        self.evaluation == Evaluation::Incremental
            && other.evaluation == Evaluation::Incremental
            && self.features.len() == other.features.len()
            && self
                .layers
                .iter()
                .zip(&other.layers)
                .all(|(a, b)| a.same_shape(b))
    }

    /// `a.step(x[0], first[0])` and `b.step(x[1], first[1])` with the two networks'
    /// columns computed side by side (see `ConvLayer::column_pair_body`); bit-identical
    /// to the two separate steps.
    fn step_pair(
        a: &mut CnnNet,
        b: &mut CnnNet,
        x: [&[f32; OBS_LEN]; 2],
        first: [bool; 2],
    ) -> [[f32; JOINT_COUNT]; 2] {
        debug_assert!(a.pairable(b));
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the running CPU supports AVX2, checked just above.
            unsafe { Self::step_pair_avx2(a, b, x, first) };
            return [a.actions(), b.actions()];
        }
        Self::step_pair_body(a, b, x, first);
        [a.actions(), b.actions()]
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn step_pair_avx2(a: &mut CnnNet, b: &mut CnnNet, x: [&[f32; OBS_LEN]; 2], first: [bool; 2]) {
        Self::step_pair_body(a, b, x, first);
    }

    #[inline(always)]
    fn step_pair_body(a: &mut CnnNet, b: &mut CnnNet, x: [&[f32; OBS_LEN]; 2], first: [bool; 2]) {
        a.recent_inputs.advance().copy_from_slice(x[0]);
        b.recent_inputs.advance().copy_from_slice(x[1]);
        fill_where_started([&mut a.recent_inputs, &mut b.recent_inputs], first);
        ConvLayer::column_pair_body(
            [&a.layers[0], &b.layers[0]],
            [
                a.recent_inputs.newest_minus(DILATIONS[0]),
                b.recent_inputs.newest_minus(DILATIONS[0]),
            ],
            [
                a.recent_inputs.newest_minus(0),
                b.recent_inputs.newest_minus(0),
            ],
            [a.recent_layer1.advance(), b.recent_layer1.advance()],
        );
        fill_where_started([&mut a.recent_layer1, &mut b.recent_layer1], first);
        ConvLayer::column_pair_body(
            [&a.layers[1], &b.layers[1]],
            [
                a.recent_layer1.newest_minus(DILATIONS[1]),
                b.recent_layer1.newest_minus(DILATIONS[1]),
            ],
            [
                a.recent_layer1.newest_minus(0),
                b.recent_layer1.newest_minus(0),
            ],
            [a.recent_layer2.advance(), b.recent_layer2.advance()],
        );
        fill_where_started([&mut a.recent_layer2, &mut b.recent_layer2], first);
        ConvLayer::column_pair_body(
            [&a.layers[2], &b.layers[2]],
            [
                a.recent_layer2.newest_minus(DILATIONS[2]),
                b.recent_layer2.newest_minus(DILATIONS[2]),
            ],
            [
                a.recent_layer2.newest_minus(0),
                b.recent_layer2.newest_minus(0),
            ],
            [&mut a.features, &mut b.features],
        );
    }

    /// Detects AVX2 once per step rather than once per layer, and compiles the three
    /// columns into one function so that the layers' independent chains (tap 0 of a layer
    /// needs only older columns) overlap in the out-of-order window.
    fn step_incremental(&mut self, x: &[f32; OBS_LEN], first: bool) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the running CPU supports AVX2, checked just above.
            unsafe { self.step_incremental_avx2(x, first) };
            return;
        }
        self.step_incremental_body(x, first);
    }

    /// See `ConvLayer::column_avx2`: the same operations, so the same bits.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn step_incremental_avx2(&mut self, x: &[f32; OBS_LEN], first: bool) {
        self.step_incremental_body(x, first);
    }

    #[inline(always)]
    fn step_incremental_body(&mut self, x: &[f32; OBS_LEN], first: bool) {
        self.recent_inputs.advance().copy_from_slice(x);
        if first {
            self.recent_inputs.fill_with_newest();
        }
        self.layers[0].column_body(
            self.recent_inputs.newest_minus(DILATIONS[0]),
            self.recent_inputs.newest_minus(0),
            self.recent_layer1.advance(),
        );
        if first {
            self.recent_layer1.fill_with_newest();
        }
        self.layers[1].column_body(
            self.recent_layer1.newest_minus(DILATIONS[1]),
            self.recent_layer1.newest_minus(0),
            self.recent_layer2.advance(),
        );
        if first {
            self.recent_layer2.fill_with_newest();
        }
        self.layers[2].column_body(
            self.recent_layer2.newest_minus(DILATIONS[2]),
            self.recent_layer2.newest_minus(0),
            &mut self.features,
        );
    }

    fn step_full(&mut self, x: &[f32; OBS_LEN], first: bool) {
        self.window.advance().copy_from_slice(x);
        if first {
            self.window.fill_with_newest();
        }
        self.full_layers_1_and_2();
        self.layers[2].column(
            self.layer2.at(0),
            self.layer2.at(DILATIONS[2]),
            &mut self.features,
        );
    }

    /// Every column of layers 1 and 2 over `window`.
    fn full_layers_1_and_2(&mut self) {
        for t in 0..HISTORY_LEN - DILATIONS[0] {
            self.layers[0].column(
                self.window.at(t),
                self.window.at(t + DILATIONS[0]),
                self.layer1.at_mut(t),
            );
        }
        for t in 0..HISTORY_LEN - DILATIONS[0] - DILATIONS[1] {
            self.layers[1].column(
                self.layer1.at(t),
                self.layer1.at(t + DILATIONS[1]),
                self.layer2.at_mut(t),
            );
        }
    }

    /// Recomputes every cache from a window of normalized observations, as if
    /// the current weights had produced them; both evaluations then continue
    /// bit-identically.
    fn rebuild(&mut self, window: &[[f32; OBS_LEN]; HISTORY_LEN]) {
        for (t, observation) in window.iter().enumerate() {
            self.window.at_mut(t).copy_from_slice(observation);
        }
        self.full_layers_1_and_2();
        copy_newest(&self.window, &mut self.recent_inputs);
        copy_newest(&self.layer1, &mut self.recent_layer1);
        copy_newest(&self.layer2, &mut self.recent_layer2);
    }
}

/// At an episode's start the history is the first column repeated (per network of a pair).
#[inline(always)]
fn fill_where_started(histories: [&mut ColumnHistory; 2], first: [bool; 2]) {
    for (history, started) in histories.into_iter().zip(first) {
        if started {
            history.fill_with_newest();
        }
    }
}

/// Copies the newest columns of `source` into all of `target` (same width).
fn copy_newest(source: &ColumnHistory, target: &mut ColumnHistory) {
    for lag in 0..target.columns {
        let slot = target.slot_before_newest(lag);
        let width = target.width;
        target.data[slot * width..(slot + 1) * width].copy_from_slice(source.newest_minus(lag));
    }
}

#[derive(Clone, Debug)]
pub(crate) struct MlpNet {
    layers: Vec<DenseLayer>,
    window: ColumnHistory,
    activations: Vec<Vec<f32>>,
}

impl MlpNet {
    fn step(&mut self, x: &[f32; OBS_LEN], first: bool) -> [f32; JOINT_COUNT] {
        self.window.advance().copy_from_slice(x);
        if first {
            self.window.fill_with_newest();
        }
        // Oldest observation first, features within each: PyTorch's flatten of [T, 11].
        let mut input: &[f32] = self.window.ordered();
        for (layer, out) in self.layers.iter().zip(self.activations.iter_mut()) {
            layer.forward(input, out);
            input = out;
        }
        let mut actions = [0.0; JOINT_COUNT];
        actions.copy_from_slice(input);
        actions
    }
}

/// A network ready to act: weights in hot-path layout plus every buffer a step needs.
#[derive(Clone, Debug)]
pub(crate) enum Network {
    Cnn(Box<CnnNet>),
    /// `CnnSpec::ES` evaluated incrementally, in fixed-size code.
    Es(Box<es::EsNet>),
    Mlp(MlpNet),
}

impl Network {
    /// Zero weights; `load` fills them.
    pub(crate) fn new(architecture: &Architecture, evaluation: Evaluation) -> Self {
        if *architecture == Architecture::Cnn(CnnSpec::ES) && evaluation == Evaluation::Incremental
        {
            return Network::Es(Box::new(es::EsNet::new()));
        }
        Self::generic(architecture, evaluation)
    }

    /// The code every architecture can take (the reference the ES path is tested against).
    pub(crate) fn generic(architecture: &Architecture, evaluation: Evaluation) -> Self {
        match architecture {
            Architecture::Cnn(spec) => {
                let channels = spec.channels();
                let in_channels = spec.in_channels();
                let gated = spec.gated();
                let layer1_columns = HISTORY_LEN - DILATIONS[0];
                Network::Cnn(Box::new(CnnNet {
                    layers: std::array::from_fn(|l| {
                        ConvLayer::new(in_channels[l], channels[l], gated[l])
                    }),
                    head: spec
                        .has_head()
                        .then(|| DenseLayer::new(channels[2], JOINT_COUNT)),
                    evaluation,
                    recent_inputs: ColumnHistory::new(OBS_LEN, DILATIONS[0] + 1),
                    recent_layer1: ColumnHistory::new(channels[0], DILATIONS[1] + 1),
                    recent_layer2: ColumnHistory::new(channels[1], DILATIONS[2] + 1),
                    window: ColumnHistory::new(OBS_LEN, HISTORY_LEN),
                    layer1: ColumnHistory::new(channels[0], layer1_columns),
                    layer2: ColumnHistory::new(channels[1], layer1_columns - DILATIONS[1]),
                    features: vec![0.0; channels[2]],
                }))
            }
            Architecture::Mlp(spec) => {
                let sizes = spec.layer_sizes();
                Network::Mlp(MlpNet {
                    layers: sizes
                        .iter()
                        .map(|&(inputs, outputs)| DenseLayer::new(inputs, outputs))
                        .collect(),
                    window: ColumnHistory::new(OBS_LEN, HISTORY_LEN),
                    activations: sizes
                        .iter()
                        .map(|&(_, outputs)| vec![0.0; outputs])
                        .collect(),
                })
            }
        }
    }

    /// Copies a flat vector in the architecture's layout (its length already checked).
    pub(crate) fn load(&mut self, flat: &[f32]) {
        let mut cursor = 0;
        match self {
            Network::Cnn(net) => {
                for layer in &mut net.layers {
                    cursor += layer.load(&flat[cursor..]);
                }
                if let Some(head) = &mut net.head {
                    cursor += head.load(&flat[cursor..]);
                }
            }
            Network::Es(net) => {
                net.load(flat);
                cursor = flat.len();
            }
            Network::Mlp(net) => {
                for layer in &mut net.layers {
                    cursor += layer.load(&flat[cursor..]);
                }
            }
        }
        debug_assert_eq!(cursor, flat.len());
    }

    /// One control step on a normalized observation; `first` starts an episode.
    #[inline]
    pub(crate) fn step(&mut self, x: &[f32; OBS_LEN], first: bool) -> [f32; JOINT_COUNT] {
        match self {
            Network::Cnn(net) => net.step(x, first),
            Network::Es(net) => net.step(x, first),
            Network::Mlp(net) => net.step(x, first),
        }
    }

    /// Whether [`Network::step_pair`] may evaluate `self` and `other` together (two
    /// incremental CNNs of the same shape).
    pub(crate) fn pairable(&self, other: &Network) -> bool {
        match (self, other) {
            (Network::Cnn(a), Network::Cnn(b)) => a.pairable(b),
            (Network::Es(_), Network::Es(_)) => true,
            _ => false,
        }
    }

    /// `a.step(x[0], first[0])` and `b.step(x[1], first[1])`, bit for bit, for networks
    /// the caller found [`Network::pairable`]: evaluated side by side, which costs less
    /// than two steps because a step is bound by its dependency chains.
    #[inline]
    pub(crate) fn step_pair(
        a: &mut Network,
        b: &mut Network,
        x: [&[f32; OBS_LEN]; 2],
        first: [bool; 2],
    ) -> [[f32; JOINT_COUNT]; 2] {
        debug_assert!(a.pairable(b));
        match (a, b) {
            (Network::Cnn(a), Network::Cnn(b)) => CnnNet::step_pair(a, b, x, first),
            (Network::Es(a), Network::Es(b)) => es::EsNet::step_pair(a, b, x, first),
            (a, b) => [a.step(x[0], first[0]), b.step(x[1], first[1])],
        }
    }

    /// Re-derives the network's state from the normalized window (after new
    /// weights or a new normalizer in mid-episode).
    pub(crate) fn rebuild(&mut self, window: &[[f32; OBS_LEN]; HISTORY_LEN]) {
        match self {
            Network::Cnn(net) => net.rebuild(window),
            Network::Es(net) => net.rebuild(window),
            Network::Mlp(net) => {
                for (t, observation) in window.iter().enumerate() {
                    net.window.at_mut(t).copy_from_slice(observation);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ungated_column_is_tanh_of_the_cross_correlation() {
        // Two inputs, one output: weight [out=1, in=2, k=2] = [[0.5, -0.25], [1.0, 2.0]], bias 0.1.
        let mut layer = ConvLayer::new(2, 1, false);
        assert_eq!(layer.load(&[0.5, -0.25, 1.0, 2.0, 0.1]), 5);
        let mut out = [0.0];
        // Tap 0 sees the older column, tap 1 the newer:
        // 0.1 + 0.5*2 + 1.0*(-1) + (-0.25)*4 + 2.0*0.5 = 0.1
        layer.column(&[2.0, -1.0], &[4.0, 0.5], &mut out);
        assert!((out[0] - 0.1f32.tanh()).abs() < 1e-6, "{}", out[0]);
    }

    #[test]
    fn gated_column_multiplies_tanh_by_sigmoid() {
        // One input, two outputs; filter weights [[1, 0], [0, 1]] bias [0, 0.5],
        // gate weights [[0, 1], [-1, 0]] bias [0.25, 0].
        let mut layer = ConvLayer::new(1, 2, true);
        let flat = [1.0, 0.0, 0.0, 1.0, 0.0, 0.5, 0.0, 1.0, -1.0, 0.0, 0.25, 0.0];
        assert_eq!(layer.load(&flat), 12);
        let mut out = [0.0; 2];
        layer.column(&[0.3], &[-0.7], &mut out);
        // filter: [0.3, 0.5 - 0.7] ; gate: [0.25 - 0.7, -0.3]
        let expected_0 = 0.3f32.tanh() * (1.0 / (1.0 + (0.45f32).exp()));
        let expected_1 = (-0.2f32).tanh() * (1.0 / (1.0 + (0.3f32).exp()));
        assert!(
            (out[0] - expected_0).abs() < 1e-7,
            "{} vs {expected_0}",
            out[0]
        );
        assert!(
            (out[1] - expected_1).abs() < 1e-7,
            "{} vs {expected_1}",
            out[1]
        );
    }

    #[test]
    fn dense_layer_is_tanh_of_affine_map() {
        // weight [out=2, in=3] = [[1, 2, 3], [-1, 0, 0.5]], bias [0.5, -0.5]
        let mut layer = DenseLayer::new(3, 2);
        assert_eq!(layer.load(&[1.0, 2.0, 3.0, -1.0, 0.0, 0.5, 0.5, -0.5]), 8);
        let mut out = [0.0; 2];
        layer.forward(&[0.1, -0.2, 0.3], &mut out);
        // 0.5 + 0.1 - 0.4 + 0.9 = 1.1 ; -0.5 - 0.1 + 0.15 = -0.45
        assert!((out[0] - 1.1f32.tanh()).abs() < 1e-7);
        assert!((out[1] - (-0.45f32).tanh()).abs() < 1e-7);
    }

    /// Dense sweep plus the clamp edges, against the f64 functions.
    fn activation_arguments() -> impl Iterator<Item = f32> {
        (-200_000..=200_000)
            .map(|i| i as f32 * 1e-4)
            .chain([
                1e-30, -1e-30, 0.0, -0.0, 39.99, 40.0, 40.01, 85.0, -85.0, 1e30, -1e30,
            ])
            .chain([f32::MAX, f32::MIN, f32::INFINITY, f32::NEG_INFINITY])
    }

    #[test]
    fn fast_exp_is_within_two_ulp_where_the_activations_use_it() {
        for i in -80_000..=80_000 {
            let x = i as f32 * 1e-3;
            let exact = (x as f64).exp();
            let relative = ((exp_reduced(x) as f64 - exact) / exact).abs();
            assert!(relative < 2.0 * f32::EPSILON as f64, "exp({x}): {relative}");
        }
    }

    #[test]
    fn exp_of_twice_is_exp_of_the_doubled_argument_bit_for_bit() {
        let arguments = (-2_000_000..=2_000_000)
            .map(|i| i as f32 * 5e-6)
            .chain([
                1e-30,
                -1e-30,
                1e-40,
                -1e-40,
                f32::MIN_POSITIVE,
                0.0,
                -0.0,
                9.999_999,
            ])
            .chain([10.0, -10.0, f32::NAN]);
        for c in arguments {
            assert_eq!(
                exp_of_twice(c).to_bits(),
                exp_reduced(2.0 * c).to_bits(),
                "exp(2 * {c:e})"
            );
        }
    }

    #[test]
    fn fast_tanh_and_gate_match_f64_and_keep_nan() {
        let mut worst = 0.0f64;
        for x in activation_arguments() {
            let error = (tanh(x) as f64 - (x as f64).tanh()).abs();
            worst = worst.max(error);
            for g in [-50.0f32, -3.0, -0.1, 0.0, 0.7, 5.0, 50.0] {
                let exact = (x as f64).tanh() / (1.0 + (-(g as f64)).exp());
                let error = (tanh_times_sigmoid(x, g) as f64 - exact).abs();
                worst = worst.max(error);
                let swapped = (g as f64).tanh() / (1.0 + (-(x as f64)).exp());
                worst = worst.max((tanh_times_sigmoid(g, x) as f64 - swapped).abs());
            }
        }
        assert!(worst < 3e-7, "worst absolute error {worst}");
        assert!(tanh(f32::NAN).is_nan());
        assert!(tanh_times_sigmoid(f32::NAN, 0.5).is_nan());
        assert!(tanh_times_sigmoid(0.5, f32::NAN).is_nan());
        assert_eq!(tanh(0.0), 0.0);
    }

    #[test]
    fn padded_layers_match_a_direct_evaluation() {
        // 12 outputs over 5 inputs: one whole and one partial block per part.
        let (cin, cout) = (5, 12);
        let flat: Vec<f32> = (0..2 * (cout * cin * KERNEL_SIZE + cout))
            .map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.013)
            .collect();
        let mut layer = ConvLayer::new(cin, cout, true);
        assert_eq!(layer.load(&flat), flat.len());
        let older: Vec<f32> = (0..cin).map(|i| 0.3 * i as f32 - 0.5).collect();
        let newer: Vec<f32> = (0..cin).map(|i| 0.8 - 0.25 * i as f32).collect();
        let mut out = vec![0.0; cout];
        layer.column(&older, &newer, &mut out);
        let part = cout * cin * KERNEL_SIZE + cout;
        let affine = |offset: usize, o: usize| {
            let mut sum = flat[offset + cout * cin * KERNEL_SIZE + o] as f64;
            for i in 0..cin {
                let w = |tap: usize| flat[offset + (o * cin + i) * KERNEL_SIZE + tap] as f64;
                sum += w(0) * older[i] as f64 + w(1) * newer[i] as f64;
            }
            sum
        };
        for (o, &y) in out.iter().enumerate() {
            let expected = affine(0, o).tanh() / (1.0 + (-affine(part, o)).exp());
            assert!(
                (y as f64 - expected).abs() < 1e-6,
                "output {o}: {y} vs {expected}"
            );
        }
    }

    #[test]
    fn loading_places_every_value_by_the_transposition_and_keeps_padding_zero() {
        for (cin, cout, gated) in [(11, 8, true), (8, 12, true), (12, 8, false), (3, 5, false)] {
            let parts = if gated { 2 } else { 1 };
            let len = parts * (cout * cin * KERNEL_SIZE + cout);
            let first: Vec<f32> = (0..len).map(|i| i as f32 + 1.0).collect();
            let second: Vec<f32> = (0..len).map(|i| -0.5 * i as f32 - 3.0).collect();
            let mut layer = ConvLayer::new(cin, cout, gated);
            assert_eq!(layer.load(&first), len);
            // Reloading overwrites everything the first vector wrote.
            assert_eq!(layer.load(&second), len);
            let part_blocks = blocks_for(cout);
            for part in 0..parts {
                let offset = part * (cout * cin * KERNEL_SIZE + cout);
                for block in 0..part_blocks {
                    for lane in 0..LANES {
                        let o = block * LANES + lane;
                        let b = part * part_blocks + block;
                        for tap in 0..KERNEL_SIZE {
                            for i in 0..cin {
                                let expected = if o < cout {
                                    second[offset + (o * cin + i) * KERNEL_SIZE + tap]
                                } else {
                                    0.0
                                };
                                let found = layer.weights[(b * KERNEL_SIZE + tap) * cin + i][lane];
                                assert_eq!(found, expected, "{cin}x{cout} o {o} tap {tap} i {i}");
                            }
                        }
                        let expected = if o < cout {
                            second[offset + cout * cin * KERNEL_SIZE + o]
                        } else {
                            0.0
                        };
                        assert_eq!(layer.bias[b][lane], expected, "{cin}x{cout} bias {o}");
                    }
                }
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx2_path_is_bit_identical_to_the_baseline_one() {
        if !std::arch::is_x86_feature_detected!("avx2") {
            eprintln!("no AVX2 on this CPU: the baseline path is the only one");
            return;
        }
        for (cin, cout, gated) in [(11, 8, true), (8, 12, true), (12, 8, false), (7, 21, true)] {
            let len = (if gated { 2 } else { 1 }) * (cout * cin * KERNEL_SIZE + cout);
            let flat: Vec<f32> = (0..len)
                .map(|i| ((i * 7919 % 1009) as f32 - 504.0) * 0.004)
                .collect();
            let mut layer = ConvLayer::new(cin, cout, gated);
            layer.load(&flat);
            for trial in 0..200 {
                let input = |shift: usize| -> Vec<f32> {
                    (0..cin)
                        .map(|i| {
                            (((i + trial * 13 + shift) * 104_729 % 2003) as f32 - 1001.0) * 0.003
                        })
                        .collect()
                };
                let (older, newer) = (input(0), input(5));
                let (mut baseline, mut wide) = (vec![0.0; cout], vec![0.0; cout]);
                layer.column_body(&older, &newer, &mut baseline);
                // SAFETY: AVX2 is present (checked at the top).
                unsafe { layer.column_avx2(&older, &newer, &mut wide) };
                assert_eq!(
                    baseline.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                    wide.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                    "{cin}x{cout} trial {trial}"
                );
            }
        }
    }

    #[test]
    fn column_history_fills_and_shifts() {
        let mut history = ColumnHistory::new(2, 3);
        history.advance().copy_from_slice(&[1.0, 2.0]);
        history.fill_with_newest();
        assert_eq!(history.ordered(), [1.0, 2.0, 1.0, 2.0, 1.0, 2.0]);
        history.advance().copy_from_slice(&[3.0, 4.0]);
        assert_eq!(history.newest_minus(0), [3.0, 4.0]);
        assert_eq!(history.newest_minus(2), [1.0, 2.0]);
        assert_eq!(history.at(1), [1.0, 2.0]);
        // Around the ring more than once: still oldest first, newest last.
        for step in 0..7 {
            let value = 5.0 + 2.0 * step as f32;
            history.advance().copy_from_slice(&[value, value + 1.0]);
            assert_eq!(history.newest_minus(0), [value, value + 1.0]);
            assert_eq!(history.at(2), [value, value + 1.0]);
            if step >= 1 {
                assert_eq!(history.newest_minus(1), [value - 2.0, value - 1.0]);
                assert_eq!(history.at(1), [value - 2.0, value - 1.0]);
            }
        }
        history.at_mut(0).copy_from_slice(&[-1.0, -2.0]);
        assert_eq!(history.ordered(), [-1.0, -2.0, 15.0, 16.0, 17.0, 18.0]);
        assert_eq!(history.newest_minus(0), [17.0, 18.0]);
    }
}
