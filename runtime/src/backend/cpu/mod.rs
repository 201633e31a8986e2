//! The CPU reference backend: f32 arithmetic on bf16 (or f32) weights read in place from the mapped
//! checkpoint, multi-threaded with rayon. Large products go through the `gemm` crate on f32 copies of
//! weight row blocks (never the whole model); single-row products read the bf16 weights directly.

use std::sync::Arc;

use half::bf16;
use rayon::prelude::*;

use super::rope::RopeFreqs;
use super::{extent, Activation, AttentionShape, Backend, Layout};
use crate::checkpoint::{Dtype, TensorRef};
use crate::error::{Error, Result};

mod backward;

/// The CPU backend. Cheap to clone; it holds no state.
#[derive(Debug, Clone, Default)]
pub struct Cpu;

/// A weight matrix `[rows, cols]`: in the mapping, or owned.
#[derive(Debug, Clone)]
pub struct CpuMat {
    pub rows: usize,
    pub cols: usize,
    data: MatData,
}

#[derive(Debug, Clone)]
enum MatData {
    Mapped(TensorRef),
    F32(Arc<Vec<f32>>),
}

impl CpuMat {
    /// Rows `r0..r1` as f32 into `out` (`(r1 - r0) × cols`).
    fn rows_f32(&self, r0: usize, r1: usize, out: &mut [f32]) {
        match &self.data {
            MatData::Mapped(t) => t.rows_to_f32(r0, r1, out),
            MatData::F32(v) => out.copy_from_slice(&v[r0 * self.cols..r1 * self.cols]),
        }
    }
}

fn err(msg: impl Into<String>) -> Error {
    Error::Backend { backend: "cpu", msg: msg.into() }
}

fn check(len: usize, need: usize, what: &str) -> Result<()> {
    if need > len {
        return Err(err(format!("{what}: needs {need} elements, buffer holds {len}")));
    }
    Ok(())
}

#[inline]
fn bf16_to_f32(b: bf16) -> f32 {
    f32::from_bits((b.to_bits() as u32) << 16)
}

/// Exact GELU, `x·Φ(x)`, with erf in f64 so the reference is not the weak link.
#[inline]
pub fn gelu(x: f32) -> f32 {
    let x = x as f64;
    (0.5 * x * (1.0 + libm::erf(x * std::f64::consts::FRAC_1_SQRT_2))) as f32
}

#[inline]
pub fn silu(x: f32) -> f32 {
    x / (1.0 + (-x).exp())
}

/// Rows of output per parallel task in the blocked product.
const BLOCK_N: usize = 128;

impl Cpu {
    /// `y[m, n] = x[m, :]·W[n, :]` for dense `x` (rows × cols of W), into dense `y` (rows × W.rows).
    fn matmul(&self, x: &[f32], rows: usize, w: &CpuMat, y: &mut [f32]) {
        let (n, k) = (w.rows, w.cols);
        if rows == 0 || n == 0 {
            return;
        }
        if k == 0 {
            y.iter_mut().for_each(|v| *v = 0.0);
            return;
        }
        if rows <= 4 {
            self.matmul_few_rows(x, rows, w, y);
            return;
        }
        // Column blocks of y (= row blocks of W) in parallel; each converts its W rows to f32 once.
        let yp = SendPtr(y.as_mut_ptr());
        let blocks = n.div_ceil(BLOCK_N);
        (0..blocks).into_par_iter().for_each_init(Vec::new, |wbuf: &mut Vec<f32>, b| {
            let (j0, j1) = (b * BLOCK_N, ((b + 1) * BLOCK_N).min(n));
            let nb = j1 - j0;
            wbuf.resize(nb * k, 0.0);
            w.rows_f32(j0, j1, wbuf);
            // SAFETY: blocks write disjoint column ranges j0..j1 of y; every pointer stays inside
            // y (rows × n), x (rows × k) and wbuf (nb × k).
            unsafe {
                gemm::gemm(
                    rows,
                    nb,
                    k,
                    yp.get().add(j0),
                    1,
                    n as isize,
                    false,
                    x.as_ptr(),
                    1,
                    k as isize,
                    wbuf.as_ptr(),
                    k as isize,
                    1,
                    0.0f32,
                    1.0f32,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                );
            }
        });
    }

