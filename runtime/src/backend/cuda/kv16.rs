//! The LLaMA prefill's keys and values as bf16 ([`Switch::AttnKv16`]). The prefill attention
//! (`attn_tc*`) rounds its f32 key and value tiles to bf16 as it loads them, one tile after the
//! other. Here the RoPE launch after a prefill's q|k|v products (`rope_qk16`) also writes the
//! rotated keys and the values as bf16 rows, and the attention that follows on those caches
//! (`attn_tc16_d128`) copies them with cp.async, the next tile's during this one's MMAs. The values
//! are the same bf16 roundings, so the bits are the f32 kernel's.
//!
//! The rows live in one buffer of this backend, rewritten by each layer's RoPE. What they copy is
//! remembered until the next attention of more than one query row takes it: that attention uses
//! them only if its key and value caches are the very rows copied, and every other q|k|v write
//! (`rms_qkv_rope`) forgets them first.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use super::params::AttnParams;
use super::switches::Switch;
use super::{attn_tc_smem, check, err, ptr, Cuda, CudaBuf, CudaMat, CudaVector, GroupRope, Scratch};
use crate::backend::{rope_row0, AttentionShape, Backend, Layout, RopeSpec};
use crate::error::Result;

/// The bf16 kernel's head dim and shared memory (two key groups, two stages each).
const KV16_HEAD_DIM: usize = 128;
pub(crate) const KV16_SMEM: usize = 2 * 2 * attn_tc_smem(KV16_HEAD_DIM);

/// The f32 cache rows a `rope_qk16` launch copied (device addresses of row 0, row width, rows
/// from 0) and where their bf16 copies are.
#[derive(Debug, Clone, Copy)]
struct Copied {
    k: u64,
    v: u64,
    width: usize,
    rows: usize,
    k16: u64,
    v16: u64,
}

/// A backend's bf16 rows, what they copy, and the attentions that used them.
pub(super) struct Kv16 {
    buf: Mutex<Scratch<u16>>,
    copied: Mutex<Option<Copied>>,
    launches: AtomicUsize,
}

impl Kv16 {
    pub(super) fn new(live: cudarc::driver::CudaSlice<u16>) -> Kv16 {
        Kv16 {
            buf: Mutex::new(Scratch { live, retired: Vec::new() }),
            copied: Mutex::new(None),
            launches: AtomicUsize::new(0),
        }
    }

    fn set(&self, c: Option<Copied>) -> Result<()> {
        *self.copied.lock().map_err(|_| err("bf16 key/value lock poisoned"))? = c;
        Ok(())
    }
}

impl Cuda {
    /// Whether a prefill attention at head dim `hd` runs on bf16 keys and values on this card.
    fn kv16_applies(&self, hd: usize) -> bool {
        hd == KV16_HEAD_DIM
            && self.switch(Switch::AttnKv16)
            && self.switch(Switch::AttnTwoGroups)
            && self.info.smem_optin >= KV16_SMEM
    }

    /// How many prefill attentions have run on bf16 keys and values so far (eager launches and
    /// graph recordings count, replays do not).
    pub fn attn_kv16_launches(&self) -> usize {
        self.kv16.launches.load(Ordering::Relaxed)
    }

