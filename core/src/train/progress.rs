//! The progress-ordering term of the encoder loss (`augment.encoder_progress`): over a
//! demo, a frame in which the manipulated objects are nearer their final place must embed
//! nearer the demo's goal frame, by a margin in proportion to how much nearer.
//!
//! Why: the displaced-goal hinge alone is met most cheaply by isolating the goal frames'
//! embedding from everything else, which flattens the reward's rise over a demo where the
//! object is lifted (StackCube, PickCube: Spearman 0.9 → 0). The boxes themselves say
//! how far along a demo is; this term keeps the embedding distance ordered by it.

use burn::tensor::{Device, Tensor, TensorData};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::Segment;
use crate::augment::manipulated;
use crate::config::TrainConfig;
use crate::dataset::ObjectBox;
use crate::model::{GraphEncoder, GraphInput};
use crate::reward::l2;
use crate::scene::GraphBatch;

/// How far the manipulated objects `moved` of `objects` are from where they are in `end`
/// (summed).
fn distance_left(objects: &[ObjectBox], end: &[ObjectBox], moved: &[String]) -> f32 {
    moved
        .iter()
        .filter_map(|id| {
            let now = objects.iter().find(|o| &o.id == id)?;
            let last = end.iter().find(|o| &o.id == id)?;
            Some(l2(&now.center, &last.center))
        })
        .sum()
}

/// A segment's frames' progress: 0 where the manipulated objects are furthest from where
/// they end (summed distance), 1 at the end; and that furthest distance (the unit).
pub(super) struct SegmentProgress {
    pub frames: Vec<f32>,
    pub most: f32,
    moved: Vec<String>,
}

/// Each segment's progress (`None` where nothing moved), computed once for the ordering
/// and for the displaced rows placed in it.
pub(super) fn segments_progress(segs: &[Segment], min_move: f32) -> Vec<Option<SegmentProgress>> {
    segs.iter()
        .map(|s| SegmentProgress::of(s, min_move))
        .collect()
}

/// Euclidean distance between the rows of two `[n, d]` embeddings, `[n, 1]` (with a floor
/// inside the root so that its gradient stays finite at 0).
pub(super) fn embedding_distance(a: Tensor<2>, b: Tensor<2>) -> Tensor<2> {
    (a - b).powf_scalar(2.0).sum_dim(1).add_scalar(1e-12).sqrt()
}

impl SegmentProgress {
    /// `None` when nothing moved.
    pub fn of(seg: &Segment, min_move: f32) -> Option<Self> {
        let ep = seg.episode;
        let moved = manipulated(ep, seg.start, seg.end, min_move);
        let end = &ep.frames[seg.end].objects;
        let left: Vec<f32> = (seg.start..=seg.end)
            .map(|t| distance_left(&ep.frames[t].objects, end, &moved))
            .collect();
        let most = left.iter().copied().fold(0.0f32, f32::max);
        (most > 0.0).then(|| Self {
            frames: left.iter().map(|d| 1.0 - d / most).collect(),
            most,
            moved,
        })
    }

    /// The progress of a copy of the segment's goal frame with objects moved (`objects`):
    /// that of a demo frame with them as far from their final place (below 0 when
    /// further than the demo ever was).
    pub fn of_goal_copy(&self, seg: &Segment, objects: &[ObjectBox]) -> f32 {
        let end = &seg.episode.frames[seg.end].objects;
        (1.0 - distance_left(objects, end, &self.moved) / self.most).max(-1.0)
    }
}

/// Displaced goal frames to place in the ordering (`augment.progress_displaced`): row `i`
/// of `graphs` is a copy of segment `segment[i]`'s goal frame with one manipulated object
/// moved, as far along as `progress[i]`.
pub(super) struct DisplacedRows {
    pub graphs: GraphBatch,
    pub segment: Vec<usize>,
    pub progress: Vec<f32>,
}

/// A frame of a pair: frame `t` of demo graphs `k`, or displaced row `r`.
#[derive(Clone, Copy)]
enum Frame {
    Demo(usize, usize),
    Displaced(usize),
}

/// The segments that moved an object, with their frames' progress.
pub(super) struct ProgressPairs<'p> {
    /// (index into the demo graphs, the segment, its progress, its displaced rows)
    segments: Vec<(usize, &'p Segment<'p>, SegmentProgress, Vec<usize>)>,
    displaced: Option<DisplacedRows>,
    batch: GraphBatch,
}

