//! What the fuzz targets share: turning fuzz bytes into datagrams that are partly random bytes
//! and partly valid MAVLink frames carrying fuzzed field values, so that the fuzzer gets past
//! MAVLink's CRC and reaches the code that acts on messages (absurd values, wrong targets).

use mavlink::dialects::common::MavMessage;
use mavlink::{MAVLinkV1MessageRaw, MAVLinkV2MessageRaw, MavHeader, MavlinkVersion, Message};

/// Messages the two programs act on: HEARTBEAT, SET_MODE, PARAM_REQUEST_READ,
/// PARAM_REQUEST_LIST, PARAM_SET, ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT,
/// COMMAND_INT, COMMAND_LONG, COMMAND_ACK, SET_POSITION_TARGET_LOCAL_NED, TIMESYNC,
/// DISTANCE_SENSOR, EXTENDED_SYS_STATE, STATUSTEXT, PING.
const MESSAGE_IDS: [u32; 17] = [0, 11, 20, 21, 23, 30, 32, 33, 75, 76, 77, 84, 111, 132, 245, 253, 4];

/// One datagram and which sender it comes from (a number the target maps to an address).
pub struct Datagram {
    pub sender: u8,
    pub bytes: Vec<u8>,
}

/// Cuts `data` into datagrams. Each chunk is a control byte `c`, a length byte `n`, then (for
/// frames) a system id and a component id, then `n` bytes:
/// - `c & 3 == 0`: the `n` bytes as they are (random bytes, broken frames);
/// - `1` / `2`: a MAVLink 2 / 1 frame of message `MESSAGE_IDS[(c >> 2) % 17]` (or, past the
///   list, the raw id `c >> 2`) whose payload is the `n` bytes, when the dialect decodes it;
/// - `3`: like `1`, appended to the previous datagram (several frames in one datagram).
///
/// `c >> 7` is the sender.
pub fn datagrams(data: &[u8]) -> Vec<Datagram> {
    let mut out: Vec<Datagram> = Vec::new();
    let mut rest = data;
    while let [c, n, tail @ ..] = rest {
        let (kind, sender) = (c & 3, c >> 7);
        let (ids, tail) = match kind {
            0 => ([0, 0], tail),
            _ => match tail {
                [s, k, t @ ..] => ([*s, *k], t),
                _ => break,
            },
        };
        let n = usize::from(*n).min(tail.len());
        let (payload, next) = tail.split_at(n);
        rest = next;
        let bytes = match kind {
            0 => payload.to_vec(),
            _ => {
                let id_index = usize::from(c >> 2 & 0x1F);
                let id = MESSAGE_IDS
                    .get(id_index)
                    .copied()
                    .unwrap_or(u32::from(c >> 2));
                let version = if kind == 2 {
                    MavlinkVersion::V1
                } else {
                    MavlinkVersion::V2
                };
                match frame(version, id, ids, payload) {
                    Some(f) => f,
                    None => continue,
                }
            }
        };
        match out.last_mut() {
            Some(last) if kind == 3 => last.bytes.extend_from_slice(&bytes),
            _ => out.push(Datagram { sender, bytes }),
        }
    }
    out
}

/// A valid frame of message `id` from `(system, component)` with `payload`, if the dialect
/// decodes that payload.
fn frame(version: MavlinkVersion, id: u32, [system, component]: [u8; 2], payload: &[u8]) -> Option<Vec<u8>> {
    let message = MavMessage::parse(version, id, payload).ok()?;
    let header = MavHeader {
        system_id: u32::from(system),
        component_id: component,
        sequence: payload.first().copied().unwrap_or(0),
    };
    Some(match version {
        MavlinkVersion::V1 => {
            let mut f = MAVLinkV1MessageRaw::new();
            f.serialize_message(header, &message);
            f.raw_bytes().to_vec()
        }
        MavlinkVersion::V2 => {
            let mut f = MAVLinkV2MessageRaw::new();
            f.serialize_message(header, &message);
            f.raw_bytes().to_vec()
        }
    })
}
