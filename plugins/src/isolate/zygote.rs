//! The fork server that starts plugin children.
//!
//! Exec'ing the `must` binary costs about 0.37 s before `main` on the reference machine
//! (libtorch's static initialisers register its operators), which would dwarf an expert
//! episode. So, as browsers and Android do, the host forks one *zygote* early, while it is
//! still single-threaded; the zygote is the `must` process itself, already loaded, and forks
//! one child for each set of plugins it is asked for (an episode's isolated skills). A
//! child is therefore the `must` binary in its plugin-host mode ([`super::serve`]) and
//! starts in a few milliseconds. Forking from a single-threaded process is what makes the
//! children safe: no lock can be held by a thread that does not exist in them.
//!
//! The zygote hands the host each child's sockets, stderr pipe and call page over its
//! control socket (`SCM_RIGHTS`), and reaps children for the host, which is not their
//! parent.

use std::io::{self, Read, Write};
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use super::wire::NoSigPipe;

const SPAWN: u8 = 1;
const REAP: u8 = 2;

/// Most plugins one child serves (an episode's isolated skills).
pub const MAX_MEMBERS: usize = 16;

/// Bytes of the page a child says which of its plugins is in a call on.
const PAGE: usize = 4096;

/// A child the zygote started: its pid, one socket for each plugin it serves (the host
/// talks to each over its own), the read end of its stderr, and the page it writes which
/// plugin it is calling into.
pub struct Spawned {
    pub pid: i32,
    pub sockets: Vec<UnixStream>,
    pub stderr: std::fs::File,
    pub page: CallPage,
}

/// The page shared with a child on which it writes, before each call into a plugin, which
/// of its plugins it calls and for which request (and clears after): so that when a child
/// that serves several plugins dies or hangs, the host can name the one that did it.
pub struct CallPage {
    words: *const std::sync::atomic::AtomicU32,
}

// SAFETY: the page is only read, through atomics, and unmapped once, on drop.
unsafe impl Send for CallPage {}
unsafe impl Sync for CallPage {}

impl CallPage {
    /// Map the page of memfd `fd`: writable for the child, read-only for the host.
    fn map(fd: &OwnedFd, writable: bool) -> io::Result<CallPage> {
        let prot = if writable {
            libc::PROT_READ | libc::PROT_WRITE
        } else {
            libc::PROT_READ
        };
        // SAFETY: mapping a whole page of a memfd this process holds.
        let p = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                PAGE,
                prot,
                libc::MAP_SHARED,
                fd.as_raw_fd(),
                0,
            )
        };
        if p == libc::MAP_FAILED {
            return Err(io::Error::last_os_error());
        }
        Ok(CallPage {
            words: p as *const std::sync::atomic::AtomicU32,
        })
    }

    fn word(&self, i: usize) -> &std::sync::atomic::AtomicU32 {
        // SAFETY: the page holds far more than two words and lives as long as `self`.
        unsafe { &*self.words.add(i) }
    }

    /// Which plugin (its index among the child's) is in a call, and the request's tag.
    pub fn in_call(&self) -> Option<(usize, u8)> {
        use std::sync::atomic::Ordering::Acquire;
        let tag = self.word(1).load(Acquire) as u8;
        match self.word(0).load(Acquire) {
            0 => None,
            m => Some((m as usize - 1, tag)),
        }
    }

    /// (The child.) Say that plugin `member` is in a call for request `tag`, or none.
    pub fn enter(&self, member: Option<usize>, tag: u8) {
        use std::sync::atomic::Ordering::Release;
        self.word(1).store(tag as u32, Release);
        self.word(0)
            .store(member.map_or(0, |m| m as u32 + 1), Release);
    }
}

impl Drop for CallPage {
    fn drop(&mut self) {
        // SAFETY: unmapping the page `map` mapped.
        unsafe { libc::munmap(self.words as *mut libc::c_void, PAGE) };
    }
}

/// The host's end of the zygote.
pub struct Zygote {
    control: Mutex<UnixStream>,
}

/// Threads of this process, from `/proc/self/status`.
fn threads() -> Option<usize> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    status
        .lines()
        .find_map(|l| l.strip_prefix("Threads:"))
        .and_then(|n| n.trim().parse().ok())
}

