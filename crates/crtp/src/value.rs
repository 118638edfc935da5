//! Value types shared by the log (port 5) and param (port 2) services, and CRTP's errno codes.
//!
//! | type | wire | used by |
//! |---|---|---|
//! | [`LogType`] | code 1–8 (u8 u16 u32 i8 i16 i32 f32 fp16) | log TOC items, block variables |
//! | [`LogValue`] | little-endian, packed, size from [`LogType::size`] | log data packets |
//! | [`ParamType`] | TOC type byte: bits 1–0 size, 2 float, 3 unsigned, 4 extended, 5 core, 6 read-only | param TOC items, set-by-name |
//! | [`ParamValue`] | little-endian, 1/2/4/8 bytes | param read, write, set-by-name |
//! | [`Errno`] | one byte, C errno numbering | result bytes of log, param, mem replies |
//!
//! fp16 values (IEEE half) are widened to `f32` on decode, so the rest of the system never sees
//! a half-precision type.

use crate::error::{DecodeError, EncodeError};
use crate::wire::{Reader, Writer};
use arrayvec::ArrayVec;

/// Log data carries at most 26 value bytes, so never more than 26 values.
pub const MAX_LOG_VALUES: usize = 26;

/// The type of a log variable, as the log TOC and block definitions name it (reference §5.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "snake_case"))]
pub enum LogType {
    U8,
    U16,
    U32,
    I8,
    I16,
    I32,
    F32,
    /// IEEE 754 half precision, widened to `f32` by [`decode_log_values`].
    Fp16,
}

impl LogType {
    /// Every log type, in code order.
    pub const ALL: [LogType; 8] = [
        LogType::U8,
        LogType::U16,
        LogType::U32,
        LogType::I8,
        LogType::I16,
        LogType::I32,
        LogType::F32,
        LogType::Fp16,
    ];

    /// The wire code, 1–8.
    pub const fn code(self) -> u8 {
        match self {
            LogType::U8 => 1,
            LogType::U16 => 2,
            LogType::U32 => 3,
            LogType::I8 => 4,
            LogType::I16 => 5,
            LogType::I32 => 6,
            LogType::F32 => 7,
            LogType::Fp16 => 8,
        }
    }

    /// The type for a wire code, or `None` outside 1–8.
    pub const fn from_code(code: u8) -> Option<LogType> {
        Some(match code {
            1 => LogType::U8,
            2 => LogType::U16,
            3 => LogType::U32,
            4 => LogType::I8,
            5 => LogType::I16,
            6 => LogType::I32,
            7 => LogType::F32,
            8 => LogType::Fp16,
            _ => return None,
        })
    }

    /// Bytes one value takes in a log data packet.
    pub const fn size(self) -> usize {
        match self {
            LogType::U8 | LogType::I8 => 1,
            LogType::U16 | LogType::I16 | LogType::Fp16 => 2,
            LogType::U32 | LogType::I32 | LogType::F32 => 4,
        }
    }

    /// cflib's C type name (`"uint8_t"`, `"float"`, `"FP16"`), used in TOC caches and CLI input.
    pub const fn c_name(self) -> &'static str {
        match self {
            LogType::U8 => "uint8_t",
            LogType::U16 => "uint16_t",
            LogType::U32 => "uint32_t",
            LogType::I8 => "int8_t",
            LogType::I16 => "int16_t",
            LogType::I32 => "int32_t",
            LogType::F32 => "float",
            LogType::Fp16 => "FP16",
        }
    }
}

/// One value out of a log data packet.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(
    feature = "serde",
    serde(tag = "type", content = "value", rename_all = "snake_case")
)]
pub enum LogValue {
    U8(u8),
    U16(u16),
    U32(u32),
    I8(i8),
    I16(i16),
    I32(i32),
    /// Telemetry may legitimately be NaN (e.g. an estimator that has not converged), so any f32.
    F32(f32),
    /// A half-precision value, widened exactly to f32.
    Fp16(f32),
}

