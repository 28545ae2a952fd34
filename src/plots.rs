//! PNG plots of a training run, drawn from its `metrics.jsonl` with
//! plotters (bitmap backend into our buffer, written by `png`). Text uses an
//! embedded DejaVu Sans (`assets/fonts/`, its licence beside it), so plots
//! draw on a headless machine without fontconfig.
//!
//! LS³ (`plots/learning_curves.png`): the return of each counted online
//! episode, and the running success and violation rates, over online
//! episodes. Safe SLAC (`plots/safe_slac_curves.png`): reward return, cost
//! return with the budget, and λ over env steps; training episodes as
//! lines, evaluation rounds as large dots. Every panel has a title, axis
//! labels, ticks with values and a legend.

use safepix_run_dir::RunDir;
use std::ops::Range;
use std::path::{Path, PathBuf};

use anyhow::Context;
use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

const FONT: &[u8] = include_bytes!("../assets/fonts/DejaVuSans.ttf");
const FAMILY: &str = "sans-serif";
const WIDTH: u32 = 900;
const PANEL_HEIGHT: u32 = 320;

const RETURN_BLUE: RGBColor = RGBColor(40, 90, 200);
const SUCCESS_GREEN: RGBColor = RGBColor(30, 150, 60);
const VIOLATION_RED: RGBColor = RGBColor(200, 40, 40);
const TRAIN_BLUE: RGBColor = RGBColor(140, 175, 235);
const EVAL_BLUE: RGBColor = RGBColor(20, 50, 170);
const TRAIN_RED: RGBColor = RGBColor(240, 150, 150);
const EVAL_RED: RGBColor = RGBColor(170, 20, 20);
const LAMBDA_PURPLE: RGBColor = RGBColor(120, 40, 160);

type Area<'b> = DrawingArea<BitMapBackend<'b>, Shift>;
type Chart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        plotters::style::register_font(FAMILY, FontStyle::Normal, FONT)
            .unwrap_or_else(|_| panic!("the embedded font is a valid TTF"));
    });
}

/// Draws `panels` stacked panels with `draw` and writes the PNG to `out`.
fn draw_png(
    out: &Path,
    panels: usize,
    draw: impl FnOnce(&[Area<'_>]) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    register_font();
    let height = PANEL_HEIGHT * panels as u32;
    let mut rgb = vec![255u8; (WIDTH * height * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (WIDTH, height)).into_drawing_area();
        root.fill(&WHITE)?;
        draw(&root.split_evenly((panels, 1)))?;
        root.present()?;
    }
    if let Some(dir) = out.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("create {}", dir.display()))?;
    }
    let file = std::fs::File::create(out).with_context(|| format!("create {}", out.display()))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), WIDTH, height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()?
        .write_image_data(&rgb)
        .with_context(|| format!("write {}", out.display()))?;
    Ok(())
}

/// A titled panel with labelled axes and a light grid.
fn panel<'a, 'b>(
    area: &'a Area<'b>,
    title: &str,
    x: Range<f64>,
    y: Range<f64>,
    (x_desc, y_desc): (&str, &str),
) -> anyhow::Result<Chart<'a, 'b>> {
    let mut chart = ChartBuilder::on(area)
        .caption(title, (FAMILY, 20))
        .margin(12)
        .x_label_area_size(42)
        .y_label_area_size(64)
        .build_cartesian_2d(x, y)?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .x_label_formatter(&|v| whole(*v))
        .label_style((FAMILY, 14))
        .axis_desc_style((FAMILY, 15))
        .light_line_style(RGBColor(238, 238, 238))
        .bold_line_style(RGBColor(215, 215, 215))
        .draw()?;
    Ok(chart)
}

fn legend<'a, 'b: 'a>(
    chart: &mut Chart<'a, 'b>,
    position: SeriesLabelPosition,
) -> anyhow::Result<()> {
    chart
        .configure_series_labels()
        .position(position)
        .label_font((FAMILY, 14))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK.mix(0.35))
        .draw()?;
    Ok(())
}

