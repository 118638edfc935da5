//! Config errors: one message that names the file, the line, the column and the key.
//!
//! Both passes end here. Parse errors come from `toml`/serde with a byte span; validation
//! errors come from [`super::validate`] with a [`KeyPath`]. Either way the position is found in
//! the span-carrying [`toml::de::DeTable`] of the same text, so a validation error points to
//! the line of the key it is about, not just to the file.

use core::fmt;
use core::ops::Range;

use toml::de::{DeTable, DeValue};
use toml::Spanned;

/// One step of a key path: a table key or an array index.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Seg {
    Key(String),
    Index(usize),
}

/// Where in the document a value lives: `crazyflie[1].controller.pid.x.kp`.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct KeyPath(pub Vec<Seg>);

impl KeyPath {
    pub fn root() -> KeyPath {
        KeyPath(Vec::new())
    }

    /// This path with a key appended.
    pub fn key(&self, k: &str) -> KeyPath {
        let mut p = self.clone();
        p.0.push(Seg::Key(k.to_owned()));
        p
    }

    /// This path with an array index appended.
    pub fn index(&self, i: usize) -> KeyPath {
        let mut p = self.clone();
        p.0.push(Seg::Index(i));
        p
    }

    pub fn is_root(&self) -> bool {
        self.0.is_empty()
    }

    /// The path without its last step.
    pub fn parent(&self) -> KeyPath {
        let mut p = self.clone();
        p.0.pop();
        p
    }

    /// The last key, if the path ends in one.
    pub fn last_key(&self) -> Option<&str> {
        match self.0.last() {
            Some(Seg::Key(k)) => Some(k),
            _ => None,
        }
    }
}

impl fmt::Display for KeyPath {
    /// The way the file spells it: `[daemon]`, `[[crazyflie]] #2 controller.pid.x`,
    /// `[takeoff] default.steps[1]`. Array-of-tables elements count from 1, as people do when
    /// they read a file top to bottom.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut rest = self.0.as_slice();
        match rest {
            [] => return f.write_str("the top level"),
            [Seg::Key(k), Seg::Index(i), tail @ ..] if is_table_array(k) => {
                write!(f, "[[{k}]] #{}", i + 1)?;
                rest = tail;
            }
            [Seg::Key(k), tail @ ..] => {
                write!(f, "[{k}]")?;
                rest = tail;
            }
            [Seg::Index(_), ..] => {}
        }
        let mut first = true;
        for seg in rest {
            match seg {
                Seg::Key(k) if first => write!(f, " {k}")?,
                Seg::Key(k) => write!(f, ".{k}")?,
                Seg::Index(i) if first => write!(f, " [{i}]")?,
                Seg::Index(i) => write!(f, "[{i}]")?,
            }
            first = false;
        }
        Ok(())
    }
}

/// The top-level arrays of tables (`[[radio]]`, …), written with a 1-based number.
fn is_table_array(k: &str) -> bool {
    matches!(k, "radio" | "crazyflie" | "mocap")
}

/// A 1-based line and column (columns count characters, not bytes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Location {
    pub line: usize,
    pub column: usize,
}

impl Location {
    /// The line and column of byte `offset` in `text` (clamped to the text).
    pub fn of_offset(text: &str, offset: usize) -> Location {
        let mut offset = offset.min(text.len());
        while !text.is_char_boundary(offset) {
            offset -= 1;
        }
        let before = text.get(..offset).unwrap_or("");
        let line = before.matches('\n').count() + 1;
        let line_start = before.rfind('\n').map_or(0, |i| i + 1);
        let column = before.get(line_start..).map_or(0, |s| s.chars().count()) + 1;
        Location { line, column }
    }
}

/// What is wrong, without where.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ErrorKind {
    /// The text is not TOML.
    #[error("TOML syntax error: {message}")]
    Syntax { message: String },
    /// A key that no section of this schema has (often a typo).
    #[error("unknown key {key:?} in {section} (expected one of: {})", expected.join(", "))]
    UnknownKey {
        key: String,
        section: KeyPath,
        expected: Vec<String>,
    },
    /// A required key is absent.
    #[error("missing required key {key:?} in {section}")]
    MissingKey { key: String, section: KeyPath },
    /// A value of the wrong type or that its type rejects (a bad URI, an unknown variant).
    #[error("{path}: {message}")]
    InvalidValue { path: KeyPath, message: String },
    /// The second pass: the file is well-formed but says something impossible.
    #[error("{path}: {problem}")]
    Invalid { path: KeyPath, problem: Problem },
    /// The file could not be read.
    #[error("cannot read the file: {message}")]
    Io { message: String },
    /// A config could not be written as TOML (a bug: every config is representable).
    #[error("cannot write the config as TOML: {message}")]
    Serialize { message: String },
}