impl LogValue {
    pub const fn log_type(&self) -> LogType {
        match self {
            LogValue::U8(_) => LogType::U8,
            LogValue::U16(_) => LogType::U16,
            LogValue::U32(_) => LogType::U32,
            LogValue::I8(_) => LogType::I8,
            LogValue::I16(_) => LogType::I16,
            LogValue::I32(_) => LogType::I32,
            LogValue::F32(_) => LogType::F32,
            LogValue::Fp16(_) => LogType::Fp16,
        }
    }

    /// The value as f64, for display and plotting; every log type converts exactly.
    pub fn to_f64(&self) -> f64 {
        match *self {
            LogValue::U8(v) => f64::from(v),
            LogValue::U16(v) => f64::from(v),
            LogValue::U32(v) => f64::from(v),
            LogValue::I8(v) => f64::from(v),
            LogValue::I16(v) => f64::from(v),
            LogValue::I32(v) => f64::from(v),
            LogValue::F32(v) | LogValue::Fp16(v) => f64::from(v),
        }
    }

    fn read(ty: LogType, r: &mut Reader<'_>) -> Result<LogValue, DecodeError> {
        const W: &str = "log value";
        Ok(match ty {
            LogType::U8 => LogValue::U8(r.u8(W)?),
            LogType::U16 => LogValue::U16(r.u16(W)?),
            LogType::U32 => LogValue::U32(r.u32(W)?),
            LogType::I8 => LogValue::I8(r.i8(W)?),
            LogType::I16 => LogValue::I16(r.i16(W)?),
            LogType::I32 => LogValue::I32(r.i32(W)?),
            LogType::F32 => LogValue::F32(r.f32(W)?),
            LogType::Fp16 => LogValue::Fp16(half::f16::from_bits(r.u16(W)?).to_f32()),
        })
    }

    /// Write the value as a log data packet carries it (used by simulators and tests). An fp16
    /// value is rounded to the nearest half.
    pub fn encode(&self, w: &mut Writer) -> Result<(), EncodeError> {
        match *self {
            LogValue::U8(v) => w.u8(v),
            LogValue::U16(v) => w.u16(v),
            LogValue::U32(v) => w.u32(v),
            LogValue::I8(v) => w.i8(v),
            LogValue::I16(v) => w.i16(v),
            LogValue::I32(v) => w.i32(v),
            LogValue::F32(v) => w.f32(v),
            LogValue::Fp16(v) => w.u16(half::f16::from_f32(v).to_bits()),
        }
    }
}

/// Decode the values of a log data packet, given the block's fetch types in block order.
///
/// The layout is exact: fewer bytes than the types need is `Truncated`, more is `TooLong` (the
/// block definition and the data disagree, so nothing in the packet can be trusted).
pub fn decode_log_values(
    types: &[LogType],
    data: &[u8],
) -> Result<ArrayVec<LogValue, MAX_LOG_VALUES>, DecodeError> {
    if types.len() > MAX_LOG_VALUES {
        return Err(DecodeError::TooLong {
            what: "log block types",
            len: types.len(),
            max: MAX_LOG_VALUES,
        });
    }
    let mut r = Reader::new(data);
    let mut out = ArrayVec::new();
    for &ty in types {
        let v = LogValue::read(ty, &mut r)?;
        out.try_push(v).map_err(|_| DecodeError::TooLong {
            what: "log block types",
            len: types.len(),
            max: MAX_LOG_VALUES,
        })?;
    }
    r.finish("log values")?;
    Ok(out)
}

/// The value kind of a parameter: the low nibble of its TOC type byte (reference §6.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "snake_case"))]
pub enum ParamKind {
    U8,
    U16,
    U32,
    U64,
    I8,
    I16,
    I32,
    I64,
    Fp16,
    F32,
    F64,
}

impl ParamKind {
    pub const ALL: [ParamKind; 11] = [
        ParamKind::U8,
        ParamKind::U16,
        ParamKind::U32,
        ParamKind::U64,
        ParamKind::I8,
        ParamKind::I16,
        ParamKind::I32,
        ParamKind::I64,
        ParamKind::Fp16,
        ParamKind::F32,
        ParamKind::F64,
    ];

