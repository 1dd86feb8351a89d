//! Scene graphs: validation of detected objects and their padded graph features (DESIGN 2.1–2.2).
//!
//! A frame becomes a fully connected graph over its objects. Node features are a class id
//! (embedded by the encoder) and the box `[c, h]` normalised by the task's workspace; edge
//! features are the centre distance and the surface gap of the two boxes. Robot nodes are
//! masked (features zeroed, no edges, pooling weight 0).

use std::collections::{HashMap, HashSet};
use std::fmt;

use serde::{Deserialize, Serialize};

use crate::dataset::ObjectBox;

/// Edge features per ordered pair: centre distance, surface gap.
pub const EDGE_FEATURES: usize = 2;

/// A frame's problem, naming the offending field (`objects[3].center[1]`).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub struct FieldError {
    pub field: String,
    pub reason: String,
}

impl fmt::Display for FieldError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.field, self.reason)
    }
}

impl FieldError {
    pub fn new(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self { field: field.into(), reason: reason.into() }
    }
}

/// Structural checks every frame must pass, with or without a model: ids, classes, finite
/// boxes of one dimension (2 or 3), non-negative extents. Returns the box dimension
/// (`None` for a frame with no objects).
pub fn validate_objects(objects: &[ObjectBox], expected_dim: Option<usize>) -> Result<Option<usize>, FieldError> {
    let mut dim = expected_dim;
    // Served frames are small: a quadratic scan finds duplicates without allocating.
    let mut ids = (objects.len() > 64).then(|| HashSet::with_capacity(objects.len()));
    for (i, o) in objects.iter().enumerate() {
        let f = |name: &str| format!("objects[{i}].{name}");
        if o.id.is_empty() {
            return Err(FieldError::new(f("id"), "empty id"));
        }
        let duplicate = match ids.as_mut() {
            Some(ids) => !ids.insert(o.id.as_str()),
            None => objects[..i].iter().any(|p| p.id == o.id),
        };
        if duplicate {
            return Err(FieldError::new(f("id"), format!("duplicate id '{}'", clip(&o.id))));
        }
        if o.class.is_empty() {
            return Err(FieldError::new(f("class"), "empty class"));
        }
        let n = o.center.len();
        if n != 2 && n != 3 {
            return Err(FieldError::new(f("center"), format!("{n} coordinates; boxes are 2D or 3D")));
        }
        if o.half_extents.len() != n {
            return Err(FieldError::new(
                f("half_extents"),
                format!("{} values for a {n}D center", o.half_extents.len()),
            ));
        }
        match dim {
            Some(d) if d != n => {
                return Err(FieldError::new(f("center"), format!("{n}D box in a {d}D dataset")));
            }
            _ => dim = Some(n),
        }
        for (k, v) in o.center.iter().enumerate() {
            if !v.is_finite() {
                return Err(FieldError::new(format!("objects[{i}].center[{k}]"), format!("not finite ({v})")));
            }
        }
        for (k, v) in o.half_extents.iter().enumerate() {
            if !v.is_finite() || *v < 0.0 {
                return Err(FieldError::new(
                    format!("objects[{i}].half_extents[{k}]"),
                    format!("must be finite and >= 0 (got {v})"),
                ));
            }
        }
    }
    Ok(if objects.is_empty() { expected_dim } else { dim })
}

/// Largest coordinate or half extent a served frame may carry (metres; scenes are a few m).
pub const MAX_COORDINATE: f32 = 1e4;

/// A user-supplied string as quoted back in an error: at most 64 characters.
pub fn clip(s: &str) -> String {
    match s.char_indices().nth(64) {
        Some((i, _)) => format!("{}… ({} bytes)", &s[..i], s.len()),
        None => s.to_string(),
    }
}

