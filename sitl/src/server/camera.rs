//! The camera stream: `sitl`'s downward camera rendered at its rate in simulated time and sent
//! as LVSF datagrams (`mavwire::lvsf`), with its seeded faults (drops, freezes) and counters.

use std::net::{Ipv4Addr, Ipv6Addr, SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};

use anyhow::Context;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::camera::{Camera, CameraParams};
use crate::world::World;

/// The downward camera and where its frames go.
#[derive(Debug, Clone)]
pub struct CameraConfig {
    /// The camera and its sensor.
    pub params: CameraParams,
    /// Where every frame is sent, as `mavwire::lvsf` datagrams (default 127.0.0.1:5600+instance).
    pub addr: SocketAddr,
    /// Payload bytes per datagram (default 1400, within an Ethernet MTU).
    pub fragment_bytes: usize,
    /// The marker image (PNG or JPEG, shown as `lvs::marker::MARKER_SIDE_M` square); None: the
    /// shipped marker (`lvs::marker::generate`, which `models/marker.png` is).
    pub marker: Option<PathBuf>,
    /// Also write every frame to this directory as `frame_<sequence>.png`.
    pub save_frames: Option<PathBuf>,
    /// A real lens to render through (its image size must be `params`'); None: the pinhole.
    pub lens: Option<lvs::lens::Calibration>,
    /// Dropped and frozen frames.
    pub faults: CameraFaults,
}

/// Faults of the camera stream, in simulated time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraFaults {
    /// Each fresh frame is dropped whole with this probability: rendered and numbered (the
    /// receiver sees a sequence gap) but not sent.
    pub drop_probability: f64,
    /// How long the camera freezes, simulated seconds (0: never). A frozen camera keeps sending
    /// at its rate, but always the last frame again, with the same sequence number, timestamp
    /// and pixels, so a receiver can tell a stale frame from a fresh one.
    pub freeze_s: f64,
    /// In every episode the freeze starts this long (simulated seconds) after the UGV starts.
    pub freeze_after_ugv_start_s: f64,
    /// Seeds the drop draws.
    pub seed: u64,
}

impl Default for CameraFaults {
    fn default() -> Self {
        Self {
            drop_probability: 0.0,
            freeze_s: 0.0,
            freeze_after_ugv_start_s: 1.0,
            seed: 0,
        }
    }
}

/// What the camera stream rendered, dropped and resent.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct CameraStats {
    /// Fresh frames rendered (each got a new sequence number).
    pub frames: u64,
    /// Fresh frames dropped by `drop_probability`.
    pub dropped: u64,
    /// Frozen resends of the last frame.
    pub frozen: u64,
    /// Frames of which not every datagram could be sent (no receiver, a full buffer).
    pub not_sent: u64,
}

impl CameraStats {
    /// The counts since `earlier`, a snapshot of the same stream.
    pub fn since(&self, earlier: &Self) -> Self {
        Self {
            frames: self.frames - earlier.frames,
            dropped: self.dropped - earlier.dropped,
            frozen: self.frozen - earlier.frozen,
            not_sent: self.not_sent - earlier.not_sent,
        }
    }
}

impl CameraConfig {
    /// The default camera of PX4 SITL instance `instance`: frames to 127.0.0.1:5600+instance.
    pub fn for_instance(instance: u16) -> Self {
        Self {
            params: CameraParams::default(),
            addr: SocketAddr::from((Ipv4Addr::LOCALHOST, 5600u16.saturating_add(instance))),
            fragment_bytes: mavwire::lvsf::DEFAULT_FRAGMENT_BYTES,
            marker: None,
            save_frames: None,
            lens: None,
            faults: CameraFaults::default(),
        }
    }
}

/// A frame due this little after the current boot time counts as due: boot time adds up
/// physics steps in floating point.
const DUE_TOLERANCE_S: f64 = 1e-9;

/// The shipped marker is drawn at 1 mm per pixel (`models/marker.png`).
const SHIPPED_MARKER_PX: u32 = 600;