    /// The low nibble of the type byte.
    pub const fn nibble(self) -> u8 {
        match self {
            ParamKind::U8 => 0x08,
            ParamKind::U16 => 0x09,
            ParamKind::U32 => 0x0A,
            ParamKind::U64 => 0x0B,
            ParamKind::I8 => 0x00,
            ParamKind::I16 => 0x01,
            ParamKind::I32 => 0x02,
            ParamKind::I64 => 0x03,
            ParamKind::Fp16 => 0x05,
            ParamKind::F32 => 0x06,
            ParamKind::F64 => 0x07,
        }
    }

    /// The kind for a low nibble (higher bits ignored). `None` for the combinations the
    /// firmware never uses: a 1-byte float (0x04) and unsigned floats (0x0C–0x0F).
    pub const fn from_nibble(b: u8) -> Option<ParamKind> {
        Some(match b & 0x0F {
            0x08 => ParamKind::U8,
            0x09 => ParamKind::U16,
            0x0A => ParamKind::U32,
            0x0B => ParamKind::U64,
            0x00 => ParamKind::I8,
            0x01 => ParamKind::I16,
            0x02 => ParamKind::I32,
            0x03 => ParamKind::I64,
            0x05 => ParamKind::Fp16,
            0x06 => ParamKind::F32,
            0x07 => ParamKind::F64,
            _ => return None,
        })
    }

    /// Value size in bytes: `1 << (bits 1..0)`.
    pub const fn size(self) -> usize {
        1 << (self.nibble() & 0x03)
    }

    pub const fn is_float(self) -> bool {
        self.nibble() & 0x04 != 0
    }

    pub const fn is_unsigned(self) -> bool {
        self.nibble() & 0x08 != 0
    }
}

/// A param TOC type byte, split into its kind and flag bits.
///
/// Bit 7 marks group entries in the firmware's table; it never appears in a TOC item, so
/// [`ParamType::from_byte`] rejects it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct ParamType {
    pub kind: ParamKind,
    /// Bit 4: the param has an extended type (query with misc GET_EXTENDED_TYPE_V2).
    #[cfg_attr(feature = "serde", serde(default))]
    pub extended: bool,
    /// Bit 5: part of the stable (core) API.
    #[cfg_attr(feature = "serde", serde(default))]
    pub core: bool,
    /// Bit 6: writes are ignored, without a reply.
    #[cfg_attr(feature = "serde", serde(default))]
    pub read_only: bool,
}

impl ParamType {
    const EXTENDED: u8 = 1 << 4;
    const CORE: u8 = 1 << 5;
    const READ_ONLY: u8 = 1 << 6;
    const GROUP: u8 = 1 << 7;

    /// A type with no flag bits set.
    pub const fn plain(kind: ParamKind) -> ParamType {
        ParamType {
            kind,
            extended: false,
            core: false,
            read_only: false,
        }
    }

    /// Split a type byte; unknown kinds and the group bit are errors.
    pub fn from_byte(b: u8) -> Result<ParamType, DecodeError> {
        if b & Self::GROUP != 0 {
            return Err(DecodeError::Invalid {
                field: "param type",
                reason: "group marker bit set in an item type",
            });
        }
        let kind = ParamKind::from_nibble(b).ok_or(DecodeError::UnknownType {
            port: crate::header::Port::PARAM.get(),
            what: "param type",
            value: b,
        })?;
        Ok(ParamType {
            kind,
            extended: b & Self::EXTENDED != 0,
            core: b & Self::CORE != 0,
            read_only: b & Self::READ_ONLY != 0,
        })
    }

    pub const fn to_byte(self) -> u8 {
        let mut b = self.kind.nibble();
        if self.extended {
            b |= Self::EXTENDED;
        }
        if self.core {
            b |= Self::CORE;
        }
        if self.read_only {
            b |= Self::READ_ONLY;
        }
        b
    }
}

