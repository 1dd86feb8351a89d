//! The learned reward (DESIGN 2.5): `r = −s·‖φ(G) − z_g‖ + β·1[σ(c(φ(G))) ≥ τ_c]`.

use std::ops::{Mul, Neg};

use burn::tensor::activation::sigmoid;
use burn::tensor::Device;

use crate::activity::ActivityConfig;
use crate::approach::Approach;
use crate::dataset::ObjectBox;
use crate::fast::{self, FastClassifier, FastEncoder};
use crate::model::{GoalClassifier, GraphEncoder, GraphInput};
use crate::placement::PlacementGate;
use crate::rest::RestGate;
use crate::scene::{GraphBatch, SceneSpec};

/// The dense reward `−s·d`: distance scale `s` times the distance `d = ‖z − z_g‖` to the
/// goal embedding, negated. Generic so that callers keep their precision (`f32` products
/// as served, `f64` where a profile is computed in `f64`).
pub fn dense_reward<T: Neg<Output = T> + Mul<Output = T>>(scale: T, distance: T) -> T {
    -scale * distance
}

pub use crate::geometry::l2;

/// Scoring parameters stored in the bundle.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RewardParams {
    /// `s = 1 / mean_k ‖φ(G_k¹) − z_g‖`
    pub distance_scale: f32,
    /// Terminal bonus `β`.
    pub beta: f32,
    /// Goal threshold `τ_c`.
    pub goal_threshold: f32,
    /// How `τ_c` was chosen.
    pub threshold_rule: String,
    /// Goal fraction `q` used to label the classifier.
    pub goal_fraction: f32,
    /// The approach term of this stage (`crate::approach`); none: the paper's reward.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub approach: Option<Approach>,
    /// The bonus's rest gate (`crate::rest`); none: the bonus ignores motion.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rest: Option<RestGate>,
    /// The goal's placement gate (`crate::placement`); none: anywhere the classifier fires.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub placement: Option<PlacementGate>,
}

/// One frame's scores.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameScore {
    pub reward: f32,
    /// `‖z − z_g‖` (unscaled).
    pub distance: f32,
    pub goal_prob: f32,
    /// The goal fires: `goal_prob ≥ τ_c`, with a release gap the fingers released
    /// (`crate::approach::Grip::released`), with a least clearance the hand clear of the
    /// object (`crate::approach::Approach::clears`), and with a rest gate the robot slower
    /// than `τ_r`, and with a placement gate the object placed.
    pub goal: bool,
    /// The placement gate lets the goal fire (`crate::placement`; always without one).
    pub placed: bool,
    /// The approach term's share of `reward` (0 without one; ≤ 0): the reach part
    /// [`crate::approach::Approach::term`] times `min(s·distance, 1)`.
    pub approach: f32,
}

impl FrameScore {
    /// The dense part of `reward`, without the goal bonus: `−s·d` plus the approach term.
    pub fn dense(&self, scale: f32) -> f32 {
        dense_reward(scale, self.distance) + self.approach
    }
}

/// What a frame's effector contributes to its score ([`RewardModel::frame_score`]).
#[derive(Debug, Clone, Copy)]
struct Hand {
    /// The approach term's reach part, before the fading factor.
    reach: f32,
    /// The fingers (released) and the hand (clear of the object) let the goal fire.
    released: bool,
    /// The share of the bonus they let through: 1 released and clear; with a graded
    /// release the fingers' opening short of it (`crate::approach::Grip::opening`); 0 with
    /// the hand not clear.
    share: f32,
}

/// Whether gate `g`, its object and target in `slots`, holds on row `row` of `batch` (never
/// without the slots or the batch's centres).
fn holds_on(
    g: &PlacementGate,
    slots: Option<(usize, usize)>,
    batch: &GraphBatch,
    row: usize,
) -> bool {
    slots.is_some_and(|(o, t)| g.holds(batch.centre(row, o), batch.centre(row, t)))
}

/// A frozen encoder, goal embedding and classifier on the inference device.
#[derive(Debug, Clone)]
pub struct RewardModel {
    pub scene: SceneSpec,
    pub activity: ActivityConfig,
    pub params: RewardParams,
    pub goal_embedding: Vec<f32>,
    encoder: GraphEncoder,
    classifier: GoalClassifier,
    device: Device,
    /// The same encoder and classifier on the hand-written CPU path (`score_fast`).
    fast_encoder: FastEncoder,
    fast_classifier: FastClassifier,
}

