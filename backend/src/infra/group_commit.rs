//! Group commit: concurrent requests gathered into one database transaction, each still answered
//! with its own result (as a TigerBeetle batch is).
//!
//! A request is queued and answered through a oneshot channel. While fewer than `lanes` batches
//! are running, a new one starts at once with everything queued (up to `max_batch`); while all
//! lanes are busy, requests queue, and the next free lane takes them together. So under light
//! load a request waits for nobody (a batch of one), and under heavy load the batch grows with
//! the load: one commit (one WAL flush) serves many requests. No timer is involved.
//!
//! Two requests with the same `key` (a driver) never share a batch, nor run in two batches at
//! once: the later one waits for a batch after the earlier one's, so a batch's requests are
//! independent of each other and of the other running batch (one wallet debited once per batch)
//! and one driver's answers are those of a serial execution in queue order.
//!
//! A request may also name a shared resource ([`GroupCommit::with_place`]: for a purchase, its
//! slot). Many requests of one batch may share it, but two running batches never do: a request
//! whose resource is in a running batch waits for a later batch. So concurrent batches never
//! wait for each other's row locks (one batch holding a slot's row until its commit is flushed
//! while another batch waits for it would serialize the lanes).
//!
//! Batches run in spawned tasks, never inside a request's future: a client that hangs up cannot
//! cancel a batch that carries other clients' requests.

use std::collections::{HashSet, VecDeque};
use std::future::Future;
use std::hash::Hash;
use std::pin::Pin;
use std::sync::{Arc, Mutex};

use tokio::sync::oneshot;

/// Runs one batch: one result per request, in the same order.
pub type Executor<O, R> =
    Arc<dyn Fn(Vec<O>) -> Pin<Box<dyn Future<Output = Vec<R>> + Send>> + Send + Sync>;

pub struct GroupCommit<O, R, K> {
    inner: Arc<Inner<O, R, K>>,
}

impl<O, R, K> Clone for GroupCommit<O, R, K> {
    fn clone(&self) -> Self {
        GroupCommit {
            inner: self.inner.clone(),
        }
    }
}

struct Inner<O, R, K> {
    queue: Mutex<Queue<O, R, K>>,
    max_batch: usize,
    lanes: usize,
    key: fn(&O) -> K,
    /// The shared resource of a request (a hash: a collision only makes a request wait longer).
    place: Option<fn(&O) -> u64>,
    exec: Executor<O, R>,
    /// Called with each batch's size (metrics).
    observe: fn(usize),
}

struct Queue<O, R, K> {
    waiting: VecDeque<(O, oneshot::Sender<R>)>,
    running: usize,
    /// The keys of the requests in running batches.
    busy: HashSet<K>,
    /// The places of the requests in running batches.
    busy_places: HashSet<u64>,
}

/// The request's batch ended without answering it (its task panicked).
#[derive(Debug, thiserror::Error)]
#[error("the batch carrying this request failed")]
pub struct Lost;

impl<O, R, K> GroupCommit<O, R, K>
where
    O: Send + 'static,
    R: Send + 'static,
    K: Hash + Eq + Send + 'static,
{
    pub fn new(
        max_batch: usize,
        lanes: usize,
        key: fn(&O) -> K,
        observe: fn(usize),
        exec: Executor<O, R>,
    ) -> Self {
        GroupCommit {
            inner: Arc::new(Inner {
                queue: Mutex::new(Queue {
                    waiting: VecDeque::new(),
                    running: 0,
                    busy: HashSet::new(),
                    busy_places: HashSet::new(),
                }),
                max_batch: max_batch.max(1),
                lanes: lanes.max(1),
                key,
                place: None,
                exec,
                observe,
            }),
        }
    }

    /// Requests with the same `place` may share a batch but never run in two batches at once.
    /// (Call before the first request.)
    pub fn with_place(mut self, place: fn(&O) -> u64) -> Self {
        Arc::get_mut(&mut self.inner)
            .expect("with_place before the batcher is shared")
            .place = Some(place);
        self
    }

    /// Queue one request and wait for its answer.
    pub async fn submit(&self, order: O) -> Result<R, Lost> {
        let (tx, rx) = oneshot::channel();
        let start_lane = {
            let mut q = self.inner.queue.lock().expect("group commit queue");
            q.waiting.push_back((order, tx));
            if q.running < self.inner.lanes {
                q.running += 1;
                true
            } else {
                false
            }
        };
        if start_lane {
            tokio::spawn(lane(self.inner.clone()));
        }
        rx.await.map_err(|_| Lost)
    }
}

/// One lane: take a batch, run it, answer it; again while requests wait.
fn lane<O, R, K>(inner: Arc<Inner<O, R, K>>) -> Pin<Box<dyn Future<Output = ()> + Send>>
where
    O: Send + 'static,
    R: Send + 'static,
    K: Hash + Eq + Send + 'static,
{
    Box::pin(lane_loop(inner))
}

