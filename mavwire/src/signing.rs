//! MAVLink 2 message signing (<https://mavlink.io/en/guide/message_signing.html>) for one link:
//! the 32-byte secret (from a key file or a passphrase, [`SigningArgs`] being the command-line
//! flags both binaries take), signing what the link sends and checking what it receives. The SHA-256
//! signature itself is rust-mavlink's (`MAVLinkV2MessageRaw::calculate_signature`); this module
//! owns the timestamps and the verdicts, so each kind of rejection is counted. No clock: the
//! caller passes the Unix time.
//!
//! Rules (the spec's and pymavlink's):
//! - A signed frame is accepted if its signature matches and its timestamp is newer than the
//!   last accepted one of its stream `(link id, system id, component id)`; a stream seen for the
//!   first time is accepted unless its timestamp is more than one minute behind the local
//!   timestamp. Only accepted frames create or advance a stream, so a stranger cannot fill the
//!   stream table.
//! - The local timestamp (10 µs units since 2015-01-01) is the maximum of the clock, the newest
//!   accepted timestamp and the last one sent plus one: it strictly increases per frame sent.
//! - Unsigned frames (and every MAVLink 1 frame) are accepted only when signing is not required.

use std::collections::HashMap;
use std::fmt;
use std::path::{Path, PathBuf};

use mavlink::dialects::common::MavMessage;
use mavlink::{MAVLinkMessageRaw, MAVLinkV2MessageRaw, MavHeader};
use serde::Serialize;
use sha2::{Digest, Sha256};
use thiserror::Error;

/// Bytes of a signing secret.
pub const KEY_BYTES: usize = 32;
/// The signing epoch, 2015-01-01T00:00:00Z, as Unix seconds.
const EPOCH_UNIX_S: u64 = 1_420_070_400;
/// A new stream may start at most this far behind the local timestamp: one minute in 10 µs units.
const NEW_STREAM_MAX_AGE: u64 = 6_000_000;
/// MAVLink 2 incompatibility flag: the frame carries a signature.
pub const IFLAG_SIGNED: u8 = 0x01;

/// Why a key could not be read.
#[derive(Debug, Error)]
pub enum SigningError {
    #[error("cannot read the signing key file {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("the signing key file {path} must hold the 32-byte secret as 64 hex digits, {why}")]
    Format { path: PathBuf, why: String },
}

/// A 32-byte signing secret. Its `Debug` does not show it (the config is logged at start).
#[derive(Clone, PartialEq, Eq)]
pub struct SigningKey([u8; KEY_BYTES]);

impl fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("SigningKey(<secret>)")
    }
}

impl SigningKey {
    pub fn from_bytes(bytes: [u8; KEY_BYTES]) -> Self {
        Self(bytes)
    }

    /// The key MAVProxy's `signing setup PASSPHRASE` makes: SHA-256 of the passphrase's bytes
    /// (MAVProxy encodes it as ASCII; UTF-8 is the same for ASCII text).
    pub fn from_passphrase(passphrase: &str) -> Self {
        Self(Sha256::digest(passphrase.as_bytes()).into())
    }

    /// 64 hex digits (either case), surrounding whitespace ignored.
    pub fn from_hex(text: &str) -> Result<Self, String> {
        let text = text.trim();
        if text.len() != 2 * KEY_BYTES || !text.is_ascii() {
            return Err(format!("found {} characters", text.chars().count()));
        }
        let mut key = [0u8; KEY_BYTES];
        for (i, byte) in key.iter_mut().enumerate() {
            let pair = &text[2 * i..2 * i + 2];
            *byte = u8::from_str_radix(pair, 16)
                .map_err(|_| format!("{pair:?} at offset {} is not hex", 2 * i))?;
        }
        Ok(Self(key))
    }

