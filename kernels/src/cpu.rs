//! The CPU kernels themselves, over plain `f32` slices (row-major, NCHW):
//! a checked wrapper of the `gemm` crate, activations applied in place,
//! im2col / col2im, and the forward and backward passes of a fused linear
//! layer, a 2-D convolution and a 2-D transposed convolution.
//!
//! Work is split into chunks whose bounds depend on the shapes only, never
//! on the number of threads or their timing; every sum over a batch adds the
//! chunks' partial sums in chunk order. So a result is a function of the
//! inputs alone (`../ARCHITECTURE.md`, "Invariants").

use gemm::Parallelism;
use rayon::prelude::*;

/// Below this many multiply-adds a product runs on one thread.
const PARALLEL_MACS: usize = 1 << 21;

/// The activation fused into a layer's output.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Act {
    Identity,
    Relu,
    /// max(x, 0) + slope·min(x, 0), slope > 0.
    LeakyRelu(f32),
    /// ELU with α = 1: x for x > 0, eˣ − 1 otherwise.
    Elu,
}

impl Act {
    /// y = act(z), in place. A NaN stays NaN (burn's activations keep it,
    /// and the learners refuse non-finite losses by seeing it).
    pub fn forward(self, v: &mut [f32]) {
        match self {
            Act::Identity => {}
            Act::Relu => v
                .iter_mut()
                .for_each(|x| *x = if *x < 0.0 { 0.0 } else { *x }),
            Act::LeakyRelu(s) => v
                .iter_mut()
                .for_each(|x| *x = if *x > 0.0 { *x } else { *x * s }),
            Act::Elu => v.iter_mut().for_each(|x| {
                if *x <= 0.0 {
                    *x = x.exp() - 1.0;
                }
            }),
        }
    }

    /// dz = dy · act′(z), in place on `dy`, from the output y = act(z)
    /// (every activation here is monotone, so y tells the branch; ELU's
    /// derivative eᶻ is y + 1).
    pub fn backward(self, y: &[f32], dy: &mut [f32]) {
        debug_assert_eq!(y.len(), dy.len());
        match self {
            Act::Identity => {}
            Act::Relu => dy.iter_mut().zip(y).for_each(|(g, &y)| {
                if y <= 0.0 {
                    *g = 0.0;
                }
            }),
            Act::LeakyRelu(s) => dy.iter_mut().zip(y).for_each(|(g, &y)| {
                if y <= 0.0 {
                    *g *= s;
                }
            }),
            Act::Elu => dy.iter_mut().zip(y).for_each(|(g, &y)| {
                if y <= 0.0 {
                    *g *= y + 1.0;
                }
            }),
        }
    }

    /// Whether the backward pass needs the forward output.
    pub fn needs_output(self) -> bool {
        self != Act::Identity
    }
}

/// A strided read-only matrix view.
#[derive(Debug, Clone, Copy)]
pub struct MatRef<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

impl<'a> MatRef<'a> {
    /// `rows × cols`, row-major with leading dimension `ld` (≥ cols).
    pub fn new(data: &'a [f32], rows: usize, cols: usize, ld: usize) -> Self {
        let m = Self {
            data,
            rows,
            cols,
            rs: ld,
            cs: 1,
        };
        m.check();
        m
    }

    /// The transpose, as a view of the same data.
    pub fn t(self) -> Self {
        Self {
            data: self.data,
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
        }
    }

    fn check(&self) {
        if self.rows > 0 && self.cols > 0 {
            let last = (self.rows - 1) * self.rs + (self.cols - 1) * self.cs;
            assert!(
                last < self.data.len(),
                "matrix view {}×{} (strides {}, {}) reaches element {last} of {}",
                self.rows,
                self.cols,
                self.rs,
                self.cs,
                self.data.len()
            );
        }
    }
}

/// A strided mutable matrix view.
#[derive(Debug)]
pub struct MatMut<'a> {
    data: &'a mut [f32],
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

impl<'a> MatMut<'a> {
    /// `rows × cols`, row-major with leading dimension `ld`.
    pub fn new(data: &'a mut [f32], rows: usize, cols: usize, ld: usize) -> Self {
        MatRef::new(data, rows, cols, ld);
        Self {
            data,
            rows,
            cols,
            rs: ld,
            cs: 1,
        }
    }
}

