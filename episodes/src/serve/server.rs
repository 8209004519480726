//! The server: sessions of one model, and the connections that carry their requests.
//!
//! Each connection has a thread; a request's forward pass runs on it (a batch of one row,
//! which under the plain-Rust engine is the number `eval` computes for the same look), so
//! sessions on different connections are served side by side. A session belongs to no
//! connection: a controller that reconnects goes on with its session, and a session no
//! request touches for the idle time-out is freed.

use std::collections::HashMap;
use std::io::Write;
use std::net::{TcpListener, TcpStream};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::Path;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use engine::{PolicyKind, VOCAB, tokenize};
use tungstenite::Message;
use tungstenite::protocol::WebSocketConfig;
use tungstenite::protocol::frame::CloseFrame;
use tungstenite::protocol::frame::coding::CloseCode;

use super::Address;
use super::protocol::{
    self, Decision, Envelope, Goal, Hello, MAX_MESSAGE, Observation, Opened, Refusal, Reply,
    Request,
};
use crate::cell::Image;
use crate::episode::Shared;
use crate::episode::{LoadedModel, ModelPolicy, Sight};
use crate::episode::{LoopSettings, bind};
use crate::plugins::Plugin;
use crate::progss::Selector;

/// The token [`tokenize`] gives a word not in [`VOCAB`] (`<unk>`; the words start after it).
const UNKNOWN: i64 = 1;

/// Sessions one server holds at most; an `open` beyond it is refused (a client that
/// forgets to close is bounded by the idle time-out, one that floods by this).
pub const MAX_SESSIONS: usize = 4096;
/// Connections served at once; one beyond it is closed at once.
pub const MAX_CONNECTIONS: usize = 256;

/// A policy bound to one sequence of skills, shared by every session of that sequence.
struct Bound {
    policy: &'static Shared<'static, 'static>,
    sequence: Vec<&'static Plugin>,
}

struct Session {
    bound: &'static Bound,
    selector: Selector,
    goal: Vec<i64>,
    goal_image: Option<Image>,
    used: Instant,
    inferences: u64,
}

/// A model being served: what binds it to a session's sequence, and the sessions.
pub struct Served {
    /// The model bound to its own skills (where sessions reach the model from).
    root: &'static Shared<'static, 'static>,
    plugins: &'static [Plugin],
    settings: LoopSettings,
    hello: Hello,
    bound: Mutex<HashMap<Vec<String>, &'static Bound>>,
    sessions: Mutex<HashMap<u64, Arc<Mutex<Session>>>>,
    next_session: AtomicU64,
    idle: Duration,
    connections: AtomicUsize,
    /// What runs the forward passes (`native` or `libtorch`).
    engine: &'static str,
    /// Every request and its reply, when asked for (`--record`).
    record: Option<Mutex<std::io::BufWriter<std::fs::File>>>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// How a server treats its sessions.
pub struct ServeOptions {
    /// A session no request touched for this long is freed.
    pub idle: Duration,
    /// Append every request and its reply to this file.
    pub record: Option<std::path::PathBuf>,
}

impl Served {
    /// A server of the model in `dir` on `device`, its forward passes by `engine` (`auto`:
    /// plain Rust on the CPU, libtorch on a GPU), its skills from `reg`; it lives as long
    /// as the process.
    pub fn load(
        dir: &Path,
        device: crate::device::Device,
        engine: crate::episode::Engine,
        reg: crate::plugins::Registry,
        options: ServeOptions,
    ) -> anyhow::Result<&'static Served> {
        let engine = engine.resolve(device)?;
        // What the connections' threads share is never freed.
        let model: &'static LoadedModel =
            Box::leak(Box::new(LoadedModel::load(dir, device, engine)?));
        let file = &model.file;
        if file.open_loop.is_some() {
            anyhow::bail!(
                "{}: the model's heads give whole skills (made by `must open-loop`); `must serve` serves closed-loop models",
                dir.display()
            );
        }
        let skills = model.skills.clone();
        for name in &skills {
            if reg.get(name).is_none() {
                anyhow::bail!("{}: {}", dir.display(), reg.missing(name));
            }
        }
        let plugins: &'static [Plugin] = Box::leak(reg.plugins.into_boxed_slice());
        let sequence: Vec<&Plugin> = skills
            .iter()
            .filter_map(|n| plugins.iter().find(|p| p.name() == n))
            .collect();
        let settings = LoopSettings::resolve(file, &crate::episode::LoopOverrides::default());
        let policy: &'static ModelPolicy<'static> = Box::leak(Box::new(bind(
            model,
            dir,
            &sequence,
            plugins,
            settings.clone(),
        )?));
        let record = match &options.record {
            Some(path) => Some(Mutex::new(std::io::BufWriter::new(
                std::fs::File::create(path)
                    .map_err(|e| anyhow::anyhow!("--record {}: {e}", path.display()))?,
            ))),
            None => None,
        };
        let hello = Hello {
            server: format!("must {}", env!("CARGO_PKG_VERSION")),
            model: dir.display().to_string(),
            kind: model.kind.name().to_string(),
            device: device.name(),
            skills,
            chunk_len: model.config.chunk_len as u64,
            infer_every: settings.infer_every as u64,
            ensemble: settings.ensemble,
            hysteresis: settings.hysteresis,
            redo_after: settings.redo_after as u64,
            goal_image: model.config.goal_image,
        };
        Ok(Box::leak(Box::new(Served {
            root: Box::leak(Box::new(Shared::new(policy))),
            plugins,
            settings,
            hello,
            bound: Mutex::new(HashMap::new()),
            sessions: Mutex::new(HashMap::new()),
            next_session: AtomicU64::new(1),
            idle: options.idle,
            connections: AtomicUsize::new(0),
            engine: engine.name(),
            record,
        })))
    }

