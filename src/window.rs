//! The window rule: which frames a sample stacks. A sample at position `index` of a recording
//! stacks the T frames ending at it; a position before the recording's start is replaced by
//! `index` itself (RETR's rule). The dataset readers and the stream both stack by it, so a
//! stream gives exactly what a file of the same frames stacked by the rule gives.

use std::collections::VecDeque;

use crate::error::{Error, Result};

/// The positions stacked into the sample of position `index`: the `t` positions ending at it,
/// each one before the start of the recording replaced by `index` itself (with `t = 4`,
/// position 1 stacks `[1, 1, 0, 1]`).
pub fn stacked_positions(index: usize, t: usize) -> Vec<usize> {
    (0..t)
        .map(|k| index.checked_sub(t - 1 - k).unwrap_or(index))
        .collect()
}

/// The last frames of a live recording, at most `t` of them, by increasing frame id; a gap in
/// the ids starts a new recording.
#[derive(Clone, Debug)]
pub struct Window<F> {
    t: usize,
    frames: VecDeque<(u64, F)>,
}

impl<F> Window<F> {
    /// An empty window of `t` frames (at least 1: a model stacks one frame or more).
    pub fn new(t: usize) -> Self {
        let t = t.max(1);
        Self {
            t,
            frames: VecDeque::with_capacity(t),
        }
    }

    /// Whether frame `id` may come next, and whether it starts a new recording (a gap after
    /// the last id); a repeated or older id is an error.
    pub fn starts_recording(&self, id: u64) -> Result<bool> {
        match self.last_id() {
            Some(last) if id <= last => Err(Error::Input(format!(
                "frame {id} comes after frame {last}: frame ids must increase"
            ))),
            Some(last) => Ok(id > last + 1),
            None => Ok(true),
        }
    }

    /// The id of the newest frame.
    pub fn last_id(&self) -> Option<u64> {
        self.frames.back().map(|(id, _)| *id)
    }

    /// The frames kept before a new frame that does (`new_recording`) or does not start a new
    /// recording: none, or the newest `t - 1`.
    fn kept(&self, new_recording: bool) -> usize {
        if new_recording {
            0
        } else {
            self.frames.len().min(self.t - 1)
        }
    }

    /// The `t` frames (with their ids) a sample ending at `next` would stack, `next` being
    /// the frame that follows this window (`new_recording` as [`Window::starts_recording`]
    /// said), without adding it.
    pub fn stack_with<'a>(&'a self, next: (u64, &'a F), new_recording: bool) -> Vec<(u64, &'a F)> {
        let kept = self.kept(new_recording);
        let earlier = self.frames.iter().skip(self.frames.len() - kept);
        let frames: Vec<(u64, &F)> = earlier.map(|(id, f)| (*id, f)).chain([next]).collect();
        stack(&frames, self.t)
    }

    /// The `t` frames (with their ids) the sample ending at the newest frame stacks; empty
    /// before any frame.
    pub fn stack(&self) -> Vec<(u64, &F)> {
        let frames: Vec<(u64, &F)> = self.frames.iter().map(|(id, f)| (*id, f)).collect();
        stack(&frames, self.t)
    }

    /// Adds frame `id` (checked by [`Window::starts_recording`]), dropping what falls out.
    pub fn push(&mut self, id: u64, frame: F, new_recording: bool) {
        let kept = self.kept(new_recording);
        self.frames.drain(..self.frames.len() - kept);
        self.frames.push_back((id, frame));
    }

    /// Forgets every frame: the next one starts a new recording.
    pub fn clear(&mut self) {
        self.frames.clear();
    }
}

/// The frames of a recording's last `frames.len() <= t` positions stacked by the rule.
fn stack<'a, F>(frames: &[(u64, &'a F)], t: usize) -> Vec<(u64, &'a F)> {
    match frames.len() {
        0 => Vec::new(),
        n => stacked_positions(n - 1, t)
            .into_iter()
            .map(|p| frames[p])
            .collect(),
    }
}
