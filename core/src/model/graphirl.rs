//! A GraphIRL-style encoder (Kumar et al. 2022), the baseline of DESIGN 2.8: per-object
//! features (class one-hot ⊕ normalised box `[c, h]`), one round of message passing with
//! an edge MLP over `[x_i, x_j, d_ij]` (d = centre distance) averaged over the other
//! objects, a node MLP over `[x_i, m̄_i]` (residual), mean pooling over every object (the
//! robot included, no activity weighting) and an MLP projection to the embedding. Node
//! features are LayerNormed after the input and after the update, as in our encoder. Classes
//! enter one-hot: with a learned N(0, 1) class embedding the geometry barely moved the
//! initial embedding, TCC's gradients stayed below the weight-decay term and the encoder
//! collapsed instead of training.
//!
//! It reads the same [`GraphInput`] as ours, built from frames whose robot flags are cleared
//! ([`graphirl_batch`]) so the robot is an ordinary node; of the edge features it uses only
//! the centre distance.

use burn::config::Config;
use burn::module::Module;
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

use super::input::GraphInput;
use crate::dataset::ObjectBox;
use crate::scene::{GraphBatch, SceneSpec};

#[derive(Config, Debug, PartialEq)]
pub struct GraphIrlConfig {
    pub num_classes: usize,
    /// Box dimension (2 or 3); node geometry is `[c, h]`.
    pub box_dim: usize,
    #[config(default = 128)]
    pub hidden: usize,
    /// Embedding size D.
    #[config(default = 32)]
    pub embedding: usize,
}

#[derive(Module, Debug)]
pub struct GraphIrlEncoder {
    /// One-hot width (not part of the weight record).
    classes: usize,
    node_in: Linear,
    norm_in: LayerNorm,
    edge_in: Linear,
    edge_out: Linear,
    node_hidden: Linear,
    node_out: Linear,
    norm_out: LayerNorm,
    head_in: Linear,
    head_out: Linear,
}

impl GraphIrlConfig {
    pub fn init(&self, device: &Device) -> GraphIrlEncoder {
        let lin = |i, o| LinearConfig::new(i, o).init(device);
        let h = self.hidden;
        GraphIrlEncoder {
            classes: self.num_classes.max(1),
            node_in: lin(self.num_classes.max(1) + 2 * self.box_dim, h),
            norm_in: LayerNormConfig::new(h).init(device),
            edge_in: lin(2 * h + 1, h),
            edge_out: lin(h, h),
            node_hidden: lin(2 * h, h),
            node_out: lin(h, h),
            norm_out: LayerNormConfig::new(h).init(device),
            head_in: lin(h, h),
            head_out: lin(h, self.embedding),
        }
    }
}

impl GraphIrlEncoder {
    /// `[B, D]` embeddings. Every node with `node_mask = 1` counts; `pool_weight` is ignored.
    pub fn forward(&self, g: GraphInput) -> Tensor<2> {
        let [b, n] = g.node_mask.dims();
        let mask3 = g.node_mask.clone().unsqueeze_dim::<3>(2); // [B, N, 1]
        let features = Tensor::cat(
            vec![g.class_ids.one_hot::<3>(self.classes).float(), g.geometry],
            2,
        );
        let x = self.norm_in.forward(relu(self.node_in.forward(features))) * mask3.clone(); // [B, N, H]
        let h = x.dims()[2];
        // Messages m_ij = MLP([x_i, x_j, d_ij]) over ordered pairs of real nodes, i ≠ j.
        let xi = x.clone().unsqueeze_dim::<4>(2).expand([b, n, n, h]);
        let xj = x.clone().unsqueeze_dim::<4>(1).expand([b, n, n, h]);
        let d = g.edges.narrow(3, 0, 1); // centre distance, [B, N, N, 1]
        let m = relu(
            self.edge_out
                .forward(relu(self.edge_in.forward(Tensor::cat(vec![xi, xj, d], 3)))),
        );
        let m_ = g.node_mask.clone();
        let not_self = Tensor::<2>::eye(n, &m_.device())
            .neg()
            .add_scalar(1.0)
            .unsqueeze_dim::<3>(0);
        let pairs = (m_.clone().unsqueeze_dim::<3>(2) * m_.unsqueeze_dim::<3>(1) * not_self)
            .unsqueeze_dim::<4>(3); // [B, N, N, 1]
        let count = pairs.clone().sum_dim(2).clamp_min(1.0); // [B, N, 1, 1]
        let agg = ((m * pairs).sum_dim(2) / count).reshape([b, n, h]);
        let update = self.node_out.forward(relu(
            self.node_hidden
                .forward(Tensor::cat(vec![x.clone(), agg], 2)),
        ));
        let u = self.norm_out.forward(x + update) * mask3.clone();
        // Mean over every real node.
        let total = mask3.sum_dim(1).clamp_min(1.0); // [B, 1, 1]
        let pooled = (u.sum_dim(1) / total).reshape([b, h]);
        self.head_out.forward(relu(self.head_in.forward(pooled)))
    }
}

