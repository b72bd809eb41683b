//! A team of threads for the per-second phases of one large simulation.
//!
//! A simulated second of Manhattan's grid holds about a millisecond of work per phase. Rayon's
//! idle workers go to sleep after a few microseconds, and waking one (a futex, on a virtual
//! machine an interrupt to a halted virtual CPU) takes about as long as the phase itself: on this
//! project's 2-core machine the parallel phases ran barely faster on two threads than on one.
//! A [`Team`]'s helpers instead spin between phases for up to [`SPIN`], and only then sleep, so
//! they start a phase within a fraction of a microsecond while the run keeps them busy.
//!
//! Work is split into chunks, claimed by the caller from the first on and by the helpers from the
//! last back ([`Claims`]: each thread mostly gets the same part of the data every second, which
//! stays in its core's caches), and results come back indexed by
//! chunk, so what a phase computes does not depend on the number of threads or on which thread
//! ran which chunk.

use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How long a helper waits for the next phase (spinning, then yielding) before it sleeps.
pub const SPIN: Duration = Duration::from_millis(2);

type Job = *const (dyn Fn(bool) + Sync);

struct Shared {
    /// Bumped by [`Team::run`] for each phase; helpers join a phase when it changes.
    epoch: AtomicU64,
    /// The last epoch the caller closed: a helper that arrives after that takes no part.
    closed: AtomicU64,
    /// The current phase's job, valid while its epoch is open (written before the bump).
    job: Mutex<Option<SendJob>>,
    /// Helpers inside the current phase's job.
    active: AtomicUsize,
    panicked: AtomicBool,
    stop: AtomicBool,
    /// Helpers asleep (or about to be) on `wake`.
    sleepers: AtomicUsize,
    lock: Mutex<()>,
    wake: Condvar,
}

#[derive(Clone, Copy)]
struct SendJob(Job);
// SAFETY: the pointee is `Sync` and outlives every use (`Team::run` waits for the helpers).
unsafe impl Send for SendJob {}

/// The calling thread and `threads - 1` helpers (none for one thread: jobs then run on the
/// caller alone).
pub struct Team {
    threads: usize,
    shared: Arc<Shared>,
    helpers: Vec<JoinHandle<()>>,
}

impl Team {
    pub fn new(threads: usize) -> Self {
        let threads = threads.max(1);
        let shared = Arc::new(Shared {
            epoch: AtomicU64::new(0),
            closed: AtomicU64::new(0),
            job: Mutex::new(None),
            active: AtomicUsize::new(0),
            panicked: AtomicBool::new(false),
            stop: AtomicBool::new(false),
            sleepers: AtomicUsize::new(0),
            lock: Mutex::new(()),
            wake: Condvar::new(),
        });
        let helpers = (1..threads)
            .map(|k| {
                let sh = Arc::clone(&shared);
                std::thread::Builder::new()
                    .name(format!("grid_sim-team-{k}"))
                    .spawn(move || helper(&sh))
                    .expect("spawn a team thread")
            })
            .collect();
        Team {
            threads,
            shared,
            helpers,
        }
    }

    /// Run `f` on the caller and on every helper that joins before the caller's own call
    /// returns, then wait for the helpers inside it. `f` must claim its work (a shared counter),
    /// so that the caller alone does it all if no helper comes (a busy machine: the caller never
    /// waits for a helper that is not running). A panic in a helper is raised again here.
    fn run(&self, f: &(dyn Fn(bool) + Sync)) {
        if self.threads == 1 {
            f(false);
            return;
        }
        let sh = &*self.shared;
        // SAFETY (of the lifetime erased here): helpers call the job only after joining this
        // epoch before it closed, and this function returns only when none is inside it.
        let job: Job = unsafe { std::mem::transmute::<&(dyn Fn(bool) + Sync), Job>(f) };
        *sh.job.lock().unwrap() = Some(SendJob(job));
        let e = sh.epoch.fetch_add(1, Ordering::SeqCst) + 1;
        if sh.sleepers.load(Ordering::SeqCst) > 0 {
            let _g = sh.lock.lock().unwrap();
            sh.wake.notify_all();
        }
        let mine = catch_unwind(AssertUnwindSafe(|| f(false)));
        sh.closed.store(e, Ordering::SeqCst);
        let t0 = Instant::now();
        while sh.active.load(Ordering::SeqCst) > 0 {
            pause(t0);
        }
        *sh.job.lock().unwrap() = None;
        if let Err(p) = mine {
            resume_unwind(p);
        }
        if sh.panicked.swap(false, Ordering::SeqCst) {
            panic!("a grid_sim team thread panicked");
        }
    }

