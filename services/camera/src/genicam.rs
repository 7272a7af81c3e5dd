//! `source = "genicam"`: a GigE Vision / USB3 Vision camera through Aravis (cargo feature
//! `genicam`; Debian `libaravis-dev` and `libusb-1.0-0-dev`). The configuration types are
//! always built so that a launch file naming the source parses (and says which feature is
//! missing); the source itself exists only with the feature.
//!
//! Data path: Aravis's stream thread fills a pool of `buffers` Aravis buffers; the source
//! runtime's device thread pops them, counts incomplete or failed ones (and frames lost for
//! want of a free buffer) as errors and gives those straight back, and hands complete ones
//! over its ring to the service loop, waking it. With `zero_copy` (the default) every Aravis
//! buffer is made over a frame loaned from the iceoryx2 frame topic, so the camera's data lands
//! in shared memory: the loop sends the frame its buffer completed and lends the stream a new
//! one. Where no frame can be loaned (every one held by subscribers) the stream gets a buffer
//! of its own (logged once) whose frames the loop copies into a loaned slice, stamping the
//! copy's start (`copy_started`).
//!
//! Times: the buffer timestamp (the camera's clock, in ns: Aravis converts GigE Vision ticks
//! with the device's tick frequency) goes into `FrameHeader::device_time_ns`, the instant the
//! reader popped the buffer into the ACQUIRED stamp; the camera loop maps the pair with the
//! service's `clock` table (`device_clock = true`, `min_delay_ms` ≈ exposure + readout +
//! transfer). The timestamp is taken as the exposure start, as for `sim`; cameras differ
//! (some stamp the frame start or the end of the readout), so check the model's manual.

use serde::{Deserialize, Serialize};

/// How frames are started.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Trigger {
    /// The camera runs at its own rate (`fps` sets AcquisitionFrameRate when given).
    #[default]
    FreeRun,
    /// The reader thread sends TriggerSoftware at `fps`.
    Software,
    /// Rising edge on Line0 (hardware trigger); `fps` is ignored.
    Line0,
}

/// The `genicam` table of the camera service's config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GenicamConfig {
    /// The camera as Aravis names it (`<vendor>-<model>-<serial>` or `<vendor>-<serial>`,
    /// e.g. `Aravis-Fake-GV01`; a GigE Vision camera also by its IP address). None: the
    /// first camera found.
    pub device_id: Option<String>,
    /// Region of interest; None keeps the camera's current width/height.
    pub width_px: Option<u32>,
    pub height_px: Option<u32>,
    pub offset_x_px: u32,
    pub offset_y_px: u32,
    /// Exposure time (auto exposure is switched off); None keeps the camera's setting.
    pub exposure_us: Option<f64>,
    /// Gain (auto gain is switched off); None keeps the camera's setting.
    pub gain_db: Option<f64>,
    /// Frame rate: AcquisitionFrameRate in `free_run`, the trigger rate in `software`.
    pub fps: Option<f64>,
    pub trigger: Trigger,
    /// Aravis writes frames straight into shared memory (see the module notes); `false`: every
    /// frame is copied once from Aravis's own buffers.
    pub zero_copy: bool,
    /// Aravis buffers in the pool (frames in flight between the camera and the loop).
    pub buffers: usize,
}

impl Default for GenicamConfig {
    fn default() -> Self {
        Self {
            device_id: None,
            width_px: None,
            height_px: None,
            offset_x_px: 0,
            offset_y_px: 0,
            exposure_us: None,
            gain_db: None,
            fps: None,
            trigger: Trigger::FreeRun,
            zero_copy: true,
            buffers: 8,
        }
    }
}

