//! Strict CSV input shared by the commands: exact header, one error naming the line.

use anyhow::{Context, Result, bail};
use std::io::{BufRead, Read};
use std::path::Path;

/// Data rows of a CSV file whose header must be exactly `columns`; each row is returned with
/// its 1-based line number and its fields, already checked for the column count.
pub fn read_rows(path: &Path, columns: &[&str]) -> Result<Vec<(u64, Vec<String>)>> {
    let file = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    read_rows_from(file, columns).with_context(|| format!("in {}", path.display()))
}

pub fn read_rows_from(input: impl Read, columns: &[&str]) -> Result<Vec<(u64, Vec<String>)>> {
    let mut rows = Vec::new();
    let mut header_seen = false;
    for (i, line) in std::io::BufReader::new(input).split(b'\n').enumerate() {
        let line_no = i as u64 + 1;
        let bytes = line.with_context(|| format!("line {line_no}: read failed"))?;
        let text =
            std::str::from_utf8(&bytes).map_err(|_| anyhow::anyhow!("line {line_no}: not UTF-8 text"))?;
        let text = text.strip_suffix('\r').unwrap_or(text);
        let text = if line_no == 1 {
            text.trim_start_matches('\u{feff}')
        } else {
            text
        };
        if text.trim().is_empty() {
            continue;
        }
        let fields: Vec<&str> = text.split(',').map(str::trim).collect();
        if !header_seen {
            if fields != columns {
                bail!(
                    "line {line_no}: expected the header `{}`, found `{}`",
                    columns.join(","),
                    fields.join(",")
                );
            }
            header_seen = true;
            continue;
        }
        if fields.len() != columns.len() {
            bail!(
                "line {line_no}: expected {} columns, found {}",
                columns.len(),
                fields.len()
            );
        }
        rows.push((line_no, fields.into_iter().map(str::to_string).collect()));
    }
    if !header_seen {
        bail!("empty file: expected the header `{}`", columns.join(","));
    }
    Ok(rows)
}

/// A float field; `inf` and `NaN` parse (the model reports them), anything else is an error.
pub fn float(line: u64, column: &str, text: &str) -> Result<f64> {
    match text.parse::<f64>() {
        Ok(v) => Ok(v),
        Err(_) => bail!("line {line}, column {column}: `{text}` is not a number"),
    }
}

pub fn integer(line: u64, column: &str, text: &str) -> Result<i64> {
    match text.parse::<i64>() {
        Ok(v) => Ok(v),
        Err(_) => bail!("line {line}, column {column}: `{text}` is not an integer"),
    }
}

/// A float for CSV output: shortest text that parses back to the same f64, in exponent
/// notation when very small or very large.
pub fn fmt_f64(v: f64) -> String {
    let a = v.abs();
    if v.is_finite() && a != 0.0 && !(1e-5..1e16).contains(&a) {
        format!("{v:e}")
    } else {
        format!("{v}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const COLS: [&str; 3] = ["a", "b", "c"];

    fn rows(text: &str) -> Result<Vec<(u64, Vec<String>)>> {
        read_rows_from(text.as_bytes(), &COLS)
    }

    #[test]
    fn reads_rows_with_lines() {
        let r = rows("a,b,c\n1,2,3\n\n4, 5 ,6\n").unwrap();
        assert_eq!(r.len(), 2);
        assert_eq!(r[1].0, 4);
        assert_eq!(r[1].1[1], "5");
    }

    #[test]
    fn floats_round_trip() {
        for v in [
            0.1,
            5.534161833185e-20,
            1e300,
            -0.0,
            15.0,
            0.00133,
            f64::NAN,
            f64::INFINITY,
        ] {
            let t = fmt_f64(v);
            let back: f64 = t.parse().unwrap();
            assert!(
                back.to_bits() == v.to_bits() || (v.is_nan() && back.is_nan()),
                "{v} -> {t}"
            );
        }
        assert_eq!(fmt_f64(5.5e-20), "5.5e-20");
        assert_eq!(fmt_f64(f64::NAN), "NaN");
    }

    #[test]
    fn errors_name_the_line() {
        let e = format!("{:#}", rows("a,b,c\n1,2,3\n1,2\n").unwrap_err());
        assert!(
            e.contains("line 3") && e.contains("expected 3 columns, found 2"),
            "{e}"
        );
        let e = format!("{:#}", rows("a,b\n").unwrap_err());
        assert!(e.contains("line 1") && e.contains("header"), "{e}");
        let e = format!("{:#}", rows("a,b,c\r\n1,2,3\r\n1,2,3,4\r\n").unwrap_err());
        assert!(e.contains("line 3") && e.contains("found 4"), "{e}");
        let e = format!("{:#}", rows("").unwrap_err());
        assert!(e.contains("empty"), "{e}");
        let e = format!("{:#}", float(7, "u_px", "12,5x").unwrap_err());
        assert!(e.contains("line 7, column u_px"), "{e}");
    }
}
