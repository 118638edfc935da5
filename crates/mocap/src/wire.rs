//! Bounds-checked byte cursors shared by the NatNet (little-endian) and VRPN (big-endian) codecs.
//!
//! Every read checks the remaining length first, so a decoder built on [`Reader`] cannot index
//! out of bounds: truncation surfaces as [`Truncated`], which each protocol maps into its own
//! error type with the name of the field that was cut short.

/// A read ran past the end of the input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Truncated {
    /// What was being read.
    pub(crate) what: &'static str,
    /// Bytes the read needed.
    pub(crate) needed: usize,
    /// Bytes that were left.
    pub(crate) got: usize,
}

/// Byte order of a protocol; NatNet is little-endian, VRPN is network order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Order {
    Little,
    Big,
}

/// A cursor over a borrowed buffer.
#[derive(Debug, Clone)]
pub(crate) struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    order: Order,
}

impl<'a> Reader<'a> {
    pub(crate) fn new(buf: &'a [u8], order: Order) -> Self {
        Self { buf, pos: 0, order }
    }

    pub(crate) fn remaining(&self) -> usize {
        self.buf.len().saturating_sub(self.pos)
    }

    pub(crate) fn position(&self) -> usize {
        self.pos
    }

    pub(crate) fn take(&mut self, n: usize, what: &'static str) -> Result<&'a [u8], Truncated> {
        let got = self.remaining();
        if n > got {
            return Err(Truncated {
                what,
                needed: n,
                got,
            });
        }
        let start = self.pos;
        self.pos += n;
        // `start + n <= buf.len()` was checked above; `get` keeps clippy's indexing lint happy.
        self.buf.get(start..start + n).ok_or(Truncated {
            what,
            needed: n,
            got,
        })
    }

    pub(crate) fn skip(&mut self, n: usize, what: &'static str) -> Result<(), Truncated> {
        self.take(n, what).map(|_| ())
    }

    fn array<const N: usize>(&mut self, what: &'static str) -> Result<[u8; N], Truncated> {
        let s = self.take(N, what)?;
        let mut out = [0u8; N];
        out.copy_from_slice(s);
        Ok(out)
    }

    pub(crate) fn u8(&mut self, what: &'static str) -> Result<u8, Truncated> {
        Ok(self.array::<1>(what)?[0])
    }

    pub(crate) fn u16(&mut self, what: &'static str) -> Result<u16, Truncated> {
        let b = self.array::<2>(what)?;
        Ok(match self.order {
            Order::Little => u16::from_le_bytes(b),
            Order::Big => u16::from_be_bytes(b),
        })
    }

    pub(crate) fn i16(&mut self, what: &'static str) -> Result<i16, Truncated> {
        Ok(self.u16(what)? as i16)
    }

    pub(crate) fn u32(&mut self, what: &'static str) -> Result<u32, Truncated> {
        let b = self.array::<4>(what)?;
        Ok(match self.order {
            Order::Little => u32::from_le_bytes(b),
            Order::Big => u32::from_be_bytes(b),
        })
    }

    pub(crate) fn i32(&mut self, what: &'static str) -> Result<i32, Truncated> {
        Ok(self.u32(what)? as i32)
    }

    pub(crate) fn u64(&mut self, what: &'static str) -> Result<u64, Truncated> {
        let b = self.array::<8>(what)?;
        Ok(match self.order {
            Order::Little => u64::from_le_bytes(b),
            Order::Big => u64::from_be_bytes(b),
        })
    }

    pub(crate) fn f32(&mut self, what: &'static str) -> Result<f32, Truncated> {
        Ok(f32::from_bits(self.u32(what)?))
    }

    pub(crate) fn f64(&mut self, what: &'static str) -> Result<f64, Truncated> {
        Ok(f64::from_bits(self.u64(what)?))
    }

    /// A NUL-terminated string of at most `max` bytes before the NUL. Returns the raw bytes
    /// (without the NUL) or `None` if no NUL occurs within `max + 1` bytes.
    pub(crate) fn cstr(&mut self, max: usize) -> Result<Option<&'a [u8]>, Truncated> {
        let rest = self.buf.get(self.pos..).unwrap_or(&[]);
        let window = rest.get(..rest.len().min(max + 1)).unwrap_or(rest);
        match window.iter().position(|&b| b == 0) {
            Some(n) => {
                let s = self.take(n, "string")?;
                self.skip(1, "string terminator")?;
                Ok(Some(s))
            }
            None if rest.len() <= max => Err(Truncated {
                what: "string terminator",
                needed: rest.len() + 1,
                got: rest.len(),
            }),
            None => Ok(None),
        }
    }
}

/// An append-only encoder.
#[derive(Debug, Clone)]
pub(crate) struct Writer {
    pub(crate) buf: Vec<u8>,
    order: Order,
}

impl Writer {
    pub(crate) fn new(order: Order) -> Self {
        Self {
            buf: Vec::new(),
            order,
        }
    }

    pub(crate) fn len(&self) -> usize {
        self.buf.len()
    }

    pub(crate) fn bytes(&mut self, b: &[u8]) {
        self.buf.extend_from_slice(b);
    }

    pub(crate) fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }

    pub(crate) fn u16(&mut self, v: u16) {
        match self.order {
            Order::Little => self.bytes(&v.to_le_bytes()),
            Order::Big => self.bytes(&v.to_be_bytes()),
        }
    }

    pub(crate) fn i16(&mut self, v: i16) {
        self.u16(v as u16);
    }

    pub(crate) fn u32(&mut self, v: u32) {
        match self.order {
            Order::Little => self.bytes(&v.to_le_bytes()),
            Order::Big => self.bytes(&v.to_be_bytes()),
        }
    }

    pub(crate) fn i32(&mut self, v: i32) {
        self.u32(v as u32);
    }

    pub(crate) fn u64(&mut self, v: u64) {
        match self.order {
            Order::Little => self.bytes(&v.to_le_bytes()),
            Order::Big => self.bytes(&v.to_be_bytes()),
        }
    }

    pub(crate) fn f32(&mut self, v: f32) {
        self.u32(v.to_bits());
    }

    pub(crate) fn f64(&mut self, v: f64) {
        self.u64(v.to_bits());
    }

    /// Writes `s` and a NUL terminator.
    pub(crate) fn cstr(&mut self, s: &str) {
        self.bytes(s.as_bytes());
        self.u8(0);
    }

    /// Overwrites 4 bytes at `at` with `v` (used to back-patch NatNet 4.1 size prefixes).
    pub(crate) fn patch_i32(&mut self, at: usize, v: i32) {
        let b = match self.order {
            Order::Little => v.to_le_bytes(),
            Order::Big => v.to_be_bytes(),
        };
        if let Some(dst) = self.buf.get_mut(at..at + 4) {
            dst.copy_from_slice(&b);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cstr_bounds() {
        let mut r = Reader::new(b"ab\0cd", Order::Little);
        assert_eq!(r.cstr(10).unwrap(), Some(&b"ab"[..]));
        assert!(r.cstr(10).is_err(), "no terminator before end");
        let mut r = Reader::new(b"abcdef\0", Order::Little);
        assert_eq!(r.cstr(3).unwrap(), None, "longer than max");
    }

    #[test]
    fn orders() {
        let mut r = Reader::new(&[0, 1], Order::Big);
        assert_eq!(r.u16("x").unwrap(), 1);
        let mut r = Reader::new(&[0, 1], Order::Little);
        assert_eq!(r.u16("x").unwrap(), 256);
    }
}
