//! Evaluation numbers (DESIGN 2.8): rank correlation, reward discrimination ρ, precision/recall.

/// Average ranks (1-based), ties sharing their mean rank.
fn ranks(x: &[f64]) -> Vec<f64> {
    let mut idx: Vec<usize> = (0..x.len()).collect();
    idx.sort_by(|&a, &b| x[a].total_cmp(&x[b]));
    let mut r = vec![0.0; x.len()];
    let mut i = 0;
    while i < idx.len() {
        let mut j = i;
        while j + 1 < idx.len() && x[idx[j + 1]] == x[idx[i]] {
            j += 1;
        }
        let rank = (i + j) as f64 / 2.0 + 1.0;
        for k in i..=j {
            r[idx[k]] = rank;
        }
        i = j + 1;
    }
    r
}

/// The upper median of `v` (the middle element after sorting; `v` must not be empty).
pub fn median(mut v: Vec<f32>) -> f32 {
    v.sort_by(f32::total_cmp);
    v[v.len() / 2]
}

/// Spearman rank correlation; 0 when either side is constant.
pub fn spearman(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let (ra, rb) = (ranks(a), ranks(b));
    let n = a.len() as f64;
    let (ma, mb) = (ra.iter().sum::<f64>() / n, rb.iter().sum::<f64>() / n);
    let (mut cov, mut va, mut vb) = (0.0, 0.0, 0.0);
    for (x, y) in ra.iter().zip(&rb) {
        cov += (x - ma) * (y - mb);
        va += (x - ma).powi(2);
        vb += (y - mb).powi(2);
    }
    if va == 0.0 || vb == 0.0 {
        0.0
    } else {
        cov / (va * vb).sqrt()
    }
}

/// Spearman correlation of a reward sequence with time.
pub fn spearman_with_time(rewards: &[f64]) -> f64 {
    let t: Vec<f64> = (0..rewards.len()).map(|i| i as f64).collect();
    spearman(rewards, &t)
}

/// `ρ = R̄⁺ / R̄⁻`, mean cumulative reward of successes over failures (lower is better for
/// negative rewards). `None` without both kinds.
pub fn discrimination(successes: &[Vec<f64>], failures: &[Vec<f64>]) -> Option<f64> {
    if successes.is_empty() || failures.is_empty() {
        return None;
    }
    let mean_return = |eps: &[Vec<f64>]| {
        eps.iter().map(|r| r.iter().sum::<f64>()).sum::<f64>() / eps.len() as f64
    };
    Some(mean_return(successes) / mean_return(failures))
}

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PrecisionRecall {
    pub precision: f64,
    pub recall: f64,
    pub true_positives: usize,
    pub false_positives: usize,
    pub false_negatives: usize,
}

pub fn precision_recall(predicted: &[bool], actual: &[bool]) -> PrecisionRecall {
    let (mut tp, mut fp, mut fnn) = (0, 0, 0);
    for (p, a) in predicted.iter().zip(actual) {
        match (p, a) {
            (true, true) => tp += 1,
            (true, false) => fp += 1,
            (false, true) => fnn += 1,
            _ => {}
        }
    }
    let div = |a: usize, b: usize| if b == 0 { 0.0 } else { a as f64 / b as f64 };
    PrecisionRecall {
        precision: div(tp, tp + fp),
        recall: div(tp, tp + fnn),
        true_positives: tp,
        false_positives: fp,
        false_negatives: fnn,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spearman_handles_ties_and_monotone() {
        assert!((spearman_with_time(&[1.0, 2.0, 5.0, 9.0]) - 1.0).abs() < 1e-12);
        assert!((spearman_with_time(&[3.0, 2.0, 1.0]) + 1.0).abs() < 1e-12);
        // ranks of [1,1,2] = [1.5,1.5,3] vs [1,2,3] → r = 0.866…
        assert!((spearman_with_time(&[1.0, 1.0, 2.0]) - 0.75f64.sqrt()).abs() < 1e-12);
        assert_eq!(spearman_with_time(&[1.0, 1.0]), 0.0);
    }

    #[test]
    fn rho_is_ratio_of_mean_returns() {
        let s = vec![vec![-1.0, -0.5], vec![-0.5, 0.0]];
        let f = vec![vec![-1.0, -1.0]];
        assert!((discrimination(&s, &f).unwrap() - 0.5).abs() < 1e-12);
        assert!(discrimination(&s, &[]).is_none());
    }
}
