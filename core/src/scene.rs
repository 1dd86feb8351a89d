//! Scene graphs: validation of detected objects and their padded graph features (DESIGN 2.1–2.2).
//!
//! A frame becomes a fully connected graph over its objects. Node features are a class id
//! (embedded by the encoder) and the box `[c, h]` normalised by the task's workspace; edge
//! features are the centre distance and the surface gap of the two boxes, and with
//! [`EdgeSet::Relational`] also where one box is relative to the other (signed centre offset
//! and signed gap per axis: above / beside / touching), with [`EdgeSet::Oriented`] also the
//! centre offset in the first box's own frame (for boxes with an orientation; the geometry
//! is [`crate::geometry`]'s, shared by training and serving). [`NodePosition::Height`] zeroes the
//! horizontal centre coordinates of the nodes, so that a graph depends on where objects
//! are relative to each other and to the table's height, not where the scene sits on the
//! table. Robot nodes are masked (features zeroed, no edges, pooling weight 0).

use std::collections::HashMap;

use serde::{Deserialize, Serialize};

use crate::activity::{ActivityConfig, EpisodeActivity};
use crate::approach;
use crate::geometry::{self, OrientedBox};
pub use crate::object::{clip, validate_objects, FieldError, ObjectBox, UNIT_TOLERANCE};

/// Edge features per ordered pair of [`EdgeSet::Distance`]: centre distance, surface gap.
pub const EDGE_FEATURES: usize = 2;

/// Widest edge feature vector (oriented, 3D): distance, gap, offset ×3, signed gap ×3,
/// offset in the first box's frame ×3.
pub const MAX_EDGE_FEATURES: usize = 11;

/// Which edge features a graph carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EdgeSet {
    /// Centre distance and surface gap (DESIGN 2.1).
    #[default]
    Distance,
    /// Distance and gap, then per axis the centre offset `c_j − c_i` and the signed surface
    /// gap `sign(c_j − c_i)·max(|c_j − c_i| − h_i − h_j, 0)`: distance alone cannot say
    /// which of two boxes is on top.
    Relational,
    /// The relational features, then the centre offset of `j` in `i`'s own frame,
    /// `R_iᵀ (c_j − c_i)` (the world offset for axis-aligned boxes): which side of a yawed
    /// box the other one is on.
    Oriented,
}

/// What a node says of its own position.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NodePosition {
    /// The normalised centre.
    #[default]
    Absolute,
    /// Only the vertical coordinate (the last axis of a 3D box); the horizontal ones are 0.
    /// A planar translation of the whole scene then changes no feature.
    Height,
    /// No coordinate at all: where a box is shows only in its edges, relative to the other
    /// boxes (the table among them), so no absolute height can stand in for a relation.
    None,
}

/// The graph's feature choices, fixed per task (stored in the bundle's scene spec).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GraphFeatures {
    pub edges: EdgeSet,
    pub position: NodePosition,
    /// Length unit of the features (metres), instead of the half-range of every box in
    /// the data: a table 2.4 m long would make a 4 cm cube offset 0.03 units.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scale: Option<f32>,
}

impl GraphFeatures {
    /// Edge feature width for boxes of `box_dim` dimensions.
    pub fn edge_width(&self, box_dim: usize) -> usize {
        match self.edges {
            EdgeSet::Distance => EDGE_FEATURES,
            EdgeSet::Relational => EDGE_FEATURES + 2 * box_dim,
            EdgeSet::Oriented => EDGE_FEATURES + 3 * box_dim,
        }
    }

    pub fn validate(&self, box_dim: usize) -> Result<(), String> {
        if self.position == NodePosition::Height && box_dim != 3 {
            return Err(format!(
                "graph.position 'height' needs 3D boxes (the data has {box_dim}D)"
            ));
        }
        if self.scale.is_some_and(|s| !(s.is_finite() && s > 0.0)) {
            return Err(format!(
                "graph.scale must be finite and > 0 (got {:?})",
                self.scale
            ));
        }
        Ok(())
    }
}

/// Largest coordinate or half extent a served frame may carry (metres; scenes are a few m).
pub const MAX_COORDINATE: f32 = 1e4;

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
    /// Bundles written before the field existed use the defaults (distance edges,
    /// absolute positions).
    #[serde(default)]
    pub graph: GraphFeatures,
    /// The robot node the approach term measures from (`crate::approach`): every frame
    /// must carry it. Absent when no stage has the term.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub effector: Option<String>,
    /// With the approach term's grip part: the gripper's two finger nodes, whose midpoint
    /// the term measures from instead of `effector` (every frame must carry both).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grip: Option<[String; 2]>,
    /// With the approach term's clearance gate: the robot node right above the placed object
    /// at the demos' goal frames (the hand), whose box the gate reads (every frame must
    /// carry it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hand: Option<String>,
    /// Batches carry each slot's centre ([`GraphBatch::centres`]): a stage has a placement
    /// gate (`crate::placement`), which reads them.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub slot_centres: bool,
    #[serde(skip)]
    class_index: HashMap<String, usize>,
    #[serde(skip)]
    slot_index: HashMap<String, usize>,
}

