//! 2-D convolutions and transposed convolutions (groups 1, dilation 1) as
//! products over im2col matrices, a chunk of samples at a time.
//!
//! A convolution of a chunk of n samples is one product
//! `W [co, K] · P [K, n·gh·gw]` with P the patch matrix (K = c·kh·kw);
//! its weight gradient is `dz [co, n·gh·gw] · Pᵀ`, one partial sum per
//! chunk, added in chunk order; its input gradient is col2im of `Wᵀ·dz`. A
//! transposed convolution is the adjoint: `P = Wᵀ·x`, then col2im onto the
//! output; its backward passes are im2col of the output gradient and the
//! same two products.
//!
//! The patch matrix lies in memory one of two ways ([`Patches`]): as rows
//! of kernel positions for images of few channels (the first convolution,
//! the last transposed one), or channels-last — one row of c·kh·kw values
//! per position — for images of many channels, where the plane layout
//! would copy runs of a few values only.

use std::borrow::Cow;

use gemm::Parallelism;

use super::linear::{Weight, dense_backward, dense_forward};
use super::{
    Act, MatMut, MatRef, gemm, map_chunks, map_indices, parallelism, simd, with_scratch,
    worth_threads,
};

/// Channels from which an image's patch matrix is built channels-last.
pub const CHANNELS_LAST_MIN: usize = 8;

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

    /// The kernel covers the image exactly, once (one position, no
    /// padding): the layer is a linear one over the flattened sample.
    fn is_dense(&self) -> bool {
        self.grid == [1, 1] && self.padding == [0, 0] && self.kernel == [self.h, self.w]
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
/// leading dimension `ld`. Writes every element of its columns. A
/// horizontal stride > 1 first splits each row into its stride phases, so
/// every run is a plain copy.
pub fn im2col(x: &[f32], g: &Geom, cols: &mut [f32], ld: usize, off: usize) {
    let [kh, kw] = g.kernel;
    let [sh, sw] = g.stride;
    let [ph, pw] = g.padding;
    let [gh, gw] = g.grid;
    let xr = g.column_ranges();
    let plen = g.w.div_ceil(sw);
    with_scratch(if sw == 1 { 0 } else { sw * g.h * plen }, |phases| {
        for ci in 0..g.c {
            let plane = &x[ci * g.h * g.w..(ci + 1) * g.h * g.w];
            if sw > 1 {
                split_phases(plane, g.h, g.w, sw, phases);
            }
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
                    for (j, &(xlo, xhi)) in xr.iter().enumerate() {
                        let row = (ci * kh + i) * kw + j;
                        let d = &mut cols[row * ld + off + gy * gw..][..gw];
                        if xlo > 0 {
                            d[..xlo].fill(0.0);
                        }
                        if xhi < gw {
                            d[xhi..].fill(0.0);
                        }
                        if xlo == xhi {
                            continue;
                        }
                        let (src, t0) = if sw == 1 {
                            (&plane[iy * g.w..(iy + 1) * g.w], xlo + j - pw)
                        } else {
                            phase_row(phases, g.h, plen, sw, iy, xlo, j, pw)
                        };
                        copy(&mut d[xlo..xhi], &src[t0..t0 + (xhi - xlo)]);
                    }
                }
            }
        }
    });
}

