//! The reconstruction decoder ψ (DESIGN 2.4): one learned query per object slot
//! cross-attends to the graph representation (pooled h̄ plus the node embeddings) and
//! predicts that slot's box `[c, h]` and class logits. Used only in training.

use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::gelu;
use burn::tensor::{Device, Tensor};

use super::attention::{masked_softmax, merge_heads, split_heads};
use super::encoder::Encoded;

#[derive(Config, Debug, PartialEq)]
pub struct ReconstructionDecoderConfig {
    pub slots: usize,
    pub hidden: usize,
    pub heads: usize,
    pub box_dim: usize,
    pub num_classes: usize,
}

#[derive(Module, Debug)]
pub struct ReconstructionDecoder {
    queries: Param<Tensor<2>>,
    query: Linear,
    key: Linear,
    value: Linear,
    out: Linear,
    norm1: LayerNorm,
    mlp_in: Linear,
    mlp_out: Linear,
    norm2: LayerNorm,
    box_head: Linear,
    class_head: Linear,
    heads: usize,
}

/// Per-slot predictions.
#[derive(Debug, Clone)]
pub struct Reconstruction {
    /// `[B, S, 2·dim]` predicted `[c, h]`.
    pub boxes: Tensor<3>,
    /// `[B, S, C]`
    pub class_logits: Tensor<3>,
}

impl ReconstructionDecoderConfig {
    pub fn init(&self, device: &Device) -> ReconstructionDecoder {
        let lin = |i, o| LinearConfig::new(i, o).init(device);
        let h = self.hidden;
        ReconstructionDecoder {
            queries: Initializer::Normal {
                mean: 0.0,
                std: 1.0,
            }
            .init([self.slots.max(1), h], device),
            query: lin(h, h),
            key: lin(h, h),
            value: lin(h, h),
            out: lin(h, h),
            norm1: LayerNormConfig::new(h).init(device),
            mlp_in: lin(h, 2 * h),
            mlp_out: lin(2 * h, h),
            norm2: LayerNormConfig::new(h).init(device),
            box_head: lin(h, 2 * self.box_dim),
            class_head: lin(h, self.num_classes.max(1)),
            heads: self.heads,
        }
    }
}

impl ReconstructionDecoder {
    pub fn forward(&self, enc: &Encoded, node_mask: Tensor<2>) -> Reconstruction {
        let [b, n, h] = enc.nodes.dims();
        let s = self.queries.dims()[0];
        // Memory: [h̄, nodes…] with the pooled token always visible.
        let memory = Tensor::cat(
            vec![enc.pooled.clone().unsqueeze_dim::<3>(1), enc.nodes.clone()],
            1,
        );
        let visible = Tensor::cat(
            vec![Tensor::<2>::ones([b, 1], &node_mask.device()), node_mask],
            1,
        );
        let queries = self.queries.val().unsqueeze_dim::<3>(0).expand([b, s, h]);
        let q = split_heads(self.query.forward(queries.clone()), self.heads);
        let k = split_heads(self.key.forward(memory.clone()), self.heads);
        let v = split_heads(self.value.forward(memory), self.heads);
        let dh = h / self.heads;
        let logits = q.matmul(k.swap_dims(2, 3)).div_scalar((dh as f32).sqrt()); // [B, h, S, N+1]
        let mask = visible
            .reshape([b, 1, 1, n + 1])
            .expand([b, self.heads, s, n + 1]);
        let attn = masked_softmax(logits, mask);
        let y = self
            .norm1
            .forward(queries + self.out.forward(merge_heads(attn.matmul(v))));
        let y = self
            .norm2
            .forward(y.clone() + self.mlp_out.forward(gelu(self.mlp_in.forward(y))));
        Reconstruction {
            boxes: self.box_head.forward(y.clone()),
            class_logits: self.class_head.forward(y),
        }
    }
}
