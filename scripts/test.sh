#!/usr/bin/env bash
# The project's test command (README): the whole workspace in the release
# profile, including the real multi-process integration tests, then the
# Python tap reader's tests against the binary it built.
#
# The one wgpu test needs a Vulkan driver; on a machine without a GPU that is
# Mesa's software driver (Debian package mesa-vulkan-drivers), installed here
# when we are root and it is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

LVP=/usr/share/vulkan/icd.d/lvp_icd.x86_64.json
if ! ls /usr/share/vulkan/icd.d/*.json >/dev/null 2>&1; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "test: installing mesa-vulkan-drivers for the wgpu test"
        (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mesa-vulkan-drivers >/dev/null) \
            || echo "test: could not install mesa-vulkan-drivers; the wgpu test will report it"
    fi
fi
# The crash-consistency tests trace system calls with strace (Debian package strace).
if ! command -v strace >/dev/null; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "test: installing strace for the crash-consistency tests"
        (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq strace >/dev/null) \
            || echo "test: could not install strace; the crash-consistency tests will report it"
    fi
fi
# The real-ssh launch test runs an OpenSSH server in a network namespace
# (Debian package openssh-server); where it is installed, the test must run.
if [ ! -x /usr/sbin/sshd ]; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "test: installing openssh-server for the real-ssh launch test"
        (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq openssh-server >/dev/null) \
            || echo "test: could not install openssh-server; the real-ssh launch test will skip and say so"
    fi
fi
if [ -x /usr/sbin/sshd ] && [ "$(id -u)" = 0 ]; then
    export SAFEPIX_SSH_TEST="${SAFEPIX_SSH_TEST:-required}"
fi
if [ -z "${VK_ICD_FILENAMES:-}" ] && [ -f "$LVP" ] && [ -z "${SAFEPIX_USE_GPU:-}" ]; then
    export VK_ICD_FILENAMES="$LVP"
fi
# In CI the wgpu test must run; elsewhere it says so and skips when no adapter exists.
if [ -n "${CI:-}" ]; then
    export SAFEPIX_WGPU_TEST="${SAFEPIX_WGPU_TEST:-required}"
fi
# Where strace can trace (installed, ptrace allowed), those tests must run.
if strace -o /dev/null true 2>/dev/null; then
    export SAFEPIX_STRACE_TEST="${SAFEPIX_STRACE_TEST:-required}"
else
    echo "test: strace cannot trace here; the crash-consistency tests will skip and say so"
fi

cargo test --release --workspace --locked "$@"

# The Python tap reader (python/safepix_tap) against real runs of the binary
# just built: installed with pip from the checkout into a venv beside the
# build (iceoryx2 0.10.0 and numpy, plus mcap readers for the test).
if [ $# -eq 0 ]; then
    TARGET="${CARGO_TARGET_DIR:-target}"
    VENV="$TARGET/py-venv"
    if [ ! -x "$VENV/bin/python" ]; then
        echo "test: creating $VENV for the Python tap tests"
        python3 -m venv "$VENV"
    fi
    "$VENV/bin/python" -m pip install -q --disable-pip-version-check "./python[test]"
    SAFEPIX_BIN="$TARGET/release/safepix" PYTHONPATH=python \
        "$VENV/bin/python" -m unittest discover -s python/tests -v
    # The tasks from Python (python/safepix-envs): pip builds the extension
    # with maturin, then Gymnasium's checkers, its SyncVectorEnv and a
    # collected MCAP file judge it. Its build gets a target directory of its
    # own beside the workspace's: in the workspace's, the build environment
    # pip gives maturin re-ran shared build scripts, and the next `cargo
    # test` rebuilt burn.
    CARGO_TARGET_DIR="$(realpath "$TARGET")/maturin" "$VENV/bin/pip" install -q --disable-pip-version-check "./python/safepix-envs[test]"
    SAFEPIX_BIN="$TARGET/release/safepix" \
        "$VENV/bin/python" -m unittest discover -s python/safepix-envs/tests -v
fi
