//! The graph encoder φ (DESIGN 2.3): GraphTransformer layers (TransformerConv-style, edge
//! features projected into keys and values), activity-weighted pooling with robot masking,
//! and an MLP projection head. No positional or temporal encoding of any kind.

use burn::config::Config;
use burn::module::Module;
use burn::nn::{Embedding, EmbeddingConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::{gelu, relu};
use burn::tensor::{Device, Tensor};

use super::attention::{masked_softmax, merge_heads, split_heads};
use super::input::GraphInput;

#[derive(Config, Debug, PartialEq)]
pub struct GraphEncoderConfig {
    pub num_classes: usize,
    /// Box dimension (2 or 3); node geometry is `[c, h]`.
    pub box_dim: usize,
    #[config(default = 3)]
    pub layers: usize,
    #[config(default = 128)]
    pub hidden: usize,
    #[config(default = 4)]
    pub heads: usize,
    #[config(default = 32)]
    pub class_embedding: usize,
    /// Embedding size D.
    #[config(default = 32)]
    pub embedding: usize,
    /// Edge feature width `E` (the scene's edge set; 2 = distance and gap).
    #[config(default = 2)]
    pub edge_features: usize,
}

/// One TransformerConv layer: attention of each node over the other unmasked nodes with
/// edge features added to keys and values, then residual + LayerNorm + MLP.
#[derive(Module, Debug)]
pub struct GraphTransformerLayer {
    query: Linear,
    key: Linear,
    value: Linear,
    edge: Linear,
    out: Linear,
    norm1: LayerNorm,
    mlp_in: Linear,
    mlp_out: Linear,
    norm2: LayerNorm,
    heads: usize,
}

impl GraphTransformerLayer {
    fn new(hidden: usize, heads: usize, edge_features: usize, device: &Device) -> Self {
        let lin = |i, o| LinearConfig::new(i, o).init(device);
        Self {
            query: lin(hidden, hidden),
            key: lin(hidden, hidden),
            value: lin(hidden, hidden),
            edge: lin(edge_features, hidden),
            out: lin(hidden, hidden),
            norm1: LayerNormConfig::new(hidden).init(device),
            mlp_in: lin(hidden, 2 * hidden),
            mlp_out: lin(2 * hidden, hidden),
            norm2: LayerNormConfig::new(hidden).init(device),
            heads,
        }
    }

    /// `x: [B, N, H]`, `edges: [B, N, N, E]`, `adjacency: [B, 1, N, N]` (1 = i attends to j).
    fn forward(&self, x: Tensor<3>, edges: Tensor<4>, adjacency: Tensor<4>) -> Tensor<3> {
        let [b, n, h] = x.dims();
        let (heads, dh) = (self.heads, h / self.heads);
        let q = split_heads(self.query.forward(x.clone()), heads); // [B, h, N, dh]
        let k = split_heads(self.key.forward(x.clone()), heads);
        let v = split_heads(self.value.forward(x.clone()), heads);
        // Edge projection per pair and head: [B, h, N, N, dh].
        let e = self
            .edge
            .forward(edges)
            .reshape([b, n, n, heads, dh])
            .permute([0, 3, 1, 2, 4]);
        // logits_ij = q_i · (k_j + e_ij) / √dh
        let qk = q.clone().matmul(k.swap_dims(2, 3));
        let qe = (q.unsqueeze_dim::<5>(3) * e.clone())
            .sum_dim(4)
            .squeeze_dim::<4>(4);
        let logits = (qk + qe).div_scalar((dh as f32).sqrt());
        let attn = masked_softmax(logits, adjacency.expand([b, heads, n, n]));
        // out_i = Σ_j a_ij (v_j + e_ij)
        let av = attn.clone().matmul(v);
        let ae = (attn.unsqueeze_dim::<5>(4) * e)
            .sum_dim(3)
            .squeeze_dim::<4>(3);
        let agg = merge_heads(av + ae);
        let x = self.norm1.forward(x + self.out.forward(agg));
        let y = self.mlp_out.forward(gelu(self.mlp_in.forward(x.clone())));
        self.norm2.forward(x + y)
    }
}

#[derive(Module, Debug)]
pub struct GraphEncoder {
    class_embedding: Embedding,
    input: Linear,
    layers: Vec<GraphTransformerLayer>,
    head_in: Linear,
    head_out: Linear,
}

/// Encoder outputs: the embedding and what the decoder reads.
#[derive(Debug, Clone)]
pub struct Encoded {
    /// `[B, D]` graph embedding z.
    pub embedding: Tensor<2>,
    /// `[B, H]` pooled node representation h̄.
    pub pooled: Tensor<2>,
    /// `[B, N, H]` node embeddings (masked nodes are zero).
    pub nodes: Tensor<3>,
}

impl GraphEncoderConfig {
    pub fn init(&self, device: &Device) -> GraphEncoder {
        assert!(
            self.hidden.is_multiple_of(self.heads),
            "hidden must be a multiple of heads"
        );
        GraphEncoder {
            class_embedding: EmbeddingConfig::new(self.num_classes.max(1), self.class_embedding)
                .init(device),
            input: LinearConfig::new(self.class_embedding + 2 * self.box_dim, self.hidden)
                .init(device),
            layers: (0..self.layers)
                .map(|_| {
                    GraphTransformerLayer::new(self.hidden, self.heads, self.edge_features, device)
                })
                .collect(),
            head_in: LinearConfig::new(self.hidden, self.hidden).init(device),
            head_out: LinearConfig::new(self.hidden, self.embedding).init(device),
        }
    }
}

impl GraphEncoder {
    /// Attention heads per layer (not part of the weight record).
    pub fn heads(&self) -> usize {
        self.layers.first().map_or(1, |l| l.heads)
    }

    pub fn forward(&self, g: GraphInput) -> Encoded {
        let [b, n] = g.node_mask.dims();
        let mask3 = g.node_mask.clone().unsqueeze_dim::<3>(2); // [B, N, 1]
                                                               // Robot and padding nodes: features zeroed before message passing.
        let features = Tensor::cat(
            vec![self.class_embedding.forward(g.class_ids), g.geometry],
            2,
        );
        let mut x = self.input.forward(features * mask3.clone()) * mask3.clone();
        // Adjacency: both ends real non-robot nodes, no self loops.
        let m = g.node_mask.clone();
        let not_self = Tensor::<2>::eye(n, &m.device())
            .neg()
            .add_scalar(1.0)
            .unsqueeze_dim::<3>(0);
        let adjacency = (m.clone().unsqueeze_dim::<3>(2) * m.unsqueeze_dim::<3>(1) * not_self)
            .unsqueeze_dim::<4>(1);
        for layer in &self.layers {
            x = layer.forward(x, g.edges.clone(), adjacency.clone()) * mask3.clone();
        }
        // h̄ = Σ w_i h_i / Σ w_i, and 0 when every weight is 0.
        let w = g.pool_weight.unsqueeze_dim::<3>(2); // [B, N, 1]
        let total = w.clone().sum_dim(1).clamp_min(1e-12); // [B, 1, 1]
        let pooled = ((x.clone() * w).sum_dim(1) / total).reshape([b, x.dims()[2]]);
        let embedding = self
            .head_out
            .forward(relu(self.head_in.forward(pooled.clone())));
        Encoded {
            embedding,
            pooled,
            nodes: x,
        }
    }
}
