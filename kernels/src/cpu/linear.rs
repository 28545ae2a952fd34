//! A fused linear layer y = act(x·W + b), forward and backward.

use super::{
    Act, MatMut, MatRef, PARALLEL_MACS, gemm, map_chunks, parallelism, simd, with_scratch,
    worth_threads,
};
use gemm::Parallelism;

/// How a weight matrix is stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Weight {
    /// `[k, n]` (in × out): burn's `Linear`, a transposed convolution's `[ci, co·kh·kw]`.
    InOut,
    /// `[n, k]` (out × in): a convolution's `[co, c·kh·kw]`.
    OutIn,
}

impl Weight {
    /// W as the `[k, n]` matrix of x·W.
    fn view(self, w: &[f32], k: usize, n: usize) -> MatRef<'_> {
        match self {
            Weight::InOut => MatRef::new(w, k, n, n),
            Weight::OutIn => MatRef::new(w, n, k, k).t(),
        }
    }
}

/// Rows per chunk of a row-parallel product: whole when small, else ≥ 256
/// rows and at most 16 chunks.
fn row_chunk(m: usize, macs_per_row: usize) -> usize {
    if m * macs_per_row < PARALLEL_MACS {
        m.max(1)
    } else {
        m.div_ceil(16).max(256)
    }
}

/// y = act(x·W + b): `x` `[m, k]`, `w` `[k, n]` (burn's `Linear` layout),
/// `b` `[n]`, `out` `[m, n]`. The output starts as the bias and the product
/// accumulates into it.
pub fn linear_forward(
    x: &[f32],
    w: &[f32],
    b: Option<&[f32]>,
    act: Act,
    mkn: (usize, usize, usize),
    out: &mut [f32],
) {
    dense_forward(x, w, Weight::InOut, b, act, mkn, out);
}

/// [`linear_forward`] with the weight stored either way.
pub(crate) fn dense_forward(
    x: &[f32],
    w: &[f32],
    layout: Weight,
    b: Option<&[f32]>,
    act: Act,
    (m, k, n): (usize, usize, usize),
    out: &mut [f32],
) {
    assert_eq!(x.len(), m * k, "linear: input");
    assert_eq!(w.len(), k * n, "linear: weight");
    assert_eq!(out.len(), m * n, "linear: output");
    if let Some(b) = b {
        assert_eq!(b.len(), n, "linear: bias");
    }
    let rows = row_chunk(m, k * n);
    let one = |i: usize, out: &mut [f32]| {
        let r = out.len() / n.max(1);
        if let Some(b) = b {
            for row in out.chunks_exact_mut(n) {
                row.copy_from_slice(b);
            }
        }
        gemm(
            MatMut::new(out, r, n, n),
            b.is_some(),
            MatRef::new(&x[i * rows * k..(i * rows + r) * k], r, k, k),
            layout.view(w, k, n),
            Parallelism::None,
        );
        act.forward(out);
    };
    map_chunks(out, rows * n, rows < m, one);
}

/// Gradients of [`linear_forward`] from the output gradient `dy` (and the
/// output `y` when the activation needs it): (dx if `need_x`, dW `[k, n]`,
/// db `[n]`).
pub fn linear_backward(
    x: &[f32],
    w: &[f32],
    y: Option<&[f32]>,
    dy: &[f32],
    act: Act,
    mkn: (usize, usize, usize),
    need_x: bool,
) -> (Option<Vec<f32>>, Vec<f32>, Vec<f32>) {
    dense_backward(x, w, Weight::InOut, y, dy, act, mkn, need_x)
}

/// [`linear_backward`] with the weight (and its gradient) stored either way.
#[allow(clippy::too_many_arguments)]
pub(crate) fn dense_backward(
    x: &[f32],
    w: &[f32],
    layout: Weight,
    y: Option<&[f32]>,
    dy: &[f32],
    act: Act,
    (m, k, n): (usize, usize, usize),
    need_x: bool,
) -> (Option<Vec<f32>>, Vec<f32>, Vec<f32>) {
    assert_eq!(dy.len(), m * n, "linear: output gradient");
    with_scratch(m * n, |dz| {
        dz.copy_from_slice(dy);
        if act.needs_output() {
            let y = y.expect("the activation's backward needs the output");
            let len = row_chunk(m, n * 64) * n.max(1);
            map_chunks(dz, len, worth_threads(m * n * 64), |i, g| {
                act.backward(&y[i * len..][..g.len()], g);
            });
        }
        // db: rows added in order.
        let mut db = vec![0.0f32; n];
        for row in dz.chunks_exact(n.max(1)) {
            simd::add_assign(&mut db, row);
        }
        // dW = xᵀ·dz (in × out), or its transpose dzᵀ·x (out × in).
        let mut dw = vec![0.0f32; k * n];
        let (xm, dzm) = (MatRef::new(x, m, k, k), MatRef::new(dz, m, n, n));
        match layout {
            Weight::InOut => gemm(
                MatMut::new(&mut dw, k, n, n),
                false,
                xm.t(),
                dzm,
                parallelism(m * k * n),
            ),
            Weight::OutIn => gemm(
                MatMut::new(&mut dw, n, k, k),
                false,
                dzm.t(),
                xm,
                parallelism(m * k * n),
            ),
        }
        // dx = dz·Wᵀ, by row chunks.
        let dz: &[f32] = dz;
        let dx = need_x.then(|| {
            let mut dx = vec![0.0f32; m * k];
            let rows = row_chunk(m, k * n);
            let one = |i: usize, dx: &mut [f32]| {
                let r = dx.len() / k.max(1);
                gemm(
                    MatMut::new(dx, r, k, k),
                    false,
                    MatRef::new(&dz[i * rows * n..(i * rows + r) * n], r, n, n),
                    layout.view(w, k, n).t(),
                    Parallelism::None,
                );
            };
            map_chunks(&mut dx, rows * k, rows < m, one);
            dx
        });
        (dx, dw, db)
    })
}