/// Whether a failure to start a child is for want of resources that may come back.
fn is_transient(e: &io::Error) -> bool {
    matches!(
        e.raw_os_error(),
        Some(libc::EAGAIN | libc::ENOMEM | libc::EMFILE | libc::ENFILE | libc::EINTR)
    ) || e.kind() == io::ErrorKind::WouldBlock
}

/// `rc`, or the OS error it stands for with its errno kept (the zygote sends it to the host).
fn os(rc: libc::c_int) -> io::Result<libc::c_int> {
    if rc < 0 {
        Err(io::Error::last_os_error())
    } else {
        Ok(rc)
    }
}

fn check(rc: libc::c_int, what: &str) -> io::Result<libc::c_int> {
    if rc < 0 {
        Err(io::Error::new(
            io::Error::last_os_error().kind(),
            format!("{what}: {}", io::Error::last_os_error()),
        ))
    } else {
        Ok(rc)
    }
}

impl Zygote {
    /// Fork the zygote. Refused once the host has started a second thread.
    pub fn start() -> anyhow::Result<Zygote> {
        if let Some(n) = threads()
            && n > 1
        {
            anyhow::bail!(
                "plugin isolation must start before the host starts threads ({n} running); \
                 this is a bug in must"
            );
        }
        let (host, zygote) = UnixStream::pair()?;
        // SAFETY: the process is single-threaded (checked above), so the child may run any
        // code; it never returns from `zygote_main`.
        let pid = check(unsafe { libc::fork() }, "fork")?;
        if pid == 0 {
            drop(host);
            zygote_main(zygote);
        }
        drop(zygote);
        Ok(Zygote {
            control: Mutex::new(host),
        })
    }

    /// A new child serving the plugins at `paths` (at most [`MAX_MEMBERS`], a file may come
    /// more than once), one socket each, its address space limited to its image at start
    /// plus `memory` bytes (0: unlimited).
    pub fn spawn(&self, paths: &[&Path], memory: u64) -> io::Result<Spawned> {
        // A fork or descriptor refused for want of resources is often gone a moment later
        // (other processes ending, the kernel reclaiming): try a few times before failing
        // the episode, about 0.3 s in all.
        let mut wait = Duration::from_millis(10);
        loop {
            match self.spawn_once(paths, memory) {
                Err(e) if is_transient(&e) && wait <= Duration::from_millis(160) => {
                    std::thread::sleep(wait);
                    wait *= 2;
                }
                done => return done,
            }
        }
    }

    fn spawn_once(&self, paths: &[&Path], memory: u64) -> io::Result<Spawned> {
        assert!(
            (1..=MAX_MEMBERS).contains(&paths.len()),
            "a child serves 1 to 16 plugins"
        );
        let control = self.control.lock().unwrap_or_else(|e| e.into_inner());
        let mut msg = vec![SPAWN];
        msg.extend_from_slice(&(paths.len() as u32).to_le_bytes());
        for path in paths {
            let path = path.as_os_str().as_encoded_bytes();
            msg.extend_from_slice(&(path.len() as u32).to_le_bytes());
            msg.extend_from_slice(path);
        }
        msg.extend_from_slice(&memory.to_le_bytes());
        NoSigPipe(&control).write_all(&msg)?;
        let (pid, mut fds) = recv_fds(&control)?;
        if pid < 0 {
            // Kept as the raw OS error, so that `spawn` can tell a transient one.
            return Err(io::Error::from_raw_os_error(-pid));
        }
        if fds.len() != paths.len() + 2 {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                "the zygote sent no child",
            ));
        }
        let page = CallPage::map(&fds.pop().expect("counted"), false)?;
        let stderr = std::fs::File::from(fds.pop().expect("counted"));
        Ok(Spawned {
            pid,
            sockets: fds.into_iter().map(UnixStream::from).collect(),
            stderr,
            page,
        })
    }

    /// Wait for child `pid` to end (killing it if it has not within a second) and return its
    /// raw wait status.
    pub fn reap(&self, pid: i32) -> io::Result<i32> {
        let mut control = self.control.lock().unwrap_or_else(|e| e.into_inner());
        let mut msg = vec![REAP];
        msg.extend_from_slice(&pid.to_le_bytes());
        NoSigPipe(&control).write_all(&msg)?;
        let mut status = [0u8; 4];
        control.read_exact(&mut status)?;
        Ok(i32::from_le_bytes(status))
    }
}

