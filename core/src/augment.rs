//! Training-time views of demos (issue "a reward whose optimum is the task"): demos seen
//! through detection noise, and goal frames with the manipulated object displaced or
//! raised, which the goal classifier learns are not the goal. Seeded from the trainer's RNG.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::dataset::{Episode, ObjectBox};
use crate::noise::DetectionNoise;
use crate::reward::l2;

/// Every frame of `ep` seen through `noise` (its RNG stream named by the episode id).
pub fn noisy_frames(ep: &Episode, noise: &DetectionNoise) -> Vec<Vec<ObjectBox>> {
    noisy_views(
        ep.frames.iter().map(|f| f.objects.as_slice()),
        noise,
        &ep.id,
    )
}

/// Frames seen through `noise`, in order, drawing from its RNG stream `stream` (see
/// [`DetectionNoise::episode_rng`]): [`noisy_frames`] for frames that are not an episode's.
pub fn noisy_views<'f>(
    frames: impl IntoIterator<Item = &'f [ObjectBox]>,
    noise: &DetectionNoise,
    stream: &str,
) -> Vec<Vec<ObjectBox>> {
    let mut rng = noise.episode_rng(stream);
    frames
        .into_iter()
        .map(|f| {
            let mut objects = f.to_vec();
            noise.perturb(&mut objects, &mut rng);
            objects
        })
        .collect()
}

/// How far a displaced goal object moves (metres, or the dataset's unit).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Displacement {
    /// Horizontal distance, drawn uniformly from `[min, max]` in a uniform direction.
    pub min: f32,
    pub max: f32,
    /// 3D boxes: the new height is drawn uniformly between the object's lowest height in
    /// the demo (where it rested) and `lift` above its goal height, so the displaced object
    /// may sit on the table beside its target or hang in the air.
    pub lift: f32,
    /// Measure `[min, max]` from the nearest other object (see [`ring_offset`]) instead of
    /// from where the object ended: the displaced object ends that much *further* from its
    /// target than the demo left it, in a uniform direction around the target.
    pub away: bool,
}

/// Horizontal shift that puts `o` at `r + dist` from the nearest other non-robot object's
/// centre (`r`: its distance now), at `angle` around it; boxes more than 10× wider than `o`
/// (a table holds everything) are no neighbours. `None` when there is no neighbour.
///
/// Why: where the target is a region (PushCube's 10 cm disc, the cube left 9 cm from its
/// centre), a step of `dist` from the goal in a uniform direction may land inside the
/// region, a success labelled as a negative; measured from the target it never does.
pub fn ring_offset(
    objects: &[ObjectBox],
    o: &ObjectBox,
    angle: f32,
    dist: f32,
) -> Option<[f32; 2]> {
    let width = |b: &ObjectBox| b.half_extents[0].max(b.half_extents[1]);
    let from = |b: &ObjectBox| [o.center[0] - b.center[0], o.center[1] - b.center[1]];
    let norm = |v: [f32; 2]| v[0].hypot(v[1]);
    let (near, off) = objects
        .iter()
        .filter(|b| !b.robot && b.id != o.id && width(b) <= 10.0 * width(o))
        .map(|b| (b, from(b)))
        .min_by(|a, b| norm(a.1).total_cmp(&norm(b.1)))?;
    let r = norm(off) + dist;
    Some([
        near.center[0] + r * angle.cos() - o.center[0],
        near.center[1] + r * angle.sin() - o.center[1],
    ])
}

/// Non-robot objects of `ep` between `start` and `end` that moved by more than `min_move`:
/// the ones the demonstrator manipulated.
pub fn manipulated(ep: &Episode, start: usize, end: usize, min_move: f32) -> Vec<String> {
    let first = &ep.frames[start].objects;
    ep.frames[end]
        .objects
        .iter()
        .filter(|o| !o.robot)
        .filter(|o| {
            first
                .iter()
                .find(|f| f.id == o.id)
                .is_some_and(|f| l2(&f.center, &o.center) > min_move)
        })
        .map(|o| o.id.clone())
        .collect()
}

