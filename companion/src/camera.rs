//! Camera sources, chosen by a prefix:
//!
//! - `udp:HOST:PORT`: binds HOST:PORT and receives the LVSF frame stream (`mavwire::lvsf`, what
//!   `sitl` sends to 127.0.0.1:5600+instance); a receive thread reassembles, and only the newest
//!   complete frame is kept (the reassembler counts what it drops).
//! - `dir:PATH`: the PNG/JPEG images of a folder in name order (e.g. `sitl --save-frames`), one
//!   per control period of the wall clock, for replays and dry runs.
//! - `v4l2:/dev/videoN`: a Linux camera (`crate::v4l2`): GREY or YUYV at the policy's frame size
//!   and rate, the newest frame kept.

use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use image::GrayImage;
use mavwire::lvsf::{PixelFormat, Pushed, Reassembler, ReassemblerStats};
use thiserror::Error;

use crate::v4l2::V4l2Source;
use crate::worker::Worker;

#[derive(Debug, Error)]
pub enum CameraError {
    #[error("'{0}': expected udp:HOST:PORT, dir:PATH or v4l2:DEVICE")]
    UnknownSource(String),
    #[error("cannot bind the camera stream on {addr}: {source}")]
    Bind {
        addr: String,
        source: std::io::Error,
    },
    #[error("cannot read the folder {path}: {source}")]
    Dir {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("no PNG or JPEG images in {0}")]
    EmptyDir(PathBuf),
    #[error("cannot read the image {path}: {reason}")]
    Image { path: PathBuf, reason: String },
    #[error("{}: {what}: {source}", .device.display())]
    V4l2 {
        device: PathBuf,
        what: &'static str,
        source: std::io::Error,
    },
    #[error("{}: {reason}", .device.display())]
    V4l2Unusable { device: PathBuf, reason: String },
}

/// One camera frame.
#[derive(Debug, Clone)]
pub struct CameraFrame {
    /// The sender's frame number.
    pub sequence: u32,
    /// Capture time, microseconds (simulation time for `sitl`'s stream; for `dir:`, the index
    /// times the period).
    pub timestamp_us: u64,
    pub image: GrayImage,
    /// When the frame was complete here (wall clock): the start of its latency.
    pub received_at: Instant,
}

/// What a source has seen so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CameraStats {
    /// Frames complete (received whole, or read from a file).
    pub frames: u64,
    /// Complete frames replaced by a newer one before they were taken, plus frames that never
    /// completed.
    pub dropped: u64,
    /// Datagrams or files that could not be decoded.
    pub malformed: u64,
}

struct UdpShared {
    reassembler: Mutex<Reassembler>,
    /// Wall time each completed frame arrived, by sequence (only the newest matters).
    completed_at: Mutex<Option<(u32, Instant)>>,
    ready: Condvar,
}

/// The camera socket's receive buffer, bytes: a 640x480 frame is ~300 kB of datagrams sent in
/// one burst, more than Linux's default buffer (212 kB) holds while the receive thread waits
/// for a core, so whole frames would drop. 4 MiB is about a dozen frames.
pub const RECEIVE_BUFFER_BYTES: usize = 4 << 20;

/// Asks for [`RECEIVE_BUFFER_BYTES`] of SO_RCVBUF; the size the kernel granted (Linux reports
/// twice the usable bytes, capped by net.core.rmem_max).
fn enlarge_receive_buffer(socket: &UdpSocket) -> std::io::Result<usize> {
    use std::os::fd::AsRawFd;
    let fd = socket.as_raw_fd();
    let wanted = libc::c_int::try_from(RECEIVE_BUFFER_BYTES).unwrap_or(libc::c_int::MAX);
    let size = std::mem::size_of::<libc::c_int>() as libc::socklen_t;
    // SAFETY: `fd` is the open socket `socket` owns for the whole call; the option value is a
    // c_int and `size` is its size.
    let rc = unsafe {
        libc::setsockopt(
            fd,
            libc::SOL_SOCKET,
            libc::SO_RCVBUF,
            (&wanted as *const libc::c_int).cast(),
            size,
        )
    };
    if rc != 0 {
        return Err(std::io::Error::last_os_error());
    }
    let mut granted: libc::c_int = 0;
    let mut len = size;
    // SAFETY: as above; `granted` and `len` are valid for writes of the sizes given.
    let rc = unsafe {
        libc::getsockopt(
            fd,
            libc::SOL_SOCKET,
            libc::SO_RCVBUF,
            (&mut granted as *mut libc::c_int).cast(),
            &mut len,
        )
    };
    if rc != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(usize::try_from(granted).unwrap_or(0))
}

