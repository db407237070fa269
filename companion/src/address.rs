//! MAVLink connection strings, chosen by a prefix as rust-mavlink, MAVSDK and pymavlink do, and
//! opened with rust-mavlink's own transports (MAVLink 2), except `udpin:` (below).
//!
//! | string | what it does |
//! |---|---|
//! | `udp:HOST:PORT`, `udpin:HOST:PORT` | binds HOST:PORT (PX4 SITL's 14540, as MAVSDK's `udpin://` and pymavlink's `udp:`) and parses datagrams from anyone; sends only to the address the link locks onto (the autopilot's, [`UdpIn::lock`]), nothing before |
//! | `udpout:HOST:PORT` | sends to HOST:PORT from an ephemeral port |
//! | `tcpin:HOST:PORT` | listens and serves the first client |
//! | `tcpout:HOST:PORT` | connects to HOST:PORT |
//! | `serial:DEVICE:BAUD` | a serial port (e.g. `serial:/dev/ttyAMA0:921600`) |

use std::fmt;
use std::io;
use std::net::{SocketAddr, UdpSocket};
use std::sync::Mutex;
use std::time::Duration;

use mavlink::dialects::common::MavMessage;
use mavlink::{Connectable, MAVLinkV2MessageRaw, MavConnection, MavlinkVersion};
use thiserror::Error;

/// A parsed connection string.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum MavlinkAddress {
    /// Bind `host:port`, answer the last sender.
    UdpIn(String),
    /// Send to `host:port`.
    UdpOut(String),
    /// Listen on `host:port` for one TCP client.
    TcpIn(String),
    /// Connect to `host:port`.
    TcpOut(String),
    /// A serial device at a baud rate.
    Serial { device: String, baud: u32 },
}

/// Why a connection string is not valid, or cannot be opened.
#[derive(Debug, Error)]
pub enum AddressError {
    #[error("'{0}': expected udp:|udpin:|udpout:|tcpin:|tcpout:HOST:PORT or serial:DEVICE:BAUD")]
    UnknownScheme(String),
    #[error(
        "'{0}': expected HOST:PORT after the scheme, with a port in 1..=65535 (0 for udpin/tcpin)"
    )]
    HostPort(String),
    #[error("'{0}': expected serial:DEVICE:BAUD with a baud rate such as 57600 or 921600")]
    Serial(String),
    #[error("cannot open {address}: {source}")]
    Open {
        address: String,
        source: std::io::Error,
    },
}

/// A connection that any thread may use: one receiver and any number of senders.
pub enum Connection {
    /// `udpin:` on our own socket. rust-mavlink's udpin answers whoever sent last, so any
    /// stranger's datagram would redirect the setpoints; PX4 SITL's links lock onto one peer.
    UdpIn(UdpIn),
    /// Every other scheme on rust-mavlink's transport.
    Transport(Box<dyn MavConnection<MavMessage> + Send + Sync>),
}

impl Connection {
    /// Sends one frame; 0 bytes when there is nowhere to send yet.
    pub fn send(&self, frame: &MAVLinkV2MessageRaw) -> Result<usize, String> {
        match self {
            Self::UdpIn(u) => u.send(frame.raw_bytes()).map_err(|e| e.to_string()),
            Self::Transport(t) => t
                .send_raw(&mavlink::MAVLinkMessageRaw::V2(frame.clone()))
                .map_err(|e| e.to_string()),
        }
    }
}

/// A bound UDP socket that sends to one peer once it is locked.
pub struct UdpIn {
    socket: UdpSocket,
    peer: Mutex<Option<SocketAddr>>,
}

impl UdpIn {
    /// The largest datagram a receive takes (UDP's maximum payload).
    pub const MAX_DATAGRAM_BYTES: usize = 65_507;

    fn bind(address: &str) -> io::Result<Self> {
        let socket = UdpSocket::bind(address)?;
        socket.set_read_timeout(Some(RECEIVE_TIMEOUT))?;
        Ok(Self {
            socket,
            peer: Mutex::new(None),
        })
    }

    /// One datagram and its sender (a timeout is `WouldBlock` or `TimedOut`).
    pub fn recv(&self, buffer: &mut [u8]) -> io::Result<(usize, SocketAddr)> {
        self.socket.recv_from(buffer)
    }

    /// From now on, send only to `peer`.
    pub fn lock(&self, peer: SocketAddr) {
        *self.peer.lock().unwrap_or_else(|e| e.into_inner()) = Some(peer);
    }

    /// The locked peer.
    pub fn peer(&self) -> Option<SocketAddr> {
        *self.peer.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn send(&self, bytes: &[u8]) -> io::Result<usize> {
        match self.peer() {
            Some(peer) => match self.socket.send_to(bytes, peer) {
                // The peer's port is closed for now (ICMP unreachable): as PX4, keep going.
                Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => Ok(0),
                other => other,
            },
            None => Ok(0),
        }
    }
}

/// How long a receive waits before it gives its thread a chance to stop (UDP only: rust-mavlink's
/// TCP and serial transports block, and their threads end with the process).
pub const RECEIVE_TIMEOUT: Duration = Duration::from_millis(200);

fn host_port(text: &str, whole: &str, listen: bool) -> Result<String, AddressError> {
    let bad = || AddressError::HostPort(whole.to_string());
    let (host, port) = text.rsplit_once(':').ok_or_else(bad)?;
    let port: u16 = port.parse().map_err(|_| bad())?;
    if host.is_empty() || (port == 0 && !listen) {
        return Err(bad());
    }
    Ok(text.to_string())
}

impl MavlinkAddress {
    /// Parses a connection string; see the [module docs](self).
    pub fn parse(text: &str) -> Result<Self, AddressError> {
        let (scheme, rest) = text
            .split_once(':')
            .ok_or_else(|| AddressError::UnknownScheme(text.to_string()))?;
        match scheme {
            "udp" | "udpin" => Ok(Self::UdpIn(host_port(rest, text, true)?)),
            "udpout" => Ok(Self::UdpOut(host_port(rest, text, false)?)),
            "tcpin" => Ok(Self::TcpIn(host_port(rest, text, true)?)),
            "tcpout" => Ok(Self::TcpOut(host_port(rest, text, false)?)),
            "serial" => {
                let bad = || AddressError::Serial(text.to_string());
                let (device, baud) = rest.rsplit_once(':').ok_or_else(bad)?;
                let baud: u32 = baud.parse().map_err(|_| bad())?;
                if device.is_empty() || baud == 0 {
                    return Err(bad());
                }
                Ok(Self::Serial {
                    device: device.to_string(),
                    baud,
                })
            }
            _ => Err(AddressError::UnknownScheme(text.to_string())),
        }
    }

