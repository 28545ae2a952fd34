//! `safepix`: the user CLI. It only parses arguments and hands over to
//! [`safepix::run`](cli::run); errors become a message and an exit code.

mod bench;
mod cli;
mod config;
mod plots;
mod pretrain;
mod seeds;
mod signals;
mod slac;
mod snapshot;
mod supervisor;
mod train;

fn main() {
    // Everything a run creates — its shared memory, iceoryx2 files, run
    // directory, datasets — is the owning user's alone.
    // SAFETY: umask has no preconditions and cannot fail.
    unsafe { libc::umask(0o077) };
    // A write past a file-size limit (RLIMIT_FSIZE) fails with EFBIG and is
    // reported like any other I/O error, instead of killing the process.
    // SAFETY: ignoring a signal has no preconditions.
    unsafe { libc::signal(libc::SIGXFSZ, libc::SIG_IGN) };
    let code = match cli::run() {
        Ok(code) => code,
        Err(e) => {
            eprintln!("safepix: error: {e:#}");
            1
        }
    };
    std::process::exit(code);
}
