//! STUB: `value` (to be written).