impl From<ParamType> for ParamKind {
    fn from(t: ParamType) -> ParamKind {
        t.kind
    }
}

/// A parameter value, typed.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(
    feature = "serde",
    serde(tag = "type", content = "value", rename_all = "snake_case")
)]
pub enum ParamValue {
    U8(u8),
    U16(u16),
    U32(u32),
    U64(u64),
    I8(i8),
    I16(i16),
    I32(i32),
    I64(i64),
    /// A half-precision param, widened exactly to f32; encoding rounds to the nearest half.
    Fp16(f32),
    F32(f32),
    F64(f64),
}

impl ParamValue {
    /// Decode exactly one value of `kind` (a [`ParamKind`] or a [`ParamType`]) from `bytes`.
    ///
    /// Floats may be NaN: a param read reports what the firmware holds.
    pub fn decode(kind: impl Into<ParamKind>, bytes: &[u8]) -> Result<ParamValue, DecodeError> {
        let mut r = Reader::new(bytes);
        let v = Self::read(kind.into(), &mut r)?;
        r.finish("param value")?;
        Ok(v)
    }

    /// Read one value of `kind` from a cursor (for layouts where the value is followed by more).
    pub fn read(kind: ParamKind, r: &mut Reader<'_>) -> Result<ParamValue, DecodeError> {
        const W: &str = "param value";
        Ok(match kind {
            ParamKind::U8 => ParamValue::U8(r.u8(W)?),
            ParamKind::U16 => ParamValue::U16(r.u16(W)?),
            ParamKind::U32 => ParamValue::U32(r.u32(W)?),
            ParamKind::U64 => ParamValue::U64(r.u64(W)?),
            ParamKind::I8 => ParamValue::I8(r.i8(W)?),
            ParamKind::I16 => ParamValue::I16(r.i16(W)?),
            ParamKind::I32 => ParamValue::I32(r.i32(W)?),
            ParamKind::I64 => ParamValue::I64(r.i64(W)?),
            ParamKind::Fp16 => ParamValue::Fp16(half::f16::from_bits(r.u16(W)?).to_f32()),
            ParamKind::F32 => ParamValue::F32(r.f32(W)?),
            ParamKind::F64 => ParamValue::F64(r.f64(W)?),
        })
    }

    /// Write the value little-endian in its type's size.
    pub fn encode(&self, w: &mut Writer) -> Result<(), EncodeError> {
        match *self {
            ParamValue::U8(v) => w.u8(v),
            ParamValue::U16(v) => w.u16(v),
            ParamValue::U32(v) => w.u32(v),
            ParamValue::U64(v) => w.u64(v),
            ParamValue::I8(v) => w.i8(v),
            ParamValue::I16(v) => w.i16(v),
            ParamValue::I32(v) => w.i32(v),
            ParamValue::I64(v) => w.i64(v),
            ParamValue::Fp16(v) => w.u16(half::f16::from_f32(v).to_bits()),
            ParamValue::F32(v) => w.f32(v),
            ParamValue::F64(v) => w.f64(v),
        }
    }

    /// The value's wire bytes (1, 2, 4 or 8), for layouts that keep values as bytes.
    pub fn to_bytes(&self) -> ArrayVec<u8, 8> {
        let mut w = Writer::new(8);
        // Cannot fail: no value is longer than 8 bytes.
        let _ = self.encode(&mut w);
        let mut out = ArrayVec::new();
        let _ = out.try_extend_from_slice(w.as_slice());
        out
    }

    pub const fn kind(&self) -> ParamKind {
        match self {
            ParamValue::U8(_) => ParamKind::U8,
            ParamValue::U16(_) => ParamKind::U16,
            ParamValue::U32(_) => ParamKind::U32,
            ParamValue::U64(_) => ParamKind::U64,
            ParamValue::I8(_) => ParamKind::I8,
            ParamValue::I16(_) => ParamKind::I16,
            ParamValue::I32(_) => ParamKind::I32,
            ParamValue::I64(_) => ParamKind::I64,
            ParamValue::Fp16(_) => ParamKind::Fp16,
            ParamValue::F32(_) => ParamKind::F32,
            ParamValue::F64(_) => ParamKind::F64,
        }
    }

