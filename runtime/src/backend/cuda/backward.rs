//! The backward ops on the GPU (`kernels/cu/linear_backward.cu`, `attention_backward.cu`, and the
//! backward kernels of `norm.cu`, `rope.cu`, `elementwise.cu`). Like the forward ops they check
//! every extent on the host first; unlike them they may allocate (the attention scratch and the
//! salience sums), since the Taylor pass is never recorded into a graph.

use super::params::*;
use super::{check, err, grid1d, i32_of, ptr, Cuda, CudaBuf, CudaMat, CudaVector};
use crate::backend::backward::{Backward, Salience};
use crate::backend::{AttentionShape, Backend};
use crate::error::Result;

/// Head dims the attention backward kernels hold in shared memory (`AB_MAXD` in the source).
const ATTN_BWD_MAX_HD: usize = 128;
/// Rows of a matrix one `salience_cols` block walks.
const SALIENCE_ROWS_PER_BLOCK: usize = 128;

impl Cuda {
    fn mm(&self, kernel: &'static str, p: MmParams) -> Result<()> {
        if p.m == 0 || p.n == 0 {
            return Ok(());
        }
        let grid = ((p.n as u32).div_ceil(64), (p.m as u32).div_ceil(64), 1);
        if grid.1 > 65_535 {
            return Err(err(format!("{kernel}: {} rows exceed one grid", p.m)));
        }
        self.launch(kernel, grid, 256, 0, p)
    }
}

impl Backward for Cuda {
    fn linear_backward(
        &self,
        dy: &CudaBuf,
        rows: usize,
        w: &CudaMat,
        accumulate: bool,
        out: &mut CudaBuf,
    ) -> Result<()> {
        let (n, k) = (w.rows, w.cols);
        check(dy.len, rows * n, "linear_backward dy")?;
        check(out.len, rows * k, "linear_backward output")?;
        if n == 0 && !accumulate {
            // An empty sum: out = 0.
            return self.write(out, 0, &vec![0.0; rows * k]);
        }
        // out[rows × k] = dy[rows × n] · W[n × k]
        self.mm(
            "mm_grad_input",
            MmParams {
                a: ptr(&dy.data, &self.stream),
                b: ptr(&w.data, &self.stream),
                c: ptr(&out.data, &self.stream),
                a_rs: n as i64,
                a_cs: 1,
                b_rs: w.ld as i64,
                b_cs: 1,
                m: i32_of(rows, "rows")?,
                n: i32_of(k, "columns")?,
                k: i32_of(n, "outputs")?,
                ldc: i32_of(k, "columns")?,
                accumulate: accumulate as i32,
                pad: 0,
            },
        )
    }

    fn weight_grad(&self, dy: &CudaBuf, x: &CudaBuf, rows: usize, n: usize, k: usize, g: &mut CudaBuf) -> Result<()> {
        check(dy.len, rows * n, "weight_grad dy")?;
        check(x.len, rows * k, "weight_grad x")?;
        check(g.len, n * k, "weight_grad gradient")?;
        if rows == 0 {
            return Ok(());
        }
        // g[n × k] += dyᵀ[n × rows] · x[rows × k]
        self.mm(
            "mm_grad_weight",
            MmParams {
                a: ptr(&dy.data, &self.stream),
                b: ptr(&x.data, &self.stream),
                c: ptr(&g.data, &self.stream),
                a_rs: 1,
                a_cs: n as i64,
                b_rs: k as i64,
                b_cs: 1,
                m: i32_of(n, "outputs")?,
                n: i32_of(k, "inputs")?,
                k: i32_of(rows, "rows")?,
                ldc: i32_of(k, "inputs")?,
                accumulate: 1,
                pad: 0,
            },
        )
    }

    fn salience(&self, w: &CudaMat, g: &CudaBuf) -> Result<Salience> {
        let (rows, cols) = (w.rows, w.cols);
        check(g.len, rows * cols, "salience gradient")?;
        if rows == 0 || cols == 0 {
            return Ok(Salience {
                row_sum: vec![0.0; rows],
                row_abs: vec![0.0; rows],
                col_sum: vec![0.0; cols],
                col_abs: vec![0.0; cols],
            });
        }
        // [row_sum | row_abs | col_sum | col_abs], zeroed (the column kernel adds into it).
        let sums = CudaBuf { data: self.alloc_f32(2 * (rows + cols))?, len: 2 * (rows + cols) };
        let base = ptr(&sums.data, &self.stream);
        let p = SalienceParams {
            w: ptr(&w.data, &self.stream),
            g: ptr(&g.data, &self.stream),
            row_sum: base,
            row_abs: base + 4 * rows as u64,
            col_sum: base + 8 * rows as u64,
            col_abs: base + 4 * (2 * rows + cols) as u64,
            rows: i32_of(rows, "rows")?,
            cols: i32_of(cols, "columns")?,
            ldw: i32_of(w.ld, "row stride")?,
            rows_per_block: SALIENCE_ROWS_PER_BLOCK as i32,
        };
        self.launch("salience_rows", (rows as u32, 1, 1), 256, 0, p)?;
        let gy = rows.div_ceil(SALIENCE_ROWS_PER_BLOCK) as u32;
        self.launch("salience_cols", (cols.div_ceil(256) as u32, gy, 1), 256, 0, p)?;
        let v = self.read(&sums, 0, sums.len)?;
        let f = |a: usize, b: usize| v[a..b].iter().map(|&x| x as f64).collect::<Vec<f64>>();
        Ok(Salience {
            row_sum: f(0, rows),
            row_abs: f(rows, 2 * rows),
            col_sum: f(2 * rows, 2 * rows + cols),
            col_abs: f(2 * rows + cols, 2 * (rows + cols)),
        })
    }

