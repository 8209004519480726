//! The plugin-host mode: one child process serving the isolated plugins of one episode,
//! each over a socket of its own, one instance of each at a time.
//!
//! The child loads the plugins itself (the host never maps an isolated plugin), says hello
//! on each socket with that plugin's descriptor or the reason it did not load, then answers
//! requests, whichever socket they come on, until the host closes a socket. Before each
//! call into a plugin it writes which one on the page it shares with the host, so that a
//! death or a hang is named by plugin. Whatever a plugin does to this process (a wild
//! write, an abort, an endless loop, an allocation too many) ends or stalls this process
//! and its episode only.

use std::io::{BufReader, Write};
use std::os::fd::{AsRawFd, OwnedFd};
use std::os::unix::net::UnixStream;
use std::path::PathBuf;

use skill_api::SkillError;

use super::wire::{self, Reader, Request, Writer};
use super::zygote::CallPage;
use crate::{Plugin, SkillHandle, registry};

/// Bytes of this process's address space now, from `/proc/self/statm`.
fn address_space() -> Option<u64> {
    let statm = std::fs::read_to_string("/proc/self/statm").ok()?;
    let pages: u64 = statm.split_whitespace().next()?.parse().ok()?;
    // SAFETY: a plain query.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) } as u64;
    Some(pages * page)
}

/// Set up the child's process (its stdio, its limits, its parent's death) and serve.
pub fn child_main(
    paths: &[PathBuf],
    sockets: Vec<UnixStream>,
    stderr: OwnedFd,
    memory: u64,
    page: CallPage,
) -> i32 {
    // SAFETY: plain system calls on descriptors this process owns, in a single thread.
    unsafe {
        libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
        libc::signal(libc::SIGINT, libc::SIG_IGN);
        // What the plugin prints, on either stream, goes to the host through the pipe; the
        // protocol has a socket of its own, so a `println!` cannot corrupt it.
        libc::dup2(stderr.as_raw_fd(), 2);
        libc::dup2(stderr.as_raw_fd(), 1);
        let null = libc::open(c"/dev/null".as_ptr(), libc::O_RDONLY);
        if null >= 0 {
            libc::dup2(null, 0);
            libc::close(null);
        }
    }
    drop(stderr);
    // A backtrace of this large binary takes seconds to symbolise, and says nothing of the
    // plugin's own code: the reason is the message before it.
    // SAFETY: the child is single-threaded; nothing reads the environment concurrently.
    unsafe { std::env::set_var("RUST_BACKTRACE", "0") };
    if memory > 0
        && let Some(now) = address_space()
    {
        let limit = libc::rlimit {
            rlim_cur: now + memory,
            rlim_max: now + memory,
        };
        // SAFETY: setting this process's own limit.
        unsafe { libc::setrlimit(libc::RLIMIT_AS, &limit) };
    }
    match serve(paths, sockets, &page) {
        Ok(()) => 0,
        Err(e) => {
            let files: Vec<_> = paths.iter().map(|p| p.display().to_string()).collect();
            eprintln!("plugin host for {}: {e}", files.join(", "));
            1
        }
    }
}

/// One plugin the child serves, over a socket of its own.
struct Member {
    plugin: Result<Plugin, String>,
    skill: Option<SkillHandle>,
    input: BufReader<UnixStream>,
    out: UnixStream,
}