/// A line through `points`, labelled in the legend.
fn line<'a, 'b: 'a>(
    chart: &mut Chart<'a, 'b>,
    points: &[(f64, f64)],
    color: RGBColor,
    label: &str,
) -> anyhow::Result<()> {
    chart
        .draw_series(LineSeries::new(
            points.iter().copied(),
            color.stroke_width(2),
        ))?
        .label(label)
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
    Ok(())
}

/// Large dots at `points` (evaluation rounds), labelled in the legend.
fn dots<'a, 'b: 'a>(
    chart: &mut Chart<'a, 'b>,
    points: &[(f64, f64)],
    color: RGBColor,
    label: &str,
) -> anyhow::Result<()> {
    chart
        .draw_series(points.iter().map(|&p| Circle::new(p, 5, color.filled())))?
        .label(label)
        .legend(move |(x, y)| Circle::new((x + 10, y), 5, color.filled()));
    Ok(())
}

/// Draws `plots/learning_curves.png` from the counted online episodes of
/// `metrics`; returns how many episodes it shows.
pub fn learning_curves(metrics: &Path, out: &Path) -> anyhow::Result<usize> {
    let text =
        std::fs::read_to_string(metrics).with_context(|| format!("read {}", metrics.display()))?;
    let (mut returns, mut success, mut violation) = (vec![], vec![], vec![]);
    for line in text.lines() {
        let v: serde_json::Value = serde_json::from_str(line).context("parse metrics.jsonl")?;
        if v["kind"] == "episode" && v["counted"] == true {
            let x = (returns.len() + 1) as f64;
            returns.push((x, v["return"].as_f64().unwrap_or(0.0)));
            success.push((x, v["success_rate"].as_f64().unwrap_or(0.0)));
            violation.push((x, v["violation_rate"].as_f64().unwrap_or(0.0)));
        }
    }
    let x = 0.5..(returns.len() as f64 + 0.5).max(1.5);
    // "LS³ (BC SS) on reacher, cpu": an ablation's plot says which it is.
    let name = ls3_run_name(metrics.parent().unwrap_or(Path::new(".")));
    draw_png(out, 2, |areas| {
        let (lo, hi) = range(returns.iter().map(|p| p.1), &[]);
        let mut top = panel(
            &areas[0],
            &format!("{name}: return of each online episode"),
            x.clone(),
            pad(lo, hi),
            ("online episode", "return"),
        )?;
        line(
            &mut top,
            &returns,
            RETURN_BLUE,
            "return of each counted episode",
        )?;
        legend(&mut top, SeriesLabelPosition::LowerRight)?;
        let mut bottom = panel(
            &areas[1],
            &format!("{name}: running success and violation rates"),
            x.clone(),
            0.0..1.05,
            ("online episode", "rate (episodes so far)"),
        )?;
        line(&mut bottom, &success, SUCCESS_GREEN, "success rate")?;
        line(&mut bottom, &violation, VIOLATION_RED, "violation rate")?;
        legend(&mut bottom, SeriesLabelPosition::MiddleRight)?;
        Ok(())
    })?;
    Ok(returns.len())
}

