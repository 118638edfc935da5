//! STUB: `usb` (to be written).
