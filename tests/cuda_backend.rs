//! The CUDA backend against the CPU reference backend: every op (the backward ops of width
//! pruning's Taylor pass too) on fresh random inputs with the outputs poisoned (NaN) before the
//! kernel runs, including the odd widths pruning produces; the Taylor pass of the tiny model; then the
//! whole policy on the golden cases (same 7 tokens as the CPU engine, final hidden state cosine ≥
//! 0.999 against the float32 reference).
//!
//! Needs a GPU: `cargo test --release --features cuda --test cuda_backend` on a GPU machine
//! (`kernels/scripts/device-run.sh`). Without one every GPU test fails with the reason: they never
//! pass by skipping. CI (no GPU) does not build this file: it compiles every kernel source instead.
#![cfg(feature = "cuda")]

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use half::bf16;
use serde_json::Value;
use vla_runtime::backend::backward::Backward;
use vla_runtime::backend::cpu::Cpu;
use vla_runtime::backend::cuda::{Cuda, CudaBuf, Switch};
use vla_runtime::backend::{Activation, AttentionShape, AttnInputs, Backend, Layout, NextQkv, RopeSpec};
use vla_runtime::image::RgbImage;
use vla_runtime::{Device, Policy};
use vla_tools::tiny::{write_tiny, Variant};

const NAN_BITS: u32 = 0x7fc0_0000;

fn gpu() -> &'static Cuda {
    static GPU: OnceLock<Cuda> = OnceLock::new();
    GPU.get_or_init(|| match Cuda::new(0) {
        Ok(c) => {
            let i = c.info();
            eprintln!(
                "GPU: {} ({}, {} SMs, {} MiB), NVRTC from {}, {} of {} modules from the cache, {:.0} ms",
                i.name,
                i.arch,
                i.sms,
                i.total_mem >> 20,
                i.nvrtc,
                i.cached_modules,
                i.modules,
                i.compile_ms
            );
            c
        }
        Err(e) => panic!("the CUDA backend did not open (these tests need a GPU): {e}"),
    })
}

/// SplitMix64: reproducible per seed, fresh per test call site.
struct Rng(u64);
impl Rng {
    fn new(seed: u64) -> Rng {
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0);
        Rng(seed ^ t)
    }
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    fn uniform(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
    }
    fn vec(&mut self, n: usize, scale: f32) -> Vec<f32> {
        (0..n).map(|_| self.uniform() * scale).collect()
    }
    /// Values exactly representable in bf16 (weights).
    fn vec_bf16(&mut self, n: usize, scale: f32) -> Vec<f32> {
        (0..n).map(|_| bf(self.uniform() * scale)).collect()
    }
}

fn bf(x: f32) -> f32 {
    bf16::from_f32(x).to_f32()
}

fn upload(g: &Cuda, data: &[f32]) -> CudaBuf {
    let mut b = g.alloc(data.len()).unwrap();
    g.write(&mut b, 0, data).unwrap();
    b
}

fn poisoned(g: &Cuda, len: usize) -> CudaBuf {
    let mut b = g.alloc(len).unwrap();
    g.fill_bits(&mut b, NAN_BITS).unwrap();
    b
}

/// ‖got − want‖ / ‖want‖ over the elements `idx` selects (all when None); NaN anywhere fails.
fn rel_err(got: &[f32], want: &[f32], what: &str) -> f64 {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    let (mut num, mut den) = (0.0f64, 0.0f64);
    for (i, (a, b)) in got.iter().zip(want).enumerate() {
        assert!(a.is_finite() || !b.is_finite(), "{what}: element {i} is {a} (want {b}): not written or wrong");
        num += ((a - b) as f64).powi(2);
        den += (*b as f64).powi(2);
    }
    (num / den.max(1e-30)).sqrt()
}

fn assert_close(got: &[f32], want: &[f32], tol: f64, what: &str) {
    let e = rel_err(got, want, what);
    assert!(e <= tol, "{what}: relative error {e:.3e} > {tol:.1e}");
    eprintln!("{what}: rel err {e:.2e}");
}

/// Bit-for-bit equality (ops whose GPU arithmetic is the CPU's, rounding included).
fn assert_bits(got: &[f32], want: &[f32], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    let bad: Vec<usize> = (0..got.len()).filter(|&i| got[i].to_bits() != want[i].to_bits()).collect();
    if let Some(&i) = bad.first() {
        panic!("{what}: {} of {} elements differ, first {i}: {} vs {} (want)", bad.len(), got.len(), got[i], want[i]);
    }
    eprintln!("{what}: bit-identical");
}

// ---------------------------------------------------------------------------------------------

#[allow(clippy::too_many_arguments)]
fn check_linear(
    g: &Cuda,
    rng: &mut Rng,
    rows: usize,
    n: usize,
    k: usize,
    bias: bool,
    act: Activation,
    scale: bool,
    residual: bool,
    strided: bool,
) {
    let cpu = Cpu;
    // Input window: dense, or columns of a wider matrix at an odd offset.
    let (xl, x_len) = if strided {
        (Layout { offset: 3, stride: k + 5 }, 3 + rows * (k + 5))
    } else {
        (Layout::rows(k, 0), rows * k)
    };
    let (ol, o_len) = if strided {
        (Layout { offset: 2, stride: n + 3 }, 2 + rows * (n + 3))
    } else {
        (Layout::rows(n, 0), rows * n)
    };
    let x = rng.vec(x_len, 1.0);
    let w = rng.vec_bf16(n * k, 1.0 / (k as f32).sqrt());
    let b = rng.vec(n, 0.5);
    let s = rng.vec(n, 1.0);
    let o0 = rng.vec(o_len, 1.0);
    // The tensor-core path (rows > 8) rounds x to bf16: give the reference the same operand, so
    // the comparison measures the kernel, not bf16.
    let xr: Vec<f32> = if rows > 8 { x.iter().map(|&v| bf(v)).collect() } else { x.clone() };

    let wc = cpu.matrix_from_f32(&w, n, k).unwrap();
    let (bc, sc) = (cpu.vector(&b).unwrap(), cpu.vector(&s).unwrap());
    let mut want = o0.clone();
    cpu.linear(&xr, xl, rows, &wc, bias.then_some(&bc), act, scale.then_some(&sc), residual, &mut want, ol).unwrap();

    let wg = g.matrix_from_f32(&w, n, k).unwrap();
    let (bg, sg) = (g.vector(&b).unwrap(), g.vector(&s).unwrap());
    let xg = upload(g, &x);
    let mut og = if residual { upload(g, &o0) } else { poisoned(g, o_len) };
    if !residual {
        // Elements outside the window must stay untouched: give them known values.
        for r in 0..=rows {
            let (a, e) = if r == 0 {
                (0, ol.offset)
            } else {
                (ol.offset + (r - 1) * ol.stride + n, (ol.offset + r * ol.stride).min(o_len))
            };
            if e > a {
                g.write(&mut og, a, &o0[a..e]).unwrap();
            }
        }
    }
    g.linear(&xg, xl, rows, &wg, bias.then_some(&bg), act, scale.then_some(&sg), residual, &mut og, ol).unwrap();
    let got = g.read(&og, 0, o_len).unwrap();
    let tol = 2e-5 * (k as f64).sqrt().max(1.0);
    assert_close(
        &got,
        &want,
        tol,
        &format!(
            "linear rows {rows} N {n} K {k} bias {bias} {act:?} scale {scale} residual {residual} strided {strided}"
        ),
    );
}

#[test]
fn linear_matches_cpu() {
    let g = gpu();
    let mut rng = Rng::new(1);
    // (rows, N, K): decode GEMV, few rows, tower and prefill GEMMs, pruned widths (200, 344, 72·3),
    // the patch embedding (K = 588, not a multiple of 8), M not a multiple of any tile.
    let shapes = [
        (1, 128, 128),
        (1, 200, 344),
        (1, 32064, 128),
        (3, 344, 200),
        (8, 216, 128),
        (9, 128, 344),
        (261, 432, 144),
        (256, 128, 588),
        (256, 144, 588),
        (17, 216, 64),
        (300, 256, 344),
        (278, 1024, 512),
        (64, 4096, 1024),
        (261, 1024, 4096),
        (40, 200, 2048),
    ];
    for (i, &(rows, n, k)) in shapes.iter().enumerate() {
        check_linear(g, &mut rng, rows, n, k, false, Activation::None, false, false, false);
        let act = if i % 2 == 0 { Activation::Gelu } else { Activation::None };
        check_linear(g, &mut rng, rows, n, k, true, act, i % 3 == 0, i % 2 == 1, false);
        check_linear(g, &mut rng, rows, n, k, i % 2 == 0, Activation::None, false, i % 3 != 0, true);
    }
}

#[test]
fn linear_bf16_rounding_stays_within_bf16_tolerance() {
    let g = gpu();
    let mut rng = Rng::new(2);
    let (rows, n, k) = (261, 432, 144);
    let cpu = Cpu;
    let x = rng.vec(rows * k, 1.0);
    let w = rng.vec_bf16(n * k, 1.0 / (k as f32).sqrt());
    let mut want = vec![0.0; rows * n];
    cpu.linear(
        &x,
        Layout::rows(k, 0),
        rows,
        &cpu.matrix_from_f32(&w, n, k).unwrap(),
        None,
        Activation::None,
        None,
        false,
        &mut want,
        Layout::rows(n, 0),
    )
    .unwrap();
    let mut og = poisoned(g, rows * n);
    g.linear(
        &upload(g, &x),
        Layout::rows(k, 0),
        rows,
        &g.matrix_from_f32(&w, n, k).unwrap(),
        None,
        Activation::None,
        None,
        false,
        &mut og,
        Layout::rows(n, 0),
    )
    .unwrap();
    assert_close(&g.read(&og, 0, rows * n).unwrap(), &want, 1e-2, "linear, f32 reference (bf16 activation rounding)");
}

/// The dual product (SiLU(gate) ⊙ up) on the tile `g` has been forced to, against the CPU on the
/// same bf16-rounded input.
fn check_dual_tile(g: &Cuda, rng: &mut Rng, tile: &str, rows: usize, f: usize, k: usize) {
    let x = rng.vec(rows * k, 1.0);
    let (gw, uw) = (rng.vec_bf16(f * k, 0.06), rng.vec_bf16(f * k, 0.06));
    let xr: Vec<f32> = x.iter().map(|&v| bf(v)).collect();
    check_gate_up(g, (rows, f, k), &x, &xr, &gw, &uw, &format!("{tile} dual rows {rows} F {f} K {k}"));
}

/// SiLU(gate) ⊙ up of `x` (`rows × k`) on the GPU against the CPU's of `xr` (`x` as the GPU
/// rounds it, where it does), weights `f × k`.
fn check_gate_up(
    g: &Cuda,
    (rows, f, k): (usize, usize, usize),
    x: &[f32],
    xr: &[f32],
    gw: &[f32],
    uw: &[f32],
    what: &str,
) {
    let cpu = Cpu;
    let mut want = vec![0.0; rows * f];
    cpu.gate_up_silu(
        &xr.to_vec(),
        rows,
        &cpu.matrix_from_f32(gw, f, k).unwrap(),
        &cpu.matrix_from_f32(uw, f, k).unwrap(),
        &mut want,
    )
    .unwrap();
    let mut og = poisoned(g, rows * f);
    g.gate_up_silu(
        &upload(g, x),
        rows,
        &g.matrix_from_f32(gw, f, k).unwrap(),
        &g.matrix_from_f32(uw, f, k).unwrap(),
        &mut og,
    )
    .unwrap();
    assert_close(&g.read(&og, 0, rows * f).unwrap(), &want, 1e-4, what);
}

/// Every GEMM tile, forced, on shapes with ragged M/N/K edges and with split-K, plain and dual
/// (a backend of its own, so the forced tile never leaks into other tests).
#[test]
fn every_gemm_tile_matches_cpu() {
    gpu();
    let g = Cuda::new(0).unwrap();
    let mut rng = Rng::new(6);
    // The cluster tiles have their own test (`cluster_gemm_tiles_match_cpu`), which the device
    // script runs apart, bounded in time: their barriers span blocks.
    for tile in vla_runtime::backend::cuda::tiles::GEMM_TILES.iter().filter(|t| t.cluster == 1) {
        g.force_gemm_tile(Some(tile.plain)).unwrap();
        // N = 218: rows of an even, not a 4-multiple, width (the pairs' vector stores, not the
        // quads'). The strided layouts take the element stores; the dense ones, with every
        // epilogue feature, the vector stores (the residual read as a vector too).
        for &(rows, n, k) in &[(300, 256, 344), (261, 1024, 4096), (17, 216, 64), (278, 520, 1024), (33, 218, 136)] {
            check_linear(&g, &mut rng, rows, n, k, true, Activation::Gelu, true, true, true);
            check_linear(&g, &mut rng, rows, n, k, true, Activation::Gelu, true, true, false);
            check_linear(&g, &mut rng, rows, n, k, false, Activation::None, false, false, false);
        }
        check_dual_tile(&g, &mut rng, tile.plain, 280, 344, 256);
    }
    assert!(g.force_gemm_tile(Some("gemm_1x1")).is_err());
}

/// An MLP's bf16 hand-off (`run(true)`: the output rows and the caller's activation buffer,
/// poisoned before) against its two-step path (`run(false)`) on every non-cluster tile: the same
/// bits, the activation buffer unwritten; then, on the tuned tiles, close to the CPU's `want`.
fn check_handoff(g: &Cuda, what: &str, run: &dyn Fn(bool) -> (Vec<f32>, Vec<f32>), want: &[f32]) {
    for tile in vla_runtime::backend::cuda::tiles::GEMM_TILES.iter().filter(|t| t.cluster == 1) {
        g.force_gemm_tile(Some(tile.plain)).unwrap();
        let (two, _) = run(false);
        let (one, mid) = run(true);
        assert_bits(&one, &two, &format!("{what}, tile {}: bf16 hand-off vs two steps", tile.plain));
        assert!(mid.iter().all(|v| v.is_nan()), "{what}: the hand-off wrote the caller's activation buffer");
    }
    g.force_gemm_tile(None).unwrap();
    let (one, _) = run(true);
    assert_close(&one, want, 1e-2, &format!("{what}: bf16 hand-off vs CPU"));
}

/// A prefill o + MLP case (`attn_out_mlp` on more rows than the GEMV takes) on fresh inputs: the
/// CPU's result and the GPU's inputs.
struct OMlpCase {
    dims: (usize, usize, usize, usize),
    attn: Vec<f32>,
    h0: Vec<f32>,
    nw: Vec<f32>,
    wg: Vec<vla_runtime::backend::cuda::CudaMat>,
    want: Vec<f32>,
}

impl OMlpCase {
    /// (rows, dim, q width, MLP width).
    fn new(g: &Cuda, rng: &mut Rng, (rows, dim, qw, f): (usize, usize, usize, usize)) -> OMlpCase {
        let cpu = Cpu;
        let attn = rng.vec(rows * qw, 1.0);
        let h0: Vec<f32> = rng.vec(rows * dim, 2.0).iter().map(|v| v + 0.25).collect();
        let nw = rng.vec(dim, 1.0);
        let shapes = [(dim, qw), (f, dim), (f, dim), (dim, f)];
        let ws: Vec<Vec<f32>> = shapes.iter().map(|&(r, c)| rng.vec_bf16(r * c, 1.0 / (c as f32).sqrt())).collect();
        let wc: Vec<_> = ws.iter().zip(shapes).map(|(w, (r, c))| cpu.matrix_from_f32(w, r, c).unwrap()).collect();
        let wg = ws.iter().zip(shapes).map(|(w, (r, c))| g.matrix_from_f32(w, r, c).unwrap()).collect();
        let mut want = h0.clone();
        let (mut normed, mut mlp) = (vec![0.0; rows * dim], vec![0.0; rows * f]);
        let nc = cpu.vector(&nw).unwrap();
        let mats = [&wc[1], &wc[2], &wc[3]];
        cpu.attn_out_mlp(&attn, rows, (qw, dim, f), &wc[0], (&nc, 1e-5), &mut normed, mats, &mut mlp, &mut want)
            .unwrap();
        OMlpCase { dims: (rows, dim, qw, f), attn, h0, nw, wg, want }
    }

    fn what(&self) -> String {
        let (rows, dim, _, f) = self.dims;
        format!("prefill o + MLP rows {rows} dim {dim} f {f}")
    }

    /// The GPU's h and `mlp`, each from a fresh upload or a poisoned buffer, with `g`'s switches
    /// as they stand.
    fn run(&self, g: &Cuda) -> (Vec<f32>, Vec<f32>) {
        let (rows, dim, qw, f) = self.dims;
        let (ag, ng, mut hg) = (upload(g, &self.attn), g.vector(&self.nw).unwrap(), upload(g, &self.h0));
        let (mut normed, mut mlp) = (poisoned(g, rows * dim), poisoned(g, rows * f));
        let (wg, mats) = (&self.wg, [&self.wg[1], &self.wg[2], &self.wg[3]]);
        g.attn_out_mlp(&ag, rows, (qw, dim, f), &wg[0], (&ng, 1e-5), &mut normed, mats, &mut mlp, &mut hg).unwrap();
        (g.read(&hg, 0, rows * dim).unwrap(), g.read(&mlp, 0, rows * f).unwrap())
    }
}

/// The prefill's o + MLP: the gate|up product hands the SwiGLU activations to down as its bf16
/// operand (`Switch::MlpHandoff`), and must give the bits of the two-step path (f32 activations
/// into `mlp`, then the conversion) on every tile, the padding columns of a ragged width included
/// (f = 84: 4 columns past it in the operand), and stay close to the CPU. `mlp` stays unwritten
/// then. A backend of its own (forced tiles).
#[test]
fn prefill_mlp_handoff_matches_two_steps_and_cpu() {
    gpu();
    let g = Cuda::new(0).unwrap();
    let mut rng = Rng::new(37);
    for &dims in &[(37usize, 96usize, 64usize, 84usize), (280, 256, 128, 200)] {
        let case = OMlpCase::new(&g, &mut rng, dims);
        let run = |handoff: bool| {
            g.set_switch(Switch::MlpHandoff, handoff);
            case.run(&g)
        };
        check_handoff(&g, &case.what(), &run, &case.want);
    }
}

/// The Hopper GEMM tiles launched programmatically (`Switch::PdlGemm`): each may start while the
/// kernel before it runs, its producer issuing the first stages' weights before the wait, and must
/// give the plain launch's bits on every unclustered TMA tile, in a sequence where every product's
/// operand comes from the launch just before it (the conversion, o, the norm, gate|up, down). K
/// spans fewer K tiles than a tile has stages (the first shape) and more (the second: every
/// product's loop goes on past its early stages; down's 1088 may split K). A backend of its own.
#[test]
fn pdl_gemm_launches_match_plain_bits() {
    gpu();
    let g = Cuda::new(0).unwrap();
    let mut rng = Rng::new(41);
    for &dims in &[(37usize, 96usize, 64usize, 84usize), (280, 1152, 640, 1088)] {
        let case = OMlpCase::new(&g, &mut rng, dims);
        let (what, want) = (case.what(), &case.want);
        let run = |pdl: bool| {
            g.set_switch(Switch::PdlGemm, pdl);
            case.run(&g).0
        };
        for tile in vla_runtime::backend::cuda::tiles::GEMM_TILES.iter().filter(|t| t.tma && t.cluster == 1) {
            g.force_gemm_tile(Some(tile.plain)).unwrap();
            let plain = run(false);
            assert_bits(&run(true), &plain, &format!("{what}, tile {}: programmatic vs plain launches", tile.plain));
            assert_close(&plain, want, 1e-2, &format!("{what}, tile {}: vs CPU", tile.plain));
        }
        g.force_gemm_tile(None).unwrap();
        assert_close(&run(true), want, 1e-2, &format!("{what}: programmatic launches vs CPU"));
    }
}

/// A vision block's MLP (`layer_norm_mlp`: LayerNorm, fc1 + bias + GELU, fc2 + bias, LayerScale,
/// residual): fc1 hands its activations to fc2 as its bf16 operand (`Switch::MlpHandoff`), and
/// must give the bits of the two-step path on every tile (hidden = 84: four padding columns; K
/// under 1024, so no tile splits K either way), leave `mid` unwritten, and stay close to the CPU.
#[test]
fn tower_mlp_handoff_matches_two_steps_and_cpu() {
    gpu();
    let g = Cuda::new(0).unwrap();
    let cpu = Cpu;
    let mut rng = Rng::new(38);
    for &(rows, dim, hidden) in &[(261usize, 96usize, 84usize), (23, 128, 264)] {
        let h0: Vec<f32> = rng.vec(rows * dim, 2.0).iter().map(|v| v + 0.25).collect();
        let (nw, nb) = (rng.vec(dim, 1.0), rng.vec(dim, 0.5));
        let (b1, b2, ls) = (rng.vec(hidden, 0.5), rng.vec(dim, 0.5), rng.vec(dim, 1.0));
        let w1 = rng.vec_bf16(hidden * dim, 1.0 / (dim as f32).sqrt());
        let w2 = rng.vec_bf16(dim * hidden, 1.0 / (hidden as f32).sqrt());
        let what = format!("tower MLP rows {rows} dim {dim} hidden {hidden}");

        let (c1, c2) = (cpu.matrix_from_f32(&w1, hidden, dim).unwrap(), cpu.matrix_from_f32(&w2, dim, hidden).unwrap());
        let cv = |v: &[f32]| cpu.vector(v).unwrap();
        let (cnw, cnb, cb1, cb2, cls) = (cv(&nw), cv(&nb), cv(&b1), cv(&b2), cv(&ls));
        let mut want = h0.clone();
        let (mut normed, mut mid) = (vec![0.0; rows * dim], vec![0.0; rows * hidden]);
        cpu.layer_norm_mlp(
            &mut want,
            (rows, dim, hidden),
            (&cnw, &cnb, 1e-6),
            &mut normed,
            (&c1, Some(&cb1)),
            Activation::Gelu,
            (&c2, Some(&cb2)),
            Some(&cls),
            &mut mid,
        )
        .unwrap();

        let (g1, g2) = (g.matrix_from_f32(&w1, hidden, dim).unwrap(), g.matrix_from_f32(&w2, dim, hidden).unwrap());
        let gv = |v: &[f32]| g.vector(v).unwrap();
        let (gnw, gnb, gb1, gb2, gls) = (gv(&nw), gv(&nb), gv(&b1), gv(&b2), gv(&ls));
        let run = |handoff: bool| -> (Vec<f32>, Vec<f32>) {
            g.set_switch(Switch::MlpHandoff, handoff);
            let mut hg = upload(&g, &h0);
            let (mut normed, mut mid) = (poisoned(&g, rows * dim), poisoned(&g, rows * hidden));
            g.layer_norm_mlp(
                &mut hg,
                (rows, dim, hidden),
                (&gnw, &gnb, 1e-6),
                &mut normed,
                (&g1, Some(&gb1)),
                Activation::Gelu,
                (&g2, Some(&gb2)),
                Some(&gls),
                &mut mid,
            )
            .unwrap();
            (g.read(&hg, 0, rows * dim).unwrap(), g.read(&mid, 0, rows * hidden).unwrap())
        };
        check_handoff(&g, &what, &run, &want);
    }
}

/// The cluster tiles (Hopper; elsewhere forcing one falls back to an mma.sync tile): each block
/// of a cluster loads a share of every weight box and the copy engine multicasts it. Row counts
/// that leave whole blocks of a cluster past M (17, 300 with clusters of 2), ragged N and K (the
/// last boxes zero-filled), split-K (K = 4096), strided windows, the fused epilogue, the dual
/// product; and bit equality with the same tile without a cluster where one exists (same MMAs in
/// the same order), which a share landing in the wrong rows would break.
#[test]
fn cluster_gemm_tiles_match_cpu() {
    use vla_runtime::backend::cuda::tiles::GEMM_TILES;
    gpu();
    // Its own backend: forcing tiles must not reach the other tests' shared one.
    let g = &Cuda::new(0).unwrap();
    let mut rng = Rng::new(61);
    for tile in GEMM_TILES.iter().filter(|t| t.cluster > 1) {
        g.force_gemm_tile(Some(tile.plain)).unwrap();
        for &(rows, n, k) in &[(300, 256, 344), (261, 1024, 4096), (17, 216, 64), (278, 520, 1024), (280, 4096, 512)] {
            check_linear(g, &mut rng, rows, n, k, true, Activation::Gelu, true, true, true);
            check_linear(g, &mut rng, rows, n, k, false, Activation::None, false, false, false);
        }
        for &(rows, f, k) in &[(280, 344, 256), (261, 1000, 1024)] {
            check_dual_tile(g, &mut rng, tile.plain, rows, f, k);
        }
        // The same tile without a cluster, where there is one: the same bits (no split-K at K = 512).
        let base = tile.plain.rsplit_once("_c").map(|(b, _)| b).unwrap();
        if vla_runtime::backend::cuda::tiles::tile_index(base).is_none() {
            continue;
        }
        let (rows, n, k) = (280, 776, 512);
        let (x, w) = (upload(g, &rng.vec(rows * k, 1.0)), g.matrix_from_f32(&rng.vec_bf16(n * k, 0.05), n, k).unwrap());
        let mut outs = Vec::new();
        for t in [tile.plain, base] {
            g.force_gemm_tile(Some(t)).unwrap();
            let mut o = poisoned(g, rows * n);
            g.linear(&x, Layout::rows(k, 0), rows, &w, None, Activation::None, None, false, &mut o, Layout::rows(n, 0))
                .unwrap();
            outs.push(g.read(&o, 0, rows * n).unwrap());
        }
        assert!(
            outs[0].iter().zip(&outs[1]).all(|(a, b)| a.to_bits() == b.to_bits()),
            "{} vs {base}: bits differ",
            tile.plain
        );
    }
    g.force_gemm_tile(None).unwrap();
}

