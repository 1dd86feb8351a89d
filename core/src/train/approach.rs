//! Fitting the approach term (`crate::approach`) from the demos: which robot node is the
//! effector (or which two are the gripper's fingers), which object each stage moves first,
//! and the distances (and finger gaps) at its start and at the moment that object starts to
//! move; for the clearance gate, which robot node is the hand over the placed object and how
//! far above it the demos end.

use std::collections::BTreeMap;

use super::Segment;
use crate::approach::{centre_distance, Approach, ApproachSettings, Effector, Grip, Leg};
use crate::dataset::Episode;
use crate::geometry::clearance_above;
use crate::metrics::median;
use crate::object::ObjectBox;
use crate::placement::{PlacementGate, PlacementSettings};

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

/// The object most of `segments` move first (ties: the first id in order, as in [`fit`]);
/// `None` when no segment moves one.
pub(crate) fn moved_first(segments: &[Segment], onset: f32) -> Option<String> {
    let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
    for seg in segments {
        if let Some((t, i)) = first_motion(seg, onset) {
            *counts
                .entry(&seg.episode.frames[t].objects[i].id)
                .or_default() += 1;
        }
    }
    counts
        .into_iter()
        .max_by(|a, b| a.1.cmp(&b.1).then_with(|| b.0.cmp(a.0)))
        .map(|(id, _)| id.to_string())
}

/// The robot node closest (median over the demos) to the object that moves first, at the
/// moment it starts to move: the hand or a finger. `None` when no demo has a robot node or
/// a moving object.
pub(crate) fn fit_effector(demos: &[&Episode], onset: f32) -> Option<String> {
    nearest_robot_nodes(demos, onset).into_iter().next()
}

/// The two robot nodes closest to the object that moves first, at the moment it starts to
/// move: a gripper's fingers. `None` with fewer than two robot nodes or no moving object.
pub(crate) fn fit_grip(demos: &[&Episode], onset: f32) -> Option<[String; 2]> {
    let mut near = nearest_robot_nodes(demos, onset).into_iter();
    let (a, b) = (near.next()?, near.next()?);
    // In id order, so the bundle does not depend on which finger was nearer.
    Some(if a <= b { [a, b] } else { [b, a] })
}

/// Robot node ids by their median distance (over the demos) to the object that moves first,
/// at the moment it starts to move, nearest first; only nodes every counted demo has.
fn nearest_robot_nodes(demos: &[&Episode], onset: f32) -> Vec<String> {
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
    // Only nodes every counted demo has; ties go to the first id in order (a stable sort).
    let most = near.values().map(Vec::len).max().unwrap_or(0);
    let mut nodes: Vec<(&str, f32)> = near
        .into_iter()
        .filter(|(_, d)| d.len() == most)
        .map(|(id, d)| (id, median(d)))
        .collect();
    nodes.sort_by(|a, b| a.1.total_cmp(&b.1));
    nodes.into_iter().map(|(id, _)| id.to_string()).collect()
}

/// The hand: the robot node right above the object each demo moves first, at its last
/// frame: of the nodes whose footprint overlaps the object's there in at least half of the
/// demos, with a positive median clearance above its top, the one with the least. `None`
/// when no node is ever above it (2D boxes, or demos that end with nothing over the object).
pub(crate) fn fit_hand(demos: &[&Episode], onset: f32) -> Option<String> {
    let mut above: BTreeMap<&str, Vec<f32>> = BTreeMap::new();
    let mut counted = 0;
    for ep in demos.iter().filter(|e| !e.is_empty()) {
        let Some((t, i)) = first_motion(&Segment::whole(ep), onset) else {
            continue;
        };
        let id = &ep.frames[t].objects[i].id;
        let last = &ep.frames[ep.frames.len() - 1].objects;
        let Some(object) = last.iter().find(|o| !o.robot && &o.id == id) else {
            continue;
        };
        counted += 1;
        for r in last.iter().filter(|o| o.robot) {
            if let Some(c) = clearance_above(r, object) {
                above.entry(&r.id).or_default().push(c);
            }
        }
    }
    above
        .into_iter()
        .filter(|(_, c)| 2 * c.len() >= counted)
        .map(|(id, c)| (id, median(c)))
        .filter(|&(_, c)| c > 0.0)
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(id, _)| id.to_string())
}