/// What a task's graphs look like: stored in the bundle, fixed for the task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneSpec {
    pub box_dim: usize,
    /// Class vocabulary (robot classes included); index = class id.
    pub classes: Vec<String>,
    /// Non-robot object ids in a stable order: the decoder's reconstruction slots.
    pub slots: Vec<String>,
    /// Padded node count; frames with more objects are refused.
    pub max_objects: usize,
    /// Workspace normalisation: `c' = (c - origin) / scale`, `h' = h / scale`.
    pub origin: Vec<f32>,
    pub scale: f32,
    #[serde(skip)]
    class_index: HashMap<String, usize>,
    #[serde(skip)]
    slot_index: HashMap<String, usize>,
}

impl SceneSpec {
    pub fn new(box_dim: usize, classes: Vec<String>, slots: Vec<String>, max_objects: usize, origin: Vec<f32>, scale: f32) -> Self {
        let mut s = Self { box_dim, classes, slots, max_objects, origin, scale, class_index: HashMap::new(), slot_index: HashMap::new() };
        s.reindex();
        s
    }

    /// Rebuilds the lookup tables (after deserialising).
    pub fn reindex(&mut self) {
        self.class_index = self.classes.iter().enumerate().map(|(i, c)| (c.clone(), i)).collect();
        self.slot_index = self.slots.iter().enumerate().map(|(i, c)| (c.clone(), i)).collect();
    }

    /// Derives the spec from training frames: vocabulary, slots, node budget, workspace.
    pub fn fit<'a>(box_dim: usize, frames: impl Iterator<Item = &'a [ObjectBox]>) -> Self {
        let mut classes: Vec<String> = Vec::new();
        let mut slots: Vec<String> = Vec::new();
        let mut max_objects = 1;
        let mut lo = vec![f32::INFINITY; box_dim];
        let mut hi = vec![f32::NEG_INFINITY; box_dim];
        for objects in frames {
            max_objects = max_objects.max(objects.len());
            for o in objects {
                if !classes.contains(&o.class) {
                    classes.push(o.class.clone());
                }
                if !o.robot && !slots.contains(&o.id) {
                    slots.push(o.id.clone());
                }
                for d in 0..box_dim {
                    lo[d] = lo[d].min(o.center[d] - o.half_extents[d]);
                    hi[d] = hi[d].max(o.center[d] + o.half_extents[d]);
                }
            }
        }
        classes.sort();
        let origin: Vec<f32> = (0..box_dim).map(|d| if lo[d].is_finite() { 0.5 * (lo[d] + hi[d]) } else { 0.0 }).collect();
        let scale = (0..box_dim)
            .map(|d| if lo[d].is_finite() { 0.5 * (hi[d] - lo[d]) } else { 0.0 })
            .fold(0.0f32, f32::max)
            .max(1e-6);
        Self::new(box_dim, classes, slots, max_objects, origin, scale)
    }

    pub fn class_id(&self, class: &str) -> Option<usize> {
        self.class_index.get(class).copied()
    }

    pub fn slot(&self, id: &str) -> Option<usize> {
        self.slot_index.get(id).copied()
    }

    /// Everything a served frame must satisfy for this task.
    pub fn check(&self, objects: &[ObjectBox]) -> Result<(), FieldError> {
        self.check_structure(objects)?;
        // Finite but absurd coordinates would overflow the normalised features to NaN.
        for (i, o) in objects.iter().enumerate() {
            for (name, vals) in [("center", &o.center), ("half_extents", &o.half_extents)] {
                if let Some(k) = vals.iter().position(|v| v.abs() > MAX_COORDINATE) {
                    return Err(FieldError::new(
                        format!("objects[{i}].{name}[{k}]"),
                        format!("{} is out of range (|value| <= {MAX_COORDINATE} m)", vals[k]),
                    ));
                }
            }
        }
        Ok(())
    }

    fn check_structure(&self, objects: &[ObjectBox]) -> Result<(), FieldError> {
        if objects.len() > self.max_objects {
            return Err(FieldError::new(
                "objects",
                format!("{} objects, the model takes at most {}", objects.len(), self.max_objects),
            ));
        }
        validate_objects(objects, Some(self.box_dim))?;
        for (i, o) in objects.iter().enumerate() {
            if self.class_id(&o.class).is_none() {
                return Err(FieldError::new(
                    format!("objects[{i}].class"),
                    format!("unknown class '{}' (vocabulary: {})", clip(&o.class), self.classes.join(", ")),
                ));
            }
        }
        Ok(())
    }

    /// Node geometry width: `[c, h]`.
    pub fn geometry_width(&self) -> usize {
        2 * self.box_dim
    }
}