/// Renders the camera at its rate in simulation time and sends each frame, fragmented, over
/// UDP. Sending never blocks and never fails the run: with no receiver, or a full socket
/// buffer, frames are dropped (and counted).
pub(super) struct CameraStream {
    camera: Camera,
    image: image::GrayImage,
    socket: UdpSocket,
    addr: SocketAddr,
    fragment_bytes: usize,
    save_frames: Option<PathBuf>,
    period_s: f64,
    /// The next frame is due at boot time `due_index * period_s`.
    due_index: u64,
    sequence: u32,
    datagram: Vec<u8>,
    faults: CameraFaults,
    rng: ChaCha8Rng,
    /// The last fresh frame's header, resent while frozen.
    last_meta: Option<mavwire::lvsf::FrameMeta>,
    /// The episode and boot time at which its UGV started.
    ugv_started: Option<(u64, f64)>,
    pub(super) stats: CameraStats,
}

impl CameraStream {
    pub(super) fn open(cfg: &CameraConfig, seed: u64) -> anyhow::Result<Self> {
        let marker = match &cfg.marker {
            Some(path) => image::open(path)
                .with_context(|| format!("cannot read the marker image {}", path.display()))?
                .into_luma8(),
            None => lvs::marker::generate(SHIPPED_MARKER_PX),
        };
        let mut camera =
            Camera::new(cfg.params, marker, lvs::marker::MARKER_SIDE_M, seed).context("camera")?;
        if let Some(lens) = cfg.lens {
            camera = camera.with_lens(lens).context("camera")?;
        }
        if let Some(dir) = &cfg.save_frames {
            std::fs::create_dir_all(dir).with_context(|| {
                format!(
                    "cannot create the --save-frames directory {}",
                    dir.display()
                )
            })?;
        }
        let local = match cfg.addr {
            SocketAddr::V4(_) => SocketAddr::from((Ipv4Addr::UNSPECIFIED, 0)),
            SocketAddr::V6(_) => SocketAddr::from((Ipv6Addr::UNSPECIFIED, 0)),
        };
        let socket = UdpSocket::bind(local).context("cannot open the camera's UDP socket")?;
        socket.set_nonblocking(true)?;
        // Refuses a fragment size the format cannot carry before the first frame.
        let image = image::GrayImage::new(cfg.params.width_px, cfg.params.height_px);
        let meta = frame_meta(&image, 0, 0);
        mavwire::lvsf::encode(&meta, image.as_raw(), cfg.fragment_bytes)
            .context("--camera-fragment-bytes")?;
        tracing::info!(
            addr = %cfg.addr,
            width_px = cfg.params.width_px,
            height_px = cfg.params.height_px,
            fov_deg = cfg.lens.map_or(cfg.params.fov_deg, |l| l.horizontal_fov_deg()),
            lens = cfg.lens.map_or("pinhole", |l| l.distortion.name()),
            rate_hz = cfg.params.rate_hz,
            noise_std = cfg.params.noise_std,
            blur_radius_px = cfg.params.blur_radius_px,
            exposure_gain = cfg.params.exposure_gain,
            fragment_bytes = cfg.fragment_bytes,
            marker = %cfg.marker.as_deref().map_or("built-in".into(), |p| p.display().to_string()),
            save_frames = ?cfg.save_frames,
            faults = ?cfg.faults,
            "camera streaming"
        );
        Ok(Self {
            image,
            camera,
            socket,
            addr: cfg.addr,
            fragment_bytes: cfg.fragment_bytes,
            save_frames: cfg.save_frames.clone(),
            period_s: 1.0 / cfg.params.rate_hz,
            due_index: 0,
            sequence: 0,
            datagram: Vec::new(),
            faults: cfg.faults,
            rng: ChaCha8Rng::seed_from_u64(cfg.faults.seed),
            last_meta: None,
            ugv_started: None,
            stats: CameraStats::default(),
        })
    }

    /// Whether the camera is frozen at boot time `boot_s` of episode `episode`.
    pub(super) fn frozen(&mut self, world: &World, episode: u64, boot_s: f64) -> bool {
        if self.faults.freeze_s <= 0.0 {
            return false;
        }
        if self.ugv_started.is_none_or(|(e, _)| e != episode) {
            self.ugv_started = world.ugv_started().then_some((episode, boot_s));
        }
        let Some((_, started_s)) = self.ugv_started else {
            return false;
        };
        let start_s = started_s + self.faults.freeze_after_ugv_start_s;
        (start_s..start_s + self.faults.freeze_s).contains(&boot_s)
    }