/// dst = lhs·rhs (`accumulate`: dst += lhs·rhs). Inside a sum over k, the
/// order of the terms is fixed by the shapes (gemm's blocking), never by
/// threads.
pub fn gemm(dst: MatMut<'_>, accumulate: bool, lhs: MatRef<'_>, rhs: MatRef<'_>, par: Parallelism) {
    let (m, n, k) = (dst.rows, dst.cols, lhs.cols);
    assert_eq!(lhs.rows, m, "gemm: lhs rows");
    assert_eq!(rhs.cols, n, "gemm: rhs cols");
    assert_eq!(rhs.rows, k, "gemm: inner dimension");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for r in 0..m {
                for c in 0..n {
                    dst.data[r * dst.rs + c * dst.cs] = 0.0;
                }
            }
        }
        return;
    }
    // SAFETY: the three views were bounds-checked at construction (every
    // element a view names lies inside its slice); `dst` is borrowed
    // mutably, so it overlaps neither operand.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.data.as_mut_ptr(),
            dst.cs as isize,
            dst.rs as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr(),
            rhs.cs as isize,
            rhs.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
}

fn parallelism(macs: usize) -> Parallelism {
    if macs >= PARALLEL_MACS && rayon::current_num_threads() > 1 {
        Parallelism::Rayon(0)
    } else {
        Parallelism::None
    }
}

// ------------------------------------------------------------- linear ----

/// Rows per chunk of a row-parallel product: whole when small, else ≥ 64
/// rows and at most 16 chunks.
fn row_chunk(m: usize, macs_per_row: usize) -> usize {
    if m * macs_per_row < PARALLEL_MACS {
        m.max(1)
    } else {
        m.div_ceil(16).max(64)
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
    (m, k, n): (usize, usize, usize),
    out: &mut [f32],
) {
    assert_eq!(x.len(), m * k, "linear: input");
    assert_eq!(w.len(), k * n, "linear: weight");
    assert_eq!(out.len(), m * n, "linear: output");
    let rows = row_chunk(m, k * n);
    let one = |(i, out): (usize, &mut [f32])| {
        let r = out.len() / n.max(1);
        if let Some(b) = b {
            for row in out.chunks_exact_mut(n) {
                row.copy_from_slice(b);
            }
        }
        let xs = &x[i * rows * k..(i * rows + r) * k];
        gemm(
            MatMut::new(out, r, n, n),
            b.is_some(),
            MatRef::new(xs, r, k, k),
            MatRef::new(w, k, n, n),
            Parallelism::None,
        );
        act.forward(out);
    };
    if rows >= m {
        one((0, out));
    } else {
        out.par_chunks_mut(rows * n).enumerate().for_each(one);
    }
}

/// Gradients of [`linear_forward`] from the output gradient `dy` (and the
/// output `y` when the activation needs it): (dx if `need_x`, dW `[k, n]`,
/// db `[n]`).
#[allow(clippy::too_many_arguments)]
pub fn linear_backward(
    x: &[f32],
    w: &[f32],
    y: Option<&[f32]>,
    dy: &[f32],
    act: Act,
    (m, k, n): (usize, usize, usize),
    need_x: bool,
) -> (Option<Vec<f32>>, Vec<f32>, Vec<f32>) {
    assert_eq!(dy.len(), m * n, "linear: output gradient");
    let mut dz = dy.to_vec();
    if act.needs_output() {
        let y = y.expect("the activation's backward needs the output");
        let rows = row_chunk(m, n * 64);
        dz.par_chunks_mut(rows * n.max(1))
            .zip(y.par_chunks(rows * n.max(1)))
            .for_each(|(g, y)| act.backward(y, g));
    }
    // db: rows added in order.
    let mut db = vec![0.0f32; n];
    for row in dz.chunks_exact(n.max(1)) {
        db.iter_mut().zip(row).for_each(|(a, &g)| *a += g);
    }
    // dW = xᵀ·dz.
    let mut dw = vec![0.0f32; k * n];
    gemm(
        MatMut::new(&mut dw, k, n, n),
        false,
        MatRef::new(x, m, k, k).t(),
        MatRef::new(&dz, m, n, n),
        parallelism(m * k * n),
    );
    // dx = dz·Wᵀ, by row chunks.
    let dx = need_x.then(|| {
        let mut dx = vec![0.0f32; m * k];
        let rows = row_chunk(m, k * n);
        let one = |(i, dx): (usize, &mut [f32])| {
            let r = dx.len() / k.max(1);
            let g = &dz[i * rows * n..(i * rows + r) * n];
            gemm(
                MatMut::new(dx, r, k, k),
                false,
                MatRef::new(g, r, n, n),
                MatRef::new(w, k, n, n).t(),
                Parallelism::None,
            );
        };
        if rows >= m {
            one((0, &mut dx));
        } else {
            dx.par_chunks_mut(rows * k).enumerate().for_each(one);
        }
        dx
    });
    (dx, dw, db)
}

// -------------------------------------------------- im2col / col2im ----

/// An image `[c, h, w]`, a kernel `kh × kw` at stride and padding, and the
/// grid of kernel positions `gh × gw`: a convolution's input and output, or
/// a transposed convolution's output and input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Geom {
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub kernel: [usize; 2],
    pub stride: [usize; 2],
    pub padding: [usize; 2],
    pub grid: [usize; 2],
}