/// Frames `0..=end` of `ep` with object `id` shifted by one random offset from frame
/// `from` on: a goal arrangement with that object put somewhere else.
pub fn displaced(
    ep: &Episode,
    end: usize,
    from: usize,
    id: &str,
    how: Displacement,
    rng: &mut ChaCha8Rng,
) -> Vec<Vec<ObjectBox>> {
    let angle = rng.random::<f32>() * std::f32::consts::TAU;
    let dist = how.min + (how.max - how.min) * rng.random::<f32>();
    let goal = &ep.frames[end].objects;
    let shift = goal
        .iter()
        .find(|o| o.id == id)
        .filter(|_| how.away)
        .and_then(|o| ring_offset(goal, o, angle, dist))
        .unwrap_or([dist * angle.cos(), dist * angle.sin()]);
    let heights: Vec<f32> = ep.frames[..=end]
        .iter()
        .flat_map(|f| {
            f.objects
                .iter()
                .filter(|o| o.id == id)
                .filter_map(|o| o.center.get(2).copied())
        })
        .collect();
    let (lowest, goal_height) = (
        heights.iter().copied().fold(f32::INFINITY, f32::min),
        heights.last().copied().unwrap_or(0.0),
    );
    let height = lowest + rng.random::<f32>() * (goal_height + how.lift - lowest);
    edited(ep, end, from, id, |o| {
        o.center[0] += shift[0];
        o.center[1] += shift[1];
        if let Some(z) = o.center.get_mut(2) {
            *z = height;
        }
    })
}

/// Frames `0..=end` of `ep` with object `id` raised by `by` from frame `from` on: a goal
/// arrangement with that object held above where it rests. `None` for 2D boxes (no
/// height to raise).
pub fn raised(
    ep: &Episode,
    end: usize,
    from: usize,
    id: &str,
    by: f32,
) -> Option<Vec<Vec<ObjectBox>>> {
    let goal = ep.frames[end].objects.iter().find(|o| o.id == id)?;
    if goal.center.len() < 3 {
        return None;
    }
    Some(edited(ep, end, from, id, |o| o.center[2] += by))
}

