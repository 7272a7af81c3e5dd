//! The shared-memory message types and service names of tspose: the public contract between
//! processes and languages. Every type is `#[repr(C)]` with explicit padding, a stable
//! `#[type_name]`, and compile-time size/alignment checks; `README.md` beside this crate
//! documents the byte layouts for C and Python subscribers.
//!
//! Times are host CLOCK_MONOTONIC nanoseconds unless a field says `device_`.
//! Services are named `tspose/<instance>/<topic>`; each topic has a publish-subscribe service
//! and an event service of the same name (the publisher notifies after each send).

use iceoryx2::prelude::ZeroCopySend;

pub mod client;

/// Topics of one pipeline instance.
pub mod topic {
    pub const FRAMES: &str = "frames";
    pub const SPOT: &str = "spot";
    pub const TILT: &str = "tilt";
    pub const STATION: &str = "station";
    pub const POSE: &str = "pose";
    pub const TRUTH: &str = "truth";
    pub const STATS: &str = "stats";
    pub const HEALTH: &str = "health";
    pub const ALL: [&str; 8] = [FRAMES, SPOT, TILT, STATION, POSE, TRUTH, STATS, HEALTH];
}

/// The iceoryx2 service name of a topic of an instance.
pub fn service_name(instance: &str, topic: &str) -> String {
    format!("tspose/{instance}/{topic}")
}

/// Number of stage slots in a [`StageTrail`].
pub const MAX_STAGES: usize = 8;

/// Stage indices in a [`StageTrail`]; a zero stamp means "not passed".
pub mod stage {
    /// Data complete in host memory (camera: frame rendered or received; serial: line parsed).
    pub const ACQUIRED: usize = 0;
    /// The acquisition service sent it.
    pub const SOURCE_PUBLISHED: usize = 1;
    /// The spot service took the frame.
    pub const SPOT_RECEIVED: usize = 2;
    /// The spot service sent the centroid.
    pub const SPOT_PUBLISHED: usize = 3;
    /// The fusion service took the message.
    pub const FUSION_RECEIVED: usize = 4;
    /// The fusion service sent the pose.
    pub const POSE_PUBLISHED: usize = 5;
    /// The frame had reached the host and the host began writing its pixels (a replay's copy,
    /// a camera's that could not write into shared memory, a simulator's drawing); `acquired`
    /// is stamped after. The camera's clock mapping takes this as the frame's receive time.
    /// Not among [`NAMES`]: zero for a zero-copy camera.
    pub const COPY_STARTED: usize = 6;
    pub const NAMES: [&str; 6] = [
        "acquired",
        "source_published",
        "spot_received",
        "spot_published",
        "fusion_received",
        "pose_published",
    ];
}

/// Host monotonic stamps of the stages a message (and its ancestors) went through.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("tspose::StageTrail")]
#[repr(C)]
pub struct StageTrail {
    pub stamps_ns: [u64; MAX_STAGES],
}

impl StageTrail {
    pub fn stamp(&mut self, stage: usize, now_ns: u64) {
        if let Some(s) = self.stamps_ns.get_mut(stage) {
            *s = now_ns;
        }
    }
    /// `to − from` in nanoseconds when both stages were stamped in that order.
    pub fn span_ns(&self, from: usize, to: usize) -> Option<u64> {
        let (a, b) = (*self.stamps_ns.get(from)?, *self.stamps_ns.get(to)?);
        (a != 0 && b >= a).then(|| b - a)
    }
}

/// Messages that carry a trail.
pub trait Stamped {
    fn trail(&self) -> &StageTrail;
    fn trail_mut(&mut self) -> &mut StageTrail;
}

/// Pixel formats of [`FrameHeader::pixel_format`].
pub mod pixel_format {
    pub const MONO8: u32 = 1;
}

/// User header of a `[u8]` frame slice on the `frames` topic.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("tspose::FrameHeader")]
#[repr(C)]
pub struct FrameHeader {
    pub sequence: u64,
    /// Mid-exposure time mapped to the host clock: the instant the frame measures.
    pub exposure_mid_time_ns: u64,
    /// The device's own timestamp (ticks as the camera reports them; 0 if none).
    pub device_time_ns: u64,
    pub width_px: u32,
    pub height_px: u32,
    pub stride_bytes: u32,
    pub pixel_format: u32,
    pub offset_x_px: u32,
    pub offset_y_px: u32,
    pub exposure_us: f32,
    pub gain_db: f32,
    pub trail: StageTrail,
    /// [`frame_flags`] (appended in layout 2: no offset above moved).
    pub flags: u32,
    pub _pad0: u32,
}

