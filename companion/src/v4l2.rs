//! Linux V4L2 capture, the camera of the real vehicle (`v4l2:/dev/videoN`).
//!
//! The device is asked for 8-bit grey (`GREY`), else `YUYV` (its luma is the grey image), at the
//! policy's frame size and rate, and streams through [`N_BUFFERS`] memory-mapped buffers. A
//! capture thread dequeues each frame, copies it into a [`GrayImage`], gives the buffer back at
//! once and keeps only the newest frame, as the UDP source does. A size the driver will not give
//! is passed on: the preflight refuses it with both sizes. The ioctls and their structs are
//! `linux/videodev2.h`'s on a 64-bit kernel (sizes checked at compile time).

use std::fs::{File, OpenOptions};
use std::io;
use std::os::fd::{AsRawFd, RawFd};
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use image::GrayImage;

use crate::camera::{CameraError, CameraFrame, CameraStats};
use crate::worker::Worker;

/// Buffers the driver fills in turn: one being copied, the others filling.
pub const N_BUFFERS: u32 = 4;

const BUF_TYPE_VIDEO_CAPTURE: u32 = 1;
const MEMORY_MMAP: u32 = 1;
const FIELD_NONE: u32 = 1;
const CAP_VIDEO_CAPTURE: u32 = 0x0000_0001;
const CAP_STREAMING: u32 = 0x0400_0000;
const CAP_DEVICE_CAPS: u32 = 0x8000_0000;
const BUF_FLAG_ERROR: u32 = 0x0000_0040;

const fn fourcc(code: &[u8; 4]) -> u32 {
    u32::from_le_bytes(*code)
}
const PIX_FMT_GREY: u32 = fourcc(b"GREY");
const PIX_FMT_YUYV: u32 = fourcc(b"YUYV");

fn fourcc_name(code: u32) -> String {
    code.to_le_bytes()
        .iter()
        .map(|&b| if b.is_ascii_graphic() { b as char } else { '?' })
        .collect()
}

/// `struct v4l2_capability`.
#[repr(C)]
struct Capability {
    driver: [u8; 16],
    card: [u8; 32],
    bus_info: [u8; 32],
    version: u32,
    capabilities: u32,
    device_caps: u32,
    reserved: [u32; 3],
}

/// `struct v4l2_pix_format`.
#[repr(C)]
#[derive(Clone, Copy)]
struct PixFormat {
    width: u32,
    height: u32,
    pixelformat: u32,
    field: u32,
    bytesperline: u32,
    sizeimage: u32,
    colorspace: u32,
    private: u32,
    flags: u32,
    ycbcr_enc: u32,
    quantization: u32,
    xfer_func: u32,
}

/// `struct v4l2_format`: its union is 200 bytes, 8-aligned (one member holds pointers).
#[repr(C)]
struct Format {
    kind: u32,
    fmt: FormatUnion,
}

#[repr(C)]
union FormatUnion {
    pix: PixFormat,
    raw: [u64; 25],
}

/// `struct v4l2_requestbuffers`.
#[repr(C)]
struct RequestBuffers {
    count: u32,
    kind: u32,
    memory: u32,
    capabilities: u32,
    flags: u8,
    reserved: [u8; 3],
}

/// `struct v4l2_timecode`.
#[repr(C)]
#[derive(Clone, Copy)]
struct Timecode {
    kind: u32,
    flags: u32,
    frames: u8,
    seconds: u8,
    minutes: u8,
    hours: u8,
    userbits: [u8; 4],
}

/// `struct v4l2_buffer`.
#[repr(C)]
#[derive(Clone, Copy)]
struct Buffer {
    index: u32,
    kind: u32,
    bytesused: u32,
    flags: u32,
    field: u32,
    timestamp: libc::timeval,
    timecode: Timecode,
    sequence: u32,
    memory: u32,
    m: BufferLocation,
    length: u32,
    reserved2: u32,
    request_fd: i32,
}

