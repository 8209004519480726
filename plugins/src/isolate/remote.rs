//! The host's side of isolated plugins: the pools that start and keep children, and
//! [`RemoteSkill`], an instance in a child, a drop-in for an in-process skill.
//!
//! An episode's isolated skills share one child, each over a connection of its own: a
//! model's chunk then wakes one process, not one per skill, and the children an eval
//! starts are one per episode in flight rather than one per skill instance. A fault in any
//! of them fails that episode, which the others of the episode would have failed with
//! anyway; the page the child writes before each call names the plugin that did it.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use skill_api::{
    CellGeometry, CellView, Context, Corner, ExpertStep, ObjectSpec, SceneSpec, SkillDescriptor,
    SkillError,
};

use super::child::{Child, Hello, Member, Process};
use super::wire::{self, Reader, Request, Writer};
use super::zygote::{MAX_MEMBERS, Zygote};
use crate::{FaultKind, PluginFault};

/// How isolated plugins are run.
#[derive(Clone, Copy, Debug)]
pub struct Limits {
    /// Longest a call may take before its child is killed.
    pub timeout: Duration,
    /// Address space a child may take beyond its image at start (bytes; 0: unlimited).
    pub memory: u64,
}

/// One isolated plugin file: checked once in a child of its own when it is opened; its
/// instances then live in the children of [`instantiate_group`].
pub struct ChildPool {
    pub path: PathBuf,
    /// The skill's name, from its hello (empty for a file that is not a usable plugin).
    name: String,
    zygote: Arc<Zygote>,
    limits: Limits,
}

impl ChildPool {
    /// Start a child for `path` and read its hello: the pool and what it said, or why no
    /// child could say anything (it crashed while loading, or hung).
    pub fn open(
        zygote: Arc<Zygote>,
        path: PathBuf,
        limits: Limits,
    ) -> Result<(Arc<ChildPool>, Hello), String> {
        let member = Member {
            path: path.clone(),
            name: String::new(),
        };
        let mut children = Process::spawn(&zygote, limits, vec![member])
            .map_err(|e| format!("could not start its process: {e}"))?;
        let hello = children[0].hello().map_err(|f| f.message)?;
        Ok((Self::opened(&zygote, path, limits, &hello), hello))
    }

    /// [`open`](Self::open) for each of `paths`, checked together in one child when all of
    /// them load there (a process start, rather than one each); should that child die or
    /// hang, each file is opened again in a child of its own, which names the one at fault.
    pub fn open_all(
        zygote: Arc<Zygote>,
        paths: &[PathBuf],
        limits: Limits,
    ) -> Vec<Result<(Arc<ChildPool>, Hello), String>> {
        let mut opened = Vec::with_capacity(paths.len());
        for part in paths.chunks(MAX_MEMBERS) {
            let together = (part.len() > 1)
                .then(|| Self::open_together(&zygote, part, limits))
                .flatten();
            match together {
                Some(hellos) => opened.extend(part.iter().zip(hellos).map(|(path, hello)| {
                    let pool = Self::opened(&zygote, path.clone(), limits, &hello);
                    Ok((pool, hello))
                })),
                None => opened.extend(
                    part.iter()
                        .map(|p| Self::open(zygote.clone(), p.clone(), limits)),
                ),
            }
        }
        opened
    }

    /// Every file's hello from one child, or `None` if it could not say them all.
    fn open_together(
        zygote: &Arc<Zygote>,
        paths: &[PathBuf],
        limits: Limits,
    ) -> Option<Vec<Hello>> {
        let members = paths
            .iter()
            .map(|path| Member {
                path: path.clone(),
                name: String::new(),
            })
            .collect();
        let mut children = Process::spawn(zygote, limits, members).ok()?;
        children.iter_mut().map(|c| c.hello().ok()).collect()
    }

    fn opened(
        zygote: &Arc<Zygote>,
        path: PathBuf,
        limits: Limits,
        hello: &Hello,
    ) -> Arc<ChildPool> {
        let name = match hello {
            Hello::Plugin { descriptor, .. } => descriptor.name.to_string(),
            Hello::Refused(_) => String::new(),
        };
        Arc::new(ChildPool {
            name,
            path,
            zygote: zygote.clone(),
            limits,
        })
    }

    fn fault(&self, kind: FaultKind, call: &'static str, message: String) -> PluginFault {
        PluginFault {
            skill: self.name.clone(),
            path: self.path.clone(),
            call,
            message,
            kind,
        }
    }