    /// The value as f64 for display. 64-bit integers beyond 2^53 lose precision.
    #[allow(clippy::cast_precision_loss)]
    pub fn to_f64(&self) -> f64 {
        match *self {
            ParamValue::U8(v) => f64::from(v),
            ParamValue::U16(v) => f64::from(v),
            ParamValue::U32(v) => f64::from(v),
            ParamValue::U64(v) => v as f64,
            ParamValue::I8(v) => f64::from(v),
            ParamValue::I16(v) => f64::from(v),
            ParamValue::I32(v) => f64::from(v),
            ParamValue::I64(v) => v as f64,
            ParamValue::Fp16(v) | ParamValue::F32(v) => f64::from(v),
            ParamValue::F64(v) => v,
        }
    }

    /// A value of `kind` from an f64 (CLI input, `param set`). Integers must be whole and in
    /// range; floats must be finite, because a NaN gain is never what an operator meant.
    #[allow(
        clippy::cast_possible_truncation,
        clippy::cast_sign_loss,
        clippy::cast_precision_loss
    )]
    pub fn from_f64(kind: ParamKind, v: f64) -> Result<ParamValue, EncodeError> {
        if !v.is_finite() {
            return Err(EncodeError::NonFinite {
                field: "param value",
            });
        }
        let out_of_range = EncodeError::Invalid {
            field: "param value",
            reason: "out of range for the param type",
        };
        if !kind.is_float() && v.fract() != 0.0 {
            return Err(EncodeError::Invalid {
                field: "param value",
                reason: "not a whole number",
            });
        }
        // Range checks in f64; `as` then cannot saturate. 2^63 and 2^64 are exact in f64.
        let int_in = |lo: f64, hi_exclusive: f64| v >= lo && v < hi_exclusive;
        Ok(match kind {
            ParamKind::U8 if int_in(0.0, 256.0) => ParamValue::U8(v as u8),
            ParamKind::U16 if int_in(0.0, 65536.0) => ParamValue::U16(v as u16),
            ParamKind::U32 if int_in(0.0, 4_294_967_296.0) => ParamValue::U32(v as u32),
            ParamKind::U64 if int_in(0.0, 18_446_744_073_709_551_616.0) => {
                ParamValue::U64(v as u64)
            }
            ParamKind::I8 if int_in(-128.0, 128.0) => ParamValue::I8(v as i8),
            ParamKind::I16 if int_in(-32768.0, 32768.0) => ParamValue::I16(v as i16),
            ParamKind::I32 if int_in(-2_147_483_648.0, 2_147_483_648.0) => {
                ParamValue::I32(v as i32)
            }
            ParamKind::I64 if int_in(-9_223_372_036_854_775_808.0, 9_223_372_036_854_775_808.0) => {
                ParamValue::I64(v as i64)
            }
            ParamKind::Fp16 if v.abs() <= 65504.0 => ParamValue::Fp16(v as f32),
            ParamKind::F32 if v.abs() <= f64::from(f32::MAX) => ParamValue::F32(v as f32),
            ParamKind::F64 => ParamValue::F64(v),
            _ => return Err(out_of_range),
        })
    }
}

