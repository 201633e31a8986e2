//! CUDA C++ kernel sources, one op family per file, embedded in the crate and compiled at run time
//! with NVRTC (feature `cuda`) for the GPU's own architecture, with the CUBINs cached on disk.
//!
//! The sources use no CUDA headers (bf16 is an `unsigned short` handled with bit operations, tensor
//! cores and asynchronous copies are inline PTX), so NVRTC needs no include path. Every source is
//! compiled with the shared prelude [`COMMON`] in front of it. This crate knows CUDA and shapes,
//! nothing about models: the CUDA backend of `vla-runtime` launches the kernels.

#[cfg(feature = "cuda")]
pub mod nvrtc;

/// The prelude prepended to every source: bf16 helpers, warp/block reductions, the fused linear
/// epilogue, and the PTX wrappers (programmatic launch, cp.async, ldmatrix, mma.sync).
pub const COMMON: &str = include_str!("../cu/common.cuh");

/// One kernel source file.
#[derive(Debug, Clone, Copy)]
pub struct Source {
    /// Module name (the file name without `.cu`).
    pub name: &'static str,
    /// The CUDA C++ text of the file (without the prelude).
    pub code: &'static str,
    /// The `extern "C"` kernels it defines.
    pub kernels: &'static [&'static str],
}

impl Source {
    /// The full text NVRTC compiles: the prelude, then the file.
    pub fn full_text(&self) -> String {
        let mut s = String::with_capacity(COMMON.len() + self.code.len() + 64);
        s.push_str(COMMON);
        s.push_str("\n#line 1 \"");
        s.push_str(self.name);
        s.push_str(".cu\"\n");
        s.push_str(self.code);
        s
    }
}