/// The LVSF stream.
pub struct UdpSource {
    shared: Arc<UdpShared>,
    _receiver: Worker,
}

impl UdpSource {
    fn bind(addr: &str) -> Result<Self, CameraError> {
        let bind_error = |source| CameraError::Bind {
            addr: addr.to_string(),
            source,
        };
        let socket = UdpSocket::bind(addr).map_err(bind_error)?;
        socket
            .set_read_timeout(Some(Duration::from_millis(100)))
            .map_err(bind_error)?;
        let buffer_bytes = enlarge_receive_buffer(&socket).map_err(bind_error)?;
        if buffer_bytes < RECEIVE_BUFFER_BYTES {
            tracing::warn!(
                buffer_bytes,
                wanted = RECEIVE_BUFFER_BYTES,
                "camera: the kernel caps the receive buffer (net.core.rmem_max): large frames may drop"
            );
        }
        let shared = Arc::new(UdpShared {
            reassembler: Mutex::new(Reassembler::default()),
            completed_at: Mutex::new(None),
            ready: Condvar::new(),
        });
        let s = Arc::clone(&shared);
        let receiver = Worker::spawn("camera-rx", move |stop| {
            let mut buf = vec![0u8; 65_536];
            while !stop.load(Ordering::Relaxed) {
                let n = match socket.recv(&mut buf) {
                    Ok(n) => n,
                    Err(e)
                        if matches!(
                            e.kind(),
                            std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                        ) =>
                    {
                        continue
                    }
                    Err(e) => {
                        tracing::error!(error = %e, "camera socket failed");
                        return;
                    }
                };
                let pushed = s
                    .reassembler
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .push(&buf[..n]);
                if let Pushed::Completed(sequence) = pushed {
                    *s.completed_at.lock().unwrap_or_else(|e| e.into_inner()) =
                        Some((sequence, Instant::now()));
                    s.ready.notify_all();
                }
            }
        })
        .map_err(bind_error)?;
        tracing::info!(%addr, "camera: receiving the LVSF stream");
        Ok(Self {
            shared,
            _receiver: receiver,
        })
    }

    fn take(&self) -> Option<CameraFrame> {
        let frame = self
            .shared
            .reassembler
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .take_latest()?;
        let received_at = match *self
            .shared
            .completed_at
            .lock()
            .unwrap_or_else(|e| e.into_inner())
        {
            Some((sequence, at)) if sequence == frame.meta.sequence => at,
            _ => Instant::now(),
        };
        // GRAY8 is the only format; its bytes are the image's (checked by the reassembler).
        debug_assert_eq!(frame.meta.pixel_format, PixelFormat::Gray8);
        let image = GrayImage::from_raw(
            u32::from(frame.meta.width_px),
            u32::from(frame.meta.height_px),
            frame.pixels,
        )?;
        Some(CameraFrame {
            sequence: frame.meta.sequence,
            timestamp_us: frame.meta.timestamp_us,
            image,
            received_at,
        })
    }

    fn next_frame(&self, timeout: Duration) -> Option<CameraFrame> {
        if let Some(f) = self.take() {
            return Some(f);
        }
        let guard = self
            .shared
            .completed_at
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        drop(self.shared.ready.wait_timeout(guard, timeout));
        self.take()
    }