#[test]
fn gate_up_silu_matches_cpu() {
    let g = gpu();
    let mut rng = Rng::new(3);
    for &(rows, f, k) in
        &[(1, 344, 128), (1, 200, 128), (5, 256, 128), (9, 344, 128), (280, 344, 128), (64, 200, 200), (33, 1000, 256)]
    {
        let x = rng.vec(rows * k, 1.0);
        let gw = rng.vec_bf16(f * k, 1.0 / (k as f32).sqrt());
        let uw = rng.vec_bf16(f * k, 1.0 / (k as f32).sqrt());
        let xr: Vec<f32> = if rows > 8 { x.iter().map(|&v| bf(v)).collect() } else { x.clone() };
        check_gate_up(g, (rows, f, k), &x, &xr, &gw, &uw, &format!("gate_up_silu rows {rows} F {f} K {k}"));
    }
}

/// RMSNorm folded into the decode products (`rms_linear3`, `rms_gate_up_silu`) vs the CPU's norm
/// then products: decode rows (one launch, `normed` left unwritten), ragged K (203: the scalar
/// tail of a row that is not a multiple of 8), prefill rows (the norm written as the GEMM's bf16
/// operand: `normed` left unwritten too).
#[test]
fn rms_fused_products_match_cpu() {
    let g = gpu();
    let mut rng = Rng::new(32);
    for &(rows, k, f, widths) in &[
        (1usize, 4096usize, 11008usize, [4096usize, 4096, 4096]),
        (3, 264, 344, [96, 64, 64]),
        (1, 200, 200, [128, 72, 72]),
        (1, 203, 200, [128, 72, 72]),
        (12, 128, 256, [128, 64, 64]),
    ] {
        check_rms_fused(g, &mut rng, rows, k, f, widths);
    }
}

/// The one-row GEMV with 8 chunks in flight per lane (`Switch::GemvU8`): plain, three products,
/// the norm folded in; row lengths of full rounds, a partial last round, and a ragged K.
#[test]
fn gemv_u8_variant_matches_cpu() {
    let g = gpu();
    let mut rng = Rng::new(33);
    g.set_switch(Switch::GemvU8, true);
    for &(n, k) in &[(4096, 4096), (200, 344), (128, 11008), (96, 588), (72, 2056)] {
        check_linear(g, &mut rng, 1, n, k, false, Activation::None, false, false, false);
        check_linear(g, &mut rng, 1, n, k, true, Activation::None, true, true, false);
    }
    for &(k, f, widths) in &[
        (4096usize, 11008usize, [4096usize, 4096, 4096]),
        (200, 200, [128, 72, 72]),
        (203, 200, [128, 72, 72]),
        (2312, 344, [96, 64, 64]),
    ] {
        check_rms_fused(g, &mut rng, 1, k, f, widths);
    }
    g.set_switch(Switch::GemvU8, false);
}

/// The TMA GEMV (`Switch::GemvTma`, `gemv_sm90.cu`; Hopper only, elsewhere the switch changes
/// nothing and this checks the FMA GEMV): one row with every epilogue, gate|up, and gate|up of the
/// RMSNorm, against the CPU on x rounded to bf16 as the kernel stages it (the norm's x ⊙ nw
/// rounded, 1/rms applied to the sums). Shapes: a 7B row, pruned widths, N not a multiple of 8,
/// K not a multiple of 64 (1288, 3304) and the widest K it stages, one 8-row tile and many tiles a
/// block, both rings and 1, 2 or 4 blocks a multiprocessor; K not a multiple of 8 takes the FMA GEMV. Programmatic and plain
/// launches; the output poisoned first.
/// On Hopper the bits must differ from the FMA GEMV's (f32 x), which proves the TMA path ran.
#[test]
fn tma_gemv_matches_cpu() {
    let g = gpu();
    let cpu = Cpu;
    let mut rng = Rng::new(39);
    let hopper = g.info().arch == "sm_90";
    let (pdl, setting) = (g.switch(Switch::Pdl), g.gemv_tma_setting());
    // Each shape with one ring (KB) and grid (blocks per multiprocessor): 16389 rows on one block
    // a multiprocessor are 15–16 tiles a block, four groups of the consumer warps.
    for &(n, k, ring, blocks) in &[
        (4096usize, 4096usize, 64usize, 2usize),
        (16389, 1288, 64, 1),
        (37, 11008, 32, 2),
        (4096, 3304, 32, 4),
        (8, 64, 64, 2),
        (13, 16384, 32, 2),
        (4101, 1280, 64, 2),
        (96, 588, 64, 2),
    ] {
        g.set_gemv_tma(ring, blocks);
        let tma = hopper && k % 8 == 0;
        let x: Vec<f32> = rng.vec(k, 2.0).iter().map(|v| v + 0.25).collect();
        let xr: Vec<f32> = x.iter().map(|&v| if tma { bf(v) } else { v }).collect();
        let scale = 1.0 / (k as f32).sqrt();
        let (w, w2) = (rng.vec_bf16(n * k, scale), rng.vec_bf16(n * k, scale));
        let (b, sc, o0) = (rng.vec(n, 0.5), rng.vec(n, 1.0), rng.vec(n, 1.0));
        let (wc, w2c) = (cpu.matrix_from_f32(&w, n, k).unwrap(), cpu.matrix_from_f32(&w2, n, k).unwrap());
        let (wg, w2g) = (g.matrix_from_f32(&w, n, k).unwrap(), g.matrix_from_f32(&w2, n, k).unwrap());
        let (bc, scc) = (cpu.vector(&b).unwrap(), cpu.vector(&sc).unwrap());
        let (bg, scg) = (g.vector(&b).unwrap(), g.vector(&sc).unwrap());
        let xg = upload(g, &x);
        let (xl, ol) = (Layout::rows(k, 0), Layout::rows(n, 0));
        let tol = 2e-5 * (k as f64).sqrt();
        // (bias and scale with GELU, residual) and plain.
        for (epi, residual) in [(true, true), (false, false)] {
            let (bias, act, s) =
                if epi { (Some(&bc), Activation::Gelu, Some(&scc)) } else { (None, Activation::None, None) };
            let mut want = o0.clone();
            cpu.linear(&xr, xl, 1, &wc, bias, act, s, residual, &mut want, ol).unwrap();
            let (bias, s) = if epi { (Some(&bg), Some(&scg)) } else { (None, None) };
            let run = |tma_on: bool, pdl_on: bool| {
                g.set_switch(Switch::GemvTma, tma_on);
                g.set_switch(Switch::Pdl, pdl_on);
                let mut og = if residual { upload(g, &o0) } else { poisoned(g, n) };
                g.linear(&xg, xl, 1, &wg, bias, act, s, residual, &mut og, ol).unwrap();
                g.read(&og, 0, n).unwrap()
            };
            let what = format!("TMA GEMV N {n} K {k} ring {ring} KB × {blocks} epilogue {epi} residual {residual}");
            let got = run(true, true);
            assert_close(&got, &want, tol, &what);
            assert_eq!(got, run(true, false), "{what}: programmatic and plain launches differ");
            if tma {
                assert_ne!(got, run(false, pdl), "{what}: the same bits as the FMA GEMV (did the TMA path run?)");
            }
        }
        // gate|up, and gate|up of the RMSNorm (x ⊙ nw rounded, then 1/rms on the sums).
        let nw = rng.vec(k, 1.0);
        let eps = 1e-5f32;
        let inv = 1.0 / ((x.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / k as f64 + eps as f64).sqrt());
        let xn: Vec<f32> = x
            .iter()
            .zip(&nw)
            .map(|(&v, &s)| if tma { bf(v * s) * inv as f32 } else { (v as f64 * s as f64 * inv) as f32 })
            .collect();
        let nwg = g.vector(&nw).unwrap();
        for norm in [false, true] {
            let mut want = vec![0.0; n];
            cpu.gate_up_silu(if norm { &xn } else { &xr }, 1, &wc, &w2c, &mut want).unwrap();
            let run = |tma_on: bool| {
                g.set_switch(Switch::GemvTma, tma_on);
                let mut og = poisoned(g, n);
                if norm {
                    let mut ng = poisoned(g, k);
                    g.rms_gate_up_silu(&xg, 1, k, (&nwg, eps), &mut ng, &wg, &w2g, &mut og).unwrap();
                } else {
                    g.gate_up_silu(&xg, 1, &wg, &w2g, &mut og).unwrap();
                }
                g.read(&og, 0, n).unwrap()
            };
            let what = format!("TMA gate|up N {n} K {k} ring {ring} KB × {blocks} norm {norm}");
            let got = run(true);
            assert_close(&got, &want, if norm { 1e-4 } else { tol }, &what);
            if tma {
                assert_ne!(got, run(false), "{what}: the same bits as the FMA GEMV (did the TMA path run?)");
            }
        }
    }
    g.set_switch(Switch::GemvTma, false);
    g.set_switch(Switch::Pdl, pdl);
    g.set_gemv_tma(setting.0, setting.1);
}

fn check_rms_fused(g: &Cuda, rng: &mut Rng, rows: usize, k: usize, f: usize, widths: [usize; 3]) {
    let cpu = Cpu;
    let x: Vec<f32> = rng.vec(rows * k, 2.0).iter().map(|v| v + 0.25).collect();
    let nw = rng.vec(k, 1.0);
    let eps = 1e-5;
    let (xg, nwg) = (upload(g, &x), g.vector(&nw).unwrap());
    // The CPU: the norm, then the products (inputs rounded to bf16 where the GPU takes the GEMM).
    let mut normed = vec![0.0; rows * k];
    cpu.rms_norm(&x, 0, rows, k, &nw, eps, &mut normed).unwrap();
    let nr: Vec<f32> = if rows > 8 { normed.iter().map(|&v| bf(v)).collect() } else { normed.clone() };
    let tol = 2e-5 * (k as f64).sqrt();

    let ws: Vec<Vec<f32>> = widths.iter().map(|&n| rng.vec_bf16(n * k, 1.0 / (k as f32).sqrt())).collect();
    let wc: Vec<_> = ws.iter().zip(widths).map(|(w, n)| cpu.matrix_from_f32(w, n, k).unwrap()).collect();
    let wg: Vec<_> = ws.iter().zip(widths).map(|(w, n)| g.matrix_from_f32(w, n, k).unwrap()).collect();
    let pos0 = 3;
    let ls = [Layout::rows(widths[0], 0), Layout::rows(widths[1], pos0), Layout::rows(widths[2], pos0)];
    let lens: Vec<usize> = widths.iter().zip(&ls).map(|(&n, l)| (l.offset / n + rows) * n).collect();
    let mut want: Vec<Vec<f32>> = lens.iter().map(|&l| rng.vec(l, 1.0)).collect();
    let mut got: Vec<CudaBuf> = want.iter().map(|w| upload(g, w)).collect();
    for (b, (&n, l)) in got.iter_mut().zip(widths.iter().zip(ls)) {
        g.write(b, l.offset, &vec![f32::NAN; rows * n]).unwrap();
    }
    let [w0, w1, w2] = &mut want[..] else { unreachable!() };
    cpu.linear3(&nr, Layout::rows(k, 0), rows, [&wc[0], &wc[1], &wc[2]], [(w0, ls[0]), (w1, ls[1]), (w2, ls[2])])
        .unwrap();
    let mut ng = poisoned(g, rows * k);
    let [g0, g1, g2] = &mut got[..] else { unreachable!() };
    g.rms_linear3(
        &xg,
        rows,
        k,
        (&nwg, eps),
        &mut ng,
        [&wg[0], &wg[1], &wg[2]],
        [(g0, ls[0]), (g1, ls[1]), (g2, ls[2])],
    )
    .unwrap();
    for (i, b) in got.iter().enumerate() {
        assert_close(
            &g.read(b, 0, lens[i]).unwrap(),
            &want[i],
            tol,
            &format!("rms_linear3 rows {rows} k {k} product {i}"),
        );
    }
    // Decode rows fold the norm into the GEMV, prefill rows write it as the GEMM's bf16 operand:
    // neither writes the f32 normed rows.
    let ngot = g.read(&ng, 0, rows * k).unwrap();
    assert!(ngot.iter().all(|v| v.is_nan()), "rms_linear3 rows {rows}: the fused path wrote the normed rows");

    let gw = rng.vec_bf16(f * k, 1.0 / (k as f32).sqrt());
    let uw = rng.vec_bf16(f * k, 1.0 / (k as f32).sqrt());
    let mut want = vec![0.0; rows * f];
    cpu.gate_up_silu(
        &nr,
        rows,
        &cpu.matrix_from_f32(&gw, f, k).unwrap(),
        &cpu.matrix_from_f32(&uw, f, k).unwrap(),
        &mut want,
    )
    .unwrap();
    let mut og = poisoned(g, rows * f);
    let (gg, ug) = (g.matrix_from_f32(&gw, f, k).unwrap(), g.matrix_from_f32(&uw, f, k).unwrap());
    g.rms_gate_up_silu(&xg, rows, k, (&nwg, eps), &mut ng, &gg, &ug, &mut og).unwrap();
    assert_close(&g.read(&og, 0, rows * f).unwrap(), &want, 1e-4, &format!("rms_gate_up_silu rows {rows} F {f} K {k}"));
}

/// LayerNorm written straight into the GEMM operand, then the product (the towers' qkv and fc1):
/// tower rows, a pruned width, K not a multiple of 8 (zero padded operand rows).
#[test]
fn layer_norm_linear_matches_cpu() {
    let g = gpu();
    let cpu = Cpu;
    let mut rng = Rng::new(34);
    for &(rows, k, n, act) in &[
        (261usize, 1024usize, 3072usize, Activation::None),
        (256, 144, 432, Activation::Gelu),
        (17, 588, 200, Activation::None),
        (3, 128, 64, Activation::Gelu),
    ] {
        let x: Vec<f32> = rng.vec(rows * k, 2.0).iter().map(|v| v + 0.25).collect();
        let (nw, nb) = (rng.vec(k, 1.0), rng.vec(k, 0.5));
        let w = rng.vec_bf16(n * k, 1.0 / (k as f32).sqrt());
        let bias = rng.vec(n, 0.5);
        let mut normed = vec![0.0; rows * k];
        cpu.layer_norm(&x, rows, k, &nw, &nb, 1e-6, &mut normed).unwrap();
        let nr: Vec<f32> = if rows > 8 { normed.iter().map(|&v| bf(v)).collect() } else { normed };
        let mut want = vec![0.0; rows * n];
        let wc = cpu.matrix_from_f32(&w, n, k).unwrap();
        cpu.linear(&nr, Layout::rows(k, 0), rows, &wc, Some(&bias), act, None, false, &mut want, Layout::rows(n, 0))
            .unwrap();
        let mut og = poisoned(g, rows * n);
        let mut ng = poisoned(g, rows * k);
        let (nwg, nbg, bg) = (g.vector(&nw).unwrap(), g.vector(&nb).unwrap(), g.vector(&bias).unwrap());
        let wg = g.matrix_from_f32(&w, n, k).unwrap();
        g.layer_norm_linear(
            &upload(g, &x),
            rows,
            k,
            (&nwg, &nbg, 1e-6),
            &mut ng,
            &wg,
            Some(&bg),
            act,
            &mut og,
            Layout::rows(n, 0),
        )
        .unwrap();
        let tol = 2e-5 * (k as f64).sqrt().max(1.0) + if rows > 8 { 1e-4 } else { 0.0 };
        assert_close(
            &g.read(&og, 0, rows * n).unwrap(),
            &want,
            tol,
            &format!("layer_norm_linear rows {rows} K {k} N {n} {act:?}"),
        );
    }
}

#[test]
fn norms_match_cpu() {
    let g = gpu();
    let mut rng = Rng::new(4);
    let cpu = Cpu;
    // The towers' and the LLM's widths, and widths past one batch of the kernels' loads.
    for &(rows, dim) in &[(261, 128), (256, 144), (3, 1024), (1, 4096), (7, 72), (4, 4168), (2, 5000)] {
        let x: Vec<f32> = rng.vec(rows * dim, 2.0).iter().map(|v| v + 0.3).collect();
        let (w, b) = (rng.vec(dim, 1.0), rng.vec(dim, 0.5));
        let mut want = vec![0.0; rows * dim];
        cpu.layer_norm(&x, rows, dim, &w, &b, 1e-6, &mut want).unwrap();
        let mut og = poisoned(g, rows * dim);
        g.layer_norm(&upload(g, &x), rows, dim, &g.vector(&w).unwrap(), &g.vector(&b).unwrap(), 1e-6, &mut og).unwrap();
        assert_close(&g.read(&og, 0, rows * dim).unwrap(), &want, 1e-5, &format!("layer_norm {rows}×{dim}"));

        let row0 = rows / 3;
        let n = rows - row0;
        let mut want = vec![0.0; n * dim];
        cpu.rms_norm(&x, row0, n, dim, &w, 1e-6, &mut want).unwrap();
        let mut og = poisoned(g, n * dim);
        g.rms_norm(&upload(g, &x), row0, n, dim, &g.vector(&w).unwrap(), 1e-6, &mut og).unwrap();
        assert_close(&g.read(&og, 0, n * dim).unwrap(), &want, 1e-5, &format!("rms_norm rows {row0}..{rows} ×{dim}"));
    }
}

#[test]
fn rope_matches_cpu() {
    let g = gpu();
    let mut rng = Rng::new(5);
    let cpu = Cpu;
    for &(total, row0, rows, heads, hd, pos0) in
        &[(30, 2, 20, 4, 32, 7), (300, 0, 278, 2, 128, 0), (400, 290, 1, 32, 128, 290), (10, 9, 1, 3, 32, 2047)]
    {
        let x = rng.vec(total * heads * hd, 1.0);
        let mut want = x.clone();
        cpu.rope(&mut want, row0, rows, heads, hd, pos0, 10000.0).unwrap();
        let mut xg = upload(g, &x);
        g.rope(&mut xg, row0, rows, heads, hd, pos0, 10000.0).unwrap();
        // Same table angles and no FMA contraction: bit-identical, untouched rows included.
        assert_bits(
            &g.read(&xg, 0, x.len()).unwrap(),
            &want,
            &format!("rope rows {row0}+{rows} heads {heads} hd {hd} pos {pos0}"),
        );
    }
}

/// `rope_qk` (queries and keys in one launch) against the CPU's two `rope` calls: different buffers
/// and row offsets, GQA, the head dims of OpenVLA-7B (128), 64, the tiny model (32) and odd pair
/// counts, positions in the thousands (the table grows past its first 1024 and 2048 positions).
/// Rows outside the rotated ranges are poisoned (NaN) and must come back with the same bits.
#[test]
fn rope_qk_matches_cpu() {
    let g = gpu();
    let mut rng = Rng::new(24);
    let cpu = Cpu;
    // (q buffer rows, q row0, k buffer rows, k row0, rows, heads, kv heads, head dim, pos0, theta)
    for &(nq, q0, nk, k0, rows, heads, kvh, hd, pos0, theta) in &[
        (1, 0, 4096, 3000, 1, 32, 32, 128, 3000, 10000.0), // OpenVLA-7B decode
        (300, 0, 300, 0, 280, 32, 32, 128, 0, 10000.0),    // its prefill
        (8, 2, 2100, 2047, 5, 32, 8, 128, 2047, 10000.0),  // GQA, across 2048 positions
        (278, 0, 290, 3, 278, 12, 4, 64, 3, 500000.0),
        (280, 0, 300, 0, 280, 4, 4, 32, 0, 10000.0), // the tiny model's prefill and decode
        (1, 0, 300, 287, 1, 4, 4, 32, 287, 10000.0),
        (9, 1, 5010, 4999, 7, 3, 1, 80, 4999, 10000.0),
        (4, 0, 6, 1, 3, 1, 3, 34, 1234, 10000.0), // 17 pairs, more kv heads than heads
        (3, 0, 3, 0, 3, 2, 0, 2, 9, 10000.0),     // no kv heads, one pair
    ] {
        let what = format!("rope_qk rows {rows} heads {heads}/{kvh} hd {hd} pos {pos0} q@{q0} k@{k0} theta {theta}");
        let (qw, kw) = (heads * hd, kvh * hd);
        let fill = |rng: &mut Rng, total: usize, row0: usize, width: usize| {
            let mut v = vec![f32::from_bits(NAN_BITS); total * width];
            v[row0 * width..(row0 + rows) * width].copy_from_slice(&rng.vec(rows * width, 2.0));
            v
        };
        let (q, k) = (fill(&mut rng, nq, q0, qw), fill(&mut rng, nk, k0, kw));
        let (mut wq, mut wk) = (q.clone(), k.clone());
        cpu.rope(&mut wq, q0, rows, heads, hd, pos0, theta).unwrap();
        cpu.rope(&mut wk, k0, rows, kvh, hd, pos0, theta).unwrap();
        let (mut qg, mut kg) = (upload(g, &q), upload(g, &k));
        g.rope_qk(&mut qg, q0, &mut kg, k0, rows, heads, kvh, hd, pos0, theta).unwrap();
        assert_bits(&g.read(&qg, 0, q.len()).unwrap(), &wq, &format!("{what} q"));
        assert_bits(&g.read(&kg, 0, k.len()).unwrap(), &wk, &format!("{what} k"));
    }
    // A buffer too short for the rows is refused, not overrun.
    let (mut qg, mut kg) = (poisoned(g, 2 * 64), poisoned(g, 2 * 64));
    assert!(g.rope_qk(&mut qg, 0, &mut kg, 1, 2, 1, 1, 64, 0, 10000.0).is_err());
}

/// The decoder layer's first half, norm + q|k|v + RoPE (`rms_qkv_rope`): decode rows rotate inside
/// the GEMV (each warp computes a rotation pair), and must agree with the CPU's two steps and with
/// the GPU's own unfused steps; other row counts take the two steps. Heads of OpenVLA-7B, of a
/// width-pruned layer at a position past the table's first 2048, GQA, 17 pairs per head, a ragged
/// K, the `_u8` GEMV, a few rows (the 8-row kernel), prefill rows. Cache rows outside the step's
/// positions must keep their bits.
#[test]
fn rms_qkv_rope_matches_cpu() {
    let g = gpu();
    let mut rng = Rng::new(34);
    let cpu = Cpu;
    // (rows, K, heads, kv heads, head dim, pos0, u8)
    for &(rows, k, heads, kvh, hd, pos0, u8) in &[
        (1usize, 4096usize, 32usize, 32usize, 128usize, 300usize, false),
        (1, 4096, 32, 32, 128, 281, true),
        (1, 4096, 10, 10, 128, 2047, false),
        (1, 203, 3, 1, 64, 5, false),
        (1, 256, 1, 3, 34, 1234, false),
        (1, 2312, 4, 2, 32, 40, true),
        (3, 264, 4, 4, 32, 17, false),
        (12, 128, 4, 4, 32, 0, false),
    ] {
        let what = format!("rms_qkv_rope rows {rows} K {k} heads {heads}/{kvh} hd {hd} pos {pos0} u8 {u8}");
        g.set_switch(Switch::GemvU8, u8);
        let (qw, kw) = (heads * hd, kvh * hd);
        let x: Vec<f32> = rng.vec(rows * k, 2.0).iter().map(|v| v + 0.25).collect();
        let nw = rng.vec(k, 1.0);
        let eps = 1e-5;
        let ws: Vec<Vec<f32>> = [qw, kw, kw].iter().map(|&n| rng.vec_bf16(n * k, 1.0 / (k as f32).sqrt())).collect();
        let wc: Vec<_> = ws.iter().zip([qw, kw, kw]).map(|(w, n)| cpu.matrix_from_f32(w, n, k).unwrap()).collect();
        let wg: Vec<_> = ws.iter().zip([qw, kw, kw]).map(|(w, n)| g.matrix_from_f32(w, n, k).unwrap()).collect();
        let ls = [Layout::rows(qw, 0), Layout::rows(kw, pos0), Layout::rows(kw, pos0)];
        let lens = [rows * qw, (pos0 + rows + 2) * kw, (pos0 + rows + 2) * kw];
        // Random outside the step's rows, NaN inside: what the products must write.
        let mut bufs: Vec<Vec<f32>> = lens.iter().map(|&l| rng.vec(l, 1.0)).collect();
        for (b, (l, w)) in bufs.iter_mut().zip(ls.iter().zip([qw, kw, kw])) {
            b[l.offset..l.offset + rows * w].fill(f32::NAN);
        }
        let spec = RopeSpec { heads, kv_heads: kvh, head_dim: hd, pos0, theta: 10000.0 };

        // The CPU's two steps (inputs rounded to bf16 where the GPU takes the GEMM).
        let mut want = bufs.clone();
        let mut normed = vec![0.0; rows * k];
        cpu.rms_norm(&x, 0, rows, k, &nw, eps, &mut normed).unwrap();
        if rows > 8 {
            normed.iter_mut().for_each(|v| *v = bf(*v));
        }
        let [w0, w1, w2] = &mut want[..] else { unreachable!() };
        cpu.linear3(
            &normed,
            Layout::rows(k, 0),
            rows,
            [&wc[0], &wc[1], &wc[2]],
            [(&mut *w0, ls[0]), (&mut *w1, ls[1]), (w2, ls[2])],
        )
        .unwrap();
        cpu.rope_qk(w0, 0, w1, pos0, rows, heads, kvh, hd, pos0, spec.theta).unwrap();

        let (xg, nwg) = (upload(g, &x), g.vector(&nw).unwrap());
        let run = |fused: bool| -> Vec<Vec<f32>> {
            let mut got: Vec<CudaBuf> = bufs.iter().map(|b| upload(g, b)).collect();
            let mut ng = poisoned(g, rows * k);
            let [g0, g1, g2] = &mut got[..] else { unreachable!() };
            let outs = [(&mut *g0, ls[0]), (&mut *g1, ls[1]), (&mut *g2, ls[2])];
            if fused {
                g.rms_qkv_rope(&xg, rows, k, (&nwg, eps), &mut ng, [&wg[0], &wg[1], &wg[2]], outs, spec).unwrap();
                let nrm = g.read(&ng, 0, rows * k).unwrap();
                assert!(nrm.iter().all(|v| v.is_nan()), "{what}: the fused path wrote the normed rows");
            } else {
                g.rms_linear3(&xg, rows, k, (&nwg, eps), &mut ng, [&wg[0], &wg[1], &wg[2]], outs).unwrap();
                g.rope_qk(g0, 0, g1, pos0, rows, heads, kvh, hd, pos0, spec.theta).unwrap();
            }
            got.iter().zip(lens).map(|(b, l)| g.read(b, 0, l).unwrap()).collect()
        };
        // The consecutive task order, then the balanced one (its own grid, warps looping over
        // several tasks at 32 heads; the q|k|v GEMV's default): the same bits.
        let qkv_bal = g.switch(Switch::QkvBalance);
        g.set_switch(Switch::QkvBalance, false);
        let (fused, steps) = (run(true), run(false));
        g.set_switch(Switch::QkvBalance, true);
        let balanced = run(true);
        g.set_switch(Switch::QkvBalance, qkv_bal);
        let tol = 2e-5 * (k as f64).sqrt();
        for (i, name) in ["q", "k", "v"].iter().enumerate() {
            let (l, w) = (ls[i], [qw, kw, kw][i]);
            let step = l.offset..l.offset + rows * w;
            assert_close(&fused[i][step.clone()], &want[i][step.clone()], tol, &format!("{what} {name} vs CPU"));
            assert_close(
                &fused[i][step.clone()],
                &steps[i][step.clone()],
                1e-6,
                &format!("{what} {name} vs the GPU's two steps"),
            );
            let keep = |v: &[f32]| -> Vec<f32> {
                v.iter().enumerate().filter(|(j, _)| !step.contains(j)).map(|(_, &x)| x).collect()
            };
            assert_bits(&keep(&fused[i]), &keep(&bufs[i]), &format!("{what} {name} outside the step's rows"));
            assert_bits(&balanced[i], &fused[i], &format!("{what} {name}, balanced task order vs consecutive"));
        }
    }
    g.set_switch(Switch::GemvU8, false);
    // Rows that are not whole heads are refused, not rotated across a head's end.
    let (xg, nwg) = (upload(g, &rng.vec(64, 1.0)), g.vector(&rng.vec(64, 1.0)).unwrap());
    let wg: Vec<_> = (0..3).map(|_| g.matrix_from_f32(&rng.vec_bf16(64 * 64, 0.1), 64, 64).unwrap()).collect();
    let mut bs: Vec<CudaBuf> = (0..3).map(|_| poisoned(g, 128)).collect();
    let mut ng = poisoned(g, 64);
    let [b0, b1, b2] = &mut bs[..] else { unreachable!() };
    let spec = RopeSpec { heads: 2, kv_heads: 2, head_dim: 32, pos0: 0, theta: 10000.0 };
    let outs = [(b0, Layout::cols(0, 128)), (b1, Layout::rows(64, 0)), (b2, Layout::rows(64, 0))];
    assert!(g.rms_qkv_rope(&xg, 1, 64, (&nwg, 1e-5), &mut ng, [&wg[0], &wg[1], &wg[2]], outs, spec).is_err());
}

