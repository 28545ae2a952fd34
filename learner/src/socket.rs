//! The copy baseline of the pipeline benchmark: the same actors send the same
//! transitions length-prefixed over a Unix socket, and the same [`Ingest`]
//! validates and stores them. One thread polls every connection, like the
//! shared-memory learner's single WaitSet loop.

use std::io::Read as _;
use std::mem::MaybeUninit;
use std::os::fd::AsRawFd;
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use safepix_shm_schemas::Transition;

use crate::ingest::Ingest;
use crate::{LearnerConfig, LearnerReport, READY_LINE};

pub fn run_socket_bench(
    cfg: &LearnerConfig,
    path: &Path,
    seconds: f64,
) -> anyhow::Result<LearnerReport> {
    let _ = std::fs::remove_file(path);
    let listener = UnixListener::bind(path).with_context(|| format!("bind {}", path.display()))?;
    println!("{READY_LINE}");
    let expected = cfg.actors;
    let mut streams: Vec<UnixStream> = Vec::with_capacity(expected);
    listener.set_nonblocking(true)?;
    let accept_deadline = Instant::now() + Duration::from_secs(30);
    while streams.len() < expected {
        match listener.accept() {
            Ok((s, _)) => {
                s.set_nonblocking(false)?;
                streams.push(s);
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                if Instant::now() > accept_deadline {
                    bail!("only {} of {expected} actors connected", streams.len());
                }
                std::thread::sleep(Duration::from_millis(5));
            }
            Err(e) => return Err(e.into()),
        }
    }
    let mut ingest = Ingest::new(cfg.run_id);
    let mut buf: Box<MaybeUninit<Transition>> = Box::new_uninit();
    // SAFETY: zero is a valid bit pattern for every field of `Transition`.
    unsafe { buf.as_mut_ptr().write_bytes(0, 1) };
    // SAFETY: initialized just above.
    let mut buf: Box<Transition> = unsafe { buf.assume_init() };
    let mut episodes = 0u64;
    let mut first: Option<Instant> = None;
    let mut last = Instant::now();
    let mut fds: Vec<libc::pollfd> = streams
        .iter()
        .map(|s| libc::pollfd {
            fd: s.as_raw_fd(),
            events: libc::POLLIN,
            revents: 0,
        })
        .collect();
    'outer: loop {
        // SAFETY: `fds` is a valid array of pollfd of the given length.
        let n = unsafe { libc::poll(fds.as_mut_ptr(), fds.len() as libc::nfds_t, 100) };
        if n < 0 {
            continue;
        }
        for (i, fd) in fds.iter_mut().enumerate() {
            if fd.revents & (libc::POLLIN | libc::POLLHUP) == 0 {
                continue;
            }
            fd.revents = 0;
            let mut len = [0u8; 4];
            if streams[i].read_exact(&mut len).is_err() {
                fd.fd = -1;
                continue;
            }
            if u32::from_le_bytes(len) as usize != size_of::<Transition>() {
                bail!(
                    "copy baseline: frame of {} bytes, expected {}",
                    u32::from_le_bytes(len),
                    size_of::<Transition>()
                );
            }
            // SAFETY: any byte pattern is a valid `Transition` (integers,
            // floats and byte arrays only); validation follows.
            let bytes = unsafe {
                std::slice::from_raw_parts_mut(
                    (&mut *buf as *mut Transition).cast::<u8>(),
                    size_of::<Transition>(),
                )
            };
            if streams[i].read_exact(bytes).is_err() {
                fd.fd = -1;
                continue;
            }
            let now = Instant::now();
            first.get_or_insert(now);
            last = now;
            if ingest.accept(&buf).is_some() {
                episodes += 1;
            }
            if first.is_some_and(|t| t.elapsed().as_secs_f64() >= seconds) {
                break 'outer;
            }
        }
        if fds.iter().all(|f| f.fd < 0) {
            break;
        }
    }
    drop(streams);
    let seconds = first.map_or(0.0, |t| (last - t).as_secs_f64());
    Ok(LearnerReport {
        run_id: format!("{:016x}", cfg.run_id),
        episodes,
        frames: ingest.frames,
        seconds,
        frames_per_sec: ingest.frames as f64 / seconds.max(1e-9),
        rejected: ingest.rejections().clone(),
        ..LearnerReport::default()
    })
}