/// One stage's term: the object most of its segments move first, and the median effector
/// distances to it (and finger gaps) at the segment starts and at its first motion. `None`
/// when no segment moves an object, or when the effector starts no further away than at
/// contact (a subtask that begins with the object in hand has nothing to approach). A grip
/// effector gets a grip part when the median gap changes by more than the onset, and with
/// `release` a release gap half way from the closed gap to the median gap at the segments'
/// last frames, when that differs from the closed gap by more than the onset too. With a
/// release gap, `settings.clearance` and a `hand`, the least clearance is that fraction of
/// the hand's median clearance above the object at the segments' last frames (where it is
/// over the object and the median is positive).
pub(crate) fn fit(
    segments: &[Segment],
    effector: Effector<'_>,
    hand: Option<&str>,
    settings: &ApproachSettings,
) -> Option<Approach> {
    // Per object: (distance, gap) at the segment start and at first motion, and the gap and
    // the hand's clearance at the segment's last frame (read only with `release` /
    // `clearance`, so a segment is never dropped for them).
    type Ends = ((f32, f32), (f32, f32), Option<f32>, Option<f32>);
    let mut firsts: BTreeMap<String, Vec<Ends>> = BTreeMap::new();
    for seg in segments {
        let Some((t, i)) = first_motion(seg, settings.onset) else {
            continue;
        };
        let object = &seg.episode.frames[t].objects[i];
        let measure = |objects: &[ObjectBox]| {
            let o = objects.iter().find(|o| o.id == object.id)?;
            effector.measure(objects, o)
        };
        let (Some(start), Some(contact)) = (
            measure(&seg.episode.frames[seg.start].objects),
            measure(&seg.episode.frames[t].objects),
        ) else {
            continue;
        };
        let last = settings
            .release
            .then(|| effector.locate(&seg.episode.frames[seg.end].objects))
            .flatten()
            .map(|(_, gap)| gap);
        let end = &seg.episode.frames[seg.end].objects;
        let clearance = settings
            .clearance
            .and(hand)
            .and_then(|h| end.iter().find(|o| o.robot && o.id == h))
            .zip(end.iter().find(|o| !o.robot && o.id == object.id))
            .and_then(|(h, o)| clearance_above(h, o));
        firsts
            .entry(object.id.clone())
            .or_default()
            .push((start, contact, last, clearance));
    }
    let (object, ends) = firsts
        .into_iter()
        .max_by(|a, b| a.1.len().cmp(&b.1.len()).then_with(|| b.0.cmp(&a.0)))?;
    let at = |f: fn(&Ends) -> f32| median(ends.iter().map(f).collect());
    let (start, contact) = (at(|e| e.0 .0), at(|e| e.1 .0));
    let grip = matches!(effector, Effector::Grip(_))
        .then(|| {
            let closed = at(|e| e.1 .1);
            let lasts: Vec<f32> = ends.iter().filter_map(|e| e.2).collect();
            let last = (!lasts.is_empty()).then(|| median(lasts));
            Grip {
                open: at(|e| e.0 .1),
                closed,
                release: last
                    .filter(|l| (l - closed).abs() > settings.onset)
                    .map(|l| (closed + l) / 2.0),
                graded: settings.graded,
            }
        })
        .filter(|g| (g.open - g.closed).abs() > settings.onset);
    let clearances: Vec<f32> = ends.iter().filter_map(|e| e.3).collect();
    let clearance = settings
        .clearance
        .filter(|_| grip.is_some_and(|g| g.release.is_some()) && !clearances.is_empty())
        .map(|f| (f, median(clearances)))
        .filter(|&(_, m)| m > 0.0)
        .map(|(f, m)| f * m);
    (start > contact + settings.onset).then_some(Approach {
        object,
        contact,
        start,
        weight: settings.weight,
        grip,
        clearance,
        then: Vec::new(),
    })
}

