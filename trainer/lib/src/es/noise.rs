//! Perturbation directions, regenerated from (key, direction index) and never shipped.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Fills `out` with standard normal samples from `rng` (Box-Muller on 53-bit uniforms).
pub fn fill_standard_normal(rng: &mut ChaCha8Rng, out: &mut [f32]) {
    let mut pairs = out.chunks_exact_mut(2);
    for pair in &mut pairs {
        let (a, b) = box_muller(rng);
        pair[0] = a as f32;
        pair[1] = b as f32;
    }
    if let [last] = pairs.into_remainder() {
        *last = box_muller(rng).0 as f32;
    }
}

fn unit_open(rng: &mut ChaCha8Rng) -> f64 {
    // (0, 1]: never 0, so the logarithm below is finite.
    ((rng.next_u64() >> 11) + 1) as f64 * (1.0 / (1u64 << 53) as f64)
}

fn box_muller(rng: &mut ChaCha8Rng) -> (f64, f64) {
    let radius = (-2.0 * unit_open(rng).ln()).sqrt();
    let angle = std::f64::consts::TAU * unit_open(rng);
    (radius * angle.cos(), radius * angle.sin())
}

/// The stream of direction `index` under `key`: ChaCha8 seeded by the key, one stream per
/// direction, so any worker can regenerate any direction on its own.
pub fn direction_rng(key: u64, index: u32) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(key);
    rng.set_stream(u64::from(index));
    rng
}

/// The N perturbation vectors of one update, row-major (`directions x dim`), kept in a
/// reusable buffer.
#[derive(Clone, Debug, Default)]
pub struct Perturbations {
    key: Option<u64>,
    directions: usize,
    dim: usize,
    orthogonal: bool,
    /// Which rows hold their direction (all of them after [`Perturbations::regenerate`]).
    generated: Vec<bool>,
    values: Vec<f32>,
    scratch: Vec<f64>,
}

impl Perturbations {
    /// Regenerates the directions of `key`; does nothing if they are already the current ones.
    /// Orthogonal directions (Choromanski et al. 2018) are Gram-Schmidt on the same Gaussian
    /// vectors, each rescaled to the norm its Gaussian vector had (chi-distributed), which
    /// needs `directions <= dim` (checked by the experiment validation).
    pub fn regenerate(&mut self, key: u64, directions: usize, dim: usize, orthogonal: bool) {
        if self.key == Some(key)
            && self.directions == directions
            && self.dim == dim
            && self.orthogonal == orthogonal
            && self.generated.len() == directions
            && self.generated.iter().all(|&g| g)
        {
            return;
        }
        self.generated.clear();
        self.generated.resize(directions, true);
        assert!(
            !orthogonal || directions <= dim,
            "orthogonal directions need N <= dim"
        );
        self.key = Some(key);
        self.directions = directions;
        self.dim = dim;
        self.orthogonal = orthogonal;
        self.values.resize(directions * dim, 0.0);
        for (index, row) in self.values.chunks_exact_mut(dim.max(1)).enumerate() {
            fill_standard_normal(&mut direction_rng(key, index as u32), row);
        }
        if orthogonal {
            self.orthogonalize();
        }
    }

    /// Makes sure directions `rows` of `key` are there, generating the missing ones (a
    /// rank's share of an update, or the directions an ES step keeps); the others are left
    /// as they are and must not be read. Orthogonal directions depend on every earlier
    /// one, so they are all regenerated. Each row is the one [`Perturbations::regenerate`]
    /// makes.
    pub fn regenerate_rows(
        &mut self,
        key: u64,
        directions: usize,
        dim: usize,
        orthogonal: bool,
        rows: impl IntoIterator<Item = usize>,
    ) {
        if orthogonal {
            return self.regenerate(key, directions, dim, orthogonal);
        }
        if !(self.key == Some(key)
            && self.directions == directions
            && self.dim == dim
            && !self.orthogonal
            && self.generated.len() == directions)
        {
            self.key = Some(key);
            self.directions = directions;
            self.dim = dim;
            self.orthogonal = false;
            self.values.resize(directions * dim, 0.0);
            self.generated.clear();
            self.generated.resize(directions, false);
        }
        for index in rows {
            if index < directions && !self.generated[index] {
                let row = &mut self.values[index * dim..(index + 1) * dim];
                fill_standard_normal(&mut direction_rng(key, index as u32), row);
                self.generated[index] = true;
            }
        }
    }