#[repr(C)]
#[derive(Clone, Copy)]
union BufferLocation {
    offset: u32,
    userptr: libc::c_ulong,
}

/// `struct v4l2_streamparm` with its `v4l2_captureparm`, padded to the 200-byte union.
#[repr(C)]
struct StreamParm {
    kind: u32,
    capability: u32,
    capturemode: u32,
    time_per_frame: [u32; 2],
    extendedmode: u32,
    readbuffers: u32,
    reserved: [u32; 4],
    rest: [u8; 160],
}

const _: () = {
    use std::mem::size_of;
    assert!(size_of::<Capability>() == 104);
    assert!(size_of::<Format>() == 208);
    assert!(size_of::<RequestBuffers>() == 20);
    assert!(size_of::<Buffer>() == 88);
    assert!(size_of::<StreamParm>() == 204);
};

/// Structs for which all-zero bytes are a valid value (plain integers, arrays and unions of them).
///
/// # Safety
/// Implement only for such `repr(C)` structs.
unsafe trait Plain: Sized {
    fn zeroed() -> Self {
        // SAFETY: the trait's contract: all-zero bytes are a valid `Self`.
        unsafe { std::mem::zeroed() }
    }
}
// SAFETY: integers, integer arrays, `timeval` (integers) and unions of those only.
unsafe impl Plain for Capability {}
unsafe impl Plain for PixFormat {}
unsafe impl Plain for Format {}
unsafe impl Plain for RequestBuffers {}
unsafe impl Plain for Buffer {}
unsafe impl Plain for StreamParm {}
unsafe impl Plain for libc::c_int {}

/// `_IOC(dir, 'V', nr, size)`, the generic Linux encoding (x86-64, arm64).
const fn ioc(dir: u32, nr: u32, size: usize) -> u32 {
    (dir << 30) | ((size as u32) << 16) | ((b'V' as u32) << 8) | nr
}
const IOC_WRITE: u32 = 1;
const IOC_READ: u32 = 2;

/// A V4L2 ioctl and the struct it takes.
struct Request<T>(u32, std::marker::PhantomData<T>);

impl<T: Plain> Request<T> {
    const fn read(nr: u32) -> Self {
        Self(
            ioc(IOC_READ, nr, std::mem::size_of::<T>()),
            std::marker::PhantomData,
        )
    }
    const fn write(nr: u32) -> Self {
        Self(
            ioc(IOC_WRITE, nr, std::mem::size_of::<T>()),
            std::marker::PhantomData,
        )
    }
    const fn read_write(nr: u32) -> Self {
        Self(
            ioc(IOC_READ | IOC_WRITE, nr, std::mem::size_of::<T>()),
            std::marker::PhantomData,
        )
    }

    /// ioctl(2) on `fd`, retried when a signal interrupts it.
    fn call(&self, fd: RawFd, arg: &mut T) -> io::Result<()> {
        loop {
            // SAFETY: the request's size field is `size_of::<T>()` and `T` is the struct the
            // kernel reads and writes for it; `arg` is valid for reads and writes of a `T`.
            let rc = unsafe { libc::ioctl(fd, self.0 as libc::Ioctl, arg as *mut T) };
            if rc != -1 {
                return Ok(());
            }
            let e = io::Error::last_os_error();
            if e.kind() != io::ErrorKind::Interrupted {
                return Err(e);
            }
        }
    }
}

const QUERYCAP: Request<Capability> = Request::read(0);
const S_FMT: Request<Format> = Request::read_write(5);
const REQBUFS: Request<RequestBuffers> = Request::read_write(8);
const QUERYBUF: Request<Buffer> = Request::read_write(9);
const QBUF: Request<Buffer> = Request::read_write(15);
const DQBUF: Request<Buffer> = Request::read_write(17);
const STREAMON: Request<libc::c_int> = Request::write(18);
const STREAMOFF: Request<libc::c_int> = Request::write(19);
const S_PARM: Request<StreamParm> = Request::read_write(22);

