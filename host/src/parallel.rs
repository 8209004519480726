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

/// Worker threads to use: the machine's cores.
pub fn cores() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}