impl RewardModel {
    pub fn new(
        scene: SceneSpec,
        activity: ActivityConfig,
        params: RewardParams,
        goal_embedding: Vec<f32>,
        encoder: GraphEncoder,
        classifier: GoalClassifier,
        device: Device,
    ) -> Self {
        let fast_encoder = FastEncoder::new(&encoder, encoder.heads());
        let fast_classifier = FastClassifier::new(&classifier);
        Self {
            scene,
            activity,
            params,
            goal_embedding,
            encoder,
            classifier,
            device,
            fast_encoder,
            fast_classifier,
        }
    }

    pub fn fast_encoder(&self) -> &FastEncoder {
        &self.fast_encoder
    }

    pub fn fast_classifier(&self) -> &FastClassifier {
        &self.fast_classifier
    }

    pub fn encoder(&self) -> &GraphEncoder {
        &self.encoder
    }

    /// Embeddings `[B][D]` of a batch.
    pub fn embed(&self, batch: &GraphBatch) -> Vec<Vec<f32>> {
        if batch.len == 0 {
            return Vec::new();
        }
        let z = self
            .encoder
            .forward(GraphInput::from_batch(batch, &self.device))
            .embedding;
        let d = z.dims()[1];
        let flat = z.into_data().try_to_vec::<f32>().expect("f32 embeddings");
        flat.chunks(d).map(|c| c.to_vec()).collect()
    }

    /// One frame's score from its embedding, goal probability and approach term (both
    /// scoring paths). The term fades with the scaled goal distance `min(s·d, 1)` (about 1 at
    /// a demo's start, 0 at its goal), so that it pays for reaching while nothing has
    /// happened yet and never for where the effector is once the task is done (a gripper
    /// withdrawn after the release costs nothing). With a release gap the bonus needs the
    /// fingers released (graded: it grows with their opening, the goal needs them released);
    /// with a rest gate it shrinks with the episode's `motion` to its
    /// floor at `τ_r` (`crate::rest`). With a placement gate neither fires unless the frame
    /// is `placed` (`crate::placement`).
    fn frame_score(
        &self,
        z: &[f32],
        goal_prob: f32,
        hand: Hand,
        motion: f32,
        placed: bool,
    ) -> FrameScore {
        let distance = l2(z, &self.goal_embedding);
        let approach = hand.reach * (self.params.distance_scale * distance).clamp(0.0, 1.0);
        let classified = goal_prob >= self.params.goal_threshold && placed;
        let (share, at_rest) = self
            .params
            .rest
            .map_or((1.0, true), |g| (g.factor(motion), g.at_rest(motion)));
        let goal = classified && hand.released && at_rest;
        let reward = dense_reward(self.params.distance_scale, distance)
            + approach
            + if classified && hand.share > 0.0 {
                self.params.beta * share * hand.share
            } else {
                0.0
            };
        FrameScore {
            reward,
            distance,
            goal_prob,
            goal,
            placed,
            approach,
        }
    }

    /// Whether each row of `batch` passes the placement gate (always without one; never
    /// without the batch's slot centres, or where the frame lacks either object).
    fn placements<'b>(&'b self, batch: &'b GraphBatch) -> impl Iterator<Item = bool> + 'b {
        let gate = self
            .params
            .placement
            .as_ref()
            .map(|g| (g, self.gate_slots(g)));
        (0..batch.len).map(move |row| gate.is_none_or(|(g, slots)| holds_on(g, slots, batch, row)))
    }

    /// The slots of a gate's object and target (none when the scene lacks either).
    fn gate_slots(&self, g: &PlacementGate) -> Option<(usize, usize)> {
        self.scene.slot(&g.object).zip(self.scene.slot(&g.target))
    }

    /// What the effector gives each row of `batch`: the approach term's reach part (0
    /// without one; with a sequence, the current leg's, `crate::approach`), whether its
    /// fingers and the hand let the goal fire (always without a release gap and a least
    /// clearance) and the share of the bonus they let through.
    fn hands<'b>(&'b self, batch: &'b GraphBatch) -> impl Iterator<Item = Hand> + 'b {
        let (w, c) = (batch.reach_width, batch.clearance_width);
        let approach = self.params.approach.as_ref();
        let slot = approach.and_then(|a| Some((a, self.scene.slot(&a.object)?)));
        let term = slot.filter(|_| w > 0);
        // A bundle whose term has a least clearance always has a hand (`SceneSpec::hand`);
        // without its column the gate cannot be read, and no goal fires.
        let hand = slot.filter(|(a, _)| a.clearance.is_some());
        // A sequence's slots, resolved once per batch: each later leg's gate, each leg's object.
        let (gates, objects): (Vec<_>, Vec<_>) = term
            .filter(|(a, _)| !a.then.is_empty())
            .map(|(a, _)| {
                let gates = a.then.iter().map(|l| self.gate_slots(&l.after)).collect();
                let objects = (0..a.legs())
                    .map(|k| self.scene.slot(a.leg_object(k)))
                    .collect();
                (gates, objects)
            })
            .unwrap_or_default();
        (0..batch.len).map(move |row| {
            let gap = batch.gap[row];
            let clear = hand.is_none_or(|(a, slot)| {
                a.clears(if c > 0 {
                    batch.clearance[row * c + slot]
                } else {
                    f32::NAN
                })
            });
            Hand {
                reach: term.map_or(0.0, |(a, slot)| {
                    if a.then.is_empty() {
                        return a.term(batch.reach[row * w + slot], gap);
                    }
                    let leg = a.current_leg(|k, g| holds_on(g, gates[k], batch, row));
                    let at = objects[leg];
                    a.leg_term(leg, at.map_or(f32::NAN, |s| batch.reach[row * w + s]), gap)
                }),
                released: clear && approach.is_none_or(|a| a.released(gap)),
                share: if clear {
                    approach.map_or(1.0, |a| a.opening(gap))
                } else {
                    0.0
                },
            }
        })
    }

