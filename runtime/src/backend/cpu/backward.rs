//! The CPU reference of the backward ops: f32 arithmetic (f64 for norms and salience sums), the
//! large products through the `gemm` crate on f32 copies of the weights.

use rayon::prelude::*;

use super::{check, dot_f32, err, rotate, Cpu, CpuMat};
use crate::backend::backward::{Backward, Salience};
use crate::backend::AttentionShape;
use crate::error::Result;

impl CpuMat {
    /// The whole matrix as f32 (row-major `rows × cols`).
    fn to_f32(&self) -> Vec<f32> {
        let mut v = vec![0.0f32; self.rows * self.cols];
        self.rows_f32(0, self.rows, &mut v);
        v
    }
}

/// `dst (m×n, row-major) = [dst +] lhs·rhs` where element (i, t) of lhs is `lhs[i·lrs + t·lcs]`
/// and element (t, j) of rhs is `rhs[t·rrs + j·rcs]`.
#[allow(clippy::too_many_arguments)]
fn gemm_into(
    dst: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    accumulate: bool,
    lhs: &[f32],
    lrs: usize,
    lcs: usize,
    rhs: &[f32],
    rrs: usize,
    rcs: usize,
) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            dst[..m * n].iter_mut().for_each(|v| *v = 0.0);
        }
        return;
    }
    // SAFETY: the callers checked every extent: dst holds m×n, lhs and rhs cover their strided
    // m×k and k×n windows.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.as_ptr(),
            lcs as isize,
            lrs as isize,
            rhs.as_ptr(),
            rcs as isize,
            rrs as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::Rayon(0),
        );
    }
}

impl Backward for Cpu {
    fn linear_backward(
        &self,
        dy: &Vec<f32>,
        rows: usize,
        w: &CpuMat,
        accumulate: bool,
        out: &mut Vec<f32>,
    ) -> Result<()> {
        let (n, k) = (w.rows, w.cols);
        check(dy.len(), rows * n, "linear_backward dy")?;
        check(out.len(), rows * k, "linear_backward output")?;
        let wf = w.to_f32();
        gemm_into(out, rows, k, n, accumulate, dy, n, 1, &wf, k, 1);
        Ok(())
    }

    fn weight_grad(
        &self,
        dy: &Vec<f32>,
        x: &Vec<f32>,
        rows: usize,
        n: usize,
        k: usize,
        g: &mut Vec<f32>,
    ) -> Result<()> {
        check(dy.len(), rows * n, "weight_grad dy")?;
        check(x.len(), rows * k, "weight_grad x")?;
        check(g.len(), n * k, "weight_grad gradient")?;
        // g[i, j] += Σ_t dy[t, i] · x[t, j]
        gemm_into(g, n, k, rows, true, dy, 1, n, x, k, 1);
        Ok(())
    }

    fn salience(&self, w: &CpuMat, g: &Vec<f32>) -> Result<Salience> {
        let (rows, cols) = (w.rows, w.cols);
        check(g.len(), rows * cols, "salience gradient")?;
        let wf = w.to_f32();
        let mut out = Salience { row_sum: vec![0.0; rows], row_abs: vec![0.0; rows], ..Default::default() };
        let cols_of = |r0: usize, r1: usize| -> (Vec<f64>, Vec<f64>) {
            let (mut s, mut a) = (vec![0.0f64; cols], vec![0.0f64; cols]);
            for r in r0..r1 {
                for c in 0..cols {
                    let x = wf[r * cols + c] as f64 * g[r * cols + c] as f64;
                    s[c] += x;
                    a[c] += x.abs();
                }
            }
            (s, a)
        };
        out.row_sum.par_iter_mut().zip(out.row_abs.par_iter_mut()).enumerate().for_each(|(r, (s, a))| {
            for c in 0..cols {
                let x = wf[r * cols + c] as f64 * g[r * cols + c] as f64;
                *s += x;
                *a += x.abs();
            }
        });
        const BLOCK: usize = 64;
        let (cs, ca) =
            (0..rows.div_ceil(BLOCK)).into_par_iter().map(|b| cols_of(b * BLOCK, ((b + 1) * BLOCK).min(rows))).reduce(
                || (vec![0.0; cols], vec![0.0; cols]),
                |(mut s, mut a), (s2, a2)| {
                    s.iter_mut().zip(&s2).for_each(|(x, y)| *x += y);
                    a.iter_mut().zip(&a2).for_each(|(x, y)| *x += y);
                    (s, a)
                },
            );
        out.col_sum = cs;
        out.col_abs = ca;
        Ok(out)
    }