    fn rms_norm_backward(
        &self,
        x: &CudaBuf,
        rows: usize,
        dim: usize,
        w: &CudaVector,
        eps: f32,
        dy: &CudaBuf,
        dx: &mut CudaBuf,
    ) -> Result<()> {
        check(x.len, rows * dim, "rms_norm_backward x")?;
        check(dy.len, rows * dim, "rms_norm_backward dy")?;
        check(dx.len, rows * dim, "rms_norm_backward dx")?;
        check(w.len, dim, "rms_norm_backward weight")?;
        if rows == 0 || dim == 0 {
            return Ok(());
        }
        let p = NormBackParams {
            x: ptr(&x.data, &self.stream),
            w: ptr(&w.data, &self.stream),
            dy: ptr(&dy.data, &self.stream),
            dx: ptr(&dx.data, &self.stream),
            rows: i32_of(rows, "rows")?,
            dim: i32_of(dim, "dim")?,
            eps,
            pad: 0,
        };
        self.launch("rms_norm_backward", (rows as u32, 1, 1), 256, 0, p)
    }

    fn rope_backward(
        &self,
        x: &mut CudaBuf,
        rows: usize,
        heads: usize,
        head_dim: usize,
        pos0: usize,
        theta: f32,
    ) -> Result<()> {
        self.rope_kernel("rope_inverse", x, 0, heads, None, rows, head_dim, pos0, theta)
    }

    fn attention_backward(
        &self,
        q: &CudaBuf,
        k: &CudaBuf,
        v: &CudaBuf,
        out: &CudaBuf,
        dout: &CudaBuf,
        s: AttentionShape,
        dq: &mut CudaBuf,
        dk: &mut CudaBuf,
        dv: &mut CudaBuf,
    ) -> Result<()> {
        let hd = s.head_dim;
        s.group("cuda", "attention_backward")?;
        if hd > ATTN_BWD_MAX_HD {
            return Err(err(format!("attention_backward: head dim {hd} above the kernels' {ATTN_BWD_MAX_HD}")));
        }
        let (nq, nk) = (s.q_rows, s.kv_rows);
        if s.causal_offset.is_some_and(|p| p + nq > nk) {
            return Err(err("attention_backward: causal queries beyond the keys"));
        }
        let (qw, kw) = (s.num_heads * hd, s.num_kv_heads * hd);
        for (len, need, what) in [
            (q.len, nq * qw, "q"),
            (out.len, nq * qw, "out"),
            (dout.len, nq * qw, "dout"),
            (dq.len, nq * qw, "dq"),
            (k.len, nk * kw, "k"),
            (v.len, nk * kw, "v"),
            (dk.len, nk * kw, "dk"),
            (dv.len, nk * kw, "dv"),
        ] {
            check(len, need, &format!("attention_backward {what}"))?;
        }
        if nq == 0 || nk == 0 || s.num_heads == 0 {
            return Ok(());
        }
        // P and dS of every (head, query, key), for the dK/dV kernel.
        let plane = s.num_heads * nq * nk;
        let pds = self.alloc_f32(2 * plane)?;
        let base = ptr(&pds, &self.stream);
        let p = AttnBwdParams {
            q: ptr(&q.data, &self.stream),
            k: ptr(&k.data, &self.stream),
            v: ptr(&v.data, &self.stream),
            o: ptr(&out.data, &self.stream),
            d_o: ptr(&dout.data, &self.stream),
            dq: ptr(&dq.data, &self.stream),
            dk: ptr(&dk.data, &self.stream),
            dv: ptr(&dv.data, &self.stream),
            p: base,
            ds: base + 4 * plane as u64,
            q_rows: i32_of(nq, "query rows")?,
            kv_rows: i32_of(nk, "key rows")?,
            heads: i32_of(s.num_heads, "heads")?,
            kv_heads: i32_of(s.num_kv_heads, "kv heads")?,
            hd: i32_of(hd, "head dim")?,
            causal: s.causal_offset.is_some() as i32,
            offset: i32_of(s.causal_offset.unwrap_or(0), "causal offset")?,
            scale: s.scale,
        };
        self.launch("attn_bwd_dq", (nq.div_ceil(16) as u32, s.num_heads as u32, 1), 256, 0, p)?;
        self.launch("attn_bwd_dkv", (nk.div_ceil(16) as u32, s.num_kv_heads as u32, 1), 256, 0, p)?;
        // The scratch is freed when `pds` drops, stream-ordered after the kernels.
        drop(pds);
        Ok(())
    }

    fn swiglu_backward(
        &self,
        a: &CudaBuf,
        b: &CudaBuf,
        dh: &CudaBuf,
        n: usize,
        da: &mut CudaBuf,
        db: &mut CudaBuf,
    ) -> Result<()> {
        for (len, what) in [(a.len, "a"), (b.len, "b"), (dh.len, "dh"), (da.len, "da"), (db.len, "db")] {
            check(len, n, &format!("swiglu_backward {what}"))?;
        }
        if n == 0 {
            return Ok(());
        }
        let p = SwigluBackParams {
            a: ptr(&a.data, &self.stream),
            b: ptr(&b.data, &self.stream),
            dh: ptr(&dh.data, &self.stream),
            da: ptr(&da.data, &self.stream),
            db: ptr(&db.data, &self.stream),
            n: n as i64,
        };
        self.launch("swiglu_backward", (grid1d(n, 256), 1, 1), 256, 0, p)
    }
}