    /// `f(i)` for `i` in `0..n`, on the whole team; the results in index order.
    pub fn map_indices<R: Send>(&self, n: usize, f: impl Fn(usize) -> R + Sync) -> Vec<R> {
        let slots: Vec<Mutex<Option<R>>> = (0..n).map(|_| Mutex::new(None)).collect();
        let claims = Claims::new(n);
        self.run(&|helper| {
            while let Some(i) = claims.next(helper) {
                let r = f(i);
                *slots[i].lock().unwrap() = Some(r);
            }
        });
        slots
            .into_iter()
            .map(|s| s.into_inner().unwrap().expect("every index ran"))
            .collect()
    }

    /// `f(i, chunk)` for the chunks of `ch` items of `data`, on the whole team; the results in
    /// chunk order.
    pub fn map_chunks<T: Sync, R: Send>(
        &self,
        data: &[T],
        ch: usize,
        f: impl Fn(usize, &[T]) -> R + Sync,
    ) -> Vec<R> {
        self.map_indices(data.len().div_ceil(ch), |i| {
            f(i, &data[i * ch..((i + 1) * ch).min(data.len())])
        })
    }

    /// [`Team::map_chunks`] with each chunk borrowed mutably by the one member that claims it.
    pub fn map_chunks_mut<T: Send, R: Send>(
        &self,
        data: &mut [T],
        ch: usize,
        f: impl Fn(usize, &mut [T]) -> R + Sync,
    ) -> Vec<R> {
        let chunks: Vec<Mutex<(&mut [T], Option<R>)>> =
            data.chunks_mut(ch).map(|c| Mutex::new((c, None))).collect();
        let claims = Claims::new(chunks.len());
        self.run(&|helper| {
            while let Some(i) = claims.next(helper) {
                let mut g = chunks[i].lock().unwrap();
                let r = f(i, g.0);
                g.1 = Some(r);
            }
        });
        chunks
            .into_iter()
            .map(|c| c.into_inner().unwrap().1.expect("every chunk ran"))
            .collect()
    }
}

/// The chunks of one phase, claimed by the caller from the first on and by the helpers from the
/// last back: on two threads each one mostly gets the same part of the data every second (it
/// stays in its core's caches), and neither waits for the other at the end.
struct Claims {
    n: usize,
    taken: AtomicUsize,
    front: AtomicUsize,
    back: AtomicUsize,
}

impl Claims {
    fn new(n: usize) -> Self {
        Claims {
            n,
            taken: AtomicUsize::new(0),
            front: AtomicUsize::new(0),
            back: AtomicUsize::new(0),
        }
    }

    /// The next chunk for the caller (`helper` false) or a helper, or `None` when all are
    /// claimed. At most `n` claims succeed, so the front's and the back's never meet.
    fn next(&self, helper: bool) -> Option<usize> {
        if self.taken.fetch_add(1, Ordering::Relaxed) >= self.n {
            return None;
        }
        Some(if helper {
            self.n - 1 - self.back.fetch_add(1, Ordering::Relaxed)
        } else {
            self.front.fetch_add(1, Ordering::Relaxed)
        })
    }
}

impl Drop for Team {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        {
            let _g = self.shared.lock.lock().unwrap();
            self.shared.wake.notify_all();
        }
        for h in self.helpers.drain(..) {
            let _ = h.join();
        }
    }
}

/// Wait a little: spin for the first microseconds, then give the core to another thread (on a
/// busy machine the thread waited for may need it).
#[inline]
fn pause(t0: Instant) {
    if t0.elapsed() < PURE_SPIN {
        std::hint::spin_loop();
    } else {
        std::thread::yield_now();
    }
}

/// How long a wait spins before it yields.
const PURE_SPIN: Duration = Duration::from_micros(50);

