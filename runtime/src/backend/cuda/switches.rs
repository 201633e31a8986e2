//! The CUDA backend's on/off switches. Each names a path that has an alternative: kept to time
//! the two against each other on the device, and as an off-switch should a path misbehave on a
//! card. A backend reads them from the environment when it opens; [`super::Cuda::set_switch`]
//! changes one afterwards (tests and timings), and the second stream's backend copies them.

use std::sync::atomic::{AtomicBool, Ordering};

/// One switch; its environment variable and default in [`Switch::knob`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Switch {
    /// Decode products and attention launched programmatically on Hopper (`VLA_PDL=0`: plainly).
    /// Run 10 (H100): graph decode step 5.34 ms against 5.44 ms plain.
    Pdl,
    /// The Hopper GEMM tiles (`gemm_tma_*`, not the cluster ones) launched programmatically too,
    /// so that each one's launch and stage setup overlap the kernel before (`VLA_PDL_GEMM=1`;
    /// `Pdl` off turns both off). Off: run 13 (H100, two machines) timed the 7B prefill graph at
    /// 12.98–13.03 ms with it against 12.43–12.44 ms without, a width-50 % prefill layer at
    /// 252.6–255.1 µs against 234.9–235.2 µs. Since the session of 2026-12-25 13:44 UTC such a
    /// launch also issues its first stages' weights before the wait (`TmaGemmParams::early_w`),
    /// which no GPU has timed yet.
    PdlGemm,
    /// One-row products on the GEMV variant with 8 chunks in flight per lane instead of 4
    /// (`VLA_GEMV_U8=1`): slower in run 10 (H100, 5.46 ms per graph decode step against 5.34 ms),
    /// and with the decode chain no faster on any `vla-bench table3` row (H200, 2026-12-21).
    GemvU8,
    /// The cluster GEMM tiles (`tiles::GemmTile::cluster`) join the measured choice
    /// (`VLA_GEMM_CLUSTER=1`); forcing one works regardless. Run 10 (H100): 7–33 % of cuBLAS at
    /// the 7B shapes; run 14, with CTA-scope barriers, 27–67 % (the swapped ones 34–58 % at q/k/v/o), still
    /// below the best unclustered tile at nearly every prefill shape, and table3 within 1 %.
    GemmCluster,
    /// Prefill and tower attention split over the keys when its (query tile, head) blocks are too
    /// few to fill the GPU, then merged (`VLA_ATTN_SPLIT=1`). Run 10 (H100): slower (prefill
    /// 42.1 µs per layer against 28.0 µs, DINOv2 24.0 against 17.8 µs).
    AttnSplit,
    /// The tensor-core attention with two key groups of 4 warps per block (`attn_tc2_*`, each
    /// group every other key tile, merged at the end), which halves the chain of key tiles a block
    /// walks; `VLA_ATTN_GROUPS=1` takes the one-group kernel.
    AttnTwoGroups,
    /// A one-row layer's o, RMSNorm + gate|up and down in one launch, `gemv_chain_r1`
    /// (`VLA_DECODE_CHAIN=0`: three launches).
    DecodeChain,
    /// The decode chain's fourth phase: the next layer's RMSNorm + q|k|v + RoPE
    /// (`Backend::attn_out_mlp_qkv`, `gemv_chain_qkv_r1`; `VLA_CHAIN_QKV=0`: its own launch).
    /// Run 12 (H100) found it slower at width 50 % and 70 % in 8-warp blocks; on since run 25
    /// (H100), where in the wide chain with the release/acquire barrier it took a width-70 % layer
    /// 60.6 → 59.8 µs, the 7B step 4.99 → 4.97 ms, table3's width 70 % 21.56 → 21.27 ms.
    ChainQkv,
    /// Decode q and k stored rotated by their GEMV (`VLA_ROPE_IN_GEMV=0`: a separate `rope_qk`).
    RopeInGemv,
    /// The balanced task order of the decode chain's phases and of the q|k|v GEMV (`gemv_task0`
    /// in `gemv.cu`: every block the same number of rows to within one, and the q|k|v grid a
    /// whole number of blocks per multiprocessor), with `VLA_GEMV_BALANCE=1`. Off: run 13 (H100)
    /// timed it faster on a width-50 % decode layer (87.7 µs against 91.0 µs) but slower on the 7B
    /// step (5.127 ms against 5.115 ms) and on a width-70 % layer (65.0 µs against 63.7 µs).
    GemvBalance,
    /// The decode chain alone in the balanced task order (`VLA_CHAIN_BALANCE=1`; the q|k|v GEMV
    /// keeps its own), to tell the two apart in a timing. Off.
    ChainBalance,
    /// The q|k|v GEMV alone in the balanced task order (`VLA_QKV_BALANCE=0`: consecutive; the
    /// chain keeps its own). On since run 21 (H200): its q|k|v phase 16.3 → 15.4 µs at width 50 %,
    /// 13.6 → 13.0 µs at 70 %, and every table3 row 0.1–0.2 ms faster, while the chain in that
    /// order (`VLA_GEMV_BALANCE=1`, both) lost at width 70 %.
    QkvBalance,
    /// The decode chain in the balanced order only where its widest phase takes more than one
    /// round of its warps and at most two (`VLA_CHAIN_BALANCE_ROUNDS=0`: never): run 20 (H100)
    /// timed the balanced order faster on a width-50 % layer (gate|up: 1.3 rounds) and slower on
    /// width 70 % (under one) and the 7B (2.6). On since run 21 (H200): a width-50 % layer 70.7
    /// against 75.0 µs, the width-70 % layer and the 7B step unchanged.
    ChainBalanceRounds,
    /// The warp decode attention loads the key/value rows the caller marks ready
    /// (`AttentionShape::kv_ready`) before it waits on the kernel before (`VLA_ATTN_EARLY_KV=0`:
    /// after). Safe because every decode step starts with a plain launch (the embedding), which
    /// waits until all work before it has finished.
    AttnEarlyKv,
    /// An MLP's first product writes its activations as the second's bf16 operand: the prefill's
    /// gate|up for down (`Cuda::mlp_rows`), the towers' fc1 for fc2 (`layer_norm_mlp`);
    /// `VLA_MLP_HANDOFF=0`: in f32 into the caller's buffer, then a conversion pass.
    MlpHandoff,
    /// A prefill's (or any more-than-GEMV-rows) three products of one operand, q, k and v, as one
    /// grouped launch of a Hopper TMA tile whose column tiles cover the three weights in turn, when
    /// the tuning pass times it faster than three launches on the streams (`VLA_GEMM_GROUPED=0`:
    /// always three launches). A width-70 % layer's three products are 35 blocks each at 280 rows.
    GemmGrouped,
    /// The decode chain on tensor cores (`gemv_mma_*`, `VLA_CHAIN_MMA=1`): its ring of weights
    /// (at `VLA_CHAIN_RING`'s depth, 8 for 0) feeds `mma.sync`, with x rounded to bf16 as the
    /// prefill's products round it, so its bits are not the one-row chain's.
    ChainMma,
    /// One-row products outside the decode chain (o, gate|up, down and the lm_head with
    /// `VLA_DECODE_CHAIN=0`, the stand-alone GEMV timings) on the TMA GEMV of `gemv_sm90.cu`
    /// (`VLA_GEMV_TMA=1`, Hopper): the weights streamed by the copy engine into a shared-memory
    /// ring before the programmatic wait, summed on tensor cores with x rounded to bf16.
    GemvTma,
    /// The decode chain (o, RMSNorm + gate|up, down in one persistent launch) on the TMA GEMV
    /// (`gemv_tma_chain_*`, `VLA_CHAIN_TMA=1`, Hopper): each warp's weight stages run on across
    /// the grid barriers, and its first ones go out while the attention before still runs. x is
    /// rounded to bf16 (the TMA GEMV's bits); the ring and blocks per multiprocessor are
    /// `VLA_GEMV_TMA_RING` and `VLA_GEMV_TMA_BLOCKS`. Off: run 19 (H100) found it correct but
    /// slower than the one-row FMA chain (a width-70 % layer's o + MLP 47.8 µs against 41.4).
    ChainTma,
    /// The TMA decode chain runs the layer's decode attention too, as a first phase in the same
    /// launch (head dim 128; [`Switch::ChainTma`] on as well): one launch fewer a layer, and the
    /// output projection's first weights land during the attention. Off: correct on an H100
    /// (run 19), and 5–6 µs a layer slower than the default chain after its own attention (run 20).
    ChainTmaAttn,
    /// The one-row decode chain (`gemv_chain_attn_r1`) runs the layer's decode attention as its
    /// first phase (head dim 128; the chain's plain form, not its ring or tensor-core one): one
    /// launch fewer a layer. Its attention sums in another order than the stand-alone kernel's
    /// (8 warps of 4 keys a round, for the chain's 64 registers), so its bits differ. With
    /// [`Switch::ChainQkv`] too, the next layer's q|k|v is that launch's last phase
    /// (`gemv_chain_qkv_attn_r1`): a whole layer a launch. Off: correct on an H100 (run 20), but
    /// no faster: a width-70 % layer 63.9 µs (63.3 with the q|k|v phase) against the default's
    /// 62.7, the 7B step 5.125 ms (5.072) against 5.084.
    ChainAttn,
    /// The decode attention with a head's splits as one thread-block cluster, merged through
    /// distributed shared memory (`attn_decode_cl*`, Hopper, up to 1024 keys); `VLA_ATTN_CLUSTER=0`:
    /// the ticket kernels (`attn_decode_w*`), whose last split merges through L2. On since run 21
    /// (H100): the attention alone 6.0 against 6.9 µs at width 50 %, 5.1 against 6.8 at 70 %, and
    /// every table3 row 0.1–0.8 % faster.
    AttnCluster,
    /// A product in a branch of `fork_join` (a vision tower, which replays beside the other) is
    /// tuned over the swapped Hopper tiles only (`VLA_BRANCH_SWAPPED=0`: over every tile). The
    /// tuner times each candidate alone, and alone the unswapped ones can tie: run 24 (H100) timed
    /// SigLIP's fc1 (256 × 4304 × 1152) at 15.1–15.5 µs on `gemm_tma_128x96` and 14.3–15.6 µs on
    /// `gemm_tmat_96`, but the five tables whose tuner took the former spent 2.72–2.85 ms in vision
    /// in the action, the eleven that took the latter 2.38–2.56 ms.
    BranchSwapped,
    /// The one-row decode chain (`gemv_chain_r1` and its q|k|v and attention forms; not the ring
    /// or tensor-core ones) in one 32-warp block a multiprocessor, `gemv_chain_*_w`, in the
    /// balanced order (`VLA_CHAIN_WIDE=0`: 8-warp blocks). Its grid barrier gathers a quarter of
    /// the blocks. On since run 25 (H100, one machine): a width-70 % decode layer 62.7 → 61.4 µs,
    /// the 7B step 5.053 → 5.018 ms, every table3 row 0.03–0.25 ms faster.
    ChainWide,
    /// The persistent decode chains launched with the cooperative attribute even where they
    /// launch programmatically (`VLA_CHAIN_COOP=1`). Off: a cooperative launch waits for the
    /// kernel before it to end, so its blocks started about 2 µs after the attention's on an H100
    /// (`kernels/experiments/decode_layer.cu`, run 26), where a programmatic one is resident
    /// early on the multiprocessors the attention leaves free. The grid is sized to be resident
    /// at once either way, and the grid barrier's timeout turns a grid that is not into an error:
    /// where decodes run on several streams at once, two chains could each hold part of the GPU,
    /// which the cooperative launch rules out (set the switch there).
    ChainCoop,
    /// The LLaMA prefill's attention on bf16 keys and values (`attn_tc16_d128`): the RoPE launch
    /// (`rope_qk16`) also writes the rotated keys and the values rounded to bf16, and the attention
    /// copies those tiles with cp.async, the next one's during this one's MMAs, instead of
    /// loading and converting f32 tiles one after another (`VLA_ATTN_KV16=0`). The bits are the
    /// same. Run 27 (H100, `kernels/experiments/prefill_attention.cu`): at 280 rows and 10 heads
    /// of 128 the RoPE and the attention 21.8 → 17.4 µs a layer, at 32 heads 31.4 → 27.7; table3
    /// on an H200: width 70 %'s prefill 4.45 → 4.30 ms, the original's 8.56 → 8.49.
    AttnKv16,
    /// The prefill's RoPE (and, with [`Switch::AttnKv16`], its bf16 key and value rows) in the
    /// store of the grouped q|k|v launch where its tile is a swapped one (`gemm_tmat_*`): a warp
    /// there holds one row's 128 columns, a head, so a pair's partner is a lane away. One launch
    /// fewer a layer (`rope_qk16`: about 4.7 µs at 10 heads, 9.3 at 32, run 27). The same bits
    /// (`VLA_ROPE_IN_GEMM=0` keeps the launch). Run 29 (H100): its tests passed, and table3's
    /// original prefill went from 9.43 to 9.25 ms.
    RopeInGemm,
    /// `Policy` hands this backend the 8-bit frame, normalised by the action's first launch
    /// (`normalize_rgb8`, the host's bits), instead of 1.2 MB of host-normalised f32 values
    /// ([`Backend::image_on_device`](crate::backend::Backend::image_on_device);
    /// `VLA_IMAGE_ON_DEVICE=0`: the host's values). Run 29 (H100): its GPU test and the golden
    /// policies passed, and each table3 action's time outside the device span went from about
    /// 0.20 to 0.07 ms.
    ImageOnDevice,
    /// The prefill attention (the tensor-core kernel in one split) also writes its output as the
    /// o product's bf16 operand, so the conversion launch before o goes (`VLA_ATTN_OPERAND=1`).
    /// The same roundings, so the same bits. Where it applies, the model hands the attention and
    /// the rest of the layer to one call ([`Backend::attention_out_mlp`]). Off until its GPU test
    /// (`prefill_attention_writes_o_operand_with_the_conversions_bits`) and the golden policies
    /// have run with it: written in the session of 2026-12-25 13:44 UTC, which got no machine.
    ///
    /// [`Backend::attention_out_mlp`]: crate::backend::Backend::attention_out_mlp
    AttnOperand,
}