/// Graphs of frames for the GraphIRL encoder: every object, the robot included, is an
/// ordinary node (robot flags cleared, no activity weighting). `spec` must have been fitted
/// on robot-cleared frames so robot classes are in its vocabulary.
pub fn graphirl_batch<'a>(
    spec: &SceneSpec,
    frames: impl IntoIterator<Item = &'a [ObjectBox]>,
) -> GraphBatch {
    let mut batch = GraphBatch::new(spec);
    let mut objects: Vec<ObjectBox> = Vec::new();
    for frame in frames {
        objects.clear();
        objects.extend(frame.iter().map(|o| ObjectBox {
            robot: false,
            ..o.clone()
        }));
        let inactive = vec![false; objects.len()];
        batch.push(spec, &objects, &inactive, 1.0);
    }
    batch
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::device;

    fn frame() -> Vec<ObjectBox> {
        let o = |id: &str, class: &str, robot: bool, c: [f32; 2], h: [f32; 2]| ObjectBox {
            id: id.into(),
            class: class.into(),
            robot,
            center: c.to_vec(),
            half_extents: h.to_vec(),
            orientation: vec![],
        };
        vec![
            o("gripper", "gripper", true, [0.6, 0.5], [0.04, 0.04]),
            o("red", "block", false, [0.1, 0.4], [0.03, 0.03]),
            o("blue", "block", false, [0.8, 0.3], [0.03, 0.02]),
            o("goal", "region", false, [0.5, 0.7], [0.08, 0.08]),
        ]
    }

    fn embed(enc: &GraphIrlEncoder, spec: &SceneSpec, frames: &[Vec<ObjectBox>]) -> Vec<Vec<f32>> {
        let batch = graphirl_batch(spec, frames.iter().map(|f| f.as_slice()));
        let z = enc.forward(GraphInput::from_batch(&batch, &device::inference()));
        let d = z.dims()[1];
        z.into_data()
            .try_to_vec::<f32>()
            .unwrap()
            .chunks(d)
            .map(|c| c.to_vec())
            .collect()
    }

    #[test]
    fn embedding_has_the_configured_size_and_ignores_object_order() {
        let f = frame();
        let mut spec = SceneSpec::fit(2, std::iter::once(f.as_slice()));
        spec.max_objects = 6; // padding must not matter either
        let dev = device::inference();
        dev.seed(5);
        let enc = GraphIrlConfig::new(spec.classes.len(), 2)
            .with_hidden(24)
            .with_embedding(12)
            .init(&dev);
        let mut reversed = f.clone();
        reversed.reverse();
        let mut rotated = f.clone();
        rotated.rotate_left(1);
        let z = embed(&enc, &spec, &[f.clone(), reversed, rotated]);
        assert_eq!(z.len(), 3);
        assert!(z.iter().all(|v| v.len() == 12), "embedding size D = 12");
        for other in &z[1..] {
            for (a, b) in z[0].iter().zip(other) {
                assert!((a - b).abs() < 1e-5, "{:?} vs {other:?}", z[0]);
            }
        }
        // The robot is an ordinary node: moving it changes the embedding.
        let mut moved = f.clone();
        moved[0].center = vec![0.2, 0.1];
        let zm = embed(&enc, &spec, &[moved]);
        assert!(
            z[0].iter().zip(&zm[0]).any(|(a, b)| (a - b).abs() > 1e-4),
            "the robot must count"
        );
    }
}
