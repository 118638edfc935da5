//! Little-endian cursors used by every service's layouts.
//!
//! [`Reader`] never panics: each read checks the remaining length and names the field that was
//! cut short. [`Writer`] writes into a fixed [`MAX_PACKET`]-byte buffer and refuses to overflow.

use crate::error::{DecodeError, EncodeError};
use crate::header::MAX_PACKET;

/// A cursor over a payload.
#[derive(Debug, Clone)]
pub struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    pub fn new(buf: &'a [u8]) -> Reader<'a> {
        Reader { buf, pos: 0 }
    }

    /// Bytes not read yet.
    pub fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }

    /// Bytes read so far.
    pub fn position(&self) -> usize {
        self.pos
    }

    /// Take the next `n` bytes.
    pub fn bytes(&mut self, n: usize, what: &'static str) -> Result<&'a [u8], DecodeError> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.buf.len());
        match end.and_then(|e| self.buf.get(self.pos..e)) {
            Some(s) => {
                self.pos += n;
                Ok(s)
            }
            None => Err(DecodeError::Truncated {
                what,
                needed: self.pos + n,
                got: self.buf.len(),
            }),
        }
    }

    /// Everything left.
    pub fn rest(&mut self) -> &'a [u8] {
        let s = self.buf.get(self.pos..).unwrap_or_default();
        self.pos = self.buf.len();
        s
    }

    fn array<const N: usize>(&mut self, what: &'static str) -> Result<[u8; N], DecodeError> {
        let s = self.bytes(N, what)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }

    pub fn u8(&mut self, what: &'static str) -> Result<u8, DecodeError> {
        Ok(self.array::<1>(what)?[0])
    }
    pub fn i8(&mut self, what: &'static str) -> Result<i8, DecodeError> {
        Ok(i8::from_le_bytes(self.array(what)?))
    }
    pub fn u16(&mut self, what: &'static str) -> Result<u16, DecodeError> {
        Ok(u16::from_le_bytes(self.array(what)?))
    }
    pub fn i16(&mut self, what: &'static str) -> Result<i16, DecodeError> {
        Ok(i16::from_le_bytes(self.array(what)?))
    }
    /// A 24-bit little-endian unsigned integer (log timestamps).
    pub fn u24(&mut self, what: &'static str) -> Result<u32, DecodeError> {
        let [a, b, c] = self.array::<3>(what)?;
        Ok(u32::from_le_bytes([a, b, c, 0]))
    }
    pub fn u32(&mut self, what: &'static str) -> Result<u32, DecodeError> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }
    pub fn i32(&mut self, what: &'static str) -> Result<i32, DecodeError> {
        Ok(i32::from_le_bytes(self.array(what)?))
    }
    pub fn u64(&mut self, what: &'static str) -> Result<u64, DecodeError> {
        Ok(u64::from_le_bytes(self.array(what)?))
    }
    pub fn i64(&mut self, what: &'static str) -> Result<i64, DecodeError> {
        Ok(i64::from_le_bytes(self.array(what)?))
    }
    /// Any f32, NaN included (for telemetry, where the firmware may legitimately send NaN).
    pub fn f32(&mut self, what: &'static str) -> Result<f32, DecodeError> {
        Ok(f32::from_le_bytes(self.array(what)?))
    }
    /// An f32 that must be finite (setpoints, gains, positions).
    pub fn f32_finite(&mut self, what: &'static str) -> Result<f32, DecodeError> {
        let v = self.f32(what)?;
        if v.is_finite() {
            Ok(v)
        } else {
            Err(DecodeError::NonFinite { field: what })
        }
    }
    pub fn f64(&mut self, what: &'static str) -> Result<f64, DecodeError> {
        Ok(f64::from_le_bytes(self.array(what)?))
    }

    /// A NUL-terminated string (TOC names, param names).
    pub fn cstr(&mut self, what: &'static str) -> Result<&'a [u8], DecodeError> {
        let rest = self.buf.get(self.pos..).unwrap_or_default();
        match rest.iter().position(|&b| b == 0) {
            Some(n) => {
                let s = rest.get(..n).unwrap_or_default();
                self.pos += n + 1;
                Ok(s)
            }
            None => Err(DecodeError::Truncated {
                what,
                needed: self.buf.len() + 1,
                got: self.buf.len(),
            }),
        }
    }

    /// Succeeds only if every byte was consumed: layouts are exact.
    pub fn finish(&self, what: &'static str) -> Result<(), DecodeError> {
        if self.pos == self.buf.len() {
            Ok(())
        } else {
            Err(DecodeError::TooLong {
                what,
                len: self.buf.len(),
                max: self.pos,
            })
        }
    }
}

/// A bounded writer for one packet's payload.
#[derive(Debug, Clone)]
pub struct Writer {
    buf: [u8; MAX_PACKET],
    len: usize,
    max: usize,
}

impl Writer {
    /// A writer that accepts at most `max` bytes (never more than [`MAX_PACKET`]).
    pub fn new(max: usize) -> Writer {
        Writer {
            buf: [0; MAX_PACKET],
            len: 0,
            max: max.min(MAX_PACKET),
        }
    }

    pub fn as_slice(&self) -> &[u8] {
        self.buf.get(..self.len).unwrap_or_default()
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn bytes(&mut self, b: &[u8]) -> Result<(), EncodeError> {
        let end = self.len + b.len();
        match self.buf.get_mut(self.len..end).filter(|_| end <= self.max) {
            Some(dst) => {
                dst.copy_from_slice(b);
                self.len = end;
                Ok(())
            }
            None => Err(EncodeError::TooLong {
                what: "payload",
                len: end,
                max: self.max,
            }),
        }
    }

    pub fn u8(&mut self, v: u8) -> Result<(), EncodeError> {
        self.bytes(&[v])
    }
    pub fn i8(&mut self, v: i8) -> Result<(), EncodeError> {
        self.bytes(&v.to_le_bytes())
    }
    pub fn u16(&mut self, v: u16) -> Result<(), EncodeError> {
        self.bytes(&v.to_le_bytes())
    }
    pub fn i16(&mut self, v: i16) -> Result<(), EncodeError> {
        self.bytes(&v.to_le_bytes())
    }
    /// The low 24 bits of `v`, little-endian.
    pub fn u24(&mut self, v: u32) -> Result<(), EncodeError> {
        let b = v.to_le_bytes();
        self.bytes(&[b[0], b[1], b[2]])
    }
    pub fn u32(&mut self, v: u32) -> Result<(), EncodeError> {
        self.bytes(&v.to_le_bytes())
    }
    pub fn i32(&mut self, v: i32) -> Result<(), EncodeError> {
        self.bytes(&v.to_le_bytes())
    }
    pub fn u64(&mut self, v: u64) -> Result<(), EncodeError> {
        self.bytes(&v.to_le_bytes())
    }
    pub fn i64(&mut self, v: i64) -> Result<(), EncodeError> {
        self.bytes(&v.to_le_bytes())
    }
    pub fn f32(&mut self, v: f32) -> Result<(), EncodeError> {
        self.bytes(&v.to_le_bytes())
    }
    /// An f32 that must be finite.
    pub fn f32_finite(&mut self, v: f32, field: &'static str) -> Result<(), EncodeError> {
        if v.is_finite() {
            self.f32(v)
        } else {
            Err(EncodeError::NonFinite { field })
        }
    }
    pub fn f64(&mut self, v: f64) -> Result<(), EncodeError> {
        self.bytes(&v.to_le_bytes())
    }
    /// A string followed by its NUL terminator.
    pub fn cstr(&mut self, s: &[u8]) -> Result<(), EncodeError> {
        if s.contains(&0) {
            return Err(EncodeError::Invalid {
                field: "name",
                reason: "contains a NUL byte",
            });
        }
        self.bytes(s)?;
        self.u8(0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reader_reports_truncation() {
        let mut r = Reader::new(&[1, 2, 3]);
        assert_eq!(r.u16("a"), Ok(0x0201));
        assert_eq!(
            r.u16("b"),
            Err(DecodeError::Truncated {
                what: "b",
                needed: 4,
                got: 3
            })
        );
        assert_eq!(r.u8("c"), Ok(3));
        assert!(r.finish("x").is_ok());
    }

    #[test]
    fn reader_cstr() {
        let mut r = Reader::new(b"ab\0cd");
        assert_eq!(r.cstr("n"), Ok(&b"ab"[..]));
        assert!(r.cstr("n").is_err());
    }

    #[test]
    fn non_finite_rejected() {
        let b = f32::NAN.to_le_bytes();
        assert_eq!(
            Reader::new(&b).f32_finite("x"),
            Err(DecodeError::NonFinite { field: "x" })
        );
        assert!(Writer::new(30).f32_finite(f32::INFINITY, "x").is_err());
    }

    #[test]
    fn writer_bounded() {
        let mut w = Writer::new(3);
        assert!(w.u16(1).is_ok());
        assert!(w.u16(1).is_err());
        assert_eq!(w.as_slice(), &[1, 0]);
        assert!(w.u24(0x030201).is_err());
        let mut w = Writer::new(30);
        w.u24(0x030201).unwrap();
        assert_eq!(w.as_slice(), &[1, 2, 3]);
    }
}
