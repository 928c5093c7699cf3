//! A lock-free single-slot hand-over of boxed values between two threads.
//!
//! The control thread must neither lock nor allocate, yet it receives new parameter sets and
//! hands out filled histograms. A [`SwapSlot`] holds at most one `Box<T>`; putting and taking
//! are single atomic swaps, and the boxes are allocated and freed by the other thread.

use std::ptr;
use std::sync::atomic::{AtomicPtr, Ordering};

/// One slot that holds at most one `Box<T>`.
pub struct SwapSlot<T> {
    value: AtomicPtr<T>,
}

// SAFETY: the slot transfers ownership of a Box<T> between threads; T must be Send.
unsafe impl<T: Send> Send for SwapSlot<T> {}
// SAFETY: every access is one atomic swap, so concurrent put/take never alias a value.
unsafe impl<T: Send> Sync for SwapSlot<T> {}

impl<T> Default for SwapSlot<T> {
    fn default() -> Self {
        Self {
            value: AtomicPtr::new(ptr::null_mut()),
        }
    }
}

impl<T> SwapSlot<T> {
    /// An empty slot.
    pub fn new() -> Self {
        Self::default()
    }

    /// Puts `value` into the slot and returns what was there before, if anything.
    pub fn put(&self, value: Box<T>) -> Option<Box<T>> {
        let previous = self.value.swap(Box::into_raw(value), Ordering::AcqRel);
        // SAFETY: every non-null pointer in the slot came from Box::into_raw and is owned by
        // the slot alone; the swap transferred that ownership to us.
        (!previous.is_null()).then(|| unsafe { Box::from_raw(previous) })
    }

    /// Takes the value out of the slot, leaving it empty.
    pub fn take(&self) -> Option<Box<T>> {
        let previous = self.value.swap(ptr::null_mut(), Ordering::AcqRel);
        // SAFETY: as in `put`.
        (!previous.is_null()).then(|| unsafe { Box::from_raw(previous) })
    }

    /// Whether the slot holds a value (a hint: the other thread may change it right after).
    pub fn is_occupied(&self) -> bool {
        !self.value.load(Ordering::Acquire).is_null()
    }
}

impl<T> Drop for SwapSlot<T> {
    fn drop(&mut self) {
        drop(self.take());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn put_returns_the_previous_value_and_take_empties() {
        let slot = SwapSlot::new();
        assert!(slot.put(Box::new(1)).is_none());
        assert_eq!(slot.put(Box::new(2)).as_deref(), Some(&1));
        assert!(slot.is_occupied());
        assert_eq!(slot.take().as_deref(), Some(&2));
        assert!(slot.take().is_none());
    }

    #[test]
    fn every_value_put_by_one_thread_arrives_exactly_once_or_is_returned() {
        let slot = Arc::new(SwapSlot::new());
        let producer = {
            let slot = slot.clone();
            std::thread::spawn(move || {
                let mut returned = Vec::new();
                for i in 0..10_000u64 {
                    if let Some(old) = slot.put(Box::new(i)) {
                        returned.push(*old);
                    }
                }
                returned
            })
        };
        let mut taken = Vec::new();
        while !producer.is_finished() || slot.is_occupied() {
            if let Some(v) = slot.take() {
                taken.push(*v);
            }
        }
        let mut all = producer.join().unwrap();
        all.extend(taken);
        all.sort_unstable();
        assert_eq!(all, (0..10_000).collect::<Vec<_>>());
    }
}