    /// Renders, sends (and saves) a frame of `world` (in episode `episode`) if one is due at boot
    /// time `boot_s`; frozen, sends the last frame again. Fails only if a frame cannot be saved.
    pub(super) fn tick(&mut self, world: &World, episode: u64, boot_s: f64) -> anyhow::Result<()> {
        // Due times stay on the rate's grid; a frame is rendered at the first physics step at
        // or after its due time (within rounding: boot time is a sum of physics steps).
        let due = |index: u64| index as f64 * self.period_s - DUE_TOLERANCE_S;
        if boot_s < due(self.due_index) {
            return Ok(());
        }
        while due(self.due_index) <= boot_s {
            self.due_index += 1;
        }
        let frozen = self.frozen(world, episode, boot_s);
        if let (true, Some(meta)) = (frozen, self.last_meta) {
            self.stats.frozen += 1;
            return self.send(&meta);
        }
        self.camera.render(world, &mut self.image);
        let meta = frame_meta(&self.image, self.sequence, (boot_s * 1e6).round() as u64);
        self.last_meta = Some(meta);
        self.stats.frames += 1;
        if self.faults.drop_probability > 0.0
            && self.rng.random::<f64>() < self.faults.drop_probability
        {
            self.stats.dropped += 1;
        } else {
            self.send(&meta)?;
        }
        if let Some(dir) = &self.save_frames {
            let path = dir.join(format!("frame_{:06}.png", self.sequence));
            save_png(&self.image, &path)?;
        }
        self.sequence = self.sequence.wrapping_add(1);
        Ok(())
    }

    /// Sends the current image as frame `meta`, fragmented.
    fn send(&mut self, meta: &mavwire::lvsf::FrameMeta) -> anyhow::Result<()> {
        let mut fragments = mavwire::lvsf::encode(meta, self.image.as_raw(), self.fragment_bytes)
            .context("camera frame")?;
        while fragments.next_into(&mut self.datagram) {
            if let Err(e) = self.socket.send_to(&self.datagram, self.addr) {
                // No receiver, a full buffer or a down interface: the frame is lost, the
                // simulation goes on.
                if self.stats.not_sent == 0 {
                    tracing::debug!(error = %e, addr = %self.addr, "camera frame not sent");
                }
                self.stats.not_sent += 1;
                break;
            }
        }
        Ok(())
    }
}

fn frame_meta(
    image: &image::GrayImage,
    sequence: u32,
    timestamp_us: u64,
) -> mavwire::lvsf::FrameMeta {
    mavwire::lvsf::FrameMeta {
        sequence,
        timestamp_us,
        // At most 4096 (CameraParams::validate); larger would fail to encode, not wrap.
        width_px: image.width().min(u32::from(u16::MAX)) as u16,
        height_px: image.height().min(u32::from(u16::MAX)) as u16,
        pixel_format: mavwire::lvsf::PixelFormat::Gray8,
    }
}