impl SceneSpec {
    pub fn new(
        box_dim: usize,
        classes: Vec<String>,
        slots: Vec<String>,
        max_objects: usize,
        origin: Vec<f32>,
        scale: f32,
    ) -> Self {
        let mut s = Self {
            box_dim,
            classes,
            slots,
            max_objects,
            origin,
            scale,
            graph: GraphFeatures::default(),
            effector: None,
            grip: None,
            hand: None,
            slot_centres: false,
            class_index: HashMap::new(),
            slot_index: HashMap::new(),
        };
        s.reindex();
        s
    }

    /// What the approach term measures from: the grip when there is one, else the effector.
    pub fn effector_point(&self) -> Option<approach::Effector<'_>> {
        match (&self.grip, &self.effector) {
            (Some(g), _) => Some(approach::Effector::Grip(g)),
            (None, Some(e)) => Some(approach::Effector::Node(e)),
            (None, None) => None,
        }
    }

    /// Rebuilds the lookup tables (after deserialising).
    pub fn reindex(&mut self) {
        self.class_index = self
            .classes
            .iter()
            .enumerate()
            .map(|(i, c)| (c.clone(), i))
            .collect();
        self.slot_index = self
            .slots
            .iter()
            .enumerate()
            .map(|(i, c)| (c.clone(), i))
            .collect();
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
                // An oriented box spans its world bounding box.
                let mut world = [0.0f32; 3];
                let h: &[f32] = if o.orientation.is_empty() {
                    &o.half_extents
                } else {
                    geometry::world_half_extents(o, &mut world[..box_dim]);
                    &world[..box_dim]
                };
                for d in 0..box_dim {
                    lo[d] = lo[d].min(o.center[d] - h[d]);
                    hi[d] = hi[d].max(o.center[d] + h[d]);
                }
            }
        }
        classes.sort();
        let origin: Vec<f32> = (0..box_dim)
            .map(|d| {
                if lo[d].is_finite() {
                    0.5 * (lo[d] + hi[d])
                } else {
                    0.0
                }
            })
            .collect();
        let scale = (0..box_dim)
            .map(|d| {
                if lo[d].is_finite() {
                    0.5 * (hi[d] - lo[d])
                } else {
                    0.0
                }
            })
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
                        format!(
                            "{} is out of range (|value| <= {MAX_COORDINATE} m)",
                            vals[k]
                        ),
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
                format!(
                    "{} objects, the model takes at most {}",
                    objects.len(),
                    self.max_objects
                ),
            ));
        }
        validate_objects(objects, Some(self.box_dim))?;
        let nodes = self.effector_point().into_iter().flat_map(|e| e.nodes());
        for e in nodes.chain(self.hand.as_deref()) {
            if !objects.iter().any(|o| o.robot && o.id == e) {
                return Err(FieldError::new(
                    "objects",
                    format!(
                        "no robot object with id '{}': the model's approach term reads it",
                        clip(e)
                    ),
                ));
            }
        }
        for (i, o) in objects.iter().enumerate() {
            if self.class_id(&o.class).is_none() {
                return Err(FieldError::new(
                    format!("objects[{i}].class"),
                    format!(
                        "unknown class '{}' (vocabulary: {})",
                        clip(&o.class),
                        self.classes.join(", ")
                    ),
                ));
            }
        }
        Ok(())
    }

    /// With these graph features (and their length unit, when they set one).
    pub fn with_graph(mut self, graph: GraphFeatures) -> Self {
        self.graph = graph;
        if let Some(scale) = graph.scale {
            self.scale = scale;
        }
        self
    }

    /// Node geometry width: `[c, h]`.
    pub fn geometry_width(&self) -> usize {
        2 * self.box_dim
    }

    /// Edge feature width.
    pub fn edge_width(&self) -> usize {
        self.graph.edge_width(self.box_dim)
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
    /// `[B, N, N, E]` edge features (see [`EdgeSet`]), zero on masked pairs.
    pub edges: Vec<f32>,
    /// `E`, the edge feature width.
    pub edge_width: usize,
    /// `[B, N]` 1 for a real non-robot node.
    pub node_mask: Vec<f32>,
    /// `[B, N]` pooling weight `(1 + (α−1)·active)·(1 − robot)`.
    pub pool_weight: Vec<f32>,
    /// `[B, N]` reconstruction slot of the node, −1 when it has none.
    pub slots: Vec<i64>,
    /// Robot objects left out and the others packed to the front (see [`Self::compact`]).
    pub compact: bool,
    /// `[B, S]` centre distance from the spec's effector (or its grip's midpoint) to each
    /// reconstruction slot's object (`NaN` where the frame lacks it); `S` =
    /// [`Self::reach_width`], 0 without an effector. Read by the approach term, never by
    /// the encoder.
    pub reach: Vec<f32>,
    pub reach_width: usize,
    /// `[B]` the grip's finger gap (`NaN` without a grip); read by the approach term.
    pub gap: Vec<f32>,
    /// `[B, S]` how far the spec's hand box is above each slot's object
    /// ([`geometry::clearance_above`]; `+∞` where their footprints do not overlap, `NaN`
    /// where the frame lacks the object); `S` = [`Self::clearance_width`], 0 without a hand.
    /// Read by the approach term's clearance gate.
    pub clearance: Vec<f32>,
    pub clearance_width: usize,
    /// `[B, S·dim]` each slot's object's centre (`NaN` where the frame lacks it); `S·dim` =
    /// [`Self::centre_width`], 0 unless the spec asks for them (`SceneSpec::slot_centres`).
    /// Read by the placement gate.
    pub centres: Vec<f32>,
    pub centre_width: usize,
    /// `[B]` the episode's motion as of the frame ([`crate::rest`]; `NaN` where the graph
    /// was built without its episode); read by the rest gate.
    pub motion: Vec<f32>,
}

