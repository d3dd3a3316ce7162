//! Ego-frame point lists as CSV: one `x,y` row per point, metres (x right, y forward).
//!
//! Used for the history and route inputs of the CLI. Format:
//! * an optional header line `x,y` (case-insensitive, spaces allowed) before the first row;
//! * one row per point: two finite numbers separated by a comma, optional spaces around them;
//! * blank lines (and a UTF-8 BOM, and CRLF line ends) are accepted anywhere;
//! * no rows at all is an empty list (a history before the first keyframe): the caller says how
//!   many points it needs.

use std::fmt::Write as _;
use std::path::Path;

use crate::error::{Error, Result};

/// Reads an `x,y` CSV. Errors name the file, the 1-based line and what was expected.
pub fn read_xy_csv(path: &Path) -> Result<Vec<[f64; 2]>> {
    let bytes = crate::input_file::read_bytes(path)?;
    let text = std::str::from_utf8(&bytes)
        .map_err(|e| Error::input(path, format!("expected UTF-8 text with `x,y` rows, found invalid UTF-8 at byte {}", e.valid_up_to())))?;
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut out = Vec::new();
    let mut seen_content = false;
    for (i, raw) in text.lines().enumerate() {
        let line_no = i + 1;
        let line = raw.trim();
        if line.is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if !seen_content {
            seen_content = true;
            if fields.len() == 2 && fields[0].eq_ignore_ascii_case("x") && fields[1].eq_ignore_ascii_case("y") {
                continue;
            }
        }
        let bad =
            |what: &str| Error::input(path, format!("line {line_no}: expected `x,y` (two finite numbers in metres), {what}: `{line}`"));
        if fields.len() != 2 {
            return Err(bad(&format!("found {} field(s)", fields.len())));
        }
        let mut xy = [0.0f64; 2];
        for (k, f) in fields.iter().enumerate() {
            let v: f64 = f.parse().map_err(|_| bad(&format!("field {} `{f}` is not a number", k + 1)))?;
            if !v.is_finite() {
                return Err(bad(&format!("field {} is not finite", k + 1)));
            }
            xy[k] = v;
        }
        out.push(xy);
    }
    Ok(out)
}

/// Writes an `x,y` CSV with a header; values use Rust's shortest round-trip formatting, so
/// [`read_xy_csv`] gives back exactly the same numbers.
pub fn write_xy_csv(path: &Path, points: &[[f64; 2]]) -> Result<()> {
    let mut s = String::from("x,y\n");
    for p in points {
        if !(p[0].is_finite() && p[1].is_finite()) {
            return Err(Error::input(path, format!("refusing to write a non-finite point {p:?}")));
        }
        writeln!(s, "{:?},{:?}", p[0], p[1]).expect("writing to a String");
    }
    std::fs::write(path, s).map_err(|e| Error::io(path, e))
}
