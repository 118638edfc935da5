//! A directed graph of agents, its loaders (edge lists, adjacency matrices, common topologies)
//! and its exports (adjacency matrix, Laplacian, the thesis's startup-log printout).
//!
//! A [`Graph`] is plain data: build or load one, then hand it to
//! [`Router::set_graph`](crate::Router::set_graph). Rows and columns of every matrix are the
//! agents in ascending id order.

use crate::error::{Error, ParseReason};
use crate::id::{AgentId, Edge};
use std::collections::BTreeSet;
use std::fmt;

/// Largest adjacency matrix the text loader accepts, so a hostile file cannot make us allocate
/// without bound.
pub const MAX_MATRIX_ROWS: usize = 1024;

/// A set of agents and the directed edges between them. No self-loops; every edge's ends are
/// agents of the graph.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Graph {
    agents: BTreeSet<AgentId>,
    edges: BTreeSet<Edge>,
}

impl Graph {
    pub fn new() -> Self {
        Self::default()
    }

    /// A graph with these agents and no edges (repeats are merged).
    pub fn with_agents(agents: impl IntoIterator<Item = AgentId>) -> Self {
        Graph {
            agents: agents.into_iter().collect(),
            edges: BTreeSet::new(),
        }
    }

    pub fn agents(&self) -> impl ExactSizeIterator<Item = AgentId> + '_ {
        self.agents.iter().copied()
    }

    pub fn edges(&self) -> impl ExactSizeIterator<Item = Edge> + '_ {
        self.edges.iter().copied()
    }

    pub fn agent_count(&self) -> usize {
        self.agents.len()
    }

    pub fn edge_count(&self) -> usize {
        self.edges.len()
    }

    pub fn contains_agent(&self, a: AgentId) -> bool {
        self.agents.contains(&a)
    }

    pub fn contains_edge(&self, e: Edge) -> bool {
        self.edges.contains(&e)
    }

    /// Adds an agent; adding one that exists is a no-op (returns false).
    pub fn add_agent(&mut self, a: AgentId) -> bool {
        self.agents.insert(a)
    }

    /// Adds a directed edge between two agents of the graph.
    pub fn add_edge(&mut self, e: Edge) -> Result<(), Error> {
        self.check_edge(e)?;
        if !self.edges.insert(e) {
            return Err(Error::DuplicateEdge(e));
        }
        Ok(())
    }

    /// Adds `a->b` and `b->a`, skipping either one that already exists.
    pub fn add_undirected(&mut self, a: AgentId, b: AgentId) -> Result<(), Error> {
        let e = Edge { src: a, dst: b };
        self.check_edge(e)?;
        self.edges.insert(e);
        self.edges.insert(e.reversed());
        Ok(())
    }

    pub fn remove_edge(&mut self, e: Edge) -> Result<(), Error> {
        if self.edges.remove(&e) {
            Ok(())
        } else {
            Err(Error::UnknownEdge(e))
        }
    }

    fn check_edge(&self, e: Edge) -> Result<(), Error> {
        if e.src == e.dst {
            return Err(Error::SelfLoop(e.src));
        }
        for a in [e.src, e.dst] {
            if !self.agents.contains(&a) {
                return Err(Error::UnknownAgent(a));
            }
        }
        Ok(())
    }

    /// Out-neighbours of `a`, ascending.
    pub fn out_neighbours(&self, a: AgentId) -> impl Iterator<Item = AgentId> + '_ {
        let lo = Edge {
            src: a,
            dst: AgentId(0),
        };
        self.edges
            .range(lo..)
            .take_while(move |e| e.src == a)
            .map(|e| e.dst)
    }

    // ----- loaders -----

    /// Parses an edge list: one edge per line, `SRC DST`, `SRC,DST` or `SRC->DST` (spaces around `->`
    /// allowed). Blank lines and anything after `#` are ignored. The graph's agents are the ids
    /// named. A repeated edge or a self-loop is an error with its line and column.
    pub fn parse_edge_list(text: &str) -> Result<Graph, Error> {
        let mut g = Graph::new();
        for (ln, raw) in text.lines().enumerate() {
            let line = ln + 1;
            let content = raw.split('#').next().unwrap_or("");
            let toks = tokens(content, true);
            let (src_tok, dst_tok) = match toks.as_slice() {
                [] => continue,
                [a, b] => (*a, *b),
                [(col, _), ..] => return Err(parse_err(line, *col, ParseReason::BadEdge)),
            };
            let src = parse_id(src_tok.1, line, src_tok.0)?;
            let dst = parse_id(dst_tok.1, line, dst_tok.0)?;
            let e = Edge { src, dst };
            if src == dst {
                return Err(parse_err(line, src_tok.0, ParseReason::SelfLoop(src)));
            }
            g.agents.insert(src);
            g.agents.insert(dst);
            if !g.edges.insert(e) {
                return Err(parse_err(line, src_tok.0, ParseReason::DuplicateEdge(e)));
            }
        }
        Ok(g)
    }

    /// Parses an adjacency matrix: one row per line, entries `0` or `1` separated by spaces or
    /// commas; row `i` column `j` set means edge `ids[i] -> ids[j]`. Agents are numbered from
    /// `first_id` in row order (the thesis numbers them from 1). Blank lines and `#` comments are
    /// ignored. The diagonal must be 0.
    pub fn parse_adjacency(text: &str, first_id: u16) -> Result<Graph, Error> {
        let mut rows: Vec<(usize, Vec<(usize, bool)>)> = Vec::new();
        for (ln, raw) in text.lines().enumerate() {
            let line = ln + 1;
            let content = raw.split('#').next().unwrap_or("");
            if content.trim().is_empty() {
                continue;
            }
            if rows.len() >= MAX_MATRIX_ROWS {
                return Err(parse_err(
                    line,
                    1,
                    ParseReason::TooLarge {
                        max: MAX_MATRIX_ROWS,
                    },
                ));
            }
            let mut row = Vec::new();
            for (col, tok) in tokens(content, false) {
                let v = match tok {
                    "0" => false,
                    "1" => true,
                    other => return Err(parse_err(line, col, ParseReason::BadEntry(other.into()))),
                };
                row.push((col, v));
                if row.len() > MAX_MATRIX_ROWS {
                    return Err(parse_err(
                        line,
                        col,
                        ParseReason::TooLarge {
                            max: MAX_MATRIX_ROWS,
                        },
                    ));
                }
            }
            if let Some((_, first)) = rows.first() {
                if row.len() != first.len() {
                    let col = row.get(first.len()).map_or(content.len() + 1, |(c, _)| *c);
                    return Err(parse_err(
                        line,
                        col,
                        ParseReason::RowLength {
                            expected: first.len(),
                            got: row.len(),
                        },
                    ));
                }
            }
            rows.push((line, row));
        }
        let n = rows.len();
        let cols = rows.first().map_or(0, |(_, r)| r.len());
        if cols != n {
            let line = rows.last().map_or(1, |(l, _)| *l);
            return Err(parse_err(line, 1, ParseReason::NotSquare { rows: n, cols }));
        }
        let ids = AgentId::range(first_id, n);
        if ids.len() != n {
            return Err(parse_err(
                1,
                1,
                ParseReason::BadId(format!("{first_id} + {n} rows overflows u16")),
            ));
        }
        let mut g = Graph::with_agents(ids.iter().copied());
        for ((line, row), src) in rows.iter().zip(&ids) {
            for ((col, set), dst) in row.iter().zip(&ids) {
                if !*set {
                    continue;
                }
                if src == dst {
                    return Err(parse_err(*line, *col, ParseReason::SelfLoop(*src)));
                }
                g.edges.insert(Edge {
                    src: *src,
                    dst: *dst,
                });
            }
        }
        Ok(g)
    }

    /// Undirected ring (each agent to both neighbours), in the order given: `ring` of 4 has the
    /// Laplacian of the thesis's eq. 8.11. Two agents give one undirected edge; one gives none.
    pub fn ring(ids: &[AgentId]) -> Result<Graph, Error> {
        let mut g = Self::distinct(ids)?;
        if ids.len() >= 2 {
            for (i, a) in ids.iter().enumerate() {
                if let Some(b) = ids.get((i + 1) % ids.len()) {
                    g.add_undirected(*a, *b)?;
                }
            }
        }
        Ok(g)
    }

    /// One-way ring: `ids[i] -> ids[i+1]`, and the last back to the first.
    pub fn ring_directed(ids: &[AgentId]) -> Result<Graph, Error> {
        let mut g = Self::distinct(ids)?;
        if ids.len() >= 2 {
            for (i, a) in ids.iter().enumerate() {
                if let Some(b) = ids.get((i + 1) % ids.len()) {
                    g.edges.insert(Edge { src: *a, dst: *b });
                }
            }
        }
        Ok(g)
    }

    /// Undirected path through the agents in the order given.
    pub fn line(ids: &[AgentId]) -> Result<Graph, Error> {
        let mut g = Self::distinct(ids)?;
        for w in ids.windows(2) {
            if let [a, b] = w {
                g.add_undirected(*a, *b)?;
            }
        }
        Ok(g)
    }

    /// Undirected star: `hub` linked both ways to every leaf.
    pub fn star(hub: AgentId, leaves: &[AgentId]) -> Result<Graph, Error> {
        let mut all = vec![hub];
        all.extend_from_slice(leaves);
        let mut g = Self::distinct(&all)?;
        for l in leaves {
            g.add_undirected(hub, *l)?;
        }
        Ok(g)
    }

    /// Every agent to every other.
    pub fn complete(ids: &[AgentId]) -> Result<Graph, Error> {
        let mut g = Self::distinct(ids)?;
        for a in ids {
            for b in ids {
                if a != b {
                    g.edges.insert(Edge { src: *a, dst: *b });
                }
            }
        }
        Ok(g)
    }

    /// Undirected 4-neighbour grid, `ids` in row-major order.
    pub fn grid(rows: usize, cols: usize, ids: &[AgentId]) -> Result<Graph, Error> {
        if rows.checked_mul(cols) != Some(ids.len()) {
            return Err(Error::GridSize {
                rows,
                cols,
                agents: ids.len(),
            });
        }
        let mut g = Self::distinct(ids)?;
        for r in 0..rows {
            for c in 0..cols {
                let at = |r: usize, c: usize| ids.get(r * cols + c).copied();
                let Some(a) = at(r, c) else { continue };
                if c + 1 < cols {
                    if let Some(b) = at(r, c + 1) {
                        g.add_undirected(a, b)?;
                    }
                }
                if r + 1 < rows {
                    if let Some(b) = at(r + 1, c) {
                        g.add_undirected(a, b)?;
                    }
                }
            }
        }
        Ok(g)
    }

    /// Each agent sends to its `k` nearest others by Euclidean distance (directed: `a` being
    /// among `b`'s nearest does not make `b` one of `a`'s). Ties are broken by the smaller
    /// agent id, so the result depends only on the input. Positions must be finite.
    pub fn k_nearest(positions: &[(AgentId, [f64; 3])], k: usize) -> Result<Graph, Error> {
        let ids: Vec<AgentId> = positions.iter().map(|(a, _)| *a).collect();
        let mut g = Self::distinct(&ids)?;
        if k >= positions.len() && !(k == 0 && positions.is_empty()) {
            return Err(Error::KTooLarge {
                k,
                agents: positions.len(),
            });
        }
        for (a, p) in positions {
            if p.iter().any(|v| !v.is_finite()) {
                return Err(Error::NonFinitePosition(*a));
            }
        }
        for (a, pa) in positions {
            let mut others: Vec<(f64, AgentId)> = positions
                .iter()
                .filter(|(b, _)| b != a)
                .map(|(b, pb)| {
                    let d2: f64 = pa.iter().zip(pb).map(|(x, y)| (x - y) * (x - y)).sum();
                    (d2, *b)
                })
                .collect();
            // total_cmp is a total order on finite values, so the sort is fully determined.
            others.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
            for (_, b) in others.iter().take(k) {
                g.edges.insert(Edge { src: *a, dst: *b });
            }
        }
        Ok(g)
    }

    /// [`Graph::k_nearest`] for single-precision positions (as the Crazyflie reports them).
    pub fn k_nearest_f32(positions: &[(AgentId, [f32; 3])], k: usize) -> Result<Graph, Error> {
        let p: Vec<(AgentId, [f64; 3])> = positions
            .iter()
            .map(|(a, v)| (*a, v.map(f64::from)))
            .collect();
        Self::k_nearest(&p, k)
    }

    fn distinct(ids: &[AgentId]) -> Result<Graph, Error> {
        let mut g = Graph::new();
        for a in ids {
            if !g.agents.insert(*a) {
                return Err(Error::RepeatedAgent(*a));
            }
        }
        Ok(g)
    }

    // ----- exports -----

    /// `A[i][j] = 1` iff edge `agents[i] -> agents[j]`, agents ascending (row = sender, as the
    /// thesis prints it).
    pub fn adjacency_matrix(&self) -> Vec<Vec<u8>> {
        let ids: Vec<AgentId> = self.agents().collect();
        ids.iter()
            .map(|a| {
                ids.iter()
                    .map(|b| u8::from(self.edges.contains(&Edge { src: *a, dst: *b })))
                    .collect()
            })
            .collect()
    }

    /// The graph Laplacian `L = D_out - A`, with `D_out` the diagonal of **out**-degrees and `A`
    /// as in [`Graph::adjacency_matrix`]. Every row sums to zero. For an undirected graph (every
    /// edge in both directions) this is the symmetric Laplacian of eq. 8.9 / 8.11; for a directed
    /// one, the term an agent can compute from what it *receives* is [`Graph::in_laplacian`].
    pub fn laplacian(&self) -> Vec<Vec<i64>> {
        let a = self.adjacency_matrix();
        a.iter()
            .enumerate()
            .map(|(i, row)| {
                let deg: i64 = row.iter().map(|v| i64::from(*v)).sum();
                row.iter()
                    .enumerate()
                    .map(|(j, v)| if i == j { deg } else { -i64::from(*v) })
                    .collect()
            })
            .collect()
    }

    /// `L_in = D_in - Aᵀ`: row `i` combines agent `i`'s in-neighbours, the ones whose packets it
    /// gets. Equal to [`Graph::laplacian`] when the graph is undirected.
    pub fn in_laplacian(&self) -> Vec<Vec<i64>> {
        let a = self.adjacency_matrix();
        let n = a.len();
        (0..n)
            .map(|i| {
                let deg: i64 = (0..n)
                    .map(|j| i64::from(a.get(j).and_then(|r| r.get(i)).copied().unwrap_or(0)))
                    .sum();
                (0..n)
                    .map(|j| {
                        if i == j {
                            deg
                        } else {
                            -i64::from(a.get(j).and_then(|r| r.get(i)).copied().unwrap_or(0))
                        }
                    })
                    .collect()
            })
            .collect()
    }

    /// Displays the adjacency matrix as the thesis's client printed it at startup (figure 4.1):
    /// one row per line, each entry preceded by a space.
    ///
    /// ```text
    ///  0 1 0 1
    ///  1 0 1 0
    /// ```
    pub fn display_matrix(&self) -> MatrixDisplay<'_> {
        MatrixDisplay { graph: self }
    }

    /// The whole startup block of figure 4.1: `Edge from A to B added` per edge, then
    /// `Network adjacency matrix` and the matrix.
    pub fn startup_log(&self) -> String {
        let mut s = String::new();
        for e in &self.edges {
            s.push_str(&format!("Edge from {} to {} added\n", e.src, e.dst));
        }
        s.push_str("Network adjacency matrix\n");
        s.push_str(&self.display_matrix().to_string());
        s
    }
}

