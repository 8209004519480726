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
        for w in 0..threads.clamp(1, items.len().max(1)) {
            let (next, results, f, progress) = (&next, &results, &f, &progress);
            s.spawn(move || {
                // A worker and the children of its isolated plugins share one core.
                if crate::plugins::isolate::in_use() {
                    crate::plugins::isolate::pin_worker(w);
                }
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

/// [`map_owned`] with item `i` on worker `worker[i] % threads`, in input order there:
/// for work that should stay where it ran before (an episode whose isolated plugins' children
/// share its worker's core). Results in input order.
pub fn map_owned_on<T: Send, R: Send>(
    items: Vec<T>,
    worker: &[usize],
    threads: usize,
    f: impl Fn(T) -> R + Sync,
) -> Vec<R> {
    let n = items.len();
    let threads = threads.max(1);
    if threads == 1 {
        return items.into_iter().map(f).collect();
    }
    let mut queues: Vec<Vec<(usize, T)>> = (0..threads).map(|_| Vec::new()).collect();
    for (i, item) in items.into_iter().enumerate() {
        queues[worker[i] % threads].push((i, item));
    }
    let results: std::sync::Mutex<Vec<Option<R>>> =
        std::sync::Mutex::new((0..n).map(|_| None).collect());
    std::thread::scope(|s| {
        for (w, queue) in queues.into_iter().enumerate() {
            if queue.is_empty() {
                continue;
            }
            let (results, f) = (&results, &f);
            s.spawn(move || {
                if crate::plugins::isolate::in_use() {
                    crate::plugins::isolate::pin_worker(w);
                }
                for (i, item) in queue {
                    let r = f(item);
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
