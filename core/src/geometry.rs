//! Box geometry in nalgebra, shared by training and serving: the edge features of
//! [`crate::scene`] are computed here (DESIGN 2.1), for axis-aligned and oriented boxes.
//!
//! An [`ObjectBox`] without an orientation is axis-aligned; with one (a unit quaternion
//! `[w, x, y, z]`, 3D only) its `center` is the box's centre and its `half_extents` the box's
//! own half sizes along the axes of its frame. A 2D box is held as a 3D one with `z = 0`
//! and no extent along z, which changes no sum, product or maximum below.
//!
//! Axis-aligned pairs keep the arithmetic the features always had (per axis, in the order
//! of the coordinates), so their values are bit-for-bit what they were; the oriented path
//! gives the same numbers for identity rotations (tested exactly).

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};

use crate::dataset::ObjectBox;

/// A box with a pose: centre, own half extents and the rotation of its frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OrientedBox {
    pub center: Vector3<f32>,
    pub half_extents: Vector3<f32>,
    /// Identity for an axis-aligned box.
    pub rotation: UnitQuaternion<f32>,
    /// 2 or 3 (a 2D box has `z = 0`, half extent 0 along z and no rotation).
    pub dim: usize,
}

impl OrientedBox {
    /// From an object (validated: 2 or 3 coordinates, orientation empty or 4 values).
    pub fn new(o: &ObjectBox) -> Self {
        let v = |x: &[f32]| Vector3::from_fn(|k, _| x.get(k).copied().unwrap_or(0.0));
        let rotation = match *o.orientation.as_slice() {
            // Validation allows |‖q‖ − 1| <= 1e-3: normalised here.
            [w, x, y, z] => UnitQuaternion::new_normalize(Quaternion::new(w, x, y, z)),
            _ => UnitQuaternion::identity(),
        };
        Self {
            center: v(&o.center),
            half_extents: v(&o.half_extents),
            rotation,
            dim: o.center.len(),
        }
    }

    /// The rotation as a matrix `R` (box frame → world).
    pub fn rotation_matrix(&self) -> Matrix3<f32> {
        self.rotation.to_rotation_matrix().into_inner()
    }

    /// The 8 corners in world coordinates (a 2D box's come in 4 equal pairs).
    pub fn corners(&self) -> [Vector3<f32>; 8] {
        let r = self.rotation_matrix();
        std::array::from_fn(|i| {
            let s = Vector3::new(sign(i, 0), sign(i, 1), sign(i, 2));
            self.center + r * s.component_mul(&self.half_extents)
        })
    }

    /// Half extents of the box's world axis-aligned bounding box, `|R|·h`.
    pub fn aabb_half_extents(&self) -> Vector3<f32> {
        self.rotation_matrix().abs() * self.half_extents
    }

    /// The centre of `other` in this box's frame, `R_aᵀ (c_b − c_a)`.
    pub fn offset_in_frame(&self, other: &OrientedBox) -> Vector3<f32> {
        self.rotation
            .inverse_transform_vector(&(other.center - self.center))
    }

    /// Per axis of this box's frame, the gap between this box and the axis-aligned (in
    /// this frame) bounding box of `other`'s corners: `max(|o| − h_a − h_b', 0)`, with `o`
    /// the offset of `other` in this frame and `h_b' = |R_aᵀ R_b|·h_b`. Zero on every axis
    /// when they touch or overlap.
    pub fn gap_in_frame(&self, other: &OrientedBox) -> Vector3<f32> {
        let offset = self.offset_in_frame(other);
        let relative = self.rotation_matrix().transpose() * other.rotation_matrix();
        let hb = relative.abs() * other.half_extents;
        Vector3::from_fn(|k, _| (offset[k].abs() - self.half_extents[k] - hb[k]).max(0.0))
    }
}

fn sign(corner: usize, axis: usize) -> f32 {
    if corner >> axis & 1 == 1 {
        1.0
    } else {
        -1.0
    }
}

