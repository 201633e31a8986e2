//! A timm VisionTransformer tower, run up to its `feature_block` (timm `get_intermediate_layers`):
//! patch embedding, position embedding on the patches only, class and register tokens in front,
//! pre-norm blocks with optional LayerScale, no final norm, prefix tokens dropped.

use crate::backend::{Activation, AttentionShape, Backend, Layout};
use crate::config::TowerConfig;
use crate::error::Result;
use crate::model::weights::Weights;

pub struct Block<B: Backend> {
    norm1: (B::Vector, B::Vector),
    qkv: (B::Mat, B::Vector),
    proj: (B::Mat, B::Vector),
    ls1: Option<B::Vector>,
    norm2: (B::Vector, B::Vector),
    fc1: (B::Mat, B::Vector),
    fc2: (B::Mat, B::Vector),
    ls2: Option<B::Vector>,
}

pub struct Tower<B: Backend> {
    pub cfg: TowerConfig,
    patch_w: B::Mat,
    patch_b: B::Vector,
    pos: B::Vector,
    prefix: Option<B::Vector>,
    blocks: Vec<Block<B>>,
}

/// Scratch buffers of one tower forward pass.
pub struct TowerScratch<B: Backend> {
    patches: B::Buf,
    h: B::Buf,
    a: B::Buf,
    qkv: B::Buf,
    o: B::Buf,
    mlp: B::Buf,
}

