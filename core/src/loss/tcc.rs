//! Temporal cycle-consistency, regression variant (Dwibedi et al. 2019, as XIRL implements
//! it). For every ordered pair of sequences (U, V) and every `u_i`: soft nearest neighbour
//! `ṽ = Σ_j softmax_j(−‖u_i − v_j‖² / (D·T)) v_j`, cycle back with
//! `β_k = softmax_k(−‖ṽ − u_k‖² / (D·T))`, predict `μ = Σ_k β_k t_k` and regress `t_i`.

use burn::tensor::activation::softmax;
use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TccVariant {
    /// `(t_i − μ)²`
    RegressionMse,
    /// `(t_i − μ)² / σ² + λ_var · log σ²`
    RegressionMseVar { lambda: f32 },
}

/// `z: [B, F, D]` embeddings of `F` sampled frames of each of `B` sequences;
/// `t: [B, F]` their frame indices divided by the sequence length. Returns the mean loss
/// over all ordered pairs (U ≠ V) and frames.
pub fn tcc_loss(z: Tensor<3>, t: Tensor<2>, temperature: f32, variant: TccVariant) -> Tensor<1> {
    let [b, f, d] = z.dims();
    assert!(b >= 2, "TCC needs at least two sequences per batch");
    let scale = 1.0 / (d as f32 * temperature);
    let u = z.clone().reshape([b, 1, f, 1, d]);
    let v = z.clone().reshape([1, b, 1, f, d]);
    // α_ij over V's frames: [B_u, B_v, F, F]
    let d1 = (u - v).powi_scalar(2).sum_dim(4).squeeze_dim::<4>(4);
    let alpha = softmax(d1.mul_scalar(-scale), 3);
    let vs = z.clone().unsqueeze_dim::<4>(0).expand([b, b, f, d]);
    let soft = alpha.matmul(vs); // ṽ: [B_u, B_v, F, D]
                                 // β_k back over U's frames.
    let us = z.reshape([b, 1, 1, f, d]);
    let d2 = (soft.unsqueeze_dim::<5>(3) - us)
        .powi_scalar(2)
        .sum_dim(4)
        .squeeze_dim::<4>(4);
    let beta = softmax(d2.mul_scalar(-scale), 3); // [B_u, B_v, F, F]
    let tk = t.clone().reshape([b, 1, 1, f]);
    let mu = (beta.clone() * tk.clone()).sum_dim(3).squeeze_dim::<3>(3); // [B_u, B_v, F]
    let ti = t.reshape([b, 1, f]);
    let err = (ti - mu.clone()).powi_scalar(2);
    let per_frame = match variant {
        TccVariant::RegressionMse => err,
        TccVariant::RegressionMseVar { lambda } => {
            let var = (beta * (tk - mu.unsqueeze_dim::<4>(3)).powi_scalar(2))
                .sum_dim(3)
                .squeeze_dim::<3>(3)
                .clamp_min(1e-6);
            err / var.clone() + var.log().mul_scalar(lambda)
        }
    };
    // Exclude U = V pairs.
    let off_diag = Tensor::<2>::eye(b, &per_frame.device())
        .neg()
        .add_scalar(1.0)
        .reshape([b, b, 1]);
    (per_frame * off_diag)
        .sum()
        .div_scalar((b * (b - 1) * f) as f32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::TensorData;

    /// The definition written out with scalars, for a tiny case.
    fn by_hand(seqs: &[Vec<f64>], times: &[Vec<f64>], temp: f64) -> f64 {
        let d = 1.0; // one-dimensional embeddings
        let softmax = |x: &[f64]| {
            let m = x.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = x.iter().map(|v| (v - m).exp()).collect();
            let s: f64 = e.iter().sum();
            e.into_iter().map(|v| v / s).collect::<Vec<_>>()
        };
        let (mut total, mut count) = (0.0, 0.0);
        for (a, u) in seqs.iter().enumerate() {
            for (b, v) in seqs.iter().enumerate() {
                if a == b {
                    continue;
                }
                for (i, ui) in u.iter().enumerate() {
                    let alpha = softmax(
                        &v.iter()
                            .map(|vj| -(ui - vj).powi(2) / (d * temp))
                            .collect::<Vec<_>>(),
                    );
                    let soft: f64 = alpha.iter().zip(v).map(|(w, vj)| w * vj).sum();
                    let beta = softmax(
                        &u.iter()
                            .map(|uk| -(soft - uk).powi(2) / (d * temp))
                            .collect::<Vec<_>>(),
                    );
                    let mu: f64 = beta.iter().zip(&times[a]).map(|(w, t)| w * t).sum();
                    total += (times[a][i] - mu).powi(2);
                    count += 1.0;
                }
            }
        }
        total / count
    }

    #[test]
    fn matches_the_hand_computed_tiny_case() {
        let device = crate::device::inference();
        let seqs = vec![vec![0.0, 1.0, 2.0], vec![0.2, 0.9, 2.5]];
        let times = vec![vec![0.0, 1.0 / 3.0, 2.0 / 3.0], vec![0.0, 0.25, 0.5]];
        let flat: Vec<f32> = seqs.iter().flatten().map(|v| *v as f32).collect();
        let tflat: Vec<f32> = times.iter().flatten().map(|v| *v as f32).collect();
        let z = Tensor::<3>::from_data(TensorData::new(flat, [2, 3, 1]), &device);
        let t = Tensor::<2>::from_data(TensorData::new(tflat, [2, 3]), &device);
        for temp in [0.1f32, 1.0] {
            let got: f32 =
                tcc_loss(z.clone(), t.clone(), temp, TccVariant::RegressionMse).into_scalar();
            let want = by_hand(&seqs, &times, temp as f64);
            assert!(
                (got as f64 - want).abs() < 1e-5,
                "T={temp}: {got} vs {want}"
            );
        }
        // A perfectly aligned, well separated pair regresses its own times: loss ≈ 0.
        let z = Tensor::<3>::from_data(
            TensorData::new(vec![0.0f32, 10.0, 20.0, 0.0, 10.0, 20.0], [2, 3, 1]),
            &device,
        );
        let t = Tensor::<2>::from_data(
            TensorData::new(vec![0.0f32, 0.5, 1.0, 0.0, 0.5, 1.0], [2, 3]),
            &device,
        );
        let aligned: f32 = tcc_loss(z, t, 0.1, TccVariant::RegressionMse).into_scalar();
        assert!(aligned < 1e-6, "{aligned}");
    }
}