    fn orthogonalize(&mut self) {
        let (n, dim) = (self.directions, self.dim);
        self.scratch.clear();
        self.scratch
            .extend(self.values.iter().map(|&v| f64::from(v)));
        let basis = &mut self.scratch;
        for i in 0..n {
            let norm_before = basis[i * dim..(i + 1) * dim]
                .iter()
                .map(|v| v * v)
                .sum::<f64>()
                .sqrt();
            // Modified Gram-Schmidt: subtract projections on the already orthonormal rows.
            for j in 0..i {
                let (done, rest) = basis.split_at_mut(i * dim);
                let row_j = &done[j * dim..(j + 1) * dim];
                let row_i = &mut rest[..dim];
                let dot: f64 = row_i.iter().zip(row_j).map(|(a, b)| a * b).sum();
                for (a, b) in row_i.iter_mut().zip(row_j) {
                    *a -= dot * b;
                }
            }
            let row_i = &mut basis[i * dim..(i + 1) * dim];
            let norm_after = row_i.iter().map(|v| v * v).sum::<f64>().sqrt();
            for v in row_i.iter_mut() {
                *v /= norm_after;
            }
            let out = &mut self.values[i * dim..(i + 1) * dim];
            for (o, v) in out.iter_mut().zip(row_i.iter()) {
                *o = (v * norm_before) as f32;
            }
        }
    }

    /// Perturbation vector `index` of the current key, `dim` values (debug builds check it was
    /// generated).
    pub fn direction(&self, index: usize) -> &[f32] {
        debug_assert!(
            self.generated.get(index) == Some(&true),
            "direction {index} was not generated"
        );
        &self.values[index * self.dim..(index + 1) * self.dim]
    }
}

/// `out = theta + sign * sigma * direction`, without allocating.
pub fn perturb(theta: &[f32], direction: &[f32], sigma: f64, sign: f32, out: &mut [f32]) {
    let scale = sign * sigma as f32;
    for ((o, &t), &d) in out.iter_mut().zip(theta).zip(direction) {
        *o = t + scale * d;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normal_samples_have_unit_moments() {
        let mut rng = direction_rng(7, 0);
        let mut xs = vec![0.0f32; 200_001];
        fill_standard_normal(&mut rng, &mut xs);
        let n = xs.len() as f64;
        let mean = xs.iter().map(|&x| f64::from(x)).sum::<f64>() / n;
        let var = xs
            .iter()
            .map(|&x| (f64::from(x) - mean).powi(2))
            .sum::<f64>()
            / n;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.01, "var {var}");
        assert!(xs.iter().all(|x| x.is_finite()));
    }

    #[test]
    fn directions_regenerate_bit_identically_and_differ_by_key_and_index() {
        let mut a = Perturbations::default();
        let mut b = Perturbations::default();
        a.regenerate(42, 4, 100, false);
        b.regenerate(42, 4, 100, false);
        assert_eq!(a.values, b.values);
        assert_ne!(a.direction(0), a.direction(1));
        b.regenerate(43, 4, 100, false);
        assert_ne!(a.values, b.values);
        // A single direction can be regenerated on its own, as a remote worker would.
        let mut row = vec![0.0; 100];
        fill_standard_normal(&mut direction_rng(42, 2), &mut row);
        assert_eq!(row, a.direction(2));
        // As a rank's share does.
        let mut share = Perturbations::default();
        share.regenerate_rows(42, 4, 100, false, 1..3);
        assert_eq!(share.direction(1), a.direction(1));
        assert_eq!(share.direction(2), a.direction(2));
        share.regenerate(42, 4, 100, false);
        assert_eq!(share.values, a.values);
    }

    #[test]
    fn orthogonal_directions_are_orthogonal_with_gaussian_norms() {
        let mut p = Perturbations::default();
        p.regenerate(5, 8, 50, true);
        let mut plain = Perturbations::default();
        plain.regenerate(5, 8, 50, false);
        for i in 0..8 {
            let norm = |v: &[f32]| v.iter().map(|&x| f64::from(x).powi(2)).sum::<f64>().sqrt();
            assert!((norm(p.direction(i)) - norm(plain.direction(i))).abs() < 1e-4);
            for j in 0..i {
                let dot: f64 = p
                    .direction(i)
                    .iter()
                    .zip(p.direction(j))
                    .map(|(&a, &b)| f64::from(a) * f64::from(b))
                    .sum();
                assert!(dot.abs() < 1e-3, "dot({i},{j}) = {dot}");
            }
        }
        let mut again = Perturbations::default();
        again.regenerate(5, 8, 50, true);
        assert_eq!(p.values, again.values);
    }

    #[test]
    fn perturb_adds_signed_scaled_direction() {
        let mut out = [0.0f32; 3];
        perturb(&[1.0, 2.0, 3.0], &[1.0, -1.0, 0.5], 0.5, -1.0, &mut out);
        assert_eq!(out, [0.5, 2.5, 2.75]);
    }
}