    /// Opens the connection (rust-mavlink's transport but for `udpin:`), speaking MAVLink 2
    /// and parsing v1 and v2 (PX4 parses both).
    pub fn open(&self) -> Result<Connection, AddressError> {
        use mavlink::{SerialConfig, TcpConfig, TcpMode, UdpConfig, UdpMode};
        let open_error = |source| AddressError::Open {
            address: self.to_string(),
            source,
        };
        let mut connection: Box<dyn MavConnection<MavMessage> + Send + Sync> = match self {
            Self::UdpIn(a) => return Ok(Connection::UdpIn(UdpIn::bind(a).map_err(open_error)?)),
            Self::UdpOut(a) => Box::new(
                UdpConfig::new(a.clone(), UdpMode::Udpout)
                    .read_timeout(RECEIVE_TIMEOUT)
                    .connect::<MavMessage>()
                    .map_err(open_error)?,
            ),
            Self::TcpIn(a) | Self::TcpOut(a) => {
                let mode = if matches!(self, Self::TcpIn(_)) {
                    TcpMode::TcpIn
                } else {
                    TcpMode::TcpOut
                };
                Box::new(
                    TcpConfig::new(a.clone(), mode)
                        .connect::<MavMessage>()
                        .map_err(open_error)?,
                )
            }
            Self::Serial { device, baud } => Box::new(
                SerialConfig::new(device.clone(), *baud)
                    .connect::<MavMessage>()
                    .map_err(open_error)?,
            ),
        };
        connection.set_protocol_version(MavlinkVersion::V2);
        connection.set_allow_recv_any_version(true);
        Ok(Connection::Transport(connection))
    }
}

impl fmt::Display for MavlinkAddress {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::UdpIn(a) => write!(f, "udpin:{a}"),
            Self::UdpOut(a) => write!(f, "udpout:{a}"),
            Self::TcpIn(a) => write!(f, "tcpin:{a}"),
            Self::TcpOut(a) => write!(f, "tcpout:{a}"),
            Self::Serial { device, baud } => write!(f, "serial:{device}:{baud}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_every_scheme_and_udp_means_listen() {
        use MavlinkAddress::*;
        let ok = [
            ("udp:127.0.0.1:14540", UdpIn("127.0.0.1:14540".into())),
            ("udpin:0.0.0.0:14540", UdpIn("0.0.0.0:14540".into())),
            ("udpout:10.0.0.2:14580", UdpOut("10.0.0.2:14580".into())),
            ("tcpin:0.0.0.0:5760", TcpIn("0.0.0.0:5760".into())),
            ("tcpout:localhost:5760", TcpOut("localhost:5760".into())),
            (
                "serial:/dev/ttyAMA0:921600",
                Serial {
                    device: "/dev/ttyAMA0".into(),
                    baud: 921_600,
                },
            ),
        ];
        for (text, want) in ok {
            assert_eq!(MavlinkAddress::parse(text).unwrap(), want, "{text}");
        }
        assert_eq!(
            MavlinkAddress::parse("udp:127.0.0.1:14540")
                .unwrap()
                .to_string(),
            "udpin:127.0.0.1:14540"
        );
    }

    #[test]
    fn bad_strings_are_typed_errors_with_one_line_messages() {
        for (text, kind) in [
            ("", "scheme"),
            ("127.0.0.1:14540", "scheme"),
            ("udpbcast:1.2.3.4:5", "scheme"),
            ("http://x", "scheme"),
            ("udp:14540", "hostport"),
            ("udp:127.0.0.1:", "hostport"),
            ("udp:127.0.0.1:70000", "hostport"),
            ("udpout:127.0.0.1:0", "hostport"),
            ("tcpout::5760", "hostport"),
            ("serial:/dev/ttyS0", "serial"),
            ("serial:/dev/ttyS0:fast", "serial"),
            ("serial::57600", "serial"),
            ("serial:/dev/ttyS0:0", "serial"),
        ] {
            let e = MavlinkAddress::parse(text).unwrap_err();
            let matches = match kind {
                "scheme" => matches!(e, AddressError::UnknownScheme(_)),
                "hostport" => matches!(e, AddressError::HostPort(_)),
                _ => matches!(e, AddressError::Serial(_)),
            };
            assert!(matches, "{text}: {e:?}");
            assert!(!e.to_string().contains('\n'), "{e}");
        }
    }

    #[test]
    fn opening_an_absent_serial_device_fails_with_the_address() {
        let e = MavlinkAddress::parse("serial:/dev/no-such-tty:57600")
            .unwrap()
            .open()
            .err()
            .expect("no such device");
        assert!(
            e.to_string().contains("serial:/dev/no-such-tty:57600"),
            "{e}"
        );
    }
}