/// Centre distance and surface gap (0 when the boxes touch or overlap) of `a → b`. For an
/// oriented box the gap is measured in `a`'s frame ([`OrientedBox::gap_in_frame`]); for
/// two axis-aligned boxes it is the per-axis gap of the world boxes.
pub fn box_distances(a: &ObjectBox, b: &ObjectBox) -> (f32, f32) {
    if a.orientation.is_empty() && b.orientation.is_empty() {
        let (mut d2, mut g2) = (0.0f32, 0.0f32);
        for k in 0..a.center.len() {
            let dc = a.center[k] - b.center[k];
            d2 += dc * dc;
            let gap = (dc.abs() - a.half_extents[k] - b.half_extents[k]).max(0.0);
            g2 += gap * gap;
        }
        return (d2.sqrt(), g2.sqrt());
    }
    let (oa, ob) = (OrientedBox::new(a), OrientedBox::new(b));
    let mut d2 = 0.0f32;
    for k in 0..a.center.len() {
        let dc = a.center[k] - b.center[k];
        d2 += dc * dc;
    }
    (d2.sqrt(), oa.gap_in_frame(&ob).norm())
}

/// Half extents of the object's world axis-aligned box, written into `out` (`dim` values):
/// its own for an axis-aligned box, `|R|·h` for an oriented one.
pub fn world_half_extents(o: &ObjectBox, out: &mut [f32]) {
    if o.orientation.is_empty() {
        out.copy_from_slice(&o.half_extents);
    } else {
        let h = OrientedBox::new(o).aabb_half_extents();
        out.copy_from_slice(&h.as_slice()[..out.len()]);
    }
}

/// Generalised IoU of the world axis-aligned boxes of `a` and `b` (an oriented box's
/// AABB), 2D or 3D: `IoU − (enclosing − union) / enclosing`, union and enclosing volume
/// clamped by 1e-6 as in the reconstruction loss (DESIGN 2.4). In [−1, 1]; 1 for
/// identical boxes.
pub fn giou(a: &ObjectBox, b: &ObjectBox) -> f32 {
    let d = a.center.len();
    let (mut ha, mut hb) = ([0.0f32; 3], [0.0f32; 3]);
    world_half_extents(a, &mut ha[..d]);
    world_half_extents(b, &mut hb[..d]);
    let (mut inter, mut va, mut vb, mut encl) = (1.0f32, 1.0f32, 1.0f32, 1.0f32);
    for k in 0..d {
        let (amin, amax) = (a.center[k] - ha[k], a.center[k] + ha[k]);
        let (bmin, bmax) = (b.center[k] - hb[k], b.center[k] + hb[k]);
        inter *= (amax.min(bmax) - amin.max(bmin)).max(0.0);
        encl *= amax.max(bmax) - amin.min(bmin);
        va *= 2.0 * ha[k];
        vb *= 2.0 * hb[k];
    }
    let union = (va + vb - inter).max(1e-6);
    let encl = encl.max(1e-6);
    inter / union - (encl - union) / encl
}

/// How far `upper`'s box bottom is above `lower`'s box top along z (negative: it reaches into
/// it), when their world boxes overlap in x and y; `None` for 2D boxes or footprints apart
/// (one cannot press on the other). World boxes as the edge features use them.
pub fn clearance_above(upper: &ObjectBox, lower: &ObjectBox) -> Option<f32> {
    if upper.center.len() < 3 || lower.center.len() < 3 {
        return None;
    }
    let (mut hu, mut hl) = ([0.0f32; 3], [0.0f32; 3]);
    world_half_extents(upper, &mut hu);
    world_half_extents(lower, &mut hl);
    let apart = (0..2).any(|k| (upper.center[k] - lower.center[k]).abs() > hu[k] + hl[k]);
    (!apart).then(|| (upper.center[2] - hu[2]) - (lower.center[2] + hl[2]))
}

