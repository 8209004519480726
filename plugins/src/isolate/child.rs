//! A plugin child as the host sees it: one process, shared by the plugins it serves (an
//! episode's isolated skills), and one connection to it for each plugin, every reply read
//! within the time-out. A death or a time-out becomes a [`PluginFault`] that names the
//! plugin the child was calling into (from the page it shares with the host), the call, and
//! the signal or the time-out.

use std::collections::VecDeque;
use std::io::{self, BufRead, BufReader, ErrorKind, Write};
use std::os::unix::net::UnixStream;
use std::path::PathBuf;
use std::sync::atomic::{AtomicI32, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use super::pool::Limits;
use super::wire::{self, Reader, Request, Writer};
use super::zygote::{CallPage, Zygote, describe_status};
use crate::{FaultKind, PluginFault};

/// Lines of a child's stderr kept for the reason of its death.
const TAIL_LINES: usize = 40;

/// One plugin a child serves.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Member {
    pub path: PathBuf,
    /// The skill's name once known (empty while the child says hello).
    pub name: String,
}

/// What a child said about one of its plugins when it started.
pub enum Hello {
    Plugin {
        api_version: skill_api::ApiVersion,
        descriptor: skill_api::SkillDescriptor,
    },
    /// The file is not a usable plugin: why.
    Refused(String),
}

/// How a child stopped answering.
enum Ending {
    /// Its socket closed: it died.
    Died,
    /// A reply took longer than the time-out.
    TimedOut,
    /// It sent something that is not a reply.
    Garbled(String),
}

/// A running child process.
pub struct Process {
    pid: i32,
    zygote: Arc<Zygote>,
    timeout: Duration,
    members: Vec<Member>,
    page: Arc<CallPage>,
    tail: Arc<Mutex<VecDeque<String>>>,
    /// The stderr forwarder, which ends when the child's stderr closes.
    forwarder: Mutex<Option<std::thread::JoinHandle<()>>>,
    /// The core it is pinned to, with the thread that last called it (-1: none yet).
    cpu: AtomicI32,
    /// The fault that ended it, once one has: each of its plugins' later calls fail with it.
    ended: Mutex<Option<PluginFault>>,
}

impl Drop for Process {
    fn drop(&mut self) {
        // Every connection is closed by now, which ends the child's loop.
        if self.ended.get_mut().unwrap().is_none() {
            let _ = self.zygote.reap(self.pid);
        }
    }
}

/// One plugin's connection to its child.
pub struct Child {
    socket: UnixStream,
    /// The same socket, buffered for reading: a reply frame in one system call.
    replies: BufReader<UnixStream>,
    /// Which of the process's plugins this is.
    pub index: usize,
    /// Declared last: dropped after the socket, so that the child has seen it close.
    pub process: Arc<Process>,
}

impl Process {
    /// Start a child serving `members` (at most [`super::zygote::MAX_MEMBERS`]), one
    /// connection each, in order.
    pub fn spawn(
        zygote: &Arc<Zygote>,
        limits: Limits,
        members: Vec<Member>,
    ) -> io::Result<Vec<Child>> {
        let paths: Vec<&std::path::Path> = members.iter().map(|m| m.path.as_path()).collect();
        let s = zygote.spawn(&paths, limits.memory)?;
        let tail = Arc::new(Mutex::new(VecDeque::new()));
        let page = Arc::new(s.page);
        let forwarder = {
            let (lines, page) = (tail.clone(), page.clone());
            let files: Vec<String> = members
                .iter()
                .map(|m| {
                    m.path
                        .file_name()
                        .unwrap_or_default()
                        .to_string_lossy()
                        .to_string()
                })
                .collect();
            std::thread::spawn(move || {
                for line in BufReader::new(s.stderr).lines() {
                    let Ok(line) = line else { break };
                    // Whose line it is, as far as the page still tells (read after the fact).
                    let who = match page.in_call() {
                        Some((m, _)) if m < files.len() => files[m].clone(),
                        _ => files.join(", "),
                    };
                    eprintln!("[{who}] {line}");
                    let mut t = lines.lock().unwrap();
                    if t.len() == TAIL_LINES {
                        t.pop_front();
                    }
                    t.push_back(line);
                }
            })
        };
        let process = Arc::new(Process {
            pid: s.pid,
            zygote: zygote.clone(),
            timeout: limits.timeout,
            members,
            page,
            tail,
            forwarder: Mutex::new(Some(forwarder)),
            cpu: AtomicI32::new(-1),
            ended: Mutex::new(None),
        });
        s.sockets
            .into_iter()
            .enumerate()
            .map(|(index, socket)| {
                socket.set_read_timeout(Some(limits.timeout))?;
                Ok(Child {
                    replies: BufReader::new(socket.try_clone()?),
                    socket,
                    index,
                    process: process.clone(),
                })
            })
            .collect()
    }

