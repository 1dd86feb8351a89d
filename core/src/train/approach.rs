//! Fitting the approach term (`crate::approach`) from the demos: which robot node is the
//! effector, which object each stage moves first, and the distances at its start and at
//! the moment that object starts to move.

use std::collections::BTreeMap;

use super::Segment;
use crate::approach::{centre_distance, Approach, ApproachSettings};
use crate::dataset::Episode;
use crate::object::ObjectBox;

/// The first frame of `seg` at which a non-robot object's centre is `onset` from where it
/// was at the segment's start, and the index of that object in the frame (the one that
/// moved furthest, when several cross together).
fn first_motion(seg: &Segment, onset: f32) -> Option<(usize, usize)> {
    let start = &seg.episode.frames[seg.start].objects;
    let from = |o: &ObjectBox| start.iter().find(|s| s.id == o.id && !s.robot);
    (seg.start..=seg.end).find_map(|t| {
        let objects = &seg.episode.frames[t].objects;
        objects
            .iter()
            .enumerate()
            .filter(|(_, o)| !o.robot)
            .filter_map(|(i, o)| Some((i, centre_distance(o, from(o)?))))
            .filter(|&(_, d)| d >= onset)
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(i, _)| (t, i))
    })
}

fn median(mut v: Vec<f32>) -> f32 {
    v.sort_by(f32::total_cmp);
    v[v.len() / 2]
}

/// The robot node closest (median over the demos) to the object that moves first, at the
/// moment it starts to move: the hand or a finger. `None` when no demo has a robot node or
/// a moving object.
pub(crate) fn fit_effector(demos: &[&Episode], onset: f32) -> Option<String> {
    let mut near: BTreeMap<&str, Vec<f32>> = BTreeMap::new();
    for ep in demos.iter().filter(|e| !e.is_empty()) {
        let Some((t, i)) = first_motion(&Segment::whole(ep), onset) else {
            continue;
        };
        let objects = &ep.frames[t].objects;
        for r in objects.iter().filter(|o| o.robot) {
            near.entry(&r.id)
                .or_default()
                .push(centre_distance(r, &objects[i]));
        }
    }
    // Only nodes every counted demo has; ties go to the first id in order.
    let most = near.values().map(Vec::len).max()?;
    near.into_iter()
        .filter(|(_, d)| d.len() == most)
        .map(|(id, d)| (id, median(d)))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(id, _)| id.to_string())
}

/// One stage's term: the object most of its segments move first, and the median effector
/// distances to it at the segment starts and at its first motion. `None` when no segment
/// moves an object, or when the effector starts no further away than at contact (a
/// subtask that begins with the object in hand has nothing to approach).
pub(crate) fn fit(
    segments: &[Segment],
    effector: &str,
    settings: &ApproachSettings,
) -> Option<Approach> {
    let mut firsts: BTreeMap<String, Vec<(f32, f32)>> = BTreeMap::new();
    for seg in segments {
        let Some((t, i)) = first_motion(seg, settings.onset) else {
            continue;
        };
        let object = &seg.episode.frames[t].objects[i];
        let dist = |objects: &[ObjectBox]| {
            let e = objects.iter().find(|o| o.robot && o.id == effector)?;
            let o = objects.iter().find(|o| o.id == object.id)?;
            Some(centre_distance(e, o))
        };
        let (Some(start), Some(contact)) = (
            dist(&seg.episode.frames[seg.start].objects),
            dist(&seg.episode.frames[t].objects),
        ) else {
            continue;
        };
        firsts
            .entry(object.id.clone())
            .or_default()
            .push((start, contact));
    }
    let (object, pairs) = firsts
        .into_iter()
        .max_by(|a, b| a.1.len().cmp(&b.1.len()).then_with(|| b.0.cmp(&a.0)))?;
    let start = median(pairs.iter().map(|p| p.0).collect());
    let contact = median(pairs.iter().map(|p| p.1).collect());
    (start > contact + settings.onset).then_some(Approach {
        object,
        contact,
        start,
        weight: settings.weight,
    })
}