impl Geom {
    /// Rows of the column matrix: c·kh·kw.
    pub fn patch(&self) -> usize {
        self.c * self.kernel[0] * self.kernel[1]
    }

    /// Kernel positions: gh·gw.
    pub fn positions(&self) -> usize {
        self.grid[0] * self.grid[1]
    }

    pub fn image(&self) -> usize {
        self.c * self.h * self.w
    }

    /// The grid positions `g` (along one axis of image size `size`) whose
    /// tap `t` lands inside the image: g·s + t − p ∈ [0, size).
    fn valid(size: usize, grid: usize, s: usize, t: usize, p: usize) -> (usize, usize) {
        // g·s ≥ p − t and g·s < size + p − t.
        let lo = if p > t { (p - t).div_ceil(s) } else { 0 };
        let hi = if size + p > t {
            (size + p - t).div_ceil(s)
        } else {
            0
        };
        (lo.min(grid), hi.min(grid).max(lo.min(grid)))
    }
}

/// cols[(ci·kh + i)·kw + j, off + gy·gw + gx] = x[ci, gy·sh + i − ph, gx·sw + j − pw]
/// (0 outside the image), for one image `x` `[c, h, w]`; `cols` has
/// leading dimension `ld`.
pub fn im2col(x: &[f32], g: &Geom, cols: &mut [f32], ld: usize, off: usize) {
    let [kh, kw] = g.kernel;
    let [sh, sw] = g.stride;
    let [ph, pw] = g.padding;
    let [gh, gw] = g.grid;
    for ci in 0..g.c {
        let plane = &x[ci * g.h * g.w..(ci + 1) * g.h * g.w];
        for i in 0..kh {
            let (ylo, yhi) = Geom::valid(g.h, gh, sh, i, ph);
            for j in 0..kw {
                let (xlo, xhi) = Geom::valid(g.w, gw, sw, j, pw);
                let row = (ci * kh + i) * kw + j;
                let dst = &mut cols[row * ld + off..row * ld + off + gh * gw];
                dst[..ylo * gw].fill(0.0);
                dst[yhi * gw..].fill(0.0);
                for gy in ylo..yhi {
                    let iy = gy * sh + i - ph;
                    let src = &plane[iy * g.w..(iy + 1) * g.w];
                    let d = &mut dst[gy * gw..(gy + 1) * gw];
                    d[..xlo].fill(0.0);
                    d[xhi..].fill(0.0);
                    if sw == 1 {
                        let x0 = xlo + j - pw;
                        d[xlo..xhi].copy_from_slice(&src[x0..x0 + (xhi - xlo)]);
                    } else {
                        for (gx, v) in d[xlo..xhi].iter_mut().enumerate() {
                            *v = src[(gx + xlo) * sw + j - pw];
                        }
                    }
                }
            }
        }
    }
}