/// One buffer mapped into this process.
struct Mapping {
    ptr: *mut libc::c_void,
    len: usize,
}

// SAFETY: the mapping is memory of this process, used only by the thread that owns the device.
unsafe impl Send for Mapping {}

impl Drop for Mapping {
    fn drop(&mut self) {
        // SAFETY: `ptr`/`len` are a mapping mmap returned and nothing uses it after this.
        unsafe { libc::munmap(self.ptr, self.len) };
    }
}

/// The open, streaming device.
struct Device {
    file: File,
    buffers: Vec<Mapping>,
    pixelformat: u32,
    width_px: u32,
    height_px: u32,
    bytes_per_line: usize,
}

impl Device {
    fn open(
        path: &Path,
        rate_hz: f64,
        (width_px, height_px): (u32, u32),
    ) -> Result<Self, CameraError> {
        let fail = |what: &'static str| {
            move |source: io::Error| CameraError::V4l2 {
                device: path.to_path_buf(),
                what,
                source,
            }
        };
        let unusable = |reason: String| CameraError::V4l2Unusable {
            device: path.to_path_buf(),
            reason,
        };
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .custom_flags(libc::O_NONBLOCK)
            .open(path)
            .map_err(fail("cannot open it"))?;
        let fd = file.as_raw_fd();
        let mut cap = Capability::zeroed();
        QUERYCAP
            .call(fd, &mut cap)
            .map_err(fail("not a V4L2 device (VIDIOC_QUERYCAP)"))?;
        let caps = if cap.capabilities & CAP_DEVICE_CAPS != 0 {
            cap.device_caps
        } else {
            cap.capabilities
        };
        let card = String::from_utf8_lossy(&cap.card);
        let card = card.trim_end_matches('\0');
        if caps & CAP_VIDEO_CAPTURE == 0 {
            return Err(unusable(format!(
                "{card} is not a single-planar video capture device"
            )));
        }
        if caps & CAP_STREAMING == 0 {
            return Err(unusable(format!("{card} has no streaming (mmap) I/O")));
        }
        let mut offered = Vec::new();
        let mut chosen = None;
        for wanted in [PIX_FMT_GREY, PIX_FMT_YUYV] {
            let mut format = Format::zeroed();
            format.kind = BUF_TYPE_VIDEO_CAPTURE;
            format.fmt.pix = PixFormat {
                width: width_px,
                height: height_px,
                pixelformat: wanted,
                field: FIELD_NONE,
                ..PixFormat::zeroed()
            };
            S_FMT
                .call(fd, &mut format)
                .map_err(fail("cannot set the format (VIDIOC_S_FMT)"))?;
            // SAFETY: S_FMT on a capture type fills the `pix` member.
            let pix = unsafe { format.fmt.pix };
            if pix.pixelformat == wanted {
                chosen = Some(pix);
                break;
            }
            offered.push(fourcc_name(pix.pixelformat));
        }
        let pix = chosen.ok_or_else(|| {
            unusable(format!(
                "{card} offers neither GREY nor YUYV (it answered {})",
                offered.join(", ")
            ))
        })?;
        let mut parm = StreamParm::zeroed();
        parm.kind = BUF_TYPE_VIDEO_CAPTURE;
        parm.time_per_frame = [1000, (rate_hz * 1000.0).round().max(1.0) as u32];
        if let Err(e) = S_PARM.call(fd, &mut parm) {
            tracing::warn!(error = %e, rate_hz, "camera: the device keeps its own frame rate");
        }
        let mut request = RequestBuffers::zeroed();
        request.count = N_BUFFERS;
        request.kind = BUF_TYPE_VIDEO_CAPTURE;
        request.memory = MEMORY_MMAP;
        REQBUFS
            .call(fd, &mut request)
            .map_err(fail("cannot get memory-mapped buffers (VIDIOC_REQBUFS)"))?;
        if request.count < 2 {
            return Err(unusable(format!(
                "{card} gave {} buffer(s), 2 are needed",
                request.count
            )));
        }
        let mut buffers = Vec::with_capacity(request.count as usize);
        for index in 0..request.count {
            let mut b = buffer(index);
            QUERYBUF.call(fd, &mut b).map_err(fail("VIDIOC_QUERYBUF"))?;
            let len = b.length as usize;
            // SAFETY: QUERYBUF of an MMAP buffer sets the `offset` member.
            let offset = libc::off_t::from(unsafe { b.m.offset });
            // SAFETY: maps `len` bytes of the device at the offset the driver gave for this
            // buffer; the result is checked before use.
            let ptr = unsafe {
                libc::mmap(
                    std::ptr::null_mut(),
                    len,
                    libc::PROT_READ | libc::PROT_WRITE,
                    libc::MAP_SHARED,
                    fd,
                    offset,
                )
            };
            if ptr == libc::MAP_FAILED {
                return Err(fail("cannot map a buffer (mmap)")(
                    io::Error::last_os_error(),
                ));
            }
            buffers.push(Mapping { ptr, len });
            QBUF.call(fd, &mut b).map_err(fail("VIDIOC_QBUF"))?;
        }
        let bytes_per_pixel = if pix.pixelformat == PIX_FMT_YUYV {
            2
        } else {
            1
        };
        let bytes_per_line = (pix.bytesperline as usize).max(pix.width as usize * bytes_per_pixel);
        let mut kind = BUF_TYPE_VIDEO_CAPTURE as libc::c_int;
        STREAMON
            .call(fd, &mut kind)
            .map_err(fail("cannot start streaming (VIDIOC_STREAMON)"))?;
        tracing::info!(
            device = %path.display(),
            card,
            format = fourcc_name(pix.pixelformat),
            width_px = pix.width,
            height_px = pix.height,
            buffers = buffers.len(),
            "camera: V4L2 capture streaming"
        );
        Ok(Self {
            file,
            buffers,
            pixelformat: pix.pixelformat,
            width_px: pix.width,
            height_px: pix.height,
            bytes_per_line,
        })
    }

    /// Waits up to `timeout` for a filled buffer; its frame (`Ok(None)`: none yet, or the
    /// driver flagged it corrupt, `Err` with the flag) and the buffer is queued again.
    fn capture(&self, timeout: Duration) -> io::Result<Option<Result<CameraFrame, u32>>> {
        let fd = self.file.as_raw_fd();
        let mut poll = libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        };
        // SAFETY: one valid pollfd.
        let n = unsafe { libc::poll(&mut poll, 1, timeout.as_millis() as libc::c_int) };
        if n < 0 {
            let e = io::Error::last_os_error();
            return if e.kind() == io::ErrorKind::Interrupted {
                Ok(None)
            } else {
                Err(e)
            };
        }
        if n == 0 {
            return Ok(None);
        }
        let mut b = buffer(0);
        match DQBUF.call(fd, &mut b) {
            Ok(()) => {}
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => return Ok(None),
            Err(e) => return Err(e),
        }
        let frame = self.convert(&b);
        QBUF.call(fd, &mut b)?;
        Ok(Some(frame))
    }

    /// The dequeued buffer `b` as a grey frame, `Err(flags)` when the driver flagged it or it
    /// is short.
    fn convert(&self, b: &Buffer) -> Result<CameraFrame, u32> {
        let received_at = Instant::now();
        let Some(mapping) = self.buffers.get(b.index as usize) else {
            return Err(b.flags);
        };
        if b.flags & BUF_FLAG_ERROR != 0 {
            return Err(b.flags);
        }
        let used = (b.bytesused as usize).min(mapping.len);
        // SAFETY: the driver filled `used` bytes of this mapping and has it back only after
        // the QBUF that follows this copy.
        let data = unsafe { std::slice::from_raw_parts(mapping.ptr as *const u8, used) };
        let image = grey_image(
            data,
            self.pixelformat,
            (self.width_px, self.height_px),
            self.bytes_per_line,
        )
        .ok_or(b.flags)?;
        let timestamp_us = (b.timestamp.tv_sec as u64)
            .saturating_mul(1_000_000)
            .saturating_add(b.timestamp.tv_usec as u64);
        Ok(CameraFrame {
            sequence: b.sequence,
            timestamp_us,
            image,
            received_at,
        })
    }
}

