//! Safe SLAC's replay on disk (`RUN_DIR/replay.log`): every training
//! transition the learner takes, appended as a fixed-size record, so a
//! resumed run rebuilds its replay (`safepix resume`). A record is the
//! replay stream (u64), the first-of-episode flag (u32), reward and cost
//! (f32), the normalised action (`dim` × f32) and the 64×64 RGB8 frame, all
//! little-endian. A record cut short by a kill is ignored on reading.

use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use anyhow::Context;
use safepix_shm_schemas::FRAME_BYTES;

/// The file in a run directory.
pub const REPLAY_LOG: &str = "replay.log";

/// One logged transition.
#[derive(Debug, Clone, PartialEq)]
pub struct Record {
    pub stream: u64,
    pub first: bool,
    pub reward: f32,
    pub cost: f32,
    pub action: Vec<f32>,
    pub frame: Vec<u8>,
}

fn record_len(dim: usize) -> usize {
    8 + 4 + 4 + 4 + 4 * dim + FRAME_BYTES
}

/// The appending side.
#[derive(Debug)]
pub struct ReplayLog {
    file: BufWriter<std::fs::File>,
    path: PathBuf,
    dim: usize,
}

impl ReplayLog {
    pub fn open(run_dir: &Path, dim: usize) -> anyhow::Result<Self> {
        let path = run_dir.join(REPLAY_LOG);
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .with_context(|| format!("open {}", path.display()))?;
        Ok(Self {
            file: BufWriter::with_capacity(1 << 20, file),
            path,
            dim,
        })
    }

    pub fn append(
        &mut self,
        stream: u64,
        first: bool,
        action: &[f32],
        reward: f32,
        cost: f32,
        frame: &[u8],
    ) -> anyhow::Result<()> {
        assert_eq!(action.len(), self.dim, "the action's length");
        assert_eq!(frame.len(), FRAME_BYTES, "one frame");
        let mut head = Vec::with_capacity(20 + 4 * self.dim);
        head.extend(stream.to_le_bytes());
        head.extend(u32::from(first).to_le_bytes());
        head.extend(reward.to_le_bytes());
        head.extend(cost.to_le_bytes());
        for a in action {
            head.extend(a.to_le_bytes());
        }
        self.file
            .write_all(&head)
            .and_then(|()| self.file.write_all(frame))
            .with_context(|| format!("write {}", self.path.display()))
    }

    pub fn flush(&mut self) -> anyhow::Result<()> {
        self.file
            .flush()
            .with_context(|| format!("write {}", self.path.display()))
    }
}

/// Cuts a run's log to its whole records, and to the first `keep` of them
/// when given: a record cut short by a kill, or records a deterministic
/// checkpoint did not see, would otherwise sit before the ones appended next.
pub fn truncate(run_dir: &Path, dim: usize, keep: Option<u64>) -> anyhow::Result<()> {
    let path = run_dir.join(REPLAY_LOG);
    let file = std::fs::OpenOptions::new()
        .write(true)
        .open(&path)
        .with_context(|| format!("open {}", path.display()))?;
    let len = file.metadata()?.len();
    let whole = len / record_len(dim) as u64;
    let records = keep.map_or(whole, |k| k.min(whole));
    let cut = records * record_len(dim) as u64;
    if cut < len {
        file.set_len(cut)
            .with_context(|| format!("truncate {}", path.display()))?;
    }
    Ok(())
}

/// Every whole record of a run's log, in order; `None` when there is no log.
pub fn read(run_dir: &Path, dim: usize, mut each: impl FnMut(Record)) -> anyhow::Result<u64> {
    let path = run_dir.join(REPLAY_LOG);
    let mut file = std::io::BufReader::with_capacity(
        1 << 20,
        std::fs::File::open(&path).with_context(|| format!("open {}", path.display()))?,
    );
    let mut buf = vec![0u8; record_len(dim)];
    let mut n = 0;
    loop {
        match file.read_exact(&mut buf) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => break,
            Err(e) => return Err(e).with_context(|| format!("read {}", path.display())),
        }
        let f32_at = |i: usize| f32::from_le_bytes(buf[i..i + 4].try_into().expect("4 bytes"));
        each(Record {
            stream: u64::from_le_bytes(buf[0..8].try_into().expect("8 bytes")),
            first: u32::from_le_bytes(buf[8..12].try_into().expect("4 bytes")) != 0,
            reward: f32_at(12),
            cost: f32_at(16),
            action: (0..dim).map(|k| f32_at(20 + 4 * k)).collect(),
            frame: buf[20 + 4 * dim..].to_vec(),
        });
        n += 1;
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_round_trip_and_a_cut_tail_is_ignored() {
        let dir = std::env::temp_dir().join(format!("safepix-replay-log-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut log = ReplayLog::open(&dir, 2).unwrap();
        let frame = |v: u8| vec![v; FRAME_BYTES];
        log.append(3, true, &[0.0, 0.0], 0.0, 0.0, &frame(1))
            .unwrap();
        log.append(3, false, &[0.5, -1.0], 0.25, 2.0, &frame(2))
            .unwrap();
        log.flush().unwrap();
        drop(log);
        // A third record cut short, as by a kill mid-write.
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(dir.join(REPLAY_LOG))
            .unwrap();
        f.write_all(&[9; 100]).unwrap();
        let mut got = vec![];
        assert_eq!(read(&dir, 2, |r| got.push(r)).unwrap(), 2);
        assert_eq!(got[1].action, vec![0.5, -1.0]);
        assert_eq!(
            (got[1].reward, got[1].cost, got[1].first),
            (0.25, 2.0, false)
        );
        assert!(got[0].first && got[0].frame[0] == 1 && got[1].frame[100] == 2);
        // The cut record goes before anything is appended after it; then a
        // deterministic checkpoint's count keeps the first record only.
        truncate(&dir, 2, None).unwrap();
        let mut log = ReplayLog::open(&dir, 2).unwrap();
        log.append(4, true, &[1.0, 1.0], 0.0, 0.0, &frame(3))
            .unwrap();
        log.flush().unwrap();
        let mut got = vec![];
        assert_eq!(read(&dir, 2, |r| got.push(r)).unwrap(), 3);
        assert_eq!(got[2].stream, 4);
        truncate(&dir, 2, Some(1)).unwrap();
        assert_eq!(read(&dir, 2, |_| {}).unwrap(), 1);
        std::fs::remove_dir_all(&dir).ok();
    }
}
