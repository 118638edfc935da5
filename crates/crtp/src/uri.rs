//! Link URIs: where a Crazyflie is and how to reach it.
//!
//! Three transports are understood:
//! - `radio://<dongle>/<channel>/<rate>/<address>?safelink=0|1&ackfilter=0|1`, a Crazyflie over a
//!   Crazyradio, and `radiobroadcast://<dongle>/<channel>/<rate>` for no-ack broadcast to every
//!   Crazyflie on a channel (fixed address [`Address::BROADCAST`]);
//! - `udp://<host>:<port>`, cflib's SITL transport (one CRTP packet per datagram);
//! - `sim://<n>`, vehicle `n` of our simulator.
//!
//! # Invariants
//! - Every value of [`Uri`] is valid: channels are 0–125, addresses fit 40 bits, dongle serials
//!   cannot be confused with an index, hosts contain no URI delimiters.
//! - `Display` writes a canonical form and `FromStr` parses it back to an equal value
//!   (`s.parse::<Uri>()?.to_string().parse::<Uri>()? == s.parse::<Uri>()?`). The canonical
//!   radio form spells out every path segment and lists only options that differ from their
//!   defaults.
//! - Parsing never panics; every rejection is a [`UriError`] that says what was wrong.
//!
//! # Defaults
//! As in cflib, trailing radio segments may be left out: channel 2, rate 2M, address
//! E7E7E7E7E7 (the dongle's power-on settings, not the Crazyflie's factory channel 80). As in
//! cflib's URI grammar, the rate may be left out while the address is given
//! (`radio://0/80/E7E7E7E701`): a rate is never valid hex (`K`/`M`), so this is unambiguous.
//! `safelink` and `ackfilter` default to on, as in crazyflie-link-cpp and crazyflie-link-rs.
//! Unknown options are rejected rather than ignored, so a typo (`safelnk=0`) cannot silently
//! leave Safelink on.

use core::fmt;
use core::str::FromStr;

/// Highest channel the Crazyradio PA accepts (2525 MHz).
pub const MAX_RADIO_CHANNEL: u8 = 125;

/// Why a string is not a link URI.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum UriError {
    /// No `scheme://` prefix.
    #[error("missing scheme: expected radio://, radiobroadcast://, udp:// or sim://, got {0:?}")]
    MissingScheme(String),
    /// A scheme this crate does not know.
    #[error("unknown scheme {0:?}: expected radio, radiobroadcast, udp or sim")]
    UnknownScheme(String),
    /// The dongle segment is missing or not an index, `*` or a serial.
    #[error("invalid dongle {0:?}: expected a 0-based index, `*` or an alphanumeric serial")]
    InvalidDongle(String),
    /// The channel segment is not a decimal number 0–125.
    #[error("invalid radio channel {0:?}: expected a decimal number 0-125")]
    InvalidChannel(String),
    /// The rate segment is not one of `250K`, `1M`, `2M`.
    #[error("invalid data rate {0:?}: expected 250K, 1M or 2M")]
    InvalidRate(String),
    /// The address segment is not 1–10 hex digits.
    #[error("invalid radio address {0:?}: expected 1-10 hex digits (40 bits)")]
    InvalidAddress(String),
    /// More path segments than the scheme has, or segments out of order.
    #[error("unexpected path segment {0:?}: expected /<dongle>/<channel>/<rate>/<address>")]
    UnexpectedSegment(String),
    /// An option this crate does not know.
    #[error("unknown option {0:?}: known options are safelink and ackfilter")]
    UnknownOption(String),
    /// An option given twice.
    #[error("option {0:?} given more than once")]
    DuplicateOption(String),
    /// An option whose value is not `0` or `1`, or that has no `=value`.
    #[error("invalid value for option {name}: {value:?}, expected 0 or 1")]
    InvalidOptionValue { name: String, value: String },
    /// Options on a scheme that takes none.
    #[error("{scheme}:// takes no options, got {options:?}")]
    OptionsNotAllowed {
        scheme: &'static str,
        options: String,
    },
    /// A UDP host that is empty or contains characters that cannot be in a host.
    #[error("invalid host {0:?}")]
    InvalidHost(String),
    /// A UDP URI without `:port`, or a port that is not 1–65535.
    #[error("invalid or missing port {0:?}: expected udp://<host>:<1-65535>")]
    InvalidPort(String),
    /// A sim vehicle index that is not a decimal number.
    #[error("invalid simulator vehicle index {0:?}: expected a decimal number")]
    InvalidSimIndex(String),
}

