//! The CPU kernels themselves, over plain `f32` slices (row-major, NCHW):
//! a checked wrapper of the `gemm` crate, activations applied in place
//! ([`simd`]), per-thread scratch buffers, and the forward and backward
//! passes of a fused linear layer ([`linear`]), a 2-D convolution and a 2-D
//! transposed convolution ([`conv`], over im2col / col2im).
//!
//! Work is split into chunks whose bounds depend on the shapes only, never
//! on the number of threads or their timing; every sum over a batch adds the
//! chunks' partial sums in chunk order. So a result is a function of the
//! inputs alone (`../ARCHITECTURE.md`, "Invariants").

mod conv;
mod linear;
pub mod simd;

pub use conv::{
    Conv, ConvT, Geom, col2im, conv_transpose2d_backward, conv_transpose2d_forward,
    conv2d_backward, conv2d_forward, im2col,
};
pub use linear::{linear_backward, linear_forward};

use std::cell::RefCell;

use gemm::Parallelism;

/// Below this many multiply-adds work stays on the calling thread: handing
/// it to the pool costs a wake-up (tens of microseconds), which the small
/// networks' steps would pay dozens of times each.
const PARALLEL_MACS: usize = 1 << 25;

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
            Act::Relu => simd::relu(v),
            Act::LeakyRelu(s) => simd::leaky_relu(v, s),
            Act::Elu => simd::elu(v),
        }
    }

    /// dz = dy · act′(z), in place on `dy`, from the output y = act(z)
    /// (every activation here is monotone, so y tells the branch; ELU's
    /// derivative eᶻ is y + 1).
    pub fn backward(self, y: &[f32], dy: &mut [f32]) {
        assert_eq!(y.len(), dy.len(), "activation backward: lengths");
        match self {
            Act::Identity => {}
            Act::Relu => simd::relu_backward(y, dy),
            Act::LeakyRelu(s) => simd::leaky_relu_backward(y, dy, s),
            Act::Elu => simd::elu_backward(y, dy),
        }
    }

    /// Whether the backward pass needs the forward output.
    pub fn needs_output(self) -> bool {
        self != Act::Identity
    }
}

thread_local! {
    /// Buffers this thread's kernels lent and got back.
    static SCRATCH: RefCell<Vec<Vec<f32>>> = const { RefCell::new(Vec::new()) };
}

/// Runs `f` on a scratch buffer of `len` floats lent by this thread's pool,
/// so the per-chunk im2col and product buffers are not allocated (and
/// zeroed) at every call. The contents are whatever an earlier use left:
/// `f` must write every element before reading it. The pool lends the
/// smallest buffer that fits (the same shapes come back every step, so
/// after the first step nothing grows); a nested call on the same thread
/// (rayon work stealing) borrows another buffer.
pub(crate) fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    let mut buf = SCRATCH.with(|s| {
        let mut pool = s.borrow_mut();
        let fit = (0..pool.len())
            .filter(|&i| pool[i].len() >= len)
            .min_by_key(|&i| pool[i].len());
        match fit {
            Some(i) => pool.swap_remove(i),
            None => {
                // Nothing fits: drop the largest (it is too small) for a fresh one.
                if let Some(i) = (0..pool.len()).max_by_key(|&i| pool[i].len()) {
                    pool.swap_remove(i);
                }
                vec![0.0f32; len]
            }
        }
    });
    let r = f(&mut buf[..len]);
    SCRATCH.with(|s| s.borrow_mut().push(buf));
    r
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

    /// `rows × cols` with row stride `rs` and column stride `cs`.
    pub fn strided(data: &'a [f32], rows: usize, cols: usize, rs: usize, cs: usize) -> Self {
        let m = Self {
            data,
            rows,
            cols,
            rs,
            cs,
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
        Self::strided(data, rows, cols, ld, 1)
    }

    /// `rows × cols` with row stride `rs` and column stride `cs`.
    pub fn strided(data: &'a mut [f32], rows: usize, cols: usize, rs: usize, cs: usize) -> Self {
        MatRef::strided(data, rows, cols, rs, cs);
        Self {
            data,
            rows,
            cols,
            rs,
            cs,
        }
    }
}