/// The adjoint of [`im2col`]: x[ci, gy·sh + i − ph, gx·sw + j − pw] += cols[…]
/// for one image `x` `[c, h, w]` (not cleared first).
pub fn col2im(cols: &[f32], ld: usize, off: usize, g: &Geom, x: &mut [f32]) {
    let [kh, kw] = g.kernel;
    let [sh, sw] = g.stride;
    let [ph, pw] = g.padding;
    let [gh, gw] = g.grid;
    let xr = g.column_ranges();
    let plen = g.w.div_ceil(sw);
    with_scratch(if sw == 1 { 0 } else { sw * g.h * plen }, |phases| {
        for ci in 0..g.c {
            let plane = &mut x[ci * g.h * g.w..(ci + 1) * g.h * g.w];
            phases.fill(0.0);
            for i in 0..kh {
                let (ylo, yhi) = Geom::valid(g.h, gh, sh, i, ph);
                for gy in ylo..yhi {
                    let iy = gy * sh + i - ph;
                    for (j, &(xlo, xhi)) in xr.iter().enumerate() {
                        if xlo == xhi {
                            continue;
                        }
                        let row = (ci * kh + i) * kw + j;
                        let s = &cols[row * ld + off + gy * gw..][xlo..xhi];
                        if sw == 1 {
                            let x0 = xlo + j - pw;
                            add(&mut plane[iy * g.w + x0..][..s.len()], s);
                        } else {
                            let (r, t0) = phase_of(xlo, j, pw, sw);
                            let at = (r * g.h + iy) * plen + t0;
                            add(&mut phases[at..at + s.len()], s);
                        }
                    }
                }
            }
            if sw > 1 {
                merge_phases(phases, g.h, g.w, sw, plane);
            }
        }
    });
}

/// dst = src: an inline loop for the short runs of small grids (a
/// `memcpy` call costs more than the copy there).
#[inline(always)]
fn copy(dst: &mut [f32], src: &[f32]) {
    if dst.len() <= 16 {
        for (d, &v) in dst.iter_mut().zip(src) {
            *d = v;
        }
    } else {
        dst.copy_from_slice(src);
    }
}

/// dst += src, inline for short runs (see [`copy`]).
#[inline(always)]
fn add(dst: &mut [f32], src: &[f32]) {
    if dst.len() <= 16 {
        for (d, &v) in dst.iter_mut().zip(src) {
            *d += v;
        }
    } else {
        simd::add_assign(dst, src);
    }
}

/// For tap j at grid column g0: the stride phase r and the index t0 in that
/// phase of input column g0·s + j − p (which lies inside the image).
fn phase_of(g0: usize, j: usize, p: usize, s: usize) -> (usize, usize) {
    let ix = g0 * s + j - p;
    (ix % s, ix / s)
}

/// The phase row holding input row `iy` for tap `j` from grid column `g0`,
/// and the index of that column in it.
#[allow(clippy::too_many_arguments)]
fn phase_row(
    phases: &[f32],
    h: usize,
    plen: usize,
    s: usize,
    iy: usize,
    g0: usize,
    j: usize,
    p: usize,
) -> (&[f32], usize) {
    let (r, t0) = phase_of(g0, j, p, s);
    (&phases[(r * h + iy) * plen..][..plen], t0)
}

/// phases[(r·h + y)·plen + t] = plane[y·w + t·s + r] (where t·s + r < w).
fn split_phases(plane: &[f32], h: usize, w: usize, s: usize, phases: &mut [f32]) {
    let plen = w.div_ceil(s);
    for y in 0..h {
        let row = &plane[y * w..(y + 1) * w];
        for r in 0..s {
            let dst = &mut phases[(r * h + y) * plen..][..plen];
            for (d, &v) in dst.iter_mut().zip(row[r..].iter().step_by(s)) {
                *d = v;
            }
        }
    }
}

/// plane[y·w + t·s + r] += phases[(r·h + y)·plen + t]: the inverse of
/// [`split_phases`], adding.
fn merge_phases(phases: &[f32], h: usize, w: usize, s: usize, plane: &mut [f32]) {
    let plen = w.div_ceil(s);
    for y in 0..h {
        let row = &mut plane[y * w..(y + 1) * w];
        for r in 0..s {
            let src = &phases[(r * h + y) * plen..][..plen];
            for (d, &v) in row[r..].iter_mut().step_by(s).zip(src) {
                *d += v;
            }
        }
    }
}

/// `[c, hw]` → `[hw, c]`, in blocks of 8 × 8 so reads and writes stay in cache.
fn to_channels_last(x: &[f32], c: usize, hw: usize, out: &mut [f32]) {
    for c0 in (0..c).step_by(8) {
        for p0 in (0..hw).step_by(8) {
            for ch in c0..(c0 + 8).min(c) {
                for p in p0..(p0 + 8).min(hw) {
                    out[p * c + ch] = x[ch * hw + p];
                }
            }
        }
    }
}

