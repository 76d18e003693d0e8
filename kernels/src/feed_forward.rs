//! A transformer layer's feed-forward block fused per chunk of tokens:
//! `norm_out(x + down(relu(up(x))))` with `x = norm_in(input)`.
//!
//! Run as separate products, the hidden activations (`ffn_dim` per token, 8x the model width)
//! go to memory and come back, and each step allocates its output. Here one task takes a chunk
//! of tokens through both norms and both products with its hidden activations in a scratch
//! buffer of its thread that stays in cache, writing only the block's result.

use std::cell::RefCell;

use rayon::prelude::*;

use crate::conv::PackedConv;
use crate::error::ShapeError;
use crate::norm::LayerNorm;

/// Tiles of the kernel's widest tile in a chunk of tokens: 60 tokens on AVX-512 (12-pixel
/// tiles), whose hidden activations (60 x 1024 floats, 240 KiB) and the two weight matrices
/// of the hiber preset (1 MiB) stay in a core's L2.
const TILES_PER_CHUNK: usize = 5;

thread_local! {
    /// Each thread's scratch: a chunk's hidden activations and its block output.
    static SCRATCH: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// The fused feed-forward block of a layer whose tokens are `d` wide.
#[derive(Clone, Debug)]
pub struct FeedForward {
    norm_in: LayerNorm,
    up: PackedConv,
    down: PackedConv,
    norm_out: LayerNorm,
}

impl FeedForward {
    /// The block of `norm_in`, `up` (`d -> hidden`, 1x1), `down` (`hidden -> d`, 1x1) and
    /// `norm_out`; an error when their widths do not chain or a product is not 1x1.
    pub fn new(
        norm_in: LayerNorm,
        up: PackedConv,
        down: PackedConv,
        norm_out: LayerNorm,
    ) -> Result<Self, ShapeError> {
        let d = norm_in.dim();
        let (u, w) = (up.geometry(), down.geometry());
        let linear =
            |g: crate::conv::ConvGeometry| g.kernel == 1 && g.stride == 1 && g.padding == 0;
        let chains = u.cin == d && w.cin == u.cout && w.cout == d && norm_out.dim() == d;
        if !(chains && linear(u) && linear(w)) {
            return Err(ShapeError::new(
                "feed-forward",
                format!("1x1 products chaining {d} -> hidden -> {d} between norms of {d}"),
                format!(
                    "norms of {} and {}, products {u:?} and {w:?}",
                    norm_in.dim(),
                    norm_out.dim()
                ),
            ));
        }
        Ok(Self {
            norm_in,
            up,
            down,
            norm_out,
        })
    }

    /// Token width.
    pub fn dim(&self) -> usize {
        self.norm_in.dim()
    }

    /// The block on every token of `input` `[tokens, d]` (row-major); an error when the
    /// length is not a multiple of `d`.
    pub fn forward(&self, input: &[f32]) -> Result<Vec<f32>, ShapeError> {
        let mut out = input.to_vec();
        self.apply(&mut out)?;
        Ok(out)
    }

    /// [`FeedForward::forward`] in place on `tokens` `[tokens, d]`.
    pub fn apply(&self, tokens: &mut [f32]) -> Result<(), ShapeError> {
        let d = self.dim();
        if !tokens.len().is_multiple_of(d) {
            return Err(ShapeError::new(
                "feed-forward",
                format!("tokens of {d} values"),
                format!("{} values", tokens.len()),
            ));
        }
        // Whole tiles, at most TILES_PER_CHUNK of them, in a number of chunks that the threads
        // share evenly when the tokens are few (a decoder's 140 queries: four chunks of 36 on
        // two threads, not three of 60).
        let (tile, count, threads) = (
            self.up.kernel().max_pixels,
            tokens.len() / d,
            rayon::current_num_threads(),
        );
        let chunks = count.div_ceil(TILES_PER_CHUNK * tile).max(1);
        let chunks = if chunks < 4 * threads {
            chunks.next_multiple_of(threads)
        } else {
            chunks
        };
        let chunk = count.div_ceil(chunks).div_ceil(tile).max(1) * tile;
        tokens
            .par_chunks_mut(chunk * d)
            .try_for_each(|tokens| SCRATCH.with_borrow_mut(|scratch| self.chunk(tokens, scratch)))
    }

    /// The block on `tokens` in place, with `scratch` for the hidden activations.
    fn chunk(&self, tokens: &mut [f32], scratch: &mut Vec<f32>) -> Result<(), ShapeError> {
        let n = tokens.len() / self.dim();
        let hidden_len = n * self.up.geometry().cout;
        scratch.resize(hidden_len + tokens.len(), 0.0);
        let (hidden, sum) = scratch.split_at_mut(hidden_len);
        self.norm_in.apply(tokens)?;
        self.up.dense_rows(tokens, hidden, None, true)?;
        self.down.dense_rows(hidden, sum, Some(tokens), false)?;
        self.norm_out.apply(sum)?;
        tokens.copy_from_slice(sum);
        Ok(())
    }
}
