//! The vehicles of one lane, front first: a double-ended queue of vehicle ids that keeps up to
//! [`INLINE`] of them inside its own 64-byte record.
//!
//! Every second the day mode reads each active lane's queue several times (its rear vehicle, its
//! vehicles in order, its front vehicle at the lane end). With a `VecDeque` each of those reads
//! is two dependent loads, the header and then the buffer somewhere else on the heap, and on the
//! Manhattan grid (about 60,000 lanes) both mostly miss the caches. Here the ids of a lane that
//! holds at most [`INLINE`] vehicles (every lane inside the grid: a block's approach lane holds
//! 11 at jam density, a junction's internal lane 3) sit in the record itself, one cache line. A
//! queue that outgrows it (a 200-m entry lane at the boundary) moves to a `VecDeque` and stays
//! there. The order of the ids is all that matters to the simulation, so the results do not
//! depend on which form a queue has.

use std::collections::VecDeque;

/// Vehicle ids kept in the record itself.
pub const INLINE: usize = 14;

#[derive(Clone, Debug)]
enum Store {
    /// `buf[head .. head + len]`, front first.
    Inline {
        head: u8,
        len: u8,
        buf: [u32; INLINE],
    },
    Heap(VecDeque<u32>),
}

/// See the [module](self) documentation.
#[derive(Clone, Debug)]
#[repr(align(64))]
pub struct LaneQueue(Store);

impl Default for LaneQueue {
    fn default() -> Self {
        LaneQueue(Store::Inline {
            head: 0,
            len: 0,
            buf: [0; INLINE],
        })
    }
}

/// Front-to-back iterator over a queue's ids.
pub type Iter<'a> = std::iter::Chain<std::slice::Iter<'a, u32>, std::slice::Iter<'a, u32>>;

impl LaneQueue {
    /// An empty queue for a lane that may hold `n` vehicles (on the heap from the start if that
    /// is more than [`INLINE`]).
    pub fn with_capacity(n: usize) -> Self {
        if n <= INLINE {
            Self::default()
        } else {
            LaneQueue(Store::Heap(VecDeque::with_capacity(n)))
        }
    }

    /// The ids front first, as at most two slices (as [`VecDeque::as_slices`]).
    #[inline]
    pub fn as_slices(&self) -> (&[u32], &[u32]) {
        match &self.0 {
            Store::Inline { head, len, buf } => {
                (&buf[*head as usize..(*head + *len) as usize], &[])
            }
            Store::Heap(q) => q.as_slices(),
        }
    }

    #[inline]
    pub fn iter(&self) -> Iter<'_> {
        let (a, b) = self.as_slices();
        a.iter().chain(b.iter())
    }

    #[inline]
    pub fn len(&self) -> usize {
        match &self.0 {
            Store::Inline { len, .. } => *len as usize,
            Store::Heap(q) => q.len(),
        }
    }

    #[inline]
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    #[inline]
    pub fn front(&self) -> Option<&u32> {
        match &self.0 {
            Store::Inline { head, len, buf } => (*len > 0).then(|| &buf[*head as usize]),
            Store::Heap(q) => q.front(),
        }
    }

    #[inline]
    pub fn back(&self) -> Option<&u32> {
        match &self.0 {
            Store::Inline { head, len, buf } => {
                (*len > 0).then(|| &buf[(*head + *len) as usize - 1])
            }
            Store::Heap(q) => q.back(),
        }
    }

    #[inline]
    pub fn pop_front(&mut self) -> Option<u32> {
        match &mut self.0 {
            Store::Inline { head, len, buf } => {
                if *len == 0 {
                    return None;
                }
                let v = buf[*head as usize];
                *len -= 1;
                *head = if *len == 0 { 0 } else { *head + 1 };
                Some(v)
            }
            Store::Heap(q) => q.pop_front(),
        }
    }

    /// The heap form, moved to once a queue would outgrow its record.
    fn spill(&mut self) -> &mut VecDeque<u32> {
        if let Store::Inline { .. } = self.0 {
            let mut q = VecDeque::with_capacity(2 * INLINE);
            q.extend(self.iter().copied());
            self.0 = Store::Heap(q);
        }
        match &mut self.0 {
            Store::Heap(q) => q,
            Store::Inline { .. } => unreachable!("spilled above"),
        }
    }

    /// Room for one more id at the back of the inline form (moving the ids to the start of the
    /// buffer if they reach its end); false when it is full.
    #[inline]
    fn room_at_back(&mut self) -> bool {
        match &mut self.0 {
            Store::Inline { head, len, buf } => {
                if (*len as usize) == INLINE {
                    return false;
                }
                if (*head + *len) as usize == INLINE {
                    buf.copy_within(*head as usize..INLINE, 0);
                    *head = 0;
                }
                true
            }
            Store::Heap(_) => false,
        }
    }

    #[inline]
    pub fn push_back(&mut self, v: u32) {
        if self.room_at_back() {
            if let Store::Inline { head, len, buf } = &mut self.0 {
                buf[(*head + *len) as usize] = v;
                *len += 1;
                return;
            }
        }
        self.spill().push_back(v);
    }

    pub fn push_front(&mut self, v: u32) {
        if let Store::Inline { head, len, buf } = &mut self.0 {
            if *head > 0 {
                *head -= 1;
                buf[*head as usize] = v;
                *len += 1;
                return;
            }
        }
        self.insert(0, v);
    }

    /// Insert `v` at index `i` (0 = the front), moving the ids from `i` on one place back.
    pub fn insert(&mut self, i: usize, v: u32) {
        assert!(
            i <= self.len(),
            "insert at {i} in a queue of {}",
            self.len()
        );
        if self.room_at_back() {
            if let Store::Inline { head, len, buf } = &mut self.0 {
                let (h, n) = (*head as usize, *len as usize);
                buf.copy_within(h + i..h + n, h + i + 1);
                buf[h + i] = v;
                *len += 1;
                return;
            }
        }
        self.spill().insert(i, v);
    }

    /// Remove and return the id at index `i`, moving the ids behind it one place forward.
    pub fn remove(&mut self, i: usize) -> Option<u32> {
        match &mut self.0 {
            Store::Inline { head, len, buf } => {
                let (h, n) = (*head as usize, *len as usize);
                if i >= n {
                    return None;
                }
                let v = buf[h + i];
                buf.copy_within(h + i + 1..h + n, h + i);
                *len -= 1;
                if *len == 0 {
                    *head = 0;
                }
                Some(v)
            }
            Store::Heap(q) => q.remove(i),
        }
    }

    pub fn swap(&mut self, i: usize, j: usize) {
        match &mut self.0 {
            Store::Inline { head, len, buf } => {
                assert!(i < *len as usize && j < *len as usize, "swap out of bounds");
                buf.swap(*head as usize + i, *head as usize + j);
            }
            Store::Heap(q) => q.swap(i, j),
        }
    }
}