/// The adjoint of [`im2col`]: x[ci, gy·sh + i − ph, gx·sw + j − pw] += cols[…]
/// for one image `x` `[c, h, w]` (not cleared first).
pub fn col2im(cols: &[f32], ld: usize, off: usize, g: &Geom, x: &mut [f32]) {
    let [kh, kw] = g.kernel;
    let [sh, sw] = g.stride;
    let [ph, pw] = g.padding;
    let [_, gw] = g.grid;
    for ci in 0..g.c {
        let plane = &mut x[ci * g.h * g.w..(ci + 1) * g.h * g.w];
        for i in 0..kh {
            let (ylo, yhi) = Geom::valid(g.h, g.grid[0], sh, i, ph);
            for j in 0..kw {
                let (xlo, xhi) = Geom::valid(g.w, gw, sw, j, pw);
                let row = (ci * kh + i) * kw + j;
                let src = &cols[row * ld + off..];
                for gy in ylo..yhi {
                    let iy = gy * sh + i - ph;
                    let dst = &mut plane[iy * g.w..(iy + 1) * g.w];
                    let s = &src[gy * gw..(gy + 1) * gw];
                    if sw == 1 {
                        let x0 = xlo + j - pw;
                        dst[x0..x0 + (xhi - xlo)]
                            .iter_mut()
                            .zip(&s[xlo..xhi])
                            .for_each(|(d, &v)| *d += v);
                    } else {
                        for gx in xlo..xhi {
                            dst[gx * sw + j - pw] += s[gx];
                        }
                    }
                }
            }
        }
    }
}

/// Samples per chunk of a batched convolution: enough kernel positions for
/// a wide product (≈ 4096 columns), at most 16 chunks, and at least 4 chunks
/// when the batch allows (two threads get work to share).
fn sample_chunk(batch: usize, positions: usize) -> usize {
    let wide = 4096usize.div_ceil(positions.max(1));
    wide.min(batch.div_ceil(4))
        .max(batch.div_ceil(16))
        .clamp(1, batch.max(1))
}

/// Inside a chunk: gemm threads only when the chunks cannot keep the
/// threads busy.
fn chunk_parallelism(chunks: usize, macs: usize) -> Parallelism {
    if chunks >= 2 {
        Parallelism::None
    } else {
        parallelism(macs)
    }
}

/// Adds `partials` (equal lengths) in order.
fn sum_in_order(partials: Vec<(Vec<f32>, Vec<f32>)>) -> (Vec<f32>, Vec<f32>) {
    let mut it = partials.into_iter();
    let (mut a, mut b) = it.next().expect("at least one chunk");
    for (pa, pb) in it {
        a.iter_mut().zip(&pa).for_each(|(x, y)| *x += y);
        b.iter_mut().zip(&pb).for_each(|(x, y)| *x += y);
    }
    (a, b)
}

/// Adds each channel's bias and applies the activation over one sample's
/// `[c, positions]` output.
fn bias_act(out: &mut [f32], bias: Option<&[f32]>, positions: usize, act: Act) {
    if let Some(b) = bias {
        for (plane, &b) in out.chunks_exact_mut(positions).zip(b) {
            plane.iter_mut().for_each(|v| *v += b);
        }
    }
    act.forward(out);
}

/// Per-channel sums of one chunk `[nb, c, positions]` (NCHW), sample by sample.
fn channel_sums(dz: &[f32], c: usize, positions: usize, into: &mut [f32]) {
    for sample in dz.chunks_exact(c * positions) {
        for (acc, plane) in into.iter_mut().zip(sample.chunks_exact(positions)) {
            *acc += plane.iter().sum::<f32>();
        }
    }
}

// -------------------------------------------------------- convolution ----

/// A 2-D convolution (groups 1, dilation 1): input geometry `g` (the image
/// is one sample of the input, the grid its output), `co` output channels,
/// weight `[co, c, kh, kw]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Conv {
    pub g: Geom,
    pub co: usize,
}

impl Conv {
    /// From input `[c, h, w]`, output channels, kernel, stride and padding.
    pub fn new(
        [c, h, w]: [usize; 3],
        co: usize,
        kernel: [usize; 2],
        stride: [usize; 2],
        padding: [usize; 2],
    ) -> Self {
        let out = |size: usize, k: usize, s: usize, p: usize| (size + 2 * p - k) / s + 1;
        let grid = [
            out(h, kernel[0], stride[0], padding[0]),
            out(w, kernel[1], stride[1], padding[1]),
        ];
        Self {
            g: Geom {
                c,
                h,
                w,
                kernel,
                stride,
                padding,
                grid,
            },
            co,
        }
    }

    pub fn out_len(&self) -> usize {
        self.co * self.g.positions()
    }
}

