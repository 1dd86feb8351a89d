//! The goal classifier c (DESIGN 2.5): a small MLP on frozen embeddings, `p = σ(c(z))`.

use burn::config::Config;
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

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
    /// Folds an input standardisation `(z − mean) / std` into the first layer, so a
    /// classifier trained on standardised embeddings takes raw embeddings.
    pub fn fold_input_normalisation(self, mean: &[f32], std: &[f32]) -> Self {
        let w = self.hidden.weight.val(); // [D, H]
        let dev = w.device();
        let d = mean.len();
        let inv: Vec<f32> = std.iter().map(|s| 1.0 / s).collect();
        let inv_t = Tensor::<1>::from_data(burn::tensor::TensorData::new(inv.clone(), [d]), &dev).reshape([d, 1]);
        let shift = Tensor::<1>::from_data(burn::tensor::TensorData::new(mean.to_vec(), [d]), &dev).reshape([1, d]);
        let w_new = w.clone() * inv_t.clone();
        // (z − m)/s · W + b = z · (W/s) + (b − m · (W/s))
        let b_shift = shift.matmul(w_new.clone()).reshape([w.dims()[1]]);
        let mut hidden = self.hidden;
        hidden.weight = burn::module::Param::from_tensor(w_new);
        hidden.bias = hidden.bias.map(|b| burn::module::Param::from_tensor(b.val() - b_shift));
        Self { hidden, logit: self.logit }
    }

    /// `[B, D]` → `[B]` logits.
    pub fn forward(&self, z: Tensor<2>) -> Tensor<1> {
        let [b, _] = z.dims();
        self.logit.forward(relu(self.hidden.forward(z))).reshape([b])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::TensorData;

    #[test]
    fn folding_the_standardisation_is_exact() {
        let dev = crate::device::inference();
        dev.seed(1);
        let c = GoalClassifierConfig::new(3).with_hidden(4).init(&dev);
        let (mean, std) = ([0.5f32, -1.0, 2.0], [2.0f32, 0.5, 1.5]);
        let z = [0.3f32, 0.7, -1.2, 2.0, 1.0, 0.1];
        let normed: Vec<f32> = z.chunks(3).flat_map(|r| (0..3).map(move |i| (r[i] - mean[i]) / std[i])).collect();
        let a = c.forward(Tensor::from_data(TensorData::new(normed, [2, 3]), &dev)).into_data().try_to_vec::<f32>().unwrap();
        let folded = c.fold_input_normalisation(&mean, &std);
        let b = folded.forward(Tensor::from_data(TensorData::new(z.to_vec(), [2, 3]), &dev)).into_data().try_to_vec::<f32>().unwrap();
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-5, "{x} vs {y}");
        }
    }
}