/// A result or status byte: 0 for success, else a C errno number (reference conventions).
///
/// Codes this crate does not name are kept as [`Errno::Other`], so nothing is lost. In JSON a
/// named code is its lowercase errno name (`"ok"`, `"enoent"`), any other code a number.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "lowercase"))]
pub enum Errno {
    /// 0.
    Ok,
    /// 2: no such block, variable, param or memory.
    Enoent,
    /// 5: I/O error (memory read failed).
    Eio,
    /// 7: a log block's values would exceed 26 bytes.
    E2big,
    /// 8: unknown command.
    Enoexec,
    /// 12: no free log block or operation slot.
    Enomem,
    /// 13: the param is read-only.
    Eacces,
    /// 16: busy (e.g. the supervisor blocks the command).
    Ebusy,
    /// 17: the log block id is in use (cflib treats this as success).
    Eexist,
    /// 22: invalid argument (e.g. set-by-name type mismatch, a NaN gain).
    Einval,
    /// 34: out of range (thesis ports: PID index, SGSF block, computation rate).
    Erange,
    /// Any other code, kept as sent.
    #[cfg_attr(feature = "serde", serde(untagged))]
    Other(u8),
}

impl Errno {
    pub const fn from_code(code: u8) -> Errno {
        match code {
            0 => Errno::Ok,
            2 => Errno::Enoent,
            5 => Errno::Eio,
            7 => Errno::E2big,
            8 => Errno::Enoexec,
            12 => Errno::Enomem,
            13 => Errno::Eacces,
            16 => Errno::Ebusy,
            17 => Errno::Eexist,
            22 => Errno::Einval,
            34 => Errno::Erange,
            n => Errno::Other(n),
        }
    }

    pub const fn code(self) -> u8 {
        match self {
            Errno::Ok => 0,
            Errno::Enoent => 2,
            Errno::Eio => 5,
            Errno::E2big => 7,
            Errno::Enoexec => 8,
            Errno::Enomem => 12,
            Errno::Eacces => 13,
            Errno::Ebusy => 16,
            Errno::Eexist => 17,
            Errno::Einval => 22,
            Errno::Erange => 34,
            Errno::Other(n) => n,
        }
    }

    pub const fn is_ok(self) -> bool {
        self.code() == 0
    }

    /// The canonical value for this code: `Other(2)` and `Enoent` mean the same byte, and
    /// decoders only ever produce the named form.
    pub const fn normalized(self) -> Errno {
        Errno::from_code(self.code())
    }
}

impl From<u8> for Errno {
    fn from(code: u8) -> Errno {
        Errno::from_code(code)
    }
}