impl GraphBatch {
    pub fn new(spec: &SceneSpec) -> Self {
        Self {
            nodes: spec.max_objects,
            box_dim: spec.box_dim,
            edge_width: spec.edge_width(),
            reach_width: if spec.effector_point().is_some() {
                spec.slots.len()
            } else {
                0
            },
            clearance_width: if spec.hand.is_some() {
                spec.slots.len()
            } else {
                0
            },
            centre_width: if spec.slot_centres {
                spec.slots.len() * spec.box_dim
            } else {
                0
            },
            ..Default::default()
        }
    }

    /// A batch without robot nodes, `nodes` wide (the most non-robot objects a frame has).
    /// Robot nodes are masked out of everything (no features, no edges, pooling weight 0),
    /// so the encoder's output is the same as on a full batch, at a fraction of the work:
    /// StackCube's graphs have 3 task objects and 12 robot links.
    pub fn compact(spec: &SceneSpec, nodes: usize) -> Self {
        Self {
            nodes: nodes.max(1),
            compact: true,
            ..Self::new(spec)
        }
    }

    pub fn clear(&mut self) {
        self.len = 0;
        self.class_ids.clear();
        self.geometry.clear();
        self.edges.clear();
        self.node_mask.clear();
        self.pool_weight.clear();
        self.slots.clear();
        self.reach.clear();
        self.gap.clear();
        self.clearance.clear();
        self.centres.clear();
        self.motion.clear();
    }

    /// Appends one checked frame (`spec.check` passed) without its episode's motion.
    /// `active[i]` is object i's activity.
    pub fn push(&mut self, spec: &SceneSpec, objects: &[ObjectBox], active: &[bool], alpha: f32) {
        self.push_in_episode(spec, objects, active, alpha, f32::NAN);
    }

    /// [`Self::push`] with the episode's motion as of the frame
    /// ([`EpisodeActivity::motion`]).
    pub fn push_in_episode(
        &mut self,
        spec: &SceneSpec,
        objects: &[ObjectBox],
        active: &[bool],
        alpha: f32,
        motion: f32,
    ) {
        debug_assert!(
            active.len() == objects.len() && (self.compact || objects.len() <= self.nodes)
        );
        let (n, d, g) = (self.nodes, spec.box_dim, spec.geometry_width());
        let inv = 1.0 / spec.scale;
        let base_geo = self.geometry.len();
        let base_node = self.node_mask.len();
        self.class_ids.resize(base_node + n, 0);
        self.node_mask.resize(base_node + n, 0.0);
        self.pool_weight.resize(base_node + n, 0.0);
        self.slots.resize(base_node + n, -1);
        self.geometry.resize(base_geo + n * g, 0.0);
        // Node position of each object: its index, or in a compact batch its index among the
        // non-robot objects.
        let compact = self.compact;
        let mut next = 0;
        for (k, o) in objects.iter().enumerate() {
            let i = if compact { next } else { k };
            if !(compact && o.robot) {
                self.class_ids[base_node + i] = spec.class_id(&o.class).unwrap_or(0) as i64;
            }
            if o.robot {
                continue; // masked: zero features, no edges, zero weight
            }
            next += 1;
            assert!(i < n, "frame has more objects than the batch has nodes");
            self.node_mask[base_node + i] = 1.0;
            self.pool_weight[base_node + i] = if active[k] { alpha } else { 1.0 };
            self.slots[base_node + i] = spec.slot(&o.id).map_or(-1, |s| s as i64);
            let row = &mut self.geometry[base_geo + i * g..base_geo + (i + 1) * g];
            let horizontal = match spec.graph.position {
                NodePosition::Absolute => 0,
                NodePosition::Height => d - 1,
                NodePosition::None => d,
            };
            for k in 0..d {
                row[k] = if k < horizontal {
                    0.0
                } else {
                    (o.center[k] - spec.origin[k]) * inv
                };
                row[d + k] = o.half_extents[k] * inv;
            }
        }
        let ew = self.edge_width;
        let base_edge = self.edges.len();
        self.edges.resize(base_edge + n * n * ew, 0.0);
        let position = |k: usize| {
            if compact {
                objects[..k].iter().filter(|o| !o.robot).count()
            } else {
                k
            }
        };
        for (ka, a) in objects.iter().enumerate() {
            if a.robot {
                continue;
            }
            let i = position(ka);
            for (kb, b) in objects.iter().enumerate() {
                if ka == kb || b.robot {
                    continue;
                }
                let j = position(kb);
                let e = base_edge + (i * n + j) * ew;
                edge_features(a, b, spec.graph.edges, inv, &mut self.edges[e..e + ew]);
            }
        }
        self.push_reach(spec, objects);
        self.push_clearance(spec, objects);
        self.push_centres(spec, objects);
        self.motion.push(motion);
        self.len += 1;
    }

