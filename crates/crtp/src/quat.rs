//! STUB: `quat` (to be written).
