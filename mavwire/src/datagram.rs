//! The MAVLink frames of one datagram (UDP carries whole frames, possibly several per datagram).

use mavlink::dialects::common::MavMessage;
use mavlink::{MAVLinkMessageRaw, MavHeader, MavlinkReader, Message};

/// Frames of one datagram, decoded, each with its raw frame; `malformed` counts bytes that were
/// no valid frame and frames that failed to decode.
#[derive(Default)]
pub struct Decoded {
    pub frames: Vec<(MavHeader, MavMessage, MAVLinkMessageRaw)>,
    pub malformed: usize,
}

/// Decodes every MAVLink 1 or 2 frame in one datagram. Never panics on any input.
pub fn decode(bytes: &[u8]) -> Decoded {
    let mut decoded = Decoded::default();
    let mut reader = MavlinkReader::new(bytes);
    // Stops at the end of the datagram (an I/O error from the slice).
    while let Ok(raw) = reader.read_any_raw_message::<MavMessage>() {
        let header = MavHeader {
            system_id: raw.system_id(),
            component_id: raw.component_id(),
            sequence: raw.sequence(),
        };
        match MavMessage::parse(raw.version(), raw.message_id(), raw.payload()) {
            Ok(message) => decoded.frames.push((header, message, raw)),
            Err(_) => decoded.malformed += 1,
        }
    }
    if decoded.frames.is_empty() && decoded.malformed == 0 && !bytes.is_empty() {
        decoded.malformed += 1;
    }
    decoded
}

#[cfg(test)]
#[allow(deprecated)] // PING: what PX4 speaks
mod tests {
    use super::*;
    use mavlink::dialects::common::{HEARTBEAT_DATA, PING_DATA};
    use mavlink::MavlinkVersion;
    /// `message` from (255, 190) with `sequence`, as MAVLink `version` writes it.
    fn frame(version: MavlinkVersion, sequence: u8, message: &MavMessage) -> Vec<u8> {
        let header = MavHeader {
            system_id: 255,
            component_id: 190,
            sequence,
        };
        let mut bytes = Vec::new();
        mavlink::write_versioned_msg(&mut bytes, version, header, message).expect("in memory");
        bytes
    }

    #[test]
    fn decodes_v1_and_v2_and_several_frames_per_datagram() {
        let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA::DEFAULT);
        let ping = MavMessage::PING(PING_DATA {
            seq: 3,
            ..PING_DATA::DEFAULT
        });
        let mut datagram = frame(MavlinkVersion::V2, 7, &hb);
        datagram.extend(frame(MavlinkVersion::V1, 1, &ping));
        let d = decode(&datagram);
        assert_eq!(d.malformed, 0);
        assert_eq!(d.frames.len(), 2);
        assert_eq!(d.frames[0].0.sequence, 7);
        assert!(matches!(
            d.frames[1].1,
            MavMessage::PING(PING_DATA { seq: 3, .. })
        ));
    }

    #[test]
    fn malformed_truncated_and_random_datagrams_decode_to_nothing_without_panic() {
        let good = frame(
            MavlinkVersion::V2,
            0,
            &MavMessage::HEARTBEAT(HEARTBEAT_DATA::DEFAULT),
        );
        let mut corrupt = good.clone();
        corrupt[12] ^= 0xFF;
        let cases: Vec<Vec<u8>> = vec![
            vec![],
            vec![0xFD],
            good[..good.len() - 3].to_vec(),
            corrupt,
            (0..=255u8).cycle().take(3000).collect(),
            vec![0xFD; 600],
        ];
        for case in cases {
            let d = decode(&case);
            assert!(
                d.frames.is_empty(),
                "{} bytes decoded to a frame",
                case.len()
            );
        }
    }
}