/// Radio data rate. The discriminant is the `SET_DATA_RATE` wValue (and the inline-mode
/// flags bits 0–1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum DataRate {
    #[cfg_attr(feature = "serde", serde(rename = "250K"))]
    Rate250K = 0,
    #[cfg_attr(feature = "serde", serde(rename = "1M"))]
    Rate1M = 1,
    #[cfg_attr(feature = "serde", serde(rename = "2M"))]
    Rate2M = 2,
}

impl DataRate {
    /// Every rate, slowest first (the order cflib's scan uses).
    pub const ALL: [DataRate; 3] = [DataRate::Rate250K, DataRate::Rate1M, DataRate::Rate2M];

    /// The USB `SET_DATA_RATE` wValue: 0, 1 or 2.
    pub const fn wvalue(self) -> u16 {
        self as u16
    }

    /// The rate for a wValue / inline flags value, if it is 0–2.
    pub const fn from_wvalue(v: u16) -> Option<DataRate> {
        match v {
            0 => Some(DataRate::Rate250K),
            1 => Some(DataRate::Rate1M),
            2 => Some(DataRate::Rate2M),
            _ => None,
        }
    }

    /// The URI spelling: `250K`, `1M` or `2M`.
    pub const fn as_str(self) -> &'static str {
        match self {
            DataRate::Rate250K => "250K",
            DataRate::Rate1M => "1M",
            DataRate::Rate2M => "2M",
        }
    }
}

impl fmt::Display for DataRate {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for DataRate {
    type Err = UriError;
    /// Case-insensitive on the unit (`2m` is accepted), canonical `2M` on output.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "250K" | "250k" => Ok(DataRate::Rate250K),
            "1M" | "1m" => Ok(DataRate::Rate1M),
            "2M" | "2m" => Ok(DataRate::Rate2M),
            _ => Err(UriError::InvalidRate(s.to_owned())),
        }
    }
}

/// A radio channel, 0–125 (2400 + n MHz).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(try_from = "u8", into = "u8"))]
pub struct RadioChannel(u8);

impl RadioChannel {
    /// The dongle's power-on channel and cflib's default.
    pub const DEFAULT: RadioChannel = RadioChannel(2);
    /// The Crazyflie's factory channel.
    pub const CRAZYFLIE_FACTORY: RadioChannel = RadioChannel(80);

    /// A channel, if it is 0–125.
    pub const fn new(n: u8) -> Option<RadioChannel> {
        if n <= MAX_RADIO_CHANNEL {
            Some(RadioChannel(n))
        } else {
            None
        }
    }

    pub const fn get(self) -> u8 {
        self.0
    }

    /// Carrier frequency in MHz.
    pub const fn frequency_mhz(self) -> u16 {
        2400 + self.0 as u16
    }
}

impl TryFrom<u8> for RadioChannel {
    type Error = &'static str;
    fn try_from(n: u8) -> Result<Self, Self::Error> {
        RadioChannel::new(n).ok_or("radio channel must be 0-125")
    }
}

impl From<RadioChannel> for u8 {
    fn from(c: RadioChannel) -> u8 {
        c.0
    }
}

impl fmt::Display for RadioChannel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.0)
    }
}

impl FromStr for RadioChannel {
    type Err = UriError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        parse_decimal(s)
            .and_then(|n| u8::try_from(n).ok())
            .and_then(RadioChannel::new)
            .ok_or_else(|| UriError::InvalidChannel(s.to_owned()))
    }
}

/// A 40-bit ESB radio address.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(try_from = "String", into = "String"))]
pub struct Address(u64);