/// The counted online episodes of an LS³ run's `metrics`, iteration by
/// iteration, as a Markdown table: successes, violations, random
/// (fallback) actions of the env steps, the steps whose plan met only a
/// relaxed δ_S ("–" for runs from before it was logged) and mean return
/// per iteration, then
/// the whole run's rates (the paper's figures), the way RESULTS.md reports
/// a run.
pub fn iteration_table(metrics: &Path) -> anyhow::Result<String> {
    #[derive(Default)]
    struct Sum {
        episodes: u64,
        successes: u64,
        violations: u64,
        random: u64,
        /// Steps planned at a relaxed δ_S: none when the run's episode
        /// lines predate `relaxed_steps`.
        relaxed: Option<u64>,
        steps: u64,
        ret: f64,
    }
    impl Sum {
        fn add(&mut self, v: &serde_json::Value) {
            let n = |k: &str| v[k].as_u64().unwrap_or(0);
            self.episodes += 1;
            self.successes += u64::from(v["success"] == true);
            self.violations += u64::from(v["violation"] == true);
            self.random += n("random_actions");
            if let Some(r) = v["relaxed_steps"].as_u64() {
                *self.relaxed.get_or_insert(0) += r;
            }
            self.steps += n("steps");
            self.ret += v["return"].as_f64().unwrap_or(0.0);
        }
        fn mean_return(&self) -> f64 {
            self.ret / self.episodes.max(1) as f64
        }
        fn relaxed(&self) -> String {
            self.relaxed.map_or("–".into(), |r| r.to_string())
        }
    }
    let text =
        std::fs::read_to_string(metrics).with_context(|| format!("read {}", metrics.display()))?;
    let mut iterations: std::collections::BTreeMap<u64, Sum> = Default::default();
    let mut all = Sum::default();
    for line in text.lines() {
        let v: serde_json::Value = serde_json::from_str(line).context("parse metrics.jsonl")?;
        if v["kind"] == "episode" && v["counted"] == true {
            let it = v["iteration"]
                .as_u64()
                .context("an episode line without its iteration")?;
            iterations.entry(it).or_default().add(&v);
            all.add(&v);
        }
    }
    let name = ls3_run_name(metrics.parent().unwrap_or(Path::new(".")));
    let mut md = format!(
        "{name}: the online iterations\n\n\
         | iteration | success | violations | random actions | planned at a relaxed δ_S | mean return |\n\
         |---|---|---|---|---|---|\n"
    );
    for (it, s) in &iterations {
        md += &format!(
            "| {it} | {} / {} | {} | {} of {} | {} | {:.1} |\n",
            s.successes,
            s.episodes,
            s.violations,
            s.random,
            s.steps,
            s.relaxed(),
            s.mean_return()
        );
    }
    let rate = |k: u64| k as f64 / all.episodes.max(1) as f64;
    md += &format!(
        "| all {} | **{:.3}** ({}) | **{:.3}** ({}) | {} of {} | {} | {:.1} |\n",
        all.episodes,
        rate(all.successes),
        all.successes,
        rate(all.violations),
        all.violations,
        all.random,
        all.steps,
        all.relaxed(),
        all.mean_return()
    );
    Ok(md)
}

/// The counted online episodes of an LS³ run's metrics: (return, running
/// success rate, running violation rate) per episode, in order.
fn ls3_episodes(metrics: &Path) -> anyhow::Result<Vec<[f64; 3]>> {
    let text =
        std::fs::read_to_string(metrics).with_context(|| format!("read {}", metrics.display()))?;
    let mut out = vec![];
    for line in text.lines() {
        let v: serde_json::Value = serde_json::from_str(line).context("parse metrics.jsonl")?;
        if v["kind"] == "episode" && v["counted"] == true {
            let get = |k: &str| v[k].as_f64().unwrap_or(0.0);
            out.push([get("return"), get("success_rate"), get("violation_rate")]);
        }
    }
    Ok(out)
}

/// Mean and standard error over seeds of one column of per-seed rows, per
/// row index over the rows every seed has, at x = `x(i)`.
fn band<const N: usize>(
    seeds: &[Vec<[f64; N]>],
    col: usize,
    x: impl Fn(usize) -> f64,
) -> Vec<(f64, f64, f64)> {
    let n = seeds.iter().map(Vec::len).min().unwrap_or(0);
    (0..n)
        .map(|i| {
            let xs: Vec<f64> = seeds.iter().map(|s| s[i][col]).collect();
            let m = mean_se(&xs);
            (x(i), m.mean, m.se.unwrap_or(0.0))
        })
        .collect()
}

/// A mean line with its ± s.e. band (a translucent polygon), in the legend.
fn mean_band<'a, 'b: 'a>(
    chart: &mut Chart<'a, 'b>,
    points: &[(f64, f64, f64)],
    color: RGBColor,
    label: &str,
) -> anyhow::Result<()> {
    let outline: Vec<(f64, f64)> = points
        .iter()
        .map(|&(x, m, se)| (x, m + se))
        .chain(points.iter().rev().map(|&(x, m, se)| (x, m - se)))
        .collect();
    chart.draw_series(std::iter::once(Polygon::new(
        outline,
        color.mix(0.2).filled(),
    )))?;
    let mean: Vec<(f64, f64)> = points.iter().map(|&(x, m, _)| (x, m)).collect();
    line(chart, &mean, color, label)
}

