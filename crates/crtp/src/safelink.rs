//! STUB: `safelink` (to be written).