impl Address {
    /// Largest 40-bit value.
    pub const MAX: u64 = (1 << 40) - 1;
    /// The default address of dongle and Crazyflie.
    pub const DEFAULT: Address = Address(0xE7_E7E7_E7E7);
    /// The Crazyflie's fixed broadcast pipe (nRF51 pipe 1), whatever its own address.
    pub const BROADCAST: Address = Address(0xFF_E7E7_E7E7);

    /// An address, if it fits in 40 bits.
    pub const fn new(v: u64) -> Option<Address> {
        if v <= Self::MAX {
            Some(Address(v))
        } else {
            None
        }
    }

    pub const fn get(self) -> u64 {
        self.0
    }

    /// The 5 bytes sent in `SET_RADIO_ADDRESS` and inline frames: most-significant first, i.e.
    /// in the order of the hex string.
    pub const fn to_bytes(self) -> [u8; 5] {
        let b = self.0.to_be_bytes();
        [b[3], b[4], b[5], b[6], b[7]]
    }

    /// The inverse of [`Address::to_bytes`].
    pub const fn from_bytes(b: [u8; 5]) -> Address {
        Address(u64::from_be_bytes([0, 0, 0, b[0], b[1], b[2], b[3], b[4]]))
    }

    /// The least-significant byte, which tells swarm members apart (`E7E7E7E7xx`) and keys
    /// their entries in packed position packets.
    pub const fn low_byte(self) -> u8 {
        (self.0 & 0xFF) as u8
    }
}

impl Default for Address {
    fn default() -> Self {
        Address::DEFAULT
    }
}

impl fmt::Display for Address {
    /// Ten upper-case hex digits, as cflib writes it.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:010X}", self.0)
    }
}

impl FromStr for Address {
    type Err = UriError;
    /// 1–10 hex digits, either case, left-zero-padded; an optional `0x` prefix is accepted.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let digits = s
            .strip_prefix("0x")
            .or_else(|| s.strip_prefix("0X"))
            .unwrap_or(s);
        if digits.is_empty() || digits.len() > 10 || !digits.bytes().all(|b| b.is_ascii_hexdigit())
        {
            return Err(UriError::InvalidAddress(s.to_owned()));
        }
        u64::from_str_radix(digits, 16)
            .ok()
            .and_then(Address::new)
            .ok_or_else(|| UriError::InvalidAddress(s.to_owned()))
    }
}

impl TryFrom<String> for Address {
    type Error = UriError;
    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse()
    }
}

impl From<Address> for String {
    fn from(a: Address) -> String {
        a.to_string()
    }
}

/// Which Crazyradio to use.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum Dongle {
    /// The n-th dongle found (0-based).
    Index(u32),
    /// The dongle with this USB serial number.
    Serial(Serial),
    /// Whichever dongle is free (`*`).
    Any,
}

impl fmt::Display for Dongle {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Dongle::Index(n) => write!(f, "{n}"),
            Dongle::Serial(s) => f.write_str(s.as_str()),
            Dongle::Any => f.write_str("*"),
        }
    }
}

impl FromStr for Dongle {
    type Err = UriError;
    /// All decimal digits is an index; `*` is any; anything else alphanumeric is a serial.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s == "*" {
            Ok(Dongle::Any)
        } else if let Some(n) = parse_decimal(s) {
            u32::try_from(n)
                .map(Dongle::Index)
                .map_err(|_| UriError::InvalidDongle(s.to_owned()))
        } else {
            Serial::new(s).map(Dongle::Serial)
        }
    }
}

/// A dongle serial number: 1–64 ASCII letters, digits, `-` or `_`, not all decimal digits
/// (those mean a dongle index, so such a serial could not round-trip through a URI).
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Serial(String);

impl Serial {
    pub fn new(s: &str) -> Result<Serial, UriError> {
        let ok = !s.is_empty()
            && s.len() <= 64
            && s.bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
            && !s.bytes().all(|b| b.is_ascii_digit());
        if ok {
            Ok(Serial(s.to_owned()))
        } else {
            Err(UriError::InvalidDongle(s.to_owned()))
        }
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// Serial numbers compare case-insensitively (USB descriptors are usually upper-case hex,
    /// people type lower-case).
    pub fn matches(&self, usb_serial: &str) -> bool {
        self.0.eq_ignore_ascii_case(usb_serial)
    }
}

/// A Crazyflie reached through a Crazyradio, with acks.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct RadioUri {
    dongle: Dongle,
    channel: RadioChannel,
    rate: DataRate,
    address: Address,
    safelink: bool,
    ack_filter: bool,
}