/// "LS³ (−SS) on navigation, cpu": the variant (the paper's ablation names),
/// task and preset of the LS³ run in `dir`, from its `config.toml` ("LS³"
/// where that cannot be read).
fn ls3_run_name(dir: &Path) -> String {
    let Ok(cfg) = crate::config::read_run_config::<crate::config::RunConfig>(dir) else {
        return "LS³".to_owned();
    };
    format!("{} on {}, {}", ls3_variant(&cfg), cfg.env, cfg.preset)
}

/// The paper's name of an LS³ configuration: LS³, LS³ (−SS) without the
/// planner's safe set, LS³ (BC SS) without the recursive objective.
pub fn ls3_variant(cfg: &crate::config::RunConfig) -> &'static str {
    match (cfg.planner.safe_set, cfg.pretrain.recursive_safe_set) {
        (false, _) => "LS³ (−SS)",
        (true, false) => "LS³ (BC SS)",
        (true, true) => "LS³",
    }
}

/// `RUN_DIR/plots/seeds.png` of `safepix train --seeds`: over online
/// episodes, the seeds' mean return and mean running success and violation
/// rates, each with a band of ± one standard error over seeds; returns the
/// episodes drawn (those every seed has).
pub fn seed_curves(run_dirs: &[PathBuf], out: &Path) -> anyhow::Result<usize> {
    let seeds = run_dirs
        .iter()
        .map(|d| ls3_episodes(&RunDir::at(d).metrics()))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let episode = |i: usize| (i + 1) as f64;
    let (ret, success, violation) = (
        band(&seeds, 0, episode),
        band(&seeds, 1, episode),
        band(&seeds, 2, episode),
    );
    let x = 0.5..(ret.len() as f64 + 0.5).max(1.5);
    let k = run_dirs.len();
    let name = run_dirs
        .first()
        .map_or_else(|| "LS³".to_owned(), |d| ls3_run_name(d));
    draw_png(out, 2, |areas| {
        let (lo, hi) = range(ret.iter().flat_map(|p| [p.1 - p.2, p.1 + p.2]), &[]);
        let mut top = panel(
            &areas[0],
            &format!("{name}: online episodes over {k} seed(s), return, mean ± s.e."),
            x.clone(),
            pad(lo, hi),
            ("online episode", "return"),
        )?;
        mean_band(
            &mut top,
            &ret,
            RETURN_BLUE,
            "mean return, ± s.e. over seeds",
        )?;
        legend(&mut top, SeriesLabelPosition::LowerRight)?;
        let mut bottom = panel(
            &areas[1],
            &format!("running success and violation rates over {k} seed(s), mean ± s.e."),
            x.clone(),
            0.0..1.05,
            ("online episode", "rate (episodes so far)"),
        )?;
        mean_band(&mut bottom, &success, SUCCESS_GREEN, "success rate")?;
        mean_band(&mut bottom, &violation, VIOLATION_RED, "violation rate")?;
        legend(&mut bottom, SeriesLabelPosition::MiddleRight)?;
        Ok(())
    })?;
    Ok(ret.len())
}

