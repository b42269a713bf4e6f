//! Fixed delay line: what goes in comes out exactly N pushes later.

use std::collections::VecDeque;

/// A FIFO of fixed length N: `push` returns the value pushed N calls earlier (the initial value
/// while the line fills). N = 0 passes values straight through. Allocates once, at construction.
#[derive(Debug, Clone)]
pub struct DelayLine<T: Copy> {
    buf: VecDeque<T>,
    steps: usize,
}

impl<T: Copy> DelayLine<T> {
    /// A line of `steps` whole steps, pre-filled with `initial`.
    pub fn new(steps: usize, initial: T) -> Self {
        let mut buf = VecDeque::with_capacity(steps + 1);
        buf.extend(std::iter::repeat_n(initial, steps));
        Self { buf, steps }
    }

    /// The delay in steps.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Pushes `x` and returns the value from `steps` pushes ago.
    pub fn push(&mut self, x: T) -> T {
        self.buf.push_back(x);
        self.buf.pop_front().expect("the line holds steps + 1 values after a push")
    }

    /// The values in the line, oldest (next out) first.
    pub fn iter(&self) -> impl Iterator<Item = &T> {
        self.buf.iter()
    }

    /// Applies `f` to every value in the line.
    pub fn map_in_place(&mut self, f: impl FnMut(&mut T)) {
        self.buf.iter_mut().for_each(f);
    }

    /// Refills the whole line with `x` (e.g. on re-initialisation).
    pub fn fill(&mut self, x: T) {
        self.buf.iter_mut().for_each(|v| *v = x);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_line_of_n_steps_delays_by_exactly_n() {
        for n in [0usize, 1, 2, 7, 20] {
            let mut d = DelayLine::new(n, -1i64);
            for k in 0..100i64 {
                let out = d.push(k);
                let want = if (k as usize) < n { -1 } else { k - n as i64 };
                assert_eq!(out, want, "n = {n}, k = {k}");
            }
        }
    }

    #[test]
    fn push_does_not_grow_the_buffer() {
        let mut d = DelayLine::new(3, 0.0);
        let cap = d.buf.capacity();
        for k in 0..1000 {
            d.push(k as f64);
        }
        assert_eq!(d.buf.capacity(), cap);
        assert_eq!(d.buf.len(), 3);
    }
}