impl GenicamConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.buffers < 2 {
            return Err("genicam.buffers must be at least 2".into());
        }
        if self.width_px == Some(0) || self.height_px == Some(0) {
            return Err("genicam: width_px and height_px must be positive".into());
        }
        for (name, v) in [("fps", self.fps), ("exposure_us", self.exposure_us)] {
            if let Some(v) = v
                && !(v > 0.0 && v.is_finite())
            {
                return Err(format!("genicam.{name} must be positive, not {v}"));
            }
        }
        if let Some(g) = self.gain_db
            && !g.is_finite()
        {
            return Err(format!("genicam.gain_db must be finite, not {g}"));
        }
        if self.trigger == Trigger::Software && self.fps.is_none() {
            return Err("genicam: trigger = \"software\" needs `fps` (the trigger rate)".into());
        }
        Ok(())
    }
}

#[cfg(feature = "genicam")]
pub use source::{GenicamFrameSource, probe};

#[cfg(feature = "genicam")]
mod source {
    use super::{GenicamConfig, Trigger};
    use tspose_node::source::SourceError;

    fn genicam_error(message: String) -> SourceError {
        SourceError::Device {
            device: "genicam",
            message,
        }
    }
    use aravis::glib::prelude::Cast;
    use aravis::prelude::*;
    use aravis::{
        Buffer, BufferPayloadType, BufferStatus, Camera, GvStream, GvStreamOption, PixelFormat, Stream,
    };
    use std::sync::Arc;
    use std::time::Duration;
    use tspose_ipc_types::{FrameHeader, Truth, pixel_format, stage};
    use tspose_node::source::{
        Acquisition, Backoff, Connect, DeviceError, DeviceSession, DeviceThread, FrameSource,
    };
    use tspose_node::{
        FrameBuf, FramePublisher, LoanedFrame, Runtime, WakeReceiver, WrittenFrame, monotonic_ns,
    };

    /// The fixed receive socket buffer of a GigE Vision stream: with the default (auto-sized)
    /// buffer nearly every frame arrives with missing packets.
    const SOCKET_BUFFER_BYTES: i32 = 4_000_000;
    /// How long the reader blocks in one pop (bounds the reaction to `stop`).
    const POP_TIMEOUT_US: u64 = 100_000;