    /// Reads a key file: 64 hex digits.
    pub fn load(path: &Path) -> Result<Self, SigningError> {
        let text = std::fs::read_to_string(path).map_err(|source| SigningError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::from_hex(&text).map_err(|why| SigningError::Format {
            path: path.to_owned(),
            why,
        })
    }
}

/// The key flags of `sitl` and `companion`: `--signing-key FILE | --signing-passphrase TEXT`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct SigningArgs {
    /// MAVLink 2 signing: FILE holds the 32-byte secret as 64 hex digits.
    #[arg(long, value_name = "FILE", conflicts_with = "signing_passphrase")]
    pub signing_key: Option<PathBuf>,
    /// MAVLink 2 signing with key = SHA-256 of TEXT, as MAVProxy's `signing setup TEXT`.
    #[arg(long, value_name = "TEXT")]
    pub signing_passphrase: Option<String>,
}

impl SigningArgs {
    /// The key the flags give; None without either flag.
    pub fn key(&self) -> Result<Option<SigningKey>, SigningError> {
        match (&self.signing_key, &self.signing_passphrase) {
            (Some(path), _) => SigningKey::load(path).map(Some),
            (None, Some(text)) => Ok(Some(SigningKey::from_passphrase(text))),
            (None, None) => Ok(None),
        }
    }
}

/// A signing timestamp (10 µs units since 2015-01-01) from Unix microseconds.
pub fn timestamp_from_unix_us(unix_us: u64) -> u64 {
    unix_us.saturating_sub(EPOCH_UNIX_S * 1_000_000) / 10
}

/// What happened to one received frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Correctly signed and fresh.
    Accepted,
    /// Unsigned (or MAVLink 1), accepted because signing is not required.
    UnsignedAccepted,
    /// Unsigned (or MAVLink 1) while signing is required.
    UnsignedRejected,
    /// The signature does not match the key.
    BadSignature,
    /// Correctly signed, but its timestamp is not newer than its stream's last one, or a new
    /// stream starts more than a minute behind the local timestamp: a replay.
    Replayed,
}

impl Verdict {
    pub fn accepted(self) -> bool {
        matches!(self, Self::Accepted | Self::UnsignedAccepted)
    }
}

/// How many received frames got each verdict.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct SigningCounts {
    pub accepted: u64,
    pub unsigned_accepted: u64,
    pub unsigned_rejected: u64,
    pub bad_signature: u64,
    pub replayed: u64,
}

impl SigningCounts {
    fn count(&mut self, verdict: Verdict) {
        let counter = match verdict {
            Verdict::Accepted => &mut self.accepted,
            Verdict::UnsignedAccepted => &mut self.unsigned_accepted,
            Verdict::UnsignedRejected => &mut self.unsigned_rejected,
            Verdict::BadSignature => &mut self.bad_signature,
            Verdict::Replayed => &mut self.replayed,
        };
        *counter += 1;
    }

    /// Frames dropped for any signing reason.
    pub fn rejected(&self) -> u64 {
        self.unsigned_rejected + self.bad_signature + self.replayed
    }
}

/// Signing state of one link.
#[derive(Debug)]
pub struct Signer {
    key: SigningKey,
    link_id: u8,
    require_signed: bool,
    /// The local timestamp, 10 µs units since 2015-01-01.
    timestamp: u64,
    /// Last accepted timestamp per (link id, system id, component id).
    streams: HashMap<(u8, u32, u8), u64>,
    pub counts: SigningCounts,
}

impl Signer {
    /// Signs with `link_id`; with `require_signed`, unsigned frames are rejected.
    pub fn new(key: SigningKey, link_id: u8, require_signed: bool) -> Self {
        Self {
            key,
            link_id,
            require_signed,
            timestamp: 0,
            streams: HashMap::new(),
            counts: SigningCounts::default(),
        }
    }

    pub fn link_id(&self) -> u8 {
        self.link_id
    }

    /// Checks one received frame at Unix time `unix_us` and counts the verdict.
    pub fn check(&mut self, frame: &MAVLinkMessageRaw, unix_us: u64) -> Verdict {
        let verdict = match frame {
            MAVLinkMessageRaw::V2(f) if f.incompatibility_flags() & IFLAG_SIGNED != 0 => {
                self.check_signed(f, unix_us)
            }
            _ if self.require_signed => Verdict::UnsignedRejected,
            _ => Verdict::UnsignedAccepted,
        };
        self.counts.count(verdict);
        verdict
    }