async fn lane_loop<O, R, K>(inner: Arc<Inner<O, R, K>>)
where
    O: Send + 'static,
    R: Send + 'static,
    K: Hash + Eq + Send + 'static,
{
    // Gives the lane and its batch's keys back even if a batch panics (its requests then see
    // `Lost`); a lane that ends that way starts a new one when requests still wait.
    struct Release<O: Send + 'static, R: Send + 'static, K: Hash + Eq + Send + 'static> {
        inner: Arc<Inner<O, R, K>>,
        keys: Vec<K>,
        places: Vec<u64>,
        running: bool,
    }
    impl<O: Send + 'static, R: Send + 'static, K: Hash + Eq + Send + 'static> Drop
        for Release<O, R, K>
    {
        fn drop(&mut self) {
            let Ok(mut q) = self.inner.queue.lock() else {
                return;
            };
            for k in self.keys.drain(..) {
                q.busy.remove(&k);
            }
            for p in self.places.drain(..) {
                q.busy_places.remove(&p);
            }
            if self.running {
                match tokio::runtime::Handle::try_current() {
                    // The lane goes on in a new task (`running` stays counted).
                    Ok(rt) if !q.waiting.is_empty() => {
                        rt.spawn(lane(self.inner.clone()));
                    }
                    _ => q.running -= 1,
                }
            }
        }
    }
    let mut release = Release {
        inner: inner.clone(),
        keys: Vec::new(),
        places: Vec::new(),
        running: true,
    };
    loop {
        let batch = {
            let mut q = release.inner.queue.lock().expect("group commit queue");
            for k in release.keys.drain(..) {
                q.busy.remove(&k);
            }
            for p in release.places.drain(..) {
                q.busy_places.remove(&p);
            }
            let Queue {
                waiting,
                busy,
                busy_places,
                ..
            } = &mut *q;
            let batch = take_batch(
                waiting,
                busy,
                busy_places,
                inner.max_batch,
                inner.key,
                inner.place,
            );
            if batch.is_empty() {
                // What still waits belongs to a running batch's drivers: that lane takes it.
                q.running -= 1;
                release.running = false;
                return;
            }
            release.keys = batch.iter().map(|(o, _)| (inner.key)(o)).collect();
            for o in &batch {
                q.busy.insert((inner.key)(&o.0));
            }
            if let Some(place) = inner.place {
                let places: HashSet<u64> = batch.iter().map(|(o, _)| place(o)).collect();
                q.busy_places.extend(places.iter().copied());
                release.places = places.into_iter().collect();
            }
            batch
        };
        (inner.observe)(batch.len());
        let (orders, answers): (Vec<O>, Vec<oneshot::Sender<R>>) = batch.into_iter().unzip();
        let results = (inner.exec)(orders).await;
        for (answer, r) in answers.into_iter().zip(results) {
            // The requester may have gone (client hung up): its result is in the database anyway.
            let _ = answer.send(r);
        }
    }
}

