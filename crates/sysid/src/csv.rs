//! The CSV form every recording takes: `#` comment lines, one header line of column names, then
//! rows of numbers separated by commas. Columns are found by name, so their order is free and
//! extra columns are ignored.

use thiserror::Error;

/// The most data rows a recording may have (2 minutes at 1 kHz is 120 000).
pub const MAX_ROWS: usize = 1_000_000;

/// Why a CSV could not be read.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CsvError {
    #[error("the CSV has no header line")]
    NoHeader,
    #[error("the CSV has no column {name:?} (header: {header})")]
    MissingColumn { name: String, header: String },
    #[error("line {line}: {found} fields, the header has {expected}")]
    FieldCount {
        line: usize,
        expected: usize,
        found: usize,
    },
    #[error("line {line}, column {column:?}: {text:?} is not a finite number")]
    NotANumber {
        line: usize,
        column: String,
        text: String,
    },
    #[error("the CSV has more than {max} data rows")]
    TooManyRows { max: usize },
    #[error("the CSV has {found} data rows, at least {needed} are needed")]
    TooFewRows { found: usize, needed: usize },
    #[error("line {line}: {column} = {value} does not increase (previous {previous})")]
    NotIncreasing {
        line: usize,
        column: String,
        value: f64,
        previous: f64,
    },
}

/// A parsed table: every column that was asked for, as `f64`, with the line of each row.
#[derive(Debug, Clone, PartialEq)]
pub struct Table {
    names: Vec<String>,
    columns: Vec<Vec<f64>>,
    lines: Vec<usize>,
}

impl Table {
    /// Parses `text`, keeping only the columns in `wanted` (all of them must be present) and
    /// the optional ones in `optional` that are.
    pub fn parse(text: &str, wanted: &[&str], optional: &[&str]) -> Result<Table, CsvError> {
        let mut rows = text
            .lines()
            .enumerate()
            .map(|(i, l)| (i + 1, l.trim()))
            .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'));
        let (_, header) = rows.next().ok_or(CsvError::NoHeader)?;
        let fields: Vec<&str> = header.split(',').map(str::trim).collect();
        let mut picks = Vec::new();
        for &name in wanted {
            let idx =
                fields
                    .iter()
                    .position(|f| *f == name)
                    .ok_or_else(|| CsvError::MissingColumn {
                        name: name.to_owned(),
                        header: header.to_owned(),
                    })?;
            picks.push((name, idx));
        }
        for &name in optional {
            if let Some(idx) = fields.iter().position(|f| *f == name) {
                picks.push((name, idx));
            }
        }
        let mut columns = vec![Vec::new(); picks.len()];
        let mut lines = Vec::new();
        for (line, row) in rows {
            if lines.len() == MAX_ROWS {
                return Err(CsvError::TooManyRows { max: MAX_ROWS });
            }
            let cells: Vec<&str> = row.split(',').map(str::trim).collect();
            if cells.len() != fields.len() {
                return Err(CsvError::FieldCount {
                    line,
                    expected: fields.len(),
                    found: cells.len(),
                });
            }
            for (col, &(name, idx)) in columns.iter_mut().zip(&picks) {
                let text = cells.get(idx).copied().unwrap_or_default();
                let v = text
                    .parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| CsvError::NotANumber {
                        line,
                        column: name.to_owned(),
                        text: text.to_owned(),
                    })?;
                col.push(v);
            }
            lines.push(line);
        }
        Ok(Table {
            names: picks.iter().map(|(n, _)| (*n).to_owned()).collect(),
            columns,
            lines,
        })
    }

    /// Number of data rows.
    pub fn len(&self) -> usize {
        self.lines.len()
    }

    pub fn is_empty(&self) -> bool {
        self.lines.is_empty()
    }

    /// The column `name`, if it was asked for and present.
    pub fn column(&self, name: &str) -> Option<&[f64]> {
        self.names
            .iter()
            .position(|n| n == name)
            .and_then(|i| self.columns.get(i))
            .map(Vec::as_slice)
    }

    /// The column `name`, which must have been in `wanted`.
    pub fn required(&self, name: &str) -> Result<&[f64], CsvError> {
        self.column(name).ok_or_else(|| CsvError::MissingColumn {
            name: name.to_owned(),
            header: self.names.join(","),
        })
    }

    /// Checks there are at least `needed` rows.
    pub fn at_least(&self, needed: usize) -> Result<(), CsvError> {
        if self.len() < needed {
            Err(CsvError::TooFewRows {
                found: self.len(),
                needed,
            })
        } else {
            Ok(())
        }
    }

    /// Checks column `name` strictly increases (a time column).
    pub fn increasing(&self, name: &str) -> Result<(), CsvError> {
        let col = self.required(name)?;
        for (i, w) in col.windows(2).enumerate() {
            if let [a, b] = w {
                if b <= a {
                    return Err(CsvError::NotIncreasing {
                        line: self.lines.get(i + 1).copied().unwrap_or_default(),
                        column: name.to_owned(),
                        value: *b,
                        previous: *a,
                    });
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn columns_by_name_with_comments_and_extras() {
        let t = Table::parse(
            "# a swing\nb, t_s ,x\n1,0,9\n\n2,0.5,9\n",
            &["t_s", "b"],
            &["y"],
        )
        .unwrap();
        assert_eq!(t.len(), 2);
        assert_eq!(t.column("t_s").unwrap(), &[0.0, 0.5]);
        assert_eq!(t.column("b").unwrap(), &[1.0, 2.0]);
        assert!(t.column("y").is_none());
        t.increasing("t_s").unwrap();
    }

    #[test]
    fn bad_input_is_a_typed_error_with_its_line() {
        assert_eq!(
            Table::parse("# only\n", &["t"], &[]),
            Err(CsvError::NoHeader)
        );
        assert!(matches!(
            Table::parse("a\n1\n", &["t"], &[]),
            Err(CsvError::MissingColumn { .. })
        ));
        assert_eq!(
            Table::parse("t,a\n1,2\n3\n", &["t"], &[]),
            Err(CsvError::FieldCount {
                line: 3,
                expected: 2,
                found: 1
            })
        );
        let e = Table::parse("t\n1\nNaN\n", &["t"], &[]).unwrap_err();
        assert!(matches!(e, CsvError::NotANumber { line: 3, .. }), "{e}");
        let e = Table::parse("t\n1\nx\n", &["t"], &[]).unwrap_err();
        assert!(e.to_string().contains("line 3"), "{e}");
        let t = Table::parse("t\n1\n1\n", &["t"], &[]).unwrap();
        assert!(matches!(
            t.increasing("t"),
            Err(CsvError::NotIncreasing { line: 3, .. })
        ));
        assert!(t.at_least(3).is_err());
    }
}