/// The non-robot object `id` of a frame.
fn non_robot<'e>(objects: &'e [ObjectBox], id: &str) -> Option<&'e ObjectBox> {
    objects.iter().find(|o| !o.robot && o.id == id)
}

/// The effector's distance to the non-robot object `id` in a frame (none without either).
fn reach(effector: Effector<'_>, objects: &[ObjectBox], id: &str) -> Option<f32> {
    effector
        .measure(objects, non_robot(objects, id)?)
        .map(|(d, _)| d)
}

/// The non-robot objects of `seg` the effector moves, in the order they first move (`onset`
/// from where they were at the segment's start; ties: id order), each with that frame. An
/// object is moved by the effector when none is nearer to it then: StackPyramid's cube B,
/// nudged by A as A is set down beside it, is not a leg of its own.
fn motion_order<'e>(
    seg: &Segment<'e>,
    effector: Effector<'_>,
    onset: f32,
) -> Vec<(usize, &'e str)> {
    let start = &seg.episode.frames[seg.start].objects;
    let mut order: Vec<(usize, &str)> = start
        .iter()
        .filter(|o| !o.robot)
        .filter_map(|s| {
            let moved = (seg.start..=seg.end).find(|&t| {
                non_robot(&seg.episode.frames[t].objects, &s.id)
                    .is_some_and(|o| centre_distance(o, s) >= onset)
            })?;
            let objects = &seg.episode.frames[moved].objects;
            let own = reach(effector, objects, &s.id)?;
            let nearest = objects
                .iter()
                .filter(|o| !o.robot && o.id != s.id)
                .filter_map(|o| reach(effector, objects, &o.id))
                .all(|d| d >= own);
            nearest.then_some((moved, s.id.as_str()))
        })
        .collect();
    order.sort_unstable();
    order
}