impl<'p> ProgressPairs<'p> {
    /// `None` when the term is off (then no RNG draw) or no segment moved an object.
    /// `progress`: [`segments_progress`] of `segs`.
    pub fn new(
        segs: &'p [Segment<'p>],
        progress: Vec<Option<SegmentProgress>>,
        cfg: &TrainConfig,
        batch: GraphBatch,
        displaced: Option<DisplacedRows>,
    ) -> Option<Self> {
        if cfg.augment.encoder_progress == 0 {
            return None;
        }
        let segments: Vec<_> = segs
            .iter()
            .zip(progress)
            .enumerate()
            .filter_map(|(k, (s, p))| {
                let p = p?;
                let rows = displaced.as_ref().map_or(vec![], |d| {
                    (0..d.segment.len())
                        .filter(|&r| d.segment[r] == k)
                        .collect()
                });
                Some((k, s, p, rows))
            })
            .collect();
        (!segments.is_empty()).then_some(Self {
            segments,
            displaced,
            batch,
        })
    }

    /// One pair (a, b) of segment `s`'s frames, b the further along, and the difference.
    /// Half the pairs of a segment with displaced rows take one of them.
    fn pair(&self, s: usize, rng: &mut ChaCha8Rng) -> (Frame, Frame, f32) {
        let (k, seg, progress, rows) = &self.segments[s];
        let n = progress.frames.len();
        let demo = |rng: &mut ChaCha8Rng| {
            let t = rng.random_range(0..n);
            (Frame::Demo(*k, seg.start + t), progress.frames[t])
        };
        let first = demo(rng);
        let second = match (&self.displaced, rows.is_empty()) {
            (Some(d), false) if rng.random::<bool>() => {
                let r = rows[rng.random_range(0..rows.len())];
                (Frame::Displaced(r), d.progress[r])
            }
            _ => demo(rng),
        };
        let (a, b) = if first.1 <= second.1 {
            (first, second)
        } else {
            (second, first)
        };
        (a.0, b.0, b.1 - a.1)
    }

    /// Hinge over `encoder_progress` random frame pairs (a, b) of one segment each, b the
    /// further along: (d(a, goal) − d(b, goal)) / unit ≥ margin × (progress b − progress a),
    /// the goal being another demo's goal frame and the unit the segment start's distance
    /// from it (not trained). `graphs[k]` are segment k's episode graphs.
    pub fn loss(
        &mut self,
        encoder: &GraphEncoder,
        graphs: &[&GraphBatch],
        cfg: &TrainConfig,
        rng: &mut ChaCha8Rng,
        dev: &Device,
    ) -> Tensor<1> {
        let k = cfg.augment.encoder_progress;
        let mut rows = [vec![], vec![], vec![], vec![]]; // goal, start, a, b
        let mut gain = Vec::with_capacity(k);
        for _ in 0..k {
            let s = rng.random_range(0..self.segments.len());
            let (a, b, g) = self.pair(s, rng);
            // Another demo's goal frame: the reward measures a fresh episode against the
            // demos' goals, not against its own end.
            let (goal_idx, goal_seg, ..) = &self.segments[rng.random_range(0..self.segments.len())];
            let (seg_idx, seg, ..) = &self.segments[s];
            rows[0].push(Frame::Demo(*goal_idx, goal_seg.end));
            rows[1].push(Frame::Demo(*seg_idx, seg.start));
            rows[2].push(a);
            rows[3].push(b);
            gain.push(g);
        }
        self.batch.clear();
        for r in &rows {
            for f in r {
                match *f {
                    Frame::Demo(k, t) => self.batch.extend_from(graphs[k], t),
                    Frame::Displaced(r) => {
                        let d = self.displaced.as_ref().expect("displaced rows");
                        self.batch.extend_from(&d.graphs, r);
                    }
                }
            }
        }
        let z = encoder
            .forward(GraphInput::from_batch(&self.batch, dev))
            .embedding;
        let [goal, start, a, b]: [Tensor<2>; 4] = z.chunk(4, 0).try_into().expect("4 chunks");
        let dist = embedding_distance;
        // In units of the start's distance, so that the term does not grow with the
        // embedding's scale.
        let unit = dist(start, goal.clone()).detach().clamp_min(1e-6);
        let gain = Tensor::<2>::from_data(TensorData::new(gain, [k, 1]), dev);
        let closer = (dist(a, goal.clone()) - dist(b, goal)) / unit;
        (gain.mul_scalar(cfg.augment.progress_margin) - closer)
            .clamp_min(0.0)
            .mean()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{DatasetFrame, Episode};

    fn cube(x: f32) -> ObjectBox {
        ObjectBox {
            id: "cube".into(),
            class: "cube".into(),
            robot: false,
            center: vec![x, 0.0, 0.02],
            half_extents: vec![0.02; 3],
            orientation: vec![],
        }
    }

    fn episode(xs: &[f32]) -> Episode {
        let frames = xs
            .iter()
            .enumerate()
            .map(|(i, x)| DatasetFrame {
                episode: "e".into(),
                step: i as u64,
                objects: vec![cube(*x)],
                stages: Default::default(),
                success: None,
            })
            .collect();
        Episode {
            id: "e".into(),
            source: Default::default(),
            frames,
            success: true,
        }
    }

    #[test]
    fn progress_runs_from_the_furthest_frame_to_the_end() {
        // The cube waits, is pushed 0.3 along x (overshooting a little) and comes back.
        let ep = episode(&[0.0, 0.0, 0.1, 0.2, 0.32, 0.3]);
        let seg = Segment::whole(&ep);
        let p = SegmentProgress::of(&seg, 0.02).expect("the cube moved");
        let want = [0.0, 0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0 - 0.02 / 0.3, 1.0];
        for (got, want) in p.frames.iter().zip(want) {
            assert!((got - want).abs() < 1e-5, "{:?}", p.frames);
        }
        // A goal copy with the cube 0.15 off its final place is as far along as a demo
        // frame with it 0.15 away; further than the demo ever was, below 0 (at most −1).
        assert!((p.of_goal_copy(&seg, &[cube(0.45)]) - 0.5).abs() < 1e-5);
        assert!((p.of_goal_copy(&seg, &[cube(0.75)]) + 0.5).abs() < 1e-5);
        assert_eq!(p.of_goal_copy(&seg, &[cube(5.0)]), -1.0);
        // Nothing moved: no progress to order by.
        assert!(SegmentProgress::of(&Segment::whole(&episode(&[0.1; 4])), 0.02).is_none());
    }
}
