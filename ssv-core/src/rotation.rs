//! Rotation matrices from viewpoints and the geodesic distance (SPEC section 3).
// CONTRACT STUB.