/// The term's later legs (`ApproachSettings::sequence`; `crate::approach` docs): the objects
/// the segments' effector moves after `first`, in the order most of them move them (ties:
/// the first in id order), each with the gate on the previous object at the frames where it
/// starts to move (`placement`'s margin, floor and frame), its median effector distance
/// there (contact) and where that gate first holds (start). Legs stop at the first that has
/// no gate or whose start is no further than contact.
pub(crate) fn fit_legs(
    segments: &[Segment],
    effector: Effector<'_>,
    first: &str,
    settings: &ApproachSettings,
    placement: &PlacementSettings,
) -> Vec<Leg> {
    let orders: Vec<Vec<(usize, &str)>> = segments
        .iter()
        .map(|s| motion_order(s, effector, settings.onset))
        .collect();
    let mut counts: BTreeMap<Vec<&str>, usize> = BTreeMap::new();
    for order in &orders {
        let ids: Vec<&str> = order.iter().map(|(_, id)| *id).collect();
        if ids.first() == Some(&first) {
            *counts.entry(ids).or_default() += 1;
        }
    }
    let Some((chosen, _)) = counts
        .into_iter()
        .max_by(|a, b| a.1.cmp(&b.1).then_with(|| b.0.cmp(&a.0)))
    else {
        return Vec::new();
    };
    let following: Vec<(&Segment, &Vec<(usize, &str)>)> = segments
        .iter()
        .zip(&orders)
        .filter(|(_, o)| o.iter().map(|(_, id)| *id).eq(chosen.iter().copied()))
        .collect();
    fn frame<'e>(seg: &Segment<'e>, t: usize) -> &'e [ObjectBox] {
        &seg.episode.frames[t].objects
    }
    fn centre<'e>(objects: &'e [ObjectBox], id: &str) -> Option<&'e [f32]> {
        non_robot(objects, id).map(|o| o.center.as_slice())
    }
    let mut legs = Vec::new();
    for k in 1..chosen.len() {
        let (previous, object) = (chosen[k - 1], chosen[k]);
        let onsets = following.iter().map(|(seg, o)| frame(seg, o[k].0));
        let Some(after) = PlacementGate::fit(onsets, previous, placement) else {
            break;
        };
        let measure = |objects: &[ObjectBox]| reach(effector, objects, object);
        let contacts: Vec<f32> = following
            .iter()
            .filter_map(|(seg, o)| measure(frame(seg, o[k].0)))
            .collect();
        let starts: Vec<f32> = following
            .iter()
            .filter_map(|(seg, o)| {
                let placed = (o[k - 1].0..=o[k].0).find(|&t| {
                    let objects = frame(seg, t);
                    centre(objects, previous)
                        .zip(centre(objects, &after.target))
                        .is_some_and(|(p, g)| after.holds(p, g))
                })?;
                measure(frame(seg, placed))
            })
            .collect();
        if contacts.is_empty() || starts.is_empty() {
            break;
        }
        let (contact, start) = (median(contacts), median(starts));
        if start <= contact + settings.onset {
            break;
        }
        legs.push(Leg {
            object: object.to_string(),
            contact,
            start,
            after,
        });
    }
    legs
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::DatasetFrame;

    fn node(id: &str, robot: bool, center: [f32; 3]) -> ObjectBox {
        ObjectBox {
            id: id.into(),
            class: id.into(),
            robot,
            center: center.to_vec(),
            half_extents: vec![0.01; 3],
            orientation: vec![],
        }
    }

    /// A pick: the open fingers (gap 0.1) come down from 0.3 above the cube (frames 0–9),
    /// close to the cube's width 0.06 (10–14), then lift it (15–19). The hand stays 0.1
    /// above the fingers' midpoint.
    fn pick() -> Episode {
        let frames = (0..20)
            .map(|t| {
                let tf = t as f32;
                let z = (0.3 - 0.03 * tf).max(0.0);
                let gap = if t < 10 {
                    0.1
                } else {
                    (0.1 - 0.01 * (tf - 9.0)).max(0.06)
                };
                let lift = (0.02 * (tf - 14.0)).max(0.0);
                DatasetFrame {
                    episode: "pick".into(),
                    step: t,
                    objects: vec![
                        node("cube", false, [0.0, 0.0, lift]),
                        node("hand", true, [0.0, 0.0, z + lift + 0.1]),
                        node("left", true, [0.0, gap / 2.0, z + lift]),
                        node("right", true, [0.0, -gap / 2.0, z + lift]),
                    ],
                    stages: Default::default(),
                    success: Some(true),
                }
            })
            .collect();
        Episode {
            id: "pick".into(),
            source: "demos.jsonl".into(),
            frames,
            success: true,
        }
    }

    #[test]
    fn the_fingers_are_found_and_the_grip_runs_from_open_to_the_objects_width() {
        let ep = pick();
        assert_eq!(fit_effector(&[&ep], 0.01).as_deref(), Some("left"));
        let fingers = fit_grip(&[&ep], 0.01).unwrap();
        assert_eq!(fingers, ["left".to_string(), "right".to_string()]);
        let settings = ApproachSettings {
            weight: 0.5,
            grip: true,
            ..Default::default()
        };
        let seg = [Segment::whole(&ep)];
        let a = fit(&seg, Effector::Grip(&fingers), None, &settings).unwrap();
        assert_eq!(a.object, "cube");
        // The midpoint sits on the cube's centre when it moves, 0.3 away at the start.
        assert!(
            a.contact.abs() < 1e-6 && (a.start - 0.3).abs() < 1e-6,
            "{a:?}"
        );
        let g = a.grip.unwrap();
        assert!(
            (g.open - 0.1).abs() < 1e-6 && (g.closed - 0.06).abs() < 1e-6,
            "{g:?}"
        );
        // A single-node effector has no grip part.
        let one = fit(&seg, Effector::Node("left"), None, &settings).unwrap();
        assert!(one.grip.is_none());
        // The pick ends holding the cube: no release gap, even when asked for.
        assert!(g.release.is_none());
        let release = ApproachSettings {
            release: true,
            ..settings
        };
        let held = fit(&seg, Effector::Grip(&fingers), None, &release).unwrap();
        assert_eq!(held.grip.unwrap().release, None);
    }

    #[test]
    fn a_place_that_ends_with_the_fingers_open_gets_a_release_gap_half_way() {
        // The pick, then the cube set back down and the fingers opened to 0.1 again.
        let mut ep = pick();
        let last = ep.frames.last().unwrap().clone();
        for k in 0..5 {
            let mut f = last.clone();
            f.step += 1 + k;
            let gap = 0.06 + 0.01 * (k + 1) as f32;
            for o in f.objects.iter_mut() {
                match o.id.as_str() {
                    "left" => o.center[1] = (gap / 2.0).min(0.05),
                    "right" => o.center[1] = -(gap / 2.0).min(0.05),
                    _ => {}
                }
            }
            ep.frames.push(f);
        }
        let fingers = fit_grip(&[&ep], 0.01).unwrap();
        let settings = ApproachSettings {
            weight: 0.5,
            grip: true,
            release: true,
            ..Default::default()
        };
        let a = fit(
            &[Segment::whole(&ep)],
            Effector::Grip(&fingers),
            None,
            &settings,
        )
        .unwrap();
        let g = a.grip.unwrap();
        assert!((g.release.unwrap() - 0.08).abs() < 1e-6, "{g:?}");
        assert!(!a.released(0.06) && a.released(0.1));
        assert!(!g.graded && a.opening(0.075) == 0.0);
        // Graded when asked: the same gap, the bonus's share grows towards it.
        let graded = ApproachSettings {
            graded: true,
            ..settings
        };
        let a = fit(
            &[Segment::whole(&ep)],
            Effector::Grip(&fingers),
            None,
            &graded,
        )
        .unwrap();
        assert!(a.grip.unwrap().graded && a.opening(0.075) > 0.0 && !a.released(0.075));
        // Off by default: the same demos, no gap.
        let off = ApproachSettings {
            release: false,
            ..settings
        };
        let a = fit(&[Segment::whole(&ep)], Effector::Grip(&fingers), None, &off).unwrap();
        assert!(a.grip.unwrap().release.is_none() && a.released(0.06));
    }

    #[test]
    fn the_hand_is_the_node_right_above_the_placed_object() {
        // The place above ends with the hand's box 0.08 above the cube's top and the open
        // fingers beside it (footprints apart): the hand is found, the least clearance is
        // the asked fraction of 0.08.
        let mut ep = pick();
        let last = ep.frames.last().unwrap().clone();
        let mut f = last.clone();
        f.step += 1;
        for o in f.objects.iter_mut() {
            match o.id.as_str() {
                "left" => o.center[1] = 0.05,
                "right" => o.center[1] = -0.05,
                _ => {}
            }
        }
        ep.frames.push(f);
        let hand = fit_hand(&[&ep], 0.01);
        assert_eq!(hand.as_deref(), Some("hand"));
        let fingers = fit_grip(&[&ep], 0.01).unwrap();
        let settings = ApproachSettings {
            weight: 0.5,
            grip: true,
            release: true,
            clearance: Some(0.5),
            ..Default::default()
        };
        let seg = [Segment::whole(&ep)];
        let a = fit(&seg, Effector::Grip(&fingers), hand.as_deref(), &settings).unwrap();
        assert!((a.clearance.unwrap() - 0.04).abs() < 1e-6, "{a:?}");
        assert!(!a.clears(0.0) && a.clears(0.05));
        // Off, or without a hand: no least clearance.
        let off = ApproachSettings {
            clearance: None,
            ..settings
        };
        assert!(fit(&seg, Effector::Grip(&fingers), hand.as_deref(), &off)
            .unwrap()
            .clearance
            .is_none());
        assert!(fit(&seg, Effector::Grip(&fingers), None, &settings)
            .unwrap()
            .clearance
            .is_none());
        // The pick alone ends holding the cube: no release gap, so no clearance either.
        let pick = pick();
        let held = fit(
            &[Segment::whole(&pick)],
            Effector::Grip(&fingers),
            Some("hand"),
            &settings,
        )
        .unwrap();
        assert!(held.clearance.is_none());
    }
}
