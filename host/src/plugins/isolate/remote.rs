//! The host's side of a plugin child: calls with a deadline, and a death or a time-out turned
//! into a [`PluginFault`] that names the file, the call and the signal.

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, ErrorKind, Write};
use std::os::unix::net::UnixStream;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use skill_api::{
    CellGeometry, CellView, Context, Corner, ExpertStep, ObjectSpec, SceneSpec, SkillDescriptor,
    SkillError,
};

use super::wire::{self, Reader, Request, Writer};
use super::zygote::{Zygote, describe_status};
use crate::plugins::{FaultKind, PluginFault};

/// Lines of a child's stderr kept for the reason of its death.
const TAIL_LINES: usize = 40;

/// How isolated plugins are run.
#[derive(Clone, Copy, Debug)]
pub struct Limits {
    /// Longest a call may take before its child is killed.
    pub timeout: Duration,
    /// Address space a child may take beyond its image at start (bytes; 0: unlimited).
    pub memory: u64,
}

/// One running child.
struct Child {
    pid: i32,
    socket: UnixStream,
    /// The same socket, buffered for reading: a reply frame in one system call.
    replies: BufReader<UnixStream>,
    tail: Arc<Mutex<VecDeque<String>>>,
    /// The stderr forwarder, which ends when the child's stderr closes.
    forwarder: Option<std::thread::JoinHandle<()>>,
    /// The core it is pinned to, with the thread that last called it (-1: none yet).
    cpu: i32,
}

/// The children of one plugin file: idle ones wait here between episodes.
pub struct ChildPool {
    pub path: PathBuf,
    /// The skill's name once known (for faults and forwarded output).
    name: Mutex<String>,
    zygote: Arc<Zygote>,
    limits: Limits,
    idle: Mutex<Vec<Child>>,
}

/// What a child said when it started.
pub enum Hello {
    Plugin {
        api_version: skill_api::ApiVersion,
        descriptor: SkillDescriptor,
    },
    /// The file is not a usable plugin: why.
    Refused(String),
}

impl ChildPool {
    /// Start the first child of `path` and read its hello: the pool and what it said, or
    /// why no child could say anything (it crashed while loading, or hung).
    pub fn open(
        zygote: Arc<Zygote>,
        path: PathBuf,
        limits: Limits,
    ) -> Result<(Arc<ChildPool>, Hello), String> {
        let pool = Arc::new(ChildPool {
            name: Mutex::new(String::new()),
            path,
            zygote,
            limits,
            idle: Mutex::new(Vec::new()),
        });
        let mut child = pool
            .spawn()
            .map_err(|e| format!("could not start its process: {e}"))?;
        let hello = pool.hello(&mut child).map_err(|f| f.message)?;
        if let Hello::Plugin { descriptor, .. } = &hello {
            *pool.name.lock().unwrap() = descriptor.name.to_string();
            pool.idle.lock().unwrap().push(child);
        } else {
            pool.retire(child);
        }
        Ok((pool, hello))
    }

    fn name(&self) -> String {
        self.name.lock().unwrap().clone()
    }

    fn spawn(&self) -> std::io::Result<Child> {
        let s = self.zygote.spawn(&self.path, self.limits.memory)?;
        s.socket.set_read_timeout(Some(self.limits.timeout))?;
        let tail = Arc::new(Mutex::new(VecDeque::new()));
        let lines = tail.clone();
        let file = self
            .path
            .file_name()
            .unwrap_or_default()
            .to_string_lossy()
            .to_string();
        let forwarder = std::thread::spawn(move || {
            for line in BufReader::new(s.stderr).lines() {
                let Ok(line) = line else { break };
                eprintln!("[{file}] {line}");
                let mut t = lines.lock().unwrap();
                if t.len() == TAIL_LINES {
                    t.pop_front();
                }
                t.push_back(line);
            }
        });
        Ok(Child {
            pid: s.pid,
            replies: BufReader::new(s.socket.try_clone()?),
            socket: s.socket,
            tail,
            forwarder: Some(forwarder),
            cpu: -1,
        })
    }

    fn hello(&self, child: &mut Child) -> Result<Hello, PluginFault> {
        let reply = self.receive(child, "loading")?;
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
        parsed.map_err(|e| self.garbled(child, "loading", e))
    }