/// Padded graph features of a batch of frames, flat and row-major, ready to become tensors.
/// Buffers are kept across batches (`clear` keeps capacity).
#[derive(Debug, Clone, Default)]
pub struct GraphBatch {
    pub len: usize,
    pub nodes: usize,
    pub box_dim: usize,
    /// `[B, N]` class ids (0 on padding).
    pub class_ids: Vec<i64>,
    /// `[B, N, 2·dim]` normalised `[c, h]`, zero on robot and padding nodes.
    pub geometry: Vec<f32>,
    /// `[B, N, N, 2]` centre distance and surface gap, zero on masked pairs.
    pub edges: Vec<f32>,
    /// `[B, N]` 1 for a real non-robot node.
    pub node_mask: Vec<f32>,
    /// `[B, N]` pooling weight `(1 + (α−1)·active)·(1 − robot)`.
    pub pool_weight: Vec<f32>,
    /// `[B, N]` reconstruction slot of the node, −1 when it has none.
    pub slots: Vec<i64>,
}

impl GraphBatch {
    pub fn new(spec: &SceneSpec) -> Self {
        Self { nodes: spec.max_objects, box_dim: spec.box_dim, ..Default::default() }
    }

    pub fn clear(&mut self) {
        self.len = 0;
        self.class_ids.clear();
        self.geometry.clear();
        self.edges.clear();
        self.node_mask.clear();
        self.pool_weight.clear();
        self.slots.clear();
    }

    /// Appends one checked frame (`spec.check` passed). `active[i]` is object i's activity.
    pub fn push(&mut self, spec: &SceneSpec, objects: &[ObjectBox], active: &[bool], alpha: f32) {
        debug_assert!(objects.len() <= self.nodes && active.len() == objects.len());
        let (n, d, g) = (self.nodes, spec.box_dim, spec.geometry_width());
        let inv = 1.0 / spec.scale;
        let base_geo = self.geometry.len();
        let base_node = self.node_mask.len();
        self.class_ids.resize(base_node + n, 0);
        self.node_mask.resize(base_node + n, 0.0);
        self.pool_weight.resize(base_node + n, 0.0);
        self.slots.resize(base_node + n, -1);
        self.geometry.resize(base_geo + n * g, 0.0);
        for (i, o) in objects.iter().enumerate() {
            self.class_ids[base_node + i] = spec.class_id(&o.class).unwrap_or(0) as i64;
            if o.robot {
                continue; // masked: zero features, no edges, zero weight
            }
            self.node_mask[base_node + i] = 1.0;
            self.pool_weight[base_node + i] = if active[i] { alpha } else { 1.0 };
            self.slots[base_node + i] = spec.slot(&o.id).map_or(-1, |s| s as i64);
            let row = &mut self.geometry[base_geo + i * g..base_geo + (i + 1) * g];
            for k in 0..d {
                row[k] = (o.center[k] - spec.origin[k]) * inv;
                row[d + k] = o.half_extents[k] * inv;
            }
        }
        let base_edge = self.edges.len();
        self.edges.resize(base_edge + n * n * EDGE_FEATURES, 0.0);
        for (i, a) in objects.iter().enumerate() {
            if a.robot {
                continue;
            }
            for (j, b) in objects.iter().enumerate() {
                if i == j || b.robot {
                    continue;
                }
                let (dist, gap) = box_distances(a, b);
                let e = base_edge + (i * n + j) * EDGE_FEATURES;
                self.edges[e] = dist * inv;
                self.edges[e + 1] = gap * inv;
            }
        }
        self.len += 1;
    }
}