    pub fn hello(&self) -> &Hello {
        &self.hello
    }

    /// What runs the forward passes: `native` (plain Rust) or `libtorch`.
    pub fn engine(&self) -> &'static str {
        self.engine
    }

    /// The reply to one request's message bytes.
    pub fn handle(&self, bytes: &[u8]) -> Vec<u8> {
        let started = Instant::now();
        let (id, reply) = match protocol::decode_request(bytes) {
            Ok(Envelope { id, request }) => (id, self.answer(request, started)),
            Err((id, refusal)) => (id, Reply::Error(refusal)),
        };
        let out = protocol::encode(&protocol::reply_value(id, &reply));
        if let Some(record) = &self.record {
            let pair = rmpv::Value::Array(vec![
                rmpv::Value::Binary(bytes.to_vec()),
                rmpv::Value::Binary(out.clone()),
            ]);
            let mut w = lock(record);
            // A transcript that cannot be written costs the transcript, never a reply.
            let _ = w
                .write_all(&protocol::encode(&pair))
                .and_then(|_| w.flush());
        }
        out
    }

    fn answer(&self, request: Request, started: Instant) -> Reply {
        let answered = match request {
            Request::Hello => Ok(Reply::Hello(self.hello.clone())),
            Request::Open { sequence, goal } => self.open(sequence, goal).map(Reply::Opened),
            Request::Infer {
                session,
                observation,
            } => self.infer(session, observation, started).map(Reply::Action),
            Request::Close { session } => match lock(&self.sessions).remove(&session) {
                Some(_) => Ok(Reply::Closed { session }),
                None => Err(self.no_session(session)),
            },
        };
        answered.unwrap_or_else(Reply::Error)
    }

    fn no_session(&self, session: u64) -> Refusal {
        Refusal::new(
            "session",
            format!(
                "no open session {session} (closed, freed after {} s idle, or never opened)",
                self.idle.as_secs_f64()
            ),
        )
    }

    /// The policy of `sequence`, bound once and kept.
    fn bound(&self, sequence: &[String]) -> Result<&'static Bound, Refusal> {
        if let Some(b) = lock(&self.bound).get(sequence) {
            return Ok(b);
        }
        if sequence.is_empty() {
            return Err(Refusal::new("sequence", "name at least one skill"));
        }
        let mut plugins: Vec<&'static Plugin> = Vec::new();
        for (i, name) in sequence.iter().enumerate() {
            if sequence[..i].contains(name) {
                return Err(Refusal::new(
                    format!("sequence[{i}]"),
                    format!("{name:?} is named twice"),
                ));
            }
            let p = self
                .plugins
                .iter()
                .find(|p| p.name() == name)
                .ok_or_else(|| {
                    Refusal::new(
                        format!("sequence[{i}]"),
                        format!(
                            "no skill {name:?} (this server's model has: {})",
                            self.hello.skills.join(", ")
                        ),
                    )
                })?;
            plugins.push(p);
        }
        let root = self.root.get();
        let policy = bind(
            root.model,
            // The folder as the server was given it, which `hello` names.
            Path::new(&self.hello.model),
            &plugins,
            self.plugins,
            self.settings.clone(),
        )
        .map_err(|e| Refusal::new("sequence", format!("{e:#}")))?;
        let policy: &'static ModelPolicy<'static> = Box::leak(Box::new(policy));
        let bound: &'static Bound = Box::leak(Box::new(Bound {
            policy: Box::leak(Box::new(Shared::new(policy))),
            sequence: plugins,
        }));
        // Another thread may have bound it meanwhile: either copy serves alike.
        Ok(*lock(&self.bound).entry(sequence.to_vec()).or_insert(bound))
    }

    /// The goal's tokens and goal image, as the model reads them.
    fn goal(&self, goal: Goal) -> Result<(Vec<i64>, Option<Image>), Refusal> {
        let root = self.root.get();
        let tokens = root.model.config.goal_tokens as usize;
        match goal {
            // The root policy gives goals as instructions, as `eval` does by default.
            Goal::Corner(c) => Ok((root.steering().goal_tokens(c), None)),
            Goal::Instruction(text) => {
                let words: Vec<&str> = text.split_whitespace().collect();
                if words.is_empty() || words.len() > tokens {
                    return Err(Refusal::new(
                        "goal.instruction",
                        format!("{} words; the model reads 1 to {tokens}", words.len()),
                    ));
                }
                let ids = tokenize(&text, tokens);
                if let Some((w, _)) = words.iter().zip(&ids).find(|&(_, &id)| id == UNKNOWN) {
                    return Err(Refusal::new(
                        "goal.instruction",
                        format!(
                            "the model does not know the word {w:?} (it knows: {})",
                            VOCAB[UNKNOWN as usize + 1..].join(", ")
                        ),
                    ));
                }
                Ok((ids, None))
            }
            Goal::Image(img) => {
                if !self.hello.goal_image {
                    return Err(Refusal::new(
                        "goal.image",
                        "this model has no goal-image path (it was trained on instructions alone)",
                    ));
                }
                Ok((vec![0; tokens], Some(img)))
            }
        }
    }

    fn open(&self, sequence: Vec<String>, goal: Goal) -> Result<Opened, Refusal> {
        let bound = self.bound(&sequence)?;
        let (goal, goal_image) = self.goal(goal)?;
        let selector = bound.policy.get().selector.clone();
        let (thresholds, margins) = (selector.thresholds().to_vec(), selector.margins().to_vec());
        let mut sessions = lock(&self.sessions);
        if sessions.len() >= MAX_SESSIONS {
            return Err(Refusal::new(
                "session",
                format!("the server holds {MAX_SESSIONS} sessions, its most; close one first"),
            ));
        }
        let session = self.next_session.fetch_add(1, Ordering::Relaxed);
        sessions.insert(
            session,
            Arc::new(Mutex::new(Session {
                bound,
                selector,
                goal,
                goal_image,
                used: Instant::now(),
                inferences: 0,
            })),
        );
        Ok(Opened {
            session,
            sequence,
            thresholds,
            margins,
        })
    }

    fn infer(&self, id: u64, o: Observation, started: Instant) -> Result<Decision, Refusal> {
        let session = lock(&self.sessions)
            .get(&id)
            .cloned()
            .ok_or_else(|| self.no_session(id))?;
        let mut s = lock(&session);
        let s = &mut *s;
        s.used = Instant::now();
        let step = o.step.unwrap_or(s.inferences);
        s.inferences += 1;
        let policy = s.bound.policy.get();
        let sight = Sight {
            step,
            tool: o.tool.view(),
            pick: o.pick.into_image(),
            pack: o.pack.into_image(),
        };
        let look = policy
            .steering()
            .prepare(sight, s.goal.clone(), s.goal_image.clone());
        let pass = Instant::now();
        let decided = policy
            .decide_looks(&s.bound.sequence, vec![&mut s.selector], vec![look])
            .remove(0);
        let forward_us = pass.elapsed().as_micros() as u64;
        let i = decided.map_err(|m| Refusal::new("model", m))?;
        let head = match policy.model.kind {
            PolicyKind::Must => policy.model.heads.get(i.head).cloned(),
            PolicyKind::SingleHead => None,
        };
        Ok(Decision {
            session: id,
            step,
            progress: i.inference.progress,
            skill: i.inference.chosen,
            segment: i.inference.segment,
            head,
            chunk: i.actions,
            forward_us,
            server_us: started.elapsed().as_micros() as u64,
        })
    }

    /// Free the sessions idle past the time-out, now and then, for as long as the process
    /// runs.
    fn sweep(&'static self) {
        let every = (self.idle / 4).clamp(Duration::from_millis(10), Duration::from_secs(1));
        std::thread::spawn(move || {
            loop {
                std::thread::sleep(every);
                lock(&self.sessions).retain(|_, s| {
                    // A session in use now is not idle.
                    s.try_lock().map_or(true, |s| s.used.elapsed() < self.idle)
                });
            }
        });
    }
}

