//! Stable identities: agents and the directed edges between them.

use core::fmt;

/// A computation agent (one Crazyflie's algorithm), named by a stable id chosen by the caller.
///
/// Deliberately separate from the radio address: a Crazyflie can move to another radio or channel
/// without its place in the graph changing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct AgentId(pub u16);

impl AgentId {
    /// `n` consecutive ids starting at `first`, stopping at `u16::MAX` (the thesis numbers agents
    /// from 1).
    pub fn range(first: u16, n: usize) -> Vec<AgentId> {
        (0..n)
            .map_while(|i| u16::try_from(i).ok().and_then(|i| first.checked_add(i)))
            .map(AgentId)
            .collect()
    }
}

impl fmt::Display for AgentId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.0)
    }
}

impl From<u16> for AgentId {
    fn from(v: u16) -> Self {
        AgentId(v)
    }
}

/// A directed link: a packet sent by `src` is delivered to `dst`.
///
/// Ordered by `(src, dst)`, which is the order every export and fan-out uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Edge {
    pub src: AgentId,
    pub dst: AgentId,
}

impl Edge {
    pub fn new(src: impl Into<AgentId>, dst: impl Into<AgentId>) -> Self {
        Edge {
            src: src.into(),
            dst: dst.into(),
        }
    }

    /// The same link the other way round.
    pub fn reversed(self) -> Self {
        Edge {
            src: self.dst,
            dst: self.src,
        }
    }
}

impl fmt::Display for Edge {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}->{}", self.src, self.dst)
    }
}