pub const GEMM: Source = Source {
    name: "gemm",
    code: include_str!("../cu/gemm.cu"),
    kernels: &[
        "gemm_128x128",
        "gemm_96x128",
        "gemm_64x128",
        "gemm_64x64",
        "gemm_dual_128x128",
        "gemm_dual_96x128",
        "gemm_dual_64x128",
        "gemm_dual_64x64",
        "gemm_w8_128x128",
        "gemm_w8_128x256",
        "gemm_dual_w8_128x128",
        "gemm_dual_w8_128x256",
        "splitk_reduce",
        "to_bf16",
    ],
};
pub const GEMV: Source = Source {
    name: "gemv",
    // The decode attention's shared part first: the decode chain can run it as its first phase.
    code: concat!(
        "#line 1 \"attention_decode.cuh\"\n",
        include_str!("../cu/attention_decode.cuh"),
        "\n#line 1 \"gemv.cu\"\n",
        include_str!("../cu/gemv.cu")
    ),
    kernels: &[
        "gemv_r1",
        "gemv_r1_u8",
        "gemv_r8",
        "gemv_r1_xs",
        "gemv_r8_xs",
        "gemv_dual_r1",
        "gemv_dual_r8",
        "gemv_dual_r8_xs",
        "gemv_dual_r1_rn",
        "gemv_dual_r8_rn",
        "gemv3_r1",
        "gemv3_r1_u8",
        "gemv3_r8",
        "gemv3_r1_rn",
        "gemv3_r1_rn_u8",
        "gemv3_r8_rn",
        "gemv_chain_r1",
        "gemv_chain_qkv_r1",
        "gemv_chain_r1_w",
        "gemv_chain_qkv_r1_w",
        "gemv_chain_attn_r1",
        "gemv_chain_qkv_attn_r1",
        "gemv_chain_attn_r1_w",
        "gemv_chain_qkv_attn_r1_w",
        "gemv_ring_r1_d4",
        "gemv_ring_qkv_r1_d4",
        "gemv_ring_r1_d8",
        "gemv_ring_qkv_r1_d8",
        "gemv_mma_r1_d4",
        "gemv_mma_qkv_r1_d4",
        "gemv_mma_r1_d8",
        "gemv_mma_qkv_r1_d8",
        "gemv_mma_r1_d16",
        "gemv_mma_qkv_r1_d16",
    ],
};
pub const ATTENTION: Source = Source {
    name: "attention",
    code: concat!(
        "#line 1 \"attention_decode.cuh\"\n",
        include_str!("../cu/attention_decode.cuh"),
        "\n#line 1 \"attention.cu\"\n",
        include_str!("../cu/attention.cu")
    ),
    kernels: &[
        "attn_prefill_d256",
        "attn_tc_d32",
        "attn_tc_d64",
        "attn_tc_d80",
        "attn_tc_d96",
        "attn_tc_d128",
        "attn_tc2_d32",
        "attn_tc2_d64",
        "attn_tc2_d80",
        "attn_tc2_d96",
        "attn_tc2_d128",
        "attn_tc16_d128",
        "attn_decode",
        "attn_decode_w32",
        "attn_decode_w64",
        "attn_decode_w128",
        "attn_decode_cl32",
        "attn_decode_cl64",
        "attn_decode_cl128",
        "attn_combine",
        "attn_tc_merge",
    ],
};
pub const ATTENTION_BACKWARD: Source = Source {
    name: "attention_backward",
    code: include_str!("../cu/attention_backward.cu"),
    kernels: &["attn_bwd_dq", "attn_bwd_dkv"],
};
pub const LINEAR_BACKWARD: Source = Source {
    name: "linear_backward",
    code: include_str!("../cu/linear_backward.cu"),
    kernels: &["mm_grad_input", "mm_grad_weight", "salience_rows", "salience_cols"],
};
pub const NORM: Source = Source {
    name: "norm",
    code: include_str!("../cu/norm.cu"),
    kernels: &["rms_norm", "rms_norm_bf16", "layer_norm", "layer_norm_bf16", "rms_norm_backward"],
};
pub const ROPE: Source = Source {
    name: "rope",
    code: include_str!("../cu/rope.cu"),
    kernels: &["rope", "rope_qk", "rope_qk16", "rope_inverse"],
};
pub const ELEMENTWISE: Source = Source {
    name: "elementwise",
    code: include_str!("../cu/elementwise.cu"),
    kernels: &["add_block", "set_rows", "swiglu_backward"],
};
pub const COPY: Source = Source {
    name: "copy",
    code: include_str!("../cu/copy.cu"),
    kernels: &["copy2d", "fill_u32", "fill_random_bf16", "stamp_clock"],
};
pub const EMBEDDING: Source =
    Source { name: "embedding", code: include_str!("../cu/embedding.cu"), kernels: &["embed"] };
pub const PATCHIFY: Source =
    Source { name: "patchify", code: include_str!("../cu/patchify.cu"), kernels: &["patchify", "normalize_rgb8"] };
pub const ARGMAX: Source = Source { name: "argmax", code: include_str!("../cu/argmax.cu"), kernels: &["argmax"] };