impl RadioUri {
    /// A radio URI with Safelink and ack filtering on.
    pub fn new(dongle: Dongle, channel: RadioChannel, rate: DataRate, address: Address) -> Self {
        RadioUri {
            dongle,
            channel,
            rate,
            address,
            safelink: true,
            ack_filter: true,
        }
    }

    pub fn with_safelink(mut self, on: bool) -> Self {
        self.safelink = on;
        self
    }

    pub fn with_ack_filter(mut self, on: bool) -> Self {
        self.ack_filter = on;
        self
    }

    pub fn dongle(&self) -> &Dongle {
        &self.dongle
    }
    pub fn channel(&self) -> RadioChannel {
        self.channel
    }
    pub fn rate(&self) -> DataRate {
        self.rate
    }
    pub fn address(&self) -> Address {
        self.address
    }
    /// Whether to run the Safelink handshake and sequence bits (option `safelink`).
    pub fn safelink(&self) -> bool {
        self.safelink
    }
    /// Whether to drop empty and null acks (option `ackfilter`).
    pub fn ack_filter(&self) -> bool {
        self.ack_filter
    }
}

/// Every Crazyflie on a channel, without acks (`radiobroadcast://`).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct BroadcastUri {
    dongle: Dongle,
    channel: RadioChannel,
    rate: DataRate,
}

impl BroadcastUri {
    pub fn new(dongle: Dongle, channel: RadioChannel, rate: DataRate) -> Self {
        BroadcastUri {
            dongle,
            channel,
            rate,
        }
    }
    pub fn dongle(&self) -> &Dongle {
        &self.dongle
    }
    pub fn channel(&self) -> RadioChannel {
        self.channel
    }
    pub fn rate(&self) -> DataRate {
        self.rate
    }
    /// Always [`Address::BROADCAST`].
    pub fn address(&self) -> Address {
        Address::BROADCAST
    }
}

/// A UDP endpoint (cflib's SITL transport).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct UdpUri {
    host: String,
    port: u16,
}

impl UdpUri {
    /// `host` is a name, an IPv4 address or a bare IPv6 address (no brackets).
    pub fn new(host: &str, port: u16) -> Result<UdpUri, UriError> {
        let bad = |b: u8| {
            b.is_ascii_whitespace()
                || b.is_ascii_control()
                || matches!(b, b'/' | b'?' | b'#' | b'@' | b'[' | b']' | b'&' | b'=')
        };
        if host.is_empty() || host.len() > 253 || host.bytes().any(bad) {
            return Err(UriError::InvalidHost(host.to_owned()));
        }
        if port == 0 {
            return Err(UriError::InvalidPort("0".to_owned()));
        }
        Ok(UdpUri {
            host: host.to_owned(),
            port,
        })
    }
    pub fn host(&self) -> &str {
        &self.host
    }
    pub fn port(&self) -> u16 {
        self.port
    }
}

/// Where a Crazyflie is and how to reach it.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(try_from = "String", into = "String"))]
pub enum Uri {
    /// `radio://…`
    Radio(RadioUri),
    /// `radiobroadcast://…`
    RadioBroadcast(BroadcastUri),
    /// `udp://host:port`
    Udp(UdpUri),
    /// `sim://n`
    Sim(u32),
}

impl Uri {
    /// The scheme, without `://`.
    pub fn scheme(&self) -> &'static str {
        match self {
            Uri::Radio(_) => "radio",
            Uri::RadioBroadcast(_) => "radiobroadcast",
            Uri::Udp(_) => "udp",
            Uri::Sim(_) => "sim",
        }
    }
}