    /// Few rows (decode): stream the weights once, reading bf16 in place when possible.
    fn matmul_few_rows(&self, x: &[f32], rows: usize, w: &CpuMat, y: &mut [f32]) {
        let (n, k) = (w.rows, w.cols);
        let bf = match &w.data {
            MatData::Mapped(t) => t.as_bf16(),
            _ => None,
        };
        let yp = SendPtr(y.as_mut_ptr());
        let blocks = n.div_ceil(BLOCK_N);
        (0..blocks).into_par_iter().for_each_init(Vec::new, |wbuf: &mut Vec<f32>, b| {
            let (j0, j1) = (b * BLOCK_N, ((b + 1) * BLOCK_N).min(n));
            for j in j0..j1 {
                for r in 0..rows {
                    let xr = &x[r * k..(r + 1) * k];
                    let acc = match bf {
                        Some(s) => dot_bf16(xr, &s[j * k..(j + 1) * k]),
                        None => {
                            wbuf.resize(k, 0.0);
                            w.rows_f32(j, j + 1, wbuf);
                            dot_f32(xr, wbuf)
                        }
                    };
                    // SAFETY: element (r, j) is written by exactly one task (the one owning j).
                    unsafe { *yp.get().add(r * n + j) = acc };
                }
            }
        });
    }
}

#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
// SAFETY: used only to hand disjoint output ranges to rayon tasks.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}
impl SendPtr {
    /// Through a method, so closures capture the (Sync) wrapper rather than its raw-pointer field.
    fn get(&self) -> *mut f32 {
        self.0
    }
}

/// Dot product with 8 independent f32 accumulators (vectorises; fixed order, so deterministic).
#[inline]
fn dot_f32(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    let mut s: f32 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
    s += acc.iter().sum::<f32>();
    s
}

#[inline]
fn dot_bf16(a: &[f32], b: &[bf16]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            acc[i] += x[i] * bf16_to_f32(y[i]);
        }
    }
    let mut s: f32 = ra.iter().zip(rb).map(|(x, y)| x * bf16_to_f32(*y)).sum();
    s += acc.iter().sum::<f32>();
    s
}

/// Gathers a strided window into a dense `rows × cols` vector (or borrows when already dense).
fn dense<'a>(x: &'a [f32], l: Layout, rows: usize, cols: usize, tmp: &'a mut Vec<f32>) -> &'a [f32] {
    if l.stride == cols {
        &x[l.offset..l.offset + rows * cols]
    } else {
        tmp.clear();
        for r in 0..rows {
            let s = l.offset + r * l.stride;
            tmp.extend_from_slice(&x[s..s + cols]);
        }
        tmp
    }
}

/// Rotate-half RoPE on rows `row0..row0+rows` by `sign` times the angle (`-1`: the inverse, which is
/// the transpose, for the backward pass).
#[allow(clippy::too_many_arguments)]
fn rotate(
    x: &mut [f32],
    row0: usize,
    rows: usize,
    heads: usize,
    head_dim: usize,
    pos0: usize,
    theta: f32,
    sign: f32,
) -> Result<()> {
    let width = heads * head_dim;
    check(x.len(), (row0 + rows) * width, "rope")?;
    // The angles every backend shares (the CUDA table holds the same values).
    let freqs = RopeFreqs::new(head_dim, theta);
    let half = freqs.half();
    x[row0 * width..(row0 + rows) * width].par_chunks_mut(width.max(1)).enumerate().for_each(|(r, row)| {
        for i in 0..half {
            let (c, s) = freqs.cos_sin(pos0 + r, i);
            let s = sign * s;
            for h in 0..heads {
                let base = h * head_dim;
                let (x1, x2) = (row[base + i], row[base + i + half]);
                row[base + i] = x1 * c - x2 * s;
                row[base + i + half] = x2 * c + x1 * s;
            }
        }
    });
    Ok(())
}