/// The Hopper GEMM (TMA + `wgmma`) and the TMA-fed decode GEMV, compiled for `sm_90a` only (the
/// architecture-specific target their instructions need) and loaded on sm_90 devices next to
/// [`SOURCES`]. Its text is `gemm.cu`, then `gemm_sm90.cu`, which reuses the parameter block and the
/// epilogue, then the decode attention's shared part (`attention_decode.cuh`) and `gemv_sm90.cu`,
/// which reuses the tensor maps and the mbarrier ring, and whose TMA decode chain can run the
/// attention as its first phase.
pub const GEMM_SM90: Source = Source {
    name: "gemm_sm90",
    code: concat!(
        include_str!("../cu/gemm.cu"),
        "\n",
        include_str!("../cu/gemm_sm90.cu"),
        "\n",
        include_str!("../cu/attention_decode.cuh"),
        "\n",
        include_str!("../cu/gemv_sm90.cu")
    ),
    kernels: &[
        "gemm_tma_128x256",
        "gemm_tma_128x128",
        "gemm_tma_128x192",
        "gemm_tma_128x96",
        "gemm_tma_64x256",
        "gemm_tma_64x192",
        "gemm_dual_tma_128x256",
        "gemm_dual_tma_128x128",
        "gemm_dual_tma_128x192",
        "gemm_dual_tma_128x96",
        "gemm_dual_tma_64x256",
        "gemm_dual_tma_64x192",
        "gemm_tma_128x192_c2",
        "gemm_tma_128x192_c3",
        "gemm_tma_128x96_c3",
        "gemm_dual_tma_128x192_c2",
        "gemm_dual_tma_128x192_c3",
        "gemm_dual_tma_128x96_c3",
        "gemm_tma_64x192_c5",
        "gemm_dual_tma_64x192_c5",
        "gemm_tmat_64",
        "gemm_tmat_72",
        "gemm_tmat_96",
        "gemm_tmat_128",
        "gemm_tmat_144",
        "gemm_dual_tmat_64",
        "gemm_dual_tmat_72",
        "gemm_dual_tmat_96",
        "gemm_dual_tmat_128",
        "gemm_dual_tmat_144",
        "gemm_tmatw_96",
        "gemm_dual_tmatw_96",
        "gemm_tmat_72_c2",
        "gemm_tmat_72_c4",
        "gemm_tmat_144_c2",
        "gemm_dual_tmat_72_c2",
        "gemm_dual_tmat_72_c4",
        "gemm_dual_tmat_144_c2",
        "gemv_tma_r1_k32",
        "gemv_tma_r1_k64",
        "gemv_dual_tma_r1_k32",
        "gemv_dual_tma_r1_k64",
        "gemv_dual_tma_r1_rn_k32",
        "gemv_dual_tma_r1_rn_k64",
        "gemv_tma_chain_k32",
        "gemv_tma_chain_k64",
        "gemv_tma_chain_attn_k32",
        "gemv_tma_chain_attn_k64",
    ],
};

/// Sources for `sm_90a` (compiled and loaded only on a device of compute capability 9.0).
pub const SM90A_SOURCES: &[Source] = &[GEMM_SM90];

/// Every source, in a fixed order.
pub const SOURCES: &[Source] = &[
    GEMM,
    GEMV,
    ATTENTION,
    ATTENTION_BACKWARD,
    LINEAR_BACKWARD,
    NORM,
    ROPE,
    ELEMENTWISE,
    COPY,
    EMBEDDING,
    PATCHIFY,
    ARGMAX,
];

/// The architectures the project targets (Ampere A100/A10, Jetson Orin, Ada RTX 4090, Hopper).
pub const TARGET_ARCHS: &[&str] = &["sm_80", "sm_86", "sm_87", "sm_89", "sm_90"];

/// 64-bit FNV-1a, stable across Rust versions (the disk cache key).
pub fn fnv1a64(parts: &[&[u8]]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for p in parts {
        for &b in *p {
            h ^= b as u64;
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
        // Separator so ("ab", "c") and ("a", "bc") differ.
        h ^= 0xff;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_source_names_its_kernels() {
        for s in SOURCES {
            assert!(!s.kernels.is_empty());
            for k in s.kernels {
                let needle1 = format!(" {k}(");
                let needle2 = format!("({k}, ");
                assert!(
                    s.code.contains(&needle1) || s.code.contains(&needle2),
                    "{}.cu does not define kernel {k}",
                    s.name
                );
            }
        }
    }

    #[test]
    fn cache_key_is_stable() {
        assert_eq!(fnv1a64(&[b"a"]), fnv1a64(&[b"a"]));
        assert_ne!(fnv1a64(&[b"ab", b"c"]), fnv1a64(&[b"a", b"bc"]));
    }
}
