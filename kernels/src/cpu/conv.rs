//! 2-D convolutions and transposed convolutions (groups 1, dilation 1) as
//! products over im2col matrices, a chunk of samples at a time.
//!
//! A convolution of a chunk of n samples is one product
//! `W [co, c·kh·kw] · cols [c·kh·kw, n·gh·gw]`; its weight gradient is
//! `dz [co, n·gh·gw] · colsᵀ`, one partial sum per chunk, added in chunk
//! order; its input gradient is col2im of `Wᵀ·dz`. A transposed convolution
//! is the adjoint: `cols = Wᵀ·x`, then col2im onto the output; its backward
//! passes are im2col of the output gradient and the same two products.

use gemm::Parallelism;
use rayon::prelude::*;

use super::{Act, MatMut, MatRef, gemm, parallelism, simd, with_scratch};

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

    /// The grid positions g (along one axis of image size `size`) whose tap
    /// `t` lands inside the image, g·s + t − p ∈ [0, size), as `lo..hi`.
    fn valid(size: usize, grid: usize, s: usize, t: usize, p: usize) -> (usize, usize) {
        // g·s ≥ p − t and g·s < size + p − t.
        let lo = if p > t { (p - t).div_ceil(s) } else { 0 };
        let hi = if size + p > t {
            (size + p - t).div_ceil(s)
        } else {
            0
        };
        let lo = lo.min(grid);
        (lo, hi.min(grid).max(lo))
    }

    /// `valid` along the width for every tap j.
    fn column_ranges(&self) -> Vec<(usize, usize)> {
        (0..self.kernel[1])
            .map(|j| Self::valid(self.w, self.grid[1], self.stride[1], j, self.padding[1]))
            .collect()
    }
}

