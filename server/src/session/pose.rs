//! The head's rotation as the frames carry it: the network's three rotation
//! parameters to a unit quaternion, and the quaternion to yaw, pitch and roll.

/// The rotation's 3 free parameters (the vector part) to a unit quaternion (w, x, y, z)
/// with w >= 0. A vector part longer than 1 (tanh allows up to sqrt 3) is normalised:
/// it is then a half-turn.
pub fn quaternion(v: [f32; 3]) -> [f64; 4] {
    let [x, y, z] = v.map(f64::from);
    let n2 = x * x + y * y + z * z;
    let (w, x, y, z) = if n2 > 1.0 {
        let n = n2.sqrt();
        (0.0, x / n, y / n, z / n)
    } else {
        ((1.0 - n2).sqrt(), x, y, z)
    };
    let norm = (w * w + x * x + y * y + z * z).sqrt();
    [w / norm, x / norm, y / norm, z / norm]
}

/// A unit quaternion (w, x, y, z) as head angles (yaw, pitch, roll) in radians: the
/// rotation is `Ry(yaw) · Rx(pitch) · Rz(roll)` about the quaternion's axes: x across the
/// head (a nod is pitch), y up (a turn is yaw), z forward (a tilt is roll). Pitch lies in
/// [-π/2, π/2]; for small rotations each angle is twice the matching vector component.
pub fn head_angles(q: [f64; 4]) -> [f64; 3] {
    let [w, x, y, z] = q;
    let pitch = (2.0 * (w * x - y * z)).clamp(-1.0, 1.0).asin();
    let yaw = (2.0 * (x * z + w * y)).atan2(1.0 - 2.0 * (x * x + y * y));
    let roll = (2.0 * (x * y + w * z)).atan2(1.0 - 2.0 * (x * x + z * z));
    [yaw, pitch, roll]
}
