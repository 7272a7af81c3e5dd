//! The calibration data files: ROTARY.csv (level I), RIGID.csv and VERIFY.csv (level II and
//! section 5.4). Exact header, one table position or pose a row, errors naming the 1-based line.

use std::io::{Read, Write};
use std::path::Path;
use tspose_model::{PixelPoint, RawObservation, StationMeasurement, TiltReading};

pub const ROTARY_COLUMNS: [&str; 4] = ["psi_deg", "phi_deg", "u_px", "v_px"];

pub const RIGID_COLUMNS: [&str; 10] = [
    "hz_rad",
    "zenith_rad",
    "slope_distance_m",
    "ref_hz_rad",
    "ref_zenith_rad",
    "ref_slope_distance_m",
    "eta_rad",
    "theta_rad",
    "u_px",
    "v_px",
];

/// One rotary-table position (eq 12: ψ about X_R, φ about Y_R) and the spot it gave.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RotaryRow {
    pub psi_deg: f64,
    pub phi_deg: f64,
    pub spot: PixelPoint,
}

/// One pose of the rigid bar: the sensor's observation and the station's measurement of the
/// reference prism.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidRow {
    pub observation: RawObservation,
    pub reference: StationMeasurement,
}

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{origin}: {source}")]
    Io { origin: String, source: std::io::Error },
    #[error("{origin}: line {line}: {problem}")]
    Line {
        origin: String,
        line: u64,
        problem: String,
    },
    #[error("{origin}: {problem}")]
    File { origin: String, problem: String },
}

/// The data rows of a CSV text whose header must be exactly `columns`, as numbers, each with
/// its 1-based line number.
fn read_numeric(input: impl Read, origin: &str, columns: &[&str]) -> Result<Vec<(u64, Vec<f64>)>, DataError> {
    let line_error = |line: u64, problem: String| DataError::Line {
        origin: origin.to_string(),
        line,
        problem,
    };
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(false)
        .flexible(true)
        .trim(csv::Trim::All)
        .from_reader(input);
    let mut header_seen = false;
    let mut rows = Vec::new();
    for record in reader.records() {
        let record = record.map_err(|e| {
            let line = e.position().map_or(0, |p| p.line());
            line_error(line, format!("unreadable CSV: {e}"))
        })?;
        let line = record.position().map_or(0, |p| p.line());
        if record.iter().all(str::is_empty) {
            continue;
        }
        if !header_seen {
            let found: Vec<&str> = record.iter().collect();
            if found != columns {
                return Err(line_error(
                    line,
                    format!(
                        "expected the header `{}`, found `{}`",
                        columns.join(","),
                        found.join(",")
                    ),
                ));
            }
            header_seen = true;
            continue;
        }
        if record.len() != columns.len() {
            return Err(line_error(
                line,
                format!("expected {} columns, found {}", columns.len(), record.len()),
            ));
        }
        let mut values = Vec::with_capacity(columns.len());
        for (text, column) in record.iter().zip(columns) {
            let value: f64 = text
                .parse()
                .map_err(|_| line_error(line, format!("{column}: `{text}` is not a number")))?;
            if !value.is_finite() {
                return Err(line_error(
                    line,
                    format!("{column}: `{text}` is not a finite number"),
                ));
            }
            values.push(value);
        }
        rows.push((line, values));
    }
    if !header_seen {
        return Err(DataError::File {
            origin: origin.to_string(),
            problem: format!("empty file: expected the header `{}`", columns.join(",")),
        });
    }
    Ok(rows)
}

fn open(path: &Path) -> Result<std::fs::File, DataError> {
    std::fs::File::open(path).map_err(|source| DataError::Io {
        origin: path.display().to_string(),
        source,
    })
}

/// ROTARY.csv from any reader; `origin` names it in errors.
pub fn read_rotary(input: impl Read, origin: &str) -> Result<Vec<RotaryRow>, DataError> {
    Ok(read_numeric(input, origin, &ROTARY_COLUMNS)?
        .into_iter()
        .map(|(_, v)| RotaryRow {
            psi_deg: v[0],
            phi_deg: v[1],
            spot: PixelPoint {
                u_px: v[2],
                v_px: v[3],
            },
        })
        .collect())
}

pub fn read_rotary_file(path: &Path) -> Result<Vec<RotaryRow>, DataError> {
    read_rotary(open(path)?, &path.display().to_string())
}

