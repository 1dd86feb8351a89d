//! The goal embedding `z_g` and the distance scale `s` (DESIGN 2.5), from the frozen
//! encoder's embeddings of the training segments.

use super::{slice, Fitted, Segment};
use crate::reward::{l2, RewardModel};

/// `s = 1 / mean_k ‖z_k¹ − z_g‖` with `z_g` the mean final embedding (DESIGN 2.5), from
/// each training sequence's embeddings. Returns `(z_g, s)`.
pub fn goal_and_scale(train_z: &[Vec<Vec<f32>>]) -> (Vec<f32>, f32) {
    let d = train_z[0][0].len();
    let mut goal = vec![0.0f32; d];
    for z in train_z {
        for (gv, v) in goal.iter_mut().zip(z.last().unwrap()) {
            *gv += v / train_z.len() as f32;
        }
    }
    let start_dist = train_z.iter().map(|z| l2(&z[0], &goal)).sum::<f32>() / train_z.len() as f32;
    (goal, 1.0 / start_dist.max(1e-6))
}

/// Each segment's frame embeddings (activity over its whole episode).
pub(super) fn segment_embeddings(probe: &RewardModel, segs: &[Segment]) -> Vec<Vec<Vec<f32>>> {
    segs.iter()
        .map(|s| slice(probe.embed_trajectory(s.episode), s))
        .collect()
}

/// A fitted stage's goal embedding, as the bundle stores it.
pub(super) fn fitted_goal(f: &Fitted) -> Vec<f32> {
    f.head
        .goal_embedding
        .val()
        .into_data()
        .try_to_vec::<f32>()
        .expect("goal embedding")
}