impl GraphBatch {
    /// Appends row `row` of `other` (same spec).
    pub fn extend_from(&mut self, other: &GraphBatch, row: usize) {
        let (n, g) = (other.nodes, 2 * other.box_dim);
        let e = n * n * EDGE_FEATURES;
        self.class_ids.extend_from_slice(&other.class_ids[row * n..(row + 1) * n]);
        self.node_mask.extend_from_slice(&other.node_mask[row * n..(row + 1) * n]);
        self.pool_weight.extend_from_slice(&other.pool_weight[row * n..(row + 1) * n]);
        self.slots.extend_from_slice(&other.slots[row * n..(row + 1) * n]);
        self.geometry.extend_from_slice(&other.geometry[row * n * g..(row + 1) * n * g]);
        self.edges.extend_from_slice(&other.edges[row * e..(row + 1) * e]);
        self.len += 1;
    }
}

/// Centre distance and surface gap (0 when the boxes touch or overlap) of two boxes.
pub fn box_distances(a: &ObjectBox, b: &ObjectBox) -> (f32, f32) {
    let (mut d2, mut g2) = (0.0f32, 0.0f32);
    for k in 0..a.center.len() {
        let dc = a.center[k] - b.center[k];
        d2 += dc * dc;
        let gap = (dc.abs() - a.half_extents[k] - b.half_extents[k]).max(0.0);
        g2 += gap * gap;
    }
    (d2.sqrt(), g2.sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    pub fn obj(id: &str, class: &str, robot: bool, c: &[f32], h: &[f32]) -> ObjectBox {
        ObjectBox { id: id.into(), class: class.into(), robot, center: c.to_vec(), half_extents: h.to_vec() }
    }

    #[test]
    fn gap_is_zero_on_overlap_and_euclidean_apart() {
        let a = obj("a", "x", false, &[0.0, 0.0], &[1.0, 1.0]);
        let b = obj("b", "x", false, &[1.5, 0.0], &[1.0, 1.0]);
        assert_eq!(box_distances(&a, &b), (1.5, 0.0));
        let c = obj("c", "x", false, &[5.0, 6.0], &[1.0, 1.0]);
        let (d, g) = box_distances(&a, &c);
        assert!((d - 61f32.sqrt()).abs() < 1e-6);
        assert!((g - 5.0).abs() < 1e-6); // gaps 3 and 4
    }

    #[test]
    fn spec_checks_classes_count_and_dimension() {
        let frame = vec![obj("a", "block", false, &[0.0, 0.0], &[0.1, 0.1]), obj("g", "gripper", true, &[0.5, 0.5], &[0.1, 0.1])];
        let spec = SceneSpec::fit(2, std::iter::once(frame.as_slice()));
        assert_eq!(spec.classes, vec!["block", "gripper"]);
        assert_eq!(spec.slots, vec!["a"]);
        assert!(spec.check(&frame).is_ok());
        let mut bad = frame.clone();
        bad[1].class = "wolf".into();
        assert_eq!(spec.check(&bad).unwrap_err().field, "objects[1].class");
        let mut three = frame.clone();
        three.push(obj("b", "block", false, &[0.0, 0.0], &[0.1, 0.1]));
        assert_eq!(spec.check(&three).unwrap_err().field, "objects");
        let mut d3 = frame.clone();
        d3[0].center.push(0.0);
        d3[0].half_extents.push(0.0);
        assert_eq!(spec.check(&d3).unwrap_err().field, "objects[0].center");
    }

    #[test]
    fn robot_nodes_are_masked_in_features() {
        let frame = vec![obj("a", "block", false, &[0.0, 0.0], &[0.1, 0.1]), obj("g", "gripper", true, &[0.5, 0.5], &[0.1, 0.1])];
        let spec = SceneSpec::fit(2, std::iter::once(frame.as_slice()));
        let mut b = GraphBatch::new(&spec);
        b.push(&spec, &frame, &[true, true], 2.0);
        assert_eq!(b.node_mask, vec![1.0, 0.0]);
        assert_eq!(b.pool_weight, vec![2.0, 0.0]);
        assert!(b.geometry[4..].iter().all(|v| *v == 0.0));
        assert!(b.edges.iter().all(|v| *v == 0.0));
    }
}