/// The grey image in `data`, rows `bytes_per_line` apart: GREY as it is, YUYV's luma (every
/// other byte); `None` if `data` is too short.
fn grey_image(
    data: &[u8],
    pixelformat: u32,
    (width_px, height_px): (u32, u32),
    bytes_per_line: usize,
) -> Option<GrayImage> {
    let (w, h) = (width_px as usize, height_px as usize);
    let row_bytes = if pixelformat == PIX_FMT_YUYV {
        2 * w
    } else {
        w
    };
    if h == 0 || bytes_per_line < row_bytes || data.len() < bytes_per_line * (h - 1) + row_bytes {
        return None;
    }
    let mut pixels = Vec::with_capacity(w * h);
    for row in data.chunks(bytes_per_line).take(h) {
        if pixelformat == PIX_FMT_YUYV {
            pixels.extend(row[..row_bytes].iter().step_by(2));
        } else {
            pixels.extend_from_slice(&row[..row_bytes]);
        }
    }
    GrayImage::from_raw(width_px, height_px, pixels)
}

impl Drop for Device {
    fn drop(&mut self) {
        let mut kind = BUF_TYPE_VIDEO_CAPTURE as libc::c_int;
        let _ = STREAMOFF.call(self.file.as_raw_fd(), &mut kind);
        self.buffers.clear(); // unmapped before the file closes
    }
}

