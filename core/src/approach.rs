//! The approach term (beyond the paper; off by default): how far the robot's effector still
//! is from the object a stage moves first, as part of the dense reward.
//!
//! With the robot masked, every function of a frame's graph is constant until an object
//! moves, and in motion-planned PushCube/PickCube demos nothing moves for the first ~60 %
//! of the frames: the masked reward cannot rise while the arm reaches (BENCHMARKS, "what a
//! robot-masked reward can reach"). The term reads one robot node's box (the effector,
//! found in the demos) and one object's, never enters the graph, and is 0 once the
//! effector is as close as the demos' were when the object started to move:
//! `a = −w · clamp((d − d_contact) / (d_start − d_contact), 0, 1) · min(s·‖z − z_g‖, 1)` with
//! `d` the centre distance of the two boxes; the last factor (applied in `crate::reward`)
//! fades the term out as the task gets done, so a finished task is paid the same wherever
//! the effector went after it.
//!
//! With `grip` on, the effector is the midpoint of two robot nodes (a gripper's fingers,
//! found in the demos: ManiSkill3's own dense rewards measure from that point, the TCP) and
//! the term also pays for closing them on the object, since with the robot masked nothing
//! else does until the object lifts (BENCHMARKS, PickCube): with `r` the reach part above
//! (in [0, 1]) and `q = clamp(|g − g_closed| / (g_open − g_closed), 0, 1)` for the fingers'
//! centre gap `g`, `a = −w · (r + 1 − (1 − q)(1 − r)) / 2 · min(s·‖z − z_g‖, 1)`: a grip
//! counts only as far as the fingers are at the object, and fully closed on nothing (a
//! gap far below the object's width) counts as open.
//!
//! With `release` on as well, the grip also gates the goal bonus: a frame's goal needs the
//! fingers opened past half way from their closed gap to their gap at the demos' goal
//! frames. With the robot masked a cube held on its place looks like one put there, and
//! SAC's last StackCube subpolicy held cube A on B, grasped, for the bonus (BENCHMARKS).
//!
//! With `graded` as well, the bonus (not the goal) grows with the fingers' opening on the way
//! to the release gap, `β · clamp(|g − g_closed| / |g_release − g_closed|, 0, 1)`, as the rest
//! gate's share shrinks with motion: with the robot masked, a cube held on its place and one
//! let go score the same dense reward, and SAC's StackCube subpolicy held cube A on B,
//! grasped, for most of its episodes with nothing to say that opening is the way on
//! (BENCHMARKS, the fourth round).
//!
//! With `clearance` as well, the goal also needs the hand (the robot node found right above
//! the object at the demos' goal frames, `SceneSpec::hand`) clear of the object's top by
//! that fraction of the demos' median clearance there, wherever their footprints overlap:
//! released, at rest and on its place, a cube with the palm pressed down on it is no goal
//! (SAC's rest-gated StackCube subpolicy did that for the bonus, the hand box 0.7–2.7 cm
//! into cube A's where the demos' ends 1.6–2.4 cm above it; BENCHMARKS).
//!
//! With `sequence` on, the term follows every object the demos move, in the order they move
//! them (legs `0..n`, leg 0 the object above): leg `k > 0` is the current one once the
//! objects of legs `0..k` sit where the demos leave them when leg `k`'s object starts to
//! move (each a `crate::placement::PlacementGate`, with the placement settings' margin,
//! floor and frame), and with the current leg `i` and its reach part `r_i`,
//! `a = −w · ((n − 1 − i) + r_i) / n · min(s·‖z − z_g‖, 1)`. Each leg's start distance is the
//! effector's at the moment the previous leg's gate first holds, so the term is continuous
//! where the demos switch. Why: StackPyramid's demos place cube A beside B and then fetch C;
//! with A's term alone, the walk to C was charged as walking away from A, and on a fresh
//! success the reward gave back up to a third of its rise there (Spearman as low as 0.53;
//! BENCHMARKS, "StackPyramid: an approach per cube").

