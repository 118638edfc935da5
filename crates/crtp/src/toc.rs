//! STUB: `toc` (to be written).
