//! The frames a sender keeps for a restarted consumer.

/// The last `capacity` frames pushed, oldest first, in one allocation
/// overwritten in place (a plain copy per batch: this runs for every batch
/// at full speed).
#[derive(Debug, Clone)]
pub struct ReplayRing<T> {
    buf: Vec<T>,
    capacity: usize,
    /// Index of the oldest frame once the ring is full (0 before).
    start: usize,
}

impl<T: Copy> ReplayRing<T> {
    pub fn new(capacity: usize) -> Self {
        Self { buf: Vec::new(), capacity, start: 0 }
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    pub fn len(&self) -> usize {
        self.buf.len()
    }

    pub fn is_empty(&self) -> bool {
        self.buf.is_empty()
    }

    /// Appends `frames`, dropping the oldest beyond the capacity.
    pub fn push(&mut self, frames: &[T]) {
        let mut rest = &frames[frames.len().saturating_sub(self.capacity)..];
        if self.buf.len() < self.capacity {
            let (now, later) = rest.split_at((self.capacity - self.buf.len()).min(rest.len()));
            self.buf.extend_from_slice(now);
            rest = later;
        }
        while !rest.is_empty() {
            let n = (self.capacity - self.start).min(rest.len());
            self.buf[self.start..self.start + n].copy_from_slice(&rest[..n]);
            self.start = (self.start + n) % self.capacity;
            rest = &rest[n..];
        }
    }

    /// The frames, oldest first, in two pieces.
    pub fn as_slices(&self) -> (&[T], &[T]) {
        let (newer, older) = self.buf.split_at(self.start);
        (older, newer)
    }

    pub fn oldest(&self) -> Option<&T> {
        self.as_slices().0.first()
    }
}

#[cfg(test)]
mod tests {
    use super::ReplayRing;

    fn contents(r: &ReplayRing<u32>) -> Vec<u32> {
        let (a, b) = r.as_slices();
        a.iter().chain(b).copied().collect()
    }

    #[test]
    fn keeps_the_last_frames_in_order_whatever_the_batch_sizes() {
        let mut r = ReplayRing::new(10);
        let mut all = Vec::new();
        let mut next = 0u32;
        for size in [3usize, 4, 0, 5, 1, 9, 10, 23, 2, 7] {
            let batch: Vec<u32> = (next..next + size as u32).collect();
            next += size as u32;
            r.push(&batch);
            all.extend(batch);
            let want: Vec<u32> = all[all.len().saturating_sub(10)..].to_vec();
            assert_eq!(contents(&r), want, "after a batch of {size}");
            assert_eq!(r.oldest().copied(), want.first().copied());
        }
        let mut none = ReplayRing::<u32>::new(0);
        none.push(&[1, 2, 3]);
        assert!(none.is_empty());
    }
}
