//! A training run's `metrics.jsonl`, with every line also queued for the
//! run's MCAP file (the learner loop copies them onto their topics).

use std::io::Write;
use std::path::Path;

use anyhow::Context;

use crate::dataset::McapDataset;

/// `RUN_DIR/metrics.jsonl`, appended to, flushed after every line.
#[derive(Debug)]
pub struct MetricsLog {
    file: std::io::BufWriter<std::fs::File>,
    /// Lines not yet copied into run.mcap: (topic, line).
    pub scalars: Vec<(&'static str, serde_json::Value)>,
}

impl MetricsLog {
    pub fn open(run_dir: &Path) -> anyhow::Result<Self> {
        let path = run_dir.join("metrics.jsonl");
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .with_context(|| format!("open {}", path.display()))?;
        Ok(Self {
            file: std::io::BufWriter::new(file),
            scalars: Vec::new(),
        })
    }

    /// One line, queued for run.mcap's `topic` too.
    pub fn log(&mut self, topic: &'static str, line: serde_json::Value) -> anyhow::Result<()> {
        writeln!(self.file, "{line}").context("write metrics.jsonl")?;
        self.file.flush().context("write metrics.jsonl")?;
        self.scalars.push((topic, line));
        Ok(())
    }

    /// Copies the queued lines onto their topics of `ds`.
    pub fn copy_to(&mut self, ds: &mut McapDataset) -> anyhow::Result<()> {
        for (topic, line) in self.scalars.drain(..) {
            ds.write_scalars(topic, &line)?;
        }
        Ok(())
    }
}