/// Frames `0..=end` of `ep` with `edit` applied to object `id` from frame `from` on.
fn edited(
    ep: &Episode,
    end: usize,
    from: usize,
    id: &str,
    edit: impl Fn(&mut ObjectBox),
) -> Vec<Vec<ObjectBox>> {
    ep.frames[..=end]
        .iter()
        .enumerate()
        .map(|(t, f)| {
            let mut objects = f.objects.clone();
            if t >= from {
                objects.iter_mut().filter(|o| o.id == id).for_each(&edit);
            }
            objects
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;

    use super::*;
    use crate::dataset::DatasetFrame;

    fn episode(xs: &[f32]) -> Episode {
        let frames = xs
            .iter()
            .enumerate()
            .map(|(i, x)| DatasetFrame {
                episode: "e".into(),
                step: i as u64,
                objects: vec![
                    ObjectBox {
                        id: "a".into(),
                        class: "c".into(),
                        robot: false,
                        center: vec![*x, 0.0, 0.0],
                        half_extents: vec![0.1; 3],
                        orientation: vec![],
                    },
                    ObjectBox {
                        id: "b".into(),
                        class: "c".into(),
                        robot: false,
                        center: vec![1.0, 0.0, 0.0],
                        half_extents: vec![0.1; 3],
                        orientation: vec![],
                    },
                    ObjectBox {
                        id: "r".into(),
                        class: "r".into(),
                        robot: true,
                        center: vec![*x * 3.0, 0.0, 0.0],
                        half_extents: vec![0.1; 3],
                        orientation: vec![],
                    },
                ],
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
    fn manipulated_objects_are_the_ones_that_moved() {
        let ep = episode(&[0.0, 0.2, 0.5]);
        assert_eq!(manipulated(&ep, 0, 2, 0.02), vec!["a".to_string()]);
        assert!(manipulated(&ep, 0, 0, 0.02).is_empty());
    }

    #[test]
    fn displacement_moves_one_object_within_its_range_from_a_frame_on() {
        let ep = episode(&[0.0, 0.2, 0.5, 0.5]);
        let how = Displacement {
            min: 0.05,
            max: 0.15,
            lift: 0.1,
            away: false,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let out = displaced(&ep, 3, 2, "a", how, &mut rng);
        assert_eq!(out.len(), 4);
        assert_eq!(
            out[1], ep.frames[1].objects,
            "frames before `from` are untouched"
        );
        let (a, b) = (&out[3][0].center, &ep.frames[3].objects[0].center);
        let horizontal = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
        // Heights between the lowest (0: the episode's z) and the goal's + lift.
        assert!(
            (0.05..=0.15).contains(&horizontal) && (0.0..=0.1).contains(&a[2]),
            "{a:?}"
        );
        assert_eq!(
            out[2][0].center, out[3][0].center,
            "one offset for every displaced frame"
        );
        assert_eq!(out[3][1], ep.frames[3].objects[1], "other objects stay");
    }

    #[test]
    fn raising_lifts_one_object_in_place_from_a_frame_on() {
        let mut ep = episode(&[0.0, 0.2, 0.5, 0.5]);
        let out = raised(&ep, 3, 2, "a", 0.02).unwrap();
        assert_eq!(out.len(), 4);
        assert_eq!(
            out[1], ep.frames[1].objects,
            "frames before `from` are untouched"
        );
        for (got, was) in out.iter().zip(&ep.frames).skip(2) {
            let (a, b) = (&got[0].center, &was.objects[0].center);
            assert_eq!((a[0], a[1]), (b[0], b[1]), "no horizontal move");
            assert!((a[2] - b[2] - 0.02).abs() < 1e-7, "{a:?}");
            assert_eq!(got[1], was.objects[1], "other objects stay");
            assert_eq!(got[2], was.objects[2], "robots stay");
        }
        assert!(raised(&ep, 3, 2, "nobody", 0.02).is_none());
        for f in &mut ep.frames {
            for o in &mut f.objects {
                o.center.truncate(2);
            }
        }
        assert!(
            raised(&ep, 3, 2, "a", 0.02).is_none(),
            "2D boxes have no height"
        );
    }

    #[test]
    fn away_displacement_ends_further_from_the_nearest_neighbour_than_the_demo() {
        // a ends at x = 0.5, b sits at x = 1.0 (0.5 away): displaced, a ends 0.55..0.65
        // from b in whatever direction was drawn, never closer than the demo left it.
        let ep = episode(&[0.0, 0.2, 0.5, 0.5]);
        let goal = &ep.frames[3].objects;
        let how = Displacement {
            min: 0.05,
            max: 0.15,
            lift: 0.0,
            away: true,
        };
        let mut angles = Vec::new();
        for seed in 0..20 {
            let out = displaced(&ep, 3, 3, "a", how, &mut ChaCha8Rng::seed_from_u64(seed));
            let (a, b) = (&out[3][0].center, &goal[1].center);
            let r = (a[0] - b[0]).hypot(a[1] - b[1]);
            assert!((0.55 - 1e-5..=0.65 + 1e-5).contains(&r), "{a:?}: {r}");
            angles.push((a[1] - b[1]).atan2(a[0] - b[0]));
        }
        assert!(angles.iter().any(|t| t.abs() < 1.0) && angles.iter().any(|t| t.abs() > 2.0));
        // A box more than 10× wider (a table) is not a neighbour: no ring.
        let mut table = goal[1].clone();
        table.half_extents = vec![2.0; 3];
        assert_eq!(
            ring_offset(&[goal[0].clone(), table], &goal[0], 0.0, 0.1),
            None
        );
    }
}