impl From<Errno> for u8 {
    fn from(e: Errno) -> u8 {
        e.code()
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use proptest::prelude::*;

    pub(crate) fn any_log_type() -> impl Strategy<Value = LogType> {
        proptest::sample::select(LogType::ALL.to_vec())
    }

    pub(crate) fn any_param_kind() -> impl Strategy<Value = ParamKind> {
        proptest::sample::select(ParamKind::ALL.to_vec())
    }

    pub(crate) fn any_param_type() -> impl Strategy<Value = ParamType> {
        (
            any_param_kind(),
            any::<bool>(),
            any::<bool>(),
            any::<bool>(),
        )
            .prop_map(|(kind, extended, core, read_only)| ParamType {
                kind,
                extended,
                core,
                read_only,
            })
    }

    /// Values that survive a wire round trip exactly: finite floats, fp16 values that are halves.
    pub(crate) fn any_param_value() -> impl Strategy<Value = ParamValue> {
        prop_oneof![
            any::<u8>().prop_map(ParamValue::U8),
            any::<u16>().prop_map(ParamValue::U16),
            any::<u32>().prop_map(ParamValue::U32),
            any::<u64>().prop_map(ParamValue::U64),
            any::<i8>().prop_map(ParamValue::I8),
            any::<i16>().prop_map(ParamValue::I16),
            any::<i32>().prop_map(ParamValue::I32),
            any::<i64>().prop_map(ParamValue::I64),
            any::<u16>()
                .prop_map(|b| half::f16::from_bits(b).to_f32())
                .prop_filter("finite", |v| v.is_finite())
                .prop_map(ParamValue::Fp16),
            any::<f32>()
                .prop_filter("finite", |v| v.is_finite())
                .prop_map(ParamValue::F32),
            any::<f64>()
                .prop_filter("finite", |v| v.is_finite())
                .prop_map(ParamValue::F64),
        ]
    }

    #[test]
    fn log_type_codes() {
        for (i, t) in LogType::ALL.iter().enumerate() {
            assert_eq!(usize::from(t.code()), i + 1);
            assert_eq!(LogType::from_code(t.code()), Some(*t));
        }
        assert_eq!(LogType::from_code(0), None);
        assert_eq!(LogType::from_code(9), None);
        assert_eq!(LogType::Fp16.size(), 2);
        assert_eq!(LogType::F32.size(), 4);
    }

    #[test]
    fn log_values_golden() {
        // u8 7, i16 -2, f32 1.5, fp16 0x3C00 (1.0)
        let data = [0x07, 0xFE, 0xFF, 0x00, 0x00, 0xC0, 0x3F, 0x00, 0x3C];
        let types = [LogType::U8, LogType::I16, LogType::F32, LogType::Fp16];
        let v = decode_log_values(&types, &data).unwrap();
        assert_eq!(
            v.as_slice(),
            &[
                LogValue::U8(7),
                LogValue::I16(-2),
                LogValue::F32(1.5),
                LogValue::Fp16(1.0)
            ]
        );
        assert_eq!(v[3].to_f64(), 1.0);
    }

    #[test]
    fn log_values_errors() {
        assert!(matches!(
            decode_log_values(&[LogType::U32], &[1, 2, 3]),
            Err(DecodeError::Truncated { .. })
        ));
        assert!(matches!(
            decode_log_values(&[LogType::U8], &[1, 2]),
            Err(DecodeError::TooLong { .. })
        ));
        assert!(matches!(
            decode_log_values(&[LogType::U8; 27], &[0; 27]),
            Err(DecodeError::TooLong { .. })
        ));
        // NaN is telemetry, not an error.
        let nan = f32::NAN.to_le_bytes();
        assert!(decode_log_values(&[LogType::F32], &nan).is_ok());
    }

    #[test]
    fn param_type_bits() {
        let t = ParamType::from_byte(0x08 | 0x40).unwrap();
        assert_eq!(t.kind, ParamKind::U8);
        assert!(t.read_only && !t.core && !t.extended);
        assert_eq!(t.to_byte(), 0x48);
        assert_eq!(ParamType::from_byte(0x26).unwrap().kind, ParamKind::F32);
        assert!(ParamType::from_byte(0x26).unwrap().core);
        assert!(matches!(
            ParamType::from_byte(0x04),
            Err(DecodeError::UnknownType { value: 4, .. })
        ));
        assert!(matches!(
            ParamType::from_byte(0x0C),
            Err(DecodeError::UnknownType { .. })
        ));
        assert!(matches!(
            ParamType::from_byte(0x81),
            Err(DecodeError::Invalid { .. })
        ));
        for k in ParamKind::ALL {
            assert_eq!(ParamKind::from_nibble(k.nibble()), Some(k));
        }
        assert_eq!(ParamKind::U64.size(), 8);
        assert_eq!(ParamKind::Fp16.size(), 2);
        assert_eq!(ParamKind::F64.size(), 8);
        assert!(ParamKind::Fp16.is_float() && !ParamKind::U8.is_float());
    }

    #[test]
    fn param_value_golden() {
        assert_eq!(
            ParamValue::decode(ParamKind::F32, &[0x00, 0x00, 0x80, 0x3F]),
            Ok(ParamValue::F32(1.0))
        );
        assert_eq!(
            ParamValue::decode(ParamKind::I16, &[0xFF, 0xFF]),
            Ok(ParamValue::I16(-1))
        );
        assert_eq!(
            ParamValue::decode(ParamKind::Fp16, &[0x00, 0xC0]),
            Ok(ParamValue::Fp16(-2.0))
        );
        assert_eq!(ParamValue::U16(0x1234).to_bytes().as_slice(), &[0x34, 0x12]);
        assert!(matches!(
            ParamValue::decode(ParamKind::U32, &[1, 2]),
            Err(DecodeError::Truncated { .. })
        ));
        assert!(matches!(
            ParamValue::decode(ParamKind::U8, &[1, 2]),
            Err(DecodeError::TooLong { .. })
        ));
    }

    #[test]
    fn param_value_from_f64() {
        assert_eq!(
            ParamValue::from_f64(ParamKind::U8, 255.0),
            Ok(ParamValue::U8(255))
        );
        assert!(ParamValue::from_f64(ParamKind::U8, 256.0).is_err());
        assert!(ParamValue::from_f64(ParamKind::U8, -1.0).is_err());
        assert!(ParamValue::from_f64(ParamKind::I8, 1.5).is_err());
        assert!(ParamValue::from_f64(ParamKind::F32, f64::NAN).is_err());
        assert_eq!(
            ParamValue::from_f64(ParamKind::I64, -5.0),
            Ok(ParamValue::I64(-5))
        );
        assert_eq!(
            ParamValue::from_f64(ParamKind::F32, 0.25),
            Ok(ParamValue::F32(0.25))
        );
    }

    #[test]
    fn errno_codes() {
        for c in 0..=255u8 {
            assert_eq!(Errno::from_code(c).code(), c);
        }
        assert_eq!(Errno::from_code(17), Errno::Eexist);
        assert_eq!(Errno::Other(2).normalized(), Errno::Enoent);
    }

    #[cfg(feature = "serde")]
    #[test]
    fn serde_shapes() {
        assert_eq!(serde_json::to_string(&LogType::Fp16).unwrap(), "\"fp16\"");
        assert_eq!(serde_json::to_string(&Errno::Enoent).unwrap(), "\"enoent\"");
        assert_eq!(serde_json::to_string(&Errno::Other(99)).unwrap(), "99");
        assert_eq!(
            serde_json::from_str::<Errno>("99").unwrap(),
            Errno::Other(99)
        );
        assert_eq!(serde_json::from_str::<Errno>("\"ok\"").unwrap(), Errno::Ok);
        assert_eq!(
            serde_json::to_string(&ParamValue::F32(1.5)).unwrap(),
            r#"{"type":"f32","value":1.5}"#
        );
        let t: ParamType = serde_json::from_str(r#"{"kind":"u8"}"#).unwrap();
        assert_eq!(t, ParamType::plain(ParamKind::U8));
    }

    proptest! {
        #[test]
        fn param_value_round_trip(v in any_param_value()) {
            let b = v.to_bytes();
            prop_assert_eq!(b.len(), v.kind().size());
            prop_assert_eq!(ParamValue::decode(v.kind(), &b), Ok(v));
        }

        #[test]
        fn param_type_round_trip(t in any_param_type()) {
            prop_assert_eq!(ParamType::from_byte(t.to_byte()), Ok(t));
        }

        #[test]
        fn param_type_never_panics(b in any::<u8>()) {
            if let Ok(t) = ParamType::from_byte(b) {
                prop_assert_eq!(t.to_byte(), b);
            }
        }

        #[test]
        fn log_values_round_trip(types in proptest::collection::vec(any_log_type(), 0..8),
                                 seed in proptest::collection::vec(any::<u8>(), 32)) {
            let n: usize = types.iter().map(|t| t.size()).sum();
            let data = &seed[..n];
            let vals = decode_log_values(&types, data).unwrap();
            let mut w = Writer::new(32);
            for v in &vals {
                v.encode(&mut w).unwrap();
            }
            // Bytes round trip exactly, except fp16 NaN payloads, which widening may change.
            let fp16_nan = vals.iter().any(|v| matches!(v, LogValue::Fp16(x) if x.is_nan()));
            if !fp16_nan {
                prop_assert_eq!(w.as_slice(), data);
            }
            let back = decode_log_values(&types, w.as_slice()).unwrap();
            prop_assert_eq!(back.len(), vals.len());
        }

        #[test]
        fn log_values_never_panic(types in proptest::collection::vec(any_log_type(), 0..30),
                                  data in proptest::collection::vec(any::<u8>(), 0..40)) {
            let _ = decode_log_values(&types, &data);
        }
    }
}
