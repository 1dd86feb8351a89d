//! Masked multi-head attention pieces shared by the encoder and the decoder.
use burn::tensor::activation::softmax;
use burn::tensor::Tensor;

/// Large negative logit for masked keys. Finite, so a row with no valid key softmaxes to a
/// uniform row that the mask multiplication then zeroes (an isolated node aggregates 0).
const MASKED: f32 = -1e9;

/// `softmax(logits)` over the last axis restricted to `mask` (1 = attend), exactly 0 elsewhere.
pub fn masked_softmax<const D: usize>(logits: Tensor<D>, mask: Tensor<D>) -> Tensor<D> {
    let shifted = logits + mask.clone().sub_scalar(1.0).mul_scalar(-MASKED);
    softmax(shifted, D - 1) * mask
}

/// `[B, L, H]` → `[B, heads, L, H/heads]`
pub fn split_heads(x: Tensor<3>, heads: usize) -> Tensor<4> {
    let [b, l, h] = x.dims();
    x.reshape([b, l, heads, h / heads]).swap_dims(1, 2)
}

/// `[B, heads, L, dh]` → `[B, L, heads·dh]`
pub fn merge_heads(x: Tensor<4>) -> Tensor<3> {
    let [b, heads, l, dh] = x.dims();
    x.swap_dims(1, 2).reshape([b, l, heads * dh])
}
