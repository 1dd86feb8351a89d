//! The goal's placement gate (beyond the paper; off by default): a frame's goal needs the
//! object a stage moves first to sit where the demos leave it, relative to its *target*,
//! the other object whose offset to it varies least over the demos' last frames (the
//! receptacle a charger is plugged into, the marker a cube is carried to, the cube another is
//! stacked on):
//!
//! `goal ⇐ |(c_object − c_target)_k − m_k| ≤ t_k` on every axis `k`,
//! `t_k = margin · max_demos |(c_object − c_target)_k − m_k| + floor`,
//!
//! with `m` the median offset at the demos' last frames. Offsets are on the world axes, or,
//! with `planar` on, the pair (horizontal distance, height difference): the last axis is up,
//! and a placement *beside* another object in any direction (StackPyramid's cube A next to
//! B, anywhere around it) has a steady planar offset where its world offset has none.
//!
//! Why: the frozen embedding does not resolve the last centimetre. On PlugCharger the
//! planner's failed insertions stop 1.4 cm short of plugged, the goal classifier scores them
//! 0.95–0.96 like a success, and `τ_c`, which must stay above every failure, fires on no
//! success (BENCHMARKS). The gate reads the two boxes the relation is about, as the graph's
//! relational edge does, and `τ_c` is chosen among the frames it lets through
//! (`crate::train`). A frame without either object never passes.

use serde::{Deserialize, Serialize};

use crate::metrics::median;
use crate::object::ObjectBox;

/// Training settings of the gate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlacementSettings {
    pub enabled: bool,
    /// Each axis's tolerance is this multiple of the demos' largest deviation there…
    pub margin: f32,
    /// …plus this (scene units: 3 mm by default), so that demos that all end alike do not
    /// leave a zero tolerance.
    pub floor: f32,
    /// Offsets as (horizontal distance, height difference) instead of per world axis.
    pub planar: bool,
}

impl Default for PlacementSettings {
    fn default() -> Self {
        Self {
            enabled: false,
            margin: 1.5,
            floor: 0.003,
            planar: false,
        }
    }
}

impl PlacementSettings {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.margin.is_finite() && self.margin >= 1.0) {
            return Err(format!(
                "placement.margin must be finite and >= 1 (got {})",
                self.margin
            ));
        }
        if !(self.floor.is_finite() && self.floor >= 0.0) {
            return Err(format!(
                "placement.floor must be finite and >= 0 (got {})",
                self.floor
            ));
        }
        Ok(())
    }
}

/// The fitted gate, stored in the bundle's reward parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlacementGate {
    /// The object the stage moves first.
    pub object: String,
    /// The object it is placed relative to.
    pub target: String,
    /// `m`: the median `c_object − c_target` at the demos' last frames, per axis (planar:
    /// horizontal distance and height difference).
    pub offset: Vec<f32>,
    /// `t`: how far from `m` each axis may be.
    pub tolerance: Vec<f32>,
    /// The offsets are planar ([`PlacementSettings::planar`]).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub planar: bool,
}

/// Entry `k` of the offset from `target` to `object`: `object_k − target_k`, or planar, the
/// distance over every axis but the last (`k = 0`) and the last axis's difference (`k = 1`).
fn relation(planar: bool, object: &[f32], target: &[f32], k: usize) -> f32 {
    let last = object.len() - 1;
    match (planar, k) {
        (false, _) => object[k] - target[k],
        (true, 0) => crate::geometry::l2(&object[..last], &target[..last]),
        (true, _) => object[last] - target[last],
    }
}

/// How many entries an offset has: one per axis, planar two.
pub fn offset_len(planar: bool, box_dim: usize) -> usize {
    if planar {
        2
    } else {
        box_dim
    }
}

impl PlacementGate {
    /// Whether an object at centre `object` sits where the demos leave it from a target at
    /// `target` (false when either is unknown, NaN).
    pub fn holds(&self, object: &[f32], target: &[f32]) -> bool {
        let dim = object.len();
        dim > 0
            && dim == target.len()
            && self.offset.len() == offset_len(self.planar, dim)
            && self
                .offset
                .iter()
                .zip(&self.tolerance)
                .enumerate()
                .all(|(k, (m, t))| (relation(self.planar, object, target, k) - m).abs() <= *t)
    }