    /// A fault of plugin `index`.
    pub fn fault(
        &self,
        index: usize,
        kind: FaultKind,
        call: &'static str,
        message: String,
    ) -> PluginFault {
        let m = &self.members[index];
        PluginFault {
            skill: m.name.clone(),
            path: m.path.clone(),
            call,
            message,
            kind,
        }
    }

    /// The fault that ended the process, if one has.
    pub fn ended(&self) -> Option<PluginFault> {
        self.ended.lock().unwrap().clone()
    }

    /// The child stopped answering plugin `index`'s `call`: end and reap it (once), and say
    /// why, naming the plugin it was calling into, which is `index`'s unless the child
    /// serves several and the page names another.
    fn end(&self, index: usize, call: &'static str, how: Ending) -> PluginFault {
        let mut ended = self.ended.lock().unwrap();
        if let Some(f) = &*ended {
            return f.clone();
        }
        let (who, call) = match (&how, self.page.in_call()) {
            (Ending::Garbled(_), _) => (index, call),
            (_, Some((m, tag))) if m != index && m < self.members.len() => {
                (m, Request::from_u8(tag).map_or(call, Request::call))
            }
            _ => (index, call),
        };
        if !matches!(how, Ending::Died) {
            // SAFETY: signalling a process this host started (through the zygote).
            unsafe { libc::kill(self.pid, libc::SIGKILL) };
        }
        let status = self.zygote.reap(self.pid);
        let shared = if self.members.len() > 1 {
            " (the one this episode's isolated plugins share)"
        } else {
            ""
        };
        let (kind, message) = match how {
            Ending::Died => {
                let how = match status {
                    Ok(s) => describe_status(s),
                    Err(e) => format!("its process was lost ({e})"),
                };
                let message = match self.tail() {
                    Some(t) => {
                        format!("the plugin's process{shared} died: {how}; it printed `{t}`")
                    }
                    None => format!("the plugin's process{shared} died: {how}"),
                };
                (FaultKind::Crashed, message)
            }
            Ending::TimedOut => {
                let secs = self.timeout.as_secs_f64();
                let message = format!(
                    "did not return within {secs} s (--plugin-timeout); its process{shared} was killed"
                );
                (FaultKind::TimedOut, message)
            }
            Ending::Garbled(e) => (
                FaultKind::Crashed,
                format!("its process{shared} sent a malformed reply ({e}) and was killed"),
            ),
        };
        let fault = self.fault(who, kind, call, message);
        *ended = Some(fault.clone());
        fault
    }

