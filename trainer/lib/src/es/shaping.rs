//! Fitness shaping: small pure functions over the returns of one update.

use serde::{Deserialize, Serialize};

/// How the kept returns are transformed before they weight the directions.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Shaping {
    /// Raw returns.
    None,
    /// Reward normalization: subtract the mean, divide by the standard deviation.
    Standardize,
    /// Centered ranks in [-0.5, 0.5] (OpenAI ES); ties share their average rank.
    CenteredRank,
}

/// In place: (r - mean) / std over all values; all zeros if the values are constant.
pub fn standardize(values: &mut [f64]) {
    let n = values.len() as f64;
    if values.is_empty() {
        return;
    }
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    let std = var.sqrt();
    for v in values.iter_mut() {
        *v = if std > 1e-12 { (*v - mean) / std } else { 0.0 };
    }
}

/// In place: each value becomes its rank mapped linearly onto [-0.5, 0.5].
pub fn centered_ranks(values: &mut [f64]) {
    let n = values.len();
    if n < 2 {
        values.fill(0.0);
        return;
    }
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| values[a].total_cmp(&values[b]).then(a.cmp(&b)));
    let mut shaped = vec![0.0; n];
    // Runs of equal values share the average of their ranks.
    let mut start = 0;
    while start < n {
        let mut end = start + 1;
        while end < n && values[order[end]] == values[order[start]] {
            end += 1;
        }
        let average_rank = (start + end - 1) as f64 / 2.0;
        for &index in &order[start..end] {
            shaped[index] = average_rank / (n - 1) as f64 - 0.5;
        }
        start = end;
    }
    values.copy_from_slice(&shaped);
}

/// Applies `shaping` in place.
pub fn shape(shaping: Shaping, values: &mut [f64]) {
    match shaping {
        Shaping::None => {}
        Shaping::Standardize => standardize(values),
        Shaping::CenteredRank => centered_ranks(values),
    }
}

/// Top-b direction filtering (ARS V2-t): the indices of the `keep` directions whose better
/// half of the antithetic pair scored highest, in increasing index order. Ties are broken
/// by index so the choice is deterministic.
pub fn top_directions(plus: &[f64], minus: &[f64], keep: usize, out: &mut Vec<usize>) {
    assert_eq!(plus.len(), minus.len());
    out.clear();
    out.extend(0..plus.len());
    let best = |i: usize| plus[i].max(minus[i]);
    out.sort_by(|&a, &b| best(b).total_cmp(&best(a)).then(a.cmp(&b)));
    out.truncate(keep.min(plus.len()));
    out.sort_unstable();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn standardize_gives_zero_mean_unit_std() {
        let mut v = [1.0, 2.0, 3.0, 10.0];
        standardize(&mut v);
        let mean: f64 = v.iter().sum::<f64>() / 4.0;
        let var: f64 = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 4.0;
        assert!(mean.abs() < 1e-12);
        assert!((var - 1.0).abs() < 1e-12);
        assert!(v[3] > v[2] && v[2] > v[1] && v[1] > v[0]);
    }

    #[test]
    fn standardize_of_constant_returns_is_zero() {
        let mut v = [4.0; 5];
        standardize(&mut v);
        assert_eq!(v, [0.0; 5]);
    }

    #[test]
    fn centered_ranks_span_minus_half_to_half_and_share_ties() {
        let mut v = [10.0, -3.0, 7.0, 7.0, 100.0];
        centered_ranks(&mut v);
        assert_eq!(v, [0.25, -0.5, -0.125, -0.125, 0.5]);
        let mut w = [3.0, 1.0, 2.0];
        centered_ranks(&mut w);
        assert_eq!(w, [0.5, -0.5, 0.0]);
    }

    #[test]
    fn top_directions_keeps_best_of_pair_and_breaks_ties_by_index() {
        let plus = [0.0, 5.0, 1.0, 3.0];
        let minus = [4.0, 0.0, 1.0, 3.0];
        let mut out = Vec::new();
        top_directions(&plus, &minus, 2, &mut out);
        assert_eq!(out, vec![0, 1]);
        top_directions(&plus, &minus, 3, &mut out);
        assert_eq!(out, vec![0, 1, 3]);
        top_directions(&[1.0, 1.0, 1.0], &[0.0; 3], 2, &mut out);
        assert_eq!(out, vec![0, 1]);
        top_directions(&plus, &minus, 10, &mut out);
        assert_eq!(out, vec![0, 1, 2, 3]);
    }
}