    /// Appends every frame of a trajectory in order, activity (and the centre filter)
    /// computed as the server computes them frame by frame.
    pub fn push_trajectory(
        &mut self,
        spec: &SceneSpec,
        activity: ActivityConfig,
        frames: &[&[ObjectBox]],
    ) {
        let mut episode = EpisodeActivity::new(activity);
        let (mut flags, mut scratch) = (Vec::new(), Vec::new());
        for objects in frames {
            episode.observe(objects, &mut flags);
            let seen = episode.filtered(objects, &mut scratch);
            self.push_in_episode(spec, seen, &flags, activity.alpha, episode.motion());
        }
    }

    /// The frame's row of [`Self::reach`] and its [`Self::gap`].
    fn push_reach(&mut self, spec: &SceneSpec, objects: &[ObjectBox]) {
        let base = self.reach.len();
        self.reach.resize(base + self.reach_width, f32::NAN);
        let located = spec.effector_point().and_then(|e| e.locate(objects));
        self.gap.push(located.map_or(f32::NAN, |(_, gap)| gap));
        let Some((at, _)) = located else {
            return;
        };
        for o in objects.iter().filter(|o| !o.robot) {
            if let Some(s) = spec.slot(&o.id) {
                self.reach[base + s] = approach::distance_from(&at, o);
            }
        }
    }

    /// The frame's row of [`Self::centres`].
    fn push_centres(&mut self, spec: &SceneSpec, objects: &[ObjectBox]) {
        let (base, d) = (self.centres.len(), spec.box_dim);
        self.centres.resize(base + self.centre_width, f32::NAN);
        if self.centre_width == 0 {
            return;
        }
        for o in objects.iter().filter(|o| !o.robot) {
            if let Some(s) = spec.slot(&o.id) {
                self.centres[base + s * d..base + (s + 1) * d].copy_from_slice(&o.center);
            }
        }
    }

    /// The centre of slot `slot`'s object in row `row` (empty without centres).
    pub fn centre(&self, row: usize, slot: usize) -> &[f32] {
        if self.centre_width == 0 {
            return &[];
        }
        let at = row * self.centre_width + slot * self.box_dim;
        &self.centres[at..at + self.box_dim]
    }

    /// The frame's row of [`Self::clearance`].
    fn push_clearance(&mut self, spec: &SceneSpec, objects: &[ObjectBox]) {
        let base = self.clearance.len();
        self.clearance.resize(base + self.clearance_width, f32::NAN);
        let Some(hand) = spec
            .hand
            .as_deref()
            .and_then(|h| objects.iter().find(|o| o.robot && o.id == h))
        else {
            return;
        };
        for o in objects.iter().filter(|o| !o.robot) {
            if let Some(s) = spec.slot(&o.id) {
                self.clearance[base + s] =
                    geometry::clearance_above(hand, o).unwrap_or(f32::INFINITY);
            }
        }
    }
}

/// Features of the edge `a → b`, scaled by `inv` (1 / workspace scale), into `out`. The
/// geometry is [`crate::geometry`]'s; oriented boxes enter the world-axis features with
/// their world bounding boxes.
pub fn edge_features(a: &ObjectBox, b: &ObjectBox, set: EdgeSet, inv: f32, out: &mut [f32]) {
    let (dist, gap) = box_distances(a, b);
    out[0] = dist * inv;
    out[1] = gap * inv;
    if set == EdgeSet::Distance {
        return;
    }
    let d = a.center.len();
    let oriented = !(a.orientation.is_empty() && b.orientation.is_empty());
    if !oriented {
        for k in 0..d {
            let dc = b.center[k] - a.center[k];
            out[2 + k] = dc * inv;
            out[2 + d + k] = (dc.abs() - a.half_extents[k] - b.half_extents[k])
                .max(0.0)
                .copysign(dc)
                * inv;
        }
    } else {
        let (mut ha, mut hb) = ([0.0f32; 3], [0.0f32; 3]);
        geometry::world_half_extents(a, &mut ha[..d]);
        geometry::world_half_extents(b, &mut hb[..d]);
        for k in 0..d {
            let dc = b.center[k] - a.center[k];
            out[2 + k] = dc * inv;
            out[2 + d + k] = (dc.abs() - ha[k] - hb[k]).max(0.0).copysign(dc) * inv;
        }
    }
    if set == EdgeSet::Oriented {
        if !oriented {
            for k in 0..d {
                out[2 + 2 * d + k] = (b.center[k] - a.center[k]) * inv;
            }
        } else {
            let offset = OrientedBox::new(a).offset_in_frame(&OrientedBox::new(b));
            for k in 0..d {
                out[2 + 2 * d + k] = offset[k] * inv;
            }
        }
    }
}