/// The RoPE table grows outside graph recording only: inside the table a recorded `rope_qk`
/// replays to the eager result; past it, recording is refused with an error. Its own backend (own
/// stream), so no other test's launches land in the graph.
#[test]
fn rope_table_does_not_grow_while_recording() {
    gpu();
    let g = Cuda::new(0).unwrap();
    let mut rng = Rng::new(25);
    let (heads, kvh, hd, theta) = (4, 2, 64, 10000.0);
    let (q, k) = (rng.vec(heads * hd, 1.0), rng.vec(kvh * hd, 1.0));
    let (mut qg, mut kg) = (upload(&g, &q), upload(&g, &k));
    // Eager: the table now covers 1024 positions.
    g.rope_qk(&mut qg, 0, &mut kg, 0, 1, heads, kvh, hd, 10, theta).unwrap();
    assert!(g.graph_begin(0x0707).unwrap(), "graph recording is off (VLA_CUDA_GRAPHS): this test needs it on");
    let inside = g.rope_qk(&mut qg, 0, &mut kg, 0, 1, heads, kvh, hd, 1000, theta);
    let past = g.rope_qk(&mut qg, 0, &mut kg, 0, 1, heads, kvh, hd, 5000, theta);
    g.graph_end(0x0707).unwrap();
    inside.unwrap();
    let e = past.expect_err("the table grew while recording").to_string();
    assert!(e.contains("while recording"), "{e}");
    assert!(g.graph_replay(0x0707).unwrap());
    let (mut wq, mut wk) = (q.clone(), k.clone());
    for pos in [10, 1000] {
        Cpu.rope(&mut wq, 0, 1, heads, hd, pos, theta).unwrap();
        Cpu.rope(&mut wk, 0, 1, kvh, hd, pos, theta).unwrap();
    }
    assert_bits(&g.read(&qg, 0, q.len()).unwrap(), &wq, "recorded rope_qk q");
    assert_bits(&g.read(&kg, 0, k.len()).unwrap(), &wk, "recorded rope_qk k");
    // Outside recording it grows.
    g.rope_qk(&mut qg, 0, &mut kg, 0, 1, heads, kvh, hd, 5000, theta).unwrap();
}

/// `fork_join` (the vision towers' overlap): two chains of two tensor-core products on disjoint
/// buffers, eagerly (the second on the side stream after the first) and recorded as one graph
/// (both streams in it) replayed on fresh inputs with the outputs poisoned after recording: every
/// output matches the CPU. Its own backend, so no other test's launches land in the graph; a
/// second fresh backend refuses to make its side stream while recording.
#[test]
fn fork_join_matches_cpu_eager_and_recorded() {
    gpu();
    let g = Cuda::new(0).unwrap();
    let cpu = Cpu;
    let mut rng = Rng::new(35);
    // (rows, K, N, M) of each chain: DINOv2's and SigLIP's widths at their token counts.
    let shapes = [(261usize, 1024usize, 4096usize, 1024usize), (256, 1152, 1152, 4304)];
    let mats: Vec<_> = shapes
        .iter()
        .map(|&(_, k, n, m)| {
            let (w1, w2) = (rng.vec_bf16(n * k, 1.0 / (k as f32).sqrt()), rng.vec_bf16(m * n, 1.0 / (n as f32).sqrt()));
            (
                (g.matrix_from_f32(&w1, n, k).unwrap(), g.matrix_from_f32(&w2, m, n).unwrap()),
                (cpu.matrix_from_f32(&w1, n, k).unwrap(), cpu.matrix_from_f32(&w2, m, n).unwrap()),
            )
        })
        .collect();
    let mut xs: Vec<CudaBuf> = shapes.iter().map(|&(r, k, _, _)| poisoned(&g, r * k)).collect();
    let mut ys: Vec<CudaBuf> = shapes.iter().map(|&(r, _, n, _)| poisoned(&g, r * n)).collect();
    let mut zs: Vec<CudaBuf> = shapes.iter().map(|&(r, _, _, m)| poisoned(&g, r * m)).collect();
    let chain = |be: &Cuda, i: usize, x: &CudaBuf, y: &mut CudaBuf, z: &mut CudaBuf| -> vla_runtime::Result<()> {
        let ((w1, w2), _) = &mats[i];
        let (r, k, n, m) = shapes[i];
        be.linear(x, Layout::rows(k, 0), r, w1, None, Activation::None, None, false, y, Layout::rows(n, 0))?;
        be.linear(y, Layout::rows(n, 0), r, w2, None, Activation::None, None, false, z, Layout::rows(m, 0))
    };
    let run = |g: &Cuda, xs: &[CudaBuf], ys: &mut [CudaBuf], zs: &mut [CudaBuf]| {
        let ([y0, y1], [z0, z1]) = (ys, zs) else { unreachable!() };
        g.fork_join(&mut |be| chain(be, 0, &xs[0], y0, z0), &mut |be| chain(be, 1, &xs[1], y1, z1))
    };
    // Fresh inputs, the outputs poisoned; then `go`; then every output against the CPU.
    type Go<'a> = &'a mut dyn FnMut(&mut [CudaBuf], &mut [CudaBuf], &mut [CudaBuf]);
    let mut check = |what: &str, xs: &mut [CudaBuf], ys: &mut [CudaBuf], zs: &mut [CudaBuf], go: Go| {
        let inputs: Vec<Vec<f32>> = shapes.iter().map(|&(r, k, _, _)| rng.vec(r * k, 1.0)).collect();
        for (b, x) in xs.iter_mut().zip(&inputs) {
            g.write(b, 0, x).unwrap();
        }
        go(xs, ys, zs);
        for (i, &(r, k, n, m)) in shapes.iter().enumerate() {
            let (_, (w1, w2)) = &mats[i];
            let xr: Vec<f32> = inputs[i].iter().map(|&v| bf(v)).collect();
            let mut want_y = vec![0.0; r * n];
            cpu.linear(
                &xr,
                Layout::rows(k, 0),
                r,
                w1,
                None,
                Activation::None,
                None,
                false,
                &mut want_y,
                Layout::rows(n, 0),
            )
            .unwrap();
            let got_y = g.read(&ys[i], 0, r * n).unwrap();
            assert_close(
                &got_y,
                &want_y,
                2e-5 * (k as f64).sqrt(),
                &format!("fork_join {what} chain {i} first product"),
            );
            // The second product against the CPU on the GPU's own first output (rounded as its operand).
            let yr: Vec<f32> = got_y.iter().map(|&v| bf(v)).collect();
            let mut want_z = vec![0.0; r * m];
            cpu.linear(
                &yr,
                Layout::rows(n, 0),
                r,
                w2,
                None,
                Activation::None,
                None,
                false,
                &mut want_z,
                Layout::rows(m, 0),
            )
            .unwrap();
            assert_close(
                &g.read(&zs[i], 0, r * m).unwrap(),
                &want_z,
                2e-5 * (n as f64).sqrt(),
                &format!("fork_join {what} chain {i} second product"),
            );
        }
    };
    check("eager", &mut xs, &mut ys, &mut zs, &mut |xs, ys, zs| run(&g, xs, ys, zs).unwrap());
    assert!(g.graph_begin(0x0f0f).unwrap(), "graph recording is off (VLA_CUDA_GRAPHS): this test needs it on");
    let recorded = run(&g, &xs, &mut ys, &mut zs);
    g.graph_end(0x0f0f).unwrap();
    recorded.unwrap();
    check("recorded", &mut xs, &mut ys, &mut zs, &mut |_, ys, zs| {
        for b in ys.iter_mut().chain(zs.iter_mut()) {
            g.fill_bits(b, NAN_BITS).unwrap();
        }
        assert!(g.graph_replay(0x0f0f).unwrap());
    });

    let fresh = Cuda::new(0).unwrap();
    assert!(fresh.graph_begin(0x0f10).unwrap());
    let e = fresh
        .fork_join(&mut |_| Ok(()), &mut |_| Ok(()))
        .expect_err("a side stream was made while recording")
        .to_string();
    let _ = fresh.graph_end(0x0f10);
    assert!(e.contains("outside graph recording"), "{e}");
}

/// One decode layer's weights and KV cache on a backend (`decode_chain`).
struct ChainLayer<B: Backend> {
    norm1: B::Vector,
    norm2: B::Vector,
    m: Vec<B::Mat>, // q, k, v, o, gate, up, down
    kc: B::Buf,
    vc: B::Buf,
}

/// (d, heads, kv heads, head dim, MLP, cache rows) of the chain.
const CHAIN: (usize, usize, usize, usize, usize, usize) = (512, 4, 2, 128, 1380, 64);

/// One chain layer's host values: input norm, post norm, the seven matrices, K and V cache rows.
type ChainSeed = (Vec<f32>, Vec<f32>, Vec<Vec<f32>>, Vec<f32>, Vec<f32>);

/// One way of running the chain's decode steps on the GPU layers, state and outputs.
type ChainRun<'a> = dyn FnMut(&mut Vec<ChainLayer<Cuda>>, &mut CudaBuf, &mut [CudaBuf; 5]) + 'a;

fn chain_layers<B: Backend>(be: &B, seed: &[ChainSeed]) -> Vec<ChainLayer<B>> {
    let (d, heads, kvh, hd, f, _) = CHAIN;
    let shapes = [(heads * hd, d), (kvh * hd, d), (kvh * hd, d), (d, heads * hd), (f, d), (f, d), (d, f)];
    seed.iter()
        .map(|(n1, n2, ms, kc, vc)| {
            let mut kb = be.alloc(kc.len()).unwrap();
            be.write(&mut kb, 0, kc).unwrap();
            let mut vb = be.alloc(vc.len()).unwrap();
            be.write(&mut vb, 0, vc).unwrap();
            ChainLayer {
                norm1: be.vector(n1).unwrap(),
                norm2: be.vector(n2).unwrap(),
                m: ms.iter().zip(shapes).map(|(w, (r, c))| be.matrix_from_f32(w, r, c).unwrap()).collect(),
                kc: kb,
                vc: vb,
            }
        })
        .collect()
}

/// Decode steps at positions `pos0..pos0 + steps` through every layer, as model/llama.rs runs a
/// layer (norm + q|k|v + RoPE, attention, o + residual, norm + gate|up, down + residual), on `h`;
/// with `fuse_next`, each layer's rest and the next layer's norm + q|k|v + RoPE in one call
/// (`attn_out_mlp_qkv`), as the model's forward does.
fn decode_chain<B: Backend>(
    be: &B,
    layers: &mut [ChainLayer<B>],
    h: &mut B::Buf,
    scratch: &mut [B::Buf; 5],
    pos0: usize,
    steps: usize,
    fuse_next: bool,
) {
    let (d, heads, kvh, hd, f, _) = CHAIN;
    let (qw, kw) = (heads * hd, kvh * hd);
    let [a, q, o, mlp, q_next] = scratch;
    for pos in pos0..pos0 + steps {
        let rope = RopeSpec { heads, kv_heads: kvh, head_dim: hd, pos0: pos, theta: 10000.0 };
        let mut qkv_done = false;
        for i in 0..layers.len() {
            let (cur, rest) = layers.split_at_mut(i + 1);
            let l = &mut cur[i];
            if !qkv_done {
                let outs = [
                    (&mut *q, Layout::rows(qw, 0)),
                    (&mut l.kc, Layout::rows(kw, pos)),
                    (&mut l.vc, Layout::rows(kw, pos)),
                ];
                be.rms_qkv_rope(h, 1, d, (&l.norm1, 1e-5), a, [&l.m[0], &l.m[1], &l.m[2]], outs, rope).unwrap();
            }
            let shape = AttentionShape {
                q_rows: 1,
                kv_rows: pos + 1,
                num_heads: heads,
                num_kv_heads: kvh,
                head_dim: hd,
                causal_offset: Some(pos),
                scale: 1.0 / (hd as f32).sqrt(),
                kv_ready: pos,
            };
            let mlp_ws = [&l.m[4], &l.m[5], &l.m[6]];
            // The next layer's q|k|v with this layer's rest, into the other q (as the model's
            // state does: a fused launch reads this layer's q and writes the next one's).
            qkv_done = fuse_next && !rest.is_empty();
            let next = rest.first_mut().filter(|_| qkv_done).map(|n| NextQkv {
                norm: (&n.norm1, 1e-5),
                ws: [&n.m[0], &n.m[1], &n.m[2]],
                outs: [
                    (&mut *q_next, Layout::rows(qw, 0)),
                    (&mut n.kc, Layout::rows(kw, pos)),
                    (&mut n.vc, Layout::rows(kw, pos)),
                ],
                rope,
            });
            let (dims, norm2) = ((qw, d, f), (&l.norm2, 1e-5));
            if be.fuses_attention(1) {
                // The attention inside the layer's launch, as the model runs it.
                let att = AttnInputs {
                    q: (&*q, Layout::rows(qw, 0)),
                    k: (&l.kc, Layout::rows(kw, 0)),
                    v: (&l.vc, Layout::rows(kw, 0)),
                    shape,
                };
                be.attention_out_mlp(att, o, 1, dims, &l.m[3], norm2, a, mlp_ws, mlp, h, next).unwrap();
            } else {
                be.attention(q, Layout::rows(qw, 0), &l.kc, Layout::rows(kw, 0), &l.vc, Layout::rows(kw, 0), shape, o)
                    .unwrap();
                match next {
                    Some(n) => be.attn_out_mlp_qkv(o, 1, dims, &l.m[3], norm2, a, mlp_ws, mlp, h, n).unwrap(),
                    None => be.attn_out_mlp(o, 1, dims, &l.m[3], norm2, a, mlp_ws, mlp, h).unwrap(),
                }
            }
            if qkv_done {
                std::mem::swap(q, q_next);
            }
        }
    }
}

/// The chain tests' case: three layers of random weights and cache rows, a starting h, and the
/// CPU's h and KV cache after the decode steps.
struct ChainCase {
    seed: Vec<ChainSeed>,
    h0: Vec<f32>,
    cpu: (Vec<f32>, Vec<f32>),
}

/// (first position, decode steps) of the chain tests.
const CHAIN_STEPS: (usize, usize) = (37, 3);

impl ChainCase {
    fn new(rng: &mut Rng) -> ChainCase {
        let (d, heads, kvh, hd, f, rows) = CHAIN;
        let (pos0, steps) = CHAIN_STEPS;
        let shapes = [(heads * hd, d), (kvh * hd, d), (kvh * hd, d), (d, heads * hd), (f, d), (f, d), (d, f)];
        let seed: Vec<_> = (0..3)
            .map(|_| {
                let ms: Vec<Vec<f32>> =
                    shapes.iter().map(|&(r, c)| rng.vec_bf16(r * c, 1.0 / (c as f32).sqrt())).collect();
                (rng.vec(d, 1.0), rng.vec(d, 1.0), ms, rng.vec(rows * kvh * hd, 1.0), rng.vec(rows * kvh * hd, 1.0))
            })
            .collect();
        let h0: Vec<f32> = rng.vec(d, 2.0).iter().map(|v| v + 0.25).collect();
        let cpu = Cpu;
        let mut cl = chain_layers(&cpu, &seed);
        let mut ch = h0.clone();
        let mut cs = Self::widths().map(|w| vec![0.0f32; w]);
        decode_chain(&cpu, &mut cl, &mut ch, &mut cs, pos0, steps, false);
        let ckv: Vec<f32> = cl.iter().flat_map(|l| [l.kc.clone(), l.vc.clone()].concat()).collect();
        ChainCase { seed, h0, cpu: (ch, ckv) }
    }

    /// The scratch rows `decode_chain` takes: input to q|k|v, q, attention output, MLP, and the
    /// next layer's q where one call reads q and writes the next (then the two swap).
    fn widths() -> [usize; 5] {
        let (d, heads, _, hd, f, _) = CHAIN;
        [d, heads * hd, heads * hd, f, heads * hd]
    }

    /// The layers, h and poisoned scratch on the GPU.
    fn on_gpu(&self, g: &Cuda) -> (Vec<ChainLayer<Cuda>>, CudaBuf, [CudaBuf; 5]) {
        (chain_layers(g, &self.seed), upload(g, &self.h0), Self::widths().map(|w| poisoned(g, w)))
    }

    /// Runs `go` from the same starting state (h and the cache rows the steps write) and reads
    /// back h and every layer's cache.
    fn run(
        &self,
        g: &Cuda,
        gl: &mut Vec<ChainLayer<Cuda>>,
        gh: &mut CudaBuf,
        gs: &mut [CudaBuf; 5],
        go: &mut ChainRun,
    ) -> (Vec<f32>, Vec<f32>) {
        let (d, _, kvh, hd, _, rows) = CHAIN;
        g.write(gh, 0, &self.h0).unwrap();
        for (l, (_, _, _, kc, vc)) in gl.iter_mut().zip(&self.seed) {
            g.write(&mut l.kc, 0, kc).unwrap();
            g.write(&mut l.vc, 0, vc).unwrap();
        }
        go(gl, gh, gs);
        let kv: Vec<f32> = gl
            .iter()
            .flat_map(|l| {
                [g.read(&l.kc, 0, rows * kvh * hd).unwrap(), g.read(&l.vc, 0, rows * kvh * hd).unwrap()].concat()
            })
            .collect();
        (g.read(gh, 0, d).unwrap(), kv)
    }

    /// The chain tests' decode steps (the next layer's q|k|v fused where the chain takes it), eagerly
    /// or, with `graph`, recorded under that key and replayed.
    fn steps(
        &self,
        g: &Cuda,
        gl: &mut Vec<ChainLayer<Cuda>>,
        gh: &mut CudaBuf,
        gs: &mut [CudaBuf; 5],
        graph: Option<u64>,
    ) -> (Vec<f32>, Vec<f32>) {
        let (pos0, steps) = CHAIN_STEPS;
        self.run(g, gl, gh, gs, &mut |gl, gh, gs| match graph {
            Some(key) => {
                assert!(g.graph_begin(key).unwrap(), "graph recording is off (VLA_CUDA_GRAPHS): this test needs it on");
                decode_chain(g, gl, gh, gs, pos0, steps, true);
                g.graph_end(key).unwrap();
                assert!(g.graph_replay(key).unwrap());
            }
            None => decode_chain(g, gl, gh, gs, pos0, steps, true),
        })
    }
}

/// A path whose bits must not change across settings: the first result goes through `check`
/// (against the CPU) and is kept; every later one must equal it bit for bit.
fn same_bits_as_first(
    first: &mut Option<(Vec<f32>, Vec<f32>)>,
    got: (Vec<f32>, Vec<f32>),
    what: &str,
    check: impl FnOnce(&(Vec<f32>, Vec<f32>)),
) {
    match first {
        None => {
            check(&got);
            *first = Some(got);
        }
        Some(f) => {
            assert_bits(&got.0, &f.0, &format!("{what} h"));
            assert_bits(&got.1, &f.1, &format!("{what} KV cache"));
        }
    }
}

/// Programmatic dependent launch (`Switch::Pdl`, Hopper) changes only when a kernel may start, never
/// what it computes: three decode steps through three layers give the same bits with it off and
/// on, eagerly and recorded as a graph, and match the CPU. A kernel that read its predecessor's
/// output before `pdl_wait` would read stale values and break the bit equality.
#[test]
fn pdl_decode_chain_matches_plain_and_cpu() {
    gpu();
    let g = Cuda::new(0).unwrap();
    let case = ChainCase::new(&mut Rng::new(36));
    let (pos0, steps) = CHAIN_STEPS;
    let (mut gl, mut gh, mut gs) = case.on_gpu(&g);
    g.set_switch(Switch::Pdl, false);
    g.set_switch(Switch::DecodeChain, false);
    let plain =
        case.run(&g, &mut gl, &mut gh, &mut gs, &mut |gl, gh, gs| decode_chain(&g, gl, gh, gs, pos0, steps, true));
    assert_close(&plain.0, &case.cpu.0, 1e-4, "decode chain, plain launches vs CPU");
    assert_close(&plain.1, &case.cpu.1, 1e-4, "decode chain KV cache, plain launches vs CPU");
    // o, gate|up and down in one launch (`gemv_chain_r1`): the same bits as three, with the grid
    // the GPU holds and with 7 blocks, each then taking several tasks of every phase. And with the
    // next layer's norm + q|k|v + RoPE as a fourth phase (`gemv_chain_qkv_r1`), off
    // (`Switch::ChainQkv` off: its own launch) and on; each in the consecutive and the balanced
    // task order (`Switch::GemvBalance`, also the q|k|v GEMV's); each with the weights prefetched
    // into L2 (ring depth 0) and streamed through shared memory 4 and 8 pieces ahead
    // (`gemv_ring_*`), whose lanes then cross every phase boundary with copies in flight; and the
    // L2-prefetching chain in 32-warp blocks (`Switch::ChainWide`, `gemv_chain_*_w`).
    g.set_switch(Switch::DecodeChain, true);
    let balance_rules = [Switch::GemvBalance, Switch::QkvBalance, Switch::ChainBalanceRounds];
    let balance_set = balance_rules.map(|s| g.switch(s));
    let wide_set = g.switch(Switch::ChainWide);
    for (ring, wide) in [(0, false), (0, true), (4, false), (8, false)] {
        g.set_chain_ring(ring);
        g.set_switch(Switch::ChainWide, wide);
        assert_eq!(g.chain_ring(), ring);
        for balanced in [false, true] {
            // Consecutive: every balancing rule off (the defaults' rules for the q|k|v GEMV and
            // the chain among them).
            g.set_switch(Switch::GemvBalance, balanced);
            g.set_switch(Switch::QkvBalance, balanced);
            g.set_switch(Switch::ChainBalanceRounds, balanced);
            for qkv in [false, true] {
                g.set_switch(Switch::ChainQkv, qkv);
                for blocks in [0, 7] {
                    g.set_chain_grid(blocks);
                    let one = case.run(&g, &mut gl, &mut gh, &mut gs, &mut |gl, gh, gs| {
                        decode_chain(&g, gl, gh, gs, pos0, steps, true)
                    });
                    let what = format!(
                        "one launch ({blocks} blocks, 0: occupancy; next q|k|v in it: {qkv}; balanced: {balanced}; ring depth {ring}; 32-warp blocks: {wide}) vs three"
                    );
                    assert_bits(&one.0, &plain.0, &format!("decode chain h, {what}"));
                    assert_bits(&one.1, &plain.1, &format!("decode chain KV cache, {what}"));
                }
            }
        }
    }
    for (s, on) in balance_rules.into_iter().zip(balance_set) {
        g.set_switch(s, on);
    }
    g.set_chain_grid(0);
    g.set_switch(Switch::Pdl, true);
    for (ring, qkv, wide) in
        [(0, false, false), (0, false, true), (0, true, true), (8, false, false), (8, true, false), (4, true, false)]
    {
        g.set_chain_ring(ring);
        g.set_switch(Switch::ChainQkv, qkv);
        g.set_switch(Switch::ChainWide, wide);
        let how = format!("ring depth {ring}, next q|k|v in the chain: {qkv}, 32-warp blocks: {wide}");
        let early =
            case.run(&g, &mut gl, &mut gh, &mut gs, &mut |gl, gh, gs| decode_chain(&g, gl, gh, gs, pos0, steps, true));
        assert_bits(&early.0, &plain.0, &format!("decode chain h, programmatic launches vs plain ({how})"));
        assert_bits(&early.1, &plain.1, &format!("decode chain KV cache, programmatic launches vs plain ({how})"));
        // The attention's cached rows loaded after its wait instead of before (`Switch::AttnEarlyKv`).
        g.set_switch(Switch::AttnEarlyKv, false);
        let late =
            case.run(&g, &mut gl, &mut gh, &mut gs, &mut |gl, gh, gs| decode_chain(&g, gl, gh, gs, pos0, steps, true));
        g.set_switch(Switch::AttnEarlyKv, true);
        assert_bits(
            &late.0,
            &plain.0,
            &format!("decode chain h, programmatic launches, cached rows after the wait vs plain ({how})"),
        );
        let key = 0x0d0d + ring as u64 + 16 * u64::from(qkv) + 32 * u64::from(wide);
        let recorded = case.run(&g, &mut gl, &mut gh, &mut gs, &mut |gl, gh, gs| {
            assert!(g.graph_begin(key).unwrap(), "graph recording is off (VLA_CUDA_GRAPHS): this test needs it on");
            decode_chain(&g, gl, gh, gs, pos0, steps, true);
            g.graph_end(key).unwrap();
            // Recording ran nothing: the replay starts from the state `run` just wrote.
            assert!(g.graph_replay(key).unwrap());
        });
        assert_bits(&recorded.0, &plain.0, &format!("decode chain h, programmatic launches recorded vs plain ({how})"));
        assert_bits(
            &recorded.1,
            &plain.1,
            &format!("decode chain KV cache, programmatic launches recorded vs plain ({how})"),
        );
    }
    g.set_chain_ring(0);
    g.set_switch(Switch::ChainQkv, false);
    g.set_switch(Switch::ChainWide, wide_set);
}