impl std::ops::Index<usize> for LaneQueue {
    type Output = u32;

    #[inline]
    fn index(&self, i: usize) -> &u32 {
        match &self.0 {
            Store::Inline { head, len, buf } => {
                assert!(i < *len as usize, "index {i} in a queue of {len}");
                &buf[*head as usize + i]
            }
            Store::Heap(q) => &q[i],
        }
    }
}

impl std::ops::IndexMut<usize> for LaneQueue {
    #[inline]
    fn index_mut(&mut self, i: usize) -> &mut u32 {
        match &mut self.0 {
            Store::Inline { head, len, buf } => {
                assert!(i < *len as usize, "index {i} in a queue of {len}");
                &mut buf[*head as usize + i]
            }
            Store::Heap(q) => &mut q[i],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    fn same(q: &LaneQueue, r: &VecDeque<u32>, what: &str) {
        let got: Vec<u32> = q.iter().copied().collect();
        let want: Vec<u32> = r.iter().copied().collect();
        assert_eq!(got, want, "after {what}");
        assert_eq!(q.len(), r.len());
        assert_eq!(q.front(), r.front());
        assert_eq!(q.back(), r.back());
        for i in 0..r.len() {
            assert_eq!(q[i], r[i]);
        }
    }

    /// Random operations on queues that start inline or on the heap, sized like a lane and past
    /// the inline capacity, give what a `VecDeque` gives, in order, after every operation.
    #[test]
    fn every_operation_keeps_the_order_a_vecdeque_keeps() {
        let mut rng = Rng::new(17, 0);
        for round in 0..400 {
            let cap = [0, 3, 11, INLINE, 27][round % 5];
            let limit = [5, INLINE, INLINE + 1, 40][round % 4];
            let mut q = LaneQueue::with_capacity(cap);
            let mut r: VecDeque<u32> = VecDeque::new();
            for step in 0..300u32 {
                let op = rng.below(8) as u32;
                match op {
                    0 | 1 if r.len() < limit => {
                        q.push_back(step);
                        r.push_back(step);
                    }
                    2 if r.len() < limit => {
                        q.push_front(step);
                        r.push_front(step);
                    }
                    3 if r.len() < limit => {
                        let i = rng.below(r.len() + 1);
                        q.insert(i, step);
                        r.insert(i, step);
                    }
                    4 if !r.is_empty() => {
                        let i = rng.below(r.len());
                        assert_eq!(q.remove(i), r.remove(i));
                    }
                    5 if r.len() > 1 => {
                        let (i, j) = (rng.below(r.len()), rng.below(r.len()));
                        q.swap(i, j);
                        r.swap(i, j);
                    }
                    6 if !r.is_empty() => {
                        let i = rng.below(r.len());
                        q[i] = 1000 + step;
                        r[i] = 1000 + step;
                    }
                    _ => assert_eq!(q.pop_front(), r.pop_front()),
                }
                same(&q, &r, &format!("op {op} at step {step} of round {round}"));
            }
            assert_eq!(q.remove(r.len()), None);
        }
    }

    #[test]
    fn a_lane_inside_the_grid_stays_in_one_cache_line() {
        assert_eq!(std::mem::size_of::<LaneQueue>(), 64);
        let mut q = LaneQueue::with_capacity(11);
        for v in 0..INLINE as u32 {
            q.push_back(v);
        }
        assert!(
            matches!(q.0, Store::Inline { .. }),
            "{INLINE} ids fit inline"
        );
        q.push_back(99);
        assert!(
            matches!(q.0, Store::Heap(_)),
            "one more moves it to the heap"
        );
        assert_eq!(q.len(), INLINE + 1);
        assert_eq!(q.back(), Some(&99));
    }
}