    fn member(&self) -> Member {
        Member {
            path: self.path.clone(),
            name: self.name.clone(),
        }
    }
}

/// The children started ahead for one sequence of plugin files, never used yet.
struct GroupPool {
    members: Vec<Member>,
    idle: Mutex<Vec<Vec<Child>>>,
}

/// Every sequence's pool, so that an episode takes a child started for it ahead.
static GROUPS: Mutex<Vec<Arc<GroupPool>>> = Mutex::new(Vec::new());

/// Fresh instances of the isolated plugins `pools` (an episode's, in sequence order),
/// served by as few children as they take (one, up to 16 plugins): children of their own,
/// started ahead by [`prestart_group`] or now, never ones an earlier episode used, so that
/// nothing a plugin keeps in its statics, leaks or allocates carries from one episode
/// into the next (its result would then depend on which episodes ran before it in that
/// child, and its memory limit would be spent by them).
pub fn instantiate_group(pools: &[Arc<ChildPool>]) -> Result<Vec<RemoteSkill>, PluginFault> {
    let mut skills = Vec::with_capacity(pools.len());
    for part in pools.chunks(MAX_MEMBERS) {
        skills.extend(instantiate_one_child(part)?);
    }
    Ok(skills)
}

/// The pool of the children serving the sequence of plugins `members`.
fn group_of(members: &[Member]) -> Arc<GroupPool> {
    let mut groups = GROUPS.lock().unwrap();
    if let Some(g) = groups.iter().find(|g| g.members == members) {
        return g.clone();
    }
    let g = Arc::new(GroupPool {
        members: members.to_vec(),
        idle: Mutex::new(Vec::new()),
    });
    groups.push(g.clone());
    g
}

/// A new child serving `pools`, each plugin loaded and its hello read.
fn spawn_child(pools: &[Arc<ChildPool>], members: Vec<Member>) -> Result<Vec<Child>, PluginFault> {
    let (zygote, limits) = (&pools[0].zygote, pools[0].limits);
    let mut children = Process::spawn(zygote, limits, members).map_err(|e| {
        pools[0].fault(
            FaultKind::Crashed,
            "new",
            format!("could not start its process: {e}"),
        )
    })?;
    for c in &mut children {
        if let Hello::Refused(why) = c.hello()? {
            return Err(c.fault(FaultKind::Crashed, "new", why));
        }
    }
    Ok(children)
}

/// Start, on a thread of their own, the children the next `episodes` episodes of the
/// isolated plugins `pools` will take, keeping at most `ahead` of them idle: a run calls
/// this before its first episode (and before loading its model, so that the starts overlap
/// the load), and an episode then rarely waits for its child to start. A child that fails
/// to start ends this; the episode that would have taken it starts its own and reports
/// the fault.
pub fn prestart_group(pools: &[Arc<ChildPool>], episodes: usize, ahead: usize) {
    if pools.is_empty() || episodes == 0 || ahead == 0 {
        return;
    }
    let pools = pools.to_vec();
    std::thread::spawn(move || {
        let parts: Vec<(&[Arc<ChildPool>], Arc<GroupPool>)> = pools
            .chunks(MAX_MEMBERS)
            .map(|part| {
                let members: Vec<Member> = part.iter().map(|p| p.member()).collect();
                (part, group_of(&members))
            })
            .collect();
        for _ in 0..episodes {
            for (part, group) in &parts {
                while group.idle.lock().unwrap().len() >= ahead {
                    std::thread::sleep(Duration::from_millis(1));
                }
                match spawn_child(part, group.members.clone()) {
                    Ok(children) => group.idle.lock().unwrap().push(children),
                    Err(_) => return,
                }
            }
        }
    });
}

fn instantiate_one_child(pools: &[Arc<ChildPool>]) -> Result<Vec<RemoteSkill>, PluginFault> {
    let members: Vec<Member> = pools.iter().map(|p| p.member()).collect();
    let group = group_of(&members);
    let idle = group.idle.lock().unwrap().pop();
    let mut children = match idle {
        Some(c) => c,
        None => spawn_child(pools, members)?,
    };
    let mut skills = Vec::with_capacity(children.len());
    for mut child in children.drain(..) {
        let reply = child.exchange(Writer::frame(Request::New as u8), "new")?;
        let mut skill = RemoteSkill {
            process: child.process.clone(),
            index: child.index,
            child: Some(child),
            tests: None,
        };
        skill.decode(&reply, "new", Request::New, |_| Ok(()))?;
        skills.push(skill);
    }
    Ok(skills)
}