use serde::{Deserialize, Serialize};

use crate::geometry::l2;
use crate::object::ObjectBox;
use crate::placement::PlacementGate;

/// Training settings of the term.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ApproachSettings {
    /// Weight `w`, in units of the dense reward (about −1 at a demo's start); 0 = off.
    pub weight: f32,
    /// An object has started to move once its centre is this far (m) from where it was at
    /// the start of the segment.
    pub onset: f32,
    /// Measure from the fingers' midpoint and pay for closing them (module docs).
    pub grip: bool,
    /// The goal bonus needs the fingers released (module docs); needs `grip`.
    pub release: bool,
    /// The bonus grows with the fingers' opening up to the release gap (module docs); needs
    /// `release`.
    pub graded: bool,
    /// The goal bonus needs the hand clear of the object by this fraction (in [0, 1]) of the
    /// demos' clearance (module docs); needs `release`. None: off.
    pub clearance: Option<f32>,
    /// Follow every object the demos move, in order (module docs).
    pub sequence: bool,
}

impl Default for ApproachSettings {
    fn default() -> Self {
        Self {
            weight: 0.0,
            onset: 0.01,
            grip: false,
            release: false,
            graded: false,
            clearance: None,
            sequence: false,
        }
    }
}

impl ApproachSettings {
    pub fn enabled(&self) -> bool {
        self.weight > 0.0
    }

    pub fn validate(&self) -> Result<(), String> {
        if !(self.weight.is_finite() && self.weight >= 0.0) {
            return Err(format!(
                "approach.weight must be finite and >= 0 (got {})",
                self.weight
            ));
        }
        if !(self.onset.is_finite() && self.onset > 0.0) {
            return Err(format!(
                "approach.onset must be finite and > 0 (got {})",
                self.onset
            ));
        }
        if self.release && !self.grip {
            return Err("approach.release needs approach.grip (the fingers it reads)".into());
        }
        if self.graded && !self.release {
            return Err("approach.graded needs approach.release (it grades the release)".into());
        }
        if let Some(c) = self.clearance {
            if !(0.0..=1.0).contains(&c) {
                return Err(format!("approach.clearance must be in [0, 1] (got {c})"));
            }
            if !self.release {
                return Err(
                    "approach.clearance needs approach.release (it gates the released goal)".into(),
                );
            }
        }
        Ok(())
    }
}

/// One stage's term, stored in its reward parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Approach {
    /// The object the stage's demos move first (a non-robot id of the scene).
    pub object: String,
    /// Median effector–object centre distance when the object started to move (m).
    pub contact: f32,
    /// Median distance at the stage's segment starts (m); > `contact`.
    pub start: f32,
    /// `w`.
    pub weight: f32,
    /// The grip part; none: the reach part alone.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grip: Option<Grip>,
    /// The least clearance (m) of the hand above the object that lets the goal fire
    /// ([`Self::clears`]); none: the bonus ignores the hand.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clearance: Option<f32>,
    /// The later legs, in order ([`ApproachSettings::sequence`]); empty: this object alone.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub then: Vec<Leg>,
}

/// A later leg of the term: the object the demos move next, approached once the previous
/// legs' objects are placed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Leg {
    /// The object (a non-robot id of the scene).
    pub object: String,
    /// Median effector–object distance when it started to move (m).
    pub contact: f32,
    /// Median distance when `after` first held (m); > `contact`.
    pub start: f32,
    /// Where the previous leg's object sits when this one starts to move.
    pub after: PlacementGate,
}

