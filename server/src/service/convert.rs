//! Wire objects to method-library objects.
use gordon_core::ObjectBox;

use crate::proto;

pub fn object(o: &proto::Object) -> ObjectBox {
    ObjectBox { id: o.id.clone(), class: o.class.clone(), robot: o.robot, center: o.center.clone(), half_extents: o.half_extents.clone() }
}

/// Converts into a reusable buffer (keeps its capacity across frames).
pub fn objects_into(objects: &[proto::Object], out: &mut Vec<ObjectBox>) {
    out.clear();
    out.extend(objects.iter().map(object));
}
