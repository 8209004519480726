//! Running independent episodes on all cores, results in input order.

use std::sync::atomic::{AtomicUsize, Ordering};

/// Map `f` over `items` on `threads` worker threads; `progress` is called after each item.
/// Each item is independent and seeded, so the result does not depend on scheduling.
pub fn map<T: Sync, R: Send>(
    items: &[T],
    threads: usize,
    f: impl Fn(&T) -> R + Sync,
    progress: impl Fn() + Sync,
) -> Vec<R> {
    let next = AtomicUsize::new(0);
    let mut slots: Vec<Option<R>> = (0..items.len()).map(|_| None).collect();
    let results = std::sync::Mutex::new(&mut slots);
    std::thread::scope(|s| {
        for _ in 0..threads.clamp(1, items.len().max(1)) {
            let (next, results, f, progress) = (&next, &results, &f, &progress);
            s.spawn(move || {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= items.len() {
                        break;
                    }
                    let r = f(&items[i]);
                    results.lock().unwrap()[i] = Some(r);
                    progress();
                }
            });
        }
    });
    slots
        .into_iter()
        .map(|r| r.expect("every item was processed"))
        .collect()
}

/// [`map`] over owned items (e.g. `&mut` borrows, which cannot be shared), results in
/// input order. One item, or one thread, runs on the caller's thread.
pub fn map_owned<T: Send, R: Send>(
    items: Vec<T>,
    threads: usize,
    f: impl Fn(T) -> R + Sync,
) -> Vec<R> {
    let n = items.len();
    if n <= 1 || threads <= 1 {
        return items.into_iter().map(f).collect();
    }
    let slots: Vec<std::sync::Mutex<Option<T>>> = items
        .into_iter()
        .map(|t| std::sync::Mutex::new(Some(t)))
        .collect();
    let taken: Vec<usize> = (0..n).collect();
    map(
        &taken,
        threads,
        |&i| {
            f(slots[i]
                .lock()
                .unwrap()
                .take()
                .expect("each item is taken once"))
        },
        || {},
    )
}

/// [`map_owned`] with item `i` first queued on worker `worker[i] % threads`, for work that
/// should stay where it ran before (an episode whose isolated plugins' children share its
/// worker's core). A worker whose queue runs dry takes the last item of the fullest other
/// queue, so that no core waits while another has work; `f` is told which worker ran the
/// item, so that the caller can keep it there. Results in input order.
pub fn map_owned_on<T: Send, R: Send>(
    items: Vec<T>,
    worker: &[usize],
    threads: usize,
    f: impl Fn(T, usize) -> R + Sync,
) -> Vec<R> {
    use std::collections::VecDeque;
    use std::sync::Mutex;
    let n = items.len();
    let threads = threads.max(1);
    if threads == 1 {
        return items.into_iter().map(|t| f(t, 0)).collect();
    }
    let mut queues: Vec<VecDeque<(usize, T)>> = (0..threads).map(|_| VecDeque::new()).collect();
    for (i, item) in items.into_iter().enumerate() {
        queues[worker[i] % threads].push_back((i, item));
    }
    let queues: Vec<Mutex<VecDeque<(usize, T)>>> = queues.into_iter().map(Mutex::new).collect();
    // Worker `w`'s next item: its own queue's first, else the fullest other queue's last.
    let next = |w: usize| -> Option<(usize, T)> {
        if let Some(item) = queues[w].lock().unwrap().pop_front() {
            return Some(item);
        }
        let fullest = (0..threads)
            .filter(|&o| o != w)
            .max_by_key(|&o| queues[o].lock().unwrap().len())?;
        queues[fullest].lock().unwrap().pop_back()
    };
    let results: Mutex<Vec<Option<R>>> = Mutex::new((0..n).map(|_| None).collect());
    std::thread::scope(|s| {
        for w in 0..threads.min(n) {
            let (results, f, next) = (&results, &f, &next);
            s.spawn(move || {
                while let Some((i, item)) = next(w) {
                    let r = f(item, w);
                    results.lock().unwrap()[i] = Some(r);
                }
            });
        }
    });
    results
        .into_inner()
        .unwrap()
        .into_iter()
        .map(|r| r.expect("every item was processed"))
        .collect()
}

/// Worker threads to use: the machine's cores.
pub fn cores() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Condvar, Mutex};
    use std::time::Duration;

    #[test]
    fn map_owned_on_gives_every_result_in_input_order() {
        let items: Vec<usize> = (0..50).collect();
        let on: Vec<usize> = (0..50).map(|i| i % 3).collect();
        let out = map_owned_on(items, &on, 2, |i, w| (i * 10, w));
        assert_eq!(
            out.iter().map(|r| r.0).collect::<Vec<_>>(),
            (0..50).map(|i| i * 10).collect::<Vec<_>>()
        );
        assert!(out.iter().all(|r| r.1 < 2));
    }

    #[test]
    fn a_worker_with_nothing_queued_takes_the_other_workers_last_item() {
        // Every item queued on worker 0, whose first item waits until another worker has
        // run one: only a worker that takes from worker 0's queue can let it go on.
        let (lock, ran) = (Mutex::new(None::<(usize, usize)>), Condvar::new());
        let on = vec![0; 6];
        let out = map_owned_on((0..6).collect(), &on, 2, |i, w| {
            if i == 0 {
                let g = lock.lock().unwrap();
                let (g, timeout) = ran
                    .wait_timeout_while(g, Duration::from_secs(30), |r| r.is_none())
                    .unwrap();
                assert!(
                    !timeout.timed_out(),
                    "no worker took an item queued on worker 0"
                );
                return g.expect("woken with an item");
            }
            if w == 1 {
                lock.lock().unwrap().get_or_insert((i, w));
                ran.notify_all();
            }
            (i, w)
        });
        // The first item taken from worker 0's queue is its last.
        assert_eq!(out[0], (5, 1));
        assert_eq!(out[5], (5, 1));
    }
}