    /// [`Backend::rms_qkv_rope`] past the GEMV's rows: the three products, then `rope_qk16`, which
    /// also writes the bf16 rows. False, with nothing done, where those do not apply: another head
    /// dim or card, the switch off, or rows that do not start at position 0 with the values laid
    /// out as the keys.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn rms_qkv_rope16(
        &self,
        x: &CudaBuf,
        rows: usize,
        dim: usize,
        norm: (&CudaVector, f32),
        normed: &mut CudaBuf,
        ws: [&CudaMat; 3],
        outs: &mut [(&mut CudaBuf, Layout); 3],
        rope: RopeSpec,
    ) -> Result<bool> {
        let [(q, ql), (k, kl), (v, vl)] = outs;
        let (ql, kl, vl) = (*ql, *kl, *vl);
        let (hd, kvh) = (rope.head_dim, rope.kv_heads);
        let width = kvh * hd;
        if !self.kv16_applies(hd) || rope.pos0 != 0 || kl.offset != 0 || (vl.offset, vl.stride) != (0, width) {
            return Ok(false);
        }
        let q0 = rope_row0(ql, rope.heads, hd, "q")?;
        rope_row0(kl, kvh, hd, "k")?;
        check(v.len, rows * width, "rope_qk16 values")?;
        if rows * width == 0 {
            self.rms_linear3(x, rows, dim, norm, normed, ws, [(&mut **q, ql), (&mut **k, kl), (&mut **v, vl)])?;
            return Ok(true);
        }
        let base = self.grow(&self.kv16.buf, 2 * rows * width, "bf16 keys and values")?;
        let (k16, v16) = (base, base + 2 * (rows * width) as u64);
        let copied = Copied { k: ptr(&k.data, &self.stream), v: ptr(&v.data, &self.stream), width, rows, k16, v16 };
        // The rotation and the bf16 rows in the grouped launch's store, where its tile can.
        if self.switch(Switch::RopeInGemm) && ws.iter().all(|w| w.cols == dim) {
            let (a16, lda) = self.norm_to_a16(x, rows, dim, norm.0, None, norm.1)?;
            let cs = self.rope_table(rope.theta, hd, rows)?;
            let gr = GroupRope { hd, cs, k16, v16 };
            if self.gemm3_a16(a16, lda, rows, ws, [(&mut **q, ql), (&mut **k, kl), (&mut **v, vl)], Some(gr))? {
                self.rope_in_gemm.fetch_add(1, Ordering::Relaxed);
                self.kv16.set(Some(copied))?;
                return Ok(true);
            }
        } else {
            self.rms_linear3(x, rows, dim, norm, normed, ws, [(&mut **q, ql), (&mut **k, kl), (&mut **v, vl)])?;
        }
        let Some(mut p) =
            self.rope_params("rope_qk16", q, q0, rope.heads, Some((k, 0, kvh)), rows, hd, 0, rope.theta)?
        else {
            return Ok(true);
        };
        (p.v, p.y16, p.v16) = (copied.v, k16, v16);
        self.launch_rope("rope_qk16", p)?;
        self.kv16.set(Some(copied))?;
        Ok(true)
    }

    /// How many prefill q|k|v launches have rotated in their store ([`Switch::RopeInGemm`]; eager
    /// launches and graph recordings count, replays do not).
    pub fn rope_in_gemm_launches(&self) -> usize {
        self.rope_in_gemm.load(Ordering::Relaxed)
    }

    /// Forgets the bf16 rows: a layer's q|k|v is being rewritten.
    pub(super) fn kv16_forget(&self) -> Result<()> {
        self.kv16.set(None)
    }

    /// For a prefill attention (more than one query row): takes the bf16 rows and, where they
    /// copy exactly its key and value caches' visible rows, points `p` at them and returns the
    /// kernel and its shared memory.
    pub(super) fn kv16_attention(
        &self,
        p: &mut AttnParams,
        (kl, vl): (Layout, Layout),
        s: AttentionShape,
    ) -> Result<Option<(&'static str, usize)>> {
        let taken = self.kv16.copied.lock().map_err(|_| err("bf16 key/value lock poisoned"))?.take();
        let Some(c) = taken else { return Ok(None) };
        // The same rows from row 0 (p.k and p.v include the layouts' offsets), of the same width;
        // the kernel reads the keys below `visible` only.
        let same = (p.k, p.v) == (c.k, c.v) && (kl.stride, vl.stride) == (c.width, c.width);
        let visible = s.causal_offset.map_or(s.kv_rows, |o| (o + s.q_rows).min(s.kv_rows));
        if !(same && visible <= c.rows && s.q_rows > 1 && self.kv16_applies(s.head_dim)) {
            return Ok(None);
        }
        (p.k16, p.v16) = (c.k16, c.v16);
        self.kv16.launches.fetch_add(1, Ordering::Relaxed);
        Ok(Some(("attn_tc16_d128", KV16_SMEM)))
    }
}
