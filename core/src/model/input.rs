//! Graph batches as tensors.
use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::scene::GraphBatch;

/// A padded batch of graphs on a device.
#[derive(Debug, Clone)]
pub struct GraphInput {
    /// `[B, N]`
    pub class_ids: Tensor<2, Int>,
    /// `[B, N, 2·dim]`
    pub geometry: Tensor<3>,
    /// `[B, N, N, E]`
    pub edges: Tensor<4>,
    /// `[B, N]` 1 for real non-robot nodes.
    pub node_mask: Tensor<2>,
    /// `[B, N]`
    pub pool_weight: Tensor<2>,
}

impl GraphInput {
    pub fn from_batch(b: &GraphBatch, device: &Device) -> Self {
        let (n, g) = (b.nodes, 2 * b.box_dim);
        Self {
            class_ids: Tensor::from_data(TensorData::new(b.class_ids.clone(), [b.len, n]), device),
            geometry: Tensor::from_data(TensorData::new(b.geometry.clone(), [b.len, n, g]), device),
            edges: Tensor::from_data(
                TensorData::new(b.edges.clone(), [b.len, n, n, b.edge_width]),
                device,
            ),
            node_mask: Tensor::from_data(TensorData::new(b.node_mask.clone(), [b.len, n]), device),
            pool_weight: Tensor::from_data(
                TensorData::new(b.pool_weight.clone(), [b.len, n]),
                device,
            ),
        }
    }
}