/// What validation found.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Problem {
    #[error("{what} {name:?} is used twice (first at {first})")]
    Duplicate {
        what: &'static str,
        name: String,
        first: KeyPath,
    },
    #[error("refers to {what} {name:?}, which is not defined{hint}")]
    UnknownReference {
        what: &'static str,
        name: String,
        hint: String,
    },
    #[error("must be finite, got {value}")]
    NotFinite { value: f64 },
    #[error("{value} is out of range: {expected}")]
    OutOfRange { value: String, expected: String },
    #[error("wrong shape: expected {expected}, got {found}")]
    Shape { expected: String, found: String },
    #[error("{0}")]
    Other(String),
}

/// A config that could not be loaded: where, and what.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigError {
    /// The file name (or `<sim>`, `<string>`) the text came from.
    pub origin: String,
    /// Where in the text, when the problem has a place there.
    pub location: Option<Location>,
    /// Boxed: errors are rare and `Result<Config, ConfigError>` should stay small.
    pub kind: Box<ErrorKind>,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.location {
            Some(l) => write!(f, "{}:{}:{}: {}", self.origin, l.line, l.column, self.kind),
            None => write!(f, "{}: {}", self.origin, self.kind),
        }
    }
}

impl std::error::Error for ConfigError {}

impl ConfigError {
    /// The line the error points to, if any.
    pub fn line(&self) -> Option<usize> {
        self.location.map(|l| l.line)
    }

    /// Turn a `toml` error into one of ours, naming the key path the span falls in.
    pub(crate) fn from_toml(origin: &str, text: &str, e: &toml::de::Error) -> ConfigError {
        let span = e.span();
        let location = span.clone().map(|s| Location::of_offset(text, s.start));
        // A syntax error means there is no tree; otherwise find where the span is.
        let tree = DeTable::parse(text).ok();
        let kind = match (&tree, span) {
            (Some(tree), Some(span)) => {
                let path = path_at(tree.get_ref(), &span);
                classify(e.message(), path)
            }
            (Some(_), None) => classify(e.message(), KeyPath::root()),
            (None, _) => ErrorKind::Syntax {
                message: one_line(e.message()),
            },
        };
        ConfigError {
            origin: origin.to_owned(),
            location,
            kind: Box::new(kind),
        }
    }

    /// A validation problem at `path`, located in `text` when there is one.
    pub(crate) fn invalid(
        origin: &str,
        tree: Option<&DeTable<'_>>,
        text: &str,
        path: KeyPath,
        problem: Problem,
    ) -> ConfigError {
        let location = tree
            .and_then(|t| span_of(t, &path))
            .map(|s| Location::of_offset(text, s.start));
        ConfigError {
            origin: origin.to_owned(),
            location,
            kind: Box::new(ErrorKind::Invalid { path, problem }),
        }
    }
}

fn one_line(s: &str) -> String {
    s.trim()
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect::<Vec<_>>()
        .join("; ")
}

/// Turn serde's message into our wording. serde's phrasing ("unknown field `x`, expected one
/// of `a`, `b`") has been stable for years; anything that does not match keeps its text.
fn classify(message: &str, path: KeyPath) -> ErrorKind {
    let message = one_line(message);
    if let Some(rest) = message.strip_prefix("unknown field ") {
        let (key, tail) = split_ticked(rest);
        let expected = tail
            .trim_start_matches(',')
            .trim()
            .trim_start_matches("expected one of")
            .trim_start_matches("expected")
            .split([',', ' '])
            .map(|s| s.trim().trim_matches('`'))
            .filter(|s| *s != "or")
            .filter(|s| !s.is_empty() && *s != "there are no fields")
            .map(str::to_owned)
            .collect();
        let section = if path.last_key() == Some(key.as_str()) {
            path.parent()
        } else {
            path
        };
        return ErrorKind::UnknownKey {
            key,
            section,
            expected,
        };
    }
    if let Some(rest) = message.strip_prefix("missing field ") {
        let (key, _) = split_ticked(rest);
        return ErrorKind::MissingKey { key, section: path };
    }
    ErrorKind::InvalidValue { path, message }
}

