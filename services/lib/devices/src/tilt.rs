//! What every inclinometer driver gives: readings on the paper's (η, θ), behind one trait so
//! that a caller can hold a `Box<dyn TiltDriver>`. Timing is not the driver's business: a
//! reading carries its host receive time, the caller maps it.

use crate::mapping::AxisMapping;
use crate::transport::TransportError;
/// One inclinometer reading on the paper's axes (after the axis mapping).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TiltReading {
    /// Host CLOCK_MONOTONIC when the frame was complete in memory.
    pub receive_ns: u64,
    pub eta_rad: f64,
    pub theta_rad: f64,
    /// NaN when the sensor reports none.
    pub temperature_c: f64,
    pub out_of_range: bool,
}

impl TiltReading {
    /// The device axes (radians) through `mapping`; no temperature, in range.
    pub fn mapped(mapping: &AxisMapping, x_rad: f64, y_rad: f64, receive_ns: u64) -> Self {
        let (eta_rad, theta_rad) = mapping.apply(x_rad, y_rad);
        Self {
            receive_ns,
            eta_rad,
            theta_rad,
            temperature_c: f64::NAN,
            out_of_range: false,
        }
    }
}

/// An inclinometer on an open link.
pub trait TiltDriver: Send {
    /// Set-up after the link opened (HCA: the output mode); default does nothing.
    fn start(&mut self) -> Result<(), TransportError> {
        Ok(())
    }
    /// Waits for the next reading (bounded by the driver's timeout; a poll not due yet is
    /// waited for at most [`crate::MAX_STEP_WAIT`]). Ok(None): nothing this time (not due, a bad
    /// frame or a timeout, counted in errors()); Err: the link failed (or never goes quiet),
    /// reopen it.
    fn next_reading(&mut self) -> Result<Option<TiltReading>, TransportError>;
    /// Device errors counted since the driver was made.
    fn errors(&self) -> u64;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapping::AxisSource;

    #[test]
    fn mapped_reading() {
        let m = AxisMapping {
            eta: AxisSource::MinusY,
            theta: AxisSource::PlusX,
            ..AxisMapping::default()
        };
        let r = TiltReading::mapped(&m, 0.01, 0.02, 7);
        assert_eq!((r.eta_rad, r.theta_rad, r.receive_ns), (-0.02, 0.01, 7));
        assert!(r.temperature_c.is_nan() && !r.out_of_range);
    }
}