/// y = act(conv(x, W) + b) for a batch: `x` `[batch, c, h, w]`, `out`
/// `[batch, co, gh, gw]`.
pub fn conv2d_forward(
    x: &[f32],
    batch: usize,
    cv: &Conv,
    w: &[f32],
    b: Option<&[f32]>,
    act: Act,
    out: &mut [f32],
) {
    let (g, co) = (&cv.g, cv.co);
    let (kk, pos) = (g.patch(), g.positions());
    assert_eq!(x.len(), batch * g.image(), "conv2d: input");
    assert_eq!(w.len(), co * kk, "conv2d: weight");
    assert_eq!(out.len(), batch * cv.out_len(), "conv2d: output");
    let nb = sample_chunk(batch, pos);
    let chunks = batch.div_ceil(nb);
    let par = chunk_parallelism(chunks, nb * pos * kk * co);
    let one = |(i, out): (usize, &mut [f32])| {
        let n = out.len() / cv.out_len();
        let cols_n = n * pos;
        let mut cols = vec![0.0f32; kk * cols_n];
        for s in 0..n {
            let xs = &x[(i * nb + s) * g.image()..][..g.image()];
            im2col(xs, g, &mut cols, cols_n, s * pos);
        }
        if n == 1 {
            gemm(
                MatMut::new(out, co, pos, pos),
                false,
                MatRef::new(w, co, kk, kk),
                MatRef::new(&cols, kk, cols_n, cols_n),
                par,
            );
        } else {
            let mut tmp = vec![0.0f32; co * cols_n];
            gemm(
                MatMut::new(&mut tmp, co, cols_n, cols_n),
                false,
                MatRef::new(w, co, kk, kk),
                MatRef::new(&cols, kk, cols_n, cols_n),
                par,
            );
            for (s, o) in out.chunks_exact_mut(cv.out_len()).enumerate() {
                for (c, plane) in o.chunks_exact_mut(pos).enumerate() {
                    plane.copy_from_slice(&tmp[c * cols_n + s * pos..][..pos]);
                }
            }
        }
        for o in out.chunks_exact_mut(cv.out_len()) {
            bias_act(o, b, pos, act);
        }
    };
    out.par_chunks_mut(nb * cv.out_len())
        .enumerate()
        .for_each(one);
}

/// Gradients of [`conv2d_forward`] from the output gradient `dy` (and the
/// output `y` when the activation needs it): (dx if `need_x`, dW
/// `[co, c·kh·kw]`, db `[co]`).
#[allow(clippy::too_many_arguments)]
pub fn conv2d_backward(
    x: &[f32],
    batch: usize,
    cv: &Conv,
    w: &[f32],
    y: Option<&[f32]>,
    dy: &[f32],
    act: Act,
    need_x: bool,
) -> (Option<Vec<f32>>, Vec<f32>, Vec<f32>) {
    let (g, co) = (&cv.g, cv.co);
    let (kk, pos, olen) = (g.patch(), g.positions(), cv.out_len());
    assert_eq!(dy.len(), batch * olen, "conv2d: output gradient");
    let nb = sample_chunk(batch, pos);
    let chunks = batch.div_ceil(nb);
    let par = chunk_parallelism(chunks, nb * pos * kk * co);
    let mut dx = vec![0.0f32; if need_x { batch * g.image() } else { 0 }];
    let one = |i: usize, dx: Option<&mut [f32]>| -> (Vec<f32>, Vec<f32>) {
        let s0 = i * nb;
        let n = nb.min(batch - s0);
        let cols_n = n * pos;
        // dz `[co, n·pos]` gathered from the chunk's NCHW output gradient.
        let mut dz_nchw = dy[s0 * olen..(s0 + n) * olen].to_vec();
        if act.needs_output() {
            let y = y.expect("the activation's backward needs the output");
            act.backward(&y[s0 * olen..(s0 + n) * olen], &mut dz_nchw);
        }
        let mut db = vec![0.0f32; co];
        channel_sums(&dz_nchw, co, pos, &mut db);
        let dz = if n == 1 {
            dz_nchw
        } else {
            let mut dz = vec![0.0f32; co * cols_n];
            for (s, sample) in dz_nchw.chunks_exact(olen).enumerate() {
                for (c, plane) in sample.chunks_exact(pos).enumerate() {
                    dz[c * cols_n + s * pos..][..pos].copy_from_slice(plane);
                }
            }
            dz
        };
        let mut cols = vec![0.0f32; kk * cols_n];
        for s in 0..n {
            im2col(
                &x[(s0 + s) * g.image()..][..g.image()],
                g,
                &mut cols,
                cols_n,
                s * pos,
            );
        }
        let mut dw = vec![0.0f32; co * kk];
        gemm(
            MatMut::new(&mut dw, co, kk, kk),
            false,
            MatRef::new(&dz, co, cols_n, cols_n),
            MatRef::new(&cols, kk, cols_n, cols_n).t(),
            par,
        );
        if let Some(dx) = dx {
            // dcols = Wᵀ·dz, then back onto each image.
            gemm(
                MatMut::new(&mut cols, kk, cols_n, cols_n),
                false,
                MatRef::new(w, co, kk, kk).t(),
                MatRef::new(&dz, co, cols_n, cols_n),
                par,
            );
            for (s, img) in dx.chunks_exact_mut(g.image()).enumerate() {
                col2im(&cols, cols_n, s * pos, g, img);
            }
        }
        (dw, db)
    };
    let partials: Vec<(Vec<f32>, Vec<f32>)> = if need_x {
        dx.par_chunks_mut(nb * g.image())
            .enumerate()
            .map(|(i, d)| one(i, Some(d)))
            .collect()
    } else {
        (0..chunks).into_par_iter().map(|i| one(i, None)).collect()
    };
    let (dw, db) = sum_in_order(partials);
    (need_x.then_some(dx), dw, db)
}