impl fmt::Display for Uri {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Uri::Radio(r) => {
                write!(
                    f,
                    "radio://{}/{}/{}/{}",
                    r.dongle, r.channel, r.rate, r.address
                )?;
                let mut sep = '?';
                if !r.safelink {
                    write!(f, "{sep}safelink=0")?;
                    sep = '&';
                }
                if !r.ack_filter {
                    write!(f, "{sep}ackfilter=0")?;
                }
                Ok(())
            }
            Uri::RadioBroadcast(b) => b.fmt(f),
            Uri::Udp(u) if u.host.contains(':') => write!(f, "udp://[{}]:{}", u.host, u.port),
            Uri::Udp(u) => write!(f, "udp://{}:{}", u.host, u.port),
            Uri::Sim(n) => write!(f, "sim://{n}"),
        }
    }
}

impl From<RadioUri> for Uri {
    fn from(r: RadioUri) -> Uri {
        Uri::Radio(r)
    }
}

impl From<BroadcastUri> for Uri {
    fn from(b: BroadcastUri) -> Uri {
        Uri::RadioBroadcast(b)
    }
}

impl From<UdpUri> for Uri {
    fn from(u: UdpUri) -> Uri {
        Uri::Udp(u)
    }
}

impl fmt::Display for RadioUri {
    /// The same text as the [`Uri`] it belongs to.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        Uri::Radio(self.clone()).fmt(f)
    }
}

impl fmt::Display for BroadcastUri {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "radiobroadcast://{}/{}/{}",
            self.dongle, self.channel, self.rate
        )
    }
}

impl FromStr for Uri {
    type Err = UriError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let (scheme, rest) = s
            .split_once("://")
            .ok_or_else(|| UriError::MissingScheme(s.to_owned()))?;
        let (path, query) = match rest.split_once('?') {
            Some((p, q)) => (p, Some(q)),
            None => (rest, None),
        };
        match scheme {
            "radio" => parse_radio(path, query).map(Uri::Radio),
            "radiobroadcast" => {
                no_options("radiobroadcast", query)?;
                let (dongle, channel, rate, address) = parse_radio_path(path)?;
                if let Some(a) = address {
                    // The broadcast address is fixed; a different one would be a unicast URI.
                    return Err(UriError::UnexpectedSegment(a.to_string()));
                }
                Ok(Uri::RadioBroadcast(BroadcastUri::new(
                    dongle, channel, rate,
                )))
            }
            "udp" => {
                no_options("udp", query)?;
                parse_udp(path).map(Uri::Udp)
            }
            "sim" => {
                no_options("sim", query)?;
                parse_decimal(path)
                    .and_then(|n| u32::try_from(n).ok())
                    .map(Uri::Sim)
                    .ok_or_else(|| UriError::InvalidSimIndex(path.to_owned()))
            }
            other => Err(UriError::UnknownScheme(other.to_owned())),
        }
    }
}

impl TryFrom<String> for Uri {
    type Error = UriError;
    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse()
    }
}

impl From<Uri> for String {
    fn from(u: Uri) -> String {
        u.to_string()
    }
}

/// Digits only (no sign, no whitespace), at most 10 of them so the value fits a u64.
fn parse_decimal(s: &str) -> Option<u64> {
    if s.is_empty() || s.len() > 10 || !s.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    s.parse().ok()
}

fn no_options(scheme: &'static str, query: Option<&str>) -> Result<(), UriError> {
    match query {
        None => Ok(()),
        Some(q) => Err(UriError::OptionsNotAllowed {
            scheme,
            options: q.to_owned(),
        }),
    }
}

type RadioPath = (Dongle, RadioChannel, DataRate, Option<Address>);

fn parse_radio_path(path: &str) -> Result<RadioPath, UriError> {
    let mut segs = path.split('/');
    let dongle: Dongle = segs.next().unwrap_or_default().parse()?;
    let mut channel = RadioChannel::DEFAULT;
    let mut rate = DataRate::Rate2M;
    let mut address = None;
    if let Some(c) = segs.next() {
        channel = c.parse()?;
    }
    // After the channel: an optional rate, then an optional address.
    let mut next = segs.next();
    if let Some(r) = next {
        if let Ok(parsed) = r.parse::<DataRate>() {
            rate = parsed;
            next = segs.next();
        }
    }
    if let Some(a) = next {
        address = Some(a.parse()?);
    }
    if let Some(extra) = segs.next() {
        return Err(UriError::UnexpectedSegment(extra.to_owned()));
    }
    Ok((dongle, channel, rate, address))
}