/// The decode chain on tensor cores (`Switch::ChainMma`, `gemv_mma_*`): x rounded to bf16, so
/// not the one-row chain's bits, but within bf16 rounding of the CPU's f32 steps, on the change
/// in h (what the layers added) and on the KV cache. Within the path the bits do not depend on the
/// ring depth (4 and 8 with 8 warps a block, 16 with 4), the grid (every block's share of each
/// phase), programmatic launches or a graph; with the next layer's q|k|v in the chain they are its
/// own too (that phase on tensor cores).
#[test]
fn mma_decode_chain_matches_cpu() {
    gpu();
    let g = Cuda::new(0).unwrap();
    let case = ChainCase::new(&mut Rng::new(38));
    let (mut gl, mut gh, mut gs) = case.on_gpu(&g);
    let delta = |h: &[f32]| -> Vec<f32> { h.iter().zip(&case.h0).map(|(a, b)| a - b).collect() };
    let cpu_delta = delta(&case.cpu.0);
    g.set_switch(Switch::DecodeChain, true);
    g.set_switch(Switch::Pdl, false);
    g.set_switch(Switch::ChainMma, false);
    let one_row = case.steps(&g, &mut gl, &mut gh, &mut gs, None);
    g.set_switch(Switch::ChainMma, true);
    for qkv in [false, true] {
        g.set_switch(Switch::ChainQkv, qkv);
        let mut first: Option<(Vec<f32>, Vec<f32>)> = None;
        for (ring, blocks, pdl, graph) in [
            (0, 0, false, false),
            (4, 0, false, false),
            (0, 7, false, false),
            (4, 7, false, false),
            (16, 0, false, false),
            (16, 7, false, false),
            (0, 0, true, false),
            (4, 0, true, true),
            (16, 0, true, true),
        ] {
            g.set_chain_ring(ring);
            g.set_chain_grid(blocks);
            g.set_switch(Switch::Pdl, pdl);
            let how = format!("ring depth {ring} (0: 8), {blocks} blocks (0: occupancy), q|k|v in the chain: {qkv}, programmatic: {pdl}, graph: {graph}");
            let key = 0x0e0e + ring as u64 + 16 * u64::from(qkv);
            let got = case.steps(&g, &mut gl, &mut gh, &mut gs, graph.then_some(key));
            same_bits_as_first(&mut first, got, &format!("tensor-core chain ({how})"), |got| {
                assert_close(
                    &delta(&got.0),
                    &cpu_delta,
                    6e-3,
                    &format!("tensor-core chain, change in h vs CPU ({how})"),
                );
                assert_close(&got.1, &case.cpu.1, 6e-3, &format!("tensor-core chain, KV cache vs CPU ({how})"));
                assert_ne!(
                    got.0, one_row.0,
                    "the tensor-core chain gave the one-row chain's bits: did it run? ({how})"
                );
            });
        }
    }
    g.set_switch(Switch::ChainMma, false);
    g.set_switch(Switch::ChainQkv, false);
    g.set_switch(Switch::Pdl, true);
    g.set_chain_ring(0);
    g.set_chain_grid(0);
}

/// The decode chain on the TMA GEMV (`Switch::ChainTma`, `gemv_tma_chain_*`; Hopper only,
/// elsewhere the switch changes nothing and this checks the one-row chain): x rounded to bf16, so
/// within bf16 rounding of the CPU's f32 steps, on the change in h and on the KV cache. Grids: the
/// occupancy's (most blocks with no tile of a 512-row phase), 7 blocks (groups of 4, 4 and 1 tiles,
/// so stages of one and of four K steps; gate|up's odd last tile, two) and 200. At one grid the
/// bits do not depend on the ring (32 or 64 KB), programmatic launches or a graph; across grids
/// they may (each block's groups set the order of the sums).
#[test]
fn tma_decode_chain_matches_cpu() {
    gpu();
    let g = Cuda::new(0).unwrap();
    let hopper = g.info().arch == "sm_90";
    let case = ChainCase::new(&mut Rng::new(40));
    let (mut gl, mut gh, mut gs) = case.on_gpu(&g);
    let delta = |h: &[f32]| -> Vec<f32> { h.iter().zip(&case.h0).map(|(a, b)| a - b).collect() };
    let cpu_delta = delta(&case.cpu.0);
    let setting = g.gemv_tma_setting();
    g.set_switch(Switch::DecodeChain, true);
    g.set_switch(Switch::Pdl, false);
    g.set_switch(Switch::ChainTma, false);
    let one_row = case.steps(&g, &mut gl, &mut gh, &mut gs, None);
    g.set_switch(Switch::ChainTma, true);
    for blocks in [0, 7, 200] {
        g.set_chain_grid(blocks);
        let mut first: Option<(Vec<f32>, Vec<f32>)> = None;
        for (ring, pdl, graph) in [(64, false, false), (32, false, false), (64, true, false), (64, true, true)] {
            g.set_gemv_tma(ring, 2);
            g.set_switch(Switch::Pdl, pdl);
            let how = format!("{blocks} blocks (0: occupancy), ring {ring} KB, programmatic: {pdl}, graph: {graph}");
            let key = 0x0c0c + blocks as u64 + 1024 * u64::from(ring == 32);
            let got = case.steps(&g, &mut gl, &mut gh, &mut gs, graph.then_some(key));
            same_bits_as_first(&mut first, got, &format!("TMA chain ({how})"), |got| {
                assert_close(&delta(&got.0), &cpu_delta, 6e-3, &format!("TMA chain, change in h vs CPU ({how})"));
                assert_close(&got.1, &case.cpu.1, 6e-3, &format!("TMA chain, KV cache vs CPU ({how})"));
                if hopper {
                    assert_ne!(got.0, one_row.0, "the TMA chain gave the one-row chain's bits: did it run? ({how})");
                }
            });
        }
    }
    g.set_switch(Switch::ChainTma, false);
    g.set_switch(Switch::Pdl, true);
    g.set_gemv_tma(setting.0, setting.1);
    g.set_chain_grid(0);
}

/// The decode attention as the TMA chain's first phase (`Switch::ChainTmaAttn`,
/// `gemv_tma_chain_attn_*`; Hopper only, elsewhere the switch changes nothing): it runs the
/// attention kernel's body with the same splits, so at each grid (the occupancy's, 7 blocks, each
/// then walking many (head, split) tasks, and 200) the steps must give the bits of the TMA chain
/// after a separate attention launch, eagerly, with programmatic launches and as a graph.
#[test]
fn tma_chain_attention_matches_unfused() {
    gpu();
    let g = Cuda::new(0).unwrap();
    let hopper = g.info().arch == "sm_90";
    let case = ChainCase::new(&mut Rng::new(41));
    let (mut gl, mut gh, mut gs) = case.on_gpu(&g);
    let setting = g.gemv_tma_setting();
    g.set_switch(Switch::DecodeChain, true);
    g.set_switch(Switch::ChainTma, true);
    // The chain's attention phase sums as the ticket kernels do (4 warps × 8 keys), not as the
    // cluster kernel (8 warps): the separate launch to compare with is the ticket kernel's.
    g.set_switch(Switch::AttnCluster, false);
    for blocks in [0, 7, 200] {
        g.set_chain_grid(blocks);
        for ring in [64, 32] {
            g.set_gemv_tma(ring, 2);
            g.set_switch(Switch::Pdl, false);
            g.set_switch(Switch::ChainTmaAttn, false);
            let apart = case.steps(&g, &mut gl, &mut gh, &mut gs, None);
            assert_close(&apart.0, &case.cpu.0, 6e-3, &format!("TMA chain vs CPU ({blocks} blocks, ring {ring} KB)"));
            g.set_switch(Switch::ChainTmaAttn, true);
            assert_eq!(g.fuses_attention(1), hopper);
            for (pdl, graph) in [(false, false), (true, false), (true, true)] {
                g.set_switch(Switch::Pdl, pdl);
                let how =
                    format!("{blocks} blocks (0: occupancy), ring {ring} KB, programmatic: {pdl}, graph: {graph}");
                let key = 0x0d0d + blocks as u64 + 1024 * u64::from(ring == 32);
                let before = g.fused_attention_layers();
                let got = case.steps(&g, &mut gl, &mut gh, &mut gs, graph.then_some(key));
                // Every layer of every step took the fused launch (recorded once into a graph).
                let layers = if hopper { 3 * CHAIN_STEPS.1 } else { 0 };
                assert_eq!(g.fused_attention_layers() - before, layers, "fused attention launches ({how})");
                assert_bits(&got.0, &apart.0, &format!("attention in the TMA chain, h ({how})"));
                assert_bits(&got.1, &apart.1, &format!("attention in the TMA chain, KV cache ({how})"));
            }
        }
    }
    g.set_switch(Switch::ChainTma, false);
    g.set_switch(Switch::ChainTmaAttn, false);
    g.set_switch(Switch::Pdl, true);
    g.set_gemv_tma(setting.0, setting.1);
    g.set_chain_grid(0);
}

/// The decode attention as the one-row chain's first phase (`Switch::ChainAttn`,
/// `gemv_chain_attn_r1`): every layer of every step takes the fused launch, the steps match the
/// CPU within the one-row chain's tolerance, and the bits do not depend on the grid (the
/// occupancy's, 7 blocks, each walking many (head, split) tasks and rows), programmatic launches
/// or a graph. Its attention sums in another order than the stand-alone kernel's, so its bits are
/// its own. With the next layer's q|k|v as the launch's last phase too (`Switch::ChainQkv`), the
/// bits are the same, and every layer but the last takes that launch.
#[test]
fn chain_attention_matches_cpu() {
    gpu();
    let g = Cuda::new(0).unwrap();
    let case = ChainCase::new(&mut Rng::new(42));
    let (mut gl, mut gh, mut gs) = case.on_gpu(&g);
    g.set_switch(Switch::DecodeChain, true);
    g.set_switch(Switch::ChainAttn, true);
    g.set_switch(Switch::GemvU8, false);
    assert!(g.fuses_attention(1));
    let wide_set = g.switch(Switch::ChainWide);
    // In 8-warp blocks and in the wide chain's 32-warp ones (`Switch::ChainWide`, `_w`), whose four
    // 8-warp groups each run their own attention tasks: the same bits at every grid and launch.
    let mut first: Option<(Vec<f32>, Vec<f32>)> = None;
    for wide in [false, true] {
        g.set_switch(Switch::ChainWide, wide);
        // With `Switch::ChainQkv` the next layer's q|k|v is the launch's last phase (a whole layer a
        // launch, `gemv_chain_qkv_attn_r1`): the bits of its own launch (`gemv3_r1_rn`).
        for qkv in [false, true] {
            g.set_switch(Switch::ChainQkv, qkv);
            for blocks in [0, 7] {
                g.set_chain_grid(blocks);
                for (pdl, graph) in [(false, false), (true, false), (true, true)] {
                    g.set_switch(Switch::Pdl, pdl);
                    let how = format!("{blocks} blocks (0: occupancy), programmatic: {pdl}, graph: {graph}, next q|k|v in the launch: {qkv}, 32-warp blocks: {wide}");
                    let (before, layers_before) = (g.fused_attention_layers(), g.fused_layer_launches());
                    let key = 0x0e0e + blocks as u64 + 16 * u64::from(qkv) + 32 * u64::from(wide);
                    let got = case.steps(&g, &mut gl, &mut gh, &mut gs, graph.then_some(key));
                    let steps = CHAIN_STEPS.1;
                    assert_eq!(g.fused_attention_layers() - before, 3 * steps, "fused attention launches ({how})");
                    let whole = if qkv { 2 * steps } else { 0 };
                    assert_eq!(g.fused_layer_launches() - layers_before, whole, "whole-layer launches ({how})");
                    same_bits_as_first(&mut first, got, &format!("attention in the chain ({how})"), |got| {
                        assert_close(&got.0, &case.cpu.0, 1e-4, &format!("attention in the chain, h vs CPU ({how})"));
                        assert_close(
                            &got.1,
                            &case.cpu.1,
                            1e-4,
                            &format!("attention in the chain, KV cache vs CPU ({how})"),
                        );
                    });
                }
            }
        }
    }
    g.set_switch(Switch::ChainWide, wide_set);
    g.set_switch(Switch::ChainQkv, false);
    g.set_switch(Switch::ChainAttn, false);
    g.set_switch(Switch::Pdl, true);
    g.set_chain_grid(0);
}

#[allow(clippy::too_many_arguments)]
fn check_attention(
    g: &Cuda,
    rng: &mut Rng,
    q_rows: usize,
    kv_rows: usize,
    heads: usize,
    kv_heads: usize,
    hd: usize,
    causal: Option<usize>,
    fused: bool,
) {
    let cpu = Cpu;
    let (qw, kw) = (heads * hd, kv_heads * hd);
    let scale = 1.0 / (hd as f32).sqrt();
    let shape = AttentionShape {
        q_rows,
        kv_rows,
        num_heads: heads,
        num_kv_heads: kv_heads,
        head_dim: hd,
        causal_offset: causal,
        scale,
        // Half the keys as if cached earlier: the decode kernels load those before their wait.
        kv_ready: kv_rows / 2,
    };
    let want_len = q_rows * qw;
    let mut want = vec![0.0; want_len];
    let mut og = poisoned(g, want_len);
    // Inputs exactly representable in bf16: the tensor-core kernel (several query rows, head dim
    // ≤ 128) rounds Q, K, V and the probabilities to bf16 as the reference does, so only the
    // probability rounding separates it from the f32 CPU result.
    let tc = q_rows > 1 && hd <= 128;
    let bf = |v: Vec<f32>| -> Vec<f32> { v.into_iter().map(|x| bf16::from_f32(x).to_f32()).collect() };
    let tol = if tc { 4e-3 } else { 1e-5 };
    if fused {
        // The towers' layout: one qkv row [q | k | v] per token.
        assert_eq!(q_rows, kv_rows);
        let w = qw + 2 * kw;
        let qkv = bf(rng.vec(q_rows * w, 2.0));
        let (ql, kl, vl) = (Layout::cols(0, w), Layout::cols(qw, w), Layout::cols(qw + kw, w));
        cpu.attention(&qkv, ql, &qkv, kl, &qkv, vl, shape, &mut want).unwrap();
        let b = upload(g, &qkv);
        g.attention(&b, ql, &b, kl, &b, vl, shape, &mut og).unwrap();
    } else {
        // The decoder's layout: dense q rows, K/V cache rows.
        let q = bf(rng.vec(q_rows * qw, 2.0));
        let k = bf(rng.vec(kv_rows * kw, 2.0));
        let v = bf(rng.vec(kv_rows * kw, 1.0));
        let (ql, kl) = (Layout::rows(qw, 0), Layout::rows(kw, 0));
        cpu.attention(&q, ql, &k, kl, &v, kl, shape, &mut want).unwrap();
        g.attention(&upload(g, &q), ql, &upload(g, &k), kl, &upload(g, &v), kl, shape, &mut og).unwrap();
    }
    assert_close(
        &g.read(&og, 0, want_len).unwrap(),
        &want,
        tol,
        &format!("attention q {q_rows} kv {kv_rows} heads {heads}/{kv_heads} hd {hd} causal {causal:?} fused {fused}"),
    );
}

/// The decoder's q/k/v products in one launch (`linear3`) vs three CPU products: decode rows,
/// unequal widths (GQA-like k/v, pruned q), outputs at a cache row offset.
#[test]
fn linear3_matches_cpu() {
    let g = gpu();
    let cpu = Cpu;
    let mut rng = Rng::new(31);
    for &(rows, k, widths) in &[
        (1usize, 512usize, [384usize, 128, 128]),
        (3, 264, [96, 64, 64]),
        (1, 4096, [4096, 4096, 4096]),
        (12, 128, [128, 64, 64]),
    ] {
        let x = rng.vec(rows * k, 1.0);
        let xg = upload(g, &x);
        let ws: Vec<Vec<f32>> = widths.iter().map(|&n| rng.vec_bf16(n * k, 1.0 / (k as f32).sqrt())).collect();
        let wc: Vec<_> = ws.iter().zip(widths).map(|(w, n)| cpu.matrix_from_f32(w, n, k).unwrap()).collect();
        let wg: Vec<_> = ws.iter().zip(widths).map(|(w, n)| g.matrix_from_f32(w, n, k).unwrap()).collect();
        let pos0 = 5;
        let lens: Vec<usize> = widths.iter().map(|&n| (pos0 + rows) * n).collect();
        let mut want: Vec<Vec<f32>> = lens.iter().map(|&l| rng.vec(l, 1.0)).collect();
        let mut got: Vec<CudaBuf> = want.iter().map(|w| upload(g, w)).collect();
        let xr: Vec<f32> = if rows > 8 { x.iter().map(|&v| bf(v)).collect() } else { x.clone() };
        let [w0, w1, w2] = &mut want[..] else { unreachable!() };
        let ls = [Layout::rows(widths[0], 0), Layout::rows(widths[1], pos0), Layout::rows(widths[2], pos0)];
        cpu.linear3(&xr, Layout::rows(k, 0), rows, [&wc[0], &wc[1], &wc[2]], [(w0, ls[0]), (w1, ls[1]), (w2, ls[2])])
            .unwrap();
        let [g0, g1, g2] = &mut got[..] else { unreachable!() };
        // Poison the rows the products write; the rows before them keep known values.
        for (b, (&n, l)) in [&mut *g0, &mut *g1, &mut *g2].into_iter().zip(widths.iter().zip(ls)) {
            g.write(b, l.offset, &vec![f32::NAN; rows * n]).unwrap();
        }
        g.linear3(&xg, Layout::rows(k, 0), rows, [&wg[0], &wg[1], &wg[2]], [(g0, ls[0]), (g1, ls[1]), (g2, ls[2])])
            .unwrap();
        for (i, b) in got.iter().enumerate() {
            let tol = 2e-5 * (k as f64).sqrt();
            assert_close(
                &g.read(b, 0, lens[i]).unwrap(),
                &want[i],
                tol,
                &format!("linear3 rows {rows} k {k} product {i} n {}", widths[i]),
            );
        }
    }
}

/// The prefill's q, k and v products (`linear3`, more than 8 rows: one bf16 operand, three
/// tensor-core products) on three streams (`VLA_STREAMS=3`: v on the second stream's own side
/// stream) and on two (the default): eagerly (which makes the streams), then recorded as a graph and replayed,
/// each time against the CPU, with the outputs poisoned before.
#[test]
fn linear3_on_three_streams_eager_and_recorded_matches_cpu() {
    gpu();
    let g = Cuda::new(0).unwrap();
    let cpu = Cpu;
    let mut rng = Rng::new(37);
    let (rows, k, widths) = (280usize, 512usize, [384usize, 128, 128]);
    let ws: Vec<Vec<f32>> = widths.iter().map(|&n| rng.vec_bf16(n * k, 1.0 / (k as f32).sqrt())).collect();
    let wc: Vec<_> = ws.iter().zip(widths).map(|(w, n)| cpu.matrix_from_f32(w, n, k).unwrap()).collect();
    let wg: Vec<_> = ws.iter().zip(widths).map(|(w, n)| g.matrix_from_f32(w, n, k).unwrap()).collect();
    let mut xg = g.alloc(rows * k).unwrap();
    let mut outs: Vec<CudaBuf> = widths.iter().map(|&n| g.alloc(rows * n).unwrap()).collect();
    for (streams, step) in [(3, "eager"), (3, "recorded"), (2, "eager"), (2, "recorded")] {
        g.set_streams(streams);
        let x = rng.vec(rows * k, 1.0);
        g.write(&mut xg, 0, &x).unwrap();
        for (b, &n) in outs.iter_mut().zip(&widths) {
            g.write(b, 0, &vec![f32::NAN; rows * n]).unwrap();
        }
        let [o0, o1, o2] = &mut outs[..] else { unreachable!() };
        let ls = widths.map(|n| Layout::rows(n, 0));
        let mut go = || {
            g.linear3(&xg, Layout::rows(k, 0), rows, [&wg[0], &wg[1], &wg[2]], [(o0, ls[0]), (o1, ls[1]), (o2, ls[2])])
                .unwrap()
        };
        if step == "eager" {
            go();
        } else {
            let key = 0x0e3e + streams as u64;
            assert!(g.graph_begin(key).unwrap(), "graph recording is off (VLA_CUDA_GRAPHS): this test needs it on");
            go();
            g.graph_end(key).unwrap();
            assert!(g.graph_replay(key).unwrap());
        }
        let xr: Vec<f32> = x.iter().map(|&v| bf(v)).collect();
        let mut want: Vec<Vec<f32>> = widths.iter().map(|&n| vec![0.0; rows * n]).collect();
        let [w0, w1, w2] = &mut want[..] else { unreachable!() };
        cpu.linear3(&xr, Layout::rows(k, 0), rows, [&wc[0], &wc[1], &wc[2]], [(w0, ls[0]), (w1, ls[1]), (w2, ls[2])])
            .unwrap();
        for (i, b) in outs.iter().enumerate() {
            let tol = 2e-5 * (k as f64).sqrt();
            assert_close(
                &g.read(b, 0, rows * widths[i]).unwrap(),
                &want[i],
                tol,
                &format!("linear3 on {streams} streams, {step}, product {i}"),
            );
        }
    }
}

/// Three products of one operand as one grouped launch of each Hopper TMA tile
/// (`Switch::GemmGrouped`): ragged widths (group boundaries inside a column tile's reach), rows
/// not a multiple of the row tile, outputs with offsets and strides as a KV cache has them; against
/// the CPU, and the launch counted, so a silent fallback to three launches fails. Off (or before
/// Hopper): no grouped launch. Its own backend.
#[test]
fn grouped_qkv_gemm_matches_cpu() {
    gpu();
    let g = Cuda::new(0).unwrap();
    // Without Hopper's TMA tiles the forced tile falls back and the products run as three launches.
    let hopper = g.info().sm90a;
    let cpu = Cpu;
    let mut rng = Rng::new(41);
    for (rows, k, widths) in
        [(280usize, 512usize, [384usize, 128, 128]), (45, 256, [200, 72, 136]), (261, 1024, [1280, 640, 640])]
    {
        let ws: Vec<Vec<f32>> = widths.iter().map(|&n| rng.vec_bf16(n * k, 1.0 / (k as f32).sqrt())).collect();
        let wc: Vec<_> = ws.iter().zip(widths).map(|(w, n)| cpu.matrix_from_f32(w, n, k).unwrap()).collect();
        let wg: Vec<_> = ws.iter().zip(widths).map(|(w, n)| g.matrix_from_f32(w, n, k).unwrap()).collect();
        let x = rng.vec(rows * k, 1.0);
        let mut xg = g.alloc(rows * k).unwrap();
        g.write(&mut xg, 0, &x).unwrap();
        // k and v into "caches" of 3 more rows than the products, after a 3-row prefix.
        let ls = [Layout::rows(widths[0], 0), Layout::rows(widths[1], 3), Layout::rows(widths[2], 3)];
        let lens = [rows * widths[0], (rows + 3) * widths[1], (rows + 3) * widths[2]];
        let xr: Vec<f32> = x.iter().map(|&v| bf(v)).collect();
        let mut want: Vec<Vec<f32>> = lens.iter().map(|&n| vec![0.0; n]).collect();
        let [w0, w1, w2] = &mut want[..] else { unreachable!() };
        cpu.linear3(&xr, Layout::rows(k, 0), rows, [&wc[0], &wc[1], &wc[2]], [(w0, ls[0]), (w1, ls[1]), (w2, ls[2])])
            .unwrap();
        let tiles = vla_runtime::backend::cuda::tiles::GEMM_TILES.iter().filter(|t| t.tma && t.cluster == 1);
        for (tile, grouped) in tiles.flat_map(|t| [(t.plain, true), (t.plain, false)]) {
            g.force_gemm_tile(Some(tile)).unwrap();
            g.set_switch(Switch::GemmGrouped, grouped);
            let mut outs: Vec<CudaBuf> = lens.iter().map(|&n| poisoned(&g, n)).collect();
            let [o0, o1, o2] = &mut outs[..] else { unreachable!() };
            let before = g.grouped_launches();
            g.linear3(&xg, Layout::rows(k, 0), rows, [&wg[0], &wg[1], &wg[2]], [(o0, ls[0]), (o1, ls[1]), (o2, ls[2])])
                .unwrap();
            assert_eq!(g.grouped_launches() - before, usize::from(grouped && hopper), "{tile}: grouped launches");
            for (i, b) in outs.iter().enumerate() {
                let got = g.read(b, 0, lens[i]).unwrap();
                let what = format!("{tile} grouped {grouped}, rows {rows} k {k} widths {widths:?}, product {i}");
                // The prefix rows stay poisoned: nothing wrote there.
                let start = ls[i].offset;
                assert!(got[..start].iter().all(|v| v.is_nan()), "{what}: wrote before its offset");
                assert_close(&got[start..], &want[i][start..], 2e-5 * (k as f64).sqrt(), &what);
            }
        }
    }
    g.force_gemm_tile(None).unwrap();
}