/// What a skill's tests said about one view: its success, and each segment's.
type TestResults = (Result<bool, SkillError>, Vec<Result<bool, SkillError>>);

/// One view's tests as a reply carries them (see `serve::write_tests`).
fn read_tests(r: &mut Reader) -> wire::Got<TestResults> {
    let success = r.result(|r| r.bool())?;
    let n = r.u32()?;
    let segments = (0..n)
        .map(|_| r.result(|r| r.bool()))
        .collect::<wire::Got<_>>()?;
    Ok((success, segments))
}

/// The tests of `asked` views as a `TestsMany` reply (or a part of a `TestsGroup` one)
/// carries them: their count, then each view's.
fn read_tests_many(r: &mut Reader, asked: usize) -> wire::Got<Vec<TestResults>> {
    let n = r.u32()? as usize;
    if n != asked {
        return Err(format!("{n} views' tests for the {asked} asked"));
    }
    (0..n).map(|_| read_tests(r)).collect()
}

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

/// One instance of a skill, in a child (which may serve the episode's other isolated
/// skills too, each over its own connection).
pub struct RemoteSkill {
    process: Arc<Process>,
    /// Which of the process's plugins this is.
    index: usize,
    /// `None` once the child has died or was killed: every later call fails at once.
    child: Option<Child>,
    tests: Option<Tests>,
}

impl RemoteSkill {
    fn fault(&self, kind: FaultKind, call: &'static str, message: String) -> PluginFault {
        self.process.fault(self.index, kind, call, message)
    }