    /// The gate from the demos' last frames and the object they move first: of the other
    /// non-robot objects every such frame carries, the target is the one whose offset's
    /// largest deviation from its median, summed over the axes, is least (ties: the first
    /// id in order). `None` without such a frame or such an object.
    pub fn fit<'a>(
        ends: impl IntoIterator<Item = &'a [ObjectBox]>,
        object: &str,
        settings: &PlacementSettings,
    ) -> Option<Self> {
        let mut frames = Vec::new();
        for end in ends {
            if let Some(o) = end.iter().find(|o| !o.robot && o.id == object) {
                frames.push((o, end));
            }
        }
        let &(first, first_end) = frames.first()?;
        let planar = settings.planar;
        let dim = offset_len(planar, first.center.len());
        let mut candidates: Vec<&str> = first_end
            .iter()
            .filter(|t| !t.robot && t.id != object)
            .map(|t| t.id.as_str())
            .filter(|id| {
                frames
                    .iter()
                    .all(|(_, end)| end.iter().any(|t| !t.robot && t.id == *id))
            })
            .collect();
        candidates.sort_unstable();
        candidates.dedup();
        let fitted = candidates.into_iter().map(|target| {
            let offsets: Vec<Vec<f32>> = frames
                .iter()
                .map(|(o, end)| {
                    let t = end.iter().find(|t| !t.robot && t.id == target).unwrap();
                    (0..dim)
                        .map(|k| relation(planar, &o.center, &t.center, k))
                        .collect()
                })
                .collect();
            let offset: Vec<f32> = (0..dim)
                .map(|k| median(offsets.iter().map(|d| d[k]).collect()))
                .collect();
            let spread: Vec<f32> = (0..dim)
                .map(|k| {
                    offsets
                        .iter()
                        .map(|d| (d[k] - offset[k]).abs())
                        .fold(0.0, f32::max)
                })
                .collect();
            (target, offset, spread)
        });
        let (target, offset, spread) = fitted.fold(None, |best, c| match best {
            Some(b) if total(&b) <= total(&c) => Some(b),
            _ => Some(c),
        })?;
        Some(Self {
            object: object.to_string(),
            target: target.to_string(),
            offset,
            tolerance: spread
                .iter()
                .map(|s| settings.margin * s + settings.floor)
                .collect(),
            planar,
        })
    }
}