impl Backend for Cpu {
    type Buf = Vec<f32>;
    type Mat = CpuMat;
    type Vector = Vec<f32>;
    type Ids = Vec<u32>;

    fn name(&self) -> &'static str {
        "cpu"
    }

    fn matrix(&self, t: &TensorRef) -> Result<CpuMat> {
        let rows = t.shape.first().copied().unwrap_or(1);
        let cols = t.numel().checked_div(rows).unwrap_or_else(|| t.shape.iter().skip(1).product());
        let data = match t.dtype {
            Dtype::BF16 | Dtype::F32 => MatData::Mapped(t.clone()),
            // f16 is rare in OpenVLA checkpoints: convert once.
            Dtype::F16 => MatData::F32(Arc::new(t.to_f32_vec())),
        };
        Ok(CpuMat { rows, cols, data })
    }

    fn matrix_from_f32(&self, data: &[f32], rows: usize, cols: usize) -> Result<CpuMat> {
        check(data.len(), rows * cols, "matrix")?;
        Ok(CpuMat { rows, cols, data: MatData::F32(Arc::new(data[..rows * cols].to_vec())) })
    }

    fn vector(&self, data: &[f32]) -> Result<Vec<f32>> {
        Ok(data.to_vec())
    }

    fn alloc(&self, len: usize) -> Result<Vec<f32>> {
        Ok(vec![0.0; len])
    }

    fn alloc_ids(&self, len: usize) -> Result<Vec<u32>> {
        Ok(vec![0; len])
    }

    fn write(&self, dst: &mut Vec<f32>, offset: usize, data: &[f32]) -> Result<()> {
        check(dst.len(), offset + data.len(), "write")?;
        dst[offset..offset + data.len()].copy_from_slice(data);
        Ok(())
    }

    fn read(&self, src: &Vec<f32>, offset: usize, len: usize) -> Result<Vec<f32>> {
        check(src.len(), offset + len, "read")?;
        Ok(src[offset..offset + len].to_vec())
    }

    fn write_ids(&self, dst: &mut Vec<u32>, offset: usize, ids: &[u32]) -> Result<()> {
        if offset + ids.len() > dst.len() {
            return Err(err(format!("write_ids: {} ids at {offset} exceed {}", ids.len(), dst.len())));
        }
        dst[offset..offset + ids.len()].copy_from_slice(ids);
        Ok(())
    }

    fn write_bytes(&self, dst: &mut Vec<u32>, data: &[u8]) -> Result<()> {
        check(4 * dst.len(), data.len(), "write_bytes")?;
        for (w, b) in dst.iter_mut().zip(data.chunks(4)) {
            let mut le = w.to_le_bytes();
            le[..b.len()].copy_from_slice(b);
            *w = u32::from_le_bytes(le);
        }
        Ok(())
    }

    fn read_ids(&self, src: &Vec<u32>, offset: usize, len: usize) -> Result<Vec<u32>> {
        if offset + len > src.len() {
            return Err(err(format!("read_ids: {len} ids at {offset} exceed {}", src.len())));
        }
        Ok(src[offset..offset + len].to_vec())
    }

    fn linear(
        &self,
        x: &Vec<f32>,
        xl: Layout,
        rows: usize,
        w: &CpuMat,
        bias: Option<&Vec<f32>>,
        act: Activation,
        scale: Option<&Vec<f32>>,
        residual: bool,
        out: &mut Vec<f32>,
        ol: Layout,
    ) -> Result<()> {
        let (n, k) = (w.rows, w.cols);
        check(x.len(), extent(xl, rows, k), "linear input")?;
        check(out.len(), extent(ol, rows, n), "linear output")?;
        if bias.is_some_and(|b| b.len() != n) || scale.is_some_and(|s| s.len() != n) {
            return Err(err(format!("linear: bias/scale length differs from {n} outputs")));
        }
        let mut tmp = Vec::new();
        let xd = dense(x, xl, rows, k, &mut tmp);
        let mut y = vec![0.0f32; rows * n];
        self.matmul(xd, rows, w, &mut y);
        y.par_chunks_mut(n.max(1)).enumerate().for_each(|(_, row)| {
            for (j, v) in row.iter_mut().enumerate() {
                let mut t = *v;
                if let Some(b) = bias {
                    t += b[j];
                }
                if act == Activation::Gelu {
                    t = gelu(t);
                }
                if let Some(s) = scale {
                    t *= s[j];
                }
                *v = t;
            }
        });
        for r in 0..rows {
            let o = &mut out[ol.offset + r * ol.stride..ol.offset + r * ol.stride + n];
            let yr = &y[r * n..(r + 1) * n];
            if residual {
                o.iter_mut().zip(yr).for_each(|(a, b)| *a += b);
            } else {
                o.copy_from_slice(yr);
            }
        }
        Ok(())
    }

    fn gate_up_silu(&self, x: &Vec<f32>, rows: usize, gate: &CpuMat, up: &CpuMat, out: &mut Vec<f32>) -> Result<()> {
        let (f, k) = (gate.rows, gate.cols);
        if up.rows != f || up.cols != k {
            return Err(err("gate_up_silu: gate and up shapes differ"));
        }
        check(x.len(), rows * k, "gate_up input")?;
        check(out.len(), rows * f, "gate_up output")?;
        let mut g = vec![0.0f32; rows * f];
        let mut u = vec![0.0f32; rows * f];
        self.matmul(&x[..rows * k], rows, gate, &mut g);
        self.matmul(&x[..rows * k], rows, up, &mut u);
        out[..rows * f].par_iter_mut().zip(g.par_iter().zip(u.par_iter())).for_each(|(o, (g, u))| *o = silu(*g) * u);
        Ok(())
    }

    fn layer_norm(
        &self,
        x: &Vec<f32>,
        rows: usize,
        dim: usize,
        w: &Vec<f32>,
        b: &Vec<f32>,
        eps: f32,
        out: &mut Vec<f32>,
    ) -> Result<()> {
        check(x.len(), rows * dim, "layer_norm input")?;
        check(out.len(), rows * dim, "layer_norm output")?;
        out[..rows * dim].par_chunks_mut(dim).zip(x[..rows * dim].par_chunks(dim)).for_each(|(o, xr)| {
            let mean = xr.iter().map(|&v| v as f64).sum::<f64>() / dim as f64;
            let var = xr.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / dim as f64;
            let inv = 1.0 / (var + eps as f64).sqrt();
            for j in 0..dim {
                o[j] = ((xr[j] as f64 - mean) * inv) as f32 * w[j] + b[j];
            }
        });
        Ok(())
    }

    fn rms_norm(
        &self,
        x: &Vec<f32>,
        row0: usize,
        rows: usize,
        dim: usize,
        w: &Vec<f32>,
        eps: f32,
        out: &mut Vec<f32>,
    ) -> Result<()> {
        check(x.len(), (row0 + rows) * dim, "rms_norm input")?;
        check(out.len(), rows * dim, "rms_norm output")?;
        let xs = &x[row0 * dim..(row0 + rows) * dim];
        out[..rows * dim].par_chunks_mut(dim).zip(xs.par_chunks(dim)).for_each(|(o, xr)| {
            let ms = xr.iter().map(|&v| (v as f64) * (v as f64)).sum::<f64>() / dim as f64;
            let inv = (1.0 / (ms + eps as f64).sqrt()) as f32;
            for j in 0..dim {
                o[j] = w[j] * (xr[j] * inv);
            }
        });
        Ok(())
    }

    fn rope(
        &self,
        x: &mut Vec<f32>,
        row0: usize,
        rows: usize,
        heads: usize,
        head_dim: usize,
        pos0: usize,
        theta: f32,
    ) -> Result<()> {
        rotate(x, row0, rows, heads, head_dim, pos0, theta, 1.0)
    }

    fn attention(
        &self,
        q: &Vec<f32>,
        ql: Layout,
        k: &Vec<f32>,
        kl: Layout,
        v: &Vec<f32>,
        vl: Layout,
        s: AttentionShape,
        out: &mut Vec<f32>,
    ) -> Result<()> {
        let hd = s.head_dim;
        let group = s.group("cpu", "attention")?;
        let qw = s.num_heads * hd;
        let kw = s.num_kv_heads * hd;
        check(q.len(), extent(ql, s.q_rows, qw), "attention q")?;
        check(k.len(), extent(kl, s.kv_rows, kw), "attention k")?;
        check(v.len(), extent(vl, s.kv_rows, kw), "attention v")?;
        check(out.len(), s.q_rows * qw, "attention output")?;
        if let Some(p) = s.causal_offset {
            if p + s.q_rows > s.kv_rows {
                return Err(err("attention: causal queries beyond the keys"));
            }
        }
        out[..s.q_rows * qw].par_chunks_mut(qw.max(1)).enumerate().for_each_init(Vec::new, |scores, (i, orow)| {
            let visible = match s.causal_offset {
                Some(p) => p + i + 1,
                None => s.kv_rows,
            };
            for h in 0..s.num_heads {
                let kvh = h / group;
                let qv = &q[ql.offset + i * ql.stride + h * hd..][..hd];
                scores.clear();
                let mut max = f32::NEG_INFINITY;
                for j in 0..visible {
                    let kv = &k[kl.offset + j * kl.stride + kvh * hd..][..hd];
                    let sc = dot_f32(qv, kv) * s.scale;
                    max = max.max(sc);
                    scores.push(sc);
                }
                let mut sum = 0.0f32;
                for sc in scores.iter_mut() {
                    *sc = (*sc - max).exp();
                    sum += *sc;
                }
                let o = &mut orow[h * hd..(h + 1) * hd];
                o.iter_mut().for_each(|x| *x = 0.0);
                for (j, p) in scores.iter().enumerate() {
                    let vv = &v[vl.offset + j * vl.stride + kvh * hd..][..hd];
                    let p = p / sum;
                    o.iter_mut().zip(vv).for_each(|(a, b)| *a += p * b);
                }
            }
        });
        Ok(())
    }

    fn copy(&self, src: &Vec<f32>, sl: Layout, rows: usize, cols: usize, dst: &mut Vec<f32>, dl: Layout) -> Result<()> {
        check(src.len(), extent(sl, rows, cols), "copy source")?;
        check(dst.len(), extent(dl, rows, cols), "copy destination")?;
        for r in 0..rows {
            let (s, d) = (sl.offset + r * sl.stride, dl.offset + r * dl.stride);
            dst[d..d + cols].copy_from_slice(&src[s..s + cols]);
        }
        Ok(())
    }

    fn add_block(&self, x: &mut Vec<f32>, xl: Layout, rows: usize, cols: usize, p: &Vec<f32>) -> Result<()> {
        check(x.len(), extent(xl, rows, cols), "add_block")?;
        check(p.len(), rows * cols, "add_block parameter")?;
        for r in 0..rows {
            let o = xl.offset + r * xl.stride;
            x[o..o + cols].iter_mut().zip(&p[r * cols..(r + 1) * cols]).for_each(|(a, b)| *a += b);
        }
        Ok(())
    }

    fn set_rows(&self, x: &mut Vec<f32>, xl: Layout, rows: usize, cols: usize, p: &Vec<f32>) -> Result<()> {
        check(x.len(), extent(xl, rows, cols), "set_rows")?;
        check(p.len(), rows * cols, "set_rows parameter")?;
        for r in 0..rows {
            let o = xl.offset + r * xl.stride;
            x[o..o + cols].copy_from_slice(&p[r * cols..(r + 1) * cols]);
        }
        Ok(())
    }

    fn patchify(
        &self,
        pixels: &Vec<f32>,
        c0: usize,
        channels: usize,
        size: usize,
        patch: usize,
        out: &mut Vec<f32>,
    ) -> Result<()> {
        let g = size / patch;
        let pl = channels * patch * patch;
        check(pixels.len(), (c0 + channels) * size * size, "patchify input")?;
        check(out.len(), g * g * pl, "patchify output")?;
        out[..g * g * pl].par_chunks_mut(pl).enumerate().for_each(|(p, o)| {
            let (py, px) = (p / g, p % g);
            let mut n = 0;
            for c in 0..channels {
                for ky in 0..patch {
                    let row = ((c0 + c) * size + py * patch + ky) * size + px * patch;
                    o[n..n + patch].copy_from_slice(&pixels[row..row + patch]);
                    n += patch;
                }
            }
        });
        Ok(())
    }

    fn normalize_rgb8(
        &self,
        rgb: &Vec<u32>,
        hw: usize,
        mean: &[[f32; 3]],
        std: &[[f32; 3]],
        out: &mut Vec<f32>,
    ) -> Result<()> {
        if mean.len() != std.len() {
            return Err(err(format!("normalize_rgb8: {} means against {} stds", mean.len(), std.len())));
        }
        check(4 * rgb.len(), 3 * hw, "normalize_rgb8 image")?;
        check(out.len(), 3 * mean.len() * hw, "normalize_rgb8 output")?;
        let byte = |i: usize| rgb[i / 4].to_le_bytes()[i % 4];
        for (t, (m, s)) in mean.iter().zip(std).enumerate() {
            for c in 0..3 {
                out[(3 * t + c) * hw..(3 * t + c + 1) * hw]
                    .par_iter_mut()
                    .enumerate()
                    .for_each(|(i, o)| *o = crate::image::normalize_u8(byte(3 * i + c), m[c], s[c]));
            }
        }
        Ok(())
    }

    fn embed(
        &self,
        table: &CpuMat,
        ids: &Vec<u32>,
        i0: usize,
        n: usize,
        out: &mut Vec<f32>,
        row0: usize,
    ) -> Result<()> {
        let d = table.cols;
        check(out.len(), (row0 + n) * d, "embed output")?;
        if i0 + n > ids.len() {
            return Err(err("embed: id range out of bounds"));
        }
        for (r, &id) in ids[i0..i0 + n].iter().enumerate() {
            let id = id as usize;
            if id >= table.rows {
                return Err(Error::Input(format!("token id {id} is outside the vocabulary ({})", table.rows)));
            }
            table.rows_f32(id, id + 1, &mut out[(row0 + r) * d..(row0 + r + 1) * d]);
        }
        Ok(())
    }

    fn argmax(&self, logits: &Vec<f32>, n: usize, ids: &mut Vec<u32>, slot: usize) -> Result<()> {
        check(logits.len(), n, "argmax")?;
        if slot >= ids.len() || n == 0 {
            return Err(err("argmax: slot out of range or empty logits"));
        }
        let mut best = 0usize;
        for (i, &v) in logits[..n].iter().enumerate() {
            // Strictly greater: ties go to the lowest id, as torch.argmax does; NaN never wins.
            if v > logits[best] || logits[best].is_nan() && !v.is_nan() {
                best = i;
            }
        }
        ids[slot] = best as u32;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rand(n: usize, seed: u64) -> Vec<f32> {
        crate::rng::Rng::new(seed).vec_f32(n)
    }

    fn naive_linear(x: &[f32], rows: usize, w: &[f32], n: usize, k: usize) -> Vec<f64> {
        let mut y = vec![0.0f64; rows * n];
        for r in 0..rows {
            for j in 0..n {
                y[r * n + j] = (0..k).map(|i| x[r * k + i] as f64 * w[j * k + i] as f64).sum();
            }
        }
        y
    }

    #[test]
    fn linear_matches_naive_for_every_row_count_and_epilogue() {
        let be = Cpu;
        let seed = crate::rng::Rng::from_env_or_time("cpu linear").next_u64();
        for (rows, n, k) in [(1, 200, 344), (3, 129, 72), (5, 344, 200), (37, 257, 136)] {
            let x = rand(rows * k, seed ^ 1);
            let w = rand(n * k, seed ^ 2);
            let bias = rand(n, seed ^ 3);
            let scale = rand(n, seed ^ 4);
            let mat = be.matrix_from_f32(&w, n, k).unwrap();
            let base = rand(rows * n, seed ^ 5);
            let mut out = base.clone();
            be.linear(
                &x,
                Layout::rows(k, 0),
                rows,
                &mat,
                Some(&bias),
                Activation::Gelu,
                Some(&scale),
                true,
                &mut out,
                Layout::rows(n, 0),
            )
            .unwrap();
            let want = naive_linear(&x, rows, &w, n, k);
            for i in 0..rows * n {
                let j = i % n;
                let e = base[i] as f64 + gelu((want[i] + bias[j] as f64) as f32) as f64 * scale[j] as f64;
                assert!(
                    (out[i] as f64 - e).abs() < 1e-4,
                    "rows {rows} n {n} k {k} at {i}: {} vs {e} (seed {seed})",
                    out[i]
                );
            }
        }
    }

    #[test]
    fn attention_matches_naive_with_gqa_and_causal_offset() {
        let be = Cpu;
        let (heads, kv_heads, hd, q_rows, kv_rows, p) = (6, 2, 24, 3, 10, 7);
        let q = rand(q_rows * heads * hd, 11);
        let k = rand(kv_rows * kv_heads * hd, 12);
        let v = rand(kv_rows * kv_heads * hd, 13);
        let mut out = vec![f32::NAN; q_rows * heads * hd];
        let shape = AttentionShape {
            q_rows,
            kv_rows,
            num_heads: heads,
            num_kv_heads: kv_heads,
            head_dim: hd,
            causal_offset: Some(p),
            scale: 0.3,
            kv_ready: 0,
        };
        let (qw, kw) = (heads * hd, kv_heads * hd);
        be.attention(&q, Layout::rows(qw, 0), &k, Layout::rows(kw, 0), &v, Layout::rows(kw, 0), shape, &mut out)
            .unwrap();
        for i in 0..q_rows {
            for h in 0..heads {
                let g = h / (heads / kv_heads);
                let vis = p + i + 1;
                let s: Vec<f64> = (0..vis)
                    .map(|j| {
                        (0..hd).map(|d| q[i * qw + h * hd + d] as f64 * k[j * kw + g * hd + d] as f64).sum::<f64>()
                            * 0.3
                    })
                    .collect();
                let m = s.iter().cloned().fold(f64::MIN, f64::max);
                let z: f64 = s.iter().map(|x| (x - m).exp()).sum();
                for d in 0..hd {
                    let e: f64 = (0..vis).map(|j| (s[j] - m).exp() / z * v[j * kw + g * hd + d] as f64).sum();
                    assert!((out[i * qw + h * hd + d] as f64 - e).abs() < 1e-5);
                }
            }
        }
    }

    #[test]
    fn argmax_ties_go_to_the_lowest_id() {
        let be = Cpu;
        let mut ids = vec![0u32; 2];
        be.argmax(&vec![0.5, 2.0, -1.0, 2.0], 4, &mut ids, 1).unwrap();
        assert_eq!(ids[1], 1);
        be.argmax(&vec![f32::NAN, -3.0, -2.0], 3, &mut ids, 0).unwrap();
        assert_eq!(ids[0], 2);
    }
}