/// The tensor-core attention split over the keys (`Switch::AttnSplit`): each split's unnormalized
/// rows and (max, sum) merged by `attn_tc_merge`. The prefill (causal, so the early query tiles'
/// later splits see no key), the towers (fused qkv rows, head dims 64 and 72), GQA, a few rows
/// after a cached prefix, key counts that are not a multiple of the 64-key tile; against the CPU
/// (the same tolerance as unsplit) and against the unsplit kernel. Its own backend.
#[test]
fn attention_split_matches_cpu() {
    gpu();
    let g = &Cuda::new(0).unwrap();
    g.set_switch(Switch::AttnSplit, true);
    let mut rng = Rng::new(62);
    for &(q_rows, kv_rows, heads, kvh, hd, causal, fused) in &[
        (280usize, 280usize, 32usize, 32usize, 128usize, Some(0usize), false),
        (261, 261, 16, 16, 64, None, true),
        (256, 256, 16, 16, 72, None, true),
        (278, 278, 8, 2, 64, Some(0), false),
        (17, 300, 4, 4, 32, Some(283), false),
        (65, 65, 3, 3, 32, None, false),
    ] {
        check_attention(g, &mut rng, q_rows, kv_rows, heads, kvh, hd, causal, fused);
    }
    // Split and unsplit on the same inputs: equal up to the probabilities' bf16 rounding, which
    // each split does against its own running maximum.
    let [split, unsplit] = prefill_attention_two_ways(g, &mut rng, &|on| g.set_switch(Switch::AttnSplit, on));
    assert_close(&split, &unsplit, 4e-3, "attention split vs unsplit");
}

/// The two decode attentions on Hopper, each against the CPU: a head's splits as one cluster
/// (`Switch::AttnCluster`, the default: 1 to 8 splits of up to two 64-key rounds each) and the
/// ticket kernels (the switch off: up to 64 splits, the head's last merging through L2). GQA,
/// every warp head dim, half the keys loaded before the programmatic wait; past 1024 keys the
/// cluster path hands over to the ticket kernels. Its own backend.
#[test]
fn attention_cluster_and_ticket_match_cpu() {
    gpu();
    let g = &Cuda::new(0).unwrap();
    if !g.info().sm90a {
        eprintln!("attention_cluster_and_ticket_match_cpu: no clusters before Hopper, the ticket kernels run");
        return;
    }
    let mut rng = Rng::new(63);
    let cases: &[(usize, usize, usize, usize)] = &[
        // (keys, heads, kv heads, head dim)
        (1, 4, 4, 128),
        (40, 4, 4, 128),
        (281, 10, 10, 128),
        (290, 32, 32, 128),
        (283, 4, 4, 32),
        (100, 8, 2, 64),
        (1000, 4, 4, 128),
        (1024, 2, 2, 64),
    ];
    for cluster in [true, false] {
        g.set_switch(Switch::AttnCluster, cluster);
        for &(kv, heads, kvh, hd) in cases {
            let before = g.attn_cluster_launches();
            check_attention(g, &mut rng, 1, kv, heads, kvh, hd, Some(kv - 1), false);
            let want = usize::from(cluster);
            assert_eq!(
                g.attn_cluster_launches() - before,
                want,
                "cluster launches at {kv} keys, {heads} heads, hd {hd}"
            );
        }
    }
    g.set_switch(Switch::AttnCluster, true);
    let before = g.attn_cluster_launches();
    check_attention(g, &mut rng, 1, 1025, 4, 4, 128, Some(1024), false);
    assert_eq!(g.attn_cluster_launches(), before, "1025 keys: the ticket kernels");
}

/// The tensor-core attention with one key group per block (`Switch::AttnTwoGroups` off; the default
/// two groups are what `attention_matches_cpu` runs) and the two against each other: the causal
/// prefill (the last query tile's keys split between the groups, the early tiles' second group
/// with no key at all), the towers' head dims 64 and 72 on fused qkv rows, GQA, a cached prefix,
/// key counts that are not a multiple of the 64-key tile, and key splits with two groups. Its own
/// backend.
#[test]
fn attention_groups_match_cpu() {
    gpu();
    let g = &Cuda::new(0).unwrap();
    let mut rng = Rng::new(63);
    let cases = [
        (280usize, 280usize, 32usize, 32usize, 128usize, Some(0usize), false),
        (261, 261, 16, 16, 64, None, true),
        (256, 256, 16, 16, 72, None, true),
        (278, 278, 8, 2, 64, Some(0), false),
        (17, 300, 4, 4, 32, Some(283), false),
        (65, 65, 3, 3, 96, None, false),
        (70, 70, 2, 2, 80, Some(0), false),
    ];
    for two in [false, true] {
        g.set_switch(Switch::AttnTwoGroups, two);
        for split in [false, true] {
            g.set_switch(Switch::AttnSplit, split);
            for &(q_rows, kv_rows, heads, kvh, hd, causal, fused) in &cases {
                check_attention(g, &mut rng, q_rows, kv_rows, heads, kvh, hd, causal, fused);
            }
        }
    }
    g.set_switch(Switch::AttnSplit, false);
    // One group and two on the same inputs: equal up to the probabilities' bf16 rounding, which
    // each group does against its own running maximum.
    let [two, one] = prefill_attention_two_ways(g, &mut rng, &|on| g.set_switch(Switch::AttnTwoGroups, on));
    assert_close(&two, &one, 4e-3, "attention two key groups vs one");
}

/// The prefill's RoPE and attention on bf16 keys and values (`Switch::AttnKv16`: `rope_qk16` also
/// writes the rotated keys and the values as bf16, which `attn_tc16_d128` copies with cp.async):
/// `rms_qkv_rope` then `attention` give the same bits as with the switch off (the f32 tiles), q, k
/// and v included, for GQA and query tiles that are not whole; eagerly, and recorded then replayed
/// on fresh inputs with the outputs poisoned. The bf16 rows serve only the attention on the very
/// rows they copy: another cache, or rows from a later position, take the f32 tiles. Its own
/// backend (switches, a recording).
#[test]
fn prefill_attention_on_bf16_rows_matches_f32_bits() {
    gpu();
    let g = Cuda::new(0).unwrap();
    // The RoPE launch unless a case turns the rotation in the store on.
    g.set_switch(Switch::RopeInGemm, false);
    // Two stages of two key groups' tiles: 136 KiB (H100, H200, A100, Orin; not the 99 KiB cards).
    let bf16_fits = g.info().smem_optin >= 139_264;
    let mut rng = Rng::new(71);
    let hd = 128;
    // (rows, K, heads, kv heads)
    for &(rows, k, heads, kvh) in &[(280usize, 256usize, 10usize, 10usize), (280, 128, 32, 32), (97, 256, 8, 2)] {
        let what = format!("prefill {rows} rows, {heads}/{kvh} heads");
        let (qw, kw) = (heads * hd, kvh * hd);
        let ws: Vec<_> = [qw, kw, kw]
            .iter()
            .map(|&n| g.matrix_from_f32(&rng.vec_bf16(n * k, 1.0 / (k as f32).sqrt()), n, k).unwrap())
            .collect();
        let nwg = g.vector(&rng.vec(k, 1.0)).unwrap();
        let mut xg = upload(&g, &rng.vec(rows * k, 2.0));
        let shape = |pos0: usize| AttentionShape {
            q_rows: rows,
            kv_rows: pos0 + rows,
            num_heads: heads,
            num_kv_heads: kvh,
            head_dim: hd,
            causal_offset: Some(pos0),
            scale: 1.0 / (hd as f32).sqrt(),
            kv_ready: 0,
        };
        let mut bufs: Vec<CudaBuf> =
            [rows * qw, 2 * rows * kw, 2 * rows * kw].iter().map(|&l| poisoned(&g, l)).collect();
        let mut ng = poisoned(&g, rows * k);
        let mut o = poisoned(&g, rows * qw);
        // The layer's q|k|v from position `pos0` (its caches' rows from there), then its
        // attention on its caches or (`other`) on copies of them.
        type Bufs<'a> = (&'a CudaBuf, &'a mut CudaBuf, &'a mut [CudaBuf], &'a mut CudaBuf);
        let layer = |g: &Cuda, (x, ng, bufs, o): Bufs, pos0: usize, other: bool| {
            let spec = RopeSpec { heads, kv_heads: kvh, head_dim: hd, pos0, theta: 10000.0 };
            let [q, kb, vb] = bufs else { unreachable!() };
            let outs = [
                (&mut *q, Layout::rows(qw, 0)),
                (&mut *kb, Layout::rows(kw, pos0)),
                (&mut *vb, Layout::rows(kw, pos0)),
            ];
            g.rms_qkv_rope(x, rows, k, (&nwg, 1e-5), ng, [&ws[0], &ws[1], &ws[2]], outs, spec)?;
            let copies = other.then(|| [&*kb, &*vb].map(|b| upload(g, &g.read(b, 0, b.len()).unwrap())));
            let [kc, vc] = copies.as_ref().map_or([&*kb, &*vb], |[a, b]| [a, b]);
            g.attention(q, Layout::rows(qw, 0), kc, Layout::rows(kw, 0), vc, Layout::rows(kw, 0), shape(pos0), o)
        };
        // Before each run: the cache rows below the step's random (the same each run), the rest
        // and q and o NaN.
        let earlier = rng.vec(2 * rows * kw, 1.0);
        let cache_init = |pos0: usize| -> Vec<f32> {
            let mut v = earlier.clone();
            v[pos0 * kw..].fill(f32::NAN);
            v
        };
        let read = |g: &Cuda, bufs: &[CudaBuf], o: &CudaBuf| -> Vec<Vec<f32>> {
            bufs.iter().chain([o]).map(|b| g.read(b, 0, b.len()).unwrap()).collect()
        };
        let poison = |g: &Cuda, pos0: usize, bufs: &mut [CudaBuf], o: &mut CudaBuf| {
            g.fill_bits(&mut bufs[0], NAN_BITS).unwrap();
            g.fill_bits(o, NAN_BITS).unwrap();
            for b in &mut bufs[1..] {
                g.write(b, 0, &cache_init(pos0)).unwrap();
            }
        };
        let case = |g: &Cuda, on: bool, pos0: usize, other: bool, (x, ng, bufs, o): Bufs| {
            g.set_switch(Switch::AttnKv16, on);
            poison(g, pos0, &mut *bufs, &mut *o);
            let before = g.attn_kv16_launches();
            layer(g, (x, &mut *ng, &mut *bufs, &mut *o), pos0, other).unwrap();
            let used = g.attn_kv16_launches() - before;
            let want = usize::from(on && bf16_fits && pos0 == 0 && !other);
            assert_eq!(used, want, "{what}: bf16 attentions (on {on}, position {pos0}, another cache {other})");
            read(g, bufs, o)
        };
        for (pos0, other) in [(0, false), (5, false), (0, true)] {
            let f32_tiles = case(&g, false, pos0, other, (&xg, &mut ng, &mut bufs, &mut o));
            let bf16_rows = case(&g, true, pos0, other, (&xg, &mut ng, &mut bufs, &mut o));
            for (i, name) in ["q", "k", "v", "attention"].iter().enumerate() {
                assert_bits(&bf16_rows[i], &f32_tiles[i], &format!("{what} at {pos0} (another cache {other}): {name}"));
            }
            let (q, att) = (&f32_tiles[0], &f32_tiles[3]);
            assert!(q.iter().chain(att).all(|v| v.is_finite()), "{what} at {pos0}: q or the attention left NaN");
            let rows_written = &f32_tiles[1][pos0 * kw..(pos0 + rows) * kw];
            assert!(rows_written.iter().all(|v| v.is_finite()), "{what} at {pos0}: key rows left NaN");
        }
        // The rotation and the bf16 rows in the grouped q|k|v launch's store (Switch::RopeInGemm),
        // on swapped tiles of 128 and 256 weight rows: the bits of the same tile with `rope_qk16`.
        if g.info().sm90a {
            for tile in ["gemm_tmat_72", "gemm_tmatw_96"] {
                g.force_gemm_tile(Some(tile)).unwrap();
                for pos0 in [0, 5] {
                    let rope_launch = case(&g, true, pos0, false, (&xg, &mut ng, &mut bufs, &mut o));
                    g.set_switch(Switch::RopeInGemm, true);
                    let before = g.rope_in_gemm_launches();
                    let in_store = case(&g, true, pos0, false, (&xg, &mut ng, &mut bufs, &mut o));
                    let folded = g.rope_in_gemm_launches() - before;
                    g.set_switch(Switch::RopeInGemm, false);
                    assert_eq!(
                        folded,
                        usize::from(bf16_fits && pos0 == 0),
                        "{what} on {tile} at {pos0}: folded launches"
                    );
                    for (i, name) in ["q", "k", "v", "attention"].iter().enumerate() {
                        assert_bits(
                            &in_store[i],
                            &rope_launch[i],
                            &format!("{what} on {tile} at {pos0}, RoPE in the store: {name}"),
                        );
                    }
                }
            }
            g.force_gemm_tile(None).unwrap();
        }
        // Recorded with the bf16 rows (after an eager run of the shape), replayed on fresh inputs
        // with everything poisoned: the f32 tiles' bits on those inputs.
        g.set_switch(Switch::AttnKv16, true);
        layer(&g, (&xg, &mut ng, &mut bufs, &mut o), 0, false).unwrap();
        assert!(g.graph_begin(0x1616).unwrap(), "graph recording is off (VLA_CUDA_GRAPHS): this test needs it on");
        let recorded = layer(&g, (&xg, &mut ng, &mut bufs, &mut o), 0, false);
        g.graph_end(0x1616).unwrap();
        recorded.unwrap();
        g.write(&mut xg, 0, &rng.vec(rows * k, 2.0)).unwrap();
        poison(&g, 0, &mut bufs, &mut o);
        assert!(g.graph_replay(0x1616).unwrap());
        let replayed = read(&g, &bufs, &o);
        let f32_tiles = case(&g, false, 0, false, (&xg, &mut ng, &mut bufs, &mut o));
        for (i, name) in ["q", "k", "v", "attention"].iter().enumerate() {
            assert_bits(&replayed[i], &f32_tiles[i], &format!("{what} replayed: {name}"));
        }
        // The same replayed with the rotation in the store, on the tile the tuner picked.
        if g.info().sm90a {
            g.set_switch(Switch::RopeInGemm, true);
            let want = case(&g, true, 0, false, (&xg, &mut ng, &mut bufs, &mut o));
            assert!(g.graph_begin(0x1617).unwrap());
            let recorded = layer(&g, (&xg, &mut ng, &mut bufs, &mut o), 0, false);
            g.graph_end(0x1617).unwrap();
            recorded.unwrap();
            g.set_switch(Switch::RopeInGemm, false);
            poison(&g, 0, &mut bufs, &mut o);
            assert!(g.graph_replay(0x1617).unwrap());
            let replayed = read(&g, &bufs, &o);
            for (i, name) in ["q", "k", "v", "attention"].iter().enumerate() {
                assert_bits(&replayed[i], &want[i], &format!("{what} replayed, RoPE in the store: {name}"));
            }
        }
    }
}

/// A prefill layer after its q|k|v (`rms_qkv_rope`, whose bf16 key and value rows the attention
/// reads where they apply) through `attention_out_mlp`: with `Switch::AttnOperand` the attention
/// also writes o's bf16 operand and the conversion launch goes. The layer's output and the f32
/// attention output must keep the bits of the conversion path, each into poisoned buffers, the
/// attention must report the operand written exactly when the switch is on, and the layer must
/// stay close to the CPU's. Two shapes: 280 rows of 3 heads, 97 rows of 2 (a ragged last tile).
#[test]
fn prefill_attention_writes_o_operand_with_the_conversions_bits() {
    gpu();
    let g = Cuda::new(0).unwrap();
    let cpu = Cpu;
    let mut rng = Rng::new(43);
    let (hd, eps) = (128, 1e-5);
    for &(rows, d, heads, f) in &[(280usize, 384usize, 3usize, 320usize), (97, 256, 2, 192)] {
        let what = format!("prefill layer {rows} rows, {heads} heads, dim {d}, MLP {f}");
        let qw = heads * hd;
        let h0: Vec<f32> = rng.vec(rows * d, 2.0).iter().map(|v| v + 0.25).collect();
        let (n1, n2) = (rng.vec(d, 1.0), rng.vec(d, 1.0));
        // q, k, v, o, gate, up, down
        let shapes = [(qw, d), (qw, d), (qw, d), (d, qw), (f, d), (f, d), (d, f)];
        let ws: Vec<Vec<f32>> = shapes.iter().map(|&(r, c)| rng.vec_bf16(r * c, 1.0 / (c as f32).sqrt())).collect();
        let wc: Vec<_> = ws.iter().zip(shapes).map(|(w, (r, c))| cpu.matrix_from_f32(w, r, c).unwrap()).collect();
        let wg: Vec<_> = ws.iter().zip(shapes).map(|(w, (r, c))| g.matrix_from_f32(w, r, c).unwrap()).collect();
        let dense = Layout::rows(qw, 0);
        let rope = RopeSpec { heads, kv_heads: heads, head_dim: hd, pos0: 0, theta: 10000.0 };
        let shape = AttentionShape {
            q_rows: rows,
            kv_rows: rows,
            num_heads: heads,
            num_kv_heads: heads,
            head_dim: hd,
            causal_offset: Some(0),
            scale: 1.0 / (hd as f32).sqrt(),
            kv_ready: 0,
        };

        let mut want = h0.clone();
        let (mut q, mut k, mut v, mut o) =
            (vec![0.0; rows * qw], vec![0.0; rows * qw], vec![0.0; rows * qw], vec![0.0; rows * qw]);
        let (mut a, mut mlp) = (vec![0.0; rows * d], vec![0.0; rows * f]);
        let (n1c, n2c) = (cpu.vector(&n1).unwrap(), cpu.vector(&n2).unwrap());
        let outs = [(&mut q, dense), (&mut k, dense), (&mut v, dense)];
        cpu.rms_qkv_rope(&want, rows, d, (&n1c, eps), &mut a, [&wc[0], &wc[1], &wc[2]], outs, rope).unwrap();
        cpu.attention(&q, dense, &k, dense, &v, dense, shape, &mut o).unwrap();
        let mats = [&wc[4], &wc[5], &wc[6]];
        cpu.attn_out_mlp(&o, rows, (qw, d, f), &wc[3], (&n2c, eps), &mut a, mats, &mut mlp, &mut want).unwrap();

        let (n1g, n2g) = (g.vector(&n1).unwrap(), g.vector(&n2).unwrap());
        let run = |operand: bool| -> (Vec<f32>, Vec<f32>) {
            g.set_switch(Switch::AttnOperand, operand);
            let mut h = upload(&g, &h0);
            let [mut q, mut k, mut v, mut o] = [0; 4].map(|_| poisoned(&g, rows * qw));
            let (mut a, mut mlp) = (poisoned(&g, rows * d), poisoned(&g, rows * f));
            let outs = [(&mut q, dense), (&mut k, dense), (&mut v, dense)];
            g.rms_qkv_rope(&h, rows, d, (&n1g, eps), &mut a, [&wg[0], &wg[1], &wg[2]], outs, rope).unwrap();
            assert_eq!(g.fuses_attention(rows), operand, "{what}: the model hands the attention over");
            let before = g.attn_operand_launches();
            let att = AttnInputs { q: (&q, dense), k: (&k, dense), v: (&v, dense), shape };
            let mats = [&wg[4], &wg[5], &wg[6]];
            g.attention_out_mlp(
                att,
                &mut o,
                rows,
                (qw, d, f),
                &wg[3],
                (&n2g, eps),
                &mut a,
                mats,
                &mut mlp,
                &mut h,
                None,
            )
            .unwrap();
            let wrote = g.attn_operand_launches() - before;
            assert_eq!(wrote, operand as usize, "{what}: operand written with the switch {operand}");
            (g.read(&h, 0, rows * d).unwrap(), g.read(&o, 0, rows * qw).unwrap())
        };
        let (h_conv, o_conv) = run(false);
        let (h_op, o_op) = run(true);
        assert_bits(&o_op, &o_conv, &format!("{what}: the f32 attention output, operand vs conversion"));
        assert_bits(&h_op, &h_conv, &format!("{what}: the layer's output, operand vs conversion"));
        assert_close(&h_op, &want, 1e-2, &format!("{what}: vs CPU"));
    }
}

/// The prefill's attention (280 rows, 32 heads of 128, causal) on the same fresh inputs with a
/// knob on (`set(true)`) and then off: both outputs, each into a poisoned buffer.
fn prefill_attention_two_ways(g: &Cuda, rng: &mut Rng, set: &dyn Fn(bool)) -> [Vec<f32>; 2] {
    let (q_rows, heads, hd) = (280, 32, 128);
    let w = heads * hd;
    let (q, k, v) = (rng.vec(q_rows * w, 2.0), rng.vec(q_rows * w, 2.0), rng.vec(q_rows * w, 1.0));
    let (qg, kg, vg) = (upload(g, &q), upload(g, &k), upload(g, &v));
    let shape = AttentionShape {
        q_rows,
        kv_rows: q_rows,
        num_heads: heads,
        num_kv_heads: heads,
        head_dim: hd,
        causal_offset: Some(0),
        scale: 0.088,
        kv_ready: 0,
    };
    [true, false].map(|on| {
        set(on);
        let mut o = poisoned(g, q_rows * w);
        g.attention(&qg, Layout::rows(w, 0), &kg, Layout::rows(w, 0), &vg, Layout::rows(w, 0), shape, &mut o).unwrap();
        g.read(&o, 0, q_rows * w).unwrap()
    })
}

#[test]
fn attention_matches_cpu() {
    let g = gpu();
    let mut rng = Rng::new(6);
    // Towers (non-causal, fused qkv rows): tiny dims 64 / 72, OpenVLA's 16 × 64 and 16 × 72.
    check_attention(g, &mut rng, 261, 261, 2, 2, 64, None, true);
    check_attention(g, &mut rng, 256, 256, 2, 2, 72, None, true);
    check_attention(g, &mut rng, 261, 261, 16, 16, 64, None, true);
    check_attention(g, &mut rng, 256, 256, 16, 16, 72, None, true);
    // Decoder prefill (causal from 0), tiny head dim 32 and LLaMA's 128, pruned head counts.
    check_attention(g, &mut rng, 278, 278, 4, 4, 32, Some(0), false);
    check_attention(g, &mut rng, 291, 291, 3, 3, 32, Some(0), false);
    check_attention(g, &mut rng, 278, 278, 32, 32, 128, Some(0), false);
    // A few rows after a cached prefix (prefill kernel, causal offset).
    check_attention(g, &mut rng, 5, 30, 4, 4, 32, Some(25), false);
    // Decode: one row over the cache (split-KV path), GQA, odd head dims.
    check_attention(g, &mut rng, 1, 5, 2, 2, 32, Some(4), false);
    check_attention(g, &mut rng, 1, 283, 4, 4, 32, Some(282), false);
    check_attention(g, &mut rng, 1, 290, 32, 32, 128, Some(289), false);
    // A width-pruned layer's 10 heads: 27 splits merged by the head's last block.
    check_attention(g, &mut rng, 1, 281, 10, 10, 128, Some(280), false);
    check_attention(g, &mut rng, 1, 2048, 32, 32, 128, Some(2047), false);
    // The merge loads up to 32 splits a trip: 64 splits (two trips) and 33 (a second trip of one).
    check_attention(g, &mut rng, 1, 4000, 4, 4, 128, Some(3999), false);
    check_attention(g, &mut rng, 1, 2100, 32, 32, 64, Some(2099), false);
    check_attention(g, &mut rng, 1, 100, 8, 2, 64, Some(99), false);
    // Decode with head dims outside the warp kernel's (the block kernel).
    check_attention(g, &mut rng, 1, 150, 4, 4, 40, Some(149), false);
    check_attention(g, &mut rng, 1, 64, 2, 2, 256, Some(63), false);
    check_attention(g, &mut rng, 40, 40, 8, 2, 64, Some(0), false);
    check_attention(g, &mut rng, 33, 33, 3, 3, 40, None, false);
    check_attention(g, &mut rng, 20, 20, 2, 2, 256, Some(0), false);
    // Decode over K/V rows at an odd stride (not vector-aligned): the warp kernels hand over to
    // the block kernel.
    let (heads, hd, kv) = (2usize, 128usize, 77usize);
    let (qw, w) = (heads * hd, 2 * heads * hd + 1);
    let kvb: Vec<f32> = rng.vec(kv * w, 2.0).into_iter().map(bf).collect();
    let q: Vec<f32> = rng.vec(qw, 2.0).into_iter().map(bf).collect();
    let shape = AttentionShape {
        q_rows: 1,
        kv_rows: kv,
        num_heads: heads,
        num_kv_heads: heads,
        head_dim: hd,
        causal_offset: Some(kv - 1),
        scale: 0.088,
        kv_ready: 0,
    };
    let (ql, kl, vl) = (Layout::rows(qw, 0), Layout::cols(0, w), Layout::cols(qw, w));
    let mut want = vec![0.0; qw];
    Cpu.attention(&q, ql, &kvb, kl, &kvb, vl, shape, &mut want).unwrap();
    let mut og = poisoned(g, qw);
    let kvg = upload(g, &kvb);
    g.attention(&upload(g, &q), ql, &kvg, kl, &kvg, vl, shape, &mut og).unwrap();
    assert_close(&g.read(&og, 0, qw).unwrap(), &want, 1e-5, "decode attention, K/V stride not vector-aligned");
}