    fn arv(what: &str) -> impl FnOnce(aravis::glib::Error) -> SourceError + '_ {
        move |e| genicam_error(format!("{what}: {e}"))
    }

    /// Switches a control's automatic mode off (where the camera has one), then sets it.
    fn set_fixed(
        what: &str,
        auto_available: Result<bool, aravis::glib::Error>,
        auto_off: impl FnOnce() -> Result<(), aravis::glib::Error>,
        set: impl FnOnce() -> Result<(), aravis::glib::Error>,
    ) -> Result<(), SourceError> {
        if auto_available.unwrap_or(false) {
            auto_off().map_err(arv(&format!("{what} auto off")))?;
        }
        set().map_err(arv(what))
    }

    /// A complete frame on its way from the reader to the loop.
    struct Pending {
        buffer: Buffer,
        acquired_ns: u64,
    }

    /// The geometry every buffer must have.
    #[derive(Debug, Clone, Copy)]
    struct Geometry {
        width: u32,
        height: u32,
    }

    impl Geometry {
        fn accepts(&self, b: &Buffer) -> bool {
            b.status() == BufferStatus::Success
                && matches!(
                    b.payload_type(),
                    BufferPayloadType::Image | BufferPayloadType::ExtendedChunkData
                )
                && b.image_pixel_format() == PixelFormat::MONO_8
                && i64::from(b.image_width()) == i64::from(self.width)
                && i64::from(b.image_height()) == i64::from(self.height)
                && b.image_padding() == (0, 0)
        }
    }

    /// An open camera streaming into the buffer pool.
    pub struct GenicamFrameSource {
        camera: Camera,
        /// Dropped at `stop` (which joins Aravis's stream thread and frees its buffers).
        stream: Option<Stream>,
        final_statistics: (u64, u64, u64),
        thread: DeviceThread<Pending>,
        geometry: Geometry,
        offset: (u32, u32),
        exposure_us: f32,
        gain_db: f32,
        model: String,
        stopped: bool,
        /// Aravis buffers over loaned frames (see the module notes).
        zero_copy: bool,
        payload_bytes: usize,
        buffers: usize,
        acquiring: bool,
        /// The frames lent to the stream, by the address Aravis writes to.
        lent: Vec<(usize, LoanedFrame)>,
        /// A popped buffer of Aravis's own, waiting for `fill`.
        to_copy: Option<Pending>,
        copied: u64,
        zero_copied: u64,
        fallback_logged: bool,
    }

    /// Opens the camera and sets Mono8 and the configured region (read back and compared):
    /// the camera, its model text and the region (x, y, w, h).
    /// A region of interest: x, y, width, height (px).
    type Region = (u32, u32, u32, u32);

    fn open_camera(config: &GenicamConfig) -> Result<(Camera, String, Region), SourceError> {
        config.validate().map_err(SourceError::config("camera"))?;
        let camera = Camera::new(config.device_id.as_deref()).map_err(arv(match &config.device_id {
            Some(_) => "cannot open the camera",
            None => "no camera found",
        }))?;
        let model = format!(
            "{} {} ({})",
            camera.vendor_name().map(|s| s.to_string()).unwrap_or_default(),
            camera.model_name().map(|s| s.to_string()).unwrap_or_default(),
            camera.device_id().map(|s| s.to_string()).unwrap_or_default()
        );
        // Stop a previous session's acquisition (a crashed service leaves it running).
        let _ = camera.stop_acquisition();
        camera
            .set_pixel_format(PixelFormat::MONO_8)
            .map_err(arv("Mono8"))?;
        let (_, _, cur_w, cur_h) = camera.region().map_err(arv("region"))?;
        let want = (
            config.offset_x_px,
            config.offset_y_px,
            config.width_px.unwrap_or(cur_w.max(0) as u32),
            config.height_px.unwrap_or(cur_h.max(0) as u32),
        );
        let int =
            |v: u32| i32::try_from(v).map_err(|_| SourceError::config("camera")(format!("genicam: {v} px")));
        camera
            .set_region(int(want.0)?, int(want.1)?, int(want.2)?, int(want.3)?)
            .map_err(arv("region"))?;
        let (x, y, w, h) = camera.region().map_err(arv("region"))?;
        let got = (x.max(0) as u32, y.max(0) as u32, w.max(0) as u32, h.max(0) as u32);
        if got != want {
            return Err(genicam_error(format!(
                "the camera set the region (x, y, w, h) = {got:?}, not {want:?} (check \
                     its increments and bounds)"
            )));
        }
        Ok((camera, model, got))
    }

    /// What `tspose doctor` checks: the camera enumerates and takes Mono8 and the region
    /// (acquisition is not started). The model and the region it set.
    pub fn probe(config: &GenicamConfig) -> Result<String, SourceError> {
        let (_, model, (x, y, w, h)) = open_camera(config)?;
        Ok(format!("{model}: Mono8, region {w}×{h} at ({x}, {y})"))
    }

    impl GenicamFrameSource {
        /// Opens the camera, configures it (Mono8, ROI, exposure, gain, trigger), starts the
        /// acquisition and the device thread, which wakes the loop of `rt` for each frame.
        pub fn open(rt: &Runtime, config: &GenicamConfig) -> Result<Self, SourceError> {
            let (camera, model, got) = open_camera(config)?;
            if let Some(us) = config.exposure_us {
                let auto = camera.is_exposure_auto_available();
                let off = || camera.set_exposure_time_auto(aravis::Auto::Off);
                set_fixed("exposure", auto, off, || camera.set_exposure_time(us))?;
            }
            if let Some(db) = config.gain_db {
                let auto = camera.is_gain_auto_available();
                let off = || camera.set_gain_auto(aravis::Auto::Off);
                set_fixed("gain", auto, off, || camera.set_gain(db))?;
            }
            let exposure_us = camera.exposure_time().unwrap_or(f64::NAN) as f32;
            let gain_db = camera.gain().unwrap_or(f64::NAN) as f32;
            camera
                .set_acquisition_mode(aravis::AcquisitionMode::Continuous)
                .map_err(arv("continuous acquisition"))?;
            match config.trigger {
                Trigger::FreeRun => {
                    // Also switches the frame trigger off.
                    camera.clear_triggers().map_err(arv("trigger off"))?;
                    if let Some(fps) = config.fps {
                        camera.set_frame_rate(fps).map_err(arv("frame rate"))?;
                    }
                }
                Trigger::Software => camera.set_trigger("Software").map_err(arv("software trigger"))?,
                Trigger::Line0 => camera.set_trigger("Line0").map_err(arv("Line0 trigger"))?,
            }
            if camera.is_gv_device() {
                // Before the stream exists: it picks its receive path at creation.
                camera.gv_set_stream_options(GvStreamOption::PACKET_SOCKET_DISABLED);
            }
            let stream = camera.create_stream().map_err(arv("stream"))?;
            if let Some(gv) = stream.downcast_ref::<GvStream>() {
                gv.set_socket_buffer(aravis::GvStreamSocketBuffer::Fixed);
                gv.set_socket_buffer_size(SOCKET_BUFFER_BYTES);
            }
            let payload = camera.payload().map_err(arv("payload size"))? as usize;
            let geometry = Geometry {
                width: got.2,
                height: got.3,
            };
            if payload < geometry.width as usize * geometry.height as usize {
                return Err(genicam_error(format!(
                    "payload {payload} B is smaller than a {}×{} Mono8 frame",
                    geometry.width, geometry.height
                )));
            }
            let frame_bytes = geometry.width as usize * geometry.height as usize;
            let zero_copy = config.zero_copy && payload == frame_bytes;
            if config.zero_copy && !zero_copy {
                tracing::warn!(
                    payload,
                    frame_bytes,
                    "genicam: the payload is not the bare Mono8 frame (chunk data?); frames are copied"
                );
            }
            // Zero copy: the buffers come with the frame publisher (`lend`), and so does the
            // start of the acquisition.
            if !zero_copy {
                for _ in 0..config.buffers {
                    stream.push_buffer(Buffer::new_allocate(payload));
                }
                camera.start_acquisition().map_err(arv("start acquisition"))?;
            }
            let period = match config.trigger {
                Trigger::Software => config.fps.map(|f| Duration::from_secs_f64(1.0 / f)),
                _ => None,
            };
            let reader = Reader {
                camera: camera.clone(),
                stream: stream.clone(),
                geometry,
                period,
                next_trigger_ns: monotonic_ns(),
                failed_triggers: 0,
                underruns: stream.statistics().2,
                errors: 0,
                started: false,
            };
            // The ring holds as many frames as there are buffers, so a push never fails: a
            // dropped `Pending` would take its buffer out of the pool for good.
            let thread =
                match DeviceThread::spawn(rt, "genicam-reader", reader, config.buffers, Backoff::default()) {
                    Ok(t) => t,
                    Err(e) => {
                        let _ = camera.stop_acquisition();
                        return Err(e.into());
                    }
                };
            tracing::info!(
                camera = %model,
                width = geometry.width,
                height = geometry.height,
                offset_x = got.0,
                offset_y = got.1,
                exposure_us,
                gain_db,
                trigger = ?config.trigger,
                fps = ?config.fps,
                buffers = config.buffers,
                "genicam source"
            );
            Ok(Self {
                camera,
                stream: Some(stream),
                thread,
                final_statistics: (0, 0, 0),
                geometry,
                offset: (got.0, got.1),
                exposure_us,
                gain_db,
                model,
                stopped: false,
                zero_copy,
                payload_bytes: payload,
                buffers: config.buffers,
                acquiring: !zero_copy,
                lent: Vec::with_capacity(config.buffers),
                to_copy: None,
                copied: 0,
                zero_copied: 0,
                fallback_logged: false,
            })
        }

        /// Frames copied from Aravis's own buffers, and frames sent from the buffer the camera
        /// wrote (zero copy).
        pub fn frames_copied(&self) -> u64 {
            self.copied
        }

        pub fn frames_zero_copy(&self) -> u64 {
            self.zero_copied
        }

        /// Lends the stream one buffer over a loaned frame, or one of Aravis's own where no
        /// frame can be loaned.
        fn lend_one(&mut self, frames: &FramePublisher) {
            match frames.loan_frame(self.payload_bytes) {
                Ok(mut frame) => {
                    let data = frame.as_mut_ptr();
                    // SAFETY: `data` points to `payload_bytes` writable bytes of shared memory
                    // that stay allocated while `frame` is kept in `self.lent`: until the stream
                    // hands this buffer back (`take_written`) or is stopped with its buffers
                    // deleted (`stop`). Aravis does not free preallocated data.
                    let buffer: Buffer = unsafe {
                        use aravis::glib::translate::FromGlibPtrFull;
                        Buffer::from_glib_full(aravis_sys::arv_buffer_new_full(
                            self.payload_bytes,
                            data.cast(),
                            std::ptr::null_mut(),
                            None,
                        ))
                    };
                    self.lent.push((data as usize, frame));
                    if let Some(stream) = &self.stream {
                        stream.push_buffer(buffer);
                    }
                }
                Err(e) => {
                    if !std::mem::replace(&mut self.fallback_logged, true) {
                        tracing::warn!(
                            "genicam: no frame to loan ({e}); the stream gets a buffer of its own, whose frames are copied"
                        );
                    }
                    if let Some(stream) = &self.stream {
                        stream.push_buffer(Buffer::new_allocate(self.payload_bytes));
                    }
                }
            }
        }

        fn header_of(&self, buffer: &Buffer, acquired_ns: u64) -> FrameHeader {
            let (w, h) = (self.geometry.width, self.geometry.height);
            let mut header = FrameHeader {
                device_time_ns: buffer.timestamp(),
                width_px: w,
                height_px: h,
                stride_bytes: w,
                pixel_format: pixel_format::MONO8,
                offset_x_px: self.offset.0,
                offset_y_px: self.offset.1,
                exposure_us: self.exposure_us,
                gain_db: self.gain_db,
                ..FrameHeader::default()
            };
            header.trail.stamp(stage::ACQUIRED, acquired_ns);
            header
        }

        /// Vendor, model and id of the camera.
        pub fn model(&self) -> &str {
            &self.model
        }

        /// Complete frames received so far.
        pub fn produced(&self) -> u64 {
            self.thread.produced()
        }

        /// Errors counted so far (incomplete or failed buffers, underruns, failed triggers).
        pub fn errors(&self) -> u64 {
            self.thread.errors()
        }

        /// Aravis's stream statistics: (completed buffers, failures, underruns).
        pub fn statistics(&self) -> (u64, u64, u64) {
            self.stream
                .as_ref()
                .map_or(self.final_statistics, |s| s.statistics())
        }
    }

    impl Acquisition for GenicamFrameSource {
        fn next_due_ns(&mut self) -> Option<u64> {
            self.thread.next_due_ns()
        }
        fn wake(&self) -> Option<Arc<WakeReceiver>> {
            self.thread.wake()
        }
        fn take_errors(&mut self) -> u64 {
            self.thread.take_errors()
        }
        fn take_lost(&mut self) -> u64 {
            self.thread.take_lost()
        }
        fn failure(&self) -> Option<String> {
            self.thread.failure()
        }
        fn take_last_error(&mut self) -> Option<String> {
            self.thread.take_last_error()
        }
        fn wait_first(&self, limit: Duration) -> bool {
            self.thread.wait_first(limit)
        }
        /// Stops the device thread and the acquisition (also on drop).
        fn stop(&mut self) {
            if std::mem::replace(&mut self.stopped, true) {
                return;
            }
            self.thread.stop();
            if let Err(e) = self.camera.stop_acquisition() {
                tracing::warn!("genicam: stop acquisition: {e}");
            }
            let (completed, failures, underruns) = self.statistics();
            self.final_statistics = (completed, failures, underruns);
            // No buffer stays with Aravis once its frame's memory goes back to the pool: the
            // last reference to the stream goes (the reader thread, which held the other, was
            // joined above), which joins Aravis's stream thread and frees its buffers.
            self.to_copy = None;
            self.stream = None;
            self.lent.clear();
            tracing::info!(
                camera = %self.model,
                frames = self.produced(),
                errors = self.errors(),
                completed,
                failures,
                underruns,
                zero_copy = self.zero_copied,
                copied = self.copied,
                "genicam source stopped"
            );
        }
    }

    impl Drop for GenicamFrameSource {
        fn drop(&mut self) {
            self.stop();
        }
    }

    impl FrameSource for GenicamFrameSource {
        fn size(&self) -> (u32, u32) {
            (self.geometry.width, self.geometry.height)
        }

        fn ready(&mut self) -> bool {
            self.to_copy.is_some() || !self.thread.is_empty()
        }

        fn loaned_frames(&self) -> usize {
            if self.zero_copy { self.buffers } else { 0 }
        }

        fn lend(&mut self, frames: &FramePublisher) {
            if !self.zero_copy || self.acquiring {
                return;
            }
            for _ in 0..self.buffers {
                self.lend_one(frames);
            }
            match self.camera.start_acquisition() {
                Ok(()) => self.acquiring = true,
                Err(e) => tracing::error!("genicam: start acquisition: {e}"),
            }
        }

        fn take_written(&mut self, frames: &FramePublisher) -> Option<WrittenFrame> {
            if !self.zero_copy {
                return None;
            }
            let p = self.to_copy.take().or_else(|| self.thread.pop())?;
            let mut size = 0usize;
            // SAFETY: `p.buffer` is a live ArvBuffer the stream handed back; the pointer and
            // size describe its image part.
            let data = unsafe {
                use aravis::glib::translate::ToGlibPtr;
                aravis_sys::arv_buffer_get_image_data(p.buffer.to_glib_none().0, &mut size)
            };
            let Some(i) = self.lent.iter().position(|(a, _)| *a == data as usize) else {
                // One of Aravis's own buffers: `fill` copies it.
                self.to_copy = Some(p);
                return None;
            };
            let (_, frame) = self.lent.swap_remove(i);
            let header = self.header_of(&p.buffer, p.acquired_ns);
            let complete = size == frame.len();
            // The ArvBuffer goes; its data is the frame, which Aravis does not free.
            drop(p);
            self.lend_one(frames);
            if !complete {
                tracing::warn!(
                    size,
                    len = frame.len(),
                    "genicam: image shorter than the frame, dropped"
                );
                return None;
            }
            self.zero_copied += 1;
            // SAFETY: the reader accepted this buffer (`Geometry::accepts`: status Success, a
            // Mono8 image of the frame's width and height, no padding), and its image data is
            // the whole loaned frame (same start, same length): the camera wrote every byte.
            Some(unsafe { frame.assume_written(header) })
        }

        fn fill(&mut self, header: &mut FrameHeader, pixels: &mut FrameBuf<'_>) -> Option<Truth> {
            let Some(Pending { buffer, acquired_ns }) = self.to_copy.take().or_else(|| self.thread.pop())
            else {
                // `ready()` said there is one; never send unwritten memory.
                pixels.fill(0);
                return None;
            };
            let mut size = 0usize;
            // SAFETY: `buffer` is a live ArvBuffer that the stream does not touch until it is
            // pushed back below; the returned pointer and size describe its image part.
            let data = unsafe {
                use aravis::glib::translate::ToGlibPtr;
                aravis_sys::arv_buffer_get_image_data(buffer.to_glib_none().0, &mut size)
            };
            let len = pixels.len();
            let copy_started_ns = monotonic_ns();
            if data.is_null() || size < len {
                pixels.fill(0);
                tracing::warn!(size, len, "genicam: image data shorter than the frame");
            } else {
                // SAFETY: `data` points to `size >= len` readable bytes (see above).
                pixels.write_from(unsafe { std::slice::from_raw_parts(data, len) });
                self.copied += 1;
            }
            *header = self.header_of(&buffer, acquired_ns);
            header.trail.stamp(stage::COPY_STARTED, copy_started_ns);
            if let Some(stream) = &self.stream {
                stream.push_buffer(buffer);
            }
            None
        }
    }

    /// The device thread's end: pops buffers (and sends software triggers).
    struct Reader {
        camera: Camera,
        stream: Stream,
        geometry: Geometry,
        /// Software trigger period.
        period: Option<Duration>,
        next_trigger_ns: u64,
        failed_triggers: u64,
        underruns: u64,
        /// Incomplete or failed buffers, frames lost for want of a buffer, failed triggers.
        errors: u64,
        started: bool,
    }

    #[derive(Debug, thiserror::Error)]
    #[error("the camera stream is opened once, by the service's start")]
    struct StreamEnded;

    /// The camera is opened and configured by [`GenicamFrameSource::open`]; the thread's one
    /// session is its stream.
    struct ReaderSession(Reader);

    impl Connect<Pending> for Reader {
        fn connect(&mut self) -> Result<Box<dyn DeviceSession<Pending>>, DeviceError> {
            if std::mem::replace(&mut self.started, true) {
                return Err(DeviceError::new("genicam", StreamEnded));
            }
            Ok(Box::new(ReaderSession(Reader {
                camera: self.camera.clone(),
                stream: self.stream.clone(),
                geometry: self.geometry,
                period: self.period,
                next_trigger_ns: self.next_trigger_ns,
                failed_triggers: 0,
                underruns: self.underruns,
                errors: 0,
                started: true,
            })))
        }
    }

    impl DeviceSession<Pending> for ReaderSession {
        fn next_sample(&mut self) -> Result<Option<Pending>, DeviceError> {
            let r = &mut self.0;
            let mut timeout_us = POP_TIMEOUT_US;
            if let Some(period) = r.period {
                let now = monotonic_ns();
                if now >= r.next_trigger_ns {
                    if let Err(e) = r.camera.software_trigger() {
                        r.failed_triggers += 1;
                        if r.failed_triggers.is_power_of_two() {
                            tracing::warn!(
                                failed_triggers = r.failed_triggers,
                                "genicam: software trigger: {e}"
                            );
                        }
                        r.errors += 1;
                    }
                    r.next_trigger_ns += period.as_nanos() as u64;
                    if r.next_trigger_ns < now {
                        r.next_trigger_ns = now + period.as_nanos() as u64;
                    }
                }
                timeout_us = timeout_us.min((r.next_trigger_ns.saturating_sub(monotonic_ns()) / 1000).max(1));
            }
            let popped = r.stream.timeout_pop_buffer(timeout_us);
            // Frames the camera sent while every buffer was taken.
            let u = r.stream.statistics().2;
            if u > r.underruns {
                r.errors += u - r.underruns;
                r.underruns = u;
            }
            let Some(buffer) = popped else { return Ok(None) };
            let acquired_ns = monotonic_ns();
            if !r.geometry.accepts(&buffer) {
                r.errors += 1;
                tracing::debug!(status = ?buffer.status(), "genicam: buffer dropped");
                r.stream.push_buffer(buffer);
                return Ok(None);
            }
            Ok(Some(Pending { buffer, acquired_ns }))
        }

        fn errors(&self) -> u64 {
            self.0.errors
        }
    }
}
