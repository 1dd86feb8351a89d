//! The goal bonus's rest gate: a task whose success needs the scene at rest (PickCube's
//! `is_robot_static`) is not done while the arm still moves, yet a single frame's graph
//! cannot show motion. So the episode tracks how far its nodes move, robot included, and
//! the bonus shrinks with that motion:
//!
//! `m_t = max over the last REST_FRAMES frames of (max over nodes of ‖c_t − c_{t−1}‖)`,
//! `bonus = β · 1[σ(c) ≥ τ_c] · clamp(1 − m_t / τ_r, 0, 1)`,
//!
//! with `τ_r` fitted at training: the fastest the demos' final frames move (times a
//! margin), since the demos end where the simulator counts success. A policy that hovers
//! at the goal earns a fraction of the bonus and holding still earns all of it. Off by
//! default (the paper's reward).
//!
//! The measure reads per-frame motion, which a detector's centimetre jitter swamps: with
//! noisy robot boxes the gate closes (the bonus fails safe, to never paying). Robot boxes
//! from the arm's own kinematics are exact.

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
}

impl Default for RestSettings {
    fn default() -> Self {
        Self {
            enabled: false,
            margin: 1.0,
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
        Ok(())
    }
}

/// The fitted gate, stored in the bundle's reward parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RestGate {
    /// `τ_r`: the motion (scene units per frame) at which the bonus is gone.
    pub threshold: f32,
}

impl RestGate {
    /// The share of the bonus paid at motion `m` (1 at rest, 0 from `τ_r` on). An unknown
    /// motion (NaN: a graph built without its episode) leaves the bonus whole.
    pub fn factor(&self, motion: f32) -> f32 {
        if motion.is_nan() {
            return 1.0;
        }
        (1.0 - motion / self.threshold).clamp(0.0, 1.0)
    }

    /// `τ_r` from the motion at each demo's final frame: `margin` times the fastest. None
    /// when no demo moves at its end (nothing to compare with).
    pub fn fit(final_motions: impl IntoIterator<Item = f32>, margin: f32) -> Option<Self> {
        let fastest = final_motions
            .into_iter()
            .filter(|m| m.is_finite())
            .fold(0.0f32, f32::max);
        (fastest > 0.0).then(|| Self {
            threshold: margin * fastest,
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
    /// Feeds one frame: its fastest node's move since the previous frame (nodes matched by
    /// id; a node new to this frame has not moved).
    pub fn observe(&mut self, objects: &[ObjectBox]) {
        let mut fastest = 0.0f32;
        for (i, o) in objects.iter().enumerate() {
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
        self.previous.truncate(objects.len());
        for (i, o) in objects.iter().enumerate() {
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
    fn motion_is_the_fastest_node_over_the_last_frames_robot_included() {
        let mut m = SceneMotion::default();
        let mut seen = vec![];
        // The cube is still; the arm moves 4 mm, then 1 mm, then stops.
        for arm in [0.0, 0.004, 0.005, 0.005, 0.005, 0.005] {
            m.observe(&frame(&[("cube", 0.1), ("arm_hand", arm)]));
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
        m.observe(&frame(&[("a", 0.0), ("b", 1.0)]));
        m.observe(&frame(&[("b", 1.0), ("a", 0.002), ("new", 5.0)]));
        assert!((m.motion() - 0.002).abs() < 1e-6, "{}", m.motion());
    }

    #[test]
    fn the_bonus_share_falls_from_one_at_rest_to_zero_at_the_threshold() {
        let g = RestGate { threshold: 0.004 };
        assert_eq!(g.factor(0.0), 1.0);
        assert!((g.factor(0.001) - 0.75).abs() < 1e-6);
        assert_eq!(g.factor(0.004), 0.0);
        assert_eq!(g.factor(0.01), 0.0);
        assert_eq!(g.factor(f32::NAN), 1.0);
    }

    #[test]
    fn the_threshold_is_the_margin_times_the_fastest_final_frame() {
        let g = RestGate::fit([0.001, 0.003, f32::NAN, 0.002], 1.5).unwrap();
        assert!((g.threshold - 0.0045).abs() < 1e-7);
        assert_eq!(RestGate::fit([0.0, 0.0], 1.0), None);
    }
}
