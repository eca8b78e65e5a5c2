//! Independent pieces of work side by side on a few threads (certify's parts, the preflight's
//! searches, a run's plots): each piece is deterministic, so the results do not depend on how
//! many threads ran them or in which order they finished.

use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

/// The machine's cores as the process may use them (at least 1).
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
}

/// Runs `f` on every item on up to `threads` threads (the calling thread waits); the results
/// in the items' order. Items are taken in order, so put the longest first.
pub fn map<T: Sync, R: Send>(items: &[T], threads: usize, f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<R>>> = Mutex::new((0..items.len()).map(|_| None).collect());
    std::thread::scope(|scope| {
        for _ in 0..threads.clamp(1, items.len().max(1)) {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(item) = items.get(i) else { break };
                    let r = f(item);
                    results.lock().expect("a result slot")[i] = Some(r);
                }
            });
        }
    });
    results
        .into_inner()
        .expect("every worker ended")
        .into_iter()
        .map(|r| r.expect("every item ran"))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn results_come_in_the_items_order_whatever_the_threads() {
        let items: Vec<u64> = (0..50).collect();
        let square = |x: &u64| {
            // Later items finish first.
            std::thread::sleep(std::time::Duration::from_micros(50 - x));
            x * x
        };
        let expected: Vec<u64> = items.iter().map(|x| x * x).collect();
        for threads in [0, 1, 2, 7, 100] {
            assert_eq!(map(&items, threads, square), expected, "{threads} threads");
        }
        assert!(map(&[] as &[u64], 2, square).is_empty());
    }
}