/// A `v4l2_buffer` of capture type and mmap memory for `index`.
fn buffer(index: u32) -> Buffer {
    let mut b = Buffer::zeroed();
    b.index = index;
    b.kind = BUF_TYPE_VIDEO_CAPTURE;
    b.memory = MEMORY_MMAP;
    b
}

struct Shared {
    latest: Mutex<Option<CameraFrame>>,
    ready: Condvar,
    stats: Mutex<CameraStats>,
}

impl Shared {
    /// The capture thread: every frame the device fills is counted and becomes the newest.
    fn capture_loop(&self, device: &Device, path: &Path, stop: &AtomicBool) {
        let mut last_sequence: Option<u32> = None;
        while !stop.load(Ordering::Relaxed) {
            let frame = match device.capture(Duration::from_millis(100)) {
                Ok(Some(Ok(frame))) => frame,
                Ok(Some(Err(flags))) => {
                    self.stats
                        .lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .malformed += 1;
                    tracing::debug!(flags, "camera: the driver flagged a frame corrupt");
                    continue;
                }
                Ok(None) => continue,
                Err(e) => {
                    tracing::error!(device = %path.display(), error = %e, "camera: V4L2 capture failed");
                    return;
                }
            };
            // The driver's sequence counts the frames it captured, also those it dropped.
            let skipped =
                last_sequence.map_or(0, |l| frame.sequence.wrapping_sub(l).saturating_sub(1));
            last_sequence = Some(frame.sequence);
            let mut stats = self.stats.lock().unwrap_or_else(|e| e.into_inner());
            let mut latest = self.latest.lock().unwrap_or_else(|e| e.into_inner());
            stats.frames += 1;
            stats.dropped += u64::from(skipped) + u64::from(latest.is_some());
            *latest = Some(frame);
            self.ready.notify_all();
        }
    }
}

/// The V4L2 camera: a capture thread and the newest frame it copied.
pub struct V4l2Source {
    shared: Arc<Shared>,
    _capture: Worker,
}

