//! `network.default_link` and `[[network.edge_link]] link`: netemu's [`netemu::LinkModel`]
//! in the config's keys.
//!
//! The file does not spell netemu's fields: delays are `delay_ms` and `jitter_ms`;
//! netemu's one `Loss` is two keys, `loss` (independent) and `burst` (Gilbert–Elliott, which
//! wins when present); `bandwidth_bps` is bits per second, which becomes a byte token bucket
//! charging a whole 32-byte CRTP frame per packet (what `network.proto` promises); jitter
//! never reorders. An all-default table is no model at all (`None`, the router's fast path).
//!
//! What only the text can get wrong (a negative or non-finite delay, a zero bandwidth) is
//! refused here as it parses, naming the key; the probabilities stay netemu's `f64`s and
//! [`super::validate`] checks them on the model with every other range.

use std::time::Duration;

use netemu::{Bandwidth, GilbertElliott, LinkModel, Loss, RateUnit};
use serde::{de, ser, Deserialize, Deserializer, Serialize, Serializer};

/// What a bandwidth cap charges per packet: a whole CRTP frame.
pub const FRAME_BYTES: u64 = crtp::MAX_PACKET as u64;

/// The keys of one link table.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct LinkKeys {
    #[serde(with = "millis")]
    delay_ms: Duration,
    #[serde(with = "millis")]
    jitter_ms: Duration,
    loss: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    burst: Option<GilbertElliott>,
    duplicate: f64,
    #[serde(
        skip_serializing_if = "Option::is_none",
        deserialize_with = "bits_per_second"
    )]
    bandwidth_bps: Option<u64>,
}

/// A cap of `bps` bits per second as netemu's byte bucket (at least 1 byte/s).
pub fn bandwidth_of_bps(bps: u64) -> Bandwidth {
    Bandwidth::bytes_per_sec((bps / 8).max(1), FRAME_BYTES)
}

impl From<LinkKeys> for Option<LinkModel> {
    fn from(k: LinkKeys) -> Self {
        if k == LinkKeys::default() {
            return None;
        }
        let loss = match k.burst {
            Some(ge) => Loss::GilbertElliott(ge),
            None if k.loss != 0.0 => Loss::Bernoulli(k.loss),
            None => Loss::None,
        };
        Some(LinkModel {
            delay: k.delay_ms,
            jitter: k.jitter_ms,
            reorder: false,
            loss,
            duplicate: k.duplicate,
            bandwidth: k.bandwidth_bps.map(bandwidth_of_bps),
        })
    }
}

/// The keys of `m`, or why the file cannot say it (a model built in code).
fn keys_of(m: &LinkModel) -> Result<LinkKeys, &'static str> {
    if m.reorder {
        return Err("a link model with `reorder` has no config key");
    }
    let (loss, burst) = match m.loss {
        Loss::None => (0.0, None),
        Loss::Bernoulli(p) => (p, None),
        Loss::GilbertElliott(ge) => (0.0, Some(ge)),
    };
    let bandwidth_bps = match m.bandwidth {
        None => None,
        Some(b) if b == bandwidth_of_bps(b.rate.saturating_mul(8)) => {
            Some(b.rate.saturating_mul(8))
        }
        Some(Bandwidth {
            unit: RateUnit::Packets,
            ..
        }) => return Err("a packets-per-second bandwidth has no config key"),
        Some(_) => return Err("the config's bandwidth charges 32-byte frames with a 1 s backlog"),
    };
    Ok(LinkKeys {
        delay_ms: m.delay,
        jitter_ms: m.jitter,
        loss,
        burst,
        duplicate: m.duplicate,
        bandwidth_bps,
    })
}

/// `#[serde(with)]` for an `Option<LinkModel>` written as a link table.
pub fn serialize<S: Serializer>(m: &Option<LinkModel>, s: S) -> Result<S::Ok, S::Error> {
    match m {
        None => LinkKeys::default().serialize(s),
        Some(m) => keys_of(m).map_err(ser::Error::custom)?.serialize(s),
    }
}

/// `#[serde(with)]` for an `Option<LinkModel>` written as a link table.
pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<LinkModel>, D::Error> {
    LinkKeys::deserialize(d).map(Into::into)
}

/// `Option<u64>` bits per second, refusing 0 (which would mean "nothing passes").
fn bits_per_second<'de, D: Deserializer<'de>>(d: D) -> Result<Option<u64>, D::Error> {
    match u64::deserialize(d)? {
        0 => Err(de::Error::custom(
            "0 is out of range: > 0 (leave it out for unlimited)",
        )),
        bps => Ok(Some(bps)),
    }
}

/// A `Duration` written as a number of milliseconds (a float, ≥ 0).
mod millis {
    use std::time::Duration;

    use serde::{de, Deserialize, Deserializer, Serializer};

    pub(super) fn serialize<S: Serializer>(d: &Duration, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_f64(d.as_secs_f64() * 1e3)
    }

    pub(super) fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Duration, D::Error> {
        let ms = f64::deserialize(d)?;
        if !ms.is_finite() {
            return Err(de::Error::custom(format!("must be finite, got {ms}")));
        }
        if ms < 0.0 {
            return Err(de::Error::custom(format!("{ms} is out of range: ≥ 0 ms")));
        }
        Duration::try_from_secs_f64(ms / 1e3).map_err(|_| {
            de::Error::custom(format!(
                "{ms} is out of range: ≥ 0 ms and at most 1.8e22 ms"
            ))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_key_maps_to_the_model_and_back() {
        let k = LinkKeys {
            delay_ms: Duration::from_millis(3),
            jitter_ms: Duration::from_micros(500),
            loss: 0.01,
            burst: None,
            duplicate: 0.001,
            bandwidth_bps: Some(250_000),
        };
        let m = Option::<LinkModel>::from(k).expect("a model");
        assert_eq!(m.loss, Loss::Bernoulli(0.01));
        assert_eq!(m.bandwidth, Some(Bandwidth::bytes_per_sec(31_250, 32)));
        assert!(!m.reorder);
        assert_eq!(keys_of(&m), Ok(k));
    }

    #[test]
    fn burst_wins_over_loss_and_defaults_are_no_model() {
        let ge = GilbertElliott {
            p_good_to_bad: 0.1,
            p_bad_to_good: 0.5,
            loss_good: 0.0,
            loss_bad: 1.0,
        };
        let m = Option::<LinkModel>::from(LinkKeys {
            loss: 0.3,
            burst: Some(ge),
            ..LinkKeys::default()
        })
        .expect("a model");
        assert_eq!(m.loss, Loss::GilbertElliott(ge));
        assert_eq!(Option::<LinkModel>::from(LinkKeys::default()), None);
    }

    #[test]
    fn a_model_the_file_cannot_say_is_a_serialize_error() {
        let reorder = LinkModel {
            reorder: true,
            ..LinkModel::delay(Duration::from_millis(1))
        };
        assert!(keys_of(&reorder).is_err());
        let packets = LinkModel {
            bandwidth: Some(Bandwidth::packets_per_sec(10)),
            ..LinkModel::default()
        };
        assert!(keys_of(&packets).is_err());
    }
}
