//! The in-process watchdog: a plugin call that does not return within the time-out cannot
//! be taken back from a thread, so the host says which plugin and call hung, lets the
//! command write what it has finished, and exits with [`HUNG_EXIT`] instead of hanging.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

/// Exit status of a run stopped because an in-process plugin call hung (`must`'s exit
/// statuses take theirs from here).
pub const HUNG_EXIT: u8 = 4;

/// One thread's call in flight.
struct Slot {
    /// Nanoseconds after [`Watchdog::epoch`] at which the call began; 0 when idle.
    since: AtomicU64,
    what: Mutex<(PathBuf, String, &'static str)>,
}

/// What the watchdog runs, once, when a call hangs: write the finished part of the run.
type OnHang = Box<dyn Fn(&str) + Send>;

struct Watchdog {
    epoch: Instant,
    timeout: Duration,
    slots: Mutex<Vec<Arc<Slot>>>,
    on_hang: Mutex<Option<OnHang>>,
}

static WATCHDOG: OnceLock<Watchdog> = OnceLock::new();

thread_local! {
    static SLOT: OnceLock<Arc<Slot>> = const { OnceLock::new() };
}

/// Watch every in-process plugin call from now on: one exceeding `timeout` stops the run.
/// The first call sets the time-out; later ones keep it.
pub fn arm(timeout: Duration) {
    let mut started = false;
    WATCHDOG.get_or_init(|| {
        started = true;
        Watchdog {
            epoch: Instant::now(),
            timeout,
            slots: Mutex::new(Vec::new()),
            on_hang: Mutex::new(None),
        }
    });
    if started {
        std::thread::Builder::new()
            .name("plugin-watchdog".into())
            .spawn(watch)
            .expect("spawning the watchdog thread");
    }
}

/// What to do before exiting on a hang (write the report of the episodes finished). A
/// command sets it once it has something to write.
pub fn on_hang(f: impl Fn(&str) + Send + 'static) {
    if let Some(w) = WATCHDOG.get() {
        *w.on_hang.lock().unwrap() = Some(Box::new(f));
    }
}

/// A call in flight on this thread, watched until the guard drops.
pub struct Guard(Option<Arc<Slot>>);

impl Drop for Guard {
    fn drop(&mut self) {
        if let Some(s) = &self.0 {
            s.since.store(0, Ordering::Release);
        }
    }
}

/// Mark the start of `call` into `skill` (from `path`) on this thread.
pub fn enter(path: &Path, skill: &str, call: &'static str) -> Guard {
    let Some(w) = WATCHDOG.get() else {
        return Guard(None);
    };
    let slot = SLOT.with(|s| {
        s.get_or_init(|| {
            let slot = Arc::new(Slot {
                since: AtomicU64::new(0),
                what: Mutex::new((PathBuf::new(), String::new(), "")),
            });
            w.slots.lock().unwrap().push(slot.clone());
            slot
        })
        .clone()
    });
    {
        let mut what = slot.what.lock().unwrap();
        if what.0 != path {
            what.0 = path.to_path_buf();
        }
        if what.1 != skill {
            what.1 = skill.to_string();
        }
        what.2 = call;
    }
    let now = w.epoch.elapsed().as_nanos() as u64;
    slot.since.store(now.max(1), Ordering::Release);
    Guard(Some(slot))
}

fn watch() {
    let w = WATCHDOG.get().expect("armed before the thread starts");
    let tick = (w.timeout / 10).clamp(Duration::from_millis(5), Duration::from_millis(200));
    loop {
        std::thread::sleep(tick);
        let now = w.epoch.elapsed().as_nanos() as u64;
        let hung = w.slots.lock().unwrap().iter().find_map(|s| {
            let since = s.since.load(Ordering::Acquire);
            (since != 0 && now.saturating_sub(since) > w.timeout.as_nanos() as u64)
                .then(|| s.what.lock().unwrap().clone())
        });
        if let Some((path, skill, call)) = hung {
            let why = format!(
                "{}: skill `{skill}` did not return from {call} within {} s (--plugin-timeout)",
                path.display(),
                w.timeout.as_secs_f64()
            );
            eprintln!(
                "error: {why}; stopping the run (exit status {HUNG_EXIT}); --isolate runs it \
                 out of process, where only its own episodes fail"
            );
            if let Some(f) = w.on_hang.lock().unwrap().as_ref() {
                f(&why);
            }
            // Out at once, without the exit handlers: the other threads are still running
            // (one inside the hung call, others in libtorch), and libtorch's static
            // destructors would pull its operators from under them, which then fail with
            // panics of their own after the line above. What is written is already whole.
            use std::io::Write;
            let _ = std::io::stdout().flush();
            let _ = std::io::stderr().flush();
            // SAFETY: `_exit` ends the process; nothing after it runs.
            unsafe { libc::_exit(HUNG_EXIT as i32) };
        }
    }
}