    /// Join the child's stderr forwarder (its pipe is closed once it is dead) and give its
    /// last informative line.
    fn tail(&self) -> Option<String> {
        if let Some(f) = self.forwarder.lock().unwrap().take() {
            // A grandchild the plugin started could hold the pipe open: do not wait on it.
            for _ in 0..200 {
                if f.is_finished() {
                    let _ = f.join();
                    break;
                }
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        // The message, not the backtrace lines or notes after it.
        let informative = |l: &&String| {
            let t = l.trim_start();
            !(t.is_empty()
                || l.starts_with(char::is_whitespace)
                || t.starts_with("note:")
                || t.starts_with("stack backtrace")
                || t.starts_with("at "))
        };
        self.tail
            .lock()
            .unwrap()
            .iter()
            .rev()
            .find(informative)
            .cloned()
    }

    /// Keep the child on the calling thread's core: an episode can be stepped by another
    /// worker than the one that started it, the scheduler moves the workers (they are not
    /// pinned: a pinned worker waits out its core's stalls, docs/experiments.md), and a
    /// call across cores costs ten times one within a core. Checking is a vDSO read; moving, one
    /// system call.
    fn follow_caller(&self) {
        // SAFETY: reads the calling thread's current CPU.
        let cpu = unsafe { libc::sched_getcpu() };
        if self.cpu.swap(cpu, Ordering::Relaxed) != cpu {
            pin_with_caller(self.pid);
        }
    }
}

impl Child {
    /// This plugin's fault.
    pub fn fault(&self, kind: FaultKind, call: &'static str, message: String) -> PluginFault {
        self.process.fault(self.index, kind, call, message)
    }

    /// The child stopped answering this call.
    pub fn died(&self, call: &'static str) -> PluginFault {
        self.process.end(self.index, call, Ending::Died)
    }

    /// This call's reply was not a reply: the child is killed.
    pub fn garbled(&self, call: &'static str, e: String) -> PluginFault {
        self.process.end(self.index, call, Ending::Garbled(e))
    }

    /// Send a request without waiting for its reply; `false` when it could not be sent.
    pub fn send(&mut self, request: &mut Writer) -> bool {
        self.process.follow_caller();
        request.send(&mut wire::NoSigPipe(&self.socket)).is_ok()
    }

    /// Send a request and wait for its reply.
    pub fn exchange(
        &mut self,
        mut request: Writer,
        call: &'static str,
    ) -> Result<Vec<u8>, PluginFault> {
        if !self.send(&mut request) || self.socket.flush().is_err() {
            return Err(self.died(call));
        }
        self.receive(call)
    }

    /// Read one reply frame within the time-out.
    pub fn receive(&mut self, call: &'static str) -> Result<Vec<u8>, PluginFault> {
        let mut frame = Vec::new();
        let how = match wire::read_frame(&mut self.replies, &mut frame) {
            Ok(Some(())) => return Ok(frame),
            Ok(None) => Ending::Died,
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                Ending::TimedOut
            }
            Err(e) if e.kind() == ErrorKind::InvalidData => Ending::Garbled(e.to_string()),
            Err(_) => Ending::Died,
        };
        Err(self.process.end(self.index, call, how))
    }

    /// What the child said about this plugin when it started.
    pub fn hello(&mut self) -> Result<Hello, PluginFault> {
        let reply = self.receive("loading")?;
        let mut r = Reader::new(&reply);
        let parsed = (|| -> wire::Got<Hello> {
            r.u8()?;
            match r.u8()? {
                wire::OK => {
                    let api_version = skill_api::ApiVersion {
                        major: r.u32()?,
                        minor: r.u32()?,
                    };
                    Ok(Hello::Plugin {
                        api_version,
                        descriptor: r.descriptor()?,
                    })
                }
                _ => Ok(Hello::Refused(r.str()?)),
            }
        })();
        parsed.map_err(|e| self.garbled("loading", e))
    }
}

/// Put child `pid` on the core the calling thread is on now. Each call is a wake-up of the
/// other side: on the reference VM one across cores costs about 50 µs, one on the same core
/// about 4 µs (docs/experiments.md), which is most of what isolating a plugin costs. The
/// caller itself is left free: a pinned thread would pass its one core on to every thread
/// it starts (the episode workers, the model's threads).
fn pin_with_caller(pid: i32) {
    // SAFETY: plain scheduler calls on a zeroed set and a child of ours.
    unsafe {
        let cpu = libc::sched_getcpu();
        if cpu < 0 {
            return;
        }
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu as usize, &mut set);
        libc::sched_setaffinity(pid, std::mem::size_of::<libc::cpu_set_t>(), &set);
    }
}
