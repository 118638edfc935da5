//! serde helpers (feature `serde`): byte buffers as hex strings, text as strings.

/// An `ArrayVec<u8, N>` as a lowercase hex string.
pub mod hex_bytes {
    use arrayvec::ArrayVec;
    use serde::{de::Error, Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer, const N: usize>(
        v: &ArrayVec<u8, N>,
        s: S,
    ) -> Result<S::Ok, S::Error> {
        let mut out = String::with_capacity(v.len() * 2);
        for b in v {
            out.push_str(&format!("{b:02x}"));
        }
        s.serialize_str(&out)
    }

    pub fn deserialize<'de, D: Deserializer<'de>, const N: usize>(
        d: D,
    ) -> Result<ArrayVec<u8, N>, D::Error> {
        let s = String::deserialize(d)?;
        let s: String = s.chars().filter(|c| !c.is_whitespace()).collect();
        if !s.len().is_multiple_of(2) {
            return Err(D::Error::custom("hex string has an odd number of digits"));
        }
        let mut out = ArrayVec::new();
        for i in (0..s.len()).step_by(2) {
            let byte = s
                .get(i..i + 2)
                .and_then(|h| u8::from_str_radix(h, 16).ok())
                .ok_or_else(|| D::Error::custom("invalid hex digit"))?;
            out.try_push(byte)
                .map_err(|_| D::Error::custom(format!("at most {N} bytes")))?;
        }
        Ok(out)
    }
}

/// An `ArrayVec<u8, N>` of text (possibly not UTF-8, e.g. a console line cut mid-character) as
/// a string; invalid sequences are shown as U+FFFD.
pub mod text_bytes {
    use arrayvec::ArrayVec;
    use serde::{de::Error, Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer, const N: usize>(
        v: &ArrayVec<u8, N>,
        s: S,
    ) -> Result<S::Ok, S::Error> {
        s.serialize_str(&String::from_utf8_lossy(v))
    }

    pub fn deserialize<'de, D: Deserializer<'de>, const N: usize>(
        d: D,
    ) -> Result<ArrayVec<u8, N>, D::Error> {
        let s = String::deserialize(d)?;
        let mut out = ArrayVec::new();
        out.try_extend_from_slice(s.as_bytes())
            .map_err(|_| D::Error::custom(format!("at most {N} bytes of text")))?;
        Ok(out)
    }
}