// --------------------------------------------- transposed convolution ----

/// A 2-D transposed convolution (groups 1, dilation 1): `g` is one sample
/// of its *output* (the image) with the input as the grid, `ci` input
/// channels; weight `[ci, co, kh, kw]` (burn's layout), co = `g.c`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvT {
    pub g: Geom,
    pub ci: usize,
}

impl ConvT {
    /// From input `[ci, hi, wi]`, output channels, kernel, stride, padding
    /// and output padding: output (hi − 1)·s − 2p + k + op.
    pub fn new(
        [ci, hi, wi]: [usize; 3],
        co: usize,
        kernel: [usize; 2],
        stride: [usize; 2],
        padding: [usize; 2],
        padding_out: [usize; 2],
    ) -> Self {
        let out =
            |size: usize, k: usize, s: usize, p: usize, op: usize| (size - 1) * s + k + op - 2 * p;
        Self {
            g: Geom {
                c: co,
                h: out(hi, kernel[0], stride[0], padding[0], padding_out[0]),
                w: out(wi, kernel[1], stride[1], padding[1], padding_out[1]),
                kernel,
                stride,
                padding,
                grid: [hi, wi],
            },
            ci,
        }
    }

    pub fn in_len(&self) -> usize {
        self.ci * self.g.positions()
    }
}

/// Gathers a chunk of NCHW samples `[n, c, pos]` into `[c, n·pos]`.
fn gather_channels(x: &[f32], c: usize, pos: usize) -> Vec<f32> {
    let n = x.len() / (c * pos).max(1);
    if n == 1 {
        return x.to_vec();
    }
    let mut out = vec![0.0f32; x.len()];
    for (s, sample) in x.chunks_exact(c * pos).enumerate() {
        for (ch, plane) in sample.chunks_exact(pos).enumerate() {
            out[ch * n * pos + s * pos..][..pos].copy_from_slice(plane);
        }
    }
    out
}

