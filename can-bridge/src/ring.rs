//! A fixed-capacity FIFO for frames and events, so the cycle never allocates.

/// A first-in first-out queue of at most `N` `Copy` items, stored inline.
#[derive(Debug, Clone, Copy)]
pub struct Ring<T: Copy, const N: usize> {
    items: [Option<T>; N],
    head: usize,
    len: usize,
    overflows: u64,
}

impl<T: Copy, const N: usize> Ring<T, N> {
    /// An empty queue.
    pub const fn new() -> Self {
        Self {
            items: [None; N],
            head: 0,
            len: 0,
            overflows: 0,
        }
    }

    /// Appends `item`; when full, the item is dropped and counted in
    /// [`overflows`](Self::overflows). Returns whether it was stored.
    pub fn push(&mut self, item: T) -> bool {
        if self.len == N {
            self.overflows = self.overflows.saturating_add(1);
            return false;
        }
        self.items[(self.head + self.len) % N] = Some(item);
        self.len += 1;
        true
    }

    /// Appends `item`; when full, the oldest item is dropped (and counted) instead.
    pub fn push_overwrite(&mut self, item: T) {
        if self.len == N {
            self.pop();
            self.overflows = self.overflows.saturating_add(1);
        }
        self.push(item);
    }

    /// Removes the oldest item.
    pub fn pop(&mut self) -> Option<T> {
        if self.len == 0 {
            return None;
        }
        let item = self.items[self.head].take();
        self.head = (self.head + 1) % N;
        self.len -= 1;
        item
    }

    /// Number of queued items.
    pub const fn len(&self) -> usize {
        self.len
    }

    /// Whether the queue is empty.
    pub const fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Items dropped because the queue was full.
    pub const fn overflows(&self) -> u64 {
        self.overflows
    }
}

impl<T: Copy, const N: usize> Default for Ring<T, N> {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_order_and_counts_overflow() {
        let mut ring: Ring<u32, 2> = Ring::new();
        assert!(ring.push(1));
        assert!(ring.push(2));
        assert!(!ring.push(3));
        assert_eq!(ring.pop(), Some(1));
        ring.push(4);
        ring.push_overwrite(5);
        assert_eq!(
            (ring.pop(), ring.pop(), ring.pop()),
            (Some(4), Some(5), None)
        );
        assert_eq!(ring.overflows(), 2);
    }
}
