use std::time::Instant;
fn main() {
    let mut v: Vec<f32> = (0..1 << 20)
        .map(|i| ((i % 1000) as f32 - 500.0) / 100.0)
        .collect();
    let orig = v.clone();
    let t = Instant::now();
    for _ in 0..100 {
        v.copy_from_slice(&orig);
        safepix_kernels::cpu::simd::elu(&mut v);
    }
    println!(
        "elu: {:.2} ns/elem",
        t.elapsed().as_secs_f64() / 100.0 / v.len() as f64 * 1e9
    );
    let t = Instant::now();
    for _ in 0..100 {
        v.copy_from_slice(&orig);
        safepix_kernels::cpu::simd::relu(&mut v);
    }
    println!(
        "relu: {:.2} ns/elem",
        t.elapsed().as_secs_f64() / 100.0 / v.len() as f64 * 1e9
    );
    let t = Instant::now();
    for _ in 0..100 {
        v.copy_from_slice(&orig);
        for x in v.iter_mut() {
            if *x <= 0.0 {
                *x = x.exp() - 1.0
            }
        }
    }
    println!(
        "libm elu: {:.2} ns/elem",
        t.elapsed().as_secs_f64() / 100.0 / v.len() as f64 * 1e9
    );
}