#[test]
fn data_movement_ops_match_cpu() {
    let g = gpu();
    let mut rng = Rng::new(7);
    let cpu = Cpu;
    // copy between strided windows
    let src = rng.vec(300 * 40, 1.0);
    let dst0 = rng.vec(260 * 100, 1.0);
    let (sl, dl) = (Layout::rows(40, 5), Layout::cols(33, 100));
    let mut want = dst0.clone();
    cpu.copy(&src, sl, 256, 40, &mut want, dl).unwrap();
    let mut dg = upload(g, &dst0);
    g.copy(&upload(g, &src), sl, 256, 40, &mut dg, dl).unwrap();
    assert_eq!(g.read(&dg, 0, want.len()).unwrap(), want, "copy");
    // add_block, set_rows
    let x0 = rng.vec(261 * 128, 1.0);
    let pos = rng.vec(256 * 128, 1.0);
    let pre = rng.vec(5 * 128, 1.0);
    let mut want = x0.clone();
    cpu.add_block(&mut want, Layout::rows(128, 5), 256, 128, &pos).unwrap();
    cpu.set_rows(&mut want, Layout::rows(128, 0), 5, 128, &pre).unwrap();
    let mut xg = upload(g, &x0);
    g.add_block(&mut xg, Layout::rows(128, 5), 256, 128, &g.vector(&pos).unwrap()).unwrap();
    g.set_rows(&mut xg, Layout::rows(128, 0), 5, 128, &g.vector(&pre).unwrap()).unwrap();
    assert_eq!(g.read(&xg, 0, want.len()).unwrap(), want, "add_block + set_rows");
    // patchify: the second tower's channels of a 6-channel image
    let px = rng.vec(6 * 224 * 224, 2.0);
    let mut want = vec![0.0; 256 * 588];
    cpu.patchify(&px, 3, 3, 224, 14, &mut want).unwrap();
    let mut og = poisoned(g, 256 * 588);
    g.patchify(&upload(g, &px), 3, 3, 224, 14, &mut og).unwrap();
    assert_eq!(g.read(&og, 0, want.len()).unwrap(), want, "patchify");
}

#[test]
fn embed_and_argmax_match_cpu() {
    let g = gpu();
    let mut rng = Rng::new(8);
    let cpu = Cpu;
    let vocab = 32064;
    let ids: Vec<u32> =
        (0..20).map(|i| if i == 3 { vocab as u32 - 1 } else { (rng.next() % vocab as u64) as u32 }).collect();
    let mut idc = cpu.alloc_ids(32).unwrap();
    let mut idg = g.alloc_ids(32).unwrap();
    cpu.write_ids(&mut idc, 4, &ids).unwrap();
    g.write_ids(&mut idg, 4, &ids).unwrap();
    // Rows narrower than one batch of the kernel's loads, and wider than two (the last partial).
    for d in [136, 4136] {
        let table = rng.vec_bf16(vocab * d, 1.0);
        let tc = cpu.matrix_from_f32(&table, vocab, d).unwrap();
        let tg = g.matrix_from_f32(&table, vocab, d).unwrap();
        // The rows outside 9..26 keep their sentinel.
        let mut want = vec![-7.5; 30 * d];
        cpu.embed(&tc, &idc, 5, 17, &mut want, 9).unwrap();
        let mut og = upload(g, &vec![-7.5; 30 * d]);
        g.embed(&tg, &idg, 5, 17, &mut og, 9).unwrap();
        assert_eq!(g.read(&og, 0, want.len()).unwrap(), want, "embed, rows of {d}");
        // An id outside the vocabulary is an error (raised by the device, seen at the next read).
        g.write_ids(&mut idg, 0, &[vocab as u32]).unwrap();
        g.embed(&tg, &idg, 0, 1, &mut og, 0).unwrap();
        assert!(g.read(&og, 0, d).is_err(), "out-of-vocabulary id must fail (rows of {d})");
        assert!(g.read(&og, 0, d).is_ok(), "the error flag is cleared once reported");
    }

    // argmax: random, ties (lowest id wins), NaN never wins, all-NaN gives 0.
    for case in 0..5 {
        let n = [32064usize, 1000, 7, 32064, 5][case];
        let mut x = rng.vec(n, 10.0);
        match case {
            1 => {
                let m = x.iter().cloned().fold(f32::MIN, f32::max) + 1.0;
                x[700] = m;
                x[300] = m;
                x[999] = m;
            }
            2 => {
                x[0] = f32::NAN;
                x[4] = f32::NAN;
            }
            3 => x.iter_mut().for_each(|v| *v = bf(*v * 0.01)), // many exact ties at bf16 resolution
            4 => x.iter_mut().for_each(|v| *v = f32::NAN),
            _ => {}
        }
        let mut ic = cpu.alloc_ids(4).unwrap();
        let mut ig = g.alloc_ids(4).unwrap();
        cpu.argmax(&x, n, &mut ic, 2).unwrap();
        g.argmax(&upload(g, &x), n, &mut ig, 2).unwrap();
        assert_eq!(g.read_ids(&ig, 2, 1).unwrap(), cpu.read_ids(&ic, 2, 1).unwrap(), "argmax case {case}");
    }
}

#[test]
fn device_errors_are_typed() {
    // A bad ordinal is an error, never a panic (also without a GPU: then the driver probe fails).
    match Cuda::new(4096) {
        Ok(_) => panic!("cuda:4096 opened"),
        Err(e) => eprintln!("cuda:4096 -> {e}"),
    }
}

// ---------------------------------------------------------------------------------------------