/// x[ch, p] += xcl[p, ch]: a channels-last image added onto a channels-first one.
fn add_channels_first(xcl: &[f32], c: usize, hw: usize, x: &mut [f32]) {
    for c0 in (0..c).step_by(8) {
        for p0 in (0..hw).step_by(8) {
            for ch in c0..(c0 + 8).min(c) {
                for p in p0..(p0 + 8).min(hw) {
                    x[ch * hw + p] += xcl[p * c + ch];
                }
            }
        }
    }
}

/// The taps j of a kernel row that land inside a row of width `w` from
/// grid column `gx`: gx·s + j − p ∈ [0, w).
fn tap_range(gx: usize, s: usize, p: usize, kw: usize, w: usize) -> (usize, usize) {
    let x0 = gx * s;
    let lo = p.saturating_sub(x0).min(kw);
    let hi = (w + p).saturating_sub(x0).min(kw).max(lo);
    (lo, hi)
}

/// Channels-last patches: rows[row0 + gy·gw + gx, (i·kw + j)·c + ci] =
/// xcl[iy, ix, ci] (0 outside), for one image `xcl` `[h, w, c]`; rows of
/// length K. Writes every element of its rows.
fn im2col_channels_last(xcl: &[f32], g: &Geom, rows: &mut [f32], row0: usize) {
    let ([kh, kw], [sh, sw], [ph, pw], [gh, gw], c) = (g.kernel, g.stride, g.padding, g.grid, g.c);
    let kk = g.patch();
    for gy in 0..gh {
        for gx in 0..gw {
            let r = &mut rows[(row0 + gy * gw + gx) * kk..][..kk];
            let (jlo, jhi) = tap_range(gx, sw, pw, kw, g.w);
            for i in 0..kh {
                let seg = &mut r[i * kw * c..][..kw * c];
                let iy = (gy * sh + i).wrapping_sub(ph);
                if iy >= g.h || jlo == jhi {
                    seg.fill(0.0);
                    continue;
                }
                seg[..jlo * c].fill(0.0);
                seg[jhi * c..].fill(0.0);
                let ix = gx * sw + jlo - pw;
                seg[jlo * c..jhi * c]
                    .copy_from_slice(&xcl[(iy * g.w + ix) * c..][..(jhi - jlo) * c]);
            }
        }
    }
}

/// The adjoint of [`im2col_channels_last`]: adds rows onto `xcl` `[h, w, c]`.
fn col2im_channels_last(rows: &[f32], row0: usize, g: &Geom, xcl: &mut [f32]) {
    let ([kh, kw], [sh, sw], [ph, pw], [gh, gw], c) = (g.kernel, g.stride, g.padding, g.grid, g.c);
    let kk = g.patch();
    for gy in 0..gh {
        for gx in 0..gw {
            let r = &rows[(row0 + gy * gw + gx) * kk..][..kk];
            let (jlo, jhi) = tap_range(gx, sw, pw, kw, g.w);
            if jlo == jhi {
                continue;
            }
            for i in 0..kh {
                let iy = (gy * sh + i).wrapping_sub(ph);
                if iy >= g.h {
                    continue;
                }
                let ix = gx * sw + jlo - pw;
                simd::add_assign(
                    &mut xcl[(iy * g.w + ix) * c..][..(jhi - jlo) * c],
                    &r[(i * kw + jlo) * c..(i * kw + jhi) * c],
                );
            }
        }
    }
}

/// How a chunk's patch matrix P `[K, N]` (K = c·kh·kw, N = n·gh·gw) lies in
/// memory, chosen by the image's channels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Patches {
    /// P[k, col] row-major, k = (ci·kh + i)·kw + j: the weight's own order.
    Planes,
    /// Pᵀ row-major (one row per position), k = (i·kw + j)·c + ci.
    ChannelsLast,
}

impl Patches {
    /// Channels-last for images of many channels when the call's kernel
    /// positions (`columns`, over the batch) outnumber the weight's `outer`
    /// rows: the weight is reordered once per call, which costs what one
    /// column of products costs per row.
    fn of(g: &Geom, columns: usize, outer: usize) -> Self {
        if g.c >= CHANNELS_LAST_MIN && columns >= outer {
            Self::ChannelsLast
        } else {
            Self::Planes
        }
    }

