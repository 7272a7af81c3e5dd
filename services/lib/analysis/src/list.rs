//! Number lists on the command line: `a,b,c` and `start:stop:step` (stop included), mixed.

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ListError {
    #[error("empty list")]
    Empty,
    #[error("`{item}` is not a number")]
    NotANumber { item: String },
    #[error("`{item}`: a range is start:stop:step with a positive step and start ≤ stop")]
    BadRange { item: String },
    #[error("`{item}`: the range has more than {max} values")]
    TooLong { item: String, max: usize },
}

const MAX_VALUES: usize = 1_000_000;

fn number(item: &str, text: &str) -> Result<f64, ListError> {
    text.trim()
        .parse::<f64>()
        .ok()
        .filter(|v| v.is_finite())
        .ok_or_else(|| ListError::NotANumber {
            item: item.to_string(),
        })
}

/// Digits after the decimal point, or `None` for exponent notation.
fn decimals(text: &str) -> Option<usize> {
    let text = text.trim();
    if text.contains(['e', 'E']) {
        return None;
    }
    Some(text.split_once('.').map_or(0, |(_, frac)| frac.len()))
}

/// Parses `0.1,0.5,1` or `-15:15:1` (31 values) or a comma-separated mix of both.
pub fn parse_list(text: &str) -> Result<Vec<f64>, ListError> {
    let mut values = Vec::new();
    for item in text.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let parts: Vec<&str> = item.split(':').collect();
        match parts.as_slice() {
            [single] => values.push(number(item, single)?),
            [start_text, stop_text, step_text] => {
                let (start, stop, step) = (
                    number(item, start_text)?,
                    number(item, stop_text)?,
                    number(item, step_text)?,
                );
                if !(step > 0.0) || start > stop {
                    return Err(ListError::BadRange {
                        item: item.to_string(),
                    });
                }
                let span = (stop - start) / step;
                if span > MAX_VALUES as f64 {
                    return Err(ListError::TooLong {
                        item: item.to_string(),
                        max: MAX_VALUES,
                    });
                }
                // Stop included, tolerant of binary fractions such as 0.1 steps.
                let n = (span + 1e-9 * span.max(1.0)).floor() as usize;
                // Values print as typed: round to the decimals the user wrote.
                let scale = decimals(start_text)
                    .zip(decimals(step_text))
                    .map(|(a, b)| 10f64.powi(a.max(b).min(15) as i32));
                values.extend((0..=n).map(|i| {
                    let v = start + i as f64 * step;
                    scale.map_or(v, |s| (v * s).round() / s)
                }));
            }
            _ => {
                return Err(ListError::BadRange {
                    item: item.to_string(),
                });
            }
        }
    }
    if values.is_empty() {
        return Err(ListError::Empty);
    }
    Ok(values)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_include_stop() {
        let v = parse_list("-15:15:1").unwrap();
        assert_eq!(v.len(), 31);
        assert_eq!((v[0], v[30]), (-15.0, 15.0));
        let v = parse_list("0.1:1:0.1").unwrap();
        assert_eq!(v.len(), 10);
        assert_eq!(v[2], 0.3);
        assert_eq!(v[9], 1.0);
        let v = parse_list("0:3e-6:1e-6").unwrap();
        assert_eq!(v.len(), 4);
        assert!((v[3] - 3e-6).abs() < 1e-18);
    }

    #[test]
    fn lists_and_mixes() {
        assert_eq!(parse_list("0.1, 0.5,1").unwrap(), vec![0.1, 0.5, 1.0]);
        assert_eq!(parse_list("0,5:7:1").unwrap(), vec![0.0, 5.0, 6.0, 7.0]);
    }

    #[test]
    fn errors_name_the_item() {
        assert!(parse_list("").unwrap_err().to_string().contains("empty"));
        assert!(parse_list("1,x").unwrap_err().to_string().contains("`x`"));
        assert!(parse_list("1:0:1").unwrap_err().to_string().contains("`1:0:1`"));
        assert!(parse_list("0:1:0").is_err());
        assert!(parse_list("0:1").is_err());
        assert!(parse_list("nan").is_err());
        assert!(parse_list("0:1e12:1e-6").is_err());
    }
}
