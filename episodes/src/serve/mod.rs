//! `must serve`: a trained policy behind a socket, for a robot's controller.
//!
//! A client opens a session for a task (its skills in order and its goal), then sends what
//! the cameras and the arm report at each look; the reply is each skill's ρ, the skill and
//! segment ProGSS chose and the next chunk in world coordinates: the numbers `must eval`
//! acts on for the same look, since both run [`crate::episode::ModelPolicy::decide_looks`].
//! The server keeps each session's ProGSS state (the running skill, its hysteresis) and
//! frees it on `close` or after an idle time-out.
//!
//! Messages are msgpack maps over websockets (as openpi's policy server), on TCP or a Unix
//! socket: [`protocol`] is the format, [`server`] the sessions and connections, [`client`]
//! the Rust side that `eval --policy remote` and `bench-serve` use. `clients/python` is
//! the Python side, and docs/serve.md the protocol's reference.

pub mod bench;
pub mod client;
pub mod protocol;
pub mod server;

use std::path::PathBuf;

/// Where a server listens: `HOST:PORT` (TCP) or `unix:PATH` (a Unix socket).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Address {
    Tcp(String),
    Unix(PathBuf),
}

impl std::str::FromStr for Address {
    type Err = String;

    fn from_str(s: &str) -> Result<Address, String> {
        if let Some(path) = s.strip_prefix("unix:") {
            if path.is_empty() {
                return Err(format!("`{s}`: give the socket's path after `unix:`"));
            }
            return Ok(Address::Unix(PathBuf::from(path)));
        }
        let port = s
            .rsplit_once(':')
            .map(|(host, port)| (host, port.parse::<u16>()));
        match port {
            Some((host, Ok(_))) if !host.is_empty() => Ok(Address::Tcp(s.to_string())),
            _ => Err(format!(
                "`{s}`: give HOST:PORT (e.g. 127.0.0.1:7878) for TCP or unix:PATH for a Unix socket"
            )),
        }
    }
}

impl std::fmt::Display for Address {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        match self {
            Address::Tcp(a) => write!(f, "{a}"),
            Address::Unix(p) => write!(f, "unix:{}", p.display()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses_parse() {
        assert_eq!(
            "127.0.0.1:7878".parse(),
            Ok(Address::Tcp("127.0.0.1:7878".into()))
        );
        assert_eq!("[::1]:80".parse(), Ok(Address::Tcp("[::1]:80".into())));
        assert_eq!("unix:/tmp/s".parse(), Ok(Address::Unix("/tmp/s".into())));
        for bad in ["unix:", "localhost", ":80", "host:99999"] {
            assert!(bad.parse::<Address>().is_err(), "{bad}");
        }
    }
}