/// RIGID.csv or VERIFY.csv from any reader. Distances must be positive.
pub fn read_rigid(input: impl Read, origin: &str) -> Result<Vec<RigidRow>, DataError> {
    read_numeric(input, origin, &RIGID_COLUMNS)?
        .into_iter()
        .map(|(line, v)| {
            for (k, column) in [(2, RIGID_COLUMNS[2]), (5, RIGID_COLUMNS[5])] {
                if !(v[k] > 0.0) {
                    return Err(DataError::Line {
                        origin: origin.to_string(),
                        line,
                        problem: format!("{column}: {} is not a positive distance", v[k]),
                    });
                }
            }
            Ok(RigidRow {
                observation: RawObservation {
                    station: StationMeasurement {
                        hz_rad: v[0],
                        zenith_rad: v[1],
                        slope_distance_m: v[2],
                    },
                    tilt: TiltReading {
                        eta_rad: v[6],
                        theta_rad: v[7],
                    },
                    spot: PixelPoint {
                        u_px: v[8],
                        v_px: v[9],
                    },
                },
                reference: StationMeasurement {
                    hz_rad: v[3],
                    zenith_rad: v[4],
                    slope_distance_m: v[5],
                },
            })
        })
        .collect()
}

pub fn read_rigid_file(path: &Path) -> Result<Vec<RigidRow>, DataError> {
    read_rigid(open(path)?, &path.display().to_string())
}

/// Writes ROTARY.csv (shortest round-trip number format).
pub fn write_rotary(rows: &[RotaryRow], mut out: impl Write) -> std::io::Result<()> {
    writeln!(out, "{}", ROTARY_COLUMNS.join(","))?;
    for r in rows {
        writeln!(out, "{},{},{},{}", r.psi_deg, r.phi_deg, r.spot.u_px, r.spot.v_px)?;
    }
    Ok(())
}

/// Writes RIGID.csv / VERIFY.csv (shortest round-trip number format).
pub fn write_rigid(rows: &[RigidRow], mut out: impl Write) -> std::io::Result<()> {
    writeln!(out, "{}", RIGID_COLUMNS.join(","))?;
    for r in rows {
        let (s, t, p, f) = (
            &r.observation.station,
            &r.observation.tilt,
            &r.observation.spot,
            &r.reference,
        );
        writeln!(
            out,
            "{},{},{},{},{},{},{},{},{},{}",
            s.hz_rad,
            s.zenith_rad,
            s.slope_distance_m,
            f.hz_rad,
            f.zenith_rad,
            f.slope_distance_m,
            t.eta_rad,
            t.theta_rad,
            p.u_px,
            p.v_px
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const ROTARY: &str = "psi_deg,phi_deg,u_px,v_px\n-7,-6,60.5,15.25\n0,0,628.1,510.7\n";

    fn rotary_err(text: &str) -> String {
        read_rotary(text.as_bytes(), "ROTARY.csv")
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn reads_rotary() {
        let rows = read_rotary(ROTARY.as_bytes(), "t").unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0].psi_deg, -7.0);
        assert_eq!(rows[1].spot.v_px, 510.7);
        let mut out = Vec::new();
        write_rotary(&rows, &mut out).unwrap();
        assert_eq!(read_rotary(out.as_slice(), "again").unwrap(), rows);
    }

    #[test]
    fn header_is_checked() {
        let e = rotary_err("psi,phi,u_px,v_px\n0,0,1,1\n");
        assert!(
            e.contains("line 1") && e.contains("psi_deg,phi_deg,u_px,v_px"),
            "{e}"
        );
        let e = rotary_err("");
        assert!(e.contains("empty file"), "{e}");
    }

    #[test]
    fn malformed_rows_name_the_line() {
        let e = rotary_err(&format!("{ROTARY}1,2,3\n"));
        assert!(e.contains("line 4") && e.contains("expected 4 columns"), "{e}");
        let e = rotary_err(&ROTARY.replace("628.1", "x628"));
        assert!(
            e.contains("line 3") && e.contains("u_px") && e.contains("x628"),
            "{e}"
        );
        let e = rotary_err(&ROTARY.replace("15.25", "NaN"));
        assert!(e.contains("line 2") && e.contains("finite"), "{e}");
        let e = rotary_err(&ROTARY.replace("-6", "inf"));
        assert!(e.contains("line 2") && e.contains("phi_deg"), "{e}");
    }

    #[test]
    fn reads_rigid_and_checks_distances() {
        let header = RIGID_COLUMNS.join(",");
        let text = format!("{header}\n0.1,1.5,20.0,0.18,1.5,20.1,0.01,-0.02,640,512\n");
        let rows = read_rigid(text.as_bytes(), "RIGID.csv").unwrap();
        assert_eq!(rows[0].reference.slope_distance_m, 20.1);
        assert_eq!(rows[0].observation.tilt.theta_rad, -0.02);
        let mut out = Vec::new();
        write_rigid(&rows, &mut out).unwrap();
        assert_eq!(read_rigid(out.as_slice(), "again").unwrap(), rows);
        let e = read_rigid(text.replace(",20.1,", ",-1,").as_bytes(), "RIGID.csv")
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 2") && e.contains("ref_slope_distance_m"), "{e}");
    }
}
