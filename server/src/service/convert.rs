//! Wire objects to method-library objects.
use gordon_core::ObjectBox;

use crate::proto;

pub fn object(o: &proto::Object) -> ObjectBox {
    ObjectBox {
        id: o.id.clone(),
        class: o.class.clone(),
        robot: o.robot,
        center: o.center.clone(),
        half_extents: o.half_extents.clone(),
        orientation: o.orientation.clone(),
    }
}

/// Converts into a reusable buffer. Existing entries are overwritten with `clone_from`, which
/// keeps their string and vector allocations: once warm, converting a frame allocates
/// nothing.
pub fn objects_into(objects: &[proto::Object], out: &mut Vec<ObjectBox>) {
    out.truncate(objects.len());
    for (dst, o) in out.iter_mut().zip(objects) {
        dst.id.clone_from(&o.id);
        dst.class.clone_from(&o.class);
        dst.robot = o.robot;
        dst.center.clone_from(&o.center);
        dst.half_extents.clone_from(&o.half_extents);
        dst.orientation.clone_from(&o.orientation);
    }
    let have = out.len();
    out.extend(objects[have..].iter().map(object));
}
