//! Leica GeoCOM, the ASCII protocol of the TPS1200 / TS30 / TM30 family (and later):
//! request `%R1Q,<RPC>,<TrId>[,<CRC>]:<P0>,<P1>…<CR><LF>`, reply
//! `%R1P,<RC_COM>,<TrId>[,<CRC>]:<RC>,<P0>…<CR><LF>` (GeoCOM Reference Manual TPS1200/TS30/TM30
//! v1.50, §2.2; the optional CRC field is CRC-16/ARC, decimal, computed over the message
//! without that field). Synchronous: one request in flight at a time.

pub mod client;
pub mod frame;
pub mod info;
pub mod pacing;
pub mod rc;
pub mod session;

pub use client::{CallError, Client, ClientConfig, ClientStats, Received};
pub use frame::{
    LineEvent, LineFramer, ParsedLine, Reply, ReplyError, crc16_arc, encode_request, parse_line,
};
pub use info::{InfoError, InstrumentInfo, instrument_info};
pub use rc::{RcClass, ReturnCode};
pub use session::{
    DEFAULT_MAX_DISTANCE_M, FullMeasurement, ImpossibleValue, MAX_STEP_WAIT, Observation, ObservationKind,
    RelockPolicy, SessionError, SessionState, TrackingConfig, TrackingSession,
};

/// RPC numbers used here.
pub mod rpc {
    pub const COM_NULL_PROC: u16 = 0;
    pub const TMC_DO_MEASURE: u16 = 2008;
    pub const TMC_SET_EDM_MODE: u16 = 2020;
    pub const TMC_GET_COORDINATE: u16 = 2082;
    pub const TMC_GET_SIMPLE_MEA: u16 = 2108;
    pub const TMC_GET_FULL_MEAS: u16 = 2167;
    pub const MOT_READ_LOCK_STATUS: u16 = 6021;
    pub const AUT_LOCK_IN: u16 = 9013;
    pub const AUT_FINE_ADJUST: u16 = 9037;
    pub const AUS_SET_USER_ATR_STATE: u16 = 18005;
    pub const AUS_SET_USER_LOCK_STATE: u16 = 18007;
    pub const CSV_GET_INSTRUMENT_NO: u16 = 5003;
    pub const CSV_GET_INSTRUMENT_NAME: u16 = 5004;
    pub const CSV_GET_SW_VERSION: u16 = 5034;
}

/// `TMC_MEASURE_PRG` values.
pub mod measure_prg {
    pub const STOP: u8 = 0;
    pub const DEF_DIST: u8 = 1;
    pub const CLEAR: u8 = 3;
    pub const SIGNAL: u8 = 4;
    pub const DO_MEASURE: u8 = 6;
    pub const RTRK_DIST: u8 = 8;
}

/// `EDM_MODE` values (TPS1100 and later).
pub mod edm_mode {
    pub const SINGLE_STANDARD: u8 = 2;
    pub const CONT_STANDARD: u8 = 6;
    /// IR tracking.
    pub const CONT_DYNAMIC: u8 = 7;
    pub const CONT_FAST: u8 = 9;
}

/// `MOT_LOCK_STATUS` values of MOT_ReadLockStatus.
pub mod lock_status {
    pub const LOCKED_OUT: i64 = 0;
    pub const LOCKED_IN: i64 = 1;
    pub const PREDICTION: i64 = 2;
}
