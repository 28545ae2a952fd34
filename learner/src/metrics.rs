//! A training run's `metrics.jsonl`, with every line also queued for the
//! run's MCAP file (the learner loop copies them onto their topics).

use safepix_run_dir::RunDir;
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

/// A resumed run's metrics.jsonl keeps the lines `keep` says its checkpoint
/// had seen; the others (what the killed run logged after its checkpoint,
/// and a line a kill cut short) move to `metrics.part-K.jsonl`, so nothing
/// is lost and nothing is counted twice.
pub fn cut_to_checkpoint(
    run_dir: &Path,
    keep: impl Fn(&serde_json::Value) -> bool,
) -> anyhow::Result<()> {
    let path = RunDir::at(run_dir).metrics();
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(());
    };
    let (mut kept, mut moved) = (String::new(), String::new());
    for line in text.lines() {
        let seen = serde_json::from_str::<serde_json::Value>(line).is_ok_and(|v| keep(&v));
        let out = if seen { &mut kept } else { &mut moved };
        out.push_str(line);
        out.push('\n');
    }
    if !moved.is_empty() {
        let part = (0..)
            .map(|k| run_dir.join(format!("metrics.part-{k}.jsonl")))
            .find(|p| !p.exists())
            .expect("a free name");
        safepix_run_dir::durable::write_file(&part, moved.as_bytes())?;
    }
    safepix_run_dir::durable::write_file(&path, kept.as_bytes())?;
    Ok(())
}

impl MetricsLog {
    pub fn open(run_dir: &Path) -> anyhow::Result<Self> {
        let path = RunDir::at(run_dir).metrics();
        let mut file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .read(true)
            .open(&path)
            .with_context(|| format!("open {}", path.display()))?;
        // A line cut short by a kill ends here, so the next one starts clean.
        let len = file.metadata().map(|m| m.len()).unwrap_or(0);
        if len > 0 {
            use std::io::{Read, Seek, SeekFrom};
            let mut last = [0u8; 1];
            file.seek(SeekFrom::Start(len - 1))
                .and_then(|_| file.read_exact(&mut last))
                .with_context(|| format!("read {}", path.display()))?;
            if last[0] != b'\n' {
                writeln!(file).with_context(|| format!("write {}", path.display()))?;
            }
        }
        Ok(Self {
            file: std::io::BufWriter::new(file),
            scalars: Vec::new(),
        })
    }

    /// One line, queued for run.mcap's `topic` too.
    pub fn log(&mut self, topic: &'static str, line: serde_json::Value) -> anyhow::Result<()> {
        writeln!(self.file, "{line}").context("write metrics.jsonl")?;
        self.file.flush().context("write metrics.jsonl")?;
        crate::live::scalars(topic, &line);
        crate::tap::scalars(topic, &line);
        self.scalars.push((topic, line));
        Ok(())
    }

    /// Puts every line logged so far on disk (before a state file that
    /// counts them is written).
    pub fn sync(&mut self) -> anyhow::Result<()> {
        self.file.flush().context("write metrics.jsonl")?;
        self.file.get_ref().sync_all().context("sync metrics.jsonl")
    }

    /// Copies the queued lines onto their topics of `ds`.
    pub fn copy_to(&mut self, ds: &mut McapDataset) -> anyhow::Result<()> {
        for (topic, line) in self.scalars.drain(..) {
            ds.write_scalars(topic, &line)?;
        }
        Ok(())
    }
}