    fn stats(&self) -> CameraStats {
        let s: ReassemblerStats = self
            .shared
            .reassembler
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .stats();
        CameraStats {
            frames: s.completed,
            dropped: s.superseded + s.dropped_incomplete,
            malformed: s.malformed,
        }
    }
}

/// Images of a folder, one per period of the wall clock.
pub struct DirSource {
    paths: Vec<PathBuf>,
    next: usize,
    period: Duration,
    due: Option<Instant>,
    stats: CameraStats,
}

fn is_image(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
}

impl DirSource {
    fn open(dir: &Path, rate_hz: f64) -> Result<Self, CameraError> {
        let dir_error = |source| CameraError::Dir {
            path: dir.to_path_buf(),
            source,
        };
        let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
            .map_err(dir_error)?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| is_image(p))
            .collect();
        if paths.is_empty() {
            return Err(CameraError::EmptyDir(dir.to_path_buf()));
        }
        paths.sort();
        tracing::info!(dir = %dir.display(), images = paths.len(), rate_hz, "camera: replaying a folder");
        Ok(Self {
            paths,
            next: 0,
            period: Duration::from_secs_f64(1.0 / rate_hz),
            due: None,
            stats: CameraStats::default(),
        })
    }

    fn next_frame(&mut self, timeout: Duration) -> Result<Option<CameraFrame>, CameraError> {
        let Some(path) = self.paths.get(self.next) else {
            return Ok(None);
        };
        let due = *self.due.get_or_insert_with(Instant::now);
        let now = Instant::now();
        if due > now {
            if due - now > timeout {
                std::thread::sleep(timeout);
                return Ok(None);
            }
            std::thread::sleep(due - now);
        }
        let image = image::open(path)
            .map_err(|e| CameraError::Image {
                path: path.clone(),
                reason: e.to_string(),
            })?
            .to_luma8();
        let index = self.next as u64;
        self.next += 1;
        self.due = Some(due + self.period);
        self.stats.frames += 1;
        Ok(Some(CameraFrame {
            sequence: index as u32,
            timestamp_us: index * self.period.as_micros() as u64,
            image,
            received_at: Instant::now(),
        }))
    }
}

/// A camera.
pub enum CameraSource {
    Udp(UdpSource),
    Dir(DirSource),
    V4l2(V4l2Source),
}

impl CameraSource {
    /// Opens a source from its string; `rate_hz` paces a `dir:` replay and is asked of a V4L2
    /// device, as is `size_px` (the policy's frame size).
    pub fn open(spec: &str, rate_hz: f64, size_px: (u32, u32)) -> Result<Self, CameraError> {
        let unknown = || CameraError::UnknownSource(spec.to_string());
        let (scheme, rest) = spec.split_once(':').ok_or_else(unknown)?;
        match scheme {
            "udp" if rest.rsplit_once(':').is_some() => Ok(Self::Udp(UdpSource::bind(rest)?)),
            "dir" if !rest.is_empty() => Ok(Self::Dir(DirSource::open(Path::new(rest), rate_hz)?)),
            "v4l2" if !rest.is_empty() => Ok(Self::V4l2(V4l2Source::open(
                Path::new(rest),
                rate_hz,
                size_px,
            )?)),
            _ => Err(unknown()),
        }
    }

    /// The newest frame not yet taken, waiting at most `timeout` for one; None if none came
    /// (or a replay has ended: see [`CameraSource::is_finished`]).
    pub fn next_frame(&mut self, timeout: Duration) -> Result<Option<CameraFrame>, CameraError> {
        match self {
            Self::Udp(s) => Ok(s.next_frame(timeout)),
            Self::Dir(s) => s.next_frame(timeout),
            Self::V4l2(s) => Ok(s.next_frame(timeout)),
        }
    }

    /// A replay that has shown its last image.
    pub fn is_finished(&self) -> bool {
        match self {
            Self::Udp(_) | Self::V4l2(_) => false,
            Self::Dir(s) => s.next >= s.paths.len(),
        }
    }