    fn rms_norm_backward(
        &self,
        x: &Vec<f32>,
        rows: usize,
        dim: usize,
        w: &Vec<f32>,
        eps: f32,
        dy: &Vec<f32>,
        dx: &mut Vec<f32>,
    ) -> Result<()> {
        check(x.len(), rows * dim, "rms_norm_backward x")?;
        check(dy.len(), rows * dim, "rms_norm_backward dy")?;
        check(dx.len(), rows * dim, "rms_norm_backward dx")?;
        check(w.len(), dim, "rms_norm_backward weight")?;
        if dim == 0 {
            return Ok(());
        }
        dx[..rows * dim]
            .par_chunks_mut(dim)
            .zip(x[..rows * dim].par_chunks(dim).zip(dy[..rows * dim].par_chunks(dim)))
            .for_each(|(d, (xr, gr))| {
                let ms = xr.iter().map(|&v| v as f64 * v as f64).sum::<f64>() / dim as f64;
                let r = 1.0 / (ms + eps as f64).sqrt();
                let dot: f64 = (0..dim).map(|j| w[j] as f64 * gr[j] as f64 * xr[j] as f64).sum();
                let c = r * r * r * dot / dim as f64;
                for j in 0..dim {
                    d[j] += (r * w[j] as f64 * gr[j] as f64 - xr[j] as f64 * c) as f32;
                }
            });
        Ok(())
    }

    fn rope_backward(
        &self,
        x: &mut Vec<f32>,
        rows: usize,
        heads: usize,
        head_dim: usize,
        pos0: usize,
        theta: f32,
    ) -> Result<()> {
        rotate(x, 0, rows, heads, head_dim, pos0, theta, -1.0)
    }

    fn attention_backward(
        &self,
        q: &Vec<f32>,
        k: &Vec<f32>,
        v: &Vec<f32>,
        out: &Vec<f32>,
        dout: &Vec<f32>,
        s: AttentionShape,
        dq: &mut Vec<f32>,
        dk: &mut Vec<f32>,
        dv: &mut Vec<f32>,
    ) -> Result<()> {
        let hd = s.head_dim;
        let group = s.group("cpu", "attention_backward")?;
        let (nq, nk) = (s.q_rows, s.kv_rows);
        if s.causal_offset.is_some_and(|p| p + nq > nk) {
            return Err(err("attention_backward: causal queries beyond the keys"));
        }
        let (qw, kw) = (s.num_heads * hd, s.num_kv_heads * hd);
        check(q.len(), nq * qw, "attention_backward q")?;
        check(out.len(), nq * qw, "attention_backward out")?;
        check(dout.len(), nq * qw, "attention_backward dout")?;
        check(dq.len(), nq * qw, "attention_backward dq")?;
        check(k.len(), nk * kw, "attention_backward k")?;
        check(v.len(), nk * kw, "attention_backward v")?;
        check(dk.len(), nk * kw, "attention_backward dk")?;
        check(dv.len(), nk * kw, "attention_backward dv")?;
        let visible = |i: usize| s.causal_offset.map_or(nk, |p| p + i + 1);
        // Pass 1, per query row: probabilities P and dS = P ⊙ (dP − rowsum(dO ⊙ O)), and dq = scale·dS·K.
        // P and dS are kept (heads × q_rows × kv_rows) for pass 2.
        let plane = nq * nk;
        let mut p_all = vec![0.0f32; s.num_heads * plane];
        let mut ds_all = vec![0.0f32; s.num_heads * plane];
        let rows: Vec<(Vec<f32>, Vec<f32>, Vec<f32>)> = (0..nq)
            .into_par_iter()
            .map(|i| {
                let n = visible(i);
                let mut dqr = vec![0.0f32; qw];
                let mut pr = vec![0.0f32; s.num_heads * n];
                let mut dsr = vec![0.0f32; s.num_heads * n];
                for h in 0..s.num_heads {
                    let kvh = h / group;
                    let qv = &q[i * qw + h * hd..][..hd];
                    let dov = &dout[i * qw + h * hd..][..hd];
                    let ov = &out[i * qw + h * hd..][..hd];
                    let p = &mut pr[h * n..(h + 1) * n];
                    let mut max = f32::NEG_INFINITY;
                    for (j, pj) in p.iter_mut().enumerate() {
                        *pj = dot_f32(qv, &k[j * kw + kvh * hd..][..hd]) * s.scale;
                        max = max.max(*pj);
                    }
                    let mut sum = 0.0f32;
                    p.iter_mut().for_each(|x| {
                        *x = (*x - max).exp();
                        sum += *x;
                    });
                    p.iter_mut().for_each(|x| *x /= sum);
                    let dd = dot_f32(dov, ov);
                    let ds = &mut dsr[h * n..(h + 1) * n];
                    let dqh = &mut dqr[h * hd..(h + 1) * hd];
                    for j in 0..n {
                        let kj = &k[j * kw + kvh * hd..][..hd];
                        let dp = dot_f32(dov, &v[j * kw + kvh * hd..][..hd]);
                        ds[j] = p[j] * (dp - dd);
                        let c = ds[j] * s.scale;
                        dqh.iter_mut().zip(kj).for_each(|(a, b)| *a += c * b);
                    }
                }
                (dqr, pr, dsr)
            })
            .collect();
        for (i, (dqr, pr, dsr)) in rows.into_iter().enumerate() {
            let n = visible(i);
            dq[i * qw..(i + 1) * qw].copy_from_slice(&dqr);
            for h in 0..s.num_heads {
                p_all[h * plane + i * nk..][..n].copy_from_slice(&pr[h * n..(h + 1) * n]);
                ds_all[h * plane + i * nk..][..n].copy_from_slice(&dsr[h * n..(h + 1) * n]);
            }
        }
        // Pass 2, per key row: dv = Σ_i P·dO and dk = scale·Σ_i dS·q over the query heads of each KV head.
        dk[..nk * kw].par_chunks_mut(kw.max(1)).zip(dv[..nk * kw].par_chunks_mut(kw.max(1))).enumerate().for_each(
            |(j, (dkr, dvr))| {
                dkr.iter_mut().chain(dvr.iter_mut()).for_each(|x| *x = 0.0);
                for h in 0..s.num_heads {
                    let kvh = h / group;
                    for i in 0..nq {
                        if j >= visible(i) {
                            continue;
                        }
                        let (p, ds) = (p_all[h * plane + i * nk + j], ds_all[h * plane + i * nk + j] * s.scale);
                        let (qv, dov) = (&q[i * qw + h * hd..][..hd], &dout[i * qw + h * hd..][..hd]);
                        for d in 0..hd {
                            dvr[kvh * hd + d] += p * dov[d];
                            dkr[kvh * hd + d] += ds * qv[d];
                        }
                    }
                }
            },
        );
        Ok(())
    }