impl GraphBatch {
    /// Appends row `row` of `other` (same spec).
    pub fn extend_from(&mut self, other: &GraphBatch, row: usize) {
        let (n, g) = (other.nodes, 2 * other.box_dim);
        let e = n * n * other.edge_width;
        self.class_ids
            .extend_from_slice(&other.class_ids[row * n..(row + 1) * n]);
        self.node_mask
            .extend_from_slice(&other.node_mask[row * n..(row + 1) * n]);
        self.pool_weight
            .extend_from_slice(&other.pool_weight[row * n..(row + 1) * n]);
        self.slots
            .extend_from_slice(&other.slots[row * n..(row + 1) * n]);
        self.geometry
            .extend_from_slice(&other.geometry[row * n * g..(row + 1) * n * g]);
        self.edges
            .extend_from_slice(&other.edges[row * e..(row + 1) * e]);
        let w = other.reach_width;
        self.reach_width = w;
        self.reach
            .extend_from_slice(&other.reach[row * w..(row + 1) * w]);
        self.gap.push(other.gap[row]);
        let c = other.clearance_width;
        self.clearance_width = c;
        self.clearance
            .extend_from_slice(&other.clearance[row * c..(row + 1) * c]);
        let w = other.centre_width;
        self.centre_width = w;
        self.centres
            .extend_from_slice(&other.centres[row * w..(row + 1) * w]);
        self.motion.push(other.motion[row]);
        self.len += 1;
    }
}

/// Centre distance and surface gap (0 when the boxes touch or overlap) of two boxes: see
/// [`geometry::box_distances`] (for oriented boxes the gap is measured in `a`'s frame).
pub fn box_distances(a: &ObjectBox, b: &ObjectBox) -> (f32, f32) {
    geometry::box_distances(a, b)
}

#[cfg(test)]
mod tests {
    use super::*;

    pub fn obj(id: &str, class: &str, robot: bool, c: &[f32], h: &[f32]) -> ObjectBox {
        ObjectBox {
            id: id.into(),
            class: class.into(),
            robot,
            center: c.to_vec(),
            half_extents: h.to_vec(),
            orientation: vec![],
        }
    }

    #[test]
    fn bad_orientations_are_refused_naming_the_field() {
        let cube = |q: &[f32]| ObjectBox {
            orientation: q.to_vec(),
            ..obj("a", "cube", false, &[0.0, 0.0, 0.1], &[0.02; 3])
        };
        let other = obj("b", "cube", false, &[0.1, 0.0, 0.1], &[0.02; 3]);
        let field =
            |q: &[f32]| validate_objects(&[other.clone(), cube(q)], None).map_err(|e| e.field);
        let s = std::f32::consts::FRAC_1_SQRT_2;
        assert_eq!(field(&[]), Ok(Some(3)), "absent = axis-aligned");
        assert_eq!(field(&[1.0, 0.0, 0.0, 0.0]), Ok(Some(3)));
        assert_eq!(field(&[s, 0.0, 0.0, s]), Ok(Some(3)), "90° yaw");
        assert_eq!(
            field(&[1.0005, 0.0, 0.0, 0.0]),
            Ok(Some(3)),
            "within 1e-3 of unit"
        );
        for q in [&[1.0f32][..], &[1.0, 0.0, 0.0], &[1.0, 0.0, 0.0, 0.0, 0.0]] {
            assert_eq!(field(q), Err("objects[1].orientation".into()), "{q:?}");
        }
        assert_eq!(
            field(&[1.0, 0.0, f32::NAN, 0.0]),
            Err("objects[1].orientation[2]".into())
        );
        assert_eq!(
            field(&[f32::INFINITY, 0.0, 0.0, 0.0]),
            Err("objects[1].orientation[0]".into())
        );
        assert_eq!(
            field(&[1.002, 0.0, 0.0, 0.0]),
            Err("objects[1].orientation".into()),
            "non-unit"
        );
        assert_eq!(
            field(&[0.0; 4]),
            Err("objects[1].orientation".into()),
            "zero"
        );
        let e = validate_objects(&[other.clone(), cube(&[2.0, 0.0, 0.0, 0.0])], None).unwrap_err();
        assert!(e.reason.contains("unit quaternion"), "{e}");
        // 2D boxes have no orientation.
        let flat = ObjectBox {
            orientation: vec![1.0, 0.0, 0.0, 0.0],
            ..obj("f", "cube", false, &[0.0, 0.0], &[0.1, 0.1])
        };
        let e = validate_objects(&[flat], None).unwrap_err();
        assert_eq!(e.field, "objects[0].orientation");
        assert!(e.reason.contains("2D"), "{e}");
        // The spec's check (what a served frame passes) refuses them too.
        let frame = vec![other.clone(), cube(&[s, 0.0, 0.0, s])];
        let spec = SceneSpec::fit(3, std::iter::once(frame.as_slice()));
        assert!(spec.check(&frame).is_ok());
        assert_eq!(
            spec.check(&[other, cube(&[0.5, 0.5, 0.5, 0.6])])
                .unwrap_err()
                .field,
            "objects[1].orientation"
        );
    }