    /// A call after the child was lost: the fault that ended it.
    fn gone(&self, call: &'static str) -> PluginFault {
        self.process.ended().unwrap_or_else(|| {
            self.fault(
                FaultKind::Crashed,
                call,
                "the plugin's process died earlier in this episode".into(),
            )
        })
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
            let reply = child.receive("success")?;
            self.child = Some(child);
            let (with_act, many, asked) = (t.with_act, t.many, t.views.len());
            let asked_as = match (many, with_act) {
                (true, _) => Request::TestsMany,
                (false, true) => Request::TestsAct,
                (false, false) => Request::Tests,
            };
            let (results, acted) = self.decode(&reply, "success", asked_as, |r| {
                let results = if many {
                    read_tests_many(r, asked)?
                } else {
                    vec![read_tests(r)?]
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
        let reply = child.receive("act")?;
        self.child = Some(child);
        self.decode(&reply, "act", Request::Act, |r| r.expert_step())
    }

    /// A call and its decoded value.
    fn call<T>(
        &mut self,
        request: Writer,
        call: &'static str,
        get: impl FnOnce(&mut Reader) -> wire::Got<T>,
    ) -> Result<T, PluginFault> {
        self.settle()?;
        let asked = request.tag();
        let mut child = self.child.take().ok_or_else(|| self.gone(call))?;
        let reply = child.exchange(request, call)?;
        self.child = Some(child);
        self.decode(&reply, call, asked, get)
    }

    /// Decode a reply to `asked`: its tag, then `OK` and a value, or the skill's own error.
    /// A reply tagged for another request (a child out of step with the host, or one that
    /// writes what it likes) is garbled, not read as this one's.
    fn decode<T>(
        &mut self,
        reply: &[u8],
        call: &'static str,
        asked: Request,
        get: impl FnOnce(&mut Reader) -> wire::Got<T>,
    ) -> Result<T, PluginFault> {
        let mut r = Reader::new(reply);
        let value = r
            .u8()
            .and_then(|tag| wire::expect_tag(tag, asked))
            .and_then(|()| r.result(get))
            .and_then(|v| r.end().map(|()| v));
        match value {
            Ok(Ok(v)) => Ok(v),
            Ok(Err(e)) => Err(self.fault(FaultKind::Error, call, e.to_string())),
            Err(e) => {
                let child = self.child.take().expect("a reply came from a child");
                Err(child.garbled(call, e))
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
        let mut w = Writer::frame(Request::TestsMany as u8);
        w.u32(views.len() as u32);
        for v in views {
            w.view(v);
        }
        self.tests = child.send(&mut w).then(|| Tests {
            views: views.to_vec(),
            with_act: false,
            many: true,
            results: None,
            acted: false,
        });
    }

    /// Whether this skill and `other` are served by one child.
    pub fn shares_child_with(&self, other: &RemoteSkill) -> bool {
        Arc::ptr_eq(&self.process, &other.process)
    }

    /// [`prefetch_tests_many`](Self::prefetch_tests_many) for several skills served by one
    /// child (see [`shares_child_with`](Self::shares_child_with)), in one exchange: one
    /// request on the first one's connection and one reply with every skill's results,
    /// read at once (the caller reads them next). A fault is left for the calls that read
    /// the tests, which find the child gone and say why.
    pub fn prefetch_tests_group(skills: &mut [&mut RemoteSkill], views: &[CellView]) {
        let idle = |s: &RemoteSkill| {
            s.child.is_some()
                && s.tests
                    .as_ref()
                    .is_none_or(|t| t.results.is_some() && !t.acted)
        };
        let covered = |s: &RemoteSkill| {
            s.tests
                .as_ref()
                .is_some_and(|t| views.iter().all(|v| t.covers(v)))
        };
        if skills.len() < 2
            || views.is_empty()
            || views.len() > wire::MAX_VIEWS as usize
            || !skills.iter().all(|s| idle(s) && !covered(s))
        {
            for s in skills {
                s.prefetch_tests_many(views);
            }
            return;
        }
        let mut w = Writer::frame(Request::TestsGroup as u8);
        w.u32(skills.len() as u32);
        for s in skills.iter() {
            w.u32(s.index as u32);
        }
        w.u32(views.len() as u32);
        for v in views {
            w.view(v);
        }
        let first = &mut skills[0];
        let mut child = first.child.take().expect("checked idle");
        let Ok(reply) = child.exchange(w, "success") else {
            return;
        };
        first.child = Some(child);
        let asked = views.len();
        let mut r = Reader::new(&reply);
        let parsed = (|| -> wire::Got<Vec<Option<Vec<TestResults>>>> {
            wire::expect_tag(r.u8()?, Request::TestsGroup)?;
            if r.u8()? != wire::OK {
                return Err("a group's tests refused".into());
            }
            let got = (0..skills.len())
                .map(|_| Ok(r.result(|r| read_tests_many(r, asked))?.ok()))
                .collect::<wire::Got<Vec<_>>>()?;
            r.end()?;
            Ok(got)
        })();
        match parsed {
            Ok(got) => {
                for (s, results) in skills.iter_mut().zip(got) {
                    // A skill whose part was refused is asked alone, and refused again.
                    s.tests = results.map(|results| Tests {
                        views: views.to_vec(),
                        with_act: false,
                        many: true,
                        results: Some(results),
                        acted: false,
                    });
                }
            }
            Err(e) => {
                let child = skills[0].child.take().expect("a reply came from a child");
                let _ = child.garbled("success", e);
            }
        }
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
        let mut w = match act {
            None => Writer::frame(Request::Tests as u8),
            Some(_) => Writer::frame(Request::TestsAct as u8),
        };
        w.view(view);
        if let Some(unless_success) = act {
            w.bool(unless_success);
        }
        self.tests = child.send(&mut w).then(|| Tests {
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
                let child = self.child.take().ok_or_else(|| self.gone("success"))?;
                return Err(child.died("success"));
            }
        }
        self.settle_tests()?;
        let t = self.tests.as_ref().expect("asked");
        let i = t.views.iter().position(|v| v == view).expect("covered");
        Ok(&t.results.as_ref().expect("settled")[i])
    }

    pub fn success(&mut self, view: &CellView) -> Result<bool, PluginFault> {
        let (process, index) = (self.process.clone(), self.index);
        match &self.tests(view)?.0 {
            Ok(b) => Ok(*b),
            Err(e) => Err(process.fault(index, FaultKind::Error, "success", e.to_string())),
        }
    }

    pub fn segment_success(&mut self, view: &CellView, segment: u32) -> Result<bool, PluginFault> {
        let (process, index) = (self.process.clone(), self.index);
        match self.tests(view)?.1.get(segment as usize) {
            Some(Ok(b)) => Ok(*b),
            Some(Err(e)) => {
                Err(process.fault(index, FaultKind::Error, "segment_success", e.to_string()))
            }
            None => Err(process.fault(
                index,
                FaultKind::Error,
                "segment_success",
                format!("segment {segment} does not exist"),
            )),
        }
    }
}