/// The zygote: serve spawn and reap requests until the host goes away.
fn zygote_main(mut control: UnixStream) -> ! {
    // SAFETY: plain system calls in a single-threaded process.
    unsafe {
        // The host's death ends the zygote (and, through theirs, its children).
        libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
        // Ctrl-C in the terminal is for the host, which ends the zygote by going away.
        libc::signal(libc::SIGINT, libc::SIG_IGN);
    }
    loop {
        let mut tag = [0u8; 1];
        if control.read_exact(&mut tag).is_err() {
            // SAFETY: leaving without running the host's exit handlers or destructors.
            unsafe { libc::_exit(0) }
        }
        let served = match tag[0] {
            SPAWN => serve_spawn(&mut control),
            REAP => serve_reap(&mut control),
            _ => Err(io::Error::new(
                io::ErrorKind::InvalidData,
                "unknown request",
            )),
        };
        if served.is_err() {
            // SAFETY: as above.
            unsafe { libc::_exit(1) }
        }
    }
}

fn read_u32(control: &mut UnixStream) -> io::Result<u32> {
    let mut b = [0u8; 4];
    control.read_exact(&mut b)?;
    Ok(u32::from_le_bytes(b))
}

fn serve_spawn(control: &mut UnixStream) -> io::Result<()> {
    let n = read_u32(control)? as usize;
    if !(1..=MAX_MEMBERS).contains(&n) {
        return Err(io::Error::new(io::ErrorKind::InvalidData, "member count"));
    }
    let mut paths = Vec::with_capacity(n);
    for _ in 0..n {
        let mut path = vec![0u8; read_u32(control)? as usize];
        control.read_exact(&mut path)?;
        // SAFETY: the bytes came from `as_encoded_bytes` of an `OsStr` in the host.
        paths.push(PathBuf::from(unsafe {
            std::ffi::OsString::from_encoded_bytes_unchecked(path)
        }));
    }
    let mut memory = [0u8; 8];
    control.read_exact(&mut memory)?;
    let memory = u64::from_le_bytes(memory);
    // The request is read whole, so a child that cannot be made (no process, descriptor or
    // memory to spare right now) is an answer, not the zygote's end: the host may try
    // again, and later episodes still get children.
    match fork_child(control, &paths, memory) {
        Ok(()) => Ok(()),
        Err(e) => {
            let errno = e.raw_os_error().unwrap_or(libc::EIO).max(1);
            NoSigPipe(control).write_all(&(-errno).to_le_bytes())
        }
    }
}

/// Make the sockets, stderr pipe and call page of a child serving `paths`, fork it, and
/// send its pid and descriptors on `control`.
fn fork_child(control: &UnixStream, paths: &[PathBuf], memory: u64) -> io::Result<()> {
    let n = paths.len();
    let (host_ends, child_ends): (Vec<_>, Vec<_>) = (0..n)
        .map(|_| UnixStream::pair())
        .collect::<io::Result<Vec<_>>>()?
        .into_iter()
        .unzip();
    let mut pipe = [0 as RawFd; 2];
    // SAFETY: `pipe` has room for the two descriptors.
    os(unsafe { libc::pipe(pipe.as_mut_ptr()) })?;
    // SAFETY: the descriptors were just made and are owned by nobody else.
    let (err_r, err_w) = unsafe { (OwnedFd::from_raw_fd(pipe[0]), OwnedFd::from_raw_fd(pipe[1])) };
    // SAFETY: a plain call; the name is a C string.
    let page_fd =
        os(unsafe { libc::memfd_create(c"must-plugin-call".as_ptr(), libc::MFD_CLOEXEC) })?;
    // SAFETY: the descriptor was just made and is owned by nobody else.
    let page_fd = unsafe { OwnedFd::from_raw_fd(page_fd) };
    // SAFETY: sizing the memfd this process owns.
    os(unsafe { libc::ftruncate(page_fd.as_raw_fd(), PAGE as libc::off_t) })?;
    // SAFETY: the zygote is single-threaded.
    let pid = os(unsafe { libc::fork() })?;
    if pid == 0 {
        drop(host_ends);
        drop(err_r);
        // The control socket is the zygote's; a child holding it would keep it open.
        // SAFETY: closing a descriptor this process owns and never uses again.
        unsafe { libc::close(control.as_raw_fd()) };
        let code = match CallPage::map(&page_fd, true) {
            Ok(page) => {
                drop(page_fd);
                super::serve::child_main(paths, child_ends, err_w, memory, page)
            }
            Err(_) => 1,
        };
        // SAFETY: leaving without the host's exit handlers.
        unsafe { libc::_exit(code) }
    }
    drop(child_ends);
    drop(err_w);
    let mut fds: Vec<RawFd> = host_ends.iter().map(|s| s.as_raw_fd()).collect();
    fds.push(err_r.as_raw_fd());
    fds.push(page_fd.as_raw_fd());
    send_fds(control, pid, &fds)
}