    #[test]
    fn orientation_is_optional_in_files() {
        let o = obj("a", "cube", false, &[0.0, 0.0, 0.1], &[0.02; 3]);
        let text = serde_json::to_string(&o).unwrap();
        assert!(
            !text.contains("orientation"),
            "absent orientations are not written: {text}"
        );
        assert_eq!(serde_json::from_str::<ObjectBox>(&text).unwrap(), o);
        let yawed = ObjectBox {
            orientation: vec![0.0, 0.0, 0.0, 1.0],
            ..o
        };
        let text = serde_json::to_string(&yawed).unwrap();
        assert!(
            text.ends_with(r#""orientation":[0.0,0.0,0.0,1.0]}"#),
            "{text}"
        );
        assert_eq!(serde_json::from_str::<ObjectBox>(&text).unwrap(), yawed);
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
        let frame = vec![
            obj("a", "block", false, &[0.0, 0.0], &[0.1, 0.1]),
            obj("g", "gripper", true, &[0.5, 0.5], &[0.1, 0.1]),
        ];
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

    fn frame3(dx: f32, dy: f32) -> Vec<ObjectBox> {
        let h = [0.02, 0.02, 0.02];
        vec![
            obj("a", "cube_red", false, &[0.1 + dx, 0.0 + dy, 0.06], &h),
            obj("b", "cube_green", false, &[0.1 + dx, 0.0 + dy, 0.02], &h),
            obj(
                "t",
                "table",
                false,
                &[0.0 + dx, 0.0 + dy, -0.5],
                &[1.0, 1.0, 0.5],
            ),
            obj("g", "robot_hand", true, &[0.3, 0.2, 0.3], &h),
        ]
    }

    #[test]
    fn relational_edges_say_which_box_is_on_top() {
        let frame = frame3(0.0, 0.0);
        let graph = GraphFeatures {
            edges: EdgeSet::Relational,
            position: NodePosition::Absolute,
            scale: None,
        };
        let spec = SceneSpec::fit(3, std::iter::once(frame.as_slice())).with_graph(graph);
        assert_eq!(spec.edge_width(), 8);
        let mut e = [0.0f32; 8];
        // a → b: b is 4 cm below a, touching (gap 0 on every axis).
        edge_features(&frame[0], &frame[1], EdgeSet::Relational, 1.0, &mut e);
        assert!((e[0] - 0.04).abs() < 1e-6 && e[1] == 0.0);
        assert!(
            (e[4] + 0.04).abs() < 1e-6 && e[2].abs() < 1e-6 && e[3].abs() < 1e-6,
            "offset {e:?}"
        );
        assert!(e[5..].iter().all(|v| *v == 0.0));
        // b → a, with a lifted 10 cm: a is above b with a 6 cm gap along z, signed up.
        let mut lifted = frame[0].clone();
        lifted.center[2] += 0.06;
        edge_features(&frame[1], &lifted, EdgeSet::Relational, 1.0, &mut e);
        assert!(
            (e[7] - 0.06).abs() < 1e-6 && (e[4] - 0.1).abs() < 1e-6,
            "{e:?}"
        );
        // The distance set is the first two features.
        let mut d = [0.0f32; 2];
        edge_features(&frame[1], &lifted, EdgeSet::Distance, 1.0, &mut d);
        assert_eq!(d, [e[0], e[1]]);
        let mut b = GraphBatch::new(&spec);
        b.push(&spec, &frame, &[false; 4], 2.0);
        assert_eq!(b.edges.len(), 4 * 4 * 8);
        assert!(
            b.edges[3 * 4 * 8..].iter().all(|v| *v == 0.0),
            "robot row is masked"
        );
    }

    #[test]
    fn oriented_edges_add_the_offset_in_the_first_box_frame() {
        let s = std::f32::consts::FRAC_1_SQRT_2;
        let mut frame = frame3(0.0, 0.0);
        let graph = GraphFeatures {
            edges: EdgeSet::Oriented,
            ..GraphFeatures::default()
        };
        let spec = SceneSpec::fit(3, std::iter::once(frame.as_slice())).with_graph(graph);
        assert_eq!(spec.edge_width(), 11);
        assert_eq!(graph.edge_width(2), 8);
        // Axis-aligned: the relational features, then the world offset again.
        let (mut rel, mut ori) = ([0.0f32; 8], [0.0f32; 11]);
        edge_features(&frame[0], &frame[1], EdgeSet::Relational, 1.0, &mut rel);
        edge_features(&frame[0], &frame[1], EdgeSet::Oriented, 1.0, &mut ori);
        assert_eq!(ori[..8], rel);
        assert_eq!(ori[8..], rel[2..5]);
        // b 5 cm along world x of a yawed 90° about z: along a's own −y.
        frame[0].orientation = vec![s, 0.0, 0.0, s];
        let mut beside = frame[1].clone();
        beside.center = vec![0.15, 0.0, 0.06];
        edge_features(&frame[0], &beside, EdgeSet::Oriented, 1.0, &mut ori);
        assert!(
            (ori[2] - 0.05).abs() < 1e-6 && ori[3].abs() < 1e-6,
            "world offset {ori:?}"
        );
        assert!(
            ori[8].abs() < 1e-6 && (ori[9] + 0.05).abs() < 1e-6 && ori[10].abs() < 1e-6,
            "offset in a's frame {ori:?}"
        );
        // 1 cm apart along x (a cube yawed 90° is the same cube): as axis-aligned.
        assert!(
            (ori[1] - 0.01).abs() < 1e-6
                && (ori[5] - 0.01).abs() < 1e-6
                && ori[6..8].iter().all(|v| v.abs() < 1e-6),
            "{ori:?}"
        );
        // A 45° yaw widens a's world box: the relational signed gaps use it.
        frame[0].orientation = vec![
            (std::f32::consts::FRAC_PI_8).cos(),
            0.0,
            0.0,
            (std::f32::consts::FRAC_PI_8).sin(),
        ];
        beside.center = vec![0.1 + 0.02 * 2f32.sqrt() + 0.02 + 0.01, 0.0, 0.06];
        edge_features(&frame[0], &beside, EdgeSet::Oriented, 1.0, &mut ori);
        assert!((ori[5] - 0.01).abs() < 1e-6, "signed gap along x {ori:?}");
        // Batches carry them; the spec's workspace holds the yawed box's world box.
        let spec = SceneSpec::fit(3, std::iter::once(frame.as_slice())).with_graph(graph);
        let mut b = GraphBatch::new(&spec);
        b.push(&spec, &frame, &[false; 4], 2.0);
        assert_eq!(b.edges.len(), 4 * 4 * 11);
        let o = GraphFeatures::default();
        assert_eq!(
            serde_json::to_string(&GraphFeatures {
                edges: EdgeSet::Oriented,
                ..o
            })
            .unwrap(),
            r#"{"edges":"oriented","position":"absolute"}"#
        );
    }

    #[test]
    fn height_position_makes_graphs_invariant_to_planar_translation() {
        let graph = GraphFeatures {
            edges: EdgeSet::Relational,
            position: NodePosition::Height,
            scale: None,
        };
        let spec =
            SceneSpec::fit(3, std::iter::once(frame3(0.0, 0.0).as_slice())).with_graph(graph);
        let batch = |dx, dy| {
            let mut b = GraphBatch::new(&spec);
            b.push(&spec, &frame3(dx, dy), &[true, false, false, false], 2.0);
            b
        };
        let (a, moved) = (batch(0.0, 0.0), batch(0.25, -0.13));
        for (x, y) in a
            .geometry
            .iter()
            .zip(&moved.geometry)
            .chain(a.edges.iter().zip(&moved.edges))
        {
            assert!((x - y).abs() < 1e-5, "{x} vs {y}");
        }
        // Heights still count.
        assert!(a.geometry[2] != 0.0 && a.geometry[0] == 0.0);
        assert!(GraphFeatures {
            position: NodePosition::Height,
            ..graph
        }
        .validate(2)
        .is_err());
    }

    #[test]
    fn robot_nodes_are_masked_in_features() {
        let frame = vec![
            obj("a", "block", false, &[0.0, 0.0], &[0.1, 0.1]),
            obj("g", "gripper", true, &[0.5, 0.5], &[0.1, 0.1]),
        ];
        let spec = SceneSpec::fit(2, std::iter::once(frame.as_slice()));
        let mut b = GraphBatch::new(&spec);
        b.push(&spec, &frame, &[true, true], 2.0);
        assert_eq!(b.node_mask, vec![1.0, 0.0]);
        assert_eq!(b.pool_weight, vec![2.0, 0.0]);
        assert!(b.geometry[4..].iter().all(|v| *v == 0.0));
        assert!(b.edges.iter().all(|v| *v == 0.0));
    }

    #[test]
    fn a_row_copied_from_another_batch_keeps_its_reach_gap_and_motion() {
        // The server re-scores a subset of a batch's rows after a subtask advance.
        let frame = |x: f32| {
            vec![
                obj("cube", "cube", false, &[x, 0.0, 0.02], &[0.02; 3]),
                obj("l", "finger", true, &[0.0, 0.04, 0.05], &[0.01; 3]),
                obj("r", "finger", true, &[0.0, -0.02, 0.05], &[0.01; 3]),
            ]
        };
        let mut spec = SceneSpec::fit(3, [frame(0.0)].iter().map(|f| f.as_slice()));
        spec.grip = Some(["l".into(), "r".into()]);
        spec.hand = Some("l".into());
        let mut all = GraphBatch::new(&spec);
        all.push_in_episode(&spec, &frame(0.0), &[false; 3], 2.0, 0.001);
        all.push_in_episode(&spec, &frame(0.1), &[false; 3], 2.0, 0.002);
        let mut sub = GraphBatch::new(&spec);
        sub.extend_from(&all, 1);
        let w = all.reach_width;
        assert_eq!(sub.len, 1);
        assert_eq!(sub.reach, all.reach[w..2 * w].to_vec());
        assert_eq!(sub.clearance, all.clearance[w..2 * w].to_vec());
        assert_eq!(
            (sub.gap.clone(), sub.motion.clone()),
            (vec![all.gap[1]], vec![0.002])
        );
        assert_eq!(
            sub.geometry,
            all.geometry[all.geometry.len() / 2..].to_vec()
        );
    }

    #[test]
    fn a_grip_spec_measures_from_the_fingers_midpoint_and_needs_both_fingers() {
        let frame = |with_right: bool| {
            let mut o = vec![
                obj("cube", "cube", false, &[0.0, 0.0, 0.02], &[0.02; 3]),
                obj("l", "finger", true, &[0.0, 0.04, 0.05], &[0.01; 3]),
                obj("r", "finger", true, &[0.0, -0.04, 0.05], &[0.01; 3]),
            ];
            if !with_right {
                o.pop();
            }
            o
        };
        let mut spec = SceneSpec::fit(3, [frame(true)].iter().map(|f| f.as_slice()));
        spec.grip = Some(["l".into(), "r".into()]);
        spec.check(&frame(true)).unwrap();
        let err = spec.check(&frame(false)).unwrap_err();
        assert!(err.reason.contains("'r'"), "{err}");
        let mut b = GraphBatch::new(&spec);
        b.push(&spec, &frame(true), &[false; 3], 2.0);
        let slot = spec.slot("cube").unwrap();
        assert!((b.reach[slot] - 0.03).abs() < 1e-6, "{:?}", b.reach);
        assert!((b.gap[0] - 0.08).abs() < 1e-6, "{:?}", b.gap);
        b.clear();
        assert!(b.reach.is_empty() && b.gap.is_empty());
        // Without an effector: no reach columns, a NaN gap per row.
        spec.grip = None;
        let mut b = GraphBatch::new(&spec);
        b.push(&spec, &frame(true), &[false; 3], 2.0);
        assert!(b.reach.is_empty() && b.gap.len() == 1 && b.gap[0].is_nan());
    }

    #[test]
    fn a_hand_spec_measures_its_clearance_over_each_object_and_needs_the_hand() {
        let frame = |hand_z: f32, with_hand: bool| {
            let mut o = vec![
                obj("cube", "cube", false, &[0.0, 0.0, 0.02], &[0.02; 3]),
                obj("far", "cube", false, &[0.5, 0.0, 0.02], &[0.02; 3]),
                obj("l", "finger", true, &[0.0, 0.04, 0.05], &[0.01; 3]),
                obj("r", "finger", true, &[0.0, -0.04, 0.05], &[0.01; 3]),
            ];
            if with_hand {
                o.push(obj(
                    "hand",
                    "hand",
                    true,
                    &[0.0, 0.0, hand_z],
                    &[0.03, 0.06, 0.01],
                ));
            }
            o
        };
        let mut spec = SceneSpec::fit(3, [frame(0.1, true)].iter().map(|f| f.as_slice()));
        spec.grip = Some(["l".into(), "r".into()]);
        spec.hand = Some("hand".into());
        let err = spec.check(&frame(0.1, false)).unwrap_err();
        assert!(err.reason.contains("'hand'"), "{err}");
        let mut b = GraphBatch::new(&spec);
        b.push(&spec, &frame(0.1, true), &[false; 5], 2.0);
        b.push(&spec, &frame(0.045, true), &[false; 5], 2.0);
        let (cube, far) = (spec.slot("cube").unwrap(), spec.slot("far").unwrap());
        let w = b.clearance_width;
        // Hand bottom at 0.09 / 0.035 over the cube's top at 0.04; never over the far cube.
        assert!((b.clearance[cube] - 0.05).abs() < 1e-6, "{:?}", b.clearance);
        assert!(
            (b.clearance[w + cube] + 0.005).abs() < 1e-6,
            "{:?}",
            b.clearance
        );
        assert_eq!(b.clearance[far], f32::INFINITY);
        // Without a hand: no clearance columns.
        spec.hand = None;
        assert_eq!(GraphBatch::new(&spec).clearance_width, 0);
    }
}