    /// P as a `[K, N]` matrix.
    fn view(self, buf: &[f32], k: usize, n: usize) -> MatRef<'_> {
        match self {
            Self::Planes => MatRef::new(buf, k, n, n),
            Self::ChannelsLast => MatRef::strided(buf, k, n, 1, k),
        }
    }

    fn view_mut(self, buf: &mut [f32], k: usize, n: usize) -> MatMut<'_> {
        match self {
            Self::Planes => MatMut::new(buf, k, n, n),
            Self::ChannelsLast => MatMut::strided(buf, k, n, 1, k),
        }
    }

    /// The patches of image `x` `[c, h, w]` as columns s·pos.. of P
    /// (`n` columns in all).
    fn im2col(self, x: &[f32], g: &Geom, buf: &mut [f32], n: usize, s: usize) {
        let pos = g.positions();
        match self {
            Self::Planes => im2col(x, g, buf, n, s * pos),
            Self::ChannelsLast => with_scratch(g.image(), |xcl| {
                to_channels_last(x, g.c, g.h * g.w, xcl);
                im2col_channels_last(xcl, g, buf, s * pos);
            }),
        }
    }

    /// Adds columns s·pos.. of P back onto image `x` `[c, h, w]`.
    fn col2im(self, buf: &[f32], n: usize, s: usize, g: &Geom, x: &mut [f32]) {
        let pos = g.positions();
        match self {
            Self::Planes => col2im(buf, n, s * pos, g, x),
            Self::ChannelsLast => with_scratch(g.image(), |xcl| {
                xcl.fill(0.0);
                col2im_channels_last(buf, s * pos, g, xcl);
                add_channels_first(xcl, g.c, g.h * g.w, x);
            }),
        }
    }

    /// A weight `[outer, c, kh, kw]` with its patch axis in this order.
    fn weight<'a>(self, w: &'a [f32], outer: usize, g: &Geom) -> Cow<'a, [f32]> {
        match self {
            Self::Planes => Cow::Borrowed(w),
            Self::ChannelsLast => {
                Cow::Owned(transpose_blocks(w, outer, g.c, g.kernel[0] * g.kernel[1]))
            }
        }
    }

    /// A weight gradient in this order back to `[outer, c, kh, kw]`.
    fn weight_back(self, dw: Vec<f32>, outer: usize, g: &Geom) -> Vec<f32> {
        match self {
            Self::Planes => dw,
            Self::ChannelsLast => transpose_blocks(&dw, outer, g.kernel[0] * g.kernel[1], g.c),
        }
    }
}

/// Floats of patch matrix a sub-chunk may fill: 1 MiB, so it stays in a
/// core's L2 cache between the im2col that writes it and the products (and
/// col2im) that read it.
const PATCH_CACHE_FLOATS: usize = 1 << 18;

/// Most tasks a batch is split into: each keeps its own partial weight
/// gradient, and the partials are added in task order.
const MAX_TASKS: usize = 8;

/// Fewest kernel positions (samples × grid) a task takes: below that its
/// products are too narrow to pay for packing the weight.
const MIN_TASK_COLUMNS: usize = 256;

/// How a batched (transposed) convolution is cut: `tasks` contiguous runs of
/// `per_task` samples (the thread-level work, and one partial dW each), each
/// walked in sub-chunks of `sub` samples (the cache-level work). Every bound
/// is a function of the shapes alone.
#[derive(Debug, Clone, Copy)]
struct Split {
    per_task: usize,
    sub: usize,
    tasks: usize,
}

impl Split {
    fn new(batch: usize, positions: usize, patch_floats_per_sample: usize) -> Self {
        let tasks = (batch * positions / MIN_TASK_COLUMNS).clamp(1, batch.clamp(1, MAX_TASKS));
        let per_task = batch.div_ceil(tasks).max(1);
        let sub = (PATCH_CACHE_FLOATS / patch_floats_per_sample.max(1)).clamp(1, per_task);
        Self {
            per_task,
            sub,
            tasks: batch.div_ceil(per_task).max(1),
        }
    }

