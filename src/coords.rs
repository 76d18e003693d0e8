//! coords