/// One connection's stream, TCP or Unix.
trait Conn: std::io::Read + std::io::Write + Send + 'static {
    fn read_timeout(&self, t: Duration) -> std::io::Result<()>;
}

impl Conn for TcpStream {
    fn read_timeout(&self, t: Duration) -> std::io::Result<()> {
        self.set_read_timeout(Some(t))
    }
}

impl Conn for UnixStream {
    fn read_timeout(&self, t: Duration) -> std::io::Result<()> {
        self.set_read_timeout(Some(t))
    }
}

/// Serve one connection until it closes or breaks: each binary message is a request, each
/// gets one reply. A frame that breaks the protocol (past [`MAX_MESSAGE`], a bad handshake,
/// a client gone mid-message) ends the connection alone.
fn connection(served: &'static Served, stream: impl Conn) {
    let config = WebSocketConfig::default()
        .max_message_size(Some(MAX_MESSAGE))
        .max_frame_size(Some(MAX_MESSAGE));
    let Ok(mut ws) = tungstenite::accept_with_config(stream, Some(config)) else {
        return;
    };
    loop {
        let reply = match ws.read() {
            Ok(Message::Binary(bytes)) => served.handle(&bytes),
            Ok(Message::Text(_)) => protocol::encode(&protocol::reply_value(
                None,
                &Reply::Error(Refusal::new(
                    "message",
                    "send each request as one binary message (msgpack), not text",
                )),
            )),
            Ok(_) => continue,
            Err(tungstenite::Error::Capacity(e)) => {
                let _ = ws.close(Some(CloseFrame {
                    code: CloseCode::Size,
                    reason: format!("{e}; the most is {MAX_MESSAGE} bytes").into(),
                }));
                let _ = ws.flush();
                return;
            }
            Err(_) => return,
        };
        if ws.send(Message::Binary(reply.into())).is_err() {
            return;
        }
    }
}

