//! Typed errors. Every bad input (an unknown id, a malformed matrix, an impossible model) ends up
//! here; nothing in this crate panics on input.

use crate::id::{AgentId, Edge};

/// Why a graph or router operation was refused. The router or graph is unchanged when one is
/// returned.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Error {
    #[error("unknown agent {0}")]
    UnknownAgent(AgentId),
    #[error("agent {0} already exists")]
    DuplicateAgent(AgentId),
    #[error("edge {0} already exists (use a replacing call to change it)")]
    DuplicateEdge(Edge),
    #[error("no edge {0}")]
    UnknownEdge(Edge),
    #[error("self-loop on agent {0}: an agent does not send to itself")]
    SelfLoop(AgentId),
    #[error("too many agents: at most {max}")]
    TooManyAgents { max: usize },
    #[error("too many edges: at most {max}")]
    TooManyEdges { max: usize },
    #[error("too many partitions: at most {max}")]
    TooManyPartitions { max: usize },
    #[error("no partition with id {0}")]
    UnknownPartition(u64),
    #[error("invalid link model: {0}")]
    InvalidModel(&'static str),
    #[error("invalid config: {0}")]
    InvalidConfig(&'static str),
    #[error("k = {k} nearest neighbours needs at least {} agents, got {agents}", k + 1)]
    KTooLarge { k: usize, agents: usize },
    #[error("grid {rows}x{cols} needs {} agents, got {agents}", rows * cols)]
    GridSize {
        rows: usize,
        cols: usize,
        agents: usize,
    },
    #[error("position of agent {0} is not finite")]
    NonFinitePosition(AgentId),
    #[error("agent {0} is listed twice")]
    RepeatedAgent(AgentId),
    #[error("line {line}, column {column}: {reason}")]
    Parse {
        /// 1-based line of the offending token.
        line: usize,
        /// 1-based column (in characters) of the offending token.
        column: usize,
        reason: ParseReason,
    },
}

/// What was wrong with a line of an edge list or adjacency matrix.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ParseReason {
    #[error("expected an agent id (0..=65535), got {0:?}")]
    BadId(String),
    #[error("expected `SRC DST` or `SRC->DST`")]
    BadEdge,
    #[error("expected 0 or 1, got {0:?}")]
    BadEntry(String),
    #[error("row has {got} entries, expected {expected}")]
    RowLength { expected: usize, got: usize },
    #[error("matrix has {rows} rows but {cols} columns")]
    NotSquare { rows: usize, cols: usize },
    #[error("matrix is too large: at most {max} rows")]
    TooLarge { max: usize },
    #[error("self-loop on agent {0}")]
    SelfLoop(AgentId),
    #[error("duplicate edge {0}")]
    DuplicateEdge(Edge),
}