fn save_png(image: &image::GrayImage, path: &Path) -> anyhow::Result<()> {
    image
        .save_with_format(path, image::ImageFormat::Png)
        .with_context(|| format!("cannot write {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::{Scenario, TrajectorySetpoint, WorldParams};
    use mavwire::lvsf::{Pushed, Reassembler};

    fn small_camera(addr: SocketAddr, save_frames: Option<PathBuf>) -> CameraConfig {
        CameraConfig {
            params: CameraParams {
                width_px: 64,
                height_px: 48,
                rate_hz: 25.0,
                ..CameraParams::default()
            },
            addr,
            fragment_bytes: 1000,
            marker: None,
            save_frames,
            lens: None,
            faults: CameraFaults::default(),
        }
    }

    /// Flies `seconds` of hover at 4 ms steps, ticking the stream after each.
    fn run(stream: &mut CameraStream, seconds: f64, mut after_tick: impl FnMut()) {
        let spec = Scenario::a().sample(0);
        let params = WorldParams::default();
        let mut world = World::new(&spec, &params, 0);
        let dt_s = params.integration.dt_s;
        let climb = TrajectorySetpoint::hold_position(nalgebra::Vector3::new(0.0, 0.0, -2.0), 0.0);
        let mut boot_s = 0.0;
        for _ in 0..(seconds / dt_s).round() as usize {
            world.step(&climb, true, dt_s);
            boot_s += dt_s;
            stream.tick(&world, 0, boot_s).expect("tick");
            after_tick();
        }
    }

    #[test]
    fn the_stream_sends_whole_frames_at_the_rate_in_simulated_time() {
        let receiver = UdpSocket::bind("127.0.0.1:0").expect("bind");
        receiver.set_nonblocking(true).expect("nonblocking");
        let addr = receiver.local_addr().expect("addr");
        let mut stream = CameraStream::open(&small_camera(addr, None), 0).expect("open");
        let mut reassembler = Reassembler::default();
        let mut frames = Vec::new();
        let mut buf = vec![0u8; 65_536];
        run(&mut stream, 1.0, || {
            while let Ok(n) = receiver.recv(&mut buf) {
                if let Pushed::Completed(_) = reassembler.push(&buf[..n]) {
                    frames.push(reassembler.take_latest().expect("completed"));
                }
            }
        });
        assert_eq!(reassembler.stats().malformed, 0);
        assert_eq!(frames.len(), 26, "due at 0, 0.04, ..., 1.0 s");
        for (k, frame) in frames.iter().enumerate() {
            assert_eq!(frame.meta.sequence, k as u32);
            assert_eq!((frame.meta.width_px, frame.meta.height_px), (64, 48));
            // Due at k / 25 s, rendered at the first 4 ms step at or after it.
            let due_us = k as f64 * 40_000.0;
            let late_us = frame.meta.timestamp_us as f64 - due_us;
            assert!(
                (0.0..4_000.5).contains(&late_us),
                "frame {k}: {late_us} us late"
            );
        }
        assert_eq!(stream.stats.not_sent, 0);
    }

    #[test]
    fn camera_drops_are_seeded_and_leave_sequence_gaps() {
        let received = |seed| {
            let receiver = UdpSocket::bind("127.0.0.1:0").expect("bind");
            receiver.set_nonblocking(true).expect("nonblocking");
            let mut cfg = small_camera(receiver.local_addr().expect("addr"), None);
            cfg.faults.drop_probability = 0.5;
            cfg.faults.seed = seed;
            let mut stream = CameraStream::open(&cfg, 0).expect("open");
            let mut reassembler = Reassembler::default();
            let mut sequences = Vec::new();
            let mut buf = vec![0u8; 65_536];
            run(&mut stream, 2.0, || {
                while let Ok(n) = receiver.recv(&mut buf) {
                    if let Pushed::Completed(sequence) = reassembler.push(&buf[..n]) {
                        sequences.push(sequence);
                    }
                }
            });
            let stats = stream.stats;
            assert_eq!(stats.frames, 51);
            assert_eq!(sequences.len() as u64, stats.frames - stats.dropped);
            sequences
        };
        let a = received(4);
        assert_eq!(a, received(4), "same seed, same drops");
        assert_ne!(a, received(5));
        assert!(
            (15..=36).contains(&a.len()),
            "{} of 51 frames sent",
            a.len()
        );
    }

    #[test]
    fn no_receiver_is_fine_and_frames_are_saved() {
        let dir = std::env::temp_dir().join(format!("sitl-frames-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        // A port nobody listens on.
        let closed = UdpSocket::bind("127.0.0.1:0")
            .expect("bind")
            .local_addr()
            .expect("addr");
        let mut stream =
            CameraStream::open(&small_camera(closed, Some(dir.join("a"))), 0).expect("open");
        run(&mut stream, 0.2, || {});
        assert_eq!(stream.sequence, 6, "due at 0, 0.04, ..., 0.2 s");
        assert_eq!(stream.stats.frames, 6);
        for k in 0..6 {
            let saved =
                image::open(dir.join("a").join(format!("frame_{k:06}.png"))).expect("a PNG");
            assert_eq!((saved.width(), saved.height()), (64, 48));
            assert_eq!(saved.color(), image::ColorType::L8);
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_bad_camera_config_fails_at_open() {
        let addr = SocketAddr::from((Ipv4Addr::LOCALHOST, 9));
        let mut cfg = small_camera(addr, None);
        cfg.fragment_bytes = 0;
        assert!(CameraStream::open(&cfg, 0).is_err());
        cfg.fragment_bytes = 1; // 3072 fragments: fine
        assert!(CameraStream::open(&cfg, 0).is_ok());
        cfg.params.width_px = 320;
        cfg.params.height_px = 240; // 76,800 fragments of 1 byte: too many
        assert!(CameraStream::open(&cfg, 0).is_err());
        let mut cfg = small_camera(addr, None);
        cfg.marker = Some(PathBuf::from("/nonexistent/marker.png"));
        let error = CameraStream::open(&cfg, 0).err().expect("no such marker");
        assert!(format!("{error:#}").contains("cannot read the marker image"));
    }
}