    /// The sub-chunks of task `t` as (first sample, samples).
    fn subs(self, t: usize, batch: usize) -> impl Iterator<Item = (usize, usize)> {
        let start = t * self.per_task;
        let end = (start + self.per_task).min(batch);
        (start..end)
            .step_by(self.sub)
            .map(move |s0| (s0, self.sub.min(end - s0)))
    }
}

/// How a call spreads over threads: across tasks when there are several
/// and the work is worth it, else inside the one task's products (gemm's
/// threads) when that is; `macs` is the whole call's.
fn plan_threads(tasks: usize, macs: usize) -> (bool, Parallelism) {
    if tasks >= 2 {
        (worth_threads(macs), Parallelism::None)
    } else {
        (false, parallelism(macs))
    }
}

/// Adds the tasks' partial (dW, db) in task order.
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
            copy(&mut out[ch * n * pos + s * pos..][..pos], plane);
        }
    }
}

/// `f` of `x` (`[n, c, pos]`) as `[c, n·pos]`: `x` itself for one sample,
/// else gathered into a scratch buffer.
fn with_channels_major<R>(x: &[f32], c: usize, pos: usize, f: impl FnOnce(&[f32]) -> R) -> R {
    if x.len() == c * pos {
        return f(x);
    }
    with_scratch(x.len(), |gathered| {
        gather_channels(x, c, pos, gathered);
        f(gathered)
    })
}