fn parse_radio(path: &str, query: Option<&str>) -> Result<RadioUri, UriError> {
    let (dongle, channel, rate, address) = parse_radio_path(path)?;
    let mut uri = RadioUri::new(dongle, channel, rate, address.unwrap_or_default());
    let Some(query) = query else {
        return Ok(uri);
    };
    let mut seen_safelink = false;
    let mut seen_ackfilter = false;
    for opt in query.split('&') {
        let (name, value) = opt.split_once('=').unwrap_or((opt, ""));
        let seen = match name {
            "safelink" => &mut seen_safelink,
            "ackfilter" => &mut seen_ackfilter,
            _ => return Err(UriError::UnknownOption(name.to_owned())),
        };
        if *seen {
            return Err(UriError::DuplicateOption(name.to_owned()));
        }
        *seen = true;
        let on = match value {
            "0" => false,
            "1" => true,
            _ => {
                return Err(UriError::InvalidOptionValue {
                    name: name.to_owned(),
                    value: value.to_owned(),
                })
            }
        };
        if name == "safelink" {
            uri.safelink = on;
        } else {
            uri.ack_filter = on;
        }
    }
    Ok(uri)
}

fn parse_udp(path: &str) -> Result<UdpUri, UriError> {
    let (host, port) = if let Some(v6) = path.strip_prefix('[') {
        let (host, after) = v6
            .split_once(']')
            .ok_or_else(|| UriError::InvalidHost(path.to_owned()))?;
        let port = after
            .strip_prefix(':')
            .ok_or_else(|| UriError::InvalidPort(after.to_owned()))?;
        (host, port)
    } else {
        let (host, port) = path
            .rsplit_once(':')
            .ok_or_else(|| UriError::InvalidPort(String::new()))?;
        if host.contains(':') {
            // A bare IPv6 address would make the port ambiguous.
            return Err(UriError::InvalidHost(host.to_owned()));
        }
        (host, port)
    };
    let port_num = parse_decimal(port)
        .and_then(|p| u16::try_from(p).ok())
        .filter(|&p| p != 0)
        .ok_or_else(|| UriError::InvalidPort(port.to_owned()))?;
    UdpUri::new(host, port_num)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn radio(s: &str) -> RadioUri {
        match s.parse::<Uri>() {
            Ok(Uri::Radio(r)) => r,
            other => panic!("{s}: {other:?}"),
        }
    }

    #[test]
    fn full_radio_uri() {
        let r = radio("radio://0/80/2M/E7E7E7E701");
        assert_eq!(r.dongle(), &Dongle::Index(0));
        assert_eq!(r.channel().get(), 80);
        assert_eq!(r.rate(), DataRate::Rate2M);
        assert_eq!(r.address().get(), 0xE7E7E7E701);
        assert_eq!(r.address().to_bytes(), [0xE7, 0xE7, 0xE7, 0xE7, 0x01]);
        assert_eq!(r.address().low_byte(), 0x01);
        assert!(r.safelink() && r.ack_filter());
    }

    #[test]
    fn cflib_defaults() {
        let r = radio("radio://0");
        assert_eq!(r.channel(), RadioChannel::DEFAULT);
        assert_eq!(r.rate(), DataRate::Rate2M);
        assert_eq!(r.address(), Address::DEFAULT);
        let r = radio("radio://1/10");
        assert_eq!((r.channel().get(), r.rate()), (10, DataRate::Rate2M));
        let r = radio("radio://1/10/250K");
        assert_eq!(r.rate(), DataRate::Rate250K);
        assert_eq!(r.address(), Address::DEFAULT);
        // cflib's grammar lets the address follow the channel directly.
        let r = radio("radio://0/80/E7E7E7E702");
        assert_eq!(
            (r.rate(), r.address().get()),
            (DataRate::Rate2M, 0xE7E7E7E702)
        );
    }

    #[test]
    fn short_addresses_are_left_padded() {
        assert_eq!(
            radio("radio://0/80/1M/1").address().to_bytes(),
            [0, 0, 0, 0, 1]
        );
        assert_eq!(
            radio("radio://0/80/1M/e7e7e7e7e7").address(),
            Address::DEFAULT
        );
        assert_eq!(Address::from_bytes([1, 2, 3, 4, 5]).get(), 0x0102030405);
        assert_eq!(
            Address::new(0x12).map(|a| a.to_string()).as_deref(),
            Some("0000000012")
        );
    }

    #[test]
    fn options() {
        let r = radio("radio://0/80/2M/E7E7E7E7E7?safelink=0&ackfilter=1");
        assert!(!r.safelink() && r.ack_filter());
        let r = radio("radio://0/80/2M?ackfilter=0");
        assert!(r.safelink() && !r.ack_filter());
        assert_eq!(
            "radio://0/80/2M?autoping=1".parse::<Uri>(),
            Err(UriError::UnknownOption("autoping".into()))
        );
        assert_eq!(
            "radio://0/80/2M?safelink=0&safelink=1".parse::<Uri>(),
            Err(UriError::DuplicateOption("safelink".into()))
        );
        assert!(matches!(
            "radio://0/80/2M?safelink=yes".parse::<Uri>(),
            Err(UriError::InvalidOptionValue { .. })
        ));
        assert!(matches!(
            "radio://0/80/2M?safelink".parse::<Uri>(),
            Err(UriError::InvalidOptionValue { .. })
        ));
        assert!("radio://0?".parse::<Uri>().is_err());
    }

    #[test]
    fn dongles() {
        assert_eq!(radio("radio://*/80").dongle(), &Dongle::Any);
        let r = radio("radio://7A3B9C01DE/80/2M");
        match r.dongle() {
            Dongle::Serial(s) => {
                assert_eq!(s.as_str(), "7A3B9C01DE");
                assert!(s.matches("7a3b9c01de"));
            }
            d => panic!("{d:?}"),
        }
        assert!(Serial::new("1234").is_err(), "all-digit serial is an index");
        assert!(matches!(
            "radio:///80".parse::<Uri>(),
            Err(UriError::InvalidDongle(_))
        ));
    }

    #[test]
    fn rejects() {
        let bad = [
            ("radio://0/126", "channel"),
            ("radio://0/-1", "channel"),
            ("radio://0/80/3M", "address"),
            ("radio://0/80/2M/E7E7E7E7E7E7", "address"),
            ("radio://0/80/2M/E7E7E7E7E7/x", "segment"),
            ("radio://0/80/", "address"),
            ("radio://0/ 80", "channel"),
            ("usb://0", "scheme"),
            ("radio:/0", "scheme"),
            ("radiobroadcast://0/80/2M/E7E7E7E7E7", "segment"),
            ("radiobroadcast://0/80/2M?safelink=0", "options"),
            ("udp://localhost", "port"),
            ("udp://localhost:0", "port"),
            ("udp://localhost:65536", "port"),
            ("udp://:19850", "host"),
            ("udp://::1:19850", "host"),
            ("sim://", "sim"),
            ("sim://x", "sim"),
        ];
        for (s, what) in bad {
            let e = s.parse::<Uri>().expect_err(s);
            let msg = e.to_string();
            assert!(msg.contains(what), "{s}: {msg}");
        }
    }

    #[test]
    fn other_schemes() {
        let b = "radiobroadcast://0/80/2M".parse::<Uri>();
        match &b {
            Ok(Uri::RadioBroadcast(b)) => {
                assert_eq!(b.address().to_bytes(), [0xFF, 0xE7, 0xE7, 0xE7, 0xE7]);
                assert_eq!(b.channel().get(), 80);
            }
            other => panic!("{other:?}"),
        }
        let u = "udp://127.0.0.1:19850".parse::<Uri>();
        assert_eq!(
            u,
            Ok(Uri::Udp(UdpUri::new("127.0.0.1", 19850).expect("valid")))
        );
        let u6 = "udp://[::1]:19850".parse::<Uri>().expect("v6");
        assert_eq!(u6.to_string(), "udp://[::1]:19850");
        assert_eq!("sim://3".parse::<Uri>(), Ok(Uri::Sim(3)));
    }

    #[test]
    fn canonical_display() {
        for (input, canon) in [
            ("radio://0", "radio://0/2/2M/E7E7E7E7E7"),
            ("radio://0/80/2m/e7e7e7e701", "radio://0/80/2M/E7E7E7E701"),
            (
                "radio://0/80/2M/1?ackfilter=0&safelink=0",
                "radio://0/80/2M/0000000001?safelink=0&ackfilter=0",
            ),
            ("radio://0/80/2M?safelink=1", "radio://0/80/2M/E7E7E7E7E7"),
            ("radiobroadcast://*/80/1M", "radiobroadcast://*/80/1M"),
            ("sim://007", "sim://7"),
        ] {
            assert_eq!(
                input.parse::<Uri>().map(|u| u.to_string()).as_deref(),
                Ok(canon)
            );
        }
    }

    #[cfg(feature = "serde")]
    #[test]
    fn serde_as_strings() {
        let u: Uri = "radio://0/80/2M/E7E7E7E701".parse().expect("valid");
        let j = serde_json::to_string(&u).expect("ser");
        assert_eq!(j, "\"radio://0/80/2M/E7E7E7E701\"");
        assert_eq!(serde_json::from_str::<Uri>(&j).ok(), Some(u));
        assert!(serde_json::from_str::<Uri>("\"radio://0/200\"").is_err());
        assert_eq!(
            serde_json::to_string(&DataRate::Rate250K).ok().as_deref(),
            Some("\"250K\"")
        );
        assert_eq!(
            serde_json::to_string(&Address::DEFAULT).ok().as_deref(),
            Some("\"E7E7E7E7E7\"")
        );
    }

    fn arb_dongle() -> impl Strategy<Value = Dongle> {
        prop_oneof![
            any::<u32>().prop_map(Dongle::Index),
            Just(Dongle::Any),
            "[A-Fa-f0-9_-]{0,12}[G-Zg-z][A-Za-z0-9]{0,8}"
                .prop_map(|s| Dongle::Serial(Serial::new(&s).expect("valid serial"))),
        ]
    }

    fn arb_uri() -> impl Strategy<Value = Uri> {
        let channel = (0u8..=125).prop_map(|c| RadioChannel::new(c).expect("in range"));
        let rate = prop::sample::select(DataRate::ALL.to_vec());
        let address = (0..=Address::MAX).prop_map(|a| Address::new(a).expect("40 bits"));
        prop_oneof![
            (
                arb_dongle(),
                channel.clone(),
                rate.clone(),
                address,
                any::<bool>(),
                any::<bool>()
            )
                .prop_map(|(d, c, r, a, s, f)| Uri::Radio(
                    RadioUri::new(d, c, r, a)
                        .with_safelink(s)
                        .with_ack_filter(f)
                )),
            (arb_dongle(), channel, rate)
                .prop_map(|(d, c, r)| Uri::RadioBroadcast(BroadcastUri::new(d, c, r))),
            ("[a-z0-9.-]{1,20}|[0-9a-f:]{2,20}", 1u16..)
                .prop_map(|(h, p)| Uri::Udp(UdpUri::new(&h, p).expect("valid host"))),
            any::<u32>().prop_map(Uri::Sim),
        ]
    }

    proptest! {
        #[test]
        fn display_parse_round_trip(u in arb_uri()) {
            let s = u.to_string();
            prop_assert_eq!(s.parse::<Uri>(), Ok(u), "{}", s);
        }

        #[test]
        fn parse_never_panics(s in "\\PC{0,60}") {
            let _ = s.parse::<Uri>();
        }

        #[test]
        fn parse_never_panics_near_valid(
            s in "(radio|radiobroadcast|udp|sim)://[0-9A-Fa-f*:/\\[\\]?&=a-z]{0,40}"
        ) {
            if let Ok(u) = s.parse::<Uri>() {
                // Whatever parses must reparse from its canonical form.
                prop_assert_eq!(u.to_string().parse::<Uri>(), Ok(u));
            }
        }
    }
}