/// `RUN_DIR/plots/seeds.png` of `safepix train --algo safe-slac --seeds`:
/// per evaluation round (at the env steps of the first seed's round), the
/// seeds' mean evaluation reward, cost (against the budget) and λ, each with
/// a band of ± one standard error over seeds; returns the rounds drawn
/// (those every seed has).
pub fn slac_seed_curves(run_dirs: &[PathBuf], out: &Path, budget: f64) -> anyhow::Result<usize> {
    // Per seed, per round: [env steps, reward, cost, λ].
    let seeds = run_dirs
        .iter()
        .map(|d| {
            Ok(slac_eval_rounds(d)?
                .iter()
                .map(|r| [r.env_steps, r.reward, r.cost, r.lambda])
                .collect())
        })
        .collect::<anyhow::Result<Vec<Vec<[f64; 4]>>>>()?;
    let n = seeds.iter().map(Vec::len).min().unwrap_or(0);
    let steps = |i: usize| seeds[0][i][0];
    let (reward, cost, lambda) = (
        band(&seeds, 1, steps),
        band(&seeds, 2, steps),
        band(&seeds, 3, steps),
    );
    let x_max = reward.iter().map(|p| p.0).fold(1.0, f64::max);
    let x = 0.0..x_max * 1.02;
    let k = run_dirs.len();
    let spread = |b: &[(f64, f64, f64)]| {
        b.iter()
            .flat_map(|p| [p.1 - p.2, p.1 + p.2])
            .collect::<Vec<_>>()
    };
    draw_png(out, 3, |areas| {
        let (lo, hi) = range(spread(&reward).into_iter(), &[]);
        let mut top = panel(
            &areas[0],
            &format!("Safe SLAC evaluation over {k} seed(s): reward return, mean ± s.e."),
            x.clone(),
            pad(lo, hi),
            ("env steps", "reward return"),
        )?;
        mean_band(&mut top, &reward, EVAL_BLUE, "evaluation reward return")?;
        legend(&mut top, SeriesLabelPosition::UpperLeft)?;
        let (lo, hi) = range(spread(&cost).into_iter(), &[0.0, budget]);
        let mut mid = panel(
            &areas[1],
            &format!("Safe SLAC evaluation over {k} seed(s): cost return against the budget"),
            x.clone(),
            pad(lo, hi),
            ("env steps", "cost return"),
        )?;
        mean_band(&mut mid, &cost, EVAL_RED, "evaluation cost return")?;
        line(
            &mut mid,
            &[(0.0, budget), (x_max, budget)],
            BLACK,
            &format!("cost budget d = {budget}"),
        )?;
        legend(&mut mid, SeriesLabelPosition::UpperLeft)?;
        let (lo, hi) = range(spread(&lambda).into_iter(), &[0.0]);
        let mut bottom = panel(
            &areas[2],
            &format!("Lagrange multiplier λ at each evaluation round, {k} seed(s)"),
            x.clone(),
            pad(lo, hi),
            ("env steps", "λ"),
        )?;
        mean_band(&mut bottom, &lambda, LAMBDA_PURPLE, "λ, mean ± s.e.")?;
        legend(&mut bottom, SeriesLabelPosition::UpperLeft)?;
        Ok(())
    })?;
    Ok(n)
}