/// cols[(ci·kh + i)·kw + j, off + gy·gw + gx] = x[ci, gy·sh + i − ph, gx·sw + j − pw]
/// (0 outside the image), for one image `x` `[c, h, w]`; `cols` has
/// leading dimension `ld`. Writes every element of its columns.
pub fn im2col(x: &[f32], g: &Geom, cols: &mut [f32], ld: usize, off: usize) {
    let [kh, kw] = g.kernel;
    let [sh, sw] = g.stride;
    let [ph, pw] = g.padding;
    let [gh, gw] = g.grid;
    let xr = g.column_ranges();
    for ci in 0..g.c {
        let plane = &x[ci * g.h * g.w..(ci + 1) * g.h * g.w];
        for i in 0..kh {
            let (ylo, yhi) = Geom::valid(g.h, gh, sh, i, ph);
            for j in 0..kw {
                let row = (ci * kh + i) * kw + j;
                let dst = &mut cols[row * ld + off..][..gh * gw];
                dst[..ylo * gw].fill(0.0);
                dst[yhi * gw..].fill(0.0);
            }
            for gy in ylo..yhi {
                let iy = gy * sh + i - ph;
                let src = &plane[iy * g.w..(iy + 1) * g.w];
                for (j, &(xlo, xhi)) in xr.iter().enumerate() {
                    let row = (ci * kh + i) * kw + j;
                    let d = &mut cols[row * ld + off + gy * gw..][..gw];
                    d[..xlo].fill(0.0);
                    d[xhi..].fill(0.0);
                    if xlo == xhi {
                        continue;
                    }
                    let x0 = xlo * sw + j - pw;
                    if sw == 1 {
                        d[xlo..xhi].copy_from_slice(&src[x0..x0 + (xhi - xlo)]);
                    } else {
                        for (v, &s) in d[xlo..xhi].iter_mut().zip(src[x0..].iter().step_by(sw)) {
                            *v = s;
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
    let [gh, gw] = g.grid;
    let xr = g.column_ranges();
    for ci in 0..g.c {
        let plane = &mut x[ci * g.h * g.w..(ci + 1) * g.h * g.w];
        for i in 0..kh {
            let (ylo, yhi) = Geom::valid(g.h, gh, sh, i, ph);
            for gy in ylo..yhi {
                let iy = gy * sh + i - ph;
                let dst = &mut plane[iy * g.w..(iy + 1) * g.w];
                for (j, &(xlo, xhi)) in xr.iter().enumerate() {
                    if xlo == xhi {
                        continue;
                    }
                    let row = (ci * kh + i) * kw + j;
                    let s = &cols[row * ld + off + gy * gw..][xlo..xhi];
                    let x0 = xlo * sw + j - pw;
                    if sw == 1 {
                        simd::add_assign(&mut dst[x0..x0 + s.len()], s);
                    } else {
                        for (d, &v) in dst[x0..].iter_mut().step_by(sw).zip(s) {
                            *d += v;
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

/// Adds the chunks' partial (dW, db) in chunk order.
fn sum_in_order(partials: Vec<(Vec<f32>, Vec<f32>)>) -> (Vec<f32>, Vec<f32>) {
    let mut it = partials.into_iter();
    let (mut dw, mut db) = it.next().expect("at least one chunk");
    for (pw, pb) in it {
        simd::add_assign(&mut dw, &pw);
        simd::add_assign(&mut db, &pb);
    }
    (dw, db)
}

/// Adds each channel's bias and applies the activation over one sample's
/// `[c, positions]` output.
fn bias_act(out: &mut [f32], bias: Option<&[f32]>, positions: usize, act: Act) {
    if let Some(b) = bias {
        for (plane, &b) in out.chunks_exact_mut(positions).zip(b) {
            simd::add_scalar(plane, b);
        }
    }
    act.forward(out);
}

/// Per-channel sums of one chunk `[n, c, positions]` (NCHW), sample by sample.
fn channel_sums(dz: &[f32], c: usize, positions: usize, into: &mut [f32]) {
    for sample in dz.chunks_exact(c * positions) {
        for (acc, plane) in into.iter_mut().zip(sample.chunks_exact(positions)) {
            *acc += plane.iter().sum::<f32>();
        }
    }
}

/// `[n, c, pos]` (NCHW samples) into `[c, n·pos]` (`out`, fully written).
fn gather_channels(x: &[f32], c: usize, pos: usize, out: &mut [f32]) {
    let n = x.len() / (c * pos).max(1);
    for (s, sample) in x.chunks_exact(c * pos).enumerate() {
        for (ch, plane) in sample.chunks_exact(pos).enumerate() {
            out[ch * n * pos + s * pos..][..pos].copy_from_slice(plane);
        }
    }
}

/// `[c, n·pos]` back into `[n, c, pos]` (`out`, fully written).
fn scatter_channels(x: &[f32], c: usize, pos: usize, out: &mut [f32]) {
    let n = x.len() / (c * pos).max(1);
    for (s, sample) in out.chunks_exact_mut(c * pos).enumerate() {
        for (ch, plane) in sample.chunks_exact_mut(pos).enumerate() {
            plane.copy_from_slice(&x[ch * n * pos + s * pos..][..pos]);
        }
    }
}

/// dz = dy · act′ for a chunk, into `out` (fully written).
fn output_gradient(dy: &[f32], y: Option<&[f32]>, act: Act, out: &mut [f32]) {
    out.copy_from_slice(dy);
    if act.needs_output() {
        act.backward(y.expect("the activation's backward needs the output"), out);
    }
}

// -------------------------------------------------------- convolution ----

/// A 2-D convolution: input geometry `g` (the image is one sample of the
/// input, the grid its output), `co` output channels, weight
/// `[co, c, kh, kw]`.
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
    let (kk, pos, olen) = (g.patch(), g.positions(), cv.out_len());
    assert_eq!(x.len(), batch * g.image(), "conv2d: input");
    assert_eq!(w.len(), co * kk, "conv2d: weight");
    assert_eq!(out.len(), batch * olen, "conv2d: output");
    let nb = sample_chunk(batch, pos);
    let par = chunk_parallelism(batch.div_ceil(nb), nb * pos * kk * co);
    out.par_chunks_mut(nb * olen)
        .enumerate()
        .for_each(|(i, out)| {
            let n = out.len() / olen;
            let cols_n = n * pos;
            with_scratch(kk * cols_n, |cols| {
                for s in 0..n {
                    let xs = &x[(i * nb + s) * g.image()..][..g.image()];
                    im2col(xs, g, cols, cols_n, s * pos);
                }
                let product = |dst: &mut [f32]| {
                    gemm(
                        MatMut::new(dst, co, cols_n, cols_n),
                        false,
                        MatRef::new(w, co, kk, kk),
                        MatRef::new(cols, kk, cols_n, cols_n),
                        par,
                    );
                };
                if n == 1 {
                    product(out);
                } else {
                    with_scratch(co * cols_n, |tmp| {
                        product(tmp);
                        scatter_channels(tmp, co, pos, out);
                    });
                }
            });
            for o in out.chunks_exact_mut(olen) {
                bias_act(o, b, pos, act);
            }
        });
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
        let chunk = s0 * olen..(s0 + n) * olen;
        let mut dw = vec![0.0f32; co * kk];
        let mut db = vec![0.0f32; co];
        with_scratch(co * cols_n, |dz_nchw| {
            output_gradient(
                &dy[chunk.clone()],
                y.map(|y| &y[chunk.clone()]),
                act,
                dz_nchw,
            );
            channel_sums(dz_nchw, co, pos, &mut db);
            with_scratch(if n == 1 { 0 } else { co * cols_n }, |gathered| {
                // dz as `[co, n·pos]`.
                let dz: &[f32] = if n == 1 {
                    dz_nchw
                } else {
                    gather_channels(dz_nchw, co, pos, gathered);
                    gathered
                };
                with_scratch(kk * cols_n, |cols| {
                    for s in 0..n {
                        let xs = &x[(s0 + s) * g.image()..][..g.image()];
                        im2col(xs, g, cols, cols_n, s * pos);
                    }
                    gemm(
                        MatMut::new(&mut dw, co, kk, kk),
                        false,
                        MatRef::new(dz, co, cols_n, cols_n),
                        MatRef::new(cols, kk, cols_n, cols_n).t(),
                        par,
                    );
                    if let Some(dx) = dx {
                        // dcols = Wᵀ·dz, then back onto each image.
                        gemm(
                            MatMut::new(cols, kk, cols_n, cols_n),
                            false,
                            MatRef::new(w, co, kk, kk).t(),
                            MatRef::new(dz, co, cols_n, cols_n),
                            par,
                        );
                        for (s, img) in dx.chunks_exact_mut(g.image()).enumerate() {
                            col2im(cols, cols_n, s * pos, g, img);
                        }
                    }
                });
            });
        });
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

/// A 2-D transposed convolution: `g` is one sample of its *output* (the
/// image) with the input as the grid, `ci` input channels; weight
/// `[ci, co, kh, kw]` (burn's layout), co = `g.c`.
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
    let (kk, pos, ci, ilen) = (g.patch(), g.positions(), ct.ci, ct.in_len());
    assert_eq!(x.len(), batch * ilen, "conv_transpose2d: input");
    assert_eq!(w.len(), ci * kk, "conv_transpose2d: weight");
    assert_eq!(out.len(), batch * g.image(), "conv_transpose2d: output");
    let nb = sample_chunk(batch, pos);
    let par = chunk_parallelism(batch.div_ceil(nb), nb * pos * kk * ci);
    out.par_chunks_mut(nb * g.image())
        .enumerate()
        .for_each(|(i, out)| {
            let n = out.len() / g.image();
            let cols_n = n * pos;
            let xs = &x[i * nb * ilen..][..n * ilen];
            with_scratch(if n == 1 { 0 } else { n * ilen }, |gathered| {
                // x as `[ci, n·pos]`.
                let xc: &[f32] = if n == 1 {
                    xs
                } else {
                    gather_channels(xs, ci, pos, gathered);
                    gathered
                };
                with_scratch(kk * cols_n, |cols| {
                    // cols = Wᵀ·x `[co·kh·kw, n·pos]`.
                    gemm(
                        MatMut::new(cols, kk, cols_n, cols_n),
                        false,
                        MatRef::new(w, ci, kk, kk).t(),
                        MatRef::new(xc, ci, cols_n, cols_n),
                        par,
                    );
                    out.fill(0.0);
                    for (s, img) in out.chunks_exact_mut(g.image()).enumerate() {
                        col2im(cols, cols_n, s * pos, g, img);
                        bias_act(img, b, g.h * g.w, act);
                    }
                });
            });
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
    let (kk, pos, ci, img, ilen) = (g.patch(), g.positions(), ct.ci, g.image(), ct.in_len());
    assert_eq!(dy.len(), batch * img, "conv_transpose2d: output gradient");
    let nb = sample_chunk(batch, pos);
    let chunks = batch.div_ceil(nb);
    let par = chunk_parallelism(chunks, nb * pos * kk * ci);
    let mut dx = vec![0.0f32; if need_x { batch * ilen } else { 0 }];
    let one = |i: usize, dx: Option<&mut [f32]>| -> (Vec<f32>, Vec<f32>) {
        let s0 = i * nb;
        let n = nb.min(batch - s0);
        let cols_n = n * pos;
        let chunk = s0 * img..(s0 + n) * img;
        let mut dw = vec![0.0f32; ci * kk];
        let mut db = vec![0.0f32; g.c];
        with_scratch(kk * cols_n, |cols| {
            with_scratch(n * img, |dz| {
                output_gradient(&dy[chunk.clone()], y.map(|y| &y[chunk.clone()]), act, dz);
                channel_sums(dz, g.c, g.h * g.w, &mut db);
                // The adjoint is a convolution: im2col of dz over the input grid.
                for (s, d) in dz.chunks_exact(img).enumerate() {
                    im2col(d, g, cols, cols_n, s * pos);
                }
            });
            let xs = &x[s0 * ilen..][..n * ilen];
            with_scratch(if n == 1 { 0 } else { n * ilen }, |gathered| {
                let xc: &[f32] = if n == 1 {
                    xs
                } else {
                    gather_channels(xs, ci, pos, gathered);
                    gathered
                };
                gemm(
                    MatMut::new(&mut dw, ci, kk, kk),
                    false,
                    MatRef::new(xc, ci, cols_n, cols_n),
                    MatRef::new(cols, kk, cols_n, cols_n).t(),
                    par,
                );
            });
            if let Some(dx) = dx {
                with_scratch(ci * cols_n, |dxc| {
                    gemm(
                        MatMut::new(dxc, ci, cols_n, cols_n),
                        false,
                        MatRef::new(w, ci, kk, kk),
                        MatRef::new(cols, kk, cols_n, cols_n),
                        par,
                    );
                    scatter_channels(dxc, ci, pos, dx);
                });
            }
        });
        (dw, db)
    };
    let partials: Vec<(Vec<f32>, Vec<f32>)> = if need_x {
        dx.par_chunks_mut(nb * ilen)
            .enumerate()
            .map(|(i, d)| one(i, Some(d)))
            .collect()
    } else {
        (0..chunks).into_par_iter().map(|i| one(i, None)).collect()
    };
    let (dw, db) = sum_in_order(partials);
    (need_x.then_some(dx), dw, db)
}