/// The fingers' centre gaps (m) the grip part runs between.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Grip {
    /// Median gap at the stage's segment starts.
    pub open: f32,
    /// Median gap when the object started to move; `|open − closed|` > the onset.
    pub closed: f32,
    /// The goal's release gap: half way from `closed` to the median gap at the segments'
    /// last frames; a frame's goal needs the fingers at least that far from `closed`. None:
    /// the bonus ignores the fingers (off, or the demos end holding the object).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub release: Option<f32>,
    /// The bonus grows with the opening up to the release gap ([`Self::opening`]); the goal
    /// still needs it reached.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub graded: bool,
}

impl Grip {
    /// Whether a gap lets the goal fire: always without a release gap; a lost finger
    /// (`NaN`) never does.
    pub fn released(&self, gap: f32) -> bool {
        self.release
            .is_none_or(|r| (gap - self.closed).abs() >= (r - self.closed).abs())
    }

    /// The share of the bonus the fingers let through: 1 released ([`Self::released`]);
    /// short of it, graded, how far they opened from `closed` towards the release gap, else
    /// 0; a lost finger (`NaN`) 0.
    pub fn opening(&self, gap: f32) -> f32 {
        match self.release {
            _ if self.released(gap) => 1.0,
            Some(r) if self.graded && !gap.is_nan() => {
                ((gap - self.closed).abs() / (r - self.closed).abs()).min(1.0)
            }
            _ => 0.0,
        }
    }
}

impl Approach {
    /// The term for an effector–object distance and the fingers' gap (before the fading
    /// factor; the gap is read only with a grip part); an absent object or finger (`NaN`)
    /// costs all of `w`.
    pub fn term(&self, distance: f32, gap: f32) -> f32 {
        -self.weight * self.share(self.contact, self.start, distance, gap)
    }

    /// How much of `w` a leg with these distances charges, in [0, 1] (module docs).
    fn share(&self, contact: f32, start: f32, distance: f32, gap: f32) -> f32 {
        if distance.is_nan() {
            return 1.0;
        }
        let reach = ((distance - contact) / (start - contact)).clamp(0.0, 1.0);
        let Some(g) = self.grip else {
            return reach;
        };
        if gap.is_nan() {
            return 1.0;
        }
        let open = ((gap - g.closed).abs() / (g.open - g.closed).abs()).clamp(0.0, 1.0);
        (reach + 1.0 - (1.0 - open) * (1.0 - reach)) / 2.0
    }

    /// How many legs the term has (1 without a sequence).
    pub fn legs(&self) -> usize {
        1 + self.then.len()
    }

    /// The object leg `leg` approaches (0: [`Self::object`]).
    pub fn leg_object(&self, leg: usize) -> &str {
        match leg {
            0 => &self.object,
            k => &self.then[k - 1].object,
        }
    }

    /// The term with leg `leg` current, for the effector's distance to that leg's object
    /// and the fingers' gap (module docs); with one leg, [`Self::term`].
    pub fn leg_term(&self, leg: usize, distance: f32, gap: f32) -> f32 {
        if self.then.is_empty() {
            return self.term(distance, gap);
        }
        let n = self.legs();
        let leg = leg.min(n - 1);
        let (contact, start) = match leg.checked_sub(1) {
            None => (self.contact, self.start),
            Some(k) => (self.then[k].contact, self.then[k].start),
        };
        let ahead = (n - 1 - leg) as f32;
        -self.weight * (ahead + self.share(contact, start, distance, gap)) / n as f32
    }

    /// The current leg: how many of the later legs' gates hold, counted from the first
    /// (`holds` reads the gate of `then[k]` on the frame; module docs).
    pub fn current_leg(&self, mut holds: impl FnMut(usize, &PlacementGate) -> bool) -> usize {
        (self.then.iter().enumerate())
            .take_while(|(k, l)| holds(*k, &l.after))
            .count()
    }

    /// Whether the fingers' gap lets the goal fire ([`Grip::released`]; always without a grip).
    pub fn released(&self, gap: f32) -> bool {
        self.grip.is_none_or(|g| g.released(gap))
    }

