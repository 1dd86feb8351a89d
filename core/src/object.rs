//! Detected objects: the box every frame is made of, and the structural checks every frame
//! passes with or without a model. A leaf: the dataset reader and the scene graphs both
//! build on it.

use std::collections::HashSet;
use std::fmt;

use serde::{Deserialize, Serialize};

/// One detected object: a box with a class and a robot flag. Axis-aligned unless it has an
/// orientation; then `center` is the box's centre and `half_extents` its own half sizes,
/// along the axes of its frame.
#[derive(Debug, PartialEq, Default, Serialize, Deserialize)]
pub struct ObjectBox {
    pub id: String,
    pub class: String,
    #[serde(default)]
    pub robot: bool,
    pub center: Vec<f32>,
    pub half_extents: Vec<f32>,
    /// The box frame's rotation, a unit quaternion `[w, x, y, z]` (SAPIEN's order), 3D
    /// boxes only; empty = axis-aligned. Omitted from files when empty, so files and
    /// bundles without orientations read and write as before.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub orientation: Vec<f32>,
}

impl Clone for ObjectBox {
    fn clone(&self) -> Self {
        let mut o = Self::default();
        o.clone_from(self);
        o
    }

    /// Field by field, so a reused box keeps its allocations (the server's filtered frames,
    /// `EpisodeActivity::filtered`); the destructuring names every field.
    fn clone_from(&mut self, source: &Self) {
        let Self {
            id,
            class,
            robot,
            center,
            half_extents,
            orientation,
        } = source;
        self.id.clone_from(id);
        self.class.clone_from(class);
        self.robot = *robot;
        self.center.clone_from(center);
        self.half_extents.clone_from(half_extents);
        self.orientation.clone_from(orientation);
    }
}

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
        Self {
            field: field.into(),
            reason: reason.into(),
        }
    }
}

/// Structural checks every frame must pass, with or without a model: ids, classes, finite
/// boxes of one dimension (2 or 3), non-negative extents. Returns the box dimension
/// (`None` for a frame with no objects).
pub fn validate_objects(
    objects: &[ObjectBox],
    expected_dim: Option<usize>,
) -> Result<Option<usize>, FieldError> {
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
            return Err(FieldError::new(
                f("id"),
                format!("duplicate id '{}'", clip(&o.id)),
            ));
        }
        if o.class.is_empty() {
            return Err(FieldError::new(f("class"), "empty class"));
        }
        let n = o.center.len();
        if n != 2 && n != 3 {
            return Err(FieldError::new(
                f("center"),
                format!("{n} coordinates; boxes are 2D or 3D"),
            ));
        }
        if o.half_extents.len() != n {
            return Err(FieldError::new(
                f("half_extents"),
                format!("{} values for a {n}D center", o.half_extents.len()),
            ));
        }
        match dim {
            Some(d) if d != n => {
                return Err(FieldError::new(
                    f("center"),
                    format!("{n}D box in a {d}D dataset"),
                ));
            }
            _ => dim = Some(n),
        }
        for (k, v) in o.center.iter().enumerate() {
            if !v.is_finite() {
                return Err(FieldError::new(
                    format!("objects[{i}].center[{k}]"),
                    format!("not finite ({v})"),
                ));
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
        check_orientation(i, &o.orientation, n)?;
    }
    Ok(if objects.is_empty() {
        expected_dim
    } else {
        dim
    })
}

/// Largest `| ‖q‖ − 1 |` of an orientation quaternion.
pub const UNIT_TOLERANCE: f32 = 1e-3;

/// An object's orientation: empty, or a finite unit quaternion `[w, x, y, z]` on a 3D box.
fn check_orientation(i: usize, q: &[f32], dim: usize) -> Result<(), FieldError> {
    let field = || format!("objects[{i}].orientation");
    match q.len() {
        0 => return Ok(()),
        4 => {}
        n => {
            return Err(FieldError::new(
                field(),
                format!("{n} values; an orientation is a unit quaternion [w, x, y, z] (or absent)"),
            ))
        }
    }
    if dim != 3 {
        return Err(FieldError::new(
            field(),
            format!("orientation on a {dim}D box; only 3D boxes have one"),
        ));
    }
    if let Some(k) = q.iter().position(|v| !v.is_finite()) {
        return Err(FieldError::new(
            format!("objects[{i}].orientation[{k}]"),
            format!("not finite ({})", q[k]),
        ));
    }
    let norm = q.iter().map(|v| v * v).sum::<f32>().sqrt();
    if (norm - 1.0).abs() > UNIT_TOLERANCE {
        return Err(FieldError::new(
            field(),
            format!("not a unit quaternion (norm {norm}, must be within {UNIT_TOLERANCE} of 1)"),
        ));
    }
    Ok(())
}

/// A user-supplied string as quoted back in an error: at most 64 characters.
pub fn clip(s: &str) -> String {
    match s.char_indices().nth(64) {
        Some((i, _)) => format!("{}… ({} bytes)", &s[..i], s.len()),
        None => s.to_string(),
    }
}
