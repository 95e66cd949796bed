//! A small typed layer over the `csv` crate shared by the SinD and ETH/UCY readers:
//! columns are looked up by header name, every cell is parsed with an error that names
//! the file, the line and the column, and non-finite numbers are rejected. Values with
//! a physical meaning are checked against the [`limits`] too: a frame rate of 10^20 Hz
//! parses as a number, yet would turn into four billion frames downstream. Keeping this
//! in one place is what makes every reader report bad input the same way.

use std::fmt;
use std::path::{Path, PathBuf};

/// The physical ranges the readers accept, generous for a road intersection or a
/// pedestrian scene; a value outside is a broken file, not data.
pub mod limits {
    /// Largest |x|, |y|, metres from the scene's origin.
    pub const POSITION_M: f64 = 100_000.0;
    /// Largest |velocity component|, m/s (360 km/h).
    pub const SPEED_M_S: f64 = 100.0;
    /// Largest |acceleration component|, m/s² (about 10 g).
    pub const ACCEL_M_S2: f64 = 100.0;
    /// Largest agent length or width, metres (sizes are at least 0).
    pub const SIZE_M: f64 = 50.0;
    /// Raw video frame rates, Hz.
    pub const FRAME_RATE_HZ: (f64, f64) = (1.0, 240.0);
    /// Longest recording, seconds (one day).
    pub const DURATION_S: f64 = 86_400.0;
    /// Largest data-frame id (11.6 days at 10 Hz); recordings are read into one slot
    /// per frame, so a larger id would mean gigabytes of empty frames.
    pub const FRAME_ID: u32 = 10_000_000;
    /// Largest |raw frame id| (video frames, light timelines, ETH/UCY files).
    pub const RAW_FRAME_ID: i64 = 100_000_000;
    /// Largest |timestamp|, milliseconds (11.6 days).
    pub const TIMESTAMP_MS: f64 = 1.0e9;
}

/// Why one data file could not be read. Every variant names the file; those about a
/// cell also name the 1-based line and the column.
#[derive(Debug, thiserror::Error)]
pub enum TableError {
    /// The file could not be opened or read.
    #[error("{path}: cannot read: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The file has no header line at all.
    #[error("{path}: empty file (no header line)")]
    Empty { path: PathBuf },
    /// A required column is not in the header.
    #[error("{path}: line 1: missing column {column:?} (header has: {header})")]
    MissingColumn {
        path: PathBuf,
        column: String,
        header: String,
    },
    /// A row has a different number of fields from the header (e.g. truncated).
    #[error("{path}: line {line}: expected {expected} fields, found {found} (truncated row?)")]
    RowLength {
        path: PathBuf,
        line: u64,
        expected: u64,
        found: u64,
    },
    /// A cell could not be parsed.
    #[error("{path}: line {line}, column {column:?}: {reason} (cell {value:?})")]
    Cell {
        path: PathBuf,
        line: u64,
        column: String,
        value: String,
        reason: String,
    },
    /// Any other CSV-level error (invalid UTF-8, ...).
    #[error("{path}: line {line}: {message}")]
    Csv {
        path: PathBuf,
        line: u64,
        message: String,
    },
}

impl TableError {
    /// The file the error is about.
    pub fn path(&self) -> &Path {
        match self {
            TableError::Io { path, .. }
            | TableError::Empty { path }
            | TableError::MissingColumn { path, .. }
            | TableError::RowLength { path, .. }
            | TableError::Cell { path, .. }
            | TableError::Csv { path, .. } => path,
        }
    }
}

/// An open CSV file with its header.
pub struct Table {
    path: PathBuf,
    header: Vec<String>,
    reader: csv::Reader<Box<dyn std::io::Read>>,
}

impl fmt::Debug for Table {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Table")
            .field("path", &self.path)
            .field("header", &self.header)
            .finish()
    }
}

/// One row of a [`Table`], with the context needed for precise errors.
#[derive(Debug)]
pub struct Row<'t> {
    table: &'t Table,
    record: &'t csv::StringRecord,
    line: u64,
}