    fn swiglu_backward(
        &self,
        a: &Vec<f32>,
        b: &Vec<f32>,
        dh: &Vec<f32>,
        n: usize,
        da: &mut Vec<f32>,
        db: &mut Vec<f32>,
    ) -> Result<()> {
        for (len, what) in [(a.len(), "a"), (b.len(), "b"), (dh.len(), "dh"), (da.len(), "da"), (db.len(), "db")] {
            check(len, n, &format!("swiglu_backward {what}"))?;
        }
        da[..n].par_iter_mut().zip(db[..n].par_iter_mut()).enumerate().for_each(|(i, (ga, gb))| {
            let (x, y, g) = (a[i], b[i], dh[i]);
            let sg = 1.0 / (1.0 + (-x).exp());
            *ga = g * y * sg * (1.0 + x * (1.0 - sg));
            *gb = g * x * sg;
        });
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{Backend, Layout};
    use crate::rng::Rng;

    fn vec(rng: &mut Rng, n: usize, scale: f32) -> Vec<f32> {
        (0..n).map(|_| scale * (2.0 * rng.uniform() - 1.0)).collect()
    }

    /// `Σ dout ⊙ attention(q, k, v)` in f64 arithmetic of the f32 op.
    fn objective(q: &[f32], k: &[f32], v: &[f32], dout: &[f32], s: AttentionShape) -> f64 {
        let (qw, kw) = (s.num_heads * s.head_dim, s.num_kv_heads * s.head_dim);
        let mut out = vec![0.0f32; s.q_rows * qw];
        Cpu.attention(
            &q.to_vec(),
            Layout::rows(qw, 0),
            &k.to_vec(),
            Layout::rows(kw, 0),
            &v.to_vec(),
            Layout::rows(kw, 0),
            s,
            &mut out,
        )
        .unwrap();
        out.iter().zip(dout).map(|(a, b)| *a as f64 * *b as f64).sum()
    }

    /// The attention gradients equal central differences of `Σ dout ⊙ out` (GQA, queries after a
    /// prefix, and no mask), for a sample of elements of q, k and v.
    #[test]
    fn attention_backward_matches_central_differences() {
        let mut rng = Rng::new(3);
        for (nq, nk, heads, kvh, hd, causal) in
            [(6, 6, 4, 2, 8, Some(0)), (3, 9, 2, 1, 4, Some(6)), (4, 5, 2, 2, 4, None)]
        {
            let s = AttentionShape {
                q_rows: nq,
                kv_rows: nk,
                num_heads: heads,
                num_kv_heads: kvh,
                head_dim: hd,
                causal_offset: causal,
                scale: 0.7,
                kv_ready: 0,
            };
            let (qw, kw) = (heads * hd, kvh * hd);
            let (q, k, v, dout) = (
                vec(&mut rng, nq * qw, 1.0),
                vec(&mut rng, nk * kw, 1.0),
                vec(&mut rng, nk * kw, 1.0),
                vec(&mut rng, nq * qw, 1.0),
            );
            let mut out = vec![0.0f32; nq * qw];
            Cpu.attention(&q, Layout::rows(qw, 0), &k, Layout::rows(kw, 0), &v, Layout::rows(kw, 0), s, &mut out)
                .unwrap();
            let (mut dq, mut dk, mut dv) = (vec![f32::NAN; nq * qw], vec![f32::NAN; nk * kw], vec![f32::NAN; nk * kw]);
            Cpu.attention_backward(&q, &k, &v, &out, &dout, s, &mut dq, &mut dk, &mut dv).unwrap();
            let h = 1e-2f32;
            let mut worst = 0.0f64;
            for which in 0..3 {
                let (base, grad) = match which {
                    0 => (&q, &dq),
                    1 => (&k, &dk),
                    _ => (&v, &dv),
                };
                for i in (0..base.len()).step_by(3) {
                    let mut p = base.clone();
                    p[i] += h;
                    let mut m = base.clone();
                    m[i] -= h;
                    let (fp, fm) = match which {
                        0 => (objective(&p, &k, &v, &dout, s), objective(&m, &k, &v, &dout, s)),
                        1 => (objective(&q, &p, &v, &dout, s), objective(&q, &m, &v, &dout, s)),
                        _ => (objective(&q, &k, &p, &dout, s), objective(&q, &k, &m, &dout, s)),
                    };
                    let fd = (fp - fm) / (2.0 * h as f64);
                    let e = (fd - grad[i] as f64).abs();
                    worst = worst.max(e);
                    assert!(
                        e < 2e-3 * (1.0 + fd.abs()),
                        "{s:?} tensor {which} element {i}: backward {} vs finite difference {fd}",
                        grad[i]
                    );
                }
            }
            assert!(worst.is_finite());
        }
    }

    /// RMSNorm's backward and SwiGLU's backward against central differences; RoPE's backward is the
    /// inverse rotation.
    #[test]
    fn norm_swiglu_rope_backward_match_their_forward() {
        let mut rng = Rng::new(4);
        let (rows, dim) = (3, 10);
        let (x, w, dy) = (vec(&mut rng, rows * dim, 2.0), vec(&mut rng, dim, 1.0), vec(&mut rng, rows * dim, 1.0));
        let f = |x: &[f32]| -> f64 {
            let mut y = vec![0.0f32; rows * dim];
            Cpu.rms_norm(&x.to_vec(), 0, rows, dim, &w, 1e-5, &mut y).unwrap();
            y.iter().zip(&dy).map(|(a, b)| *a as f64 * *b as f64).sum()
        };
        let mut dx = vec(&mut rng, rows * dim, 1.0);
        let dx0 = dx.clone();
        Cpu.rms_norm_backward(&x, rows, dim, &w, 1e-5, &dy, &mut dx).unwrap();
        for i in 0..x.len() {
            let (mut p, mut m) = (x.clone(), x.clone());
            p[i] += 1e-2;
            m[i] -= 1e-2;
            let fd = (f(&p) - f(&m)) / 2e-2;
            let got = (dx[i] - dx0[i]) as f64;
            assert!((fd - got).abs() < 1e-3 * (1.0 + fd.abs()), "rms_norm element {i}: {got} vs {fd}");
        }
        let n = 50;
        let (a, b, dh) = (vec(&mut rng, n, 4.0), vec(&mut rng, n, 2.0), vec(&mut rng, n, 1.0));
        let (mut da, mut db) = (vec![f32::NAN; n], vec![f32::NAN; n]);
        Cpu.swiglu_backward(&a, &b, &dh, n, &mut da, &mut db).unwrap();
        let silu = |x: f64| x / (1.0 + (-x).exp());
        for i in 0..n {
            let (x, y, e) = (a[i] as f64, b[i] as f64, 1e-4);
            let fda = dh[i] as f64 * y * (silu(x + e) - silu(x - e)) / (2.0 * e);
            assert!((fda - da[i] as f64).abs() < 1e-4 * (1.0 + fda.abs()), "swiglu da {i}");
            assert!((dh[i] as f64 * silu(x) - db[i] as f64).abs() < 1e-5 * (1.0 + db[i].abs() as f64), "swiglu db {i}");
        }
        let (heads, hd) = (2, 8);
        let x0 = vec(&mut rng, 5 * heads * hd, 1.0);
        let mut x = x0.clone();
        Cpu.rope(&mut x, 0, 5, heads, hd, 3, 10000.0).unwrap();
        Cpu.rope_backward(&mut x, 5, heads, hd, 3, 10000.0).unwrap();
        for (a, b) in x.iter().zip(&x0) {
            assert!((a - b).abs() < 1e-5, "rope then its backward: {a} vs {b}");
        }
    }
}
