//! The goal classifier c (DESIGN 2.5): a small MLP on frozen embeddings, `p = σ(c(z))`.

use burn::config::Config;
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor, TensorData};

#[derive(Config, Debug, PartialEq)]
pub struct GoalClassifierConfig {
    pub embedding: usize,
    #[config(default = 64)]
    pub hidden: usize,
}

#[derive(Module, Debug)]
pub struct GoalClassifier {
    hidden: Linear,
    logit: Linear,
}

impl GoalClassifierConfig {
    pub fn init(&self, device: &Device) -> GoalClassifier {
        GoalClassifier {
            hidden: LinearConfig::new(self.embedding, self.hidden).init(device),
            logit: LinearConfig::new(self.hidden, 1).init(device),
        }
    }
}

impl GoalClassifier {
    /// `[B, D]` → `[B]` logits.
    pub fn forward(&self, z: Tensor<2>) -> Tensor<1> {
        let [b, _] = z.dims();
        self.logit
            .forward(relu(self.hidden.forward(z)))
            .reshape([b])
    }

    /// This classifier, trained on standardised inputs `(z − mean) / std`, as one that takes
    /// `z` itself: the standardisation is folded into the hidden layer (`W' = W / std`,
    /// `b' = b − (mean / std)·W`), so a bundle stores and serves it like any other.
    pub fn fold_standardisation(self, mean: &[f32], std: &[f32]) -> Self {
        let w = self.hidden.weight.val();
        let [d, h] = w.dims();
        assert!(
            mean.len() == d && std.len() == d,
            "one mean and std per input"
        );
        let dev = w.device();
        let column = |v: Vec<f32>| Tensor::<1>::from_data(TensorData::new(v, [d]), &dev);
        let inv = column(std.iter().map(|s| 1.0 / s).collect());
        let shift = column(mean.iter().zip(std).map(|(m, s)| m / s).collect());
        let bias_shift = shift.unsqueeze_dim::<2>(0).matmul(w).reshape([h]);
        let mut hidden = self.hidden;
        hidden.weight = hidden.weight.map(|w| w * inv.unsqueeze_dim::<2>(1));
        hidden.bias = hidden.bias.map(|b| b.map(|b| b - bias_shift));
        GoalClassifier {
            hidden,
            logit: self.logit,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::device;

    #[test]
    fn folding_the_standardisation_keeps_every_logit() {
        let dev = device::inference();
        let c = GoalClassifierConfig::new(3).with_hidden(8).init(&dev);
        let (mean, std) = ([0.5f32, -2.0, 0.01], [0.02f32, 3.0, 0.5]);
        let z = [0.51f32, 1.0, -0.2, 0.47, -4.0, 0.3];
        let standardised: Vec<f32> = z
            .iter()
            .enumerate()
            .map(|(i, v)| (v - mean[i % 3]) / std[i % 3])
            .collect();
        let logits = |c: &GoalClassifier, x: Vec<f32>| -> Vec<f32> {
            let x = Tensor::<2>::from_data(TensorData::new(x, [2, 3]), &dev);
            c.forward(x)
                .into_data()
                .try_to_vec::<f32>()
                .expect("logits")
        };
        let expected = logits(&c, standardised);
        let folded = c.fold_standardisation(&mean, &std);
        let got = logits(&folded, z.to_vec());
        for (a, b) in expected.iter().zip(&got) {
            assert!(
                (a - b).abs() < 1e-4 * (1.0 + a.abs()),
                "{expected:?} vs {got:?}"
            );
        }
    }
}