fn total((_, _, spread): &(&str, Vec<f32>, Vec<f32>)) -> f32 {
    spread.iter().sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn node(id: &str, robot: bool, center: [f32; 3]) -> ObjectBox {
        ObjectBox {
            id: id.into(),
            class: id.into(),
            robot,
            center: center.to_vec(),
            half_extents: vec![0.02; 3],
            orientation: vec![],
        }
    }

    /// A cube stacked on `base` (4 cm above it, a few mm off in x), the table far below,
    /// a marker that wanders: the target is the base.
    fn end(base: [f32; 3], dx: f32, marker: [f32; 3]) -> Vec<ObjectBox> {
        vec![
            node("table", false, [0.0, 0.0, -0.5]),
            node("cube", false, [base[0] + dx, base[1], base[2] + 0.04]),
            node("base", false, base),
            node("marker", false, marker),
            node("hand", true, [base[0], base[1], base[2] + 0.1]),
        ]
    }

    #[test]
    fn the_target_is_the_object_the_placement_is_steadiest_against() {
        let ends = [
            end([0.1, 0.0, 0.02], 0.002, [0.3, 0.1, 0.0]),
            end([-0.1, 0.2, 0.02], -0.002, [0.0, -0.2, 0.0]),
            end([0.0, -0.1, 0.02], 0.0, [0.2, 0.2, 0.0]),
        ];
        let settings = PlacementSettings {
            enabled: true,
            ..Default::default()
        };
        let g = PlacementGate::fit(ends.iter().map(Vec::as_slice), "cube", &settings).unwrap();
        assert_eq!((g.object.as_str(), g.target.as_str()), ("cube", "base"));
        assert!(
            (g.offset[2] - 0.04).abs() < 1e-6 && g.offset[0].abs() < 1e-6,
            "{g:?}"
        );
        // x spread 2 mm → 1.5·2 + 3 mm; y and z do not vary → the floor.
        assert!((g.tolerance[0] - 0.006).abs() < 1e-6, "{g:?}");
        assert!((g.tolerance[1] - 0.003).abs() < 1e-6, "{g:?}");
        // On its base: holds; 1 cm short in height, or 1 cm off sideways: does not.
        let (base, on) = ([0.5, 0.5, 0.02], [0.504, 0.5, 0.06]);
        assert!(g.holds(&on, &base));
        assert!(!g.holds(&[0.5, 0.5, 0.07], &base));
        assert!(!g.holds(&[0.5, 0.51, 0.06], &base));
        assert!(!g.holds(&[f32::NAN, 0.5, 0.06], &base));
        assert!(!g.holds(&on, &base[..2]));
    }

    #[test]
    fn a_planar_gate_holds_beside_the_target_in_any_direction() {
        // Cube `a` set down 5 cm (±4 mm) from `base`, in a different direction each time.
        let ends: Vec<Vec<ObjectBox>> = [(0.0f32, 0.05), (2.0, 0.054), (4.0, 0.046)]
            .iter()
            .map(|&(angle, r)| {
                let base = [0.1, -0.1, 0.02];
                vec![
                    node("table", false, [0.0, 0.0, -0.5]),
                    node(
                        "a",
                        false,
                        [base[0] + r * angle.cos(), base[1] + r * angle.sin(), 0.02],
                    ),
                    node("base", false, base),
                ]
            })
            .collect();
        let settings = PlacementSettings {
            enabled: true,
            planar: true,
            ..Default::default()
        };
        let g = PlacementGate::fit(ends.iter().map(Vec::as_slice), "a", &settings).unwrap();
        assert_eq!((g.target.as_str(), g.planar), ("base", true));
        assert_eq!(g.offset.len(), 2);
        assert!(
            (g.offset[0] - 0.05).abs() < 1e-6 && g.offset[1].abs() < 1e-6,
            "{g:?}"
        );
        // 1.5 · 4 mm + 3 mm around 5 cm; the height the floor alone.
        assert!((g.tolerance[0] - 0.009).abs() < 1e-6, "{g:?}");
        let base = [0.0, 0.0, 0.02];
        assert!(g.holds(&[0.0, -0.055, 0.02], &base));
        assert!(g.holds(&[0.035, 0.035, 0.02], &base));
        // Too near, too far, or lifted: no.
        assert!(!g.holds(&[0.0, 0.03, 0.02], &base));
        assert!(!g.holds(&[0.07, 0.0, 0.02], &base));
        assert!(!g.holds(&[0.05, 0.0, 0.03], &base));
        // Per world axis, the same ends leave no steady offset: the tolerance spans them all.
        let world = PlacementGate::fit(
            ends.iter().map(Vec::as_slice),
            "a",
            &PlacementSettings {
                planar: false,
                ..settings
            },
        )
        .unwrap();
        assert!(world.tolerance[0] > 0.05, "{world:?}");
    }

    #[test]
    fn no_gate_without_the_object_or_another_one() {
        let s = PlacementSettings::default();
        let ends = [end([0.0; 3], 0.0, [0.0; 3])];
        assert!(PlacementGate::fit(ends.iter().map(Vec::as_slice), "lid", &s).is_none());
        let alone = [vec![
            node("cube", false, [0.0; 3]),
            node("hand", true, [0.0; 3]),
        ]];
        assert!(PlacementGate::fit(alone.iter().map(Vec::as_slice), "cube", &s).is_none());
    }

    #[test]
    fn bad_settings_name_the_field() {
        let bad = PlacementSettings {
            margin: 0.5,
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().contains("placement.margin"));
        let bad = PlacementSettings {
            floor: f32::NAN,
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().contains("placement.floor"));
        assert!(PlacementSettings::default().validate().is_ok());
    }
}
