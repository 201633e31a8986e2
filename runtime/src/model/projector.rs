//! The projector from fused patch features to LLM embeddings: linears with exact GELU between them
//! (`no-align+fused-gelu-mlp`: 3 linears; `gelu-mlp`: 2).

use crate::backend::{Activation, Backend, Layout};
use crate::checkpoint::Checkpoint;
use crate::config::ProjectorSpec;
use crate::error::Result;

pub struct Projector<B: Backend> {
    pub spec: ProjectorSpec,
    fcs: Vec<(B::Mat, B::Vector)>,
}

impl<B: Backend> Projector<B> {
    pub fn load(be: &B, ck: &Checkpoint, spec: &ProjectorSpec) -> Result<Self> {
        let fcs = (1..spec.dims.len())
            .map(|n| {
                Ok((
                    be.matrix(ck.get(&format!("projector.fc{n}.weight"))?)?,
                    be.vector(&ck.get(&format!("projector.fc{n}.bias"))?.to_f32_vec())?,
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