    /// The bonus's share from the fingers' gap ([`Grip::opening`]; 1 without a grip).
    pub fn opening(&self, gap: f32) -> f32 {
        self.grip.map_or(1.0, |g| g.opening(gap))
    }

    /// Whether the hand's clearance above the object (`+∞` where their footprints do not
    /// overlap) lets the goal fire: always without a least clearance; an absent object or
    /// hand (`NaN`) never does.
    pub fn clears(&self, clearance: f32) -> bool {
        self.clearance.is_none_or(|c| clearance >= c)
    }
}

/// What the term measures from: one robot node, or the midpoint of a gripper's two.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Effector<'a> {
    Node(&'a str),
    Grip(&'a [String; 2]),
}

impl<'a> Effector<'a> {
    /// Where the effector is in a frame (a 2D centre padded with `z = 0`) and, with a grip,
    /// the fingers' centre gap (`NaN` for one node); `None` when the frame lacks a node.
    pub fn locate(&self, objects: &[ObjectBox]) -> Option<([f32; 3], f32)> {
        let node = |id: &str| objects.iter().find(|o| o.robot && o.id == id);
        match self {
            Effector::Node(id) => Some((padded(&node(id)?.center), f32::NAN)),
            Effector::Grip([a, b]) => {
                let (a, b) = (node(a)?, node(b)?);
                let (pa, pb) = (padded(&a.center), padded(&b.center));
                Some((
                    std::array::from_fn(|k| (pa[k] + pb[k]) / 2.0),
                    centre_distance(a, b),
                ))
            }
        }
    }

    /// The effector's distance to `object` and the gap of [`Self::locate`].
    pub fn measure(&self, objects: &[ObjectBox], object: &ObjectBox) -> Option<(f32, f32)> {
        let (at, gap) = self.locate(objects)?;
        Some((distance_from(&at, object), gap))
    }

    /// The robot node ids a frame must carry (no allocation: every served frame is checked).
    pub fn nodes(self) -> impl Iterator<Item = &'a str> {
        let (first, second) = match self {
            Effector::Node(id) => (id, None),
            Effector::Grip([a, b]) => (a.as_str(), Some(b.as_str())),
        };
        std::iter::once(first).chain(second)
    }
}

/// Centre distance from a point of [`Effector::locate`] to `object`: the one formula training
/// and serving share.
pub fn distance_from(at: &[f32; 3], object: &ObjectBox) -> f32 {
    l2(&at[..object.center.len()], &object.center)
}

/// A 2D or 3D centre as 3D (`z = 0` for 2D; distances are the same).
fn padded(c: &[f32]) -> [f32; 3] {
    std::array::from_fn(|k| c.get(k).copied().unwrap_or(0.0))
}

