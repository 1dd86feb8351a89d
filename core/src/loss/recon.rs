//! Reconstruction loss (DESIGN 2.4):
//! `L_rec = λ_box (L1 + L_cent) + λ_giou L_giou + λ_cls L_cls`, over present slots only.

use burn::tensor::activation::log_softmax;
use burn::tensor::{Int, Tensor};
use serde::{Deserialize, Serialize};

use crate::model::Reconstruction;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReconWeights {
    pub lambda_box: f32,
    pub lambda_giou: f32,
    pub lambda_cls: f32,
}

impl Default for ReconWeights {
    fn default() -> Self {
        Self {
            lambda_box: 0.9,
            lambda_giou: 0.1,
            lambda_cls: 1.0,
        }
    }
}

/// Per-slot targets.
#[derive(Debug, Clone)]
pub struct ReconTargets {
    /// `[B, S, 2·dim]` normalised `[c, h]`.
    pub boxes: Tensor<3>,
    /// `[B, S]` class ids.
    pub classes: Tensor<2, Int>,
    /// `[B, S]` 1 where the slot's object is present in the frame.
    pub present: Tensor<2>,
}

/// Generalised IoU of axis-aligned boxes given as `[…, 2·dim]` = `[c, h]`, in 2D or 3D.
/// Union and enclosing volume are clamped by 1e-6. Predicted extents enter as `|h|`.
pub fn giou<const D: usize>(pred: Tensor<D>, target: Tensor<D>, box_dim: usize) -> Tensor<D> {
    let last = D - 1;
    let split = |b: Tensor<D>| {
        (
            b.clone().narrow(last, 0, box_dim),
            b.narrow(last, box_dim, box_dim).abs(),
        )
    };
    let (pc, ph) = split(pred);
    let (tc, th) = split(target);
    let (pmin, pmax) = (pc.clone() - ph.clone(), pc + ph.clone());
    let (tmin, tmax) = (tc.clone() - th.clone(), tc + th.clone());
    let inter_side =
        (pmax.clone().min_pair(tmax.clone()) - pmin.clone().max_pair(tmin.clone())).clamp_min(0.0);
    let encl_side = pmax.max_pair(tmax) - pmin.min_pair(tmin);
    let inter = inter_side.prod_dim(last);
    let vp = ph.mul_scalar(2.0).prod_dim(last);
    let vt = th.mul_scalar(2.0).prod_dim(last);
    let union = (vp + vt - inter.clone()).clamp_min(1e-6);
    let encl = encl_side.prod_dim(last).clamp_min(1e-6);
    inter / union.clone() - (encl.clone() - union) / encl
}

/// Returns `(total, [l1, centroid, giou, cls])` with the total already weighted.
pub fn reconstruction_loss(
    pred: &Reconstruction,
    target: &ReconTargets,
    box_dim: usize,
    w: ReconWeights,
) -> (Tensor<1>, [Tensor<1>; 4]) {
    let present = target.present.clone();
    let count = present.clone().sum().clamp_min(1.0);
    let width = 2 * box_dim;
    let p3 = present.clone().unsqueeze_dim::<3>(2);
    let l1 = ((pred.boxes.clone() - target.boxes.clone()).abs() * p3.clone()).sum()
        / count.clone().mul_scalar(width as f32);
    let dc = pred.boxes.clone().narrow(2, 0, box_dim) - target.boxes.clone().narrow(2, 0, box_dim);
    let cent = ((dc.powi_scalar(2).sum_dim(2).add_scalar(1e-12)).sqrt() * p3.clone()).sum()
        / count.clone();
    let g = giou(pred.boxes.clone(), target.boxes.clone(), box_dim);
    let l_giou = ((g.neg().add_scalar(1.0)) * p3).sum() / count.clone();
    let logp = log_softmax(pred.class_logits.clone(), 2);
    let picked = logp
        .gather(2, target.classes.clone().unsqueeze_dim::<3>(2))
        .squeeze_dim::<2>(2);
    let cls = (picked * present).sum().neg() / count;
    let total = (l1.clone() + cent.clone()).mul_scalar(w.lambda_box)
        + l_giou.clone().mul_scalar(w.lambda_giou)
        + cls.clone().mul_scalar(w.lambda_cls);
    (total, [l1, cent, l_giou, cls])
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::TensorData;

    /// `[min, max]` corners to `[c, h]`.
    fn cbox(min: &[f32], max: &[f32]) -> Vec<f32> {
        let c = min.iter().zip(max).map(|(a, b)| 0.5 * (a + b));
        let h = min.iter().zip(max).map(|(a, b)| 0.5 * (b - a));
        c.chain(h).collect()
    }

    fn giou_of(a: Vec<f32>, b: Vec<f32>, dim: usize) -> f32 {
        let dev = crate::device::inference();
        let ta = Tensor::<2>::from_data(TensorData::new(a, [1, 2 * dim]), &dev);
        let tb = Tensor::<2>::from_data(TensorData::new(b, [1, 2 * dim]), &dev);
        giou(ta, tb, dim).into_scalar()
    }

    #[test]
    fn giou_2d_hand_computed() {
        // Overlap: inter 1, union 7, enclosing 9 → 1/7 − 2/9.
        let g = giou_of(cbox(&[0., 0.], &[2., 2.]), cbox(&[1., 1.], &[3., 3.]), 2);
        assert!((g - (1.0 / 7.0 - 2.0 / 9.0)).abs() < 1e-6, "{g}");
        // Disjoint: inter 0, union 2, enclosing 3 → −1/3.
        let g = giou_of(cbox(&[0., 0.], &[1., 1.]), cbox(&[2., 0.], &[3., 1.]), 2);
        assert!((g + 1.0 / 3.0).abs() < 1e-6, "{g}");
        // Nested: inter 1, union 16, enclosing 16 → 1/16.
        let g = giou_of(cbox(&[0., 0.], &[4., 4.]), cbox(&[1., 1.], &[2., 2.]), 2);
        assert!((g - 1.0 / 16.0).abs() < 1e-6, "{g}");
        // Identical: 1.
        let g = giou_of(cbox(&[0., 0.], &[1., 2.]), cbox(&[0., 0.], &[1., 2.]), 2);
        assert!((g - 1.0).abs() < 1e-6, "{g}");
    }

    #[test]
    fn giou_3d_hand_computed() {
        // Overlap: inter 1, union 15, enclosing 27 → 1/15 − 12/27.
        let g = giou_of(
            cbox(&[0., 0., 0.], &[2., 2., 2.]),
            cbox(&[1., 1., 1.], &[3., 3., 3.]),
            3,
        );
        assert!((g - (1.0 / 15.0 - 12.0 / 27.0)).abs() < 1e-6, "{g}");
        // Disjoint along z: inter 0, union 2, enclosing 1·1·4 → −2/4.
        let g = giou_of(
            cbox(&[0., 0., 0.], &[1., 1., 1.]),
            cbox(&[0., 0., 3.], &[1., 1., 4.]),
            3,
        );
        assert!((g + 0.5).abs() < 1e-6, "{g}");
        // Nested: 1/64.
        let g = giou_of(
            cbox(&[0., 0., 0.], &[4., 4., 4.]),
            cbox(&[1., 1., 1.], &[2., 2., 2.]),
            3,
        );
        assert!((g - 1.0 / 64.0).abs() < 1e-6, "{g}");
    }
}