    /// Read one reply frame within the time-out.
    fn receive(&self, child: &mut Child, call: &'static str) -> Result<Vec<u8>, PluginFault> {
        let mut frame = Vec::new();
        match wire::read_frame(&mut child.replies, &mut frame) {
            Ok(Some(())) => Ok(frame),
            Ok(None) => Err(self.died(child, call)),
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                Err(self.timed_out(child, call))
            }
            Err(e) if e.kind() == ErrorKind::InvalidData => {
                Err(self.garbled(child, call, e.to_string()))
            }
            Err(_) => Err(self.died(child, call)),
        }
    }

    fn fault(&self, kind: FaultKind, call: &'static str, message: String) -> PluginFault {
        PluginFault {
            skill: self.name(),
            path: self.path.clone(),
            call,
            message,
            kind,
        }
    }

    /// The child ended: reap it and say how, with the last thing it printed.
    fn died(&self, child: &mut Child, call: &'static str) -> PluginFault {
        let status = self.zygote.reap(child.pid);
        let tail = self.tail_of(child);
        let how = match status {
            Ok(s) => describe_status(s),
            Err(e) => format!("its process was lost ({e})"),
        };
        let message = match tail {
            Some(t) => format!("the plugin's process died: {how}; it printed `{t}`"),
            None => format!("the plugin's process died: {how}"),
        };
        self.fault(FaultKind::Crashed, call, message)
    }

    fn timed_out(&self, child: &mut Child, call: &'static str) -> PluginFault {
        // SAFETY: signalling a process this host started (through the zygote).
        unsafe { libc::kill(child.pid, libc::SIGKILL) };
        let _ = self.zygote.reap(child.pid);
        let secs = self.limits.timeout.as_secs_f64();
        self.fault(
            FaultKind::TimedOut,
            call,
            format!("did not return within {secs} s (--plugin-timeout); its process was killed"),
        )
    }

    fn garbled(&self, child: &mut Child, call: &'static str, e: String) -> PluginFault {
        // SAFETY: as in `timed_out`.
        unsafe { libc::kill(child.pid, libc::SIGKILL) };
        let _ = self.zygote.reap(child.pid);
        self.fault(
            FaultKind::Crashed,
            call,
            format!("its process sent a malformed reply ({e}) and was killed"),
        )
    }

    /// Join the child's stderr forwarder (its pipe is closed once it is dead) and give its
    /// last line.
    fn tail_of(&self, child: &mut Child) -> Option<String> {
        if let Some(f) = child.forwarder.take() {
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
        child
            .tail
            .lock()
            .unwrap()
            .iter()
            .rev()
            .find(informative)
            .cloned()
    }

    /// End a child that is no longer wanted: closing its socket ends its loop.
    fn retire(&self, child: Child) {
        let pid = child.pid;
        drop(child.socket);
        drop(child.replies);
        let _ = self.zygote.reap(pid);
    }

    /// A fresh instance: an idle child told `new`, or a new child.
    pub fn instantiate(self: &Arc<Self>) -> Result<RemoteSkill, PluginFault> {
        let idle = self.idle.lock().unwrap().pop();
        let mut child = match idle {
            Some(c) => c,
            None => {
                let mut c = self.spawn().map_err(|e| {
                    self.fault(
                        FaultKind::Crashed,
                        "new",
                        format!("could not start its process: {e}"),
                    )
                })?;
                match self.hello(&mut c)? {
                    Hello::Plugin { .. } => c,
                    Hello::Refused(why) => {
                        self.retire(c);
                        return Err(self.fault(FaultKind::Crashed, "new", why));
                    }
                }
            }
        };
        let mut skill = RemoteSkill {
            pool: self.clone(),
            child: None,
            tests: None,
        };
        let reply = skill.exchange(&mut child, Writer::frame(Request::New as u8), "new")?;
        skill.child = Some(child);
        skill.decode(&reply, "new", |_| Ok(()))?;
        Ok(skill)
    }
}