    /// Scores a batch in one forward pass.
    pub fn score(&self, batch: &GraphBatch) -> Vec<FrameScore> {
        if batch.len == 0 {
            return Vec::new();
        }
        let z = self
            .encoder
            .forward(GraphInput::from_batch(batch, &self.device))
            .embedding;
        let d = z.dims()[1];
        let probs = sigmoid(self.classifier.forward(z.clone()))
            .into_data()
            .try_to_vec::<f32>()
            .expect("f32 probs");
        let flat = z.into_data().try_to_vec::<f32>().expect("f32 embeddings");
        flat.chunks(d)
            .zip(probs)
            .zip(self.hands(batch))
            .zip(batch.motion.iter().zip(self.placements(batch)))
            .map(|(((z, goal_prob), h), (&m, p))| self.frame_score(z, goal_prob, h, m, p))
            .collect()
    }

    /// What [`Self::score`] computes, on the fast CPU path (single-threaded, no heap
    /// allocation once `scratch` and `out` have grown to the batch). `out` is cleared first.
    pub fn score_fast(
        &self,
        batch: &GraphBatch,
        scratch: &mut fast::Scratch,
        out: &mut Vec<FrameScore>,
    ) {
        out.clear();
        if batch.len == 0 {
            return;
        }
        let d = self.fast_encoder.embedding_dim();
        let (mut z, mut probs) = (
            std::mem::take(&mut scratch.z),
            std::mem::take(&mut scratch.probs),
        );
        z.resize(batch.len * d, 0.0);
        probs.resize(batch.len, 0.0);
        self.fast_encoder.embed(batch, scratch, &mut z);
        self.fast_classifier
            .probs(&z, batch.len, scratch, &mut probs);
        out.extend(
            z.chunks(d)
                .zip(&probs)
                .zip(self.hands(batch))
                .zip(batch.motion.iter().zip(self.placements(batch)))
                .map(|(((z, &goal_prob), h), (&m, p))| self.frame_score(z, goal_prob, h, m, p)),
        );
        scratch.z = z;
        scratch.probs = probs;
    }

    /// Scores of a whole episode (activity computed as the server would).
    pub fn score_episode(&self, ep: &crate::Episode) -> Vec<FrameScore> {
        self.score_trajectory(
            &ep.frames
                .iter()
                .map(|f| f.objects.as_slice())
                .collect::<Vec<_>>(),
        )
    }

    /// Embeddings of a whole trajectory (activity computed as the server would).
    pub fn embed_trajectory(&self, ep: &crate::Episode) -> Vec<Vec<f32>> {
        self.embed(
            &self.trajectory_batch(
                &ep.frames
                    .iter()
                    .map(|f| f.objects.as_slice())
                    .collect::<Vec<_>>(),
            ),
        )
    }

    /// Embeddings of a trajectory's frames (activity computed as the server would).
    pub fn embed_frames(&self, frames: &[&[ObjectBox]]) -> Vec<Vec<f32>> {
        self.embed(&self.trajectory_batch(frames))
    }

    /// Graphs of a whole trajectory, activity computed in order as the server would.
    fn trajectory_batch(&self, frames: &[&[ObjectBox]]) -> GraphBatch {
        let mut batch = GraphBatch::new(&self.scene);
        batch.push_trajectory(&self.scene, self.activity, frames);
        batch
    }

    /// Scores whole trajectories offline with the same activity code as the server.
    pub fn score_trajectory(&self, frames: &[&[ObjectBox]]) -> Vec<FrameScore> {
        self.score(&self.trajectory_batch(frames))
    }
}