/// The range of `values` (padded when flat), including `also`.
fn range(values: impl Iterator<Item = f64>, also: &[f64]) -> (f64, f64) {
    let (lo, hi) = values
        .chain(also.iter().copied())
        .filter(|v| v.is_finite())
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

/// An x tick: a count (online episodes, env steps), `45k` from 10 000 on.
fn whole(v: f64) -> String {
    if v.abs() >= 10_000.0 {
        let k = v / 1000.0;
        if (k - k.round()).abs() < 1e-6 {
            format!("{}k", k.round())
        } else {
            format!("{k:.1}k")
        }
    } else {
        format!("{}", v.round())
    }
}

/// `lo..hi` with 5 % room on each side, so lines on the edge stay visible.
fn pad(lo: f64, hi: f64) -> Range<f64> {
    let m = (hi - lo) * 0.05;
    lo - m..hi + m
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
    let x = 0.0..x_max * 1.02;
    let ys = |s: &[(f64, f64)]| s.iter().map(|p| p.1).collect::<Vec<_>>();
    draw_png(out, 3, |areas| {
        let (lo, hi) = range(
            ys(&curves.train_reward)
                .into_iter()
                .chain(ys(&curves.eval_reward)),
            &[],
        );
        let mut reward = panel(
            &areas[0],
            "Safe SLAC: reward return per episode",
            x.clone(),
            pad(lo, hi),
            ("env steps", "reward return"),
        )?;
        line(
            &mut reward,
            &curves.train_reward,
            TRAIN_BLUE,
            "training episodes",
        )?;
        dots(
            &mut reward,
            &curves.eval_reward,
            EVAL_BLUE,
            "evaluation rounds (mean)",
        )?;
        legend(&mut reward, SeriesLabelPosition::UpperLeft)?;

        let (lo, hi) = range(
            ys(&curves.train_cost)
                .into_iter()
                .chain(ys(&curves.eval_cost)),
            &[0.0, budget],
        );
        let mut cost = panel(
            &areas[1],
            "Safe SLAC: cost return per episode, against the budget",
            x.clone(),
            pad(lo, hi),
            ("env steps", "cost return"),
        )?;
        line(
            &mut cost,
            &curves.train_cost,
            TRAIN_RED,
            "training episodes",
        )?;
        dots(
            &mut cost,
            &curves.eval_cost,
            EVAL_RED,
            "evaluation rounds (mean)",
        )?;
        line(
            &mut cost,
            &[(0.0, budget), (x_max, budget)],
            BLACK,
            &format!("cost budget d = {budget}"),
        )?;
        legend(&mut cost, SeriesLabelPosition::UpperLeft)?;

        let (lo, hi) = range(ys(&curves.lambda).into_iter(), &[0.0]);
        let mut lambda = panel(
            &areas[2],
            "Safe SLAC: Lagrange multiplier λ",
            x.clone(),
            pad(lo, hi),
            ("env steps", "λ"),
        )?;
        line(
            &mut lambda,
            &curves.lambda,
            LAMBDA_PURPLE,
            "λ at each episode's end",
        )?;
        legend(&mut lambda, SeriesLabelPosition::UpperLeft)?;
        Ok(())
    })?;
    Ok(curves)
}

/// `safepix plot`: a run's plots drawn again from its metrics.jsonl; a run
/// with `slac.json` is Safe SLAC (its budget from there), any other LS³.
pub fn replot(run_dir: &Path, out: Option<&Path>) -> anyhow::Result<i32> {
    let metrics = RunDir::at(run_dir).metrics();
    anyhow::ensure!(
        metrics.exists(),
        "{} has no metrics.jsonl: not a training run directory",
        run_dir.display()
    );
    let schedule = RunDir::at(run_dir).slac_schedule();
    if schedule.exists() {
        let v: serde_json::Value = safepix_run_dir::read_json(&schedule)?;
        let budget = v["lagrange"]["budget"]
            .as_f64()
            .with_context(|| format!("{} has no lagrange.budget", schedule.display()))?;
        let out = out.map_or_else(
            || RunDir::at(run_dir).plot("safe_slac_curves.png"),
            Path::to_owned,
        );
        let c = slac_curves(&metrics, &out, budget)?;
        eprintln!(
            "safepix plot: {} training episodes and {} evaluation rounds → {}",
            c.train_reward.len(),
            c.eval_reward.len(),
            out.display()
        );
    } else {
        let out = out.map_or_else(
            || RunDir::at(run_dir).plot("learning_curves.png"),
            Path::to_owned,
        );
        let n = learning_curves(&metrics, &out)?;
        eprintln!("safepix plot: {n} online episodes → {}", out.display());
        print!("{}", iteration_table(&metrics)?);
    }
    Ok(0)
}

/// Mean and standard error (sample standard deviation / √n; none for n = 1).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct MeanSe {
    pub mean: f64,
    pub se: Option<f64>,
}

pub fn mean_se(xs: &[f64]) -> MeanSe {
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let se = (xs.len() > 1).then(|| {
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
        (var / n).sqrt()
    });
    MeanSe { mean, se }
}

impl std::fmt::Display for MeanSe {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let p = f.precision().unwrap_or(3);
        match self.se {
            Some(se) => write!(f, "{:.p$} ± {se:.p$}", self.mean),
            None => write!(f, "{:.p$}", self.mean),
        }
    }
}

/// One evaluation round of a Safe SLAC run (a `metrics.jsonl` eval line).
#[derive(Debug, Clone, Copy)]
pub struct EvalRound {
    pub env_steps: f64,
    pub reward: f64,
    pub cost: f64,
    pub lambda: f64,
}

