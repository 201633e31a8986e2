//! The operations of the decoder's backward pass (first-order Taylor importance for width pruning),
//! as a second trait so inference-only code never sees them. Every buffer is dense rows.
//!
//! Nothing here stores a whole model's gradient: [`Backward::weight_grad`] accumulates one matrix's
//! gradient over the calibration batch into a buffer the caller owns, and [`Backward::salience`]
//! reduces it, with the weights, to per-row and per-column sums that the group scores are made of.

use super::{AttentionShape, Backend};
use crate::error::Result;

/// Row and column reductions of the element saliences `s = W ⊙ G` of one `rows × cols` matrix.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Salience {
    /// Σ_c s_rc and Σ_c |s_rc| for each row r.
    pub row_sum: Vec<f64>,
    pub row_abs: Vec<f64>,
    /// Σ_r s_rc and Σ_r |s_rc| for each column c.
    pub col_sum: Vec<f64>,
    pub col_abs: Vec<f64>,
}

pub trait Backward: Backend {
    /// `out = dy·W` or, with `accumulate`, `out += dy·W`: the input gradient of `y = x·Wᵀ`
    /// (`dy`: `rows × W.rows`, `out`: `rows × W.cols`).
    fn linear_backward(
        &self,
        dy: &Self::Buf,
        rows: usize,
        w: &Self::Mat,
        accumulate: bool,
        out: &mut Self::Buf,
    ) -> Result<()>;

    /// `g += dyᵀ·x`, the weight gradient of `y = x·Wᵀ` summed over `rows` (`dy`: `rows × n`,
    /// `x`: `rows × k`, `g`: `n × k`).
    fn weight_grad(
        &self,
        dy: &Self::Buf,
        x: &Self::Buf,
        rows: usize,
        n: usize,
        k: usize,
        g: &mut Self::Buf,
    ) -> Result<()>;

    /// The reductions of `W ⊙ G` for a matrix and its gradient (`g`: `W.rows × W.cols`).
    fn salience(&self, w: &Self::Mat, g: &Self::Buf) -> Result<Salience>;

    /// `dx += ∂/∂x` of RMSNorm (`y = w ⊙ x / rms(x)`) for `rows` rows of `dim`, given `dy`.
    #[allow(clippy::too_many_arguments)]
    fn rms_norm_backward(
        &self,
        x: &Self::Buf,
        rows: usize,
        dim: usize,
        w: &Self::Vector,
        eps: f32,
        dy: &Self::Buf,
        dx: &mut Self::Buf,
    ) -> Result<()>;

    /// The transpose of [`Backend::rope`] (rotation by the negative angle), in place on `rows`
    /// dense rows from row 0, the first at position `pos0`.
    fn rope_backward(
        &self,
        x: &mut Self::Buf,
        rows: usize,
        heads: usize,
        head_dim: usize,
        pos0: usize,
        theta: f32,
    ) -> Result<()>;

    /// Gradients of [`Backend::attention`] on dense rows: given its inputs, its output `out` and
    /// the output gradient `dout`, writes `dq` (`q_rows × heads·hd`), `dk` and `dv`
    /// (`kv_rows × kv_heads·hd`; a KV head sums over the query heads that share it).
    #[allow(clippy::too_many_arguments)]
    fn attention_backward(
        &self,
        q: &Self::Buf,
        k: &Self::Buf,
        v: &Self::Buf,
        out: &Self::Buf,
        dout: &Self::Buf,
        shape: AttentionShape,
        dq: &mut Self::Buf,
        dk: &mut Self::Buf,
        dv: &mut Self::Buf,
    ) -> Result<()>;

    /// SwiGLU backward over `n` elements: with `h = SiLU(a) ⊙ b` and `dh`, writes `da` and `db`.
    fn swiglu_backward(
        &self,
        a: &Self::Buf,
        b: &Self::Buf,
        dh: &Self::Buf,
        n: usize,
        da: &mut Self::Buf,
        db: &mut Self::Buf,
    ) -> Result<()>;
}
