//! The goal bonus's rest gate: a task whose success needs the robot at rest (PickCube's
//! `is_robot_static`) is not done while the arm still moves, yet a single frame's graph
//! cannot show motion. So the episode tracks how far the robot's nodes move, and the bonus
//! shrinks with that motion:
//!
//! `m_t = max over the last REST_FRAMES frames of (max over robot nodes of ‖c_t − c_{t−1}‖)`,
//! `bonus = β · 1[σ(c) ≥ τ_c] · (f + (1 − f)·clamp(1 − m_t / τ_r, 0, 1))`,
//!
//! with `τ_r` fitted at training: the fastest the demos' final frames move (times a
//! margin), since the demos end where the simulator counts success, and `f` the floor: the
//! share paid at the goal however fast the arm moves (0 by default). A policy that hovers
//! at the goal earns a fraction of the bonus and holding still earns all of it. The
//! frame's goal flag needs `m_t < τ_r`. Off by default (the paper's reward); on in
//! StackCube's config, where SAC slid the released cube around on its target for the
//! bonus; on PickCube it cost goal recall and SAC on it did no better (BENCHMARKS).
//!
//! Robot nodes only: their boxes come from the arm's own kinematics, exact, where a
//! detector's centimetre jitter on the objects would swamp a per-frame measure of a few
//! millimetres (on PickCube's demos a robot link is the fastest node at every final frame
//! anyway). With noisy robot boxes the gate stays shut: the bonus fails safe, to never
//! paying.

use serde::{Deserialize, Serialize};

use crate::object::ObjectBox;

/// Frames the motion is the maximum over: the scene must hold still this long.
pub const REST_FRAMES: usize = 3;

/// Training settings of the gate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RestSettings {
    pub enabled: bool,
    /// `τ_r` is this multiple of the fastest motion of the demos' final frames.
    pub margin: f32,
    /// The bonus's share paid at the goal however fast the robot moves, in `[0, 1)`.
    pub floor: f32,
}

impl Default for RestSettings {
    fn default() -> Self {
        Self {
            enabled: false,
            margin: 1.0,
            floor: 0.0,
        }
    }
}

impl RestSettings {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.margin.is_finite() && self.margin > 0.0) {
            return Err(format!(
                "rest.margin must be finite and > 0 (got {})",
                self.margin
            ));
        }
        if !(0.0..1.0).contains(&self.floor) {
            return Err(format!("rest.floor must be in [0, 1) (got {})", self.floor));
        }
        Ok(())
    }
}

/// The fitted gate, stored in the bundle's reward parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RestGate {
    /// `τ_r`: the motion (scene units per frame) from which only the floor is paid.
    pub threshold: f32,
    /// `f`: the share paid however fast the robot moves.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub floor: f32,
}

fn is_zero(f: &f32) -> bool {
    *f == 0.0
}

impl RestGate {
    /// Whether motion `m` counts as at rest (`m < τ_r`; an unknown motion, NaN: a graph
    /// built without its episode, does).
    pub fn at_rest(&self, motion: f32) -> bool {
        motion.is_nan() || motion < self.threshold
    }

    /// The share of the bonus paid at motion `m`: 1 at rest, falling to the floor at `τ_r`.
    /// An unknown motion leaves the bonus whole.
    pub fn factor(&self, motion: f32) -> f32 {
        if motion.is_nan() {
            return 1.0;
        }
        self.floor + (1.0 - self.floor) * (1.0 - motion / self.threshold).clamp(0.0, 1.0)
    }

    /// `τ_r` from the motion at each demo's final frame: `settings.margin` times the
    /// fastest. None when no demo moves at its end (nothing to compare with).
    pub fn fit(
        final_motions: impl IntoIterator<Item = f32>,
        settings: &RestSettings,
    ) -> Option<Self> {
        let fastest = final_motions
            .into_iter()
            .filter(|m| m.is_finite())
            .fold(0.0f32, f32::max);
        (fastest > 0.0).then_some(Self {
            threshold: settings.margin * fastest,
            floor: settings.floor,
        })
    }
}

/// One episode's motion: the previous frame's centres by id and the last
/// [`REST_FRAMES`] per-frame motions. Buffers are reused from frame to frame.
#[derive(Debug, Clone, Default)]
pub struct SceneMotion {
    previous: Vec<(String, [f32; 3])>,
    recent: [f32; REST_FRAMES],
    seen: usize,
}

fn centre(o: &ObjectBox) -> [f32; 3] {
    let mut c = [0.0f32; 3];
    for (v, x) in c.iter_mut().zip(&o.center) {
        *v = *x;
    }
    c
}

