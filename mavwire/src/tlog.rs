//! Telemetry logs (tlogs) of the frames a link sends and receives.

use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::Path;

/// A telemetry log: each frame prefixed by its 64-bit big-endian Unix time in microseconds, as
/// pymavlink's and QGroundControl's tlog readers expect.
pub struct Tlog {
    out: BufWriter<File>,
}

impl Tlog {
    pub fn create(path: &Path) -> io::Result<Self> {
        Ok(Self {
            out: BufWriter::new(File::create(path)?),
        })
    }

    pub fn write(&mut self, unix_us: u64, frame: &[u8]) -> io::Result<()> {
        self.out.write_all(&unix_us.to_be_bytes())?;
        self.out.write_all(frame)
    }

    pub fn flush(&mut self) -> io::Result<()> {
        self.out.flush()
    }
}