fn serve(paths: &[PathBuf], sockets: Vec<UnixStream>, page: &CallPage) -> std::io::Result<()> {
    // A file asked for twice (a skill twice in a sequence) is loaded once.
    let mut loaded: Vec<(&PathBuf, Result<Plugin, String>)> = Vec::new();
    let mut members = Vec::with_capacity(paths.len());
    for (path, socket) in paths.iter().zip(sockets) {
        let plugin = match loaded.iter().find(|(p, _)| *p == path) {
            Some((_, plugin)) => plugin.clone(),
            None => {
                page.enter(Some(members.len()), 0);
                let plugin = registry::load(path);
                page.enter(None, 0);
                loaded.push((path, plugin.clone()));
                plugin
            }
        };
        members.push(Member {
            plugin,
            skill: None,
            out: socket.try_clone()?,
            input: BufReader::new(socket),
        });
    }
    // Hello on each socket: the descriptor, or why the file is not a usable plugin.
    for m in &mut members {
        let mut hello = Writer::frame(0);
        match &m.plugin {
            Ok(p) => {
                hello.u8(wire::OK);
                hello.u32(p.api_version.major);
                hello.u32(p.api_version.minor);
                hello.descriptor(&p.descriptor);
            }
            Err(reason) => {
                hello.u8(wire::INVALID);
                hello.str(reason);
            }
        }
        hello.send(&mut m.out)?;
    }
    let mut polled: Vec<libc::pollfd> = members
        .iter()
        .map(|m| libc::pollfd {
            fd: m.out.as_raw_fd(),
            events: libc::POLLIN,
            revents: 0,
        })
        .collect();
    let mut frame = Vec::new();
    loop {
        // SAFETY: `polled` is a live array of as many entries as passed.
        let n = unsafe { libc::poll(polled.as_mut_ptr(), polled.len() as libc::nfds_t, -1) };
        if n < 0 {
            let e = std::io::Error::last_os_error();
            if e.kind() == std::io::ErrorKind::Interrupted {
                continue;
            }
            return Err(e);
        }
        for (i, p) in polled.iter_mut().enumerate() {
            if p.revents == 0 {
                continue;
            }
            p.revents = 0;
            // The host sends a request only once the last is answered, but a buffered
            // frame would not show in `poll`: drain what is there.
            loop {
                if wire::read_frame(&mut members[i].input, &mut frame)?.is_none() {
                    // The host closed a socket: it is done with this child.
                    return Ok(());
                }
                if members[i].plugin.is_ok() {
                    answer(&mut members, i, &frame, page)?;
                }
                if members[i].input.buffer().is_empty() {
                    break;
                }
            }
        }
    }
}

/// Serve one request that came on member `i`'s connection, saying on `page` which plugin
/// is in a call meanwhile.
fn answer(members: &mut [Member], i: usize, frame: &[u8], page: &CallPage) -> std::io::Result<()> {
    let mut r = Reader::new(frame);
    let bad = |e: String| std::io::Error::new(std::io::ErrorKind::InvalidData, e);
    let tag = r.u8().map_err(bad)?;
    let request = Request::from_u8(tag).ok_or_else(|| bad(format!("unknown request {tag}")))?;
    if request == Request::TestsGroup {
        return answer_group(members, i, &mut r, page);
    }
    let m = &mut members[i];
    let plugin = m.plugin.as_ref().expect("a loaded plugin");
    let out = &mut m.out;
    let skill = &mut m.skill;
    page.enter(Some(i), tag);
    let segments = plugin.descriptor.segments.len() as u32;
    let mut w = Writer::frame(tag);
    match request {
        Request::New => {
            let made = plugin.instantiate_local().map_err(skill_error);
            let r = made.map(|h| *skill = Some(h));
            w.result(r, |_, ()| {});
        }
        Request::Descriptor => {
            let d = skill
                .as_mut()
                .ok_or_else(no_instance)
                .and_then(|s| s.descriptor().map_err(skill_error));
            w.result(d, |w, d| w.descriptor(&d));
        }
        Request::SampleScene => {
            let seed = r.u64().map_err(bad)?;
            let object = r.object_spec().map_err(bad)?;
            let cell = r.geometry().map_err(bad)?;
            let goal = r.corner().map_err(bad)?;
            let s = skill.as_mut().ok_or_else(no_instance).and_then(|s| {
                s.sample_scene(seed, &object, &cell, goal)
                    .map_err(skill_error)
            });
            w.result(s, |w, s| w.scene(&s));
        }
        Request::SetContext => {
            let c = r.context().map_err(bad)?;
            let s = skill
                .as_mut()
                .ok_or_else(no_instance)
                .and_then(|s| s.set_context(&c).map_err(skill_error));
            w.result(s, |_, ()| {});
        }
        Request::Reset => {
            let v = r.view().map_err(bad)?;
            let s = skill
                .as_mut()
                .ok_or_else(no_instance)
                .and_then(|s| s.reset(&v).map_err(skill_error));
            w.result(s, |_, ()| {});
        }
        Request::Act => {
            let v = r.view().map_err(bad)?;
            let s = skill
                .as_mut()
                .ok_or_else(no_instance)
                .and_then(|s| s.act(&v).map_err(skill_error));
            w.result(s, |w, s| w.expert_step(&s));
        }
        Request::Tests | Request::TestsAct => {
            let v = r.view().map_err(bad)?;
            let unless_success = request == Request::TestsAct && r.bool().map_err(bad)?;
            match skill.as_mut() {
                None => w.result::<()>(Err(no_instance()), |_, ()| {}),
                Some(s) => {
                    w.u8(wire::OK);
                    let success = write_tests(&mut w, s, &v, segments);
                    let go = !unless_success || matches!(success, Ok(false));
                    if request == Request::TestsAct {
                        w.bool(go);
                        if go {
                            // The tests go first, in a frame of their own, so that a
                            // death in `act` is named as one.
                            w.send(out)?;
                            page.enter(Some(i), Request::Act as u8);
                            w = Writer::frame(Request::Act as u8);
                            w.result(s.act(&v).map_err(skill_error), |w, a| w.expert_step(&a));
                        }
                    }
                }
            }
        }
        Request::TestsMany => {
            let views = read_views(&mut r)?;
            match skill.as_mut() {
                None => w.result::<()>(Err(no_instance()), |_, ()| {}),
                Some(s) => write_tests_many(&mut w, s, &views, segments),
            }
        }
        Request::TestsGroup => unreachable!("answered above"),
    }
    page.enter(None, 0);
    w.send(out)?;
    out.flush()
}