fn spawn_connection(served: &'static Served, stream: impl Conn) {
    // A connection silent for the idle time-out is closed (its sessions stay until their
    // own time-out): a client that connects and never speaks does not hold a thread.
    if stream.read_timeout(served.idle).is_err() {
        return;
    }
    if served.connections.fetch_add(1, Ordering::SeqCst) >= MAX_CONNECTIONS {
        served.connections.fetch_sub(1, Ordering::SeqCst);
        return;
    }
    std::thread::spawn(move || {
        connection(served, stream);
        served.connections.fetch_sub(1, Ordering::SeqCst);
    });
}

/// A listening socket of `must serve`.
pub enum Listener {
    Tcp(TcpListener),
    Unix(UnixListener),
}

impl Listener {
    /// Listen on `address`. A Unix socket's stale file (no server behind it) is replaced;
    /// one with a server behind it is refused.
    pub fn bind(address: &Address) -> anyhow::Result<Listener> {
        match address {
            Address::Tcp(a) => Ok(Listener::Tcp(
                TcpListener::bind(a).map_err(|e| anyhow::anyhow!("--listen {address}: {e}"))?,
            )),
            Address::Unix(path) => {
                if path.exists() {
                    if UnixStream::connect(path).is_ok() {
                        anyhow::bail!("--listen {address}: another server listens there");
                    }
                    std::fs::remove_file(path)
                        .map_err(|e| anyhow::anyhow!("--listen {address}: {e}"))?;
                }
                Ok(Listener::Unix(
                    UnixListener::bind(path)
                        .map_err(|e| anyhow::anyhow!("--listen {address}: {e}"))?,
                ))
            }
        }
    }

    /// Where it listens (a TCP port of 0 resolved).
    pub fn address(&self) -> String {
        match self {
            Listener::Tcp(l) => l
                .local_addr()
                .map_or_else(|_| "?".into(), |a| a.to_string()),
            Listener::Unix(l) => l
                .local_addr()
                .ok()
                .and_then(|a| a.as_pathname().map(|p| format!("unix:{}", p.display())))
                .unwrap_or_else(|| "unix:?".into()),
        }
    }
}

/// Serve `served` on every listener, for as long as the process runs.
pub fn serve(served: &'static Served, listeners: Vec<Listener>) -> ! {
    served.sweep();
    for listener in listeners {
        std::thread::spawn(move || match listener {
            Listener::Tcp(l) => {
                for stream in l.incoming().flatten() {
                    // Replies are small and answered at once: no Nagle delay.
                    let _ = stream.set_nodelay(true);
                    spawn_connection(served, stream);
                }
            }
            Listener::Unix(l) => {
                for stream in l.incoming().flatten() {
                    spawn_connection(served, stream);
                }
            }
        });
    }
    loop {
        std::thread::park();
    }
}