impl Switch {
    pub const ALL: [Switch; 29] = [
        Switch::Pdl,
        Switch::PdlGemm,
        Switch::GemvU8,
        Switch::GemmCluster,
        Switch::AttnSplit,
        Switch::AttnTwoGroups,
        Switch::DecodeChain,
        Switch::ChainQkv,
        Switch::RopeInGemv,
        Switch::GemvBalance,
        Switch::ChainBalance,
        Switch::QkvBalance,
        Switch::ChainBalanceRounds,
        Switch::AttnEarlyKv,
        Switch::MlpHandoff,
        Switch::GemmGrouped,
        Switch::ChainMma,
        Switch::GemvTma,
        Switch::ChainTma,
        Switch::ChainTmaAttn,
        Switch::ChainAttn,
        Switch::AttnCluster,
        Switch::BranchSwapped,
        Switch::ChainWide,
        Switch::ChainCoop,
        Switch::AttnKv16,
        Switch::RopeInGemm,
        Switch::ImageOnDevice,
        Switch::AttnOperand,
    ];

    /// The environment variable and the default: a switch on by default is off when the variable
    /// is `0` (`VLA_ATTN_GROUPS`, which counts key groups: `1`); one off by default is on when it
    /// is `1`.
    pub const fn knob(self) -> (&'static str, bool) {
        match self {
            Switch::Pdl => ("VLA_PDL", true),
            Switch::PdlGemm => ("VLA_PDL_GEMM", false),
            Switch::GemvU8 => ("VLA_GEMV_U8", false),
            Switch::GemmCluster => ("VLA_GEMM_CLUSTER", false),
            Switch::AttnSplit => ("VLA_ATTN_SPLIT", false),
            Switch::AttnTwoGroups => ("VLA_ATTN_GROUPS", true),
            Switch::DecodeChain => ("VLA_DECODE_CHAIN", true),
            Switch::ChainQkv => ("VLA_CHAIN_QKV", true),
            Switch::RopeInGemv => ("VLA_ROPE_IN_GEMV", true),
            Switch::GemvBalance => ("VLA_GEMV_BALANCE", false),
            Switch::ChainBalance => ("VLA_CHAIN_BALANCE", false),
            Switch::QkvBalance => ("VLA_QKV_BALANCE", true),
            Switch::ChainBalanceRounds => ("VLA_CHAIN_BALANCE_ROUNDS", true),
            Switch::AttnEarlyKv => ("VLA_ATTN_EARLY_KV", true),
            Switch::MlpHandoff => ("VLA_MLP_HANDOFF", true),
            Switch::GemmGrouped => ("VLA_GEMM_GROUPED", true),
            Switch::ChainMma => ("VLA_CHAIN_MMA", false),
            Switch::GemvTma => ("VLA_GEMV_TMA", false),
            Switch::ChainTma => ("VLA_CHAIN_TMA", false),
            Switch::ChainTmaAttn => ("VLA_CHAIN_TMA_ATTN", false),
            Switch::ChainAttn => ("VLA_CHAIN_ATTN", false),
            Switch::AttnCluster => ("VLA_ATTN_CLUSTER", true),
            Switch::BranchSwapped => ("VLA_BRANCH_SWAPPED", true),
            Switch::ChainWide => ("VLA_CHAIN_WIDE", true),
            Switch::ChainCoop => ("VLA_CHAIN_COOP", false),
            Switch::AttnKv16 => ("VLA_ATTN_KV16", true),
            Switch::RopeInGemm => ("VLA_ROPE_IN_GEMM", true),
            Switch::ImageOnDevice => ("VLA_IMAGE_ON_DEVICE", true),
            Switch::AttnOperand => ("VLA_ATTN_OPERAND", false),
        }
    }