/// Up to `max` queued requests in queue order, at most one per key, none whose key is `busy`
/// and none whose place is busy (in a running batch); the others stay queued in their order.
fn take_batch<O, S, K: Hash + Eq>(
    waiting: &mut VecDeque<(O, S)>,
    busy: &HashSet<K>,
    busy_places: &HashSet<u64>,
    max: usize,
    key: fn(&O) -> K,
    place: Option<fn(&O) -> u64>,
) -> Vec<(O, S)> {
    let mut keys = HashSet::new();
    let mut batch = Vec::new();
    let mut kept = VecDeque::new();
    while let Some(item) = waiting.pop_front() {
        let k = key(&item.0);
        let free = place.is_none_or(|p| !busy_places.contains(&p(&item.0)));
        if batch.len() < max && free && !busy.contains(&k) && keys.insert(k) {
            batch.push(item);
        } else {
            kept.push_back(item);
            if batch.len() >= max {
                break;
            }
        }
    }
    kept.append(waiting);
    *waiting = kept;
    batch
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::time::Duration;

    #[test]
    fn a_batch_takes_one_request_per_key_in_queue_order() {
        let mut q: VecDeque<((u32, u32), ())> = [(1, 0), (2, 1), (1, 2), (3, 3), (2, 4), (4, 5)]
            .into_iter()
            .map(|o| (o, ()))
            .collect();
        let none = HashSet::new();
        let b: Vec<u32> = take_batch(&mut q, &none, &HashSet::new(), 3, |o| o.0, None)
            .into_iter()
            .map(|x| x.0 .1)
            .collect();
        assert_eq!(b, vec![0, 1, 3]);
        let rest: Vec<u32> = q.iter().map(|x| x.0 .1).collect();
        assert_eq!(rest, vec![2, 4, 5], "the skipped keep their order");
        let busy: HashSet<u32> = [2].into_iter().collect();
        let b: Vec<u32> = take_batch(&mut q, &busy, &HashSet::new(), 10, |o| o.0, None)
            .into_iter()
            .map(|x| x.0 .1)
            .collect();
        assert_eq!(b, vec![2, 5], "a key in a running batch waits");
        let b: Vec<u32> = take_batch(&mut q, &none, &HashSet::new(), 10, |o| o.0, None)
            .into_iter()
            .map(|x| x.0 .1)
            .collect();
        assert_eq!(b, vec![4]);
        assert!(q.is_empty());
    }

    #[test]
    fn requests_of_one_place_share_a_batch_but_a_busy_place_waits() {
        // (key, place, id)
        let mut q: VecDeque<((u32, u64, u32), ())> = [(1, 7, 0), (2, 7, 1), (3, 8, 2), (4, 9, 3)]
            .into_iter()
            .map(|o| (o, ()))
            .collect();
        let busy_places: HashSet<u64> = [8].into_iter().collect();
        let b: Vec<u32> = take_batch(
            &mut q,
            &HashSet::new(),
            &busy_places,
            10,
            |o| o.0,
            Some(|o: &(u32, u64, u32)| o.1),
        )
        .into_iter()
        .map(|x| x.0 .2)
        .collect();
        assert_eq!(b, vec![0, 1, 3], "one place twice in a batch is fine");
        let rest: Vec<u32> = q.iter().map(|x| x.0 .2).collect();
        assert_eq!(rest, vec![2], "a place of a running batch waits");
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn two_running_batches_never_share_a_place() {
        static RUNNING: Mutex<Vec<u64>> = Mutex::new(Vec::new());
        static OVERLAPS: AtomicUsize = AtomicUsize::new(0);
        let exec: Executor<(u32, u64), u32> = Arc::new(|orders: Vec<(u32, u64)>| {
            Box::pin(async move {
                let places: HashSet<u64> = orders.iter().map(|o| o.1).collect();
                {
                    let mut r = RUNNING.lock().unwrap();
                    if r.iter().any(|p| places.contains(p)) {
                        OVERLAPS.fetch_add(1, Ordering::Relaxed);
                    }
                    r.extend(places.iter().copied());
                }
                tokio::time::sleep(Duration::from_millis(3)).await;
                RUNNING.lock().unwrap().retain(|p| !places.contains(p));
                orders.iter().map(|o| o.0).collect()
            })
        });
        let gc = GroupCommit::new(16, 3, |o: &(u32, u64)| o.0, |_| {}, exec)
            .with_place(|o: &(u32, u64)| o.1);
        let tasks: Vec<_> = (0..300u32)
            .map(|i| {
                let gc = gc.clone();
                tokio::spawn(async move { (i, gc.submit((i, u64::from(i % 5))).await.unwrap()) })
            })
            .collect();
        for t in tasks {
            let (i, r) = t.await.unwrap();
            assert_eq!(r, i);
        }
        assert_eq!(
            OVERLAPS.load(Ordering::Relaxed),
            0,
            "a place ran in two batches at once"
        );
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn every_request_gets_its_own_answer_and_batches_grow_under_load() {
        static BATCHES: AtomicUsize = AtomicUsize::new(0);
        static LARGEST: AtomicUsize = AtomicUsize::new(0);
        let exec: Executor<(u32, u32), u32> = Arc::new(|orders: Vec<(u32, u32)>| {
            Box::pin(async move {
                tokio::time::sleep(Duration::from_millis(5)).await;
                orders.iter().map(|o| o.1 * 10).collect()
            })
        });
        let gc = GroupCommit::new(
            64,
            1,
            |o: &(u32, u32)| o.0,
            |n| {
                BATCHES.fetch_add(1, Ordering::Relaxed);
                LARGEST.fetch_max(n, Ordering::Relaxed);
            },
            exec,
        );
        let tasks: Vec<_> = (0..200u32)
            .map(|i| {
                let gc = gc.clone();
                tokio::spawn(async move { (i, gc.submit((i % 50, i)).await.unwrap()) })
            })
            .collect();
        for t in tasks {
            let (i, r) = t.await.unwrap();
            assert_eq!(r, i * 10, "request {i} got another request's answer");
        }
        let batches = BATCHES.load(Ordering::Relaxed);
        assert!(
            batches < 200,
            "200 concurrent requests ran in {batches} batches"
        );
        assert!(
            LARGEST.load(Ordering::Relaxed) <= 50,
            "one request per key per batch"
        );
    }

    #[tokio::test]
    async fn a_panicking_batch_loses_its_requests_but_not_the_lane() {
        static CALLS: AtomicUsize = AtomicUsize::new(0);
        let exec: Executor<u32, u32> = Arc::new(|orders: Vec<u32>| {
            Box::pin(async move {
                if CALLS.fetch_add(1, Ordering::Relaxed) == 0 {
                    panic!("first batch fails");
                }
                orders
            })
        });
        let gc = GroupCommit::new(8, 1, |o: &u32| *o, |_| {}, exec);
        assert!(gc.submit(1).await.is_err());
        assert_eq!(
            gc.submit(2).await.unwrap(),
            2,
            "the next request still runs"
        );
    }
}