/// Centre distance of two boxes.
pub fn centre_distance(a: &ObjectBox, b: &ObjectBox) -> f32 {
    l2(&a.center, &b.center)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A reach-only term on `object`: contact 4 cm, start 24 cm, `w = 0.5`.
    fn reach_only(object: &str) -> Approach {
        Approach {
            object: object.into(),
            contact: 0.04,
            start: 0.24,
            weight: 0.5,
            grip: None,
            clearance: None,
            then: vec![],
        }
    }

    #[test]
    fn the_term_falls_from_minus_w_to_zero_between_start_and_contact() {
        let a = reach_only("cube");
        let nan = f32::NAN;
        assert_eq!(a.term(0.5, nan), -0.5);
        assert_eq!(a.term(0.24, nan), -0.5);
        assert!((a.term(0.14, nan) + 0.25).abs() < 1e-6);
        assert_eq!(a.term(0.04, 0.1), 0.0);
        assert_eq!(a.term(0.0, nan), 0.0);
        assert_eq!(a.term(nan, nan), -0.5);
    }

    #[test]
    fn a_sequence_charges_the_legs_ahead_and_the_current_ones_reach() {
        use crate::placement::PlacementGate;
        let gate = PlacementGate {
            object: "a".into(),
            target: "b".into(),
            offset: vec![0.05, 0.0],
            tolerance: vec![0.01, 0.003],
            planar: true,
        };
        let mut a = reach_only("a");
        // One leg: the term itself, bit for bit.
        for d in [0.5, 0.14, 0.04, f32::NAN] {
            assert_eq!(
                a.leg_term(0, d, f32::NAN).to_bits(),
                a.term(d, f32::NAN).to_bits()
            );
        }
        a.then.push(Leg {
            object: "c".into(),
            contact: 0.03,
            start: 0.13,
            after: gate,
        });
        assert_eq!((a.legs(), a.leg_object(0), a.leg_object(1)), (2, "a", "c"));
        let nan = f32::NAN;
        // Leg 0: all of w far from `a`, half at it (leg 1 still ahead).
        assert_eq!(a.leg_term(0, 0.3, nan), -0.5);
        assert!((a.leg_term(0, 0.04, nan) + 0.25).abs() < 1e-6);
        // Leg 1 starts where leg 0 ended and falls to 0 at `c`.
        assert!((a.leg_term(1, 0.13, nan) + 0.25).abs() < 1e-6);
        assert!((a.leg_term(1, 0.08, nan) + 0.125).abs() < 1e-6);
        assert_eq!(a.leg_term(1, 0.03, nan), 0.0);
        // A leg past the last is the last; a lost object costs its whole leg.
        assert_eq!(a.leg_term(5, 0.03, nan), 0.0);
        assert!((a.leg_term(1, nan, nan) + 0.25).abs() < 1e-6);
        // The current leg: how many gates hold, from the first.
        assert_eq!(a.current_leg(|_, _| false), 0);
        assert_eq!(a.current_leg(|_, g| g.object == "a"), 1);
    }

    #[test]
    fn the_grip_part_pays_for_closing_only_at_the_object() {
        let a = Approach {
            object: "cube".into(),
            contact: 0.02,
            start: 0.22,
            weight: 1.0,
            grip: Some(Grip {
                open: 0.106,
                closed: 0.064,
                release: None,
                graded: false,
            }),
            clearance: None,
            then: vec![],
        };
        // Far away: all of w, open or closed.
        assert_eq!(a.term(0.3, 0.106), -1.0);
        assert_eq!(a.term(0.3, 0.064), -1.0);
        // At the object: open costs half, closed on it nothing.
        assert!((a.term(0.02, 0.106) + 0.5).abs() < 1e-6);
        assert_eq!(a.term(0.02, 0.064), 0.0);
        // Closed on nothing (gap far below the object's width) counts as open.
        assert!((a.term(0.02, 0.0) + 0.5).abs() < 1e-6);
        // Half way there, half closed: reach 0.5, open 0.5 -> (0.5 + 1 - 0.25) / 2.
        assert!((a.term(0.12, 0.085) + 0.625).abs() < 1e-6);
        // A lost finger costs all of w.
        assert_eq!(a.term(0.02, f32::NAN), -1.0);
    }

    #[test]
    fn the_goal_needs_the_fingers_opened_past_the_release_gap() {
        let g = Grip {
            open: 0.106,
            closed: 0.064,
            release: Some(0.08),
            graded: false,
        };
        // Closed on the cube, or opening but short of half way: held.
        assert!(!g.released(0.064) && !g.released(0.079));
        // Opened past half way or wide open: released; a lost finger never is.
        assert!(g.released(0.08) && g.released(0.103));
        assert!(!g.released(f32::NAN));
        // Without a release gap the fingers never matter.
        let off = Grip { release: None, ..g };
        assert!(off.released(0.064) && off.released(f32::NAN));
    }

    #[test]
    fn a_graded_release_lets_the_bonus_grow_with_the_opening() {
        let g = Grip {
            open: 0.106,
            closed: 0.064,
            release: Some(0.08),
            graded: true,
        };
        // Closed on the cube nothing, half way to the release gap half, past it all; the
        // goal (`released`) still needs the gap reached.
        assert_eq!(g.opening(0.064), 0.0);
        assert!((g.opening(0.072) - 0.5).abs() < 1e-5 && !g.released(0.072));
        assert_eq!(g.opening(0.08), 1.0);
        assert_eq!(g.opening(0.103), 1.0);
        assert_eq!(g.opening(f32::NAN), 0.0);
        // Ungraded, the share is the goal's gate: none short of the gap.
        let step = Grip { graded: false, ..g };
        assert_eq!(step.opening(0.079), 0.0);
        assert_eq!(step.opening(0.08), 1.0);
        // Without a release gap the fingers never matter.
        let off = Grip { release: None, ..g };
        assert_eq!(off.opening(0.064), 1.0);
    }

    #[test]
    fn the_goal_needs_the_hand_clear_of_the_object() {
        let a = Approach {
            object: "cube".into(),
            contact: 0.02,
            start: 0.22,
            weight: 1.0,
            grip: None,
            clearance: Some(0.005),
            then: vec![],
        };
        // Pressed into the cube or short of the least clearance: no goal; clear of it, or
        // beside the cube (no shared footprint): the hand does not matter.
        assert!(!a.clears(-0.01) && !a.clears(0.004) && !a.clears(f32::NAN));
        assert!(a.clears(0.005) && a.clears(0.02) && a.clears(f32::INFINITY));
        let off = Approach {
            clearance: None,
            ..a
        };
        assert!(off.clears(-0.01) && off.clears(f32::NAN));
    }

    #[test]
    fn a_grip_effector_measures_from_the_fingers_midpoint() {
        let b = |id: &str, robot, c: [f32; 3]| ObjectBox {
            id: id.into(),
            class: "c".into(),
            robot,
            center: c.to_vec(),
            half_extents: vec![0.01; 3],
            orientation: vec![],
        };
        let objects = vec![
            b("l", true, [0.0, 0.05, 0.1]),
            b("r", true, [0.0, -0.05, 0.1]),
            b("cube", false, [0.0, 0.0, 0.0]),
        ];
        let fingers = ["l".to_string(), "r".to_string()];
        let (d, g) = Effector::Grip(&fingers)
            .measure(&objects, &objects[2])
            .unwrap();
        assert!((d - 0.1).abs() < 1e-6 && (g - 0.1).abs() < 1e-6);
        let (d, g) = Effector::Node("l").measure(&objects, &objects[2]).unwrap();
        assert!((d - 0.05f32.hypot(0.1)).abs() < 1e-6 && g.is_nan());
        assert!(Effector::Node("x").measure(&objects, &objects[2]).is_none());
    }

    #[test]
    fn bad_settings_name_the_field() {
        let bad = ApproachSettings {
            weight: -1.0,
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().contains("approach.weight"));
        let bad = ApproachSettings {
            weight: 1.0,
            onset: 0.0,
            grip: true,
            release: false,
            graded: false,
            clearance: None,
            sequence: false,
        };
        assert!(bad.validate().unwrap_err().contains("approach.onset"));
        let bad = ApproachSettings {
            weight: 1.0,
            release: true,
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().contains("approach.release"));
        let bad = ApproachSettings {
            weight: 1.0,
            grip: true,
            graded: true,
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().contains("approach.graded"));
        let bad = ApproachSettings {
            weight: 1.0,
            grip: true,
            clearance: Some(0.5),
            ..Default::default()
        };
        assert!(bad
            .validate()
            .unwrap_err()
            .contains("approach.clearance needs"));
        let bad = ApproachSettings {
            release: true,
            clearance: Some(1.5),
            ..bad
        };
        assert!(bad
            .validate()
            .unwrap_err()
            .contains("approach.clearance must"));
        assert!(ApproachSettings::default().validate().is_ok());
    }
}