/// y = act(conv_transpose(x, W) + b): `x` `[batch, ci, hi, wi]`, `out`
/// `[batch, co, ho, wo]`.
pub fn conv_transpose2d_forward(
    x: &[f32],
    batch: usize,
    ct: &ConvT,
    w: &[f32],
    b: Option<&[f32]>,
    act: Act,
    out: &mut [f32],
) {
    let g = &ct.g;
    let (kk, pos, ci) = (g.patch(), g.positions(), ct.ci);
    assert_eq!(x.len(), batch * ct.in_len(), "conv_transpose2d: input");
    assert_eq!(w.len(), ci * kk, "conv_transpose2d: weight");
    assert_eq!(out.len(), batch * g.image(), "conv_transpose2d: output");
    let nb = sample_chunk(batch, pos);
    let chunks = batch.div_ceil(nb);
    let par = chunk_parallelism(chunks, nb * pos * kk * ci);
    out.par_chunks_mut(nb * g.image())
        .enumerate()
        .for_each(|(i, out)| {
            let n = out.len() / g.image();
            let cols_n = n * pos;
            let xc = gather_channels(&x[i * nb * ct.in_len()..][..n * ct.in_len()], ci, pos);
            // cols = Wᵀ·x `[co·kh·kw, n·pos]`.
            let mut cols = vec![0.0f32; kk * cols_n];
            gemm(
                MatMut::new(&mut cols, kk, cols_n, cols_n),
                false,
                MatRef::new(w, ci, kk, kk).t(),
                MatRef::new(&xc, ci, cols_n, cols_n),
                par,
            );
            out.fill(0.0);
            for (s, img) in out.chunks_exact_mut(g.image()).enumerate() {
                col2im(&cols, cols_n, s * pos, g, img);
                bias_act(img, b, g.h * g.w, act);
            }
        });
}

/// Gradients of [`conv_transpose2d_forward`]: (dx if `need_x`, dW
/// `[ci, co·kh·kw]`, db `[co]`).
#[allow(clippy::too_many_arguments)]
pub fn conv_transpose2d_backward(
    x: &[f32],
    batch: usize,
    ct: &ConvT,
    w: &[f32],
    y: Option<&[f32]>,
    dy: &[f32],
    act: Act,
    need_x: bool,
) -> (Option<Vec<f32>>, Vec<f32>, Vec<f32>) {
    let g = &ct.g;
    let (kk, pos, ci, img) = (g.patch(), g.positions(), ct.ci, g.image());
    assert_eq!(dy.len(), batch * img, "conv_transpose2d: output gradient");
    let nb = sample_chunk(batch, pos);
    let chunks = batch.div_ceil(nb);
    let par = chunk_parallelism(chunks, nb * pos * kk * ci);
    let mut dx = vec![0.0f32; if need_x { batch * ct.in_len() } else { 0 }];
    let one = |i: usize, dx: Option<&mut [f32]>| -> (Vec<f32>, Vec<f32>) {
        let s0 = i * nb;
        let n = nb.min(batch - s0);
        let cols_n = n * pos;
        let mut dz = dy[s0 * img..(s0 + n) * img].to_vec();
        if act.needs_output() {
            let y = y.expect("the activation's backward needs the output");
            act.backward(&y[s0 * img..(s0 + n) * img], &mut dz);
        }
        let mut db = vec![0.0f32; g.c];
        channel_sums(&dz, g.c, g.h * g.w, &mut db);
        // The adjoint is a convolution: im2col of dz over the input grid.
        let mut cols = vec![0.0f32; kk * cols_n];
        for (s, d) in dz.chunks_exact(img).enumerate() {
            im2col(d, g, &mut cols, cols_n, s * pos);
        }
        let xc = gather_channels(&x[s0 * ct.in_len()..][..n * ct.in_len()], ci, pos);
        let mut dw = vec![0.0f32; ci * kk];
        gemm(
            MatMut::new(&mut dw, ci, kk, kk),
            false,
            MatRef::new(&xc, ci, cols_n, cols_n),
            MatRef::new(&cols, kk, cols_n, cols_n).t(),
            par,
        );
        if let Some(dx) = dx {
            let mut dxc = vec![0.0f32; ci * cols_n];
            gemm(
                MatMut::new(&mut dxc, ci, cols_n, cols_n),
                false,
                MatRef::new(w, ci, kk, kk),
                MatRef::new(&cols, kk, cols_n, cols_n),
                par,
            );
            for (s, sample) in dx.chunks_exact_mut(ct.in_len()).enumerate() {
                for (c, plane) in sample.chunks_exact_mut(pos).enumerate() {
                    plane.copy_from_slice(&dxc[c * cols_n + s * pos..][..pos]);
                }
            }
        }
        (dw, db)
    };
    let partials: Vec<(Vec<f32>, Vec<f32>)> = if need_x {
        dx.par_chunks_mut(nb * ct.in_len())
            .enumerate()
            .map(|(i, d)| one(i, Some(d)))
            .collect()
    } else {
        (0..chunks).into_par_iter().map(|i| one(i, None)).collect()
    };
    let (dw, db) = sum_in_order(partials);
    (need_x.then_some(dx), dw, db)
}
