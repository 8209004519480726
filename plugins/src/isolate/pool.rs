//! The host's side of isolated plugins, before an instance exists: each plugin file's
//! [`ChildPool`], checked once when it is opened, and the children started ahead for an
//! episode's sequence of plugins, of which [`instantiate_group`] makes an episode's
//! [`RemoteSkill`]s.
//!
//! An episode's isolated skills share one child, each over a connection of its own: a
//! model's chunk then wakes one process, not one per skill, and the children an eval
//! starts are one per episode in flight rather than one per skill instance. A fault in any
//! of them fails that episode, which the others of the episode would have failed with
//! anyway; the page the child writes before each call names the plugin that did it.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use super::child::{Child, Hello, Member, Process};
use super::remote::RemoteSkill;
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
    for child in children.drain(..) {
        skills.push(RemoteSkill::new(child)?);
    }
    Ok(skills)
}