fn helper(sh: &Shared) {
    let mut seen = 0u64;
    loop {
        // wait for the next phase: spin, then yield, then sleep
        let t0 = Instant::now();
        loop {
            if sh.stop.load(Ordering::SeqCst) {
                return;
            }
            if sh.epoch.load(Ordering::SeqCst) != seen {
                break;
            }
            if t0.elapsed() > SPIN {
                let mut g = sh.lock.lock().unwrap();
                sh.sleepers.fetch_add(1, Ordering::SeqCst);
                while sh.epoch.load(Ordering::SeqCst) == seen && !sh.stop.load(Ordering::SeqCst) {
                    g = sh.wake.wait(g).unwrap();
                }
                sh.sleepers.fetch_sub(1, Ordering::SeqCst);
                drop(g);
            } else {
                pause(t0);
            }
        }
        seen = sh.epoch.load(Ordering::SeqCst);
        // join the phase unless the caller has closed it already
        sh.active.fetch_add(1, Ordering::SeqCst);
        if sh.closed.load(Ordering::SeqCst) >= seen {
            sh.active.fetch_sub(1, Ordering::SeqCst);
            continue;
        }
        let job = sh.job.lock().unwrap().expect("a job for an open phase");
        // SAFETY: `Team::run` keeps the job alive while a helper that joined is inside it.
        let f = unsafe { &*job.0 };
        if catch_unwind(AssertUnwindSafe(|| f(true))).is_err() {
            sh.panicked.store(true, Ordering::SeqCst);
        }
        sh.active.fetch_sub(1, Ordering::SeqCst);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn map_chunks_returns_every_chunk_in_order_whatever_the_team_size() {
        let data: Vec<u64> = (0..10_000).collect();
        let one = Team::new(1).map_chunks(&data, 37, |i, c| (i, c.iter().sum::<u64>()));
        for threads in [2, 3, 4] {
            let team = Team::new(threads);
            for _ in 0..50 {
                let many = team.map_chunks(&data, 37, |i, c| (i, c.iter().sum::<u64>()));
                assert_eq!(many, one);
            }
        }
        assert_eq!(one.len(), 10_000usize.div_ceil(37));
        assert_eq!(
            Team::new(2).map_indices(16, |i| i * i),
            (0..16).map(|i| i * i).collect::<Vec<_>>()
        );
        assert_eq!(one.iter().map(|r| r.1).sum::<u64>(), 10_000 * 9_999 / 2);
    }

    #[test]
    fn claims_from_both_ends_give_every_chunk_once_the_caller_the_first() {
        for n in [0usize, 1, 2, 7, 64] {
            let c = Claims::new(n);
            let mut got = Vec::new();
            // the caller twice, then a helper, and so on, until both are refused
            for k in 0.. {
                match c.next(k % 3 == 2) {
                    Some(i) => got.push((k % 3 == 2, i)),
                    None if c.next(false).is_none() && c.next(true).is_none() => break,
                    None => unreachable!("a claim was refused before all were taken"),
                }
            }
            let mut idx: Vec<usize> = got.iter().map(|g| g.1).collect();
            idx.sort_unstable();
            assert_eq!(idx, (0..n).collect::<Vec<_>>(), "n = {n}");
            if n > 0 {
                assert_eq!(got[0], (false, 0));
            }
            if n > 2 {
                assert_eq!(got[2], (true, n - 1), "the helper starts at the last chunk");
            }
        }
    }

    #[test]
    fn map_chunks_mut_writes_each_item_once_and_helpers_wake_after_sleeping() {
        let team = Team::new(2);
        let mut data = vec![0u32; 5_000];
        let lens = team.map_chunks_mut(&mut data, 64, |i, c| {
            for x in c.iter_mut() {
                *x += i as u32 + 1;
            }
            c.len()
        });
        assert!(data
            .iter()
            .enumerate()
            .all(|(j, &x)| x == (j / 64) as u32 + 1));
        assert_eq!(lens.iter().sum::<usize>(), 5_000);
        assert_eq!(lens.len(), 5_000usize.div_ceil(64));
        // longer than the spin: the helper sleeps, and the next phases still give every item
        std::thread::sleep(SPIN * 3);
        for _ in 0..20 {
            let lens = team.map_chunks_mut(&mut data, 64, |_, c| c.len());
            assert_eq!(lens.iter().sum::<usize>(), 5_000);
        }
    }

    #[test]
    fn a_panic_in_any_member_reaches_the_caller_and_the_team_goes_on() {
        let team = Team::new(2);
        let data: Vec<u32> = (0..1_000).collect();
        for _ in 0..20 {
            let r = catch_unwind(AssertUnwindSafe(|| {
                team.map_chunks(&data, 10, |i, _| {
                    if i == 57 {
                        panic!("chunk 57 fails");
                    }
                    i
                })
            }));
            assert!(r.is_err());
        }
        let ok = team.map_chunks(&data, 10, |i, _| i);
        assert_eq!(ok, (0..100).collect::<Vec<_>>());
    }
}