/// Euclidean distance.
pub fn l2(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f32>()
        .sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn clearance_is_measured_only_over_a_shared_footprint() {
        let b = |c: [f32; 3], h: [f32; 3]| ObjectBox {
            id: "b".into(),
            class: "c".into(),
            robot: false,
            center: c.to_vec(),
            half_extents: h.to_vec(),
            orientation: vec![],
        };
        let cube = b([0.0, 0.0, 0.06], [0.02; 3]);
        // A hand 1 cm above the cube's top, then pressed 1 cm into it.
        let hand = b([0.01, 0.0, 0.10], [0.03, 0.03, 0.01]);
        assert!((clearance_above(&hand, &cube).unwrap() - 0.01).abs() < 1e-6);
        let pressed = b([0.01, 0.0, 0.08], [0.03, 0.03, 0.01]);
        assert!((clearance_above(&pressed, &cube).unwrap() + 0.01).abs() < 1e-6);
        // Beside the cube (footprints apart in x), or in 2D: nothing to press.
        let beside = b([0.06, 0.0, 0.05], [0.03, 0.03, 0.01]);
        assert_eq!(clearance_above(&beside, &cube), None);
        let flat = ObjectBox {
            center: vec![0.0, 0.0],
            half_extents: vec![0.02, 0.02],
            ..cube.clone()
        };
        assert_eq!(clearance_above(&flat, &flat), None);
    }

    fn boxed(c: &[f32], h: &[f32], q: &[f32]) -> ObjectBox {
        ObjectBox {
            id: "b".into(),
            class: "c".into(),
            robot: false,
            center: c.to_vec(),
            half_extents: h.to_vec(),
            orientation: q.to_vec(),
        }
    }

    fn random_box(rng: &mut ChaCha8Rng, dim: usize) -> ObjectBox {
        let c: Vec<f32> = (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        let h: Vec<f32> = (0..dim).map(|_| rng.random_range(0.0..0.5)).collect();
        boxed(&c, &h, &[])
    }

    fn random_quaternion(rng: &mut ChaCha8Rng) -> Vec<f32> {
        let q: Vec<f32> = (0..4).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        let n = q.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-3);
        q.iter().map(|v| v / n).collect()
    }

    /// `box_distances` before this module existed.
    fn legacy(a: &ObjectBox, b: &ObjectBox) -> (f32, f32, Vec<f32>) {
        let (mut d2, mut g2, mut gaps) = (0.0f32, 0.0f32, vec![]);
        for k in 0..a.center.len() {
            let dc = a.center[k] - b.center[k];
            d2 += dc * dc;
            let gap = (dc.abs() - a.half_extents[k] - b.half_extents[k]).max(0.0);
            g2 += gap * gap;
            gaps.push(gap);
        }
        (d2.sqrt(), g2.sqrt(), gaps)
    }

    #[test]
    fn axis_aligned_gap_is_exactly_the_legacy_one() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for dim in [2, 3] {
            for _ in 0..2000 {
                let (a, b) = (random_box(&mut rng, dim), random_box(&mut rng, dim));
                let (d, g, gaps) = legacy(&a, &b);
                assert_eq!(box_distances(&a, &b), (d, g));
                // The oriented path with identity rotations: the same per-axis gaps, bit for bit.
                let (oa, ob) = (OrientedBox::new(&a), OrientedBox::new(&b));
                let got = oa.gap_in_frame(&ob);
                for k in 0..dim {
                    assert_eq!(got[k].to_bits(), gaps[k].to_bits(), "{a:?} {b:?} axis {k}");
                }
                if dim == 2 {
                    assert_eq!(got[2], 0.0, "no gap along an axis a 2D box does not have");
                }
                // And an explicit identity quaternion changes nothing.
                if dim == 3 {
                    let q = [1.0, 0.0, 0.0, 0.0];
                    let (qa, qb) = (
                        ObjectBox {
                            orientation: q.to_vec(),
                            ..a.clone()
                        },
                        ObjectBox {
                            orientation: q.to_vec(),
                            ..b.clone()
                        },
                    );
                    assert_eq!(box_distances(&qa, &qb), (d, g));
                    assert_eq!(
                        OrientedBox::new(&qa).offset_in_frame(&OrientedBox::new(&qb)),
                        ob.center - oa.center
                    );
                }
            }
        }
    }

    #[test]
    fn yawed_box_corners_aabb_and_frame_offset() {
        let s = std::f32::consts::FRAC_1_SQRT_2;
        // 45° about z: a 2 × 1 × 0.5 (half) box.
        let a = OrientedBox::new(&boxed(
            &[1.0, 2.0, 3.0],
            &[2.0, 1.0, 0.5],
            &[
                (std::f32::consts::FRAC_PI_8).cos(),
                0.0,
                0.0,
                (std::f32::consts::FRAC_PI_8).sin(),
            ],
        ));
        let h = a.aabb_half_extents();
        assert!(
            (h[0] - 3.0 * s).abs() < 1e-5
                && (h[1] - 3.0 * s).abs() < 1e-5
                && (h[2] - 0.5).abs() < 1e-6,
            "{h}"
        );
        // The AABB of the corners is the one |R|·h says.
        let corners = a.corners();
        for k in 0..3 {
            let lo = corners.iter().map(|c| c[k]).fold(f32::INFINITY, f32::min);
            let hi = corners
                .iter()
                .map(|c| c[k])
                .fold(f32::NEG_INFINITY, f32::max);
            assert!(
                (0.5 * (lo + hi) - a.center[k]).abs() < 1e-5
                    && (0.5 * (hi - lo) - h[k]).abs() < 1e-5
            );
        }
        // A point along the world diagonal (1, 1) is along a's own x axis.
        let b = OrientedBox::new(&boxed(&[1.0 + s, 2.0 + s, 3.0], &[0.0; 3], &[]));
        let o = a.offset_in_frame(&b);
        assert!(
            (o[0] - 1.0).abs() < 1e-5 && o[1].abs() < 1e-5 && o[2].abs() < 1e-6,
            "{o}"
        );
        // 90° yaw: the box's own x extent lies along world y.
        let q = OrientedBox::new(&boxed(&[0.0; 3], &[0.3, 0.1, 0.2], &[s, 0.0, 0.0, s]));
        let h = q.aabb_half_extents();
        assert!(
            (h[0] - 0.1).abs() < 1e-6 && (h[1] - 0.3).abs() < 1e-6 && (h[2] - 0.2).abs() < 1e-6,
            "{h}"
        );
    }

    #[test]
    fn oriented_gap_is_measured_in_the_first_box_frame() {
        let s = std::f32::consts::FRAC_1_SQRT_2;
        // a: a unit cube (half 0.5) yawed 45°; b: a point on its own x axis, 1 away from the centre.
        let a = boxed(
            &[0.0; 3],
            &[0.5; 3],
            &[
                (std::f32::consts::FRAC_PI_8).cos(),
                0.0,
                0.0,
                (std::f32::consts::FRAC_PI_8).sin(),
            ],
        );
        let b = boxed(&[s, s, 0.0], &[0.0; 3], &[]);
        let (d, g) = box_distances(&a, &b);
        assert!((d - 1.0).abs() < 1e-5 && (g - 0.5).abs() < 1e-5, "{d} {g}");
        // The world AABB of a would have touched b (AABB half 0.707 > 0.707 − ε): no gap there.
        let (_, aligned) = box_distances(&boxed(&[0.0; 3], &[s; 3], &[]), &b);
        assert_eq!(aligned, 0.0);
        // Two yawed boxes stacked: touching, gap 0 whatever the yaws.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..100 {
            let yaw = |t: f32| vec![(t / 2.0).cos(), 0.0, 0.0, (t / 2.0).sin()];
            let lower = boxed(
                &[0.1, 0.2, 0.02],
                &[0.02; 3],
                &yaw(rng.random_range(-3.0..3.0)),
            );
            let upper = boxed(
                &[0.1, 0.2, 0.06],
                &[0.02; 3],
                &yaw(rng.random_range(-3.0..3.0)),
            );
            assert!(box_distances(&lower, &upper).1 < 1e-6);
            assert!(box_distances(&upper, &lower).1 < 1e-6);
        }
        // Random rotations: the gap is never more than the centre distance.
        for _ in 0..500 {
            let mut a = random_box(&mut rng, 3);
            let mut b = random_box(&mut rng, 3);
            a.orientation = random_quaternion(&mut rng);
            b.orientation = random_quaternion(&mut rng);
            let (d, g) = box_distances(&a, &b);
            assert!(g.is_finite() && g >= 0.0 && g <= d + 1e-5, "{d} {g}");
        }
    }

    #[test]
    fn giou_hand_computed_and_as_the_loss_computes_it() {
        let cbox = |lo: &[f32], hi: &[f32]| {
            let c: Vec<f32> = lo.iter().zip(hi).map(|(a, b)| 0.5 * (a + b)).collect();
            let h: Vec<f32> = lo.iter().zip(hi).map(|(a, b)| 0.5 * (b - a)).collect();
            boxed(&c, &h, &[])
        };
        let close = |g: f32, want: f32| assert!((g - want).abs() < 1e-6, "{g} vs {want}");
        close(
            giou(&cbox(&[0., 0.], &[2., 2.]), &cbox(&[1., 1.], &[3., 3.])),
            1.0 / 7.0 - 2.0 / 9.0,
        );
        close(
            giou(&cbox(&[0., 0.], &[1., 1.]), &cbox(&[2., 0.], &[3., 1.])),
            -1.0 / 3.0,
        );
        close(
            giou(&cbox(&[0., 0.], &[4., 4.]), &cbox(&[1., 1.], &[2., 2.])),
            1.0 / 16.0,
        );
        close(
            giou(&cbox(&[0., 0.], &[1., 2.]), &cbox(&[0., 0.], &[1., 2.])),
            1.0,
        );
        close(
            giou(
                &cbox(&[0., 0., 0.], &[2., 2., 2.]),
                &cbox(&[1., 1., 1.], &[3., 3., 3.]),
            ),
            1.0 / 15.0 - 12.0 / 27.0,
        );
        // Degenerate boxes: the clamps keep it finite.
        assert!(giou(&cbox(&[0., 0.], &[0., 0.]), &cbox(&[0., 0.], &[0., 0.])).is_finite());
        // The reconstruction loss's tensor GIoU agrees on random boxes.
        use burn::tensor::{Tensor, TensorData};
        let dev = crate::device::inference();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for dim in [2, 3] {
            let pairs: Vec<(ObjectBox, ObjectBox)> = (0..200)
                .map(|_| (random_box(&mut rng, dim), random_box(&mut rng, dim)))
                .collect();
            let flat = |o: &ObjectBox| {
                o.center
                    .iter()
                    .chain(&o.half_extents)
                    .copied()
                    .collect::<Vec<f32>>()
            };
            let ta: Vec<f32> = pairs.iter().flat_map(|(a, _)| flat(a)).collect();
            let tb: Vec<f32> = pairs.iter().flat_map(|(_, b)| flat(b)).collect();
            let t = |v: Vec<f32>| {
                Tensor::<2>::from_data(TensorData::new(v, [pairs.len(), 2 * dim]), &dev)
            };
            let want = crate::loss::giou(t(ta), t(tb), dim)
                .into_data()
                .try_to_vec::<f32>()
                .unwrap();
            for ((a, b), w) in pairs.iter().zip(want) {
                assert!(
                    (giou(a, b) - w).abs() < 1e-5,
                    "{a:?} {b:?}: {} vs {w}",
                    giou(a, b)
                );
            }
        }
        // An oriented box counts with its world AABB.
        let s = std::f32::consts::FRAC_1_SQRT_2;
        let yawed = boxed(&[0.0; 3], &[0.3, 0.1, 0.2], &[s, 0.0, 0.0, s]);
        close(giou(&yawed, &boxed(&[0.0; 3], &[0.1, 0.3, 0.2], &[])), 1.0);
    }
}