/// See [`Graph::display_matrix`].
#[derive(Debug, Clone, Copy)]
pub struct MatrixDisplay<'a> {
    graph: &'a Graph,
}

impl fmt::Display for MatrixDisplay<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for row in self.graph.adjacency_matrix() {
            for v in row {
                write!(f, " {v}")?;
            }
            writeln!(f)?;
        }
        Ok(())
    }
}

fn parse_err(line: usize, column: usize, reason: ParseReason) -> Error {
    Error::Parse {
        line,
        column,
        reason,
    }
}

fn parse_id(tok: &str, line: usize, column: usize) -> Result<AgentId, Error> {
    tok.parse::<u16>()
        .map(AgentId)
        .map_err(|_| parse_err(line, column, ParseReason::BadId(tok.into())))
}

/// Tokens separated by whitespace or commas (and, for edge lists, `->`), each with its 1-based
/// column counted in characters, so error positions match what an editor shows.
fn tokens(line: &str, arrow: bool) -> Vec<(usize, &str)> {
    let mut out = Vec::new();
    let mut start: Option<(usize, usize)> = None; // (byte, column) of the current token
    let mut chars = line.char_indices().enumerate().peekable();
    while let Some((i, (byte, ch))) = chars.next() {
        let col = i + 1;
        let is_arrow =
            arrow && ch == '-' && line.get(byte + 1..).is_some_and(|r| r.starts_with('>'));
        let sep = ch.is_whitespace() || ch == ',' || is_arrow;
        match (sep, start) {
            (false, None) => start = Some((byte, col)),
            (true, Some((b, c))) => {
                out.push((c, line.get(b..byte).unwrap_or("")));
                start = None;
            }
            _ => {}
        }
        if is_arrow {
            chars.next(); // the '>'
        }
    }
    if let Some((b, c)) = start {
        out.push((c, line.get(b..).unwrap_or("")));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ids(n: usize) -> Vec<AgentId> {
        AgentId::range(1, n)
    }

    #[test]
    fn ring_of_four_laplacian_is_eq_8_11() {
        let g = Graph::ring(&ids(4)).unwrap();
        let expected = vec![
            vec![2, -1, 0, -1],
            vec![-1, 2, -1, 0],
            vec![0, -1, 2, -1],
            vec![-1, 0, -1, 2],
        ];
        assert_eq!(g.laplacian(), expected);
        assert_eq!(g.in_laplacian(), expected);
    }

    #[test]
    fn startup_log_matches_figure_4_1() {
        let g = Graph::parse_edge_list("1 2\n1 4\n2 1\n2 3\n3 2\n3 4\n4 1\n4 3\n").unwrap();
        let expected = "Edge from 1 to 2 added\nEdge from 1 to 4 added\nEdge from 2 to 1 added\n\
Edge from 2 to 3 added\nEdge from 3 to 2 added\nEdge from 3 to 4 added\nEdge from 4 to 1 added\n\
Edge from 4 to 3 added\nNetwork adjacency matrix\n 0 1 0 1\n 1 0 1 0\n 0 1 0 1\n 1 0 1 0\n";
        assert_eq!(g.startup_log(), expected);
        assert_eq!(g, Graph::ring(&ids(4)).unwrap());
    }

    #[test]
    fn edge_list_both_syntaxes_and_comments() {
        let g = Graph::parse_edge_list("# swarm\n1->2\n 2 -> 3 # ok\n\n3 1\n").unwrap();
        let e: Vec<Edge> = g.edges().collect();
        assert_eq!(e, vec![Edge::new(1, 2), Edge::new(2, 3), Edge::new(3, 1)]);
        assert_eq!(g.agent_count(), 3);
    }

    #[test]
    fn edge_list_errors_have_positions() {
        let err = Graph::parse_edge_list("1 2\n  1 x\n").unwrap_err();
        assert_eq!(
            err,
            Error::Parse {
                line: 2,
                column: 5,
                reason: ParseReason::BadId("x".into())
            }
        );
        assert!(matches!(
            Graph::parse_edge_list("1 2 3"),
            Err(Error::Parse {
                line: 1,
                reason: ParseReason::BadEdge,
                ..
            })
        ));
        assert!(matches!(
            Graph::parse_edge_list("3->3"),
            Err(Error::Parse {
                reason: ParseReason::SelfLoop(AgentId(3)),
                ..
            })
        ));
        assert!(matches!(
            Graph::parse_edge_list("1 2\n1->2"),
            Err(Error::Parse {
                line: 2,
                reason: ParseReason::DuplicateEdge(_),
                ..
            })
        ));
        assert!(Graph::parse_edge_list("70000 1").is_err());
        assert!(Graph::parse_edge_list("1->2->3").is_err());
        assert!(Graph::parse_edge_list("1 - 2").is_err());
        // Columns count characters, not bytes.
        assert_eq!(
            Graph::parse_edge_list("1 2\n\u{e9}1 2").unwrap_err(),
            Error::Parse {
                line: 2,
                column: 1,
                reason: ParseReason::BadId("\u{e9}1".into())
            }
        );
        assert_eq!(
            Graph::parse_edge_list("\u{e9}\u{e9} 1 -> x").unwrap_err(),
            Error::Parse {
                line: 1,
                column: 1,
                reason: ParseReason::BadEdge
            }
        );
        assert_eq!(
            Graph::parse_edge_list("1 -> x").unwrap_err(),
            Error::Parse {
                line: 1,
                column: 6,
                reason: ParseReason::BadId("x".into())
            }
        );
        let g = Graph::parse_edge_list("1,2\n2->3\n3-> 1").unwrap();
        assert_eq!(g.edge_count(), 3);
        assert!(Graph::parse_edge_list("1->").is_err());
        assert!(Graph::parse_edge_list("->2").is_err());
    }

    #[test]
    fn adjacency_round_trip() {
        let text = " 0 1 0 1\n 1 0 1 0\n 0 1 0 1\n 1 0 1 0\n";
        let g = Graph::parse_adjacency(text, 1).unwrap();
        assert_eq!(g, Graph::ring(&ids(4)).unwrap());
        assert_eq!(g.display_matrix().to_string(), text);
        let g0 = Graph::parse_adjacency("0,1\n0,0", 0).unwrap();
        assert_eq!(g0.edges().collect::<Vec<_>>(), vec![Edge::new(0, 1)]);
    }

    #[test]
    fn adjacency_errors_have_line_and_column() {
        assert_eq!(
            Graph::parse_adjacency("0 1\n1 2\n", 1).unwrap_err(),
            Error::Parse {
                line: 2,
                column: 3,
                reason: ParseReason::BadEntry("2".into())
            }
        );
        assert_eq!(
            Graph::parse_adjacency("0 1\n1 0 1\n", 1).unwrap_err(),
            Error::Parse {
                line: 2,
                column: 5,
                reason: ParseReason::RowLength {
                    expected: 2,
                    got: 3
                }
            }
        );
        assert!(matches!(
            Graph::parse_adjacency("0 1 0\n1 0 0\n", 1),
            Err(Error::Parse {
                reason: ParseReason::NotSquare { rows: 2, cols: 3 },
                ..
            })
        ));
        assert!(matches!(
            Graph::parse_adjacency("1 0\n0 0\n", 1),
            Err(Error::Parse {
                line: 1,
                column: 1,
                reason: ParseReason::SelfLoop(AgentId(1))
            })
        ));
        assert_eq!(Graph::parse_adjacency("", 1).unwrap(), Graph::new());
    }

    #[test]
    fn topologies() {
        let line = Graph::line(&ids(3)).unwrap();
        assert_eq!(
            line.adjacency_matrix(),
            vec![vec![0, 1, 0], vec![1, 0, 1], vec![0, 1, 0]]
        );
        let star = Graph::star(AgentId(1), &AgentId::range(2, 3)).unwrap();
        assert_eq!(star.edge_count(), 6);
        assert_eq!(star.out_neighbours(AgentId(1)).count(), 3);
        assert_eq!(
            star.out_neighbours(AgentId(3)).collect::<Vec<_>>(),
            vec![AgentId(1)]
        );
        let k = Graph::complete(&ids(5)).unwrap();
        assert_eq!(k.edge_count(), 20);
        let grid = Graph::grid(2, 3, &ids(6)).unwrap();
        // 2x3 grid: 7 undirected links.
        assert_eq!(grid.edge_count(), 14);
        assert_eq!(
            grid.out_neighbours(AgentId(5)).collect::<Vec<_>>(),
            AgentId::range(2, 1)
                .into_iter()
                .chain([AgentId(4), AgentId(6)])
                .collect::<Vec<_>>()
        );
        assert!(matches!(
            Graph::grid(2, 2, &ids(5)),
            Err(Error::GridSize { .. })
        ));
        let dr = Graph::ring_directed(&ids(3)).unwrap();
        assert_eq!(
            dr.edges().collect::<Vec<_>>(),
            vec![Edge::new(1, 2), Edge::new(2, 3), Edge::new(3, 1)]
        );
        assert_eq!(Graph::ring(&ids(2)).unwrap().edge_count(), 2);
        assert_eq!(Graph::ring(&ids(1)).unwrap().edge_count(), 0);
        assert!(matches!(
            Graph::ring(&[AgentId(1), AgentId(1)]),
            Err(Error::RepeatedAgent(AgentId(1)))
        ));
    }

    #[test]
    fn k_nearest_breaks_ties_by_id() {
        // Agent 1 at the origin, 2 and 3 equally far, 4 farther.
        let pos = [
            (AgentId(1), [0.0, 0.0, 0.0]),
            (AgentId(3), [0.0, 1.0, 0.0]),
            (AgentId(2), [1.0, 0.0, 0.0]),
            (AgentId(4), [5.0, 0.0, 0.0]),
        ];
        let g = Graph::k_nearest(&pos, 1).unwrap();
        assert_eq!(
            g.out_neighbours(AgentId(1)).collect::<Vec<_>>(),
            vec![AgentId(2)]
        );
        assert_eq!(
            g.out_neighbours(AgentId(4)).collect::<Vec<_>>(),
            vec![AgentId(2)]
        );
        assert_eq!(Graph::k_nearest(&pos, 3).unwrap().edge_count(), 12);
        assert_eq!(
            Graph::k_nearest(&pos, 4).unwrap_err(),
            Error::KTooLarge { k: 4, agents: 4 }
        );
        let bad = [(AgentId(1), [f64::NAN, 0.0, 0.0]), (AgentId(2), [0.0; 3])];
        assert_eq!(
            Graph::k_nearest(&bad, 1).unwrap_err(),
            Error::NonFinitePosition(AgentId(1))
        );
        let f = [(AgentId(1), [0.0f32; 3]), (AgentId(2), [1.0f32, 0.0, 0.0])];
        assert_eq!(Graph::k_nearest_f32(&f, 1).unwrap().edge_count(), 2);
    }

    #[test]
    fn graph_edits_are_checked() {
        let mut g = Graph::with_agents(ids(2));
        assert_eq!(
            g.add_edge(Edge::new(1, 1)),
            Err(Error::SelfLoop(AgentId(1)))
        );
        assert_eq!(
            g.add_edge(Edge::new(1, 9)),
            Err(Error::UnknownAgent(AgentId(9)))
        );
        g.add_edge(Edge::new(1, 2)).unwrap();
        assert_eq!(
            g.add_edge(Edge::new(1, 2)),
            Err(Error::DuplicateEdge(Edge::new(1, 2)))
        );
        g.remove_edge(Edge::new(1, 2)).unwrap();
        assert_eq!(
            g.remove_edge(Edge::new(1, 2)),
            Err(Error::UnknownEdge(Edge::new(1, 2)))
        );
    }
}
