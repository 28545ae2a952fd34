//! `safepix`: the user CLI. It only parses arguments and hands over to
//! [`safepix::run`](cli::run); errors become a message and an exit code.

mod args;
mod bench;
mod cli;
mod cluster;
mod config;
mod inspect;
mod layout;
mod parity;
mod plots;
mod pretrain;
mod probe;
mod run_dir;
mod seeds;
mod signals;
mod slac;
mod snapshot;
mod supervisor;
mod train;

/// Training allocates and frees buffers of megabytes per tensor operation.
/// By default glibc serves those from fresh `mmap`s and hands them back at
/// every `free`, so each op pays page faults, zeroing and TLB shoot-downs
/// on the other core (8–12 % of a learner update, BENCHMARKS.md). Here
/// glibc keeps freed memory for reuse instead: buffers up to 32 MiB (its
/// maximum) come from the heap, and the heap is never trimmed. Peak RSS is
/// what the process used at its busiest, which is what it will use again.
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; it is called before
    // any thread exists. A refused value leaves glibc's default.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TOP_PAD, 64 << 20);
    }
}

fn main() {
    // Everything a run creates — its shared memory, iceoryx2 files, run
    // directory, datasets — is the owning user's alone.
    // SAFETY: umask has no preconditions and cannot fail.
    unsafe { libc::umask(0o077) };
    // A write past a file-size limit (RLIMIT_FSIZE) fails with EFBIG and is
    // reported like any other I/O error, instead of killing the process.
    // SAFETY: ignoring a signal has no preconditions.
    unsafe { libc::signal(libc::SIGXFSZ, libc::SIG_IGN) };
    keep_freed_memory();
    let code = match cli::run() {
        Ok(code) => code,
        Err(e) => {
            eprintln!("safepix: error: {e:#}");
            1
        }
    };
    std::process::exit(code);
}
