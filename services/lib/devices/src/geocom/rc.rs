//! GeoCOM return codes that matter for tracking, and what each means for the data
//! (GeoCOM Reference Manual TPS1200/TS30/TM30, appendix "Return codes").

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ReturnCode {
    Ok,
    /// 6 GRC_TIME_OUT.
    TimeOut,
    /// 13 GRC_SYSBUSY.
    SysBusy,
    /// 1283 TMC_NO_FULL_CORRECTION: measured without full correction; data usable.
    NoFullCorrection,
    /// 1284 TMC_ACCURACY_GUARANTEE: accuracy not guaranteed; data usable.
    AccuracyGuarantee,
    /// 1285 TMC_ANGLE_OK: only the angles are valid.
    AngleOk,
    /// 1288 TMC_ANGLE_NOT_FULL_CORR: angles only, not fully corrected.
    AngleNotFullCorr,
    /// 1289 TMC_ANGLE_NO_ACC_GUARANTY: angles only, accuracy not guaranteed.
    AngleNoAccGuaranty,
    /// 1290 TMC_ANGLE_ERROR: no angle measurement.
    AngleError,
    /// 1291 TMC_DIST_PPM: wrong PPM/MM setting of the EDM.
    DistPpm,
    /// 1292 TMC_DIST_ERROR: no distance (no target in the beam).
    DistError,
    /// 1293 TMC_BUSY.
    TmcBusy,
    /// 1294 TMC_SIGNAL_ERROR: no EDM signal.
    SignalError,
    /// 1799 MOT_NOT_LOCK: the motorisation is not in tracking mode.
    MotNotLock,
    /// 3077 COM_TIMEDOUT.
    ComTimedOut,
    /// 8704 AUT_TIMEOUT: position not reached.
    AutTimeout,
    /// 8710 AUT_NO_TARGET.
    AutNoTarget,
    /// 8711 AUT_MULTIPLE_TARGETS.
    AutMultipleTargets,
    /// 8714 AUT_NOT_ENABLED: ATR (or LOCK) is off.
    AutNotEnabled,
    Other(u32),
}

/// What a return code means for a measurement.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RcClass {
    Ok,
    /// A warning: the values are usable.
    Warning,
    /// Angles valid, no distance.
    AnglesOnly,
    NoTarget,
    NotLocked,
    Busy,
    Timeout,
    Error,
}

impl ReturnCode {
    pub fn from_code(code: u32) -> Self {
        match code {
            0 => Self::Ok,
            6 => Self::TimeOut,
            13 => Self::SysBusy,
            1283 => Self::NoFullCorrection,
            1284 => Self::AccuracyGuarantee,
            1285 => Self::AngleOk,
            1288 => Self::AngleNotFullCorr,
            1289 => Self::AngleNoAccGuaranty,
            1290 => Self::AngleError,
            1291 => Self::DistPpm,
            1292 => Self::DistError,
            1293 => Self::TmcBusy,
            1294 => Self::SignalError,
            1799 => Self::MotNotLock,
            3077 => Self::ComTimedOut,
            8704 => Self::AutTimeout,
            8710 => Self::AutNoTarget,
            8711 => Self::AutMultipleTargets,
            8714 => Self::AutNotEnabled,
            c => Self::Other(c),
        }
    }

    pub fn code(self) -> u32 {
        match self {
            Self::Ok => 0,
            Self::TimeOut => 6,
            Self::SysBusy => 13,
            Self::NoFullCorrection => 1283,
            Self::AccuracyGuarantee => 1284,
            Self::AngleOk => 1285,
            Self::AngleNotFullCorr => 1288,
            Self::AngleNoAccGuaranty => 1289,
            Self::AngleError => 1290,
            Self::DistPpm => 1291,
            Self::DistError => 1292,
            Self::TmcBusy => 1293,
            Self::SignalError => 1294,
            Self::MotNotLock => 1799,
            Self::ComTimedOut => 3077,
            Self::AutTimeout => 8704,
            Self::AutNoTarget => 8710,
            Self::AutMultipleTargets => 8711,
            Self::AutNotEnabled => 8714,
            Self::Other(c) => c,
        }
    }

    pub fn class(self) -> RcClass {
        match self {
            Self::Ok => RcClass::Ok,
            Self::NoFullCorrection | Self::AccuracyGuarantee => RcClass::Warning,
            Self::AngleOk | Self::AngleNotFullCorr | Self::AngleNoAccGuaranty => RcClass::AnglesOnly,
            Self::DistError | Self::SignalError | Self::AutNoTarget | Self::AutMultipleTargets => {
                RcClass::NoTarget
            }
            Self::MotNotLock => RcClass::NotLocked,
            Self::TmcBusy | Self::SysBusy => RcClass::Busy,
            Self::TimeOut | Self::ComTimedOut | Self::AutTimeout => RcClass::Timeout,
            Self::AngleError | Self::DistPpm | Self::AutNotEnabled | Self::Other(_) => RcClass::Error,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_round_trip_and_classify() {
        for c in [
            0, 6, 13, 1283, 1284, 1285, 1288, 1289, 1290, 1291, 1292, 1293, 1294, 1799, 3077, 8704, 8710,
            8711, 8714, 4242,
        ] {
            assert_eq!(ReturnCode::from_code(c).code(), c);
        }
        assert_eq!(ReturnCode::from_code(1284).class(), RcClass::Warning);
        assert_eq!(ReturnCode::from_code(1288).class(), RcClass::AnglesOnly);
        assert_eq!(ReturnCode::from_code(8710).class(), RcClass::NoTarget);
        assert_eq!(ReturnCode::from_code(1799).class(), RcClass::NotLocked);
        assert_eq!(ReturnCode::from_code(1293).class(), RcClass::Busy);
        assert_eq!(ReturnCode::from_code(3077).class(), RcClass::Timeout);
        assert_eq!(ReturnCode::from_code(1290).class(), RcClass::Error);
    }
}
