//! A blocking client of `must serve` (what `eval --policy remote` and `bench-serve` use;
//! `clients/python` is the same for Python).

use std::io::{Read, Write};
use std::net::TcpStream;
use std::os::unix::net::UnixStream;

use anyhow::Context;
use tungstenite::protocol::WebSocketConfig;
use tungstenite::{Message, WebSocket};

use super::Address;
use super::protocol::{
    self, Decision, Envelope, Goal, Hello, MAX_MESSAGE, Observation, Opened, Refusal, Reply,
    Request,
};

/// The connection under the websocket.
pub enum Stream {
    Tcp(TcpStream),
    Unix(UnixStream),
}

impl Read for Stream {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        match self {
            Stream::Tcp(s) => s.read(buf),
            Stream::Unix(s) => s.read(buf),
        }
    }
}

impl Write for Stream {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match self {
            Stream::Tcp(s) => s.write(buf),
            Stream::Unix(s) => s.write(buf),
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        match self {
            Stream::Tcp(s) => s.flush(),
            Stream::Unix(s) => s.flush(),
        }
    }
}

/// One connection to a server.
pub struct Client {
    ws: WebSocket<Stream>,
    address: Address,
    next_id: u64,
}

impl Client {
    pub fn connect(address: &Address) -> anyhow::Result<Client> {
        let stream = match address {
            Address::Tcp(a) => {
                let s = TcpStream::connect(a)
                    .with_context(|| format!("the policy server at {address}"))?;
                s.set_nodelay(true)?;
                Stream::Tcp(s)
            }
            Address::Unix(p) => Stream::Unix(
                UnixStream::connect(p)
                    .with_context(|| format!("the policy server at {address}"))?,
            ),
        };
        let config = WebSocketConfig::default()
            .max_message_size(Some(MAX_MESSAGE))
            .max_frame_size(Some(MAX_MESSAGE));
        let (ws, _) =
            tungstenite::client::client_with_config("ws://localhost/", stream, Some(config))
                .map_err(|e| anyhow::anyhow!("the policy server at {address}: handshake: {e}"))?;
        Ok(Client {
            ws,
            address: address.clone(),
            next_id: 1,
        })
    }

    /// Send `bytes` as one message and read the reply's bytes.
    pub fn exchange(&mut self, bytes: Vec<u8>) -> anyhow::Result<Vec<u8>> {
        let address = &self.address;
        self.ws
            .send(Message::Binary(bytes.into()))
            .map_err(|e| anyhow::anyhow!("the policy server at {address}: {e}"))?;
        loop {
            match self.ws.read() {
                Ok(Message::Binary(b)) => return Ok(b.to_vec()),
                Ok(Message::Close(frame)) => anyhow::bail!(
                    "the policy server at {address} closed the connection{}",
                    frame.map(|f| format!(": {}", f.reason)).unwrap_or_default()
                ),
                Ok(_) => continue,
                Err(e) => anyhow::bail!("the policy server at {address}: {e}"),
            }
        }
    }

    /// One request and its reply (a refusal is a reply).
    pub fn call(&mut self, request: Request) -> anyhow::Result<Reply> {
        let id = self.next_id;
        self.next_id += 1;
        let bytes = protocol::encode(&protocol::request_value(&Envelope {
            id: Some(id),
            request,
        }));
        let reply = self.exchange(bytes)?;
        let address = &self.address;
        let (echoed, reply) = protocol::decode_reply(&reply)
            .map_err(|r| anyhow::anyhow!("the policy server at {address} replied oddly: {r}"))?;
        if echoed.is_some_and(|e| e != id) {
            anyhow::bail!("the policy server at {address} answered request {echoed:?}, not {id}");
        }
        Ok(reply)
    }

    fn odd(&self, reply: Reply) -> anyhow::Error {
        anyhow::anyhow!(
            "the policy server at {} gave an unexpected reply: {reply:?}",
            self.address
        )
    }

    pub fn hello(&mut self) -> anyhow::Result<Hello> {
        match self.call(Request::Hello)? {
            Reply::Hello(h) => Ok(h),
            Reply::Error(r) => anyhow::bail!("the policy server at {}: {r}", self.address),
            other => Err(self.odd(other)),
        }
    }

    pub fn open(
        &mut self,
        sequence: &[String],
        goal: Goal,
    ) -> anyhow::Result<Result<Opened, Refusal>> {
        match self.call(Request::Open {
            sequence: sequence.to_vec(),
            goal,
        })? {
            Reply::Opened(o) => Ok(Ok(o)),
            Reply::Error(r) => Ok(Err(r)),
            other => Err(self.odd(other)),
        }
    }

    pub fn infer(
        &mut self,
        session: u64,
        observation: Observation,
    ) -> anyhow::Result<Result<Decision, Refusal>> {
        match self.call(Request::Infer {
            session,
            observation,
        })? {
            Reply::Action(d) => Ok(Ok(d)),
            Reply::Error(r) => Ok(Err(r)),
            other => Err(self.odd(other)),
        }
    }

    pub fn close(&mut self, session: u64) -> anyhow::Result<Result<(), Refusal>> {
        match self.call(Request::Close { session })? {
            Reply::Closed { .. } => Ok(Ok(())),
            Reply::Error(r) => Ok(Err(r)),
            other => Err(self.odd(other)),
        }
    }

    pub fn address(&self) -> &Address {
        &self.address
    }
}
