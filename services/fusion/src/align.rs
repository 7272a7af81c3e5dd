//! Alignment policies: which tilt and station samples go with a spot (the camera frame's
//! instant). `latest` takes the newest samples as they are (the naive baseline).

use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use tspose_ipc_types::{SpotCentroid, StationObservation, TiltSample, policy};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Policy {
    #[default]
    Latest,
}

impl Policy {
    pub fn code(self) -> u32 {
        match self {
            Self::Latest => policy::LATEST,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Self::Latest => "latest",
        }
    }
    pub fn aligner(self) -> Box<dyn Aligner> {
        match self {
            Self::Latest => Box::new(LatestAligner::default()),
        }
    }
}

/// The inputs of one pose: the spot, and tilt/station values at the spot's time (raw
/// samples, or values the policy derived from several samples).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlignedInputs {
    pub spot: SpotCentroid,
    pub tilt: Option<TiltSample>,
    pub station: Option<StationObservation>,
    /// Pose flags the policy adds (extrapolated, timeout fallback, beyond horizon …).
    pub flags: u32,
}

pub trait Aligner {
    fn policy(&self) -> Policy;
    fn push_spot(&mut self, spot: SpotCentroid);
    fn push_tilt(&mut self, tilt: TiltSample);
    fn push_station(&mut self, station: StationObservation);
    /// The next spot whose inputs are ready at `now_ns`, in time order.
    fn pop_ready(&mut self, now_ns: u64) -> Option<AlignedInputs>;
    /// When the policy wants to be asked again without new input (timeouts).
    fn next_deadline_ns(&self) -> Option<u64> {
        None
    }
}

/// The naive baseline: each spot with the newest tilt and station sample received.
#[derive(Debug, Default)]
pub struct LatestAligner {
    pending: VecDeque<SpotCentroid>,
    tilt: Option<TiltSample>,
    station: Option<StationObservation>,
}

impl Aligner for LatestAligner {
    fn policy(&self) -> Policy {
        Policy::Latest
    }
    fn push_spot(&mut self, spot: SpotCentroid) {
        self.pending.push_back(spot);
    }
    fn push_tilt(&mut self, tilt: TiltSample) {
        if self.tilt.is_none_or(|t| tilt.time_ns >= t.time_ns) {
            self.tilt = Some(tilt);
        }
    }
    fn push_station(&mut self, station: StationObservation) {
        if self.station.is_none_or(|s| station.time_ns >= s.time_ns) {
            self.station = Some(station);
        }
    }
    fn pop_ready(&mut self, _now_ns: u64) -> Option<AlignedInputs> {
        let spot = self.pending.pop_front()?;
        Some(AlignedInputs {
            spot,
            tilt: self.tilt,
            station: self.station,
            flags: 0,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latest_takes_the_newest_samples() {
        let mut a = LatestAligner::default();
        a.push_tilt(TiltSample {
            time_ns: 10,
            eta_rad: 0.1,
            ..TiltSample::default()
        });
        a.push_tilt(TiltSample {
            time_ns: 5,
            eta_rad: 0.2,
            ..TiltSample::default()
        });
        a.push_spot(SpotCentroid {
            time_ns: 12,
            ..SpotCentroid::default()
        });
        let r = a.pop_ready(0).unwrap();
        assert_eq!(
            r.tilt.unwrap().eta_rad,
            0.1,
            "an older late sample does not replace a newer one"
        );
        assert!(r.station.is_none());
        assert!(a.pop_ready(0).is_none());
    }
}