impl Table {
    /// Opens a comma-separated file with a header line.
    pub fn open(path: &Path) -> Result<Table, TableError> {
        let file = std::fs::File::open(path).map_err(|source| TableError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let reader: Box<dyn std::io::Read> =
            Box::new(std::io::BufReader::with_capacity(1 << 16, file));
        let mut reader = csv::ReaderBuilder::new()
            .has_headers(true)
            .trim(csv::Trim::All)
            .from_reader(reader);
        let header = match reader.headers() {
            Ok(h) => h
                .iter()
                .map(|s| s.trim_start_matches('\u{feff}').trim().to_string())
                .collect::<Vec<_>>(),
            Err(e) => return Err(csv_error(path, e)),
        };
        if header.is_empty() || (header.len() == 1 && header[0].is_empty()) {
            return Err(TableError::Empty {
                path: path.to_path_buf(),
            });
        }
        Ok(Table {
            path: path.to_path_buf(),
            header,
            reader,
        })
    }

    /// The file this table reads.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The header's column names, trimmed.
    pub fn header(&self) -> &[String] {
        &self.header
    }

    /// Index of a required column (exact name, ASCII case-insensitive).
    pub fn col(&self, name: &str) -> Result<usize, TableError> {
        self.find(name).ok_or_else(|| TableError::MissingColumn {
            path: self.path.clone(),
            column: name.to_string(),
            header: self.header.join(","),
        })
    }

    /// Index of a required column that may go by several names.
    pub fn col_any(&self, names: &[&str]) -> Result<usize, TableError> {
        names
            .iter()
            .find_map(|n| self.find(n))
            .ok_or_else(|| TableError::MissingColumn {
                path: self.path.clone(),
                column: names[0].to_string(),
                header: self.header.join(","),
            })
    }

    /// Index of an optional column.
    pub fn find(&self, name: &str) -> Option<usize> {
        self.header
            .iter()
            .position(|h| h.eq_ignore_ascii_case(name))
    }

    /// Calls `f` for every data row, stopping at the first error (from the CSV layer
    /// or from `f`).
    pub fn for_each<E, F>(mut self, mut f: F) -> Result<(), E>
    where
        E: From<TableError>,
        F: FnMut(&Row<'_>) -> Result<(), E>,
    {
        let mut record = csv::StringRecord::new();
        loop {
            let more = match self.reader.read_record(&mut record) {
                Ok(more) => more,
                Err(e) => return Err(csv_error(&self.path, e).into()),
            };
            if !more {
                return Ok(());
            }
            // Blank lines are skipped by the csv crate; a line of only commas is not data.
            if record.iter().all(|c| c.is_empty()) {
                continue;
            }
            let line = record.position().map(|p| p.line()).unwrap_or(0);
            let row = Row {
                table: &self,
                record: &record,
                line,
            };
            f(&row)?;
        }
    }
}

fn csv_error(path: &Path, e: csv::Error) -> TableError {
    let line = e.position().map(|p| p.line()).unwrap_or(0);
    match e.into_kind() {
        csv::ErrorKind::Io(source) => TableError::Io {
            path: path.to_path_buf(),
            source,
        },
        csv::ErrorKind::UnequalLengths {
            pos,
            expected_len,
            len,
        } => TableError::RowLength {
            path: path.to_path_buf(),
            line: pos.map(|p| p.line()).unwrap_or(line),
            expected: expected_len,
            found: len,
        },
        other => TableError::Csv {
            path: path.to_path_buf(),
            line,
            message: format!("{other:?}"),
        },
    }
}

impl Row<'_> {
    /// 1-based line number of this row in its file.
    pub fn line(&self) -> u64 {
        self.line
    }

    /// The raw (trimmed) cell.
    pub fn str(&self, col: usize) -> &str {
        self.record.get(col).unwrap_or("")
    }

    /// A cell error for column `col` with the given reason.
    pub fn error(&self, col: usize, reason: impl Into<String>) -> TableError {
        TableError::Cell {
            path: self.table.path.clone(),
            line: self.line,
            column: self.table.header.get(col).cloned().unwrap_or_default(),
            value: self.str(col).to_string(),
            reason: reason.into(),
        }
    }

    /// A finite floating-point cell.
    pub fn f64(&self, col: usize) -> Result<f64, TableError> {
        let s = self.str(col);
        if s.is_empty() {
            return Err(self.error(col, "empty cell, expected a number"));
        }
        let v: f64 = s.parse().map_err(|_| self.error(col, "not a number"))?;
        if !v.is_finite() {
            return Err(self.error(col, "non-finite number (NaN or infinity)"));
        }
        Ok(v)
    }

    /// A finite floating-point cell that may be empty.
    pub fn opt_f64(&self, col: usize) -> Result<Option<f64>, TableError> {
        if self.str(col).is_empty() {
            Ok(None)
        } else {
            self.f64(col).map(Some)
        }
    }

    /// An integer cell; integers written as floats ("780.0") are accepted when exact.
    pub fn i64(&self, col: usize) -> Result<i64, TableError> {
        let s = self.str(col);
        if s.is_empty() {
            return Err(self.error(col, "empty cell, expected an integer"));
        }
        if let Ok(v) = s.parse::<i64>() {
            return Ok(v);
        }
        let v: f64 = s.parse().map_err(|_| self.error(col, "not an integer"))?;
        if !v.is_finite() || v.fract() != 0.0 || v.abs() > 9.0e15 {
            return Err(self.error(col, "not an integer"));
        }
        Ok(v as i64)
    }

    /// A non-negative integer cell that fits in `u32`.
    pub fn u32(&self, col: usize) -> Result<u32, TableError> {
        let v = self.i64(col)?;
        u32::try_from(v).map_err(|_| self.error(col, "out of range (expected 0..=4294967295)"))
    }

    /// A non-empty text cell.
    pub fn text(&self, col: usize) -> Result<&str, TableError> {
        let s = self.str(col);
        if s.is_empty() {
            Err(self.error(col, "empty cell"))
        } else {
            Ok(s)
        }
    }

    /// A finite number in `lo..=hi`; `what` and `unit` name the quantity in the error
    /// (`"speed", "m/s"`).
    pub fn f64_in(
        &self,
        col: usize,
        lo: f64,
        hi: f64,
        what: &'static str,
        unit: &'static str,
    ) -> Result<f64, TableError> {
        let v = self.f64(col)?;
        check_range(v, lo, hi, what, unit).map_err(|reason| self.error(col, reason.to_string()))?;
        Ok(v)
    }

    /// A finite number of magnitude at most `max` ([`Row::f64_in`] over `-max..=max`).
    pub fn f64_abs(
        &self,
        col: usize,
        max: f64,
        what: &'static str,
        unit: &'static str,
    ) -> Result<f64, TableError> {
        self.f64_in(col, -max, max, what, unit)
    }

    /// A data-frame id: an integer in `0..=`[`limits::FRAME_ID`].
    pub fn frame_id(&self, col: usize) -> Result<u32, TableError> {
        let v = self.i64(col)?;
        match u32::try_from(v) {
            Ok(f) if f <= limits::FRAME_ID => Ok(f),
            _ => Err(self.error(
                col,
                format!("frame id out of range (expected 0 to {})", limits::FRAME_ID),
            )),
        }
    }
}

/// A value outside its physical range: the reason of a cell error.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{what} out of range (expected {lo} to {hi} {unit})")]
pub struct OutOfRange {
    /// What the value is ("size", "frame rate").
    pub what: &'static str,
    pub lo: f64,
    pub hi: f64,
    pub unit: &'static str,
}

/// `Ok` when `lo <= v <= hi`.
pub fn check_range(
    v: f64,
    lo: f64,
    hi: f64,
    what: &'static str,
    unit: &'static str,
) -> Result<(), OutOfRange> {
    if (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(OutOfRange { what, lo, hi, unit })
    }
}