/// Keep `child` on the calling thread's core: an episode can be stepped by another worker
/// than the one that started it (a core of its own each), and a call across cores costs
/// ten times one within a core. Checking is a vDSO read; moving, one system call.
fn follow_caller(child: &mut Child) {
    // SAFETY: reads the calling thread's current CPU.
    let cpu = unsafe { libc::sched_getcpu() };
    if cpu != child.cpu {
        pin_with_caller(child.pid);
        child.cpu = cpu;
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

/// Pin the calling thread to the `i`-th core the process may run on (modulo their number):
/// what a pool of workers that talk to isolated plugins does, so that each has a core of
/// its own. The cores are the main thread's, which is never pinned.
pub fn pin_worker(i: usize) {
    // SAFETY: as in `pin_with_caller`; the main thread's id is the process's.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        let size = std::mem::size_of::<libc::cpu_set_t>();
        if libc::sched_getaffinity(libc::getpid(), size, &mut set) != 0 {
            return;
        }
        let cpus: Vec<usize> = (0..libc::CPU_SETSIZE as usize)
            .filter(|&c| libc::CPU_ISSET(c, &set))
            .collect();
        if cpus.len() < 2 {
            return;
        }
        libc::CPU_ZERO(&mut set);
        libc::CPU_SET(cpus[i % cpus.len()], &mut set);
        libc::sched_setaffinity(0, size, &set);
    }
}

/// What a skill's tests said about one view: its success, and each segment's.
type TestResults = (Result<bool, SkillError>, Vec<Result<bool, SkillError>>);

/// The results of one [`Request::Tests`], [`Request::TestsAct`] or [`Request::TestsMany`],
/// for the views they were asked on.
struct Tests {
    /// One view, but for a `TestsMany`.
    views: Vec<CellView>,
    /// Whether the request was a `TestsAct` (its reply then carries whether it acted).
    with_act: bool,
    /// Whether the request was a `TestsMany` (its reply then counts its views).
    many: bool,
    /// One for each view; `None` while the request is in flight.
    results: Option<Vec<TestResults>>,
    /// The child acted on the view after its tests: the reply is the next frame, which
    /// [`RemoteSkill::act`] reads.
    acted: bool,
}

impl Tests {
    fn covers(&self, view: &CellView) -> bool {
        self.views.iter().any(|v| v == view)
    }

    /// Whether it was asked on `view` alone (as a `TestsAct` on `view` is).
    fn only(&self, view: &CellView) -> bool {
        self.views.len() == 1 && self.views[0] == *view
    }
}

/// One instance of a skill, in its own child.
pub struct RemoteSkill {
    pool: Arc<ChildPool>,
    /// `None` once the child has died or was killed: every later call fails at once.
    child: Option<Child>,
    tests: Option<Tests>,
}

impl Drop for RemoteSkill {
    fn drop(&mut self) {
        if let Some(child) = self.child.take() {
            // A reply still in flight would answer the next episode's first call.
            self.child = Some(child);
            if self.settle().is_err() || self.tests.as_ref().is_some_and(|t| t.acted) {
                return;
            }
            if let Some(child) = self.child.take() {
                self.pool.idle.lock().unwrap().push(child);
            }
        }
    }
}

impl RemoteSkill {
    /// Send a request and wait for its reply; the child is consumed when it fails.
    fn exchange(
        &self,
        child: &mut Child,
        mut request: Writer,
        call: &'static str,
    ) -> Result<Vec<u8>, PluginFault> {
        follow_caller(child);
        if request
            .send(&mut child.socket)
            .and_then(|()| child.socket.flush())
            .is_err()
        {
            return Err(self.pool.died(child, call));
        }
        self.pool.receive(child, call)
    }

    fn gone(&self, call: &'static str) -> PluginFault {
        self.pool.fault(
            FaultKind::Crashed,
            call,
            "the plugin's process died earlier in this episode".into(),
        )
    }

    /// Wait for a tests reply still in flight, so that the next reply read is this call's.
    fn settle(&mut self) -> Result<(), PluginFault> {
        if self.tests.as_ref().is_some_and(|t| t.acted) {
            // An act nobody took (the scorer moved past this skill): read it off the wire.
            self.tests.as_mut().expect("checked").acted = false;
            self.read_act()?;
        }
        self.settle_tests()
    }

    /// Wait for a tests reply still in flight (not the act that may follow it).
    fn settle_tests(&mut self) -> Result<(), PluginFault> {
        if let Some(t) = &self.tests
            && t.results.is_none()
        {
            let mut child = self.child.take().ok_or_else(|| self.gone("success"))?;
            let reply = self.pool.receive(&mut child, "success")?;
            self.child = Some(child);
            let (with_act, many, asked) = (t.with_act, t.many, t.views.len());
            let (results, acted) = self.decode(&reply, "success", |r| {
                let one = |r: &mut Reader| -> wire::Got<TestResults> {
                    let success = r.result(|r| r.bool())?;
                    let n = r.u32()?;
                    let segments = (0..n)
                        .map(|_| r.result(|r| r.bool()))
                        .collect::<wire::Got<_>>()?;
                    Ok((success, segments))
                };
                let results = if many {
                    let n = r.u32()? as usize;
                    if n != asked {
                        return Err(format!("{n} views' tests for the {asked} asked"));
                    }
                    (0..n).map(|_| one(r)).collect::<wire::Got<Vec<_>>>()?
                } else {
                    vec![one(r)?]
                };
                let acted = with_act && r.bool()?;
                Ok((results, acted))
            })?;
            let t = self.tests.as_mut().expect("checked");
            t.results = Some(results);
            t.acted = acted;
        }
        Ok(())
    }

    /// The reply to the `act` a `TestsAct` ran.
    fn read_act(&mut self) -> Result<ExpertStep, PluginFault> {
        let mut child = self.child.take().ok_or_else(|| self.gone("act"))?;
        let reply = self.pool.receive(&mut child, "act")?;
        self.child = Some(child);
        self.decode(&reply, "act", |r| r.expert_step())
    }

    /// A call and its decoded value.
    fn call<T>(
        &mut self,
        request: Writer,
        call: &'static str,
        get: impl FnOnce(&mut Reader) -> wire::Got<T>,
    ) -> Result<T, PluginFault> {
        self.settle()?;
        let mut child = self.child.take().ok_or_else(|| self.gone(call))?;
        let reply = self.exchange(&mut child, request, call)?;
        self.child = Some(child);
        self.decode(&reply, call, get)
    }

    /// Decode a reply: `OK` and a value, or the skill's own error.
    fn decode<T>(
        &mut self,
        reply: &[u8],
        call: &'static str,
        get: impl FnOnce(&mut Reader) -> wire::Got<T>,
    ) -> Result<T, PluginFault> {
        let mut r = Reader::new(reply);
        let value = r
            .u8()
            .and_then(|_| r.result(get))
            .and_then(|v| r.end().map(|()| v));
        match value {
            Ok(Ok(v)) => Ok(v),
            Ok(Err(e)) => Err(self.pool.fault(FaultKind::Error, call, e.to_string())),
            Err(e) => {
                let mut child = self.child.take().expect("a reply came from a child");
                Err(self.pool.garbled(&mut child, call, e))
            }
        }
    }

    pub fn descriptor(&mut self) -> Result<SkillDescriptor, PluginFault> {
        self.call(
            Writer::frame(Request::Descriptor as u8),
            "descriptor",
            |r| r.descriptor(),
        )
    }

    pub fn sample_scene(
        &mut self,
        seed: u64,
        object: &ObjectSpec,
        cell: &CellGeometry,
        goal: Corner,
    ) -> Result<SceneSpec, PluginFault> {
        let mut w = Writer::frame(Request::SampleScene as u8);
        w.u64(seed);
        w.object_spec(object);
        w.geometry(cell);
        w.corner(goal);
        self.call(w, "sample_scene", |r| r.scene())
    }

    pub fn set_context(&mut self, context: &Context) -> Result<(), PluginFault> {
        self.tests = None;
        let mut w = Writer::frame(Request::SetContext as u8);
        w.context(context);
        self.call(w, "set_context", |_| Ok(()))
    }

    pub fn reset(&mut self, view: &CellView) -> Result<(), PluginFault> {
        self.tests = None;
        let mut w = Writer::frame(Request::Reset as u8);
        w.view(view);
        let r = self.call(w, "reset", |_| Ok(()));
        self.tests = None;
        r
    }

    pub fn act(&mut self, view: &CellView) -> Result<ExpertStep, PluginFault> {
        if self
            .tests
            .as_ref()
            .is_some_and(|t| t.only(view) && t.with_act)
        {
            self.settle_tests()?;
            if self.tests.take().is_some_and(|t| t.acted) {
                return self.read_act();
            }
        }
        let mut w = Writer::frame(Request::Act as u8);
        w.view(view);
        let r = self.call(w, "act", |r| r.expert_step());
        // `act` may change what the tests say about any view.
        self.tests = None;
        r
    }

    /// Ask for `view`'s tests (success and every segment's) without waiting for them: the
    /// scorer asks several skills about one view, and their children answer in parallel.
    /// Nothing is sent while another reply is in flight; a failure here shows in the call
    /// that reads the tests.
    pub fn prefetch_tests(&mut self, view: &CellView) {
        self.prefetch(view, None);
    }

    /// [`prefetch_tests`](Self::prefetch_tests), and have the child `act` on `view` right
    /// after them (unless `unless_success` and the success test held), so that a control
    /// step is one exchange. The caller asks only when it will act on `view` whatever the
    /// other skills' tests say, or when, if they make it not act, this skill is never
    /// called again in the episode (a later skill's test held: the task went past it).
    pub fn prefetch_act(&mut self, view: &CellView, unless_success: bool) {
        self.prefetch(view, Some(unless_success));
    }

    /// Ask for the tests of every view in `views` in one request, without waiting for them:
    /// the views of a model's steps up to its next inference, which the scorer then reads
    /// one by one. While no `act` runs a skill's tests read the view alone, so asking them
    /// ahead gives what asking step by step would, in one exchange instead of one a step.
    /// Nothing is sent while another reply is in flight, or when the views already asked
    /// cover these.
    pub fn prefetch_tests_many(&mut self, views: &[CellView]) {
        let covered = |t: &Tests| t.results.is_none() || views.iter().all(|v| t.covers(v));
        if views.is_empty()
            || views.len() > wire::MAX_VIEWS as usize
            || self.tests.as_ref().is_some_and(covered)
        {
            return;
        }
        let Some(child) = self.child.as_mut() else {
            return;
        };
        follow_caller(child);
        let mut w = Writer::frame(Request::TestsMany as u8);
        w.u32(views.len() as u32);
        for v in views {
            w.view(v);
        }
        self.tests = w.send(&mut child.socket).is_ok().then(|| Tests {
            views: views.to_vec(),
            with_act: false,
            many: true,
            results: None,
            acted: false,
        });
    }

    fn prefetch(&mut self, view: &CellView, act: Option<bool>) {
        if self
            .tests
            .as_ref()
            .is_some_and(|t| t.covers(view) || t.results.is_none())
        {
            return;
        }
        let Some(child) = self.child.as_mut() else {
            return;
        };
        follow_caller(child);
        let mut w = match act {
            None => Writer::frame(Request::Tests as u8),
            Some(_) => Writer::frame(Request::TestsAct as u8),
        };
        w.view(view);
        if let Some(unless_success) = act {
            w.bool(unless_success);
        }
        self.tests = w.send(&mut child.socket).is_ok().then(|| Tests {
            views: vec![*view],
            with_act: act.is_some(),
            many: false,
            results: None,
            acted: false,
        });
    }

    /// The tests of `view`, from the cache when they were asked for already.
    fn tests(&mut self, view: &CellView) -> Result<&TestResults, PluginFault> {
        if self.tests.as_ref().is_none_or(|t| !t.covers(view)) {
            self.settle()?;
            self.tests = None;
            self.prefetch_tests(view);
            if self.tests.is_none() {
                // The request could not be sent: the child is gone.
                let mut child = self.child.take().ok_or_else(|| self.gone("success"))?;
                return Err(self.pool.died(&mut child, "success"));
            }
        }
        self.settle_tests()?;
        let t = self.tests.as_ref().expect("asked");
        let i = t.views.iter().position(|v| v == view).expect("covered");
        Ok(&t.results.as_ref().expect("settled")[i])
    }

    pub fn success(&mut self, view: &CellView) -> Result<bool, PluginFault> {
        let pool = self.pool.clone();
        match &self.tests(view)?.0 {
            Ok(b) => Ok(*b),
            Err(e) => Err(pool.fault(FaultKind::Error, "success", e.to_string())),
        }
    }

    pub fn segment_success(&mut self, view: &CellView, segment: u32) -> Result<bool, PluginFault> {
        let pool = self.pool.clone();
        match self.tests(view)?.1.get(segment as usize) {
            Some(Ok(b)) => Ok(*b),
            Some(Err(e)) => Err(pool.fault(FaultKind::Error, "segment_success", e.to_string())),
            None => Err(pool.fault(
                FaultKind::Error,
                "segment_success",
                format!("segment {segment} does not exist"),
            )),
        }
    }
}