impl SceneMotion {
    /// Feeds one frame: its fastest robot node's move since the previous frame (nodes
    /// matched by id; a node new to this frame has not moved).
    pub fn observe(&mut self, objects: &[ObjectBox]) {
        let robots = || objects.iter().filter(|o| o.robot);
        let mut fastest = 0.0f32;
        for (i, o) in robots().enumerate() {
            // Frames usually list their objects in the same order.
            let before = match self.previous.get(i) {
                Some((id, c)) if *id == o.id => Some(c),
                _ => self
                    .previous
                    .iter()
                    .find(|(id, _)| *id == o.id)
                    .map(|p| &p.1),
            };
            if let Some(b) = before {
                fastest = fastest.max(crate::geometry::l2(&centre(o), b));
            }
        }
        self.previous.truncate(robots().count());
        for (i, o) in robots().enumerate() {
            match self.previous.get_mut(i) {
                Some((id, c)) => {
                    id.clone_from(&o.id);
                    *c = centre(o);
                }
                None => self.previous.push((o.id.clone(), centre(o))),
            }
        }
        self.recent[self.seen % REST_FRAMES] = fastest;
        self.seen += 1;
    }

    /// `m_t` at the last of `frames` (a trajectory from its start).
    pub fn after<'a>(frames: impl IntoIterator<Item = &'a [ObjectBox]>) -> f32 {
        let mut m = Self::default();
        for objects in frames {
            m.observe(objects);
        }
        m.motion()
    }

    /// `m_t`: the fastest per-frame move over the last [`REST_FRAMES`] frames (0 before
    /// the second frame).
    pub fn motion(&self) -> f32 {
        self.recent[..self.seen.min(REST_FRAMES)]
            .iter()
            .copied()
            .fold(0.0, f32::max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(xs: &[(&str, f32)]) -> Vec<ObjectBox> {
        xs.iter()
            .map(|(id, x)| ObjectBox {
                id: (*id).into(),
                class: "c".into(),
                robot: id.starts_with("arm"),
                center: vec![*x, 0.0, 0.0],
                half_extents: vec![0.02; 3],
                orientation: vec![],
            })
            .collect()
    }

    #[test]
    fn motion_is_the_fastest_robot_node_over_the_last_frames() {
        let mut m = SceneMotion::default();
        let mut seen = vec![];
        // The arm moves 4 mm, then 1 mm, then stops; the cube (no robot node) jitters 1 cm
        // per frame, as a detector's centre would, and counts for nothing.
        for (t, arm) in [0.0, 0.004, 0.005, 0.005, 0.005, 0.005]
            .into_iter()
            .enumerate()
        {
            let cube = 0.1 + 0.01 * (t % 2) as f32;
            m.observe(&frame(&[
                ("cube", cube),
                ("arm_link", 0.3),
                ("arm_hand", arm),
            ]));
            seen.push(m.motion());
        }
        let want = [0.0, 0.004, 0.004, 0.004, 0.001, 0.0];
        for (s, w) in seen.iter().zip(want) {
            assert!((s - w).abs() < 1e-6, "{seen:?}");
        }
    }

    #[test]
    fn nodes_are_matched_by_id_whatever_their_order() {
        let mut m = SceneMotion::default();
        m.observe(&frame(&[("arm_a", 0.0), ("arm_b", 1.0)]));
        m.observe(&frame(&[
            ("arm_b", 1.0),
            ("cube", 3.0),
            ("arm_a", 0.002),
            ("arm_new", 5.0),
        ]));
        assert!((m.motion() - 0.002).abs() < 1e-6, "{}", m.motion());
    }

    #[test]
    fn the_bonus_share_falls_from_one_at_rest_to_the_floor_at_the_threshold() {
        let g = RestGate {
            threshold: 0.004,
            floor: 0.0,
        };
        assert_eq!(g.factor(0.0), 1.0);
        assert!((g.factor(0.001) - 0.75).abs() < 1e-6);
        assert_eq!(g.factor(0.004), 0.0);
        assert_eq!(g.factor(0.01), 0.0);
        assert_eq!(g.factor(f32::NAN), 1.0);
        assert!(g.at_rest(0.0039) && !g.at_rest(0.004) && g.at_rest(f32::NAN));
        let floored = RestGate { floor: 0.5, ..g };
        assert!((floored.factor(0.001) - 0.875).abs() < 1e-6);
        assert_eq!(floored.factor(0.01), 0.5);
    }

    #[test]
    fn the_threshold_is_the_margin_times_the_fastest_final_frame() {
        let settings = RestSettings {
            enabled: true,
            margin: 1.5,
            floor: 0.25,
        };
        let g = RestGate::fit([0.001, 0.003, f32::NAN, 0.002], &settings).unwrap();
        assert!((g.threshold - 0.0045).abs() < 1e-7 && g.floor == 0.25);
        assert_eq!(RestGate::fit([0.0, 0.0], &settings), None);
        assert!(RestSettings {
            floor: 1.0,
            ..settings
        }
        .validate()
        .is_err());
    }
}
