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

use serde::{Deserialize, Serialize};

use crate::geometry::l2;
use crate::object::ObjectBox;

/// Training settings of the term.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ApproachSettings {
    /// Weight `w`, in units of the dense reward (about −1 at a demo's start); 0 = off.
    pub weight: f32,
    /// An object has started to move once its centre is this far (m) from where it was at
    /// the start of the segment.
    pub onset: f32,
}

impl Default for ApproachSettings {
    fn default() -> Self {
        Self {
            weight: 0.0,
            onset: 0.01,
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
}

impl Approach {
    /// The reach part of the term for an effector–object distance (before the fading
    /// factor); an absent object (`NaN`) costs all of `w`.
    pub fn term(&self, distance: f32) -> f32 {
        if distance.is_nan() {
            return -self.weight;
        }
        let left = (distance - self.contact) / (self.start - self.contact);
        -self.weight * left.clamp(0.0, 1.0)
    }
}

/// Centre distance of two boxes.
pub fn centre_distance(a: &ObjectBox, b: &ObjectBox) -> f32 {
    l2(&a.center, &b.center)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_term_falls_from_minus_w_to_zero_between_start_and_contact() {
        let a = Approach {
            object: "cube".into(),
            contact: 0.04,
            start: 0.24,
            weight: 0.5,
        };
        assert_eq!(a.term(0.5), -0.5);
        assert_eq!(a.term(0.24), -0.5);
        assert!((a.term(0.14) + 0.25).abs() < 1e-6);
        assert_eq!(a.term(0.04), 0.0);
        assert_eq!(a.term(0.0), 0.0);
        assert_eq!(a.term(f32::NAN), -0.5);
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
        };
        assert!(bad.validate().unwrap_err().contains("approach.onset"));
        assert!(ApproachSettings::default().validate().is_ok());
    }
}