/// "`name`, rest" → ("name", ", rest").
fn split_ticked(s: &str) -> (String, &str) {
    let s = s.trim_start_matches('`');
    match s.split_once('`') {
        Some((k, tail)) => (k.to_owned(), tail),
        None => (s.to_owned(), ""),
    }
}

/// The deepest key path whose key or value span contains `span.start`.
fn path_at(table: &DeTable<'_>, span: &Range<usize>) -> KeyPath {
    let mut path = KeyPath::root();
    descend_table(table, span.start, &mut path);
    path
}

fn descend_table(table: &DeTable<'_>, at: usize, path: &mut KeyPath) {
    for (k, v) in table.iter() {
        let key_hit = k.span().contains(&at);
        if key_hit || v.span().contains(&at) || implicit_contains(v, at) {
            path.0.push(Seg::Key(k.get_ref().to_string()));
            if !key_hit {
                descend_value(v, at, path);
            }
            return;
        }
    }
}

fn descend_value(v: &Spanned<DeValue<'_>>, at: usize, path: &mut KeyPath) {
    match v.get_ref() {
        DeValue::Table(t) => descend_table(t, at, path),
        DeValue::Array(a) => {
            for (i, e) in a.iter().enumerate() {
                if e.span().contains(&at) || implicit_contains(e, at) {
                    path.0.push(Seg::Index(i));
                    descend_value(e, at, path);
                    return;
                }
            }
        }
        _ => {}
    }
}

/// Tables built from `[header]` sections may carry a span that covers only the header, so a
/// position inside their body is found through their children instead.
fn implicit_contains(v: &Spanned<DeValue<'_>>, at: usize) -> bool {
    match v.get_ref() {
        DeValue::Table(t) => t.iter().any(|(k, v)| {
            k.span().contains(&at) || v.span().contains(&at) || implicit_contains(v, at)
        }),
        DeValue::Array(a) => a
            .iter()
            .any(|e| e.span().contains(&at) || implicit_contains(e, at)),
        _ => false,
    }
}

/// The span to report for `path`: its key if the key is in the file, otherwise the nearest
/// ancestor that is (a defaulted key has no line of its own, its table does).
pub(crate) fn span_of(table: &DeTable<'_>, path: &KeyPath) -> Option<Range<usize>> {
    let mut best: Option<Range<usize>> = None;
    let mut current: Option<&Spanned<DeValue<'_>>> = None;
    let mut top: Option<&DeTable<'_>> = Some(table);
    for seg in &path.0 {
        let next = match (seg, current, top) {
            (Seg::Key(name), None, Some(t)) => find_key(t, name),
            (Seg::Key(name), Some(v), _) => v.get_ref().as_table().and_then(|t| find_key(t, name)),
            (Seg::Index(i), Some(v), _) => v
                .get_ref()
                .as_array()
                .and_then(|a| a.get(*i))
                .map(|e| (first_span(e), e)),
            _ => None,
        };
        match next {
            Some((span, v)) => {
                best = Some(span);
                current = Some(v);
                top = None;
            }
            None => break,
        }
    }
    best
}

fn find_key<'a, 'i>(
    t: &'a DeTable<'i>,
    name: &str,
) -> Option<(Range<usize>, &'a Spanned<DeValue<'i>>)> {
    t.iter()
        .find(|(k, _)| k.get_ref().as_ref() == name)
        .map(|(k, v)| (k.span(), v))
}

/// Where an array element starts: its own span, or (for an element built from a
/// `[[header]]`) the earliest span inside it.
fn first_span(e: &Spanned<DeValue<'_>>) -> Range<usize> {
    let own = e.span();
    if own.start < own.end {
        return own;
    }
    match e.get_ref() {
        DeValue::Table(t) => t
            .iter()
            .map(|(k, _)| k.span())
            .min_by_key(|s| s.start)
            .unwrap_or(own),
        _ => own,
    }
}