/// `[c, n·pos]` back into `[n, c, pos]` (`out`, fully written).
fn scatter_channels(x: &[f32], c: usize, pos: usize, out: &mut [f32]) {
    let n = x.len() / (c * pos).max(1);
    for (s, sample) in out.chunks_exact_mut(c * pos).enumerate() {
        for (ch, plane) in sample.chunks_exact_mut(pos).enumerate() {
            copy(plane, &x[ch * n * pos + s * pos..][..pos]);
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
    let (kk, pos, olen, img) = (g.patch(), g.positions(), cv.out_len(), g.image());
    assert_eq!(x.len(), batch * img, "conv2d: input");
    assert_eq!(w.len(), co * kk, "conv2d: weight");
    assert_eq!(out.len(), batch * olen, "conv2d: output");
    if g.is_dense() {
        return dense_forward(x, w, Weight::OutIn, b, act, (batch, kk, co), out);
    }
    let split = Split::new(batch, pos, kk * pos);
    let (threads, par) = plan_threads(split.tasks, batch * pos * kk * co);
    let patches = Patches::of(g, batch * pos, co);
    let w = patches.weight(w, co, g);
    map_chunks(out, split.per_task * olen, threads, |t, out_task| {
        for (s0, n) in split.subs(t, batch) {
            let out = &mut out_task[(s0 - t * split.per_task) * olen..][..n * olen];
            let cols_n = n * pos;
            with_scratch(kk * cols_n, |cols| {
                for s in 0..n {
                    patches.im2col(&x[(s0 + s) * img..][..img], g, cols, cols_n, s);
                }
                let product = |dst: &mut [f32]| {
                    gemm(
                        MatMut::new(dst, co, cols_n, cols_n),
                        false,
                        MatRef::new(&w, co, kk, kk),
                        patches.view(cols, kk, cols_n),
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
    let (kk, pos, olen, img) = (g.patch(), g.positions(), cv.out_len(), g.image());
    assert_eq!(dy.len(), batch * olen, "conv2d: output gradient");
    if g.is_dense() {
        return dense_backward(x, w, Weight::OutIn, y, dy, act, (batch, kk, co), need_x);
    }
    let split = Split::new(batch, pos, kk * pos);
    let (threads, par) = plan_threads(split.tasks, batch * pos * kk * co);
    let patches = Patches::of(g, batch * pos, co);
    let w = patches.weight(w, co, g);
    let mut dx = vec![0.0f32; if need_x { batch * img } else { 0 }];
    let task = |t: usize, mut dx_task: Option<&mut [f32]>| -> (Vec<f32>, Vec<f32>) {
        let mut dw = vec![0.0f32; co * kk];
        let mut db = vec![0.0f32; co];
        for (j, (s0, n)) in split.subs(t, batch).enumerate() {
            let cols_n = n * pos;
            let chunk = s0 * olen..(s0 + n) * olen;
            with_scratch(co * cols_n, |dz_nchw| {
                output_gradient(
                    &dy[chunk.clone()],
                    y.map(|y| &y[chunk.clone()]),
                    act,
                    dz_nchw,
                );
                channel_sums(dz_nchw, co, pos, &mut db);
                // dz as `[co, n·pos]`.
                with_channels_major(dz_nchw, co, pos, |dz| {
                    with_scratch(kk * cols_n, |cols| {
                        for s in 0..n {
                            patches.im2col(&x[(s0 + s) * img..][..img], g, cols, cols_n, s);
                        }
                        // dW (+)= dz·Pᵀ, sub-chunks added in order.
                        gemm(
                            MatMut::new(&mut dw, co, kk, kk),
                            j > 0,
                            MatRef::new(dz, co, cols_n, cols_n),
                            patches.view(cols, kk, cols_n).t(),
                            par,
                        );
                        if let Some(dx_task) = dx_task.as_deref_mut() {
                            // dP = Wᵀ·dz, then back onto each image.
                            gemm(
                                patches.view_mut(cols, kk, cols_n),
                                false,
                                MatRef::new(&w, co, kk, kk).t(),
                                MatRef::new(dz, co, cols_n, cols_n),
                                par,
                            );
                            let base = (s0 - t * split.per_task) * img;
                            let dx = &mut dx_task[base..base + n * img];
                            for (s, im) in dx.chunks_exact_mut(img).enumerate() {
                                patches.col2im(cols, cols_n, s, g, im);
                            }
                        }
                    });
                });
            });
        }
        (dw, db)
    };
    let partials = if need_x {
        map_chunks(&mut dx, split.per_task * img, threads, |t, d| {
            task(t, Some(d))
        })
    } else {
        map_indices(split.tasks, threads, |t| task(t, None))
    };
    let (dw, db) = sum_in_order(partials);
    (need_x.then_some(dx), patches.weight_back(dw, co, g), db)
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
    let (kk, pos, ci, ilen, img) = (g.patch(), g.positions(), ct.ci, ct.in_len(), g.image());
    assert_eq!(x.len(), batch * ilen, "conv_transpose2d: input");
    assert_eq!(w.len(), ci * kk, "conv_transpose2d: weight");
    assert_eq!(out.len(), batch * img, "conv_transpose2d: output");
    if g.is_dense() {
        // One input position whose kernel is the whole output: x·W with each
        // channel's bias over its kh·kw outputs.
        let taps = g.kernel[0] * g.kernel[1];
        let bias: Option<Vec<f32>> = b.map(|b| {
            b.iter()
                .flat_map(|&v| std::iter::repeat_n(v, taps))
                .collect()
        });
        return dense_forward(
            x,
            w,
            Weight::InOut,
            bias.as_deref(),
            act,
            (batch, ci, kk),
            out,
        );
    }
    let split = Split::new(batch, pos, kk * pos);
    let (threads, par) = plan_threads(split.tasks, batch * pos * kk * ci);
    let patches = Patches::of(g, batch * pos, ci);
    let w = patches.weight(w, ci, g);
    map_chunks(out, split.per_task * img, threads, |t, out_task| {
        for (s0, n) in split.subs(t, batch) {
            let out = &mut out_task[(s0 - t * split.per_task) * img..][..n * img];
            let cols_n = n * pos;
            let xs = &x[s0 * ilen..][..n * ilen];
            // x as `[ci, n·pos]`.
            with_channels_major(xs, ci, pos, |xc| {
                with_scratch(kk * cols_n, |cols| {
                    // P = Wᵀ·x `[co·kh·kw, n·pos]`.
                    gemm(
                        patches.view_mut(cols, kk, cols_n),
                        false,
                        MatRef::new(&w, ci, kk, kk).t(),
                        MatRef::new(xc, ci, cols_n, cols_n),
                        par,
                    );
                    out.fill(0.0);
                    for (s, im) in out.chunks_exact_mut(img).enumerate() {
                        patches.col2im(cols, cols_n, s, g, im);
                        bias_act(im, b, g.h * g.w, act);
                    }
                });
            });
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
    let (kk, pos, ci, img, ilen) = (g.patch(), g.positions(), ct.ci, g.image(), ct.in_len());
    assert_eq!(dy.len(), batch * img, "conv_transpose2d: output gradient");
    if g.is_dense() {
        let taps = g.kernel[0] * g.kernel[1];
        let (dx, dw, db) = dense_backward(x, w, Weight::InOut, y, dy, act, (batch, ci, kk), need_x);
        let db = db.chunks_exact(taps).map(|t| t.iter().sum()).collect();
        return (dx, dw, db);
    }
    let split = Split::new(batch, pos, kk * pos);
    let (threads, par) = plan_threads(split.tasks, batch * pos * kk * ci);
    let patches = Patches::of(g, batch * pos, ci);
    let w = patches.weight(w, ci, g);
    let mut dx = vec![0.0f32; if need_x { batch * ilen } else { 0 }];
    let task = |t: usize, mut dx_task: Option<&mut [f32]>| -> (Vec<f32>, Vec<f32>) {
        let mut dw = vec![0.0f32; ci * kk];
        let mut db = vec![0.0f32; g.c];
        for (j, (s0, n)) in split.subs(t, batch).enumerate() {
            let cols_n = n * pos;
            let chunk = s0 * img..(s0 + n) * img;
            with_scratch(kk * cols_n, |cols| {
                with_scratch(n * img, |dz| {
                    output_gradient(&dy[chunk.clone()], y.map(|y| &y[chunk.clone()]), act, dz);
                    channel_sums(dz, g.c, g.h * g.w, &mut db);
                    // The adjoint is a convolution: im2col of dz over the input grid.
                    for (s, d) in dz.chunks_exact(img).enumerate() {
                        patches.im2col(d, g, cols, cols_n, s);
                    }
                });
                let xs = &x[s0 * ilen..][..n * ilen];
                with_channels_major(xs, ci, pos, |xc| {
                    // dW (+)= x·Pᵀ, sub-chunks added in order.
                    gemm(
                        MatMut::new(&mut dw, ci, kk, kk),
                        j > 0,
                        MatRef::new(xc, ci, cols_n, cols_n),
                        patches.view(cols, kk, cols_n).t(),
                        par,
                    );
                });
                if let Some(dx_task) = dx_task.as_deref_mut() {
                    with_scratch(ci * cols_n, |dxc| {
                        gemm(
                            MatMut::new(dxc, ci, cols_n, cols_n),
                            false,
                            MatRef::new(&w, ci, kk, kk),
                            patches.view(cols, kk, cols_n),
                            par,
                        );
                        let base = (s0 - t * split.per_task) * ilen;
                        scatter_channels(dxc, ci, pos, &mut dx_task[base..base + n * ilen]);
                    });
                }
            });
        }
        (dw, db)
    };
    let partials = if need_x {
        map_chunks(&mut dx, split.per_task * ilen, threads, |t, d| {
            task(t, Some(d))
        })
    } else {
        map_indices(split.tasks, threads, |t| task(t, None))
    };
    let (dw, db) = sum_in_order(partials);
    (need_x.then_some(dx), patches.weight_back(dw, ci, g), db)
}

/// `outer` blocks of a `[rows, cols]` matrix each, every block transposed to
/// `[cols, rows]` (a weight between its plane and channels-last patch order).
fn transpose_blocks(src: &[f32], outer: usize, rows: usize, cols: usize) -> Vec<f32> {
    let block = rows * cols;
    debug_assert_eq!(src.len(), outer * block);
    let mut out = vec![0.0f32; src.len()];
    for (s, d) in src.chunks_exact(block).zip(out.chunks_exact_mut(block)) {
        for r in 0..rows {
            for c in 0..cols {
                d[c * rows + r] = s[r * cols + c];
            }
        }
    }
    out
}