fn serve_reap(control: &mut UnixStream) -> io::Result<()> {
    let mut pid = [0u8; 4];
    control.read_exact(&mut pid)?;
    let pid = i32::from_le_bytes(pid);
    let mut status: libc::c_int = 0;
    let deadline = Instant::now() + Duration::from_secs(1);
    loop {
        // SAFETY: waiting on a child of this process.
        let r = unsafe { libc::waitpid(pid, &mut status, libc::WNOHANG) };
        if r == pid || r < 0 {
            break;
        }
        if Instant::now() >= deadline {
            // A child that closed its socket but lives on is ended here.
            // SAFETY: signalling and waiting on a child of this process.
            unsafe {
                libc::kill(pid, libc::SIGKILL);
                libc::waitpid(pid, &mut status, 0);
            }
            break;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    NoSigPipe(control).write_all(&status.to_le_bytes())
}

/// A message header over one data buffer and a control buffer (the pointers it holds are
/// the callers' to keep alive).
fn message(iov: &mut libc::iovec, control: &mut [u8]) -> libc::msghdr {
    // SAFETY: a zeroed msghdr is valid (no buffers); the fields are then set.
    let mut msg: libc::msghdr = unsafe { std::mem::zeroed() };
    msg.msg_iov = iov;
    msg.msg_iovlen = 1;
    msg.msg_control = control.as_mut_ptr() as *mut libc::c_void;
    msg.msg_controllen = control.len() as _;
    msg
}

/// Send `pid` with descriptors `fds` in one message.
fn send_fds(to: &UnixStream, pid: i32, fds: &[RawFd]) -> io::Result<()> {
    let data = pid.to_le_bytes();
    let mut iov = libc::iovec {
        iov_base: data.as_ptr() as *mut libc::c_void,
        iov_len: data.len(),
    };
    let fd_bytes = std::mem::size_of_val(fds) as u32;
    // SAFETY: CMSG_SPACE is a pure size computation.
    let space = unsafe { libc::CMSG_SPACE(fd_bytes) } as usize;
    let mut cbuf = vec![0u8; space];
    // SAFETY: the buffers `msg` points to outlive the call, and the control buffer has the
    // room CMSG_SPACE asked for.
    unsafe {
        let msg = message(&mut iov, &mut cbuf);
        let cmsg = libc::CMSG_FIRSTHDR(&msg);
        (*cmsg).cmsg_level = libc::SOL_SOCKET;
        (*cmsg).cmsg_type = libc::SCM_RIGHTS;
        (*cmsg).cmsg_len = libc::CMSG_LEN(fd_bytes) as _;
        std::ptr::copy_nonoverlapping(fds.as_ptr(), libc::CMSG_DATA(cmsg) as *mut RawFd, fds.len());
        check(
            libc::sendmsg(to.as_raw_fd(), &msg, libc::MSG_NOSIGNAL) as libc::c_int,
            "sendmsg",
        )?;
    }
    Ok(())
}

/// Receive what [`send_fds`] sent.
fn recv_fds(from: &UnixStream) -> io::Result<(i32, Vec<OwnedFd>)> {
    let mut data = [0u8; 4];
    let mut iov = libc::iovec {
        iov_base: data.as_mut_ptr() as *mut libc::c_void,
        iov_len: data.len(),
    };
    // SAFETY: as in `send_fds`; room for the most descriptors a spawn sends.
    let most = (MAX_MEMBERS + 2) * std::mem::size_of::<RawFd>();
    let space = unsafe { libc::CMSG_SPACE(most as u32) } as usize;
    let mut cbuf = vec![0u8; space];
    let mut fds = Vec::new();
    // SAFETY: the buffers outlive the call; descriptors are taken only from a SCM_RIGHTS
    // header the kernel filled in, each now owned by this process.
    unsafe {
        let mut msg = message(&mut iov, &mut cbuf);
        let n = libc::recvmsg(from.as_raw_fd(), &mut msg, libc::MSG_CMSG_CLOEXEC);
        check(n as libc::c_int, "recvmsg")?;
        if n as usize != data.len() {
            return Err(io::Error::new(
                io::ErrorKind::UnexpectedEof,
                "the plugin zygote went away",
            ));
        }
        let mut cmsg = libc::CMSG_FIRSTHDR(&msg);
        while !cmsg.is_null() {
            if (*cmsg).cmsg_level == libc::SOL_SOCKET && (*cmsg).cmsg_type == libc::SCM_RIGHTS {
                let n = ((*cmsg).cmsg_len as usize - libc::CMSG_LEN(0) as usize)
                    / std::mem::size_of::<RawFd>();
                let p = libc::CMSG_DATA(cmsg) as *const RawFd;
                for i in 0..n {
                    fds.push(OwnedFd::from_raw_fd(p.add(i).read_unaligned()));
                }
            }
            cmsg = libc::CMSG_NXTHDR(&msg, cmsg);
        }
    }
    Ok((i32::from_le_bytes(data), fds))
}

/// A raw wait status in words: `killed by signal 11 (SIGSEGV)`, `exited with status 3`.
pub fn describe_status(status: i32) -> String {
    if libc::WIFSIGNALED(status) {
        let sig = libc::WTERMSIG(status);
        format!("killed by signal {sig} ({})", signal_name(sig))
    } else if libc::WIFEXITED(status) {
        format!("exited with status {}", libc::WEXITSTATUS(status))
    } else {
        format!("ended with wait status {status}")
    }
}

fn signal_name(sig: i32) -> &'static str {
    match sig {
        libc::SIGSEGV => "SIGSEGV",
        libc::SIGABRT => "SIGABRT",
        libc::SIGKILL => "SIGKILL",
        libc::SIGBUS => "SIGBUS",
        libc::SIGFPE => "SIGFPE",
        libc::SIGILL => "SIGILL",
        libc::SIGTERM => "SIGTERM",
        libc::SIGTRAP => "SIGTRAP",
        libc::SIGSYS => "SIGSYS",
        _ => "signal",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The lowest descriptor number this process has free.
    fn lowest_free_fd() -> libc::rlim_t {
        // SAFETY: duplicating and closing a descriptor of this process.
        unsafe {
            let fd = libc::dup(0);
            assert!(fd >= 0);
            libc::close(fd);
            fd as libc::rlim_t
        }
    }

    /// A child that cannot be made for want of descriptors (as for want of processes or
    /// memory) is an answer with its errno: the zygote goes on serving, where it used to
    /// exit and leave every later episode with "the zygote went away". No child is forked
    /// here: the zygote's side runs on a thread of this process, with this process's
    /// descriptor limit lowered so that its first socket pair fails. (The limit is the
    /// process's: nextest runs each test in a process of its own.)
    #[test]
    fn a_child_the_zygote_cannot_make_is_an_error_reply_and_the_zygote_goes_on() {
        let (host, mut zygote_end) = UnixStream::pair().unwrap();
        let zygote = Zygote {
            control: Mutex::new(host),
        };
        let served = std::thread::spawn(move || {
            let mut answered = 0;
            loop {
                let mut tag = [0u8; 1];
                if zygote_end.read_exact(&mut tag).is_err() {
                    return answered;
                }
                assert_eq!(tag[0], SPAWN);
                serve_spawn(&mut zygote_end).expect("the zygote answers and goes on");
                answered += 1;
            }
        });
        let mut limit = libc::rlimit {
            rlim_cur: 0,
            rlim_max: 0,
        };
        // SAFETY: reading and setting this process's own limit.
        unsafe {
            assert_eq!(libc::getrlimit(libc::RLIMIT_NOFILE, &mut limit), 0);
            let low = libc::rlimit {
                rlim_cur: lowest_free_fd(),
                rlim_max: limit.rlim_max,
            };
            assert_eq!(libc::setrlimit(libc::RLIMIT_NOFILE, &low), 0);
        }
        let got = zygote.spawn(&[Path::new("/nonexistent/libskill.so")], 0);
        // SAFETY: as above.
        unsafe { assert_eq!(libc::setrlimit(libc::RLIMIT_NOFILE, &limit), 0) };
        let e = got.err().expect("no descriptors to make a child with");
        assert_eq!(e.raw_os_error(), Some(libc::EMFILE), "{e}");
        drop(zygote);
        // Tried again after short waits, each try answered.
        assert_eq!(served.join().unwrap(), 6);
    }
}