/// What the kernels run on this CPU, and the CPU flags that chose it
/// (dispatch reads the flags, never a vendor name).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KernelPath {
    /// gemm's micro-kernels: `avx512f` where the CPU reports AVX-512F (the
    /// `x86-v4` build), `fma` (AVX2 + FMA, 256-bit) where it reports FMA,
    /// `scalar` otherwise; `neon` on aarch64. gemm picks once per process
    /// and cannot be told otherwise.
    pub gemm: &'static str,
    /// The element-wise loops ([`simd`]): `avx2+fma` or `baseline`.
    pub elementwise: &'static str,
    /// The CPU flags the choice read, with whether the CPU reports each.
    pub flags: Vec<(&'static str, bool)>,
}

/// The kernels' path on this CPU now.
pub fn kernel_path() -> KernelPath {
    #[cfg(target_arch = "x86_64")]
    {
        let flags = vec![
            ("avx512f", std::arch::is_x86_feature_detected!("avx512f")),
            ("avx2", std::arch::is_x86_feature_detected!("avx2")),
            ("fma", std::arch::is_x86_feature_detected!("fma")),
        ];
        let has = |f: &str| flags.iter().any(|&(n, on)| n == f && on);
        let gemm = if has("avx512f") {
            "avx512f"
        } else if has("fma") {
            "fma"
        } else {
            "scalar"
        };
        KernelPath {
            gemm,
            elementwise: if simd::uses_avx2_fma() {
                "avx2+fma"
            } else {
                "baseline"
            },
            flags,
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        KernelPath {
            gemm: if cfg!(target_arch = "aarch64") {
                "neon"
            } else {
                "scalar"
            },
            elementwise: "baseline",
            flags: Vec::new(),
        }
    }
}

/// Multiply-adds the kernels' products have done in this process.
static MACS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// Multiply-adds done by [`gemm`] so far in this process (benchmarks turn
/// the difference over a call into GFLOP/s).
pub fn macs() -> u64 {
    MACS.load(std::sync::atomic::Ordering::Relaxed)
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
    MACS.fetch_add((m * n * k) as u64, std::sync::atomic::Ordering::Relaxed);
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

/// Whether `macs` multiply-adds are worth other threads.
fn worth_threads(macs: usize) -> bool {
    macs >= PARALLEL_MACS && rayon::current_num_threads() > 1
}

/// `f(i, chunk)` for each `len`-element chunk of `data` (the last may be
/// shorter), on the pool when `parallel`, else in order on this thread;
/// the results in chunk order.
fn map_chunks<R: Send>(
    data: &mut [f32],
    len: usize,
    parallel: bool,
    f: impl Fn(usize, &mut [f32]) -> R + Sync + Send,
) -> Vec<R> {
    let len = len.max(1);
    if parallel && data.len() > len {
        use rayon::prelude::*;
        data.par_chunks_mut(len)
            .enumerate()
            .map(|(i, c)| f(i, c))
            .collect()
    } else {
        data.chunks_mut(len)
            .enumerate()
            .map(|(i, c)| f(i, c))
            .collect()
    }
}

/// `f(i)` for i in 0..n, on the pool when `parallel`; the results in order.
fn map_indices<R: Send>(n: usize, parallel: bool, f: impl Fn(usize) -> R + Sync + Send) -> Vec<R> {
    if parallel && n > 1 {
        use rayon::prelude::*;
        (0..n).into_par_iter().map(f).collect()
    } else {
        (0..n).map(f).collect()
    }
}

/// One `n × n × n` product on the rayon pool, the median of `reps` after a
/// warm-up: (milliseconds, GFLOP/s) — this machine's gemm peak, the figure
/// the learner's updates are measured against.
pub fn gemm_peak(n: usize, reps: usize) -> (f64, f64) {
    let a: Vec<f32> = (0..n * n).map(|i| (i % 17) as f32 * 0.01).collect();
    let b: Vec<f32> = (0..n * n).map(|i| (i % 13) as f32 * 0.01).collect();
    let mut c = vec![0.0f32; n * n];
    let mut once = || {
        gemm(
            MatMut::new(&mut c, n, n, n),
            false,
            MatRef::new(&a, n, n, n),
            MatRef::new(&b, n, n, n),
            Parallelism::Rayon(0),
        );
    };
    once();
    let mut times: Vec<f64> = (0..reps.max(1))
        .map(|_| {
            let t0 = std::time::Instant::now();
            once();
            t0.elapsed().as_secs_f64()
        })
        .collect();
    times.sort_by(f64::total_cmp);
    let t = times[times.len() / 2];
    (t * 1e3, 2.0 * (n * n * n) as f64 / t / 1e9)
}

fn parallelism(macs: usize) -> Parallelism {
    if worth_threads(macs) {
        Parallelism::Rayon(0)
    } else {
        Parallelism::None
    }
}
