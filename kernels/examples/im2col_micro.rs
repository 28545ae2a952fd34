use safepix_kernels::cpu::{Conv, Geom, im2col};
use std::time::Instant;

fn valid(size: usize, grid: usize, s: usize, t: usize, p: usize) -> (usize, usize) {
    let lo = if p > t { (p - t).div_ceil(s) } else { 0 };
    let hi = if size + p > t {
        (size + p - t).div_ceil(s)
    } else {
        0
    };
    let lo = lo.min(grid);
    (lo, hi.min(grid).max(lo))
}

#[inline(always)]
fn v2_generic(x: &[f32], g: &Geom, cols: &mut [f32], ld: usize, off: usize, phases: &mut Vec<f32>) {
    let [kh, kw] = g.kernel;
    let [sh, sw] = g.stride;
    let [ph, pw] = g.padding;
    let [gh, gw] = g.grid;
    let xr: Vec<(usize, usize)> = (0..kw).map(|j| valid(g.w, gw, sw, j, pw)).collect();
    let plen = g.w.div_ceil(sw);
    phases.resize(sw * g.h * plen, 0.0);
    for ci in 0..g.c {
        let plane = &x[ci * g.h * g.w..(ci + 1) * g.h * g.w];
        // phases[r][iy][t] = plane[iy][t*sw + r]
        for iy in 0..g.h {
            let row = &plane[iy * g.w..(iy + 1) * g.w];
            for r in 0..sw {
                let dst = &mut phases[(r * g.h + iy) * plen..][..plen];
                for (d, &v) in dst.iter_mut().zip(row[r..].iter().step_by(sw)) {
                    *d = v;
                }
            }
        }
        for i in 0..kh {
            let (ylo, yhi) = valid(g.h, gh, sh, i, ph);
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
                    d[..xlo].fill(0.0);
                    d[xhi..].fill(0.0);
                    if xlo == xhi {
                        continue;
                    }
                    let o = j as isize - pw as isize;
                    let r = o.rem_euclid(sw as isize) as usize;
                    let q = o.div_euclid(sw as isize);
                    let t0 = (xlo as isize + q) as usize;
                    let src = &phases[(r * g.h + iy) * plen..][..plen];
                    d[xlo..xhi].copy_from_slice(&src[t0..t0 + (xhi - xlo)]);
                }
            }
        }
    }
}

#[target_feature(enable = "avx2,fma")]
fn v2_avx(x: &[f32], g: &Geom, cols: &mut [f32], ld: usize, off: usize, phases: &mut Vec<f32>) {
    v2_generic(x, g, cols, ld, off, phases)
}
#[target_feature(enable = "avx2,fma")]
fn v1_avx(x: &[f32], g: &Geom, cols: &mut [f32], ld: usize, off: usize) {
    im2col(x, g, cols, ld, off)
}

fn main() {
    for &(c, h, co, k, s, p) in &[
        (3usize, 64usize, 32usize, 5usize, 2usize, 2usize),
        (32, 32, 64, 3, 2, 1),
        (3, 64, 32, 4, 2, 0),
        (32, 31, 64, 4, 3, 0),
    ] {
        let cv = Conv::new([c, h, h], co, [k, k], [s, s], [p, p]);
        let g = cv.g;
        let x: Vec<f32> = (0..g.image()).map(|i| i as f32).collect();
        let n = g.patch() * g.positions();
        let mut cols = vec![0.0f32; n * 4];
        let mut cols2 = vec![0.0f32; n * 4];
        let mut phases = Vec::new();
        let reps = 2000;
        let ld = g.positions() * 4;
        let t = Instant::now();
        for r in 0..reps {
            im2col(&x, &g, &mut cols, ld, (r % 4) * g.positions());
        }
        let a = t.elapsed().as_secs_f64();
        let t = Instant::now();
        for r in 0..reps {
            unsafe { v1_avx(&x, &g, &mut cols, ld, (r % 4) * g.positions()) };
        }
        let b = t.elapsed().as_secs_f64();
        let t = Instant::now();
        for r in 0..reps {
            v2_generic(&x, &g, &mut cols2, ld, (r % 4) * g.positions(), &mut phases);
        }
        let c2 = t.elapsed().as_secs_f64();
        let t = Instant::now();
        for r in 0..reps {
            unsafe { v2_avx(&x, &g, &mut cols2, ld, (r % 4) * g.positions(), &mut phases) };
        }
        let d = t.elapsed().as_secs_f64();
        assert_eq!(cols, cols2);
        let us = |t: f64| t / reps as f64 * 1e6;
        println!(
            "{:?}: v1 {:.1} v1avx {:.1} v2 {:.1} v2avx {:.1} us",
            (c, h, k, s, p),
            us(a),
            us(b),
            us(c2),
            us(d)
        );
    }
}
