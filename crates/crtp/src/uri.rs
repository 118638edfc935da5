//! STUB: `uri` (to be written).