/// A [`Request::TestsGroup`] that came on member `i`'s connection: each named member's
/// tests of every view, answered on that connection.
fn answer_group(
    members: &mut [Member],
    i: usize,
    r: &mut Reader,
    page: &CallPage,
) -> std::io::Result<()> {
    let bad = |e: String| std::io::Error::new(std::io::ErrorKind::InvalidData, e);
    let n = r.u32().map_err(bad)? as usize;
    if n > members.len() {
        return Err(bad(format!("tests of {n} plugins in one request")));
    }
    let asked = (0..n)
        .map(|_| r.u32().map(|m| m as usize))
        .collect::<wire::Got<Vec<_>>>()
        .map_err(bad)?;
    if let Some(m) = asked.iter().find(|&&m| m >= members.len()) {
        return Err(bad(format!("no plugin {m} in this child")));
    }
    let views = read_views(r)?;
    let mut w = Writer::frame(Request::TestsGroup as u8);
    w.u8(wire::OK);
    for &m in &asked {
        let member = &mut members[m];
        let segments = member
            .plugin
            .as_ref()
            .map_or(0, |p| p.descriptor.segments.len() as u32);
        match member.skill.as_mut() {
            None => w.result::<()>(Err(no_instance()), |_, ()| {}),
            Some(s) => {
                page.enter(Some(m), Request::TestsGroup as u8);
                write_tests_many(&mut w, s, &views, segments);
            }
        }
    }
    page.enter(None, 0);
    let out = &mut members[i].out;
    w.send(out)?;
    out.flush()
}

fn no_instance() -> SkillError {
    SkillError::Invalid("no instance: the host sent no `new`".into())
}

/// The views of a `TestsMany` or `TestsGroup` request: their count, then each.
fn read_views(r: &mut Reader) -> std::io::Result<Vec<skill_api::CellView>> {
    let bad = |e: String| std::io::Error::new(std::io::ErrorKind::InvalidData, e);
    let n = r.u32().map_err(bad)?;
    if n > wire::MAX_VIEWS {
        return Err(bad(format!("{n} views in one request")));
    }
    (0..n)
        .map(|_| r.view())
        .collect::<wire::Got<Vec<_>>>()
        .map_err(bad)
}

/// Each view's tests as a `TestsMany` reply (or a plugin's part of a `TestsGroup` one)
/// carries them: `OK`, their count, then each view's.
fn write_tests_many(
    w: &mut Writer,
    s: &mut SkillHandle,
    views: &[skill_api::CellView],
    segments: u32,
) {
    w.u8(wire::OK);
    w.u32(views.len() as u32);
    for v in views {
        let _ = write_tests(w, s, v, segments);
    }
}

/// A call's fault as the skill's error, as it would come back in process.
fn skill_error(f: crate::PluginFault) -> SkillError {
    SkillError::Invalid(f.message.into())
}

/// One view's tests as a `Tests` reply carries them: the success test's result, then the
/// number of segments and each one's. Returns the success test's result.
fn write_tests(
    w: &mut Writer,
    s: &mut SkillHandle,
    v: &skill_api::CellView,
    segments: u32,
) -> Result<bool, SkillError> {
    let success = s.success(v).map_err(skill_error);
    w.result(success.clone(), |w, b| w.bool(b));
    w.u32(segments);
    for j in 0..segments {
        w.result(s.segment_success(v, j).map_err(skill_error), |w, b| {
            w.bool(b)
        });
    }
    success
}
