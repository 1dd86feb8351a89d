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
    /// `[B, D]` → `[B]` logits.
    pub fn forward(&self, z: Tensor<2>) -> Tensor<1> {
        let [b, _] = z.dims();
        self.logit
            .forward(relu(self.hidden.forward(z)))
            .reshape([b])
    }
}