    fn check_signed(&mut self, frame: &MAVLinkV2MessageRaw, unix_us: u64) -> Verdict {
        let mut expected = [0u8; 6];
        frame.calculate_signature(&self.key.0, &mut expected);
        if expected != frame.signature_value() {
            return Verdict::BadSignature;
        }
        self.timestamp = self.timestamp.max(timestamp_from_unix_us(unix_us));
        let stamp = frame.signature_timestamp();
        let stream = (
            frame.signature_link_id(),
            frame.system_id(),
            frame.component_id(),
        );
        let fresh = match self.streams.get(&stream) {
            Some(&last) => stamp > last,
            None => stamp + NEW_STREAM_MAX_AGE >= self.timestamp,
        };
        if !fresh {
            return Verdict::Replayed;
        }
        self.streams.insert(stream, stamp);
        self.timestamp = self.timestamp.max(stamp);
        Verdict::Accepted
    }

    /// `message` from `header` as a signed MAVLink 2 frame, at Unix time `unix_us`.
    pub fn sign(
        &mut self,
        header: MavHeader,
        message: &MavMessage,
        unix_us: u64,
    ) -> MAVLinkV2MessageRaw {
        self.timestamp = self.timestamp.max(timestamp_from_unix_us(unix_us));
        let mut frame = MAVLinkV2MessageRaw::new();
        frame.serialize_message_for_signing(header, message);
        *frame.signature_link_id_mut() = self.link_id;
        frame
            .signature_timestamp_bytes_mut()
            .copy_from_slice(&self.timestamp.to_le_bytes()[..6]);
        let mut signature = [0u8; 6];
        frame.calculate_signature(&self.key.0, &mut signature);
        frame.signature_value_mut().copy_from_slice(&signature);
        self.timestamp += 1;
        frame
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::HEARTBEAT_DATA;
    use mavlink::MavlinkReader;

    const T0_US: u64 = 1_800_000_000_000_000; // 2027

    fn key(byte: u8) -> SigningKey {
        SigningKey::from_bytes([byte; KEY_BYTES])
    }

    fn header(system_id: u32) -> MavHeader {
        MavHeader {
            system_id,
            component_id: 190,
            sequence: 0,
        }
    }

    fn heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA::DEFAULT)
    }

    fn raw(bytes: &[u8]) -> MAVLinkMessageRaw {
        MavlinkReader::new(bytes)
            .read_any_raw_message::<MavMessage>()
            .expect("one frame")
    }

    fn unsigned(system_id: u32) -> Vec<u8> {
        let mut f = MAVLinkV2MessageRaw::new();
        f.serialize_message(header(system_id), &heartbeat());
        f.raw_bytes().to_vec()
    }

    #[test]
    fn the_passphrase_key_is_sha256_of_the_text_as_mavproxy_makes_it() {
        // sha256(b"abc"), FIPS 180-2 appendix B.1.
        let expected = SigningKey::from_hex(
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad",
        )
        .expect("hex");
        assert_eq!(SigningKey::from_passphrase("abc"), expected);
    }

    #[test]
    fn key_files_need_exactly_64_hex_digits() {
        let hex = "00112233445566778899aabbccddeeffFFEEDDCCBBAA99887766554433221100";
        let k = SigningKey::from_hex(&format!("  {hex}\n")).expect("hex");
        assert_eq!(k.0[1], 0x11);
        assert_eq!(k.0[16], 0xFF);
        for bad in ["", &hex[..62], &format!("{hex}00"), &hex.replace('a', "g")] {
            assert!(SigningKey::from_hex(bad).is_err(), "{bad:?}");
        }
        assert!(SigningKey::from_hex(&"é".repeat(32)).is_err());
        let missing = SigningKey::load(Path::new("/nonexistent/key")).unwrap_err();
        assert!(missing
            .to_string()
            .contains("cannot read the signing key file"));
        assert_eq!(format!("{k:?}"), "SigningKey(<secret>)");
    }

    #[test]
    fn signed_frames_verify_and_carry_the_link_id_and_increasing_timestamps() {
        let mut sender = Signer::new(key(7), 3, false);
        let mut receiver = Signer::new(key(7), 0, true);
        let mut last = 0;
        for k in 0..5 {
            // The clock stands still: the timestamp still increases per frame.
            let f = sender.sign(header(255), &heartbeat(), T0_US);
            assert_eq!(f.signature_link_id(), 3);
            assert!(f.signature_timestamp() > last || k == 0);
            last = f.signature_timestamp();
            assert_eq!(
                receiver.check(&raw(f.raw_bytes()), T0_US),
                Verdict::Accepted
            );
        }
        assert_eq!(last, timestamp_from_unix_us(T0_US) + 4);
        assert_eq!(receiver.counts.accepted, 5);
    }

    #[test]
    fn unsigned_wrong_key_tampered_and_replayed_frames_are_rejected_and_counted() {
        let mut receiver = Signer::new(key(7), 0, true);
        let mut good = Signer::new(key(7), 1, false);
        let mut stranger = Signer::new(key(8), 1, false);
        assert_eq!(
            receiver.check(&raw(&unsigned(255)), T0_US),
            Verdict::UnsignedRejected
        );
        let wrong = stranger.sign(header(255), &heartbeat(), T0_US);
        assert_eq!(
            receiver.check(&raw(wrong.raw_bytes()), T0_US),
            Verdict::BadSignature
        );
        let first = good.sign(header(255), &heartbeat(), T0_US);
        let mut tampered = first.raw_bytes().to_vec();
        let n = tampered.len();
        tampered[n - 1] ^= 1; // the last signature byte
        assert_eq!(
            receiver.check(&raw(&tampered), T0_US),
            Verdict::BadSignature
        );
        assert_eq!(
            receiver.check(&raw(first.raw_bytes()), T0_US),
            Verdict::Accepted
        );
        assert_eq!(
            receiver.check(&raw(first.raw_bytes()), T0_US),
            Verdict::Replayed,
            "the same frame twice"
        );
        let second = good.sign(header(255), &heartbeat(), T0_US);
        assert_eq!(
            receiver.check(&raw(second.raw_bytes()), T0_US),
            Verdict::Accepted
        );
        assert_eq!(
            receiver.check(&raw(first.raw_bytes()), T0_US),
            Verdict::Replayed,
            "an older frame of the stream"
        );
        assert_eq!(
            receiver.counts,
            SigningCounts {
                accepted: 2,
                unsigned_accepted: 0,
                unsigned_rejected: 1,
                bad_signature: 2,
                replayed: 2,
            }
        );
        assert_eq!(receiver.counts.rejected(), 5);
    }

    #[test]
    fn a_new_stream_may_lag_a_minute_not_more_and_streams_are_separate() {
        let mut receiver = Signer::new(key(7), 0, true);
        let minute_us = 60_000_000;
        let mut old = Signer::new(key(7), 1, false);
        let recorded = old.sign(header(250), &heartbeat(), T0_US - minute_us - 10);
        let recent = old.sign(header(251), &heartbeat(), T0_US - minute_us + 10);
        assert_eq!(
            receiver.check(&raw(recorded.raw_bytes()), T0_US),
            Verdict::Replayed
        );
        assert_eq!(
            receiver.check(&raw(recent.raw_bytes()), T0_US),
            Verdict::Accepted,
            "another system id is another stream"
        );
        // The same system on another link id is another stream too.
        let mut other_link = Signer::new(key(7), 2, false);
        let f = other_link.sign(header(251), &heartbeat(), T0_US - minute_us + 5);
        assert_eq!(
            receiver.check(&raw(f.raw_bytes()), T0_US),
            Verdict::Accepted
        );
    }

    #[test]
    fn without_require_unsigned_frames_pass_but_bad_signatures_never_do() {
        let mut receiver = Signer::new(key(7), 0, false);
        assert_eq!(
            receiver.check(&raw(&unsigned(255)), T0_US),
            Verdict::UnsignedAccepted
        );
        let wrong = Signer::new(key(9), 1, false).sign(header(255), &heartbeat(), T0_US);
        assert_eq!(
            receiver.check(&raw(wrong.raw_bytes()), T0_US),
            Verdict::BadSignature
        );
        assert!(!Verdict::BadSignature.accepted() && Verdict::UnsignedAccepted.accepted());
    }
}