fn golden_dir() -> PathBuf {
    // Relative to the working directory when run from a copy of the repository (the GPU machine
    // runs prebuilt test binaries from the repository root), else the source tree.
    let here = Path::new("tests/golden");
    if here.is_dir() {
        return here.to_path_buf();
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden")
}

fn cosine(a: &[f32], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let (mut ab, mut aa, mut bb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        let x = *x as f64;
        ab += x * y;
        aa += x * x;
        bb += y * y;
    }
    ab / (aa.sqrt() * bb.sqrt())
}

fn check_policy(variant: Variant, file: &str) {
    gpu();
    let golden: Value = serde_json::from_str(&std::fs::read_to_string(golden_dir().join(file)).unwrap()).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("model");
    write_tiny(&dir, 0, variant).unwrap();
    let mut gpu_policy = Policy::load(&dir, Device::Cuda(0)).unwrap();
    let mut cpu_policy = Policy::load(&dir, Device::Cpu).unwrap();
    // Warmed up on the first case's instruction: that case's predicts below replay the graph the
    // warm-up recorded on a gray frame, and must still give the frame's own tokens.
    gpu_policy.warm_up(golden["cases"][0]["instruction"].as_str().unwrap()).unwrap();
    for (i, case) in golden["cases"].as_array().unwrap().iter().enumerate() {
        let img = RgbImage::open(golden_dir().join(case["image"].as_str().unwrap())).unwrap();
        let instr = case["instruction"].as_str().unwrap();
        let pg = gpu_policy.predict_detailed(&img, instr, true).unwrap();
        let pc = cpu_policy.predict_detailed(&img, instr, true).unwrap();
        let want: Vec<u32> =
            case["f32"]["tokens"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as u32).collect();
        let href: Vec<f64> = case["f32"]["hidden"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
        let cos = cosine(&pg.generation.hidden, &href);
        let cos_cpu = cosine(&pc.generation.hidden, &href);
        eprintln!(
            "{file} case {i}: gpu tokens {:?}, cpu {:?}, reference {want:?}; hidden cosine vs f32 reference: gpu {cos:.6}, cpu {cos_cpu:.6}",
            pg.generation.tokens, pc.generation.tokens
        );
        assert_eq!(pg.generation.tokens, pc.generation.tokens, "{file} case {i}: GPU and CPU tokens differ");
        assert_eq!(pg.generation.tokens, want, "{file} case {i}: tokens differ from the reference");
        assert!(cos >= 0.999, "{file} case {i}: final hidden state cosine {cos} < 0.999");
        // predict without hidden states (the deployed path) gives the same action.
        // The first call of a prompt length runs eagerly, the second records the whole action as a
        // graph and replays it, the third only replays (after the warm-up, case 0's all replay):
        // all three give the same tokens.
        for call in 0..3 {
            let a = gpu_policy.predict(&img, instr).unwrap();
            assert_eq!(a.tokens, pg.action.tokens, "{file} case {i}: predict call {call} vs predict_detailed");
        }
    }
}

/// The action split by clock stamps (eager, recorded, replayed) gives the CPU's tokens, and its
/// phases tile the device span with every tower ending by the end of vision.
#[test]
fn phased_action_matches_cpu_and_tiles_its_span() {
    use vla_runtime::model::{OpenVla, Phase};
    use vla_runtime::policy::open_checkpoint;
    let g = gpu();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("model");
    write_tiny(&dir, 0, Variant::Pruned).unwrap();
    let (_, spec, ck) = open_checkpoint(&dir).unwrap();
    let (mc, mg) = (OpenVla::load(&Cpu, &ck, &spec).unwrap(), OpenVla::load(g, &ck, &spec).unwrap());
    let (mut wc, mut wg) = (mc.workspace(&Cpu, 16, 7).unwrap(), mg.workspace(g, 16, 7).unwrap());
    let mut rng = Rng::new(0x57a3);
    let pixels = rng.vec(mc.pixel_len(), 1.0);
    let ids = [1u32, 450, 3 + (rng.next() % 900) as u32, 29871, 13];
    let want = mc.generate(&Cpu, &mut wc, &pixels, &ids, 7, false).unwrap().tokens;
    for call in 0..3 {
        let a = mg.generate_phased(g, &mut wg, &pixels, &ids, 7).unwrap();
        eprintln!(
            "phased call {call}: {:?}, span {:.3} ms, wall {:.3} ms",
            a.phases,
            a.device_seconds * 1e3,
            a.wall_seconds * 1e3
        );
        assert_eq!(a.generation.tokens, want, "phased call {call}");
        let of = |p: Phase| a.phases.iter().find(|t| t.phase == p).map(|t| t.seconds).unwrap();
        for i in 0..spec.towers.len() {
            assert!(of(Phase::Tower(i)) > 0.0 && of(Phase::Tower(i)) <= of(Phase::Vision), "call {call}: tower {i}");
        }
        let tiled: f64 = a.phases.iter().filter(|t| !matches!(t.phase, Phase::Tower(_))).map(|t| t.seconds).sum();
        assert!((tiled - a.device_seconds).abs() < 1e-8, "call {call}: phases {tiled} s, span {} s", a.device_seconds);
        assert!(a.phases.iter().all(|t| t.seconds > 0.0) && a.wall_seconds >= a.device_seconds, "call {call}");
    }
    // The plain action's graph is another recording: the same tokens after the stamped ones.
    assert_eq!(mg.generate(g, &mut wg, &pixels, &ids, 7, false).unwrap().tokens, want);
}

/// The 8-bit image path on the GPU: `normalize_rgb8` writes the host preprocessing's bits into a
/// poisoned buffer, and actions handed the 8-bit image (eager, recorded, replayed) give the
/// tokens of those handed the host's values, alternating with them (the two are recorded apart).
#[test]
fn rgb8_image_gives_the_host_values_bits_and_tokens() {
    use vla_runtime::image::{PreprocessorConfig, ResolvedPreprocess};
    use vla_runtime::model::{OpenVla, Pixels};
    use vla_runtime::policy::open_checkpoint;
    let g = gpu();
    let mut rng = Rng::new(0x0b8b);
    let openvla = PreprocessorConfig::default_openvla().resolve().unwrap();
    for side in [224u32, 15] {
        let pre = ResolvedPreprocess { width: side, height: side, ..openvla.clone() };
        let img = RgbImage::new(side, side, (0..3 * side * side).map(|_| rng.next() as u8).collect()).unwrap();
        let want = pre.apply(&img).unwrap();
        let hw = (side * side) as usize;
        let mut rgb = g.alloc_ids((3 * hw).div_ceil(4)).unwrap();
        g.write_bytes(&mut rgb, &img.data).unwrap();
        let mut out = poisoned(g, want.len());
        g.normalize_rgb8(&rgb, hw, &pre.mean, &pre.std, &mut out).unwrap();
        let got = g.read(&out, 0, want.len()).unwrap();
        let diff = want.iter().zip(&got).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
        assert_eq!(diff, 0, "side {side}: {diff} of {} values differ from the host's", want.len());
    }

    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("model");
    write_tiny(&dir, 0, Variant::Pruned).unwrap();
    let (_, spec, ck) = open_checkpoint(&dir).unwrap();
    let pre = PreprocessorConfig::load(&dir).unwrap().resolve().unwrap();
    let side = spec.towers[0].image_size as u32;
    let (mc, mg) = (OpenVla::load(&Cpu, &ck, &spec).unwrap(), OpenVla::load(g, &ck, &spec).unwrap());
    let (mut wc, mut wg) = (mc.workspace(&Cpu, 16, 7).unwrap(), mg.workspace(g, 16, 7).unwrap());
    let ids = [1u32, 450, 3 + (rng.next() % 900) as u32, 29871, 13];
    let imgs: Vec<RgbImage> = (0..2)
        .map(|_| RgbImage::new(side, side, (0..3 * side * side).map(|_| rng.next() as u8).collect()).unwrap())
        .collect();
    let values: Vec<Vec<f32>> = imgs.iter().map(|i| pre.apply(i).unwrap()).collect();
    let want: Vec<Vec<u32>> =
        values.iter().map(|v| mc.generate(&Cpu, &mut wc, v, &ids, 7, false).unwrap().tokens).collect();
    for call in 0..4 {
        let k = call % 2;
        let got = mg.generate(g, &mut wg, Pixels::rgb8(&imgs[k], &pre), &ids, 7, false).unwrap().tokens;
        assert_eq!(got, want[k], "8-bit call {call}");
        let got = mg.generate(g, &mut wg, &values[k], &ids, 7, false).unwrap().tokens;
        assert_eq!(got, want[k], "host values call {call}");
    }
    let a = mg.generate_phased(g, &mut wg, Pixels::rgb8(&imgs[1], &pre), &ids, 7).unwrap();
    assert_eq!(a.generation.tokens, want[1], "phased 8-bit action");
}

#[test]
fn cuda_policy_matches_cpu_dense() {
    check_policy(Variant::Dense, "tiny-dense.json");
}

#[test]
fn cuda_policy_matches_cpu_pruned() {
    check_policy(Variant::Pruned, "tiny-pruned.json");
}

// ---------------------------------------------------------------------------------------------
// The backward ops (width pruning's Taylor pass) against the CPU reference: f32 on both sides,
// random inputs, outputs poisoned unless the op accumulates.

#[test]
fn linear_backward_and_weight_grad_match_cpu() {
    let g = gpu();
    let mut rng = Rng::new(21);
    let cpu = Cpu;
    // (rows, outputs n, inputs k): prefill rows, pruned odd widths (k not a multiple of 8: padded
    // rows), decode-like few rows, one 7B MLP block.
    for &(rows, n, k) in &[(280, 96, 72), (37, 344, 100), (3, 131, 64), (280, 1376, 512)] {
        let dy = rng.vec(rows * n, 1.0);
        let w = rng.vec_bf16(n * k, 1.0 / (k as f32).sqrt());
        let (wc, wg) = (cpu.matrix_from_f32(&w, n, k).unwrap(), g.matrix_from_f32(&w, n, k).unwrap());
        let dyg = upload(g, &dy);
        for accumulate in [false, true] {
            let o0 = rng.vec(rows * k, 1.0);
            let mut want = o0.clone();
            cpu.linear_backward(&dy, rows, &wc, accumulate, &mut want).unwrap();
            let mut og = if accumulate { upload(g, &o0) } else { poisoned(g, rows * k) };
            g.linear_backward(&dyg, rows, &wg, accumulate, &mut og).unwrap();
            let tol = 2e-6 * (n as f64).sqrt().max(1.0);
            assert_close(
                &g.read(&og, 0, rows * k).unwrap(),
                &want,
                tol,
                &format!("linear_backward rows {rows} n {n} k {k} accumulate {accumulate}"),
            );
        }
        // Weight gradient, accumulated twice into random values (two samples of a batch).
        let x = rng.vec(rows * k, 1.0);
        let g0 = rng.vec(n * k, 1.0);
        let mut want = g0.clone();
        cpu.weight_grad(&dy, &x, rows, n, k, &mut want).unwrap();
        cpu.weight_grad(&dy, &x, rows, n, k, &mut want).unwrap();
        let (xg, mut gg) = (upload(g, &x), upload(g, &g0));
        g.weight_grad(&dyg, &xg, rows, n, k, &mut gg).unwrap();
        g.weight_grad(&dyg, &xg, rows, n, k, &mut gg).unwrap();
        let tol = 2e-6 * (rows as f64).sqrt().max(1.0);
        assert_close(&g.read(&gg, 0, n * k).unwrap(), &want, tol, &format!("weight_grad rows {rows} n {n} k {k}"));
        // Saliences of W ⊙ G.
        let sc = cpu.salience(&wc, &want).unwrap();
        let sg = g.salience(&wg, &gg).unwrap();
        for (what, a, b) in [
            ("row_sum", &sg.row_sum, &sc.row_sum),
            ("row_abs", &sg.row_abs, &sc.row_abs),
            ("col_sum", &sg.col_sum, &sc.col_sum),
            ("col_abs", &sg.col_abs, &sc.col_abs),
        ] {
            let a: Vec<f32> = a.iter().map(|&x| x as f32).collect();
            let b: Vec<f32> = b.iter().map(|&x| x as f32).collect();
            assert_close(&a, &b, 1e-4, &format!("salience {what} {n}×{k}"));
        }
    }
}

#[test]
fn norm_rope_swiglu_backward_match_cpu() {
    let g = gpu();
    let mut rng = Rng::new(22);
    let cpu = Cpu;
    for &(rows, dim) in &[(280, 4096), (7, 96), (33, 100)] {
        let x = rng.vec(rows * dim, 2.0);
        let w = rng.vec(dim, 1.0);
        let dy = rng.vec(rows * dim, 1.0);
        let dx0 = rng.vec(rows * dim, 1.0);
        let mut want = dx0.clone();
        cpu.rms_norm_backward(&x, rows, dim, &w, 1e-6, &dy, &mut want).unwrap();
        let mut dxg = upload(g, &dx0);
        g.rms_norm_backward(&upload(g, &x), rows, dim, &g.vector(&w).unwrap(), 1e-6, &upload(g, &dy), &mut dxg)
            .unwrap();
        assert_close(&g.read(&dxg, 0, rows * dim).unwrap(), &want, 1e-5, &format!("rms_norm_backward {rows}×{dim}"));
    }
    for &(rows, heads, hd, pos0) in &[(280, 32, 128, 0), (20, 3, 32, 7)] {
        let x = rng.vec(rows * heads * hd, 1.0);
        let mut want = x.clone();
        cpu.rope_backward(&mut want, rows, heads, hd, pos0, 10000.0).unwrap();
        let mut xg = upload(g, &x);
        g.rope_backward(&mut xg, rows, heads, hd, pos0, 10000.0).unwrap();
        assert_close(
            &g.read(&xg, 0, x.len()).unwrap(),
            &want,
            1e-5,
            &format!("rope_backward rows {rows} heads {heads} hd {hd}"),
        );
    }
    let n = 280 * 344 + 5;
    let (a, b, dh) = (rng.vec(n, 4.0), rng.vec(n, 2.0), rng.vec(n, 1.0));
    let (mut da, mut db) = (vec![0.0; n], vec![0.0; n]);
    cpu.swiglu_backward(&a, &b, &dh, n, &mut da, &mut db).unwrap();
    let (mut dag, mut dbg) = (poisoned(g, n), poisoned(g, n));
    g.swiglu_backward(&upload(g, &a), &upload(g, &b), &upload(g, &dh), n, &mut dag, &mut dbg).unwrap();
    assert_close(&g.read(&dag, 0, n).unwrap(), &da, 1e-5, "swiglu_backward da");
    assert_close(&g.read(&dbg, 0, n).unwrap(), &db, 1e-5, "swiglu_backward db");
}

#[test]
fn attention_backward_matches_cpu() {
    let g = gpu();
    let mut rng = Rng::new(23);
    let cpu = Cpu;
    // (q rows, kv rows, heads, kv heads, head dim, causal offset): the prefill of the tiny model and
    // of OpenVLA-7B, GQA, queries after a prefix, and no mask.
    for &(nq, nk, heads, kvh, hd, causal) in &[
        (37, 37, 4, 4, 32, Some(0)),
        (280, 280, 32, 32, 128, Some(0)),
        (45, 45, 6, 2, 64, Some(0)),
        (5, 20, 4, 2, 80, Some(15)),
        (17, 23, 2, 1, 96, None),
    ] {
        let (qw, kw) = (heads * hd, kvh * hd);
        let shape = AttentionShape {
            q_rows: nq,
            kv_rows: nk,
            num_heads: heads,
            num_kv_heads: kvh,
            head_dim: hd,
            causal_offset: causal,
            scale: 1.0 / (hd as f32).sqrt(),
            kv_ready: 0,
        };
        let (q, k, v) = (rng.vec(nq * qw, 2.0), rng.vec(nk * kw, 2.0), rng.vec(nk * kw, 1.0));
        let dout = rng.vec(nq * qw, 1.0);
        let mut out = vec![0.0; nq * qw];
        cpu.attention(&q, Layout::rows(qw, 0), &k, Layout::rows(kw, 0), &v, Layout::rows(kw, 0), shape, &mut out)
            .unwrap();
        let (mut dq, mut dk, mut dv) = (vec![0.0; nq * qw], vec![0.0; nk * kw], vec![0.0; nk * kw]);
        cpu.attention_backward(&q, &k, &v, &out, &dout, shape, &mut dq, &mut dk, &mut dv).unwrap();
        let (mut dqg, mut dkg, mut dvg) = (poisoned(g, nq * qw), poisoned(g, nk * kw), poisoned(g, nk * kw));
        let (qg, kg, vg, og, dog) = (upload(g, &q), upload(g, &k), upload(g, &v), upload(g, &out), upload(g, &dout));
        g.attention_backward(&qg, &kg, &vg, &og, &dog, shape, &mut dqg, &mut dkg, &mut dvg).unwrap();
        let what = format!("attention_backward q {nq} kv {nk} heads {heads}/{kvh} hd {hd} causal {causal:?}");
        assert_close(&g.read(&dqg, 0, nq * qw).unwrap(), &dq, 1e-4, &format!("{what} dq"));
        assert_close(&g.read(&dkg, 0, nk * kw).unwrap(), &dk, 1e-4, &format!("{what} dk"));
        assert_close(&g.read(&dvg, 0, nk * kw).unwrap(), &dv, 1e-4, &format!("{what} dv"));
    }
}

/// The whole Taylor pass of WP on the tiny model, GPU vs CPU: the GPU's forward rounds the
/// activations of its tensor-core products to bf16 (as inference does), so the gradients differ at
/// bf16 level; the loss must agree to 1e-2 (relative), every layer's score vectors to cosine ≥ 0.999
/// and to 5e-2 of their largest element, and both must keep the same top half of the channels in
/// at least 90 % of places.
#[test]
fn taylor_pass_matches_cpu() {
    use vla_runtime::image::{pixel_values, PreprocessorConfig};
    use vla_runtime::model::OpenVla;
    use vla_runtime::policy::open_checkpoint;
    use vla_runtime::prompt::PromptTokenizer;
    use vla_tools::prune::surgery::top_indices;
    use vla_tools::prune::taylor::{grad_sample, taylor_scores_on, TaylorVariant};

    let g = gpu();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("model");
    write_tiny(&dir, 0, Variant::Dense).unwrap();
    let (_, spec, ck) = open_checkpoint(&dir).unwrap();
    let tok = PromptTokenizer::load(&dir).unwrap();
    let pre = PreprocessorConfig::load(&dir).unwrap();
    let items = [
        ("put the eggplant in the basket", 5u64, [31872u32, 31900, 31744, 31999, 31800, 31850, 31744]),
        ("open the top drawer", 9, [31750, 31761, 31990, 31801, 31877, 31765, 31999]),
    ];
    let mc = OpenVla::load(&Cpu, &ck, &spec).unwrap();
    let mg = OpenVla::load(g, &ck, &spec).unwrap();
    let mut ws = mc.workspace(&Cpu, 64, 8).unwrap();
    let d = spec.llm.hidden;
    let batch: Vec<_> = items
        .iter()
        .map(|(ins, seed, t)| {
            let px = pixel_values(&vla_tools::sample::example_frame(320, 240, *seed), &pre).unwrap();
            let prompt = tok.prompt_ids(ins).unwrap();
            let x = mc.decoder_input(&Cpu, &mut ws, &px, &prompt, t).unwrap();
            grad_sample(x, d, prompt.len(), mc.num_patches(), t)
        })
        .collect();
    let (sc, lc) = taylor_scores_on(&Cpu, &mc, &batch, TaylorVariant::ParamFirst).unwrap();
    let (sg, lg) = taylor_scores_on(g, &mg, &batch, TaylorVariant::ParamFirst).unwrap();
    eprintln!("taylor pass: loss gpu {lg:.6} cpu {lc:.6}");
    assert!((lg - lc).abs() < 1e-2 * lc, "loss gpu {lg} vs cpu {lc}");
    for (l, (a, b)) in sg.iter().zip(&sc).enumerate() {
        for (what, x, y) in [
            ("heads", &a.heads, &b.heads),
            ("channels", &a.channels, &b.channels),
            ("channel_signed", &a.channel_signed, &b.channel_signed),
        ] {
            let xf: Vec<f32> = x.iter().map(|&v| v as f32).collect();
            let cos = cosine(&xf, y);
            let m = y.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let e = x.iter().zip(y).fold(0.0f64, |e, (p, q)| e.max((p - q).abs())) / m;
            eprintln!("layer {l} {what}: cosine {cos:.6}, max error {e:.2e} of the largest");
            assert!(cos >= 0.999 && e < 5e-2, "layer {l} {what}: cosine {cos}, max error {e}");
        }
        let half = a.channels.len() / 2;
        let (ta, tb) = (top_indices(&a.channels, half), top_indices(&b.channels, half));
        let same = ta.iter().filter(|i| tb.contains(i)).count();
        assert!(same * 10 >= half * 9, "layer {l}: top-half channels agree in {same} of {half}");
    }
}

/// The depth stages' teacher-forced evaluator (DLP's h_L, TALP's proxy) on the GPU against the CPU:
/// the final hidden states of every frame to cosine ≥ 0.999, token accuracy within one of 7 tokens
/// (bf16 products may flip a near-tie).
#[test]
fn proxy_evaluator_matches_cpu() {
    use vla_runtime::model::teacher::Positions;
    use vla_tools::prune::{calib, proxy};
    gpu();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("model");
    write_tiny(&dir, 0, Variant::Dense).unwrap();
    let m = vla_tools::sample::write_manifest(tmp.path(), 6, 96, 72, 3).unwrap();
    let c =
        calib::build(&calib::read_manifest(&m, false).unwrap(), 6, 0, 0, serde_json::json!({"kind": "jsonl"})).unwrap();
    let prep = proxy::prepare(&dir, &c, &c.samples).unwrap();
    let mut ec = proxy::evaluator_on(Device::Cpu, &dir, &c, &prep, Positions::Action(7)).unwrap();
    let mut eg = proxy::evaluator_on(Device::Cuda(0), &dir, &c, &prep, Positions::Action(7)).unwrap();
    let skip = [false, true, false, false];
    for mask in [None, Some(&skip[..])] {
        let (rc, rg) = (ec.run_all(&prep, mask).unwrap(), eg.run_all(&prep, mask).unwrap());
        for (i, (a, b)) in rc.iter().zip(&rg).enumerate() {
            let want: Vec<f64> = a.hidden.iter().map(|&v| v as f64).collect();
            let cos = cosine(&b.hidden, &want);
            eprintln!(
                "evaluator frame {i} skip {:?}: cosine {cos:.6}, acc gpu {} cpu {}",
                mask.is_some(),
                b.metrics.acc,
                a.metrics.acc
            );
            assert!(cos >= 0.999, "frame {i}: hidden cosine {cos}");
            assert!(
                (a.metrics.acc - b.metrics.acc).abs() <= 1.0 / 7.0 + 1e-9,
                "frame {i}: token accuracy {} vs {}",
                b.metrics.acc,
                a.metrics.acc
            );
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Timings with OpenVLA-7B shapes (random bf16 weights made on the GPU). Not a pass/fail test:
// `cargo test --release --features cuda --test cuda_backend -- --ignored --nocapture openvla7b`;
// `VLA_BENCH_OUT=file.md` also writes the table there.

mod timing {
    use super::*;
    use vla_runtime::backend::cuda::cudarc::cublas::sys::cublasOperation_t;
    use vla_runtime::backend::cuda::cudarc::cublas::{CudaBlas, Gemm, GemmConfig};
    use vla_runtime::backend::cuda::cudarc::driver::sys::CUevent_flags;
    use vla_runtime::backend::cuda::CudaMat;

    fn median(mut v: Vec<f64>) -> f64 {
        v.sort_by(|a, b| a.partial_cmp(b).unwrap());
        v[v.len() / 2]
    }

    /// Median device time of one call of `f` (ms), after `warm` untimed runs. Each sample times
    /// 8 calls queued back to back, so the host's launch cost stays off the device's clock.
    fn time_ms(g: &Cuda, warm: usize, reps: usize, f: &mut dyn FnMut(usize)) -> f64 {
        const BATCH: usize = 8;
        let ctx = g.context();
        for i in 0..warm {
            f(i);
        }
        let mut v = Vec::new();
        for i in 0..reps {
            let e0 = ctx.new_event(Some(CUevent_flags::CU_EVENT_DEFAULT)).unwrap();
            let e1 = ctx.new_event(Some(CUevent_flags::CU_EVENT_DEFAULT)).unwrap();
            e0.record(g.stream()).unwrap();
            for b in 0..BATCH {
                f(i * BATCH + b);
            }
            e1.record(g.stream()).unwrap();
            v.push(e0.elapsed_ms(&e1).unwrap() as f64 / BATCH as f64);
        }
        g.synchronize().unwrap();
        median(v)
    }

    /// `f` run once (warm-up: tuner, tables), then recorded as the backend's graph `key` (through
    /// `graph_begin`, so what the backend overlaps on its second stream is overlapped in the graph
    /// too, as in a recorded action); replay with `replay(g, key)`.
    fn record(g: &Cuda, key: u64, f: &mut dyn FnMut()) -> u64 {
        f();
        g.synchronize().unwrap();
        assert!(g.graph_begin(key).unwrap(), "graph recording is off (VLA_CUDA_GRAPHS): the timing needs it on");
        f();
        g.graph_end(key).unwrap();
        key
    }

    fn replay(g: &Cuda, key: u64) {
        assert!(g.graph_replay(key).unwrap(), "graph {key:#x} is missing");
    }

    struct Layer {
        q: CudaMat,
        k: CudaMat,
        v: CudaMat,
        o: CudaMat,
        gate: CudaMat,
        up: CudaMat,
        down: CudaMat,
        kc: CudaBuf,
        vc: CudaBuf,
        /// Query (= KV) heads and MLP width of this layer (pruned layers have fewer).
        heads: usize,
        f: usize,
    }

    /// `n` decoder layers of `heads` heads and MLP width `f` (hidden 4096, head dim 128), random
    /// weights made on the GPU, KV caches of `max_seq` rows filled with 0.01.
    fn make_layers(g: &Cuda, n: usize, heads: usize, f: usize, max_seq: usize, seed0: u64) -> Vec<Layer> {
        let (d, qd, s) = (4096usize, heads * 128, 0.02f32);
        // Any column count (pruned MLP widths such as 3302 are not multiples of 8).
        let mat = |r: usize, c: usize, seed: u64| {
            vla_runtime::backend::cuda::floor::random_matrix_any(g, r, c, seed, s).unwrap()
        };
        (0..n)
            .map(|i| {
                let seed = seed0 + 1000 * i as u64;
                let mut kc = g.alloc(max_seq * qd).unwrap();
                let mut vc = g.alloc(max_seq * qd).unwrap();
                g.fill_bits(&mut kc, 0x3c23_d70a).unwrap(); // 0.01: not zeros
                g.fill_bits(&mut vc, 0x3c23_d70a).unwrap();
                Layer {
                    q: mat(qd, d, seed + 1),
                    k: mat(qd, d, seed + 2),
                    v: mat(qd, d, seed + 3),
                    o: mat(d, qd, seed + 4),
                    gate: mat(f, d, seed + 5),
                    up: mat(f, d, seed + 6),
                    down: mat(d, f, seed + 7),
                    kc,
                    vc,
                    heads,
                    f,
                }
            })
            .collect()
    }

    /// Device copy bandwidth (bytes read + written), 1 GiB each way: the driver's copy (ms, GB/s)
    /// and our copy2d kernel (GB/s).
    fn copy_bandwidth(g: &Cuda) -> (f64, f64, f64) {
        let n = 1usize << 28;
        let src = g.alloc(n).unwrap();
        let mut dst = g.alloc(n).unwrap();
        let (sp, dp, st) = (g.buf_ptr(&src), g.buf_ptr(&dst), g.stream().clone());
        let t_copy = time_ms(g, 3, 20, &mut |_| unsafe {
            vla_runtime::backend::cuda::cudarc::driver::result::memcpy_dtod_async(dp, sp, 4 * n, st.cu_stream())
                .unwrap();
        });
        let t_copy2 = time_ms(g, 3, 20, &mut |_| {
            g.copy(&src, Layout::rows(4096, 0), n / 4096, 4096, &mut dst, Layout::rows(4096, 0)).unwrap()
        });
        (t_copy, 8.0 * n as f64 / t_copy / 1e6, 8.0 * n as f64 / t_copy2 / 1e6)
    }

    /// The one-row products at the 7B's and width 70 %'s shapes and a sweep of row counts, on the
    /// FMA GEMV and on the TMA GEMV (`Switch::GemvTma`) at four ring and grid settings, each eager
    /// (8 launches between two events) and replayed from a graph of 8, rotating over enough weight copies that none sits
    /// in L2. Prints µs and % of copy bandwidth; asserts nothing about speed.
    #[test]
    #[ignore = "GPU timing of the one-row products (FMA against TMA GEMV); run with --ignored"]
    fn gemv_tma_timing() {
        let g = gpu();
        let info = g.info().clone();
        eprintln!("device: {} ({}, {} SMs)", info.name, info.arch, info.sms);
        let (_, copy_bw, _) = copy_bandwidth(g);
        eprintln!("copy {copy_bw:.0} GB/s");
        let mut rng = Rng::new(77);
        let x = upload(g, &rng.vec(16384, 1.0));
        let (tma0, setting0) = (g.switch(Switch::GemvTma), g.gemv_tma_setting());
        let mut key = 0x7e00u64;
        let mut shapes: Vec<(String, usize, usize, bool)> = vec![
            ("7B q/k/v/o".into(), 4096, 4096, false),
            ("7B gate|up".into(), 11008, 4096, true),
            ("7B down".into(), 4096, 11008, false),
            ("lm_head".into(), 32064, 4096, false),
            ("w70 q".into(), 1280, 4096, false),
            ("w70 o".into(), 4096, 1280, false),
            ("w70 gate|up".into(), 3304, 4096, true),
            ("w70 down".into(), 4096, 3304, false),
        ];
        for k in [1280usize, 4096] {
            for n in [1024usize, 2048, 8192, 16384] {
                shapes.push((format!("rows sweep K {k}"), n, k, false));
            }
        }
        for (name, n, k, dual) in shapes {
            let bytes = 2.0 * (n * k) as f64 * if dual { 2.0 } else { 1.0 };
            let copies = ((256e6 / bytes).ceil() as usize).clamp(2, 32);
            let ws: Vec<(CudaMat, CudaMat)> = (0..copies)
                .map(|i| {
                    let s = 1.0 / (k as f32).sqrt();
                    (
                        g.random_matrix(n, k, 900 + 2 * i as u64, s).unwrap(),
                        g.random_matrix(n, k, 901 + 2 * i as u64, s).unwrap(),
                    )
                })
                .collect();
            let mut y = g.alloc(n).unwrap();
            let mut product = |i: usize| {
                let (w, u) = &ws[i % copies];
                if dual {
                    g.gate_up_silu(&x, 1, w, u, &mut y).unwrap()
                } else {
                    let (xl, yl) = (Layout::rows(k, 0), Layout::rows(n, 0));
                    g.linear(&x, xl, 1, w, None, Activation::None, None, false, &mut y, yl).unwrap()
                }
            };
            let mut cells = Vec::new();
            // The FMA GEMV, then the TMA GEMV's (ring KB, blocks per multiprocessor) settings.
            for (tma, ring, blocks) in [(false, 0, 0), (true, 64, 2), (true, 32, 2), (true, 32, 4), (true, 64, 1)] {
                g.set_switch(Switch::GemvTma, tma);
                if tma {
                    g.set_gemv_tma(ring, blocks);
                }
                let eager = time_ms(g, 3, 32, &mut product);
                key += 1;
                let graph = record(g, key, &mut || (0..8).for_each(&mut product));
                let replayed = time_ms(g, 2, 16, &mut |_| replay(g, graph)) / 8.0;
                let pct = |t: f64| 100.0 * bytes / t / 1e6 / copy_bw;
                cells.push(format!(
                    "{} eager {:.1} µs ({:.1} %), graph {:.1} µs ({:.1} %)",
                    if tma { format!("TMA {ring} KB × {blocks}") } else { "FMA".into() },
                    eager * 1e3,
                    pct(eager),
                    replayed * 1e3,
                    pct(replayed)
                ));
            }
            eprintln!("GEMV {name} {n}×{k}{}: {}", if dual { " dual" } else { "" }, cells.join("; "));
        }
        g.set_switch(Switch::GemvTma, tma0);
        g.set_gemv_tma(setting0.0, setting0.1);
    }

    #[test]
    #[ignore = "GPU timing with OpenVLA-7B shapes (13 GB of weights); run with --ignored"]
    fn openvla7b_timing() {
        let g = gpu();
        let mut out = Vec::<String>::new();
        let mut line = |s: String| {
            eprintln!("{s}");
            out.push(s);
        };
        let info = g.info().clone();
        line(format!("device: {} ({}, {} SMs)", info.name, info.arch, info.sms));
        let (d, heads, hd, f, vocab, nl) = (4096usize, 32usize, 128usize, 11008usize, 32064usize, 32usize);
        let max_seq = 320;
        let st = g.stream().clone();

        let (t_copy, copy_bw, copy2_bw) = copy_bandwidth(g);
        line(format!("device copy 1 GiB (cuMemcpyDtoD): {t_copy:.3} ms = {copy_bw:.0} GB/s (read + write); copy2d kernel {copy2_bw:.0} GB/s"));

        // A 7B decoder with random weights.
        let t0 = std::time::Instant::now();
        let s = 0.02f32;
        let layers = make_layers(g, nl, heads, f, max_seq, 0);
        let lm_head = g.random_matrix(vocab, d, 99, s).unwrap();
        let embed = g.random_matrix(vocab, d, 98, s).unwrap();
        let norm = g.vector(&vec![1.0f32; d]).unwrap();
        g.synchronize().unwrap();
        line(format!("7B decoder weights generated on the GPU in {:.1} s", t0.elapsed().as_secs_f64()));
        let mut rng = Rng::new(11);
        let t = 280; // prefill length (256 patches + 24 prompt ids)
        let mut h = upload(g, &rng.vec(max_seq * d, 1.0));
        let mut a = g.alloc(max_seq * d).unwrap();
        let mut q = g.alloc(max_seq * d).unwrap();
        let mut q_next = g.alloc(max_seq * d).unwrap();
        let mut o = g.alloc(max_seq * d).unwrap();
        let mut mlp = g.alloc(max_seq * f).unwrap();
        let mut y = g.alloc(d).unwrap();
        let mut logits = g.alloc(vocab).unwrap();
        let mut ids = g.alloc_ids(8).unwrap();
        g.write_ids(&mut ids, 0, &[1, 2, 3, 4, 5, 6, 7, 8]).unwrap();
        let mut ids_out = g.alloc_ids(8).unwrap();

        let mut layers = layers;
        // One forward over `rows` rows at `pos0`, exactly as model/llama.rs runs it (`gemv_only`:
        // the same products on the normed rows in `a`, nothing else).
        // `head`: the final norm, lm_head and argmax after the layers. `parts` (not `gemv_only`):
        // bit 0 the norm + q|k|v + RoPE, bit 1 the attention, bit 2 the rest (o and the MLP), so
        // a layer's parts can be timed apart (7: the whole layer).
        let mut forward_parts = |rows: usize,
                                 pos0: usize,
                                 layers: &mut Vec<Layer>,
                                 h: &mut CudaBuf,
                                 gemv_only: bool,
                                 head: bool,
                                 parts: u8| {
            let dense = Layout::rows(d, 0);
            // The whole layer (parts 7) runs each layer's rest with the next layer's q|k|v, as
            // model/llama.rs does (one launch on CUDA: the decode chain's fourth phase).
            let fuse = parts == 7 && !gemv_only;
            // The attention inside the layer's launch where the backend runs it so
            // (`Switch::ChainAttn`, `Switch::ChainTmaAttn`), as model/llama.rs calls it, with the
            // next q|k|v into the other q buffer (then the two swap, and back at the end).
            let fuse_att = !gemv_only && parts & 6 == 6 && g.fuses_attention(rows);
            let mut qkv_done = false;
            let mut swapped = false;
            for i in 0..layers.len() {
                let (cur, rest) = layers.split_at_mut(i + 1);
                let l = &mut cur[i];
                let (heads, f) = (l.heads, l.f);
                let qdense = Layout::rows(heads * hd, 0);
                let outs = [
                    (&mut q, qdense),
                    (&mut l.kc, Layout::rows(heads * hd, pos0)),
                    (&mut l.vc, Layout::rows(heads * hd, pos0)),
                ];
                let shape = AttentionShape {
                    q_rows: rows,
                    kv_rows: pos0 + rows,
                    num_heads: heads,
                    num_kv_heads: heads,
                    head_dim: hd,
                    causal_offset: Some(pos0),
                    scale: 1.0 / (hd as f32).sqrt(),
                    kv_ready: pos0,
                };
                if gemv_only {
                    g.linear3(&a, dense, rows, [&l.q, &l.k, &l.v], outs).unwrap();
                } else {
                    let rope = RopeSpec { heads, kv_heads: heads, head_dim: hd, pos0, theta: 10000.0 };
                    if parts & 1 != 0 && !qkv_done {
                        g.rms_qkv_rope(h, rows, d, (&norm, 1e-6), &mut a, [&l.q, &l.k, &l.v], outs, rope).unwrap();
                    }
                    if parts & 2 != 0 && !fuse_att {
                        g.attention(&q, qdense, &l.kc, qdense, &l.vc, qdense, shape, &mut o).unwrap();
                    }
                }
                if gemv_only {
                    g.linear(&o, qdense, rows, &l.o, None, Activation::None, None, true, h, dense).unwrap();
                    g.gate_up_silu(&a, rows, &l.gate, &l.up, &mut mlp).unwrap();
                    g.linear(&mlp, Layout::rows(f, 0), rows, &l.down, None, Activation::None, None, true, h, dense)
                        .unwrap();
                } else if parts & 4 != 0 {
                    let ws = [&l.gate, &l.up, &l.down];
                    let dims = (heads * hd, d, f);
                    qkv_done = fuse && !rest.is_empty();
                    // The next q|k|v into the other q buffer, as model/llama.rs writes it.
                    let next = rest.first_mut().filter(|_| qkv_done).map(|n| NextQkv {
                        norm: (&norm, 1e-6),
                        ws: [&n.q, &n.k, &n.v],
                        outs: [
                            (&mut q_next, Layout::rows(n.heads * hd, 0)),
                            (&mut n.kc, Layout::rows(n.heads * hd, pos0)),
                            (&mut n.vc, Layout::rows(n.heads * hd, pos0)),
                        ],
                        rope: RopeSpec { heads: n.heads, kv_heads: n.heads, head_dim: hd, pos0, theta: 10000.0 },
                    });
                    let norm2 = (&norm, 1e-6);
                    if fuse_att {
                        let att = AttnInputs { q: (&q, qdense), k: (&l.kc, qdense), v: (&l.vc, qdense), shape };
                        g.attention_out_mlp(att, &mut o, rows, dims, &l.o, norm2, &mut a, ws, &mut mlp, h, next)
                            .unwrap();
                    } else if let Some(next) = next {
                        g.attn_out_mlp_qkv(&o, rows, dims, &l.o, norm2, &mut a, ws, &mut mlp, h, next).unwrap();
                    } else {
                        g.attn_out_mlp(&o, rows, dims, &l.o, norm2, &mut a, ws, &mut mlp, h).unwrap();
                    }
                    if qkv_done {
                        std::mem::swap(&mut q, &mut q_next);
                        swapped = !swapped;
                    }
                }
            }
            if swapped {
                std::mem::swap(&mut q, &mut q_next);
            }
            if !head {
                return;
            }
            if !gemv_only {
                g.rms_norm(h, rows - 1, 1, d, &norm, 1e-6, &mut y).unwrap();
            }
            g.linear(&y, dense, 1, &lm_head, None, Activation::None, None, false, &mut logits, Layout::rows(vocab, 0))
                .unwrap();
            if !gemv_only {
                g.argmax(&logits, vocab, &mut ids_out, 0).unwrap();
            }
        };
        let mut forward_layers =
            |rows: usize, pos0: usize, layers: &mut Vec<Layer>, h: &mut CudaBuf, gemv_only: bool, head: bool| {
                forward_parts(rows, pos0, layers, h, gemv_only, head, 7)
            };
        let mut forward = |rows: usize, pos0: usize, layers: &mut Vec<Layer>, h: &mut CudaBuf, gemv_only: bool| {
            forward_layers(rows, pos0, layers, h, gemv_only, true)
        };
        let bytes_step = 2.0 * (nl * (4 * d * d + 3 * d * f) + vocab * d) as f64;

        let t_prefill = time_ms(g, 2, 10, &mut |_| forward(t, 0, &mut layers, &mut h, false));
        let prefill_flops =
            2.0 * t as f64 * (nl * (4 * d * d + 3 * d * f)) as f64 + 4.0 * (d * nl) as f64 * (t * (t + 1) / 2) as f64;
        line(format!("7B prefill T={t}: {t_prefill:.2} ms ({:.0} TFLOP/s)", prefill_flops / t_prefill / 1e9));
        // The prefill recorded as a graph (with the settings of the moment) and replayed, its
        // median: recorded, the q, k and v products overlap on the backend's streams (VLA_STREAMS,
        // default 3).
        let mut prefill_ms = |key: u64| {
            let graph = record(g, key, &mut || forward(t, 0, &mut layers, &mut h, false));
            time_ms(g, 2, 10, &mut |_| replay(g, graph))
        };
        let t_prefill_graph = prefill_ms(0x7b02);
        // And with q on one stream, k then v on the second (VLA_STREAMS=2), on the same machine.
        let streams = g.streams();
        let other = if streams == 2 { 3 } else { 2 };
        g.set_streams(other);
        let t_prefill_other = prefill_ms(0x7b08);
        g.set_streams(streams);
        // And with the Hopper GEMM tiles launched plainly (or programmatically, the other way
        // round from this run's VLA_PDL_GEMM).
        let pdl_gemm = g.switch(Switch::PdlGemm);
        g.set_switch(Switch::PdlGemm, !pdl_gemm);
        let t_prefill_pdl = prefill_ms(0x7b0e);
        g.set_switch(Switch::PdlGemm, pdl_gemm);
        let launched = |on: bool| if on { "programmatic" } else { "plain" };
        // And the MLP's activations through f32 and a conversion pass (or straight to bf16, the
        // other way round from this run's VLA_MLP_HANDOFF).
        let handoff = g.switch(Switch::MlpHandoff);
        g.set_switch(Switch::MlpHandoff, !handoff);
        let t_prefill_handoff = prefill_ms(0x7b0f);
        g.set_switch(Switch::MlpHandoff, handoff);
        let handed = |on: bool| if on { "bf16 from the gate|up epilogue" } else { "f32, then converted" };
        // And q|k|v as three launches (or grouped where measured faster, the other way round from
        // this run's VLA_GEMM_GROUPED).
        let grouped = g.switch(Switch::GemmGrouped);
        g.set_switch(Switch::GemmGrouped, !grouped);
        let t_prefill_grouped = prefill_ms(0x7b10);
        g.set_switch(Switch::GemmGrouped, grouped);
        let qkv_as = |on: bool| if on { "one grouped launch where faster" } else { "three launches" };
        line(format!(
            "7B prefill T={t} (CUDA graph replay, q|k|v on {streams} streams): {t_prefill_graph:.2} ms ({:.0} TFLOP/s); on {other} streams {t_prefill_other:.2} ms; GEMM launches {} (this run's), {} {t_prefill_pdl:.2} ms; MLP activations {} (this run's), {} {t_prefill_handoff:.2} ms; q|k|v {} (this run's), {} {t_prefill_grouped:.2} ms",
            prefill_flops / t_prefill_graph / 1e9,
            launched(pdl_gemm),
            launched(!pdl_gemm),
            handed(handoff),
            handed(!handoff),
            qkv_as(grouped),
            qkv_as(!grouped)
        ));
        let t_dec = time_ms(g, 3, 20, &mut |_| {
            g.embed(&embed, &ids, 0, 1, &mut h, 0).unwrap();
            forward(1, t, &mut layers, &mut h, false)
        });
        line(format!(
            "7B decode step (eager, ctx {}): {t_dec:.3} ms = {:.0} GB/s weights, {:.1} % of copy bandwidth",
            t + 1,
            bytes_step / t_dec / 1e6,
            100.0 * bytes_step / t_dec / 1e6 / copy_bw
        ));
        let t_gemv = time_ms(g, 3, 20, &mut |_| forward(1, t, &mut layers, &mut h, true));
        line(format!(
            "7B decode products only (4 GEMV launches × 32 + lm_head, {:.2} GB): {t_gemv:.3} ms = {:.0} GB/s = {:.1} % of copy bandwidth",
            bytes_step / 1e9,
            bytes_step / t_gemv / 1e6,
            100.0 * bytes_step / t_gemv / 1e6 / copy_bw
        ));
        // The same decode step recorded as a CUDA graph (with the settings of the moment) and
        // replayed: its median.
        let mut step_ms = |key: u64| {
            let graph = record(g, key, &mut || {
                g.embed(&embed, &ids, 0, 1, &mut h, 0).unwrap();
                forward(1, t, &mut layers, &mut h, false);
            });
            time_ms(g, 3, 20, &mut |_| replay(g, graph))
        };
        let t_graph = step_ms(0x7b01);
        line(format!(
            "7B decode step (CUDA graph replay): {t_graph:.3} ms = {:.1} % of copy bandwidth; 6 steps {:.2} ms",
            100.0 * bytes_step / t_graph / 1e6 / copy_bw,
            6.0 * t_graph
        ));
        // The decode chain with its fourth phase (the next layer's q|k|v) the other way round from
        // this run's setting (VLA_CHAIN_QKV, off by default).
        let qkv_default = g.switch(Switch::ChainQkv);
        g.set_switch(Switch::ChainQkv, !qkv_default);
        let t_other = step_ms(0x7b03);
        g.set_switch(Switch::ChainQkv, qkv_default);
        line(format!(
            "7B decode step (CUDA graph replay, the next layer's q|k|v in the chain: {}): {t_other:.3} ms",
            if qkv_default { "no" } else { "yes" }
        ));
        // How much of each next row the chain pulls into L2 before a barrier (bytes; the default
        // first, restored after).
        let pf_default = g.chain_prefetch();
        let pf_sweep: Vec<usize> = [0usize, 256, 512, 1024, 2048].into_iter().filter(|&b| b != pf_default).collect();
        let mut cells = Vec::new();
        for (i, &pf) in pf_sweep.iter().enumerate() {
            g.set_chain_prefetch(pf);
            cells.push(format!("{pf} B {:.3} ms", step_ms(0x7b04 + i as u64)));
        }
        g.set_chain_prefetch(pf_default);
        line(format!(
            "7B decode step (CUDA graph replay) by the chain's prefetch per next row: {pf_default} B (this run's) {t_graph:.3} ms, {}",
            cells.join(", ")
        ));
        // The chain's and the q|k|v GEMV's task order with VLA_GEMV_BALANCE the other way round
        // from this run's (off by default: then each takes its own rule, VLA_QKV_BALANCE and
        // VLA_CHAIN_BALANCE_ROUNDS; on: both balanced).
        let bal_default = g.switch(Switch::GemvBalance);
        let bal_name = |on: bool| if on { "both balanced" } else { "each its own rule" };
        g.set_switch(Switch::GemvBalance, !bal_default);
        let t_bal = step_ms(0x7b09);
        g.set_switch(Switch::GemvBalance, bal_default);
        line(format!(
            "7B decode step (CUDA graph replay) by task order: {} (this run's) {t_graph:.3} ms, {} {t_bal:.3} ms",
            bal_name(bal_default),
            bal_name(!bal_default)
        ));
        // The decode attention's cached rows loaded after its wait (VLA_ATTN_EARLY_KV=0) instead
        // of before, while the q|k|v product still runs.
        let ekv = g.switch(Switch::AttnEarlyKv);
        let when = |early: bool| if early { "before its wait" } else { "after its wait" };
        g.set_switch(Switch::AttnEarlyKv, !ekv);
        let t_ekv = step_ms(0x7b0d);
        g.set_switch(Switch::AttnEarlyKv, ekv);
        line(format!(
            "7B decode step (CUDA graph replay) by when the attention loads its cached rows: {} (this run's) {t_graph:.3} ms, {} {t_ekv:.3} ms",
            when(ekv),
            when(!ekv)
        ));
        // How much of each o row the chain pulls into L2 while the attention still runs (bytes;
        // 16384 covers every row of a 4096-wide attention output).
        let pfo_default = g.chain_prefetch_o();
        let pfo_sweep = [0usize, 4096, 16384];
        let mut cells = Vec::new();
        for (i, &pf) in pfo_sweep.iter().enumerate() {
            g.set_chain_prefetch_o(pf);
            cells.push(format!("{pf} B {:.3} ms", step_ms(0x7b0a + i as u64)));
        }
        g.set_chain_prefetch_o(pfo_default);
        line(format!(
            "7B decode step (CUDA graph replay) by the o rows' prefetch during the attention: {pfo_default} B (this run's) {t_graph:.3} ms, {}",
            cells.join(", ")
        ));

        // Pruned layers (Table III's width 50 % and 70 %: heads 16 and 10, MLP 5504 and 3302), 8 of
        // each (> L2), one decode step of those layers alone recorded as a graph: what a layer
        // costs when its products are small, against its bytes at copy bandwidth.
        for (name, ph, pf) in [("width 50 %", 16usize, 5504usize), ("width 70 %", 10, 3302)] {
            let mut small = make_layers(g, 8, ph, pf, max_seq, 5000);
            let bytes = 2.0 * 8.0 * (4 * ph * hd * d + 3 * d * pf) as f64;
            g.synchronize().unwrap();
            let graph = record(g, 0x7b10 + ph as u64, &mut || forward_parts(1, t, &mut small, &mut h, false, false, 7));
            let tg = time_ms(g, 3, 20, &mut |_| replay(g, graph));
            g.set_switch(Switch::ChainQkv, !qkv_default);
            let graph = record(g, 0x7b20 + ph as u64, &mut || forward_parts(1, t, &mut small, &mut h, false, false, 7));
            let tg_other = time_ms(g, 3, 20, &mut |_| replay(g, graph));
            g.set_switch(Switch::ChainQkv, qkv_default);
            let mut pf_cells = Vec::new();
            for (i, &pf) in pf_sweep.iter().enumerate() {
                g.set_chain_prefetch(pf);
                let graph = record(g, 0x7b30 + 8 * ph as u64 + i as u64, &mut || {
                    forward_parts(1, t, &mut small, &mut h, false, false, 7)
                });
                pf_cells.push(format!("{pf} B {:.1} µs", time_ms(g, 3, 20, &mut |_| replay(g, graph)) * 1e3 / 8.0));
            }
            g.set_chain_prefetch(pf_default);
            g.set_switch(Switch::GemvBalance, !bal_default);
            let graph = record(g, 0x7b40 + ph as u64, &mut || forward_parts(1, t, &mut small, &mut h, false, false, 7));
            let tg_bal = time_ms(g, 3, 20, &mut |_| replay(g, graph));
            g.set_switch(Switch::GemvBalance, bal_default);
            let mut pfo_cells = Vec::new();
            for (i, &pf) in pfo_sweep.iter().enumerate() {
                g.set_chain_prefetch_o(pf);
                let graph = record(g, 0x7b80 + 4 * ph as u64 + i as u64, &mut || {
                    forward_parts(1, t, &mut small, &mut h, false, false, 7)
                });
                pfo_cells.push(format!("{pf} B {:.1} µs", time_ms(g, 3, 20, &mut |_| replay(g, graph)) * 1e3 / 8.0));
            }
            g.set_chain_prefetch_o(pfo_default);
            let tp = time_ms(g, 3, 20, &mut |_| forward_parts(1, t, &mut small, &mut h, true, false, 7));
            line(format!(
                "pruned decode layer, {name} ({ph} heads, MLP {pf}, {:.1} MB): graph {:.1} µs/layer = {:.1} % of copy ({:.1} µs with the next q|k|v {}; {:.1} µs in the {} task order; the chain's prefetch per next row {pf_default} B, else {}; per o row during the attention {pfo_default} B, else {}); products only (eager) {:.1} µs/layer = {:.1} % of copy",
                bytes / 8.0 / 1e6,
                tg * 1e3 / 8.0,
                100.0 * bytes / tg / 1e6 / copy_bw,
                tg_other * 1e3 / 8.0,
                if qkv_default { "apart" } else { "in the chain" },
                tg_bal * 1e3 / 8.0,
                bal_name(!bal_default),
                pf_cells.join(", "),
                pfo_cells.join(", "),
                tp * 1e3 / 8.0,
                100.0 * bytes / tp / 1e6 / copy_bw
            ));
            // The layer's parts alone, each recorded as a graph over the 8 layers: what each costs
            // in place, against its bytes (the differences to the whole layer: what overlaps).
            let qkv_mb = 2.0 * (3 * ph * hd * d) as f64 / 1e6;
            let rest_mb = bytes / 8.0 / 1e6 - qkv_mb;
            let mut cells = Vec::new();
            for (part, mask, mb) in [
                ("norm + q|k|v + RoPE", 1u8, qkv_mb),
                ("+ attention", 3, qkv_mb),
                ("attention", 2, 0.0),
                ("o + norm + gate|up + down", 4, rest_mb),
                ("attention + o + MLP", 6, rest_mb),
            ] {
                let key = 0x7c00 + 16 * ph as u64 + mask as u64;
                let graph = record(g, key, &mut || forward_parts(1, t, &mut small, &mut h, false, false, mask));
                let us = time_ms(g, 3, 20, &mut |_| replay(g, graph)) * 1e3 / 8.0;
                let pct = if mb > 0.0 {
                    format!(" ({:.1} % of copy)", 100.0 * mb / us / copy_bw * 1e3)
                } else {
                    String::new()
                };
                cells.push(format!("{part} {us:.1} µs{pct}"));
            }
            g.set_switch(Switch::AttnEarlyKv, !ekv);
            let graph = record(g, 0x7c00 + 16 * ph as u64 + 8, &mut || {
                forward_parts(1, t, &mut small, &mut h, false, false, 3)
            });
            let us = time_ms(g, 3, 20, &mut |_| replay(g, graph)) * 1e3 / 8.0;
            g.set_switch(Switch::AttnEarlyKv, ekv);
            cells.push(format!("+ attention with its cached rows {} {us:.1} µs", when(!ekv)));
            line(format!("  {name} layer parts (graph, per layer): {}", cells.join("; ")));
            // The same layers' prefill (T rows from position 0), whole and in parts, against the
            // layer's GEMM FLOPs: where a narrow layer's prefill time goes.
            let flops = 2.0 * t as f64 * (4 * ph * hd * d + 3 * d * pf) as f64;
            let mut cells = Vec::new();
            for (part, mask) in
                [("whole", 7u8), ("norm + q|k|v + RoPE", 1), ("attention", 2), ("o + norm + gate|up + down", 4)]
            {
                let key = 0x7d00 + 16 * ph as u64 + mask as u64;
                let graph = record(g, key, &mut || forward_parts(t, 0, &mut small, &mut h, false, false, mask));
                let us = time_ms(g, 2, 10, &mut |_| replay(g, graph)) * 1e3 / 8.0;
                let rate = if mask == 7 {
                    format!(" ({:.0} TFLOP/s of the layer's products)", flops / us / 1e6)
                } else {
                    String::new()
                };
                cells.push(format!("{part} {us:.1} µs{rate}"));
            }
            g.set_switch(Switch::PdlGemm, !pdl_gemm);
            let graph = record(g, 0x7d00 + 16 * ph as u64 + 8, &mut || {
                forward_parts(t, 0, &mut small, &mut h, false, false, 7)
            });
            let us = time_ms(g, 2, 10, &mut |_| replay(g, graph)) * 1e3 / 8.0;
            g.set_switch(Switch::PdlGemm, pdl_gemm);
            cells.push(format!("whole with {} GEMM launches {us:.1} µs", launched(!pdl_gemm)));
            g.set_switch(Switch::GemmGrouped, !grouped);
            for (part, mask) in [("whole", 7u8), ("norm + q|k|v + RoPE", 1)] {
                let graph = record(g, 0x7d00 + 16 * ph as u64 + 9 + mask as u64, &mut || {
                    forward_parts(t, 0, &mut small, &mut h, false, false, mask)
                });
                let us = time_ms(g, 2, 10, &mut |_| replay(g, graph)) * 1e3 / 8.0;
                cells.push(format!("{part} with q|k|v as {} {us:.1} µs", qkv_as(!grouped)));
            }
            g.set_switch(Switch::GemmGrouped, grouped);
            line(format!("  {name} prefill T={t} (graph, per layer): {}", cells.join("; ")));
        }

        // Per-shape GEMV bandwidth, rotating over the 32 layers (each matrix > L2 on its own pass).
        let x = upload(g, &rng.vec(f, 1.0));
        let mut yv = g.alloc(2 * f).unwrap();
        for (name, pick, n_, k_) in [
            ("q/k/v/o 4096×4096", 0usize, d, d),
            ("gate+up (dual) 2×11008×4096", 1, f, d),
            ("down 4096×11008", 2, d, f),
        ] {
            let tm = time_ms(g, 3, 32, &mut |i| {
                let l = &layers[i % nl];
                match pick {
                    0 => g
                        .linear(
                            &x,
                            Layout::rows(k_, 0),
                            1,
                            &l.q,
                            None,
                            Activation::None,
                            None,
                            false,
                            &mut yv,
                            Layout::rows(n_, 0),
                        )
                        .unwrap(),
                    1 => g.gate_up_silu(&x, 1, &l.gate, &l.up, &mut yv).unwrap(),
                    _ => g
                        .linear(
                            &x,
                            Layout::rows(k_, 0),
                            1,
                            &l.down,
                            None,
                            Activation::None,
                            None,
                            false,
                            &mut yv,
                            Layout::rows(n_, 0),
                        )
                        .unwrap(),
                }
            });
            let bytes = 2.0 * (n_ * k_) as f64 * if pick == 1 { 2.0 } else { 1.0 };
            line(format!(
                "  GEMV {name}: {:.1} µs = {:.0} GB/s ({:.1} % of copy)",
                tm * 1e3,
                bytes / tm / 1e6,
                100.0 * bytes / tm / 1e6 / copy_bw
            ));
        }
        // The decoder's q, k and v in one launch with the RMSNorm folded in, as a decode step runs them.
        let tm = time_ms(g, 3, 32, &mut |i| {
            let l = &mut layers[i % nl];
            let outs = [(&mut q, Layout::rows(d, 0)), (&mut l.kc, Layout::rows(d, t)), (&mut l.vc, Layout::rows(d, t))];
            g.rms_linear3(&h, 1, d, (&norm, 1e-6), &mut a, [&l.q, &l.k, &l.v], outs).unwrap()
        });
        let bytes = 2.0 * (3 * d * d) as f64;
        line(format!(
            "  GEMV RMSNorm + q|k|v (one launch) 3×4096×4096: {:.1} µs = {:.0} GB/s ({:.1} % of copy)",
            tm * 1e3,
            bytes / tm / 1e6,
            100.0 * bytes / tm / 1e6 / copy_bw
        ));
        // The same with q and k stored rotated (what a decode step runs).
        let tm = time_ms(g, 3, 32, &mut |i| {
            let l = &mut layers[i % nl];
            let outs = [(&mut q, Layout::rows(d, 0)), (&mut l.kc, Layout::rows(d, t)), (&mut l.vc, Layout::rows(d, t))];
            let rope = RopeSpec { heads, kv_heads: heads, head_dim: hd, pos0: t, theta: 10000.0 };
            g.rms_qkv_rope(&h, 1, d, (&norm, 1e-6), &mut a, [&l.q, &l.k, &l.v], outs, rope).unwrap()
        });
        line(format!(
            "  GEMV RMSNorm + q|k|v + RoPE (one launch) 3×4096×4096: {:.1} µs = {:.0} GB/s ({:.1} % of copy)",
            tm * 1e3,
            bytes / tm / 1e6,
            100.0 * bytes / tm / 1e6 / copy_bw
        ));
        let tm = time_ms(g, 3, 20, &mut |_| {
            g.linear(
                &x,
                Layout::rows(d, 0),
                1,
                &lm_head,
                None,
                Activation::None,
                None,
                false,
                &mut logits,
                Layout::rows(vocab, 0),
            )
            .unwrap()
        });
        let bytes = 2.0 * (vocab * d) as f64;
        line(format!(
            "  GEMV lm_head 32064×4096: {:.1} µs = {:.0} GB/s ({:.1} % of copy)",
            tm * 1e3,
            bytes / tm / 1e6,
            100.0 * bytes / tm / 1e6 / copy_bw
        ));
        // One-row products of N rows: where the per-launch cost and the single-wave products of
        // narrow layers leave the streaming rate (each size rotated over enough copies that they
        // do not sit in L2).
        for k_ in [1280usize, 4096] {
            let mut cells = Vec::new();
            for n_ in [1024usize, 2048, 4096, 8192, 16384, 32768] {
                let bytes = 2.0 * (n_ * k_) as f64;
                let copies = ((256e6 / bytes).ceil() as usize).clamp(1, 32);
                let ws: Vec<CudaMat> =
                    (0..copies).map(|i| g.random_matrix(n_, k_, 700 + i as u64, s).unwrap()).collect();
                let mut yv = g.alloc(n_).unwrap();
                let tm = time_ms(g, 3, 32, &mut |i| {
                    let (xl, yl) = (Layout::rows(k_, 0), Layout::rows(n_, 0));
                    g.linear(&x, xl, 1, &ws[i % copies], None, Activation::None, None, false, &mut yv, yl).unwrap()
                });
                cells.push(format!("{n_} rows {:.1} µs ({:.1} %)", tm * 1e3, 100.0 * bytes / tm / 1e6 / copy_bw));
            }
            line(format!("  GEMV rows sweep, K = {k_} (% of copy): {}", cells.join("; ")));
        }

        // Attention: prefill (causal; the 7B's 32 heads of 128, width 50 %'s 16 and width 70 %'s
        // 10) and the towers (DINOv2 16 × 64, SigLIP 16 × 72, fused qkv rows).
        let qkv = upload(g, &rng.vec(261 * 3 * 1152, 1.0));
        let mut ob = g.alloc(t * d).unwrap();
        // One block per query tile with two key groups and with one (`VLA_ATTN_GROUPS`), and the
        // key split merged by a second launch (`VLA_ATTN_SPLIT`); then the switches as they were.
        let before = [Switch::AttnSplit, Switch::AttnTwoGroups].map(|s| g.switch(s));
        for (how, split, two) in [
            ("one block per query tile", false, true),
            ("one block per query tile, one key group", false, false),
            ("split over the keys", true, true),
        ] {
            g.set_switch(Switch::AttnSplit, split);
            g.set_switch(Switch::AttnTwoGroups, two);
            let mut cells = Vec::new();
            for nh in [heads, 16, 10] {
                let tpa = time_ms(g, 3, 20, &mut |j| {
                    let l = &layers[j % nl];
                    let shape = AttentionShape {
                        q_rows: t,
                        kv_rows: t,
                        num_heads: nh,
                        num_kv_heads: nh,
                        head_dim: hd,
                        causal_offset: Some(0),
                        scale: 0.088,
                        kv_ready: 0,
                    };
                    let rows = Layout::rows(d, 0);
                    g.attention(&q, rows, &l.kc, rows, &l.vc, rows, shape, &mut ob).unwrap()
                });
                let flops = 2.0 * 2.0 * (nh * hd) as f64 * (t * (t + 1) / 2) as f64;
                cells.push(format!("{nh} heads {:.1} µs ({:.1} TFLOP/s)", tpa * 1e3, flops / tpa / 1e9));
            }
            line(format!("  attention prefill T={t} ×128 causal, {how}: {}", cells.join("; ")));
            let mut cells = Vec::new();
            for (tower, rows, thd) in [("DINOv2", 261usize, 64usize), ("SigLIP", 256, 72)] {
                let w = 16 * thd;
                let tta = time_ms(g, 3, 20, &mut |_| {
                    let shape = AttentionShape {
                        q_rows: rows,
                        kv_rows: rows,
                        num_heads: 16,
                        num_kv_heads: 16,
                        head_dim: thd,
                        causal_offset: None,
                        scale: 1.0 / (thd as f32).sqrt(),
                        kv_ready: 0,
                    };
                    let (ql, kl, vl) = (Layout::cols(0, 3 * w), Layout::cols(w, 3 * w), Layout::cols(2 * w, 3 * w));
                    g.attention(&qkv, ql, &qkv, kl, &qkv, vl, shape, &mut ob).unwrap()
                });
                let flops = 4.0 * w as f64 * (rows * rows) as f64;
                cells.push(format!("{tower} {rows} 16×{thd} {:.1} µs ({:.1} TFLOP/s)", tta * 1e3, flops / tta / 1e9));
            }
            line(format!("  attention towers, {how}: {}", cells.join("; ")));
        }
        for (s, on) in [Switch::AttnSplit, Switch::AttnTwoGroups].into_iter().zip(before) {
            g.set_switch(s, on);
        }
        // `VLA_TIMING_DECODE_ONLY=1`: stop here (the launch-variant runs of device-session.sh).
        if std::env::var("VLA_TIMING_DECODE_ONLY").is_ok_and(|v| v == "1") {
            return;
        }
        // Prefill-shape GEMMs (M = 280) and tower GEMMs (M = 261): ours vs cuBLAS bf16.
        let blas = CudaBlas::new(st.clone()).unwrap();
        let xa = upload(g, &rng.vec(t * f, 1.0));
        let a16: Vec<bf16> = rng.vec(t * f, 1.0).iter().map(|&v| bf16::from_f32(v)).collect();
        let a16 = st.clone_htod(&a16).unwrap();
        let mut c16 = st.alloc_zeros::<bf16>(t * 2 * f).unwrap();
        let mut cbuf = g.alloc(t * 2 * f).unwrap();
        let tower_qkv = g.random_matrix(3 * 1024, 1024, 7, s).unwrap();
        let tower_fc1 = g.random_matrix(4096, 1024, 8, s).unwrap();
        let tower_fc2 = g.random_matrix(1024, 4096, 9, s).unwrap();
        let shapes: Vec<(&str, usize, usize, usize)> = vec![
            ("prefill q/k/v/o", t, d, d),
            ("prefill gate|up", t, f, d),
            ("prefill down", t, d, f),
            ("DINOv2 qkv", 261, 3 * 1024, 1024),
            ("DINOv2 fc1", 261, 4096, 1024),
            ("DINOv2 fc2", 261, 1024, 4096),
        ];
        for (i, (name, m, n_, k_)) in shapes.into_iter().enumerate() {
            let mat = |j: usize| -> &CudaMat {
                match i {
                    0 => &layers[j % nl].q,
                    1 => &layers[j % nl].gate,
                    2 => &layers[j % nl].down,
                    3 => &tower_qkv,
                    4 => &tower_fc1,
                    _ => &tower_fc2,
                }
            };
            let mut run = |j: usize| {
                if i == 1 {
                    g.gate_up_silu(&xa, m, &layers[j % nl].gate, &layers[j % nl].up, &mut cbuf).unwrap()
                } else {
                    g.linear(
                        &xa,
                        Layout::rows(k_, 0),
                        m,
                        mat(j),
                        None,
                        Activation::None,
                        None,
                        false,
                        &mut cbuf,
                        Layout::rows(n_, 0),
                    )
                    .unwrap()
                }
            };
            let ours = time_ms(g, 3, 20, &mut run);
            let reps = if i == 1 { 2 } else { 1 };
            let cublas = time_ms(g, 3, 20, &mut |j| {
                for r in 0..reps {
                    let w = if r == 0 { mat(j) } else { &layers[j % nl].up };
                    let wv = unsafe { w.raw().transmute::<bf16>(n_ * k_) }.unwrap();
                    let cfg = GemmConfig {
                        transa: cublasOperation_t::CUBLAS_OP_T,
                        transb: cublasOperation_t::CUBLAS_OP_N,
                        m: n_ as i32,
                        n: m as i32,
                        k: k_ as i32,
                        alpha: bf16::ONE,
                        lda: k_ as i32,
                        ldb: k_ as i32,
                        beta: bf16::ZERO,
                        ldc: n_ as i32,
                    };
                    unsafe { blas.gemm(cfg, &wv, &a16, &mut c16) }.unwrap();
                }
            });
            let flops = 2.0 * (m * n_ * k_) as f64 * reps as f64;
            line(format!(
                "  GEMM {name} M={m} N={n_}{} K={k_}: ours {:.1} µs ({:.0} TFLOP/s), cuBLAS {:.1} µs ({:.0} TFLOP/s): {:.0} % of cuBLAS",
                if i == 1 { "×2" } else { "" },
                ours * 1e3,
                flops / ours / 1e9,
                cublas * 1e3,
                flops / cublas / 1e9,
                100.0 * cublas / ours
            ));
            // The tile sweep: every tile forced on this shape (split-K still chosen per tile).
            let mut sweep = Vec::new();
            for tile in vla_runtime::backend::cuda::tiles::GEMM_TILES
                .iter()
                .filter(|t| t.cluster == 1 || g.switch(Switch::GemmCluster))
            {
                g.force_gemm_tile(Some(tile.plain)).unwrap();
                let tm = time_ms(g, 2, 10, &mut run);
                sweep.push(format!("{} {:.0} %", tile.plain.trim_start_matches("gemm_"), 100.0 * cublas / tm));
            }
            g.force_gemm_tile(None).unwrap();
            line(format!("    each tile, % of cuBLAS: {}", sweep.join(", ")));
        }
        let tda = time_ms(g, 3, 20, &mut |j| {
            let l = &layers[j % nl];
            let shape = AttentionShape {
                q_rows: 1,
                kv_rows: t + 1,
                num_heads: heads,
                num_kv_heads: heads,
                head_dim: hd,
                causal_offset: Some(t),
                scale: 0.088,
                kv_ready: t,
            };
            g.attention(&q, Layout::rows(d, 0), &l.kc, Layout::rows(d, 0), &l.vc, Layout::rows(d, 0), shape, &mut ob)
                .unwrap()
        });
        let kv_bytes = 2.0 * 4.0 * ((t + 1) * d) as f64;
        line(format!(
            "  attention decode ctx {} 32×128 (f32 KV): {:.1} µs = {:.0} GB/s",
            t + 1,
            tda * 1e3,
            kv_bytes / tda / 1e6
        ));
        if let Some(p) = std::env::var_os("VLA_BENCH_OUT") {
            std::fs::write(p, out.join("\n") + "\n").unwrap();
        }
    }
}