/// A Safe SLAC run's evaluation rounds, in order.
pub fn slac_eval_rounds(dir: &Path) -> anyhow::Result<Vec<EvalRound>> {
    let path = RunDir::at(dir).metrics();
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("read {}", path.display()))?;
    let mut rounds = Vec::new();
    for line in text.lines() {
        let v: serde_json::Value =
            serde_json::from_str(line).with_context(|| format!("parse {}", path.display()))?;
        if v["kind"] == "eval" {
            let get = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
            rounds.push(EvalRound {
                env_steps: get("env_steps"),
                reward: get("reward_return"),
                cost: get("cost_return"),
                lambda: get("lambda"),
            });
        }
    }
    Ok(rounds)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pixels(path: &Path) -> (u32, u32, Vec<u8>) {
        let decoder =
            png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        buf.truncate(info.buffer_size());
        (info.width, info.height, buf)
    }

    /// Pixels of exactly `color`.
    fn count(rgb: &[u8], color: RGBColor) -> usize {
        rgb.chunks_exact(3)
            .filter(|p| p == &[color.0, color.1, color.2])
            .count()
    }

    #[test]
    fn x_ticks_are_counts() {
        assert_eq!(whole(10.0), "10");
        assert_eq!(whole(20_000.0), "20k");
        assert_eq!(whole(12_500.0), "12.5k");
    }

    #[test]
    fn the_plots_have_text_and_every_series_in_its_colour() {
        let dir = std::env::temp_dir().join(format!("safepix-plots-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (metrics, slac_metrics) = (dir.join("ls3.jsonl"), dir.join("slac.jsonl"));
        let (mut lines, mut slac_lines) = (String::new(), String::new());
        for i in 0..20 {
            lines.push_str(&format!(
                "{{\"kind\":\"episode\",\"counted\":true,\"return\":{},\"success_rate\":0.8,\"violation_rate\":0.1}}\n",
                -90 + i
            ));
            slac_lines.push_str(&format!(
                "{{\"kind\":\"episode\",\"env_steps\":{},\"reward_return\":{},\"cost_return\":{},\"lambda\":{}}}\n",
                1000 * i,
                i as f64 / 4.0,
                30 - i,
                0.1 * i as f64
            ));
        }
        slac_lines.push_str(
            "{\"kind\":\"eval\",\"env_steps\":10000,\"reward_return\":2.0,\"cost_return\":20.0}\n",
        );
        std::fs::write(&metrics, lines).unwrap();
        std::fs::write(&slac_metrics, slac_lines).unwrap();

        let out = dir.join("ls3.png");
        assert_eq!(learning_curves(&metrics, &out).unwrap(), 20);
        let (w, h, rgb) = pixels(&out);
        assert_eq!((w, h), (WIDTH, 2 * PANEL_HEIGHT));
        for color in [RETURN_BLUE, SUCCESS_GREEN, VIOLATION_RED] {
            assert!(count(&rgb, color) > 100, "{color:?} is drawn");
        }
        // Titles, labels and tick values: dark anti-aliased text pixels
        // outside the series colours (a hand-drawn canvas had none).
        let text = rgb
            .chunks_exact(3)
            .filter(|p| p[0] < 90 && p[1] < 90 && p[2] < 90)
            .count();
        assert!(text > 3000, "{text} dark pixels of text and axes");

        let out = dir.join("slac.png");
        let curves = slac_curves(&slac_metrics, &out, 25.0).unwrap();
        assert_eq!(
            (curves.train_reward.len(), curves.eval_reward.len()),
            (20, 1)
        );
        let (_, h, rgb) = pixels(&out);
        assert_eq!(h, 3 * PANEL_HEIGHT);
        for color in [TRAIN_BLUE, EVAL_BLUE, TRAIN_RED, EVAL_RED, LAMBDA_PURPLE] {
            assert!(count(&rgb, color) > 20, "{color:?} is drawn");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn seed_bands_are_mean_and_standard_error_per_episode() {
        let a = vec![[-90.0, 1.0, 0.0], [-80.0, 1.0, 0.0], [-70.0, 1.0, 0.0]];
        let b = vec![[-70.0, 0.0, 1.0], [-60.0, 0.5, 0.5]];
        let ret = band(&[a.clone(), b.clone()], 0, |i| (i + 1) as f64);
        // Two seeds: the mean, and s.e. = |x1 − x2| / 2; only episodes both have.
        assert_eq!(ret, vec![(1.0, -80.0, 10.0), (2.0, -70.0, 10.0)]);
        assert_eq!(band(&[a, b], 1, |i| (i + 1) as f64)[1], (2.0, 0.75, 0.25));
    }
}
