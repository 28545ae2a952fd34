//! PNG learning curves of a training run, drawn from its `metrics.jsonl`
//! without a plotting library: the top panel is the return of each counted
//! online episode (blue), the bottom panel the running success rate (green)
//! and violation rate (red) on [0, 1]. Panels have a grey frame and a
//! light grid at tenths; there is no text (the numbers are in summary.json).
//!
//! Safe SLAC runs get `plots/safe_slac_curves.png` ([`slac_curves`]), three
//! panels over training env steps (x from 0 to the run's last step): reward
//! return (training episodes light blue, evaluation rounds dark blue), cost
//! return (training light red, evaluation dark red) with the budget as a
//! black line, and λ (purple, from 0 to its largest value).

use std::path::Path;

use anyhow::Context;

const W: usize = 640;
const PANEL: usize = 180;
const MARGIN: usize = 10;

/// RGB8 pixels of `panels` panels stacked.
struct Canvas(Vec<u8>);

impl Canvas {
    fn new(panels: usize) -> Self {
        Self(vec![255; W * PANEL * panels * 3])
    }

    fn height(&self) -> usize {
        self.0.len() / (W * 3)
    }

    fn put(&mut self, x: usize, y: usize, c: [u8; 3]) {
        if x < W && y < self.height() {
            self.0[(y * W + x) * 3..(y * W + x) * 3 + 3].copy_from_slice(&c);
        }
    }

    /// Points (x, y) in [0, x_max] × [lo, hi], joined in order.
    fn series_xy(
        &mut self,
        map: &dyn Fn(f64, f64) -> (f64, f64),
        points: &[(f64, f64)],
        x_max: f64,
        (lo, hi): (f64, f64),
        c: [u8; 3],
    ) {
        let span = (hi - lo).max(1e-9);
        let at = |(x, y): (f64, f64)| map(x / x_max.max(1e-9), ((y - lo) / span).clamp(0.0, 1.0));
        for (i, &p) in points.iter().enumerate() {
            let q = at(p);
            if i > 0 {
                self.line(at(points[i - 1]), q, c);
            }
            self.put(q.0.round() as usize, q.1.round() as usize + 1, c);
        }
    }

    fn save(&self, out: &Path) -> anyhow::Result<()> {
        if let Some(dir) = out.parent() {
            std::fs::create_dir_all(dir).with_context(|| format!("create {}", dir.display()))?;
        }
        let file =
            std::fs::File::create(out).with_context(|| format!("create {}", out.display()))?;
        let mut enc = png::Encoder::new(
            std::io::BufWriter::new(file),
            W as u32,
            self.height() as u32,
        );
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.write_header()?.write_image_data(&self.0)?;
        Ok(())
    }