    /// The setting a value of the switch's variable gives.
    fn parse(self, v: &str) -> bool {
        match self.knob() {
            (_, false) => v == "1",
            _ if self == Switch::AttnTwoGroups => v != "1",
            _ => v != "0",
        }
    }
}

/// The switches of one backend.
pub struct Switches([AtomicBool; Switch::ALL.len()]);

impl Switches {
    /// Every switch from its environment variable (its default where unset).
    pub fn from_env() -> Switches {
        Switches(Switch::ALL.map(|s| {
            let (var, default) = s.knob();
            AtomicBool::new(std::env::var(var).map(|v| s.parse(&v)).unwrap_or(default))
        }))
    }

    pub fn get(&self, s: Switch) -> bool {
        self.0[s as usize].load(Ordering::Relaxed)
    }

    pub fn set(&self, s: Switch, on: bool) {
        self.0[s as usize].store(on, Ordering::Relaxed);
    }

    /// Every switch as `other` has it.
    pub fn copy_from(&self, other: &Switches) {
        for s in Switch::ALL {
            self.set(s, other.get(s));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_switch_has_its_own_slot_and_variable() {
        for (i, s) in Switch::ALL.iter().enumerate() {
            assert_eq!(*s as usize, i, "{s:?}");
        }
        let vars: std::collections::HashSet<_> = Switch::ALL.iter().map(|s| s.knob().0).collect();
        assert_eq!(vars.len(), Switch::ALL.len());
        for s in Switch::ALL {
            assert!(crate::backend::ENGINE_KNOBS.contains(&s.knob().0), "{s:?} missing from ENGINE_KNOBS");
        }
    }

    #[test]
    fn values_turn_switches_off_and_on_as_documented() {
        assert!(!Switch::Pdl.parse("0") && Switch::Pdl.parse("1") && Switch::Pdl.parse("yes"));
        assert!(Switch::GemvU8.parse("1") && !Switch::GemvU8.parse("0") && !Switch::GemvU8.parse("2"));
        assert!(!Switch::AttnTwoGroups.parse("1") && Switch::AttnTwoGroups.parse("2"));
        let s = Switches::from_env();
        let t = Switches::from_env();
        s.set(Switch::GemvBalance, true);
        s.set(Switch::Pdl, false);
        t.copy_from(&s);
        assert!(t.get(Switch::GemvBalance) && !t.get(Switch::Pdl));
    }
}
