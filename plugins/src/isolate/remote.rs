//! [`RemoteSkill`]: an instance of a skill in a child, a drop-in for an in-process skill
//! (the children it lives in come from `pool.rs`).

use std::sync::Arc;

use skill_api::{
    CellGeometry, CellView, Context, Corner, ExpertStep, ObjectSpec, SceneSpec, SkillDescriptor,
    SkillError,
};

use super::child::{Child, Process};
use super::wire::{self, Reader, Request, Writer};
use crate::{FaultKind, PluginFault};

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
    /// The instance that `child` makes of its plugin (the `New` call).
    pub(super) fn new(mut child: Child) -> Result<RemoteSkill, PluginFault> {
        let reply = child.exchange(Writer::frame(Request::New as u8), "new")?;
        let mut skill = RemoteSkill {
            process: child.process.clone(),
            index: child.index,
            child: Some(child),
            tests: None,
        };
        skill.decode(&reply, "new", Request::New, |_| Ok(()))?;
        Ok(skill)
    }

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
