//! The plugin-host mode: one child process serving one plugin, one instance at a time.
//!
//! The child loads the plugin itself (the host never maps an isolated plugin), says hello
//! with the plugin's descriptor or the reason it did not load, then answers requests until
//! the host closes its socket. Whatever the plugin does to this process (a wild write, an
//! abort, an endless loop, an allocation too many) ends or stalls this process only.

use std::io::{BufReader, Write};
use std::os::fd::{AsRawFd, OwnedFd};
use std::os::unix::net::UnixStream;
use std::path::Path;

use skill_api::SkillError;

use super::wire::{self, Reader, Request, Writer};
use crate::plugins::{SkillHandle, registry};

/// Bytes of this process's address space now, from `/proc/self/statm`.
fn address_space() -> Option<u64> {
    let statm = std::fs::read_to_string("/proc/self/statm").ok()?;
    let pages: u64 = statm.split_whitespace().next()?.parse().ok()?;
    // SAFETY: a plain query.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) } as u64;
    Some(pages * page)
}

/// Set up the child's process (its stdio, its limits, its parent's death) and serve.
pub fn child_main(path: &Path, socket: UnixStream, stderr: OwnedFd, memory: u64) -> i32 {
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
    match serve(path, socket) {
        Ok(()) => 0,
        Err(e) => {
            eprintln!("plugin host for {}: {e}", path.display());
            1
        }
    }
}

fn serve(path: &Path, socket: UnixStream) -> std::io::Result<()> {
    let mut out = socket.try_clone()?;
    let mut input = BufReader::new(socket);
    // Hello: the descriptor, or why the file is not a usable plugin.
    let plugin = registry::load(path);
    let mut hello = Writer::frame(0);
    match &plugin {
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
    hello.send(&mut out)?;
    let Ok(plugin) = plugin else { return Ok(()) };

    let segments = plugin.descriptor.segments.len() as u32;
    let mut skill: Option<SkillHandle> = None;
    let mut frame = Vec::new();
    let no_instance = || SkillError::Invalid("no instance: the host sent no `new`".into());
    while wire::read_frame(&mut input, &mut frame)?.is_some() {
        let mut r = Reader::new(&frame);
        let bad = |e: String| std::io::Error::new(std::io::ErrorKind::InvalidData, e);
        let tag = r.u8().map_err(bad)?;
        let request = Request::from_u8(tag).ok_or_else(|| bad(format!("unknown request {tag}")))?;
        let mut w = Writer::frame(tag);
        match request {
            Request::New => {
                let made = plugin.instantiate_local().map_err(skill_error);
                let r = made.map(|h| skill = Some(h));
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
                                w.send(&mut out)?;
                                w = Writer::frame(Request::Act as u8);
                                w.result(s.act(&v).map_err(skill_error), |w, a| w.expert_step(&a));
                            }
                        }
                    }
                }
            }
            Request::TestsMany => {
                let n = r.u32().map_err(bad)?;
                if n > wire::MAX_VIEWS {
                    return Err(bad(format!("{n} views in one request")));
                }
                let views = (0..n)
                    .map(|_| r.view())
                    .collect::<wire::Got<Vec<_>>>()
                    .map_err(bad)?;
                match skill.as_mut() {
                    None => w.result::<()>(Err(no_instance()), |_, ()| {}),
                    Some(s) => {
                        w.u8(wire::OK);
                        w.u32(n);
                        for v in &views {
                            let _ = write_tests(&mut w, s, v, segments);
                        }
                    }
                }
            }
        }
        w.send(&mut out)?;
        out.flush()?;
    }
    Ok(())
}

/// A call's fault as the skill's error, as it would come back in process.
fn skill_error(f: crate::plugins::PluginFault) -> SkillError {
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
