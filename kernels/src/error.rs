//! What a kernel says when its arguments do not fit together: the operation, what it expected
//! and what it got. The library turns it into a weight-file error when it comes from packing
//! weights at load, and into an input error when it comes from a forward pass.

use std::fmt;

/// Arguments of a kernel that do not fit together.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ShapeError {
    /// The operation (`conv`, `linear rows`, `layer norm`, `feed-forward`, `attention`, ...).
    pub op: &'static str,
    /// What the operation expected.
    pub expected: String,
    /// What it got.
    pub got: String,
}

impl ShapeError {
    /// `op` expected `expected` and got `got`.
    pub fn new(op: &'static str, expected: impl fmt::Display, got: impl fmt::Display) -> Self {
        Self {
            op,
            expected: expected.to_string(),
            got: got.to_string(),
        }
    }
}

impl fmt::Display for ShapeError {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        write!(
            f,
            "{}: expected {}, got {}",
            self.op, self.expected, self.got
        )
    }
}

impl std::error::Error for ShapeError {}