    pub fn stats(&self) -> CameraStats {
        match self {
            Self::Udp(s) => s.stats(),
            Self::Dir(s) => s.stats,
            Self::V4l2(s) => s.stats(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavwire::lvsf::{encode, FrameMeta};

    const SIZE: (u32, u32) = (640, 480);

    #[test]
    fn bad_source_strings_are_clear_errors() {
        for spec in ["", "udp", "udp:5600", "file:/x", "dir:", "v4l2:"] {
            assert!(
                matches!(
                    CameraSource::open(spec, 10.0, SIZE),
                    Err(CameraError::UnknownSource(_))
                ),
                "{spec}"
            );
        }
        let e = CameraSource::open("v4l2:/dev/null", 10.0, SIZE)
            .err()
            .unwrap();
        assert!(e.to_string().contains("not a V4L2 device"), "{e}");
        let e = CameraSource::open("dir:/no/such/folder", 10.0, SIZE)
            .err()
            .unwrap();
        assert!(matches!(e, CameraError::Dir { .. }), "{e}");
    }

    #[test]
    fn the_udp_source_keeps_only_the_newest_complete_frame() {
        let probe = UdpSocket::bind("127.0.0.1:0").unwrap();
        let addr = probe.local_addr().unwrap();
        drop(probe);
        let mut source = CameraSource::open(&format!("udp:{addr}"), 10.0, SIZE).unwrap();
        let sender = UdpSocket::bind("127.0.0.1:0").unwrap();
        let mut datagram = Vec::new();
        for sequence in 0..3u32 {
            let pixels = vec![sequence as u8 * 50; 64 * 48];
            let meta = FrameMeta {
                sequence,
                timestamp_us: u64::from(sequence) * 33_333,
                width_px: 64,
                height_px: 48,
                pixel_format: PixelFormat::Gray8,
            };
            let mut fragments = encode(&meta, &pixels, 1000).unwrap();
            while fragments.next_into(&mut datagram) {
                sender.send_to(&datagram, addr).unwrap();
            }
        }
        std::thread::sleep(Duration::from_millis(200));
        let frame = source
            .next_frame(Duration::from_secs(1))
            .unwrap()
            .expect("a frame");
        assert_eq!(frame.sequence, 2, "the newest");
        assert_eq!(frame.timestamp_us, 66_666);
        assert_eq!(frame.image.dimensions(), (64, 48));
        assert!(frame.image.pixels().all(|p| p.0[0] == 100));
        assert!(source
            .next_frame(Duration::from_millis(50))
            .unwrap()
            .is_none());
        let stats = source.stats();
        assert_eq!((stats.frames, stats.dropped), (3, 2));
    }

    #[test]
    fn a_folder_replays_in_name_order() {
        let dir = std::env::temp_dir().join(format!("companion-dir-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for (name, level) in [
            ("frame_000002.png", 2u8),
            ("frame_000001.png", 1),
            ("notes.txt", 0),
        ] {
            let path = dir.join(name);
            if name.ends_with(".png") {
                GrayImage::from_pixel(8, 6, image::Luma([level]))
                    .save(&path)
                    .unwrap();
            } else {
                std::fs::write(&path, "not an image").unwrap();
            }
        }
        let mut source =
            CameraSource::open(&format!("dir:{}", dir.display()), 100.0, SIZE).unwrap();
        let a = source.next_frame(Duration::from_secs(1)).unwrap().unwrap();
        let b = source.next_frame(Duration::from_secs(1)).unwrap().unwrap();
        assert_eq!(
            (a.image.get_pixel(0, 0).0[0], b.image.get_pixel(0, 0).0[0]),
            (1, 2)
        );
        assert_eq!((a.timestamp_us, b.timestamp_us), (0, 10_000));
        assert!(source.is_finished());
        assert!(source
            .next_frame(Duration::from_millis(10))
            .unwrap()
            .is_none());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
