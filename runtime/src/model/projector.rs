//! The projector from fused patch features to LLM embeddings: linears with exact GELU between them
//! (`no-align+fused-gelu-mlp`: 3 linears; `gelu-mlp`: 2).

use crate::backend::{Activation, Backend, Layout};
use crate::config::ProjectorSpec;
use crate::error::Result;
use crate::model::weights::Weights;

pub struct Projector<B: Backend> {
    pub spec: ProjectorSpec,
    fcs: Vec<(B::Mat, B::Vector)>,
}

impl<B: Backend> Projector<B> {
    pub fn load<W: Weights + ?Sized>(be: &B, w: &W, spec: &ProjectorSpec) -> Result<Self> {
        let fcs = (1..spec.dims.len())
            .map(|n| {
                let (out, inp) = (spec.dims[n], spec.dims[n - 1]);
                Ok((
                    w.matrix(be, &format!("projector.fc{n}.weight"), &[out, inp])?,
                    be.vector(&w.values(&format!("projector.fc{n}.bias"), &[out])?)?,
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Projector { spec: spec.clone(), fcs })
    }

    /// Runs the projector on `rows` dense rows of `x`, ping-ponging between `a` and `b`. Returns true
    /// when the result is in `a`.
    pub fn forward(&self, be: &B, x: &B::Buf, rows: usize, a: &mut B::Buf, b: &mut B::Buf) -> Result<bool> {
        let dims = &self.spec.dims;
        let last = self.fcs.len() - 1;
        let mut in_a = false;
        for (i, (w, bias)) in self.fcs.iter().enumerate() {
            let act = if i < last { Activation::Gelu } else { Activation::None };
            let (il, ol) = (Layout::rows(dims[i], 0), Layout::rows(dims[i + 1], 0));
            match (i, in_a) {
                (0, _) => be.linear(x, il, rows, w, Some(bias), act, None, false, a, ol)?,
                (_, true) => be.linear(a, il, rows, w, Some(bias), act, None, false, b, ol)?,
                (_, false) => be.linear(b, il, rows, w, Some(bias), act, None, false, a, ol)?,
            }
            in_a = i == 0 || !in_a;
        }
        Ok(in_a)
    }
}