/// Defines a flag set once: the `bitflags` type, a module of `u32` constants for the repr(C)
/// `flags` fields (the layout is a plain `u32`), and the flags' names, derived from the
/// constants (snake_case), so that nothing is kept in sync by hand.
macro_rules! flag_set {
    (
        $(#[$type_meta:meta])* $Type:ident,
        $(#[$module_meta:meta])* $module:ident {
            $($(#[$($doc:tt)*])* $name:ident = $bit:expr;)*
        }
        $($extra:item)*
    ) => {
        bitflags::bitflags! {
            $(#[$type_meta])*
            #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
            pub struct $Type: u32 {
                $($(#[$($doc)*])* const $name = 1 << $bit;)*
            }
        }

        $(#[$module_meta])*
        pub mod $module {
            $($(#[$($doc)*])* pub const $name: u32 = super::$Type::$name.bits();)*

            /// Every flag, lowest bit first: (snake_case name, bit value).
            pub fn all() -> Vec<(String, u32)> {
                super::$Type::all()
                    .iter_names()
                    .map(|(n, f)| (n.to_ascii_lowercase(), f.bits()))
                    .collect()
            }

            /// The names of the flags set in `bits`, lowest bit first.
            pub fn names(bits: u32) -> Vec<String> {
                super::$Type::from_bits_truncate(bits)
                    .iter_names()
                    .map(|(n, _)| n.to_ascii_lowercase())
                    .collect()
            }

            $($extra)*
        }
    };
}

flag_set! {
    /// Flags of [`FrameHeader::flags`].
    FrameFlags,
    /// Flags of [`FrameHeader::flags`].
    frame_flags {
        /// The camera's clock mapping was (re-)locking: the frame's time is not yet trusted.
        CLOCK_RELOCKED = 0;
    }
}

flag_set! {
    /// Flags of [`SpotCentroid::flags`].
    SpotFlags,
    /// Flags of [`SpotCentroid::flags`].
    spot_flags {
        /// One spot was found and its centroid is usable.
        VALID = 0;
        NO_SPOT = 1;
        /// More than one spot survived the stray-light rejection; the centroid is not trusted.
        SEVERAL_SPOTS = 2;
        /// Pixels at full scale: the centroid is biased.
        SATURATED = 3;
        /// Some components were rejected as stray light (size/shape).
        STRAY_REJECTED = 4;
        /// The spot touches the image border.
        AT_EDGE = 5;
        /// Found in a region of interest around the predicted spot (else: full frame).
        FROM_ROI = 6;
        /// The frame was malformed (size or format); nothing was searched.
        BAD_FRAME = 7;
        /// The frame's time came from a camera clock mapping that was (re-)locking.
        CLOCK_RELOCKED = 8;
    }
}

/// The spot found in one frame (centre of gravity, pixel coordinates of the full sensor).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("tspose::SpotCentroid")]
#[repr(C)]
pub struct SpotCentroid {
    pub sequence: u64,
    pub frame_sequence: u64,
    /// The frame's mid-exposure time.
    pub time_ns: u64,
    pub u_px: f64,
    pub v_px: f64,
    /// Background-subtracted intensity sum of the spot (DN).
    pub intensity_dn: f64,
    /// Estimated background level (DN).
    pub background_dn: f32,
    /// Peak pixel value (DN).
    pub peak_dn: u16,
    pub _pad0: u16,
    pub area_px: u32,
    /// Connected components above threshold (before rejection).
    pub components: u32,
    pub flags: u32,
    pub _pad1: u32,
    pub trail: StageTrail,
}

flag_set! {
    /// Flags of [`TiltSample::flags`].
    TiltFlags,
    /// Flags of [`TiltSample::flags`].
    tilt_flags {
        VALID = 0;
        /// A reading beyond the sensor's configured range (value kept, not to be used).
        OUT_OF_RANGE = 1;
        /// The device clock was reset or the time mapping re-locked.
        CLOCK_RELOCKED = 2;
    }
}

/// One inclinometer reading mapped onto the paper's (η, θ).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("tspose::TiltSample")]
#[repr(C)]
pub struct TiltSample {
    pub sequence: u64,
    /// Measurement time on the host clock.
    pub time_ns: u64,
    pub device_time_ns: u64,
    pub receive_time_ns: u64,
    pub eta_rad: f64,
    pub theta_rad: f64,
    /// Sensor temperature, NaN when the device reports none.
    pub temperature_c: f64,
    pub flags: u32,
    /// How far this sample moved the clock mapping (ns; see [`StationObservation::time_shift_ns`]).
    pub time_shift_ns: i32,
    pub trail: StageTrail,
}

flag_set! {
    /// Flags of [`StationObservation::flags`].
    StationFlags,
    /// Flags of [`StationObservation::flags`].
    station_flags {
        VALID = 0;
        /// Angles only, no distance (GeoCOM 1285 and kin): not usable for a pose.
        ANGLES_ONLY = 1;
        /// The instrument warned but the data are usable (GeoCOM 1283/1284).
        WARNING = 2;
        /// The instrument lost its lock on the prism.
        LOCK_LOST = 3;
        CLOCK_RELOCKED = 4;
    }
}

/// One polar measurement of the sensor's prism.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("tspose::StationObservation")]
#[repr(C)]
pub struct StationObservation {
    pub sequence: u64,
    /// Measurement time on the host clock.
    pub time_ns: u64,
    pub device_time_ns: u64,
    pub receive_time_ns: u64,
    pub hz_rad: f64,
    pub zenith_rad: f64,
    pub slope_distance_m: f64,
    pub flags: u32,
    /// The instrument's return code (GeoCOM), 0 otherwise.
    pub return_code: u32,
    pub trail: StageTrail,
    /// How far this sample moved the clock mapping (ns): `time_ns` minus where the mapping
    /// before it put this device instant (a new least delay's step, or a slew's share). The
    /// samples from here on are on a time base that far from the earlier ones'. 0 when not
    /// mapped from a device clock, on the sample that starts a (re-)lock and on samples the
    /// mapping does not trust; while `CLOCK_RELOCKED`, the moves of the new mapping settling.
    pub time_shift_ns: i32,
    /// σ of `time_ns` as the clock mapping judges it (ns, saturated); 0: unknown (no device
    /// clock, a mapping not settled, a recording from before this field).
    pub time_sigma_ns: u32,
}

flag_set! {
    /// Flags of [`Pose::flags`].
    PoseFlags,
    /// Flags of [`Pose::flags`].
    pose_flags {
        /// The pose was computed; quality flags below may still exclude it from use.
        VALID = 0;
        /// Inputs were predicted beyond their latest sample (policy marker, not a fault).
        EXTRAPOLATED = 1;
        /// Roll or pitch σ above the configured limit (e.g. acceleration corrupts the tilt).
        TILT_DEGRADED = 2;
        MISSING_SPOT = 3;
        MISSING_TILT = 4;
        MISSING_STATION = 5;
        /// Interpolation timed out waiting for bracketing samples and fell back.
        TIMEOUT_FALLBACK = 6;
        /// Extrapolated further than the configured horizon.
        BEYOND_HORIZON = 7;
        /// The spot was flagged (several spots, saturated, at the edge).
        SPOT_SUSPECT = 8;
        /// The measurement model rejected the inputs (see `model_status`).
        MODEL_ERROR = 9;
        /// An input is older than the configured staleness limit.
        STALE_INPUT = 10;
        /// Position σ above the configured limit.
        POSITION_DEGRADED = 11;
        /// Yaw σ above the configured limit.
        YAW_DEGRADED = 12;
        /// A measurement failed its innovation test and was not fused (estimator).
        MEASUREMENT_GATED = 13;
        /// The estimator (re)started from the measurements alone and has fused the station fewer
        /// than 5 times since: the pose rests on the start's assumptions.
        ESTIMATOR_RESET = 14;
        /// An input's clock mapping was (re-)locking: its times are not yet trusted.
        CLOCK_UNSETTLED = 15;
    }

    /// Flags that make a pose unfit for use and for error statistics.
    pub const QUALITY_MASK: u32 = TILT_DEGRADED
        | MISSING_SPOT
        | MISSING_TILT
        | MISSING_STATION
        | TIMEOUT_FALLBACK
        | BEYOND_HORIZON
        | SPOT_SUSPECT
        | MODEL_ERROR
        | STALE_INPUT
        | POSITION_DEGRADED
        | YAW_DEGRADED
        | MEASUREMENT_GATED
        | ESTIMATOR_RESET
        | CLOCK_UNSETTLED;
}

/// Alignment policies of [`Pose::policy`].
pub mod policy {
    pub const LATEST: u32 = 0;
    pub const INTERPOLATE: u32 = 1;
    pub const EXTRAPOLATE: u32 = 2;
    /// The state estimator, a pose for every frame at once.
    pub const ESTIMATE: u32 = 3;
    /// The state estimator's fixed-lag smoother.
    pub const ESTIMATE_SMOOTHED: u32 = 4;
}

/// Model status codes of [`Pose::model_status`].
pub mod model_status {
    pub const OK: u32 = 0;
    pub const BEAM_OUTSIDE_FOV: u32 = 1;
    pub const TILT_OUT_OF_RANGE: u32 = 2;
    pub const INVALID_DISTANCE: u32 = 3;
    pub const NO_CONVERGENCE: u32 = 4;
    pub const NON_FINITE_INPUT: u32 = 5;
    pub const DEGENERATE_GEOMETRY: u32 = 6;
    /// No model run: an input was missing.
    pub const NOT_RUN: u32 = 7;
    pub const NAMES: [&str; 8] = [
        "ok",
        "beam_outside_fov",
        "tilt_out_of_range",
        "invalid_distance",
        "no_convergence",
        "non_finite_input",
        "degenerate_geometry",
        "not_run",
    ];
    pub fn from_short_name(name: &str) -> u32 {
        NAMES
            .iter()
            .position(|n| *n == name)
            .map_or(NOT_RUN, |i| i as u32)
    }
}

/// Index of each input in [`Pose::input_age_ns`] and [`Pose::input_sequence`].
pub mod input {
    pub const SPOT: usize = 0;
    pub const TILT: usize = 1;
    pub const STATION: usize = 2;
}

/// [`Pose::layout_version`] of this layout (2: the covariance appended).
pub const POSE_LAYOUT_VERSION: u32 = 2;

/// The 6-DOF pose of the sensor (frame S) in the station frame T at one camera frame's time.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("tspose::Pose")]
#[repr(C)]
pub struct Pose {
    pub sequence: u64,
    /// The camera frame's mid-exposure time: the instant the pose describes.
    pub time_ns: u64,
    pub frame_sequence: u64,
    /// Translation t of frame S in T (x north, y east, z up; metres).
    pub position_m: [f64; 3],
    pub roll_rad: f64,
    pub pitch_rad: f64,
    pub yaw_rad: f64,
    /// `R_TS` (eq 5) as a unit quaternion (w, x, y, z) of the proper rotation matrix.
    pub quaternion_wxyz: [f64; 4],
    /// Standard uncertainty of x, y, z (m) and roll, pitch, yaw (rad).
    pub sigma: [f64; 6],
    /// Pose time minus each input's time (spot, tilt, station); negative = input newer.
    pub input_age_ns: [i64; 3],
    /// Sequence numbers of the inputs used (spot, tilt, station; latest bracketing sample).
    pub input_sequence: [u64; 3],
    /// eq 8's unused third row: camera-and-tilt beam elevation minus the station's (rad).
    pub beam_elevation_mismatch_rad: f64,
    pub flags: u32,
    pub policy: u32,
    pub model_status: u32,
    pub _pad: u32,
    pub trail: StageTrail,
    /// Covariance of (x, y, z in m; roll, pitch, yaw in rad), row-major; `sigma` holds the
    /// square roots of its diagonal. Includes the calibration uncertainty when configured.
    pub covariance: [f64; 36],
    /// [`POSE_LAYOUT_VERSION`] (0: a sender of the 288-byte layout 1).
    pub layout_version: u32,
    pub _pad2: u32,
}

impl Default for Pose {
    fn default() -> Self {
        Self {
            sequence: 0,
            time_ns: 0,
            frame_sequence: 0,
            position_m: [0.0; 3],
            roll_rad: 0.0,
            pitch_rad: 0.0,
            yaw_rad: 0.0,
            quaternion_wxyz: [0.0; 4],
            sigma: [0.0; 6],
            input_age_ns: [0; 3],
            input_sequence: [0; 3],
            beam_elevation_mismatch_rad: 0.0,
            flags: 0,
            policy: 0,
            model_status: 0,
            _pad: 0,
            trail: StageTrail::default(),
            covariance: [0.0; 36],
            layout_version: POSE_LAYOUT_VERSION,
            _pad2: 0,
        }
    }
}

/// The simulator's ground truth at one frame time.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("tspose::Truth")]
#[repr(C)]
pub struct Truth {
    pub frame_sequence: u64,
    pub time_ns: u64,
    pub position_m: [f64; 3],
    pub roll_rad: f64,
    pub pitch_rad: f64,
    pub yaw_rad: f64,
    /// The spot centre the renderer drew (px), NaN when off the image.
    pub spot_u_px: f64,
    pub spot_v_px: f64,
}

/// Length of [`ServiceStats::service`].
pub const SERVICE_NAME_LEN: usize = 32;

/// Once a second from every service: counters since start.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("tspose::ServiceStats")]
#[repr(C)]
pub struct ServiceStats {
    pub time_ns: u64,
    pub processed: u64,
    pub published: u64,
    /// Input messages lost before this service saw them (sequence gaps).
    pub lost_inputs: u64,
    /// Device or decoding errors.
    pub errors: u64,
    /// CPU time of the whole process.
    pub process_cpu_ns: u64,
    /// CPU time of simulation work inside the process (rendering), counted apart.
    pub sim_cpu_ns: u64,
    pub pid: u32,
    /// Restarts of an input's sender seen in its sequence numbers (a jump back, or forward by
    /// more than a plausible loss), counted apart from `lost_inputs` (saturated; was `_pad`).
    pub sender_restarts: u32,
    /// Service name, NUL padded UTF-8.
    pub service: [u8; SERVICE_NAME_LEN],
}

impl Default for ServiceStats {
    fn default() -> Self {
        Self {
            time_ns: 0,
            processed: 0,
            published: 0,
            lost_inputs: 0,
            errors: 0,
            process_cpu_ns: 0,
            sim_cpu_ns: 0,
            pid: 0,
            sender_restarts: 0,
            service: [0; SERVICE_NAME_LEN],
        }
    }
}

impl ServiceStats {
    pub fn set_service(&mut self, name: &str) {
        self.service = [0; SERVICE_NAME_LEN];
        let n = name.len().min(SERVICE_NAME_LEN);
        self.service[..n].copy_from_slice(&name.as_bytes()[..n]);
    }
    pub fn service_name(&self) -> &str {
        let end = self
            .service
            .iter()
            .position(|&b| b == 0)
            .unwrap_or(SERVICE_NAME_LEN);
        std::str::from_utf8(&self.service[..end]).unwrap_or("?")
    }
}

/// Length of [`ServiceHealth::last_error`].
pub const LAST_ERROR_LEN: usize = 96;

/// [`ServiceHealth::state`].
pub mod health_state {
    /// Started, not ready yet (opening ports, waiting for its device's first sample).
    pub const STARTING: u32 = 0;
    pub const READY: u32 = 1;
    /// Running, but errors or losses in the last 3 s, an acquisition service that published
    /// nothing for 3 s, or its clock mapping is re-locking.
    pub const DEGRADED: u32 = 2;
    /// Stopped on an error (the last message of that life; `last_error` says why).
    pub const FAILED: u32 = 3;
    pub const NAMES: [&str; 4] = ["starting", "ready", "degraded", "failed"];
}

/// [`ServiceHealth::clock_state`]: how the service's device times are mapped.
pub mod clock_state {
    /// No time mapping in this service (it does not acquire).
    pub const NONE: u32 = 0;
    /// Receive time minus a configured latency (a device without a clock).
    pub const RECEIVE_TIME: u32 = 1;
    /// The device clock's mapping is settled.
    pub const LOCKED: u32 = 2;
    /// The device clock's mapping is (re-)locking: its times are not yet trusted.
    pub const RELOCKING: u32 = 3;
    pub const NAMES: [&str; 4] = ["none", "receive_time", "locked", "relocking"];
}

/// Once a second from every service (`tspose status` shows them): its state, rates over the
/// last second against the expected one, the last error, its clock mapping, its life.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("tspose::ServiceHealth")]
#[repr(C)]
pub struct ServiceHealth {
    pub time_ns: u64,
    /// Input messages per second over the last second.
    pub input_rate_hz: f64,
    /// Published messages per second over the last second.
    pub output_rate_hz: f64,
    /// What the source is configured to produce (NaN: not known to the service).
    pub expected_output_rate_hz: f64,
    pub errors: u64,
    pub lost_inputs: u64,
    pub pid: u32,
    /// Restarts of this service before this life (0: first start).
    pub restarts: u32,
    /// One of [`health_state`].
    pub state: u32,
    /// One of [`clock_state`].
    pub clock_state: u32,
    /// A code of the last error (0: none): 1 device, 2 publishing, 3 fatal.
    pub last_error_code: u32,
    /// As [`ServiceStats::sender_restarts`] (total of this life; was `_pad`).
    pub sender_restarts: u32,
    /// Service name, NUL padded UTF-8.
    pub service: [u8; SERVICE_NAME_LEN],
    /// The last error's text, NUL padded UTF-8 (truncated).
    pub last_error: [u8; LAST_ERROR_LEN],
}

impl Default for ServiceHealth {
    fn default() -> Self {
        Self {
            time_ns: 0,
            input_rate_hz: 0.0,
            output_rate_hz: 0.0,
            expected_output_rate_hz: f64::NAN,
            errors: 0,
            lost_inputs: 0,
            pid: 0,
            restarts: 0,
            state: health_state::STARTING,
            clock_state: clock_state::NONE,
            last_error_code: 0,
            sender_restarts: 0,
            service: [0; SERVICE_NAME_LEN],
            last_error: [0; LAST_ERROR_LEN],
        }
    }
}

/// `name` into a NUL padded field (cut at a character boundary).
fn put_str(field: &mut [u8], name: &str) {
    field.fill(0);
    let mut n = name.len().min(field.len());
    while !name.is_char_boundary(n) {
        n -= 1;
    }
    field[..n].copy_from_slice(&name.as_bytes()[..n]);
}

fn get_str(field: &[u8]) -> &str {
    let end = field.iter().position(|&b| b == 0).unwrap_or(field.len());
    std::str::from_utf8(&field[..end]).unwrap_or("?")
}

impl ServiceHealth {
    pub fn set_service(&mut self, name: &str) {
        put_str(&mut self.service, name);
    }
    pub fn service_name(&self) -> &str {
        get_str(&self.service)
    }
    pub fn set_last_error(&mut self, text: &str) {
        put_str(&mut self.last_error, text);
    }
    pub fn last_error_text(&self) -> &str {
        get_str(&self.last_error)
    }
}

/// The message types as bytes (for recordings and bridges).
///
/// # Safety
///
/// An implementor promises that `Self`
/// - has a fixed layout (`#[repr(C)]` or `#[repr(transparent)]`) with no implicit padding: every
///   one of its `size_of::<Self>()` bytes is initialised (padding is spelled out as fields);
/// - is valid for every bit pattern: only integers, floats and arrays or such structs of them
///   (no `bool`, `char`, enum, reference, pointer, `NonZero*` or `Option`).
///
/// `as_bytes` relies on the first, `from_bytes` on the second: a `bool` or enum field, or a
/// padding gap, makes them undefined behaviour.
pub unsafe trait Wire: Copy + Default {
    fn as_bytes(&self) -> &[u8] {
        // SAFETY: the trait's contract: a fixed layout without implicit padding, so every byte is
        // initialised; the slice borrows self.
        unsafe {
            core::slice::from_raw_parts((self as *const Self).cast::<u8>(), core::mem::size_of::<Self>())
        }
    }
    /// The message from exactly `size_of::<Self>()` bytes (any alignment), or `None`.
    fn from_bytes(bytes: &[u8]) -> Option<Self> {
        if bytes.len() != core::mem::size_of::<Self>() {
            return None;
        }
        // SAFETY: the length matches; the trait's contract makes every bit pattern a valid value;
        // read_unaligned copes with any alignment.
        Some(unsafe { core::ptr::read_unaligned(bytes.as_ptr().cast::<Self>()) })
    }
}
// SAFETY: repr(C), integers/floats only, padding spelled out (`_pad0`), size asserted below.
unsafe impl Wire for FrameHeader {}
// SAFETY: repr(C), integers/floats only, padding spelled out (`_pad0`, `_pad1`), size asserted.
unsafe impl Wire for SpotCentroid {}
// SAFETY: repr(C), integers/floats and a `StageTrail` of u64, size asserted (no gap).
unsafe impl Wire for TiltSample {}
// SAFETY: repr(C), integers/floats and a `StageTrail` of u64, size asserted (no gap).
unsafe impl Wire for StationObservation {}
// SAFETY: repr(C), integers/floats only, padding spelled out (`_pad`, `_pad2`), size asserted.
unsafe impl Wire for Pose {}
// SAFETY: repr(C), u64 and f64 fields only, size asserted.
unsafe impl Wire for Truth {}
// SAFETY: repr(C), integers and a byte array, no gap (size asserted).
unsafe impl Wire for ServiceStats {}

/// `impl Wire` without `unsafe` does not compile (issue 34, defect 12); with it, it does:
///
/// ```compile_fail,E0200
/// #[derive(Clone, Copy, Default)]
/// #[repr(C)]
/// struct Plain { value: u64 }
/// impl tspose_ipc_types::Wire for Plain {}
/// ```
///
/// ```
/// #[derive(Clone, Copy, Default)]
/// #[repr(C)]
/// struct Plain { value: u64 }
/// // SAFETY: repr(C), one u64.
/// unsafe impl tspose_ipc_types::Wire for Plain {}
/// assert_eq!(tspose_ipc_types::Wire::as_bytes(&Plain { value: 1 }).len(), 8);
/// ```
#[cfg(doctest)]
pub struct WireIsAnUnsafeTrait;

macro_rules! stamped {
    ($($t:ty),*) => {$(
        impl Stamped for $t {
            fn trail(&self) -> &StageTrail { &self.trail }
            fn trail_mut(&mut self) -> &mut StageTrail { &mut self.trail }
        }
    )*};
}
stamped!(FrameHeader, SpotCentroid, TiltSample, StationObservation, Pose);

/// The byte layout is the contract: these sizes are documented in README.md.
const _: () = {
    use core::mem::{align_of, size_of};
    assert!(size_of::<StageTrail>() == 64 && align_of::<StageTrail>() == 8);
    assert!(size_of::<FrameHeader>() == 128 && align_of::<FrameHeader>() == 8);
    assert!(size_of::<SpotCentroid>() == 136 && align_of::<SpotCentroid>() == 8);
    assert!(size_of::<TiltSample>() == 128 && align_of::<TiltSample>() == 8);
    assert!(size_of::<StationObservation>() == 136 && align_of::<StationObservation>() == 8);
    assert!(size_of::<Pose>() == 584 && align_of::<Pose>() == 8);
    assert!(size_of::<Truth>() == 80 && align_of::<Truth>() == 8);
    assert!(size_of::<ServiceStats>() == 96 && align_of::<ServiceStats>() == 8);
    assert!(size_of::<ServiceHealth>() == 200 && align_of::<ServiceHealth>() == 8);
};

#[cfg(test)]
mod tests {
    use super::*;
    use core::mem::offset_of;

    #[test]
    fn names() {
        assert_eq!(service_name("demo", topic::POSE), "tspose/demo/pose");
    }

    #[test]
    fn documented_offsets() {
        assert_eq!(offset_of!(Pose, position_m), 24);
        assert_eq!(offset_of!(Pose, quaternion_wxyz), 72);
        assert_eq!(offset_of!(Pose, sigma), 104);
        assert_eq!(offset_of!(Pose, input_age_ns), 152);
        assert_eq!(offset_of!(Pose, flags), 208);
        assert_eq!(offset_of!(Pose, trail), 224);
        assert_eq!(offset_of!(FrameHeader, trail), 56);
        assert_eq!(offset_of!(FrameHeader, flags), 120);
        assert_eq!(offset_of!(SpotCentroid, flags), 64);
        assert_eq!(offset_of!(TiltSample, flags), 56);
        assert_eq!(offset_of!(StationObservation, flags), 56);
        assert_eq!(offset_of!(TiltSample, time_shift_ns), 60);
        assert_eq!(offset_of!(StationObservation, trail), 64);
        assert_eq!(offset_of!(StationObservation, time_shift_ns), 128);
    }

    #[test]
    fn trail_spans() {
        let mut t = StageTrail::default();
        t.stamp(stage::ACQUIRED, 100);
        t.stamp(stage::POSE_PUBLISHED, 350);
        assert_eq!(t.span_ns(stage::ACQUIRED, stage::POSE_PUBLISHED), Some(250));
        assert_eq!(t.span_ns(stage::SPOT_RECEIVED, stage::POSE_PUBLISHED), None);
    }

    #[test]
    fn wire_round_trip() {
        let mut p = Pose {
            sequence: 9,
            yaw_rad: 0.25,
            flags: 3,
            ..Pose::default()
        };
        p.trail.stamp(stage::ACQUIRED, 77);
        let b = p.as_bytes().to_vec();
        assert_eq!(b.len(), 584);
        assert_eq!(Pose::from_bytes(&b), Some(p));
        assert_eq!(Pose::from_bytes(&b[1..]), None);
    }

    #[test]
    fn quality_mask_as_documented() {
        assert_eq!(pose_flags::QUALITY_MASK, 0xFFFC);
    }

    #[test]
    fn stats_name() {
        let mut s = ServiceStats::default();
        s.set_service("fusion");
        assert_eq!(s.service_name(), "fusion");
    }
}

#[cfg(test)]
mod layout_print {
    use super::*;
    use core::mem::{offset_of, size_of};

    /// `cargo test -p tspose-ipc-types print_layouts -- --ignored --nocapture` prints the tables
    /// of README.md.
    #[test]
    #[ignore]
    fn print_layouts() {
        macro_rules! table {
            ($t:ty: $($f:ident),*) => {{
                println!("\n{} ({} bytes)", stringify!($t), size_of::<$t>());
                $(println!("| {} | {} |", stringify!($f), offset_of!($t, $f));)*
            }};
        }
        table!(FrameHeader: sequence, exposure_mid_time_ns, device_time_ns, width_px, height_px, stride_bytes, pixel_format, offset_x_px, offset_y_px, exposure_us, gain_db, trail);
        table!(SpotCentroid: sequence, frame_sequence, time_ns, u_px, v_px, intensity_dn, background_dn, peak_dn, _pad0, area_px, components, flags, _pad1, trail);
        table!(TiltSample: sequence, time_ns, device_time_ns, receive_time_ns, eta_rad, theta_rad, temperature_c, flags, time_shift_ns, trail);
        table!(StationObservation: sequence, time_ns, device_time_ns, receive_time_ns, hz_rad, zenith_rad, slope_distance_m, flags, return_code, trail, time_shift_ns, time_sigma_ns);
        table!(Pose: sequence, time_ns, frame_sequence, position_m, roll_rad, pitch_rad, yaw_rad, quaternion_wxyz, sigma, input_age_ns, input_sequence, beam_elevation_mismatch_rad, flags, policy, model_status, _pad, trail, covariance, layout_version, _pad2);
        table!(Truth: frame_sequence, time_ns, position_m, roll_rad, pitch_rad, yaw_rad, spot_u_px, spot_v_px);
        table!(ServiceStats: time_ns, processed, published, lost_inputs, errors, process_cpu_ns, sim_cpu_ns, pid, sender_restarts, service);
    }
}

#[cfg(test)]
mod health_layout {
    use super::*;
    use core::mem::offset_of;

    #[test]
    fn health_offsets_are_those_of_the_readme() {
        assert_eq!(offset_of!(ServiceHealth, pid), 48);
        assert_eq!(offset_of!(ServiceHealth, state), 56);
        assert_eq!(offset_of!(ServiceHealth, last_error_code), 64);
        assert_eq!(offset_of!(ServiceHealth, sender_restarts), 68);
        assert_eq!(offset_of!(ServiceStats, sender_restarts), 60);
        assert_eq!(offset_of!(ServiceHealth, service), 72);
        assert_eq!(offset_of!(ServiceHealth, last_error), 104);
        let mut h = ServiceHealth::default();
        h.set_last_error(&"é".repeat(100));
        assert_eq!(
            h.last_error_text().chars().count(),
            48,
            "cut at a character boundary"
        );
    }
}

#[cfg(test)]
mod flag_tests {
    use super::*;

    #[test]
    fn flags_keep_their_bits_and_names() {
        assert_eq!((pose_flags::VALID, pose_flags::STALE_INPUT), (1, 1 << 10));
        assert_eq!(PoseFlags::TILT_DEGRADED.bits(), pose_flags::TILT_DEGRADED);
        let names: Vec<String> = pose_flags::all().into_iter().map(|(n, _)| n).collect();
        assert_eq!(names[0], "valid");
        assert_eq!(names[2], "tilt_degraded");
        assert_eq!(names.len(), 16);
        assert_eq!(names[14], "estimator_reset");
        assert_eq!(names[15], "clock_unsettled");
        assert_eq!(pose_flags::MEASUREMENT_GATED, 1 << 13);
        assert_eq!(
            pose_flags::names(pose_flags::VALID | pose_flags::EXTRAPOLATED),
            ["valid", "extrapolated"]
        );
        assert_eq!(
            station_flags::names(station_flags::CLOCK_RELOCKED),
            ["clock_relocked"]
        );
        assert_eq!(
            spot_flags::all().last().map(|(_, b)| *b),
            Some(spot_flags::CLOCK_RELOCKED)
        );
        assert_eq!(spot_flags::CLOCK_RELOCKED, 256);
        assert_eq!(
            frame_flags::names(frame_flags::CLOCK_RELOCKED),
            ["clock_relocked"]
        );
        assert_eq!(tilt_flags::names(1 << 31), Vec::<String>::new());
    }
}