impl<B: Backend> Tower<B> {
    pub fn load<W: Weights + ?Sized>(be: &B, w: &W, cfg: &TowerConfig, prefix: &str) -> Result<Self> {
        let d = cfg.embed_dim;
        let vec =
            |n: &str, shape: &[usize]| -> Result<B::Vector> { be.vector(&w.values(&format!("{prefix}.{n}"), shape)?) };
        let mat = |n: &str, shape: &[usize]| -> Result<B::Mat> { w.matrix(be, &format!("{prefix}.{n}"), shape) };
        let lin = |n: &str, out: usize, inp: usize| -> Result<(B::Mat, B::Vector)> {
            Ok((mat(&format!("{n}.weight"), &[out, inp])?, vec(&format!("{n}.bias"), &[out])?))
        };
        let mut prefix_tokens = Vec::new();
        if cfg.class_token {
            prefix_tokens.extend(w.values(&format!("{prefix}.cls_token"), &[1, 1, d])?);
        }
        if cfg.num_registers > 0 {
            prefix_tokens.extend(w.values(&format!("{prefix}.reg_token"), &[1, cfg.num_registers, d])?);
        }
        let blocks = (0..=cfg.feature_block)
            .map(|i| {
                let b = format!("blocks.{i}");
                let m = cfg.mlp_hidden_dim;
                Ok(Block {
                    norm1: (vec(&format!("{b}.norm1.weight"), &[d])?, vec(&format!("{b}.norm1.bias"), &[d])?),
                    qkv: lin(&format!("{b}.attn.qkv"), 3 * d, d)?,
                    proj: lin(&format!("{b}.attn.proj"), d, d)?,
                    ls1: if cfg.layerscale { Some(vec(&format!("{b}.ls1.scale_factor"), &[d])?) } else { None },
                    norm2: (vec(&format!("{b}.norm2.weight"), &[d])?, vec(&format!("{b}.norm2.bias"), &[d])?),
                    fc1: lin(&format!("{b}.mlp.fc1"), m, d)?,
                    fc2: lin(&format!("{b}.mlp.fc2"), d, m)?,
                    ls2: if cfg.layerscale { Some(vec(&format!("{b}.ls2.scale_factor"), &[d])?) } else { None },
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Tower {
            cfg: cfg.clone(),
            patch_w: mat("patch_embed.proj.weight", &[d, 3, cfg.patch_size, cfg.patch_size])?,
            patch_b: vec("patch_embed.proj.bias", &[d])?,
            pos: vec("pos_embed", &[1, cfg.num_patches(), d])?,
            prefix: if prefix_tokens.is_empty() { None } else { Some(be.vector(&prefix_tokens)?) },
            blocks,
        })
    }

    pub fn scratch(&self, be: &B) -> Result<TowerScratch<B>> {
        let c = &self.cfg;
        let n = c.num_patches() + c.num_prefix_tokens();
        let d = c.embed_dim;
        Ok(TowerScratch {
            patches: be.alloc(c.num_patches() * 3 * c.patch_size * c.patch_size)?,
            h: be.alloc(n * d)?,
            a: be.alloc(n * d)?,
            qkv: be.alloc(n * 3 * d)?,
            o: be.alloc(n * d)?,
            mlp: be.alloc(n * c.mlp_hidden_dim)?,
        })
    }

    /// The patch features of the last [`Tower::forward_hidden`] into columns `col0..col0+embed_dim`
    /// of `out` (rows of `out_stride`).
    pub fn write_features(
        &self,
        be: &B,
        s: &TowerScratch<B>,
        out: &mut B::Buf,
        col0: usize,
        out_stride: usize,
    ) -> Result<()> {
        let c = &self.cfg;
        let d = c.embed_dim;
        be.copy(&s.h, Layout::rows(d, c.num_prefix_tokens()), c.num_patches(), d, out, Layout::cols(col0, out_stride))
    }

    /// The tower on channels `c0..c0+3` of `pixels`, its output rows left in the scratch.
    pub fn forward_hidden(&self, be: &B, pixels: &B::Buf, c0: usize, s: &mut TowerScratch<B>) -> Result<()> {
        let c = &self.cfg;
        let (d, np, pre) = (c.embed_dim, c.num_patches(), c.num_prefix_tokens());
        let n = np + pre;
        let eps = c.layer_norm_eps as f32;
        let pl = 3 * c.patch_size * c.patch_size;
        be.patchify(pixels, c0, 3, c.image_size, c.patch_size, &mut s.patches)?;
        let hl = Layout::rows(d, pre);
        be.linear(
            &s.patches,
            Layout::rows(pl, 0),
            np,
            &self.patch_w,
            Some(&self.patch_b),
            Activation::None,
            None,
            false,
            &mut s.h,
            hl,
        )?;
        be.add_block(&mut s.h, hl, np, d, &self.pos)?;
        if let Some(p) = &self.prefix {
            be.set_rows(&mut s.h, Layout::rows(d, 0), pre, d, p)?;
        }
        let dense = Layout::rows(d, 0);
        let hd = c.head_dim();
        let shape = AttentionShape {
            q_rows: n,
            kv_rows: n,
            num_heads: c.num_heads,
            num_kv_heads: c.num_heads,
            head_dim: hd,
            causal_offset: None,
            scale: 1.0 / (hd as f32).sqrt(),
            kv_ready: 0,
        };
        for b in &self.blocks {
            let norm1 = (&b.norm1.0, &b.norm1.1, eps);
            be.layer_norm_linear(
                &s.h,
                n,
                d,
                norm1,
                &mut s.a,
                &b.qkv.0,
                Some(&b.qkv.1),
                Activation::None,
                &mut s.qkv,
                Layout::rows(3 * d, 0),
            )?;
            be.attention(
                &s.qkv,
                Layout::cols(0, 3 * d),
                &s.qkv,
                Layout::cols(d, 3 * d),
                &s.qkv,
                Layout::cols(2 * d, 3 * d),
                shape,
                &mut s.o,
            )?;
            be.linear(
                &s.o,
                dense,
                n,
                &b.proj.0,
                Some(&b.proj.1),
                Activation::None,
                b.ls1.as_ref(),
                true,
                &mut s.h,
                dense,
            )?;
            be.layer_norm_mlp(
                &mut s.h,
                (n, d, c.mlp_hidden_dim),
                (&b.norm2.0, &b.norm2.1, eps),
                &mut s.a,
                (&b.fc1.0, Some(&b.fc1.1)),
                Activation::Gelu,
                (&b.fc2.0, Some(&b.fc2.1)),
                b.ls2.as_ref(),
                &mut s.mlp,
            )?;
        }
        Ok(())
    }
}