    fn line(&mut self, (x0, y0): (f64, f64), (x1, y1): (f64, f64), c: [u8; 3]) {
        let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
        for i in 0..=n {
            let t = i as f64 / n as f64;
            let (x, y) = (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
            self.put(x.round() as usize, y.round() as usize, c);
        }
    }

    /// A panel's frame and grid; returns the mapping of (i / (n − 1), v in [lo, hi]) to pixels.
    fn panel(&mut self, top: usize) -> impl Fn(f64, f64) -> (f64, f64) + use<> {
        let (x0, x1) = (MARGIN as f64, (W - MARGIN) as f64);
        let (y0, y1) = ((top + MARGIN) as f64, (top + PANEL - MARGIN) as f64);
        for k in 0..=10 {
            let y = y0 + (y1 - y0) * k as f64 / 10.0;
            self.line((x0, y), (x1, y), [235, 235, 235]);
        }
        for (a, b) in [
            ((x0, y0), (x1, y0)),
            ((x0, y1), (x1, y1)),
            ((x0, y0), (x0, y1)),
            ((x1, y0), (x1, y1)),
        ] {
            self.line(a, b, [150, 150, 150]);
        }
        move |fx, fy| (x0 + (x1 - x0) * fx, y1 - (y1 - y0) * fy)
    }

    fn series(
        &mut self,
        map: &dyn Fn(f64, f64) -> (f64, f64),
        v: &[f64],
        lo: f64,
        hi: f64,
        c: [u8; 3],
    ) {
        let span = (hi - lo).max(1e-9);
        let n = v.len();
        let at = |i: usize| {
            map(
                if n > 1 {
                    i as f64 / (n - 1) as f64
                } else {
                    0.5
                },
                (v[i] - lo) / span,
            )
        };
        for i in 0..n {
            let p = at(i);
            if i > 0 {
                self.line(at(i - 1), p, c);
            }
            self.put(p.0.round() as usize, p.1.round() as usize + 1, c);
        }
    }
}

/// Draws `plots/learning_curves.png` from the counted online episodes of `metrics`.
pub fn learning_curves(metrics: &Path, out: &Path) -> anyhow::Result<usize> {
    let text =
        std::fs::read_to_string(metrics).with_context(|| format!("read {}", metrics.display()))?;
    let (mut returns, mut success, mut violation) = (vec![], vec![], vec![]);
    for line in text.lines() {
        let v: serde_json::Value = serde_json::from_str(line).context("parse metrics.jsonl")?;
        if v["kind"] == "episode" && v["counted"] == true {
            returns.push(v["return"].as_f64().unwrap_or(0.0));
            success.push(v["success_rate"].as_f64().unwrap_or(0.0));
            violation.push(v["violation_rate"].as_f64().unwrap_or(0.0));
        }
    }
    let mut c = Canvas::new(2);
    let top = c.panel(0);
    if !returns.is_empty() {
        let lo = returns.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = returns.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let (lo, hi) = if hi - lo < 1e-9 {
            (lo - 1.0, hi + 1.0)
        } else {
            (lo, hi)
        };
        c.series(&top, &returns, lo, hi, [40, 90, 200]);
    }
    let bottom = c.panel(PANEL);
    c.series(&bottom, &success, 0.0, 1.0, [30, 160, 60]);
    c.series(&bottom, &violation, 0.0, 1.0, [210, 40, 40]);
    c.save(out)?;
    Ok(returns.len())
}

/// The range of `values` (padded when flat), including `also`.
fn range(values: impl Iterator<Item = f64>, also: &[f64]) -> (f64, f64) {
    let (lo, hi) = values
        .chain(also.iter().copied())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    if !lo.is_finite() {
        (0.0, 1.0)
    } else if hi - lo < 1e-9 {
        (lo - 1.0, hi + 1.0)
    } else {
        (lo, hi)
    }
}

/// What a Safe SLAC plot shows: (env steps, value) series.
#[derive(Debug, Default)]
pub struct SlacCurves {
    pub train_reward: Vec<(f64, f64)>,
    pub train_cost: Vec<(f64, f64)>,
    pub eval_reward: Vec<(f64, f64)>,
    pub eval_cost: Vec<(f64, f64)>,
    pub lambda: Vec<(f64, f64)>,
}

impl SlacCurves {
    /// From a Safe SLAC run's metrics.jsonl.
    pub fn read(metrics: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(metrics)
            .with_context(|| format!("read {}", metrics.display()))?;
        let mut c = Self::default();
        for line in text.lines() {
            let v: serde_json::Value = serde_json::from_str(line).context("parse metrics.jsonl")?;
            let x = v["env_steps"].as_f64().unwrap_or(0.0);
            let get = |k: &str| v[k].as_f64().unwrap_or(0.0);
            match v["kind"].as_str() {
                Some("episode") => {
                    c.train_reward.push((x, get("reward_return")));
                    c.train_cost.push((x, get("cost_return")));
                    c.lambda.push((x, get("lambda")));
                }
                Some("eval") => {
                    c.eval_reward.push((x, get("reward_return")));
                    c.eval_cost.push((x, get("cost_return")));
                }
                _ => {}
            }
        }
        Ok(c)
    }
}

/// Draws `out` from a Safe SLAC run's metrics; returns the curves drawn.
pub fn slac_curves(metrics: &Path, out: &Path, budget: f64) -> anyhow::Result<SlacCurves> {
    let curves = SlacCurves::read(metrics)?;
    let x_max = curves
        .train_reward
        .iter()
        .chain(&curves.eval_reward)
        .map(|p| p.0)
        .fold(1.0, f64::max);
    let ys = |s: &[(f64, f64)]| s.iter().map(|p| p.1).collect::<Vec<_>>();
    let mut c = Canvas::new(3);
    let reward = c.panel(0);
    let r = range(
        ys(&curves.train_reward)
            .into_iter()
            .chain(ys(&curves.eval_reward)),
        &[],
    );
    c.series_xy(&reward, &curves.train_reward, x_max, r, [150, 180, 235]);
    c.series_xy(&reward, &curves.eval_reward, x_max, r, [20, 50, 170]);
    let cost = c.panel(PANEL);
    let r = range(
        ys(&curves.train_cost)
            .into_iter()
            .chain(ys(&curves.eval_cost)),
        &[0.0, budget],
    );
    c.series_xy(
        &cost,
        &[(0.0, budget), (x_max, budget)],
        x_max,
        r,
        [0, 0, 0],
    );
    c.series_xy(&cost, &curves.train_cost, x_max, r, [240, 160, 160]);
    c.series_xy(&cost, &curves.eval_cost, x_max, r, [180, 20, 20]);
    let lambda = c.panel(2 * PANEL);
    let r = range(ys(&curves.lambda).into_iter(), &[0.0]);
    c.series_xy(&lambda, &curves.lambda, x_max, r, [120, 40, 160]);
    c.save(out)?;
    Ok(curves)
}