impl V4l2Source {
    /// Opens `device` and starts streaming frames of `size_px` (asked; the driver may give
    /// another) at `rate_hz` (asked; the driver may keep its own).
    pub fn open(device: &Path, rate_hz: f64, size_px: (u32, u32)) -> Result<Self, CameraError> {
        let dev = Device::open(device, rate_hz, size_px)?;
        let shared = Arc::new(Shared {
            latest: Mutex::new(None),
            ready: Condvar::new(),
            stats: Mutex::new(CameraStats::default()),
        });
        let s = Arc::clone(&shared);
        let path: PathBuf = device.to_path_buf();
        let capture = Worker::spawn("camera-v4l2", move |stop| s.capture_loop(&dev, &path, stop))
            .map_err(|source| CameraError::V4l2 {
            device: device.to_path_buf(),
            what: "cannot start the capture thread",
            source,
        })?;
        Ok(Self {
            shared,
            _capture: capture,
        })
    }

    pub fn next_frame(&self, timeout: Duration) -> Option<CameraFrame> {
        let latest = self.shared.latest.lock().unwrap_or_else(|e| e.into_inner());
        let (mut latest, _) = self
            .shared
            .ready
            .wait_timeout_while(latest, timeout, |l| l.is_none())
            .unwrap_or_else(|e| e.into_inner());
        latest.take()
    }

    pub fn stats(&self) -> CameraStats {
        *self.shared.stats.lock().unwrap_or_else(|e| e.into_inner())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ioctl_numbers_are_the_kernels() {
        // The values of linux/videodev2.h on x86-64 and arm64.
        assert_eq!(QUERYCAP.0, 0x8068_5600);
        assert_eq!(S_FMT.0, 0xc0d0_5605);
        assert_eq!(REQBUFS.0, 0xc014_5608);
        assert_eq!(QUERYBUF.0, 0xc058_5609);
        assert_eq!(QBUF.0, 0xc058_560f);
        assert_eq!(DQBUF.0, 0xc058_5611);
        assert_eq!(STREAMON.0, 0x4004_5612);
        assert_eq!(STREAMOFF.0, 0x4004_5613);
        assert_eq!(S_PARM.0, 0xc0cc_5616);
        assert_eq!(fourcc_name(PIX_FMT_YUYV), "YUYV");
    }

    #[test]
    fn grey_and_yuyv_rows_become_the_grey_image_and_short_data_is_refused() {
        // 3x2 pixels, rows 8 bytes apart (the driver's bytesperline may pad them).
        let grey = [1, 2, 3, 0, 0, 0, 0, 0, 4, 5, 6];
        let image = grey_image(&grey, PIX_FMT_GREY, (3, 2), 8).unwrap();
        assert_eq!(image.as_raw(), &[1, 2, 3, 4, 5, 6]);
        let yuyv = [10, 128, 20, 129, 30, 130, 0, 0, 40, 131, 50, 132, 60, 133];
        let image = grey_image(&yuyv, PIX_FMT_YUYV, (3, 2), 8).unwrap();
        assert_eq!(image.as_raw(), &[10, 20, 30, 40, 50, 60]);
        assert_eq!(grey_image(&grey[..10], PIX_FMT_GREY, (3, 2), 8), None);
        assert_eq!(
            grey_image(&yuyv, PIX_FMT_YUYV, (3, 2), 4),
            None,
            "rows overlap"
        );
        assert_eq!(grey_image(&[], PIX_FMT_GREY, (0, 0), 0), None);
    }

    #[test]
    fn what_is_not_a_capture_device_is_a_one_line_error() {
        for (device, expected) in [
            ("/no/such/video9", "/no/such/video9: cannot open it: "),
            (
                "/dev/null",
                "/dev/null: not a V4L2 device (VIDIOC_QUERYCAP): ",
            ),
        ] {
            let e = V4l2Source::open(Path::new(device), 10.0, (640, 480))
                .err()
                .unwrap();
            let msg = e.to_string();
            assert!(msg.starts_with(expected), "{msg}");
            assert!(!msg.contains('\n'), "{msg}");
        }
    }
}
