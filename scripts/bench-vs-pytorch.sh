#!/usr/bin/env bash
# The five `safepix bench learner` workloads beside the same networks in
# PyTorch, on this machine, in one run (BENCHMARKS.md, "learner").
#
#   scripts/bench-vs-pytorch.sh [ROUNDS] [WORKLOAD…]    # default 3 rounds, all five workloads
#
# Makes a virtual environment with PyPI's `torch` (CPU use; the PyPI wheel
# brings its CUDA libraries, ≈ 3 GB on first use) in $SAFEPIX_TORCH_VENV
# (default ~/.cache/safepix/torch-venv), unless one is there. Each round
# runs every workload once on each side, alternating, with $THREADS threads
# (default 2) each: RAYON_NUM_THREADS for safepix, torch.set_num_threads
# for PyTorch. A side's time per round is the median of its timed calls
# after a warm-up; the table gives the median over rounds and the ratio of
# the two medians (> 1: safepix is faster). With REFERENCE=1 a third side
# runs too: safepix with its fused kernels off (SAFEPIX_KERNELS=reference,
# burn's own flex path), to show what the kernels do in the same sitting.
# JSON lines (one per workload) go to $OUT (default bench-vs-pytorch.jsonl).
set -euo pipefail
cd "$(dirname "$0")/.."

rounds=${1:-3}
shift || true
workloads=("$@")
[ ${#workloads[@]} -gt 0 ] || workloads=(ls3-vae ls3-cem slac-latent slac-sac slac-actor)
threads=${THREADS:-2}
out=${OUT:-bench-vs-pytorch.jsonl}
venv=${SAFEPIX_TORCH_VENV:-$HOME/.cache/safepix/torch-venv}

if ! "$venv/bin/python" -c 'import torch' 2>/dev/null; then
    echo "bench-vs-pytorch: installing torch into $venv" >&2
    python3 -m venv "$venv"
    "$venv/bin/pip" install -q torch
fi
bin="${CARGO_TARGET_DIR:-target}/release/safepix"
cargo build --release --locked --bin safepix >&2

reps_of() { [ "$1" = slac-actor ] && echo 50 || echo 3; }
ms() { python3 -c 'import json,sys; print(json.loads(sys.stdin.read().strip().splitlines()[-1])["ms_per_update"])'; }
# Our JSON's fraction of this process's gemm peak, and the kernels' path.
frac() { python3 -c 'import json,sys; f=json.loads(sys.stdin.read().strip().splitlines()[-1])["fraction_of_gemm_peak"]; print("nan" if f is None else f)'; }
path() { python3 -c 'import json,sys; k=json.loads(sys.stdin.read().strip().splitlines()[-1])["kernel_path"]; print("gemm " + k["gemm"] + ", element-wise " + k["elementwise"] + " (" + " ".join(f + ("+" if on else "-") for f, on in k["cpu_flags"].items()) + ")")'; }
median() { python3 -c 'import statistics,sys; print(statistics.median(float(a) for a in sys.argv[1:]))' "$@"; }

cpu=$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ *//')
torch_version=$("$venv/bin/python" -c 'import torch; print(torch.__version__)')
: >"$out"
declare -A ours theirs burns peaks
kernel_path=""
for ((r = 1; r <= rounds; r++)); do
    for w in "${workloads[@]}"; do
        reps=$(reps_of "$w")
        j=$(RAYON_NUM_THREADS=$threads "$bin" bench learner --workload "$w" --reps "$reps" --json | tail -n 1)
        a=$(echo "$j" | ms)
        peaks[$w]="${peaks[$w]:-} $(echo "$j" | frac)"
        kernel_path=$(echo "$j" | path)
        b=$("$venv/bin/python" scripts/pytorch/reference.py --workload "$w" --reps "$reps" --threads "$threads" | ms)
        ours[$w]="${ours[$w]:-} $a"
        theirs[$w]="${theirs[$w]:-} $b"
        extra=""
        if [ -n "${REFERENCE:-}" ]; then
            c=$(SAFEPIX_KERNELS=reference RAYON_NUM_THREADS=$threads "$bin" bench learner --workload "$w" --reps "$reps" --json | ms)
            burns[$w]="${burns[$w]:-} $c"
            extra=", burn's path $c ms"
        fi
        echo "round $r/$rounds $w: safepix $a ms, pytorch $b ms$extra" >&2
    done
done

echo
echo "CPU: $cpu, $(nproc) cores; $threads threads each; torch $torch_version; $(date -u +%F); $rounds rounds"
echo "kernels: $kernel_path"
if [ -n "${REFERENCE:-}" ]; then
    printf '%-12s %14s %14s %10s %10s %18s\n' workload "safepix ms" "pytorch ms" ratio "of peak" "burn's path ms"
else
    printf '%-12s %14s %14s %10s %10s\n' workload "safepix ms" "pytorch ms" ratio "of peak"
fi
for w in "${workloads[@]}"; do
    # shellcheck disable=SC2086
    a=$(median ${ours[$w]})
    # shellcheck disable=SC2086
    b=$(median ${theirs[$w]})
    ratio=$(python3 -c "print(f'{$b / $a:.2f}')")
    # shellcheck disable=SC2086
    p=$(median ${peaks[$w]})
    pct=$(python3 -c "import math; p=float('$p'); print('-' if math.isnan(p) else f'{100 * p:.0f} %')")
    if [ -n "${REFERENCE:-}" ]; then
        # shellcheck disable=SC2086
        c=$(median ${burns[$w]})
        printf '%-12s %14.1f %14.1f %9s× %10s %18.1f\n' "$w" "$a" "$b" "$ratio" "$pct" "$c"
    else
        c=""
        printf '%-12s %14.1f %14.1f %9s× %10s\n' "$w" "$a" "$b" "$ratio" "$pct"
    fi
    python3 -c 'import json,math,sys; a,b=float(sys.argv[2]),float(sys.argv[3]); f=float(sys.argv[11]); d={"workload":sys.argv[1],"safepix_ms":a,"pytorch_ms":b,"ratio":b/a,"threads":int(sys.argv[4]),"rounds":int(sys.argv[5]),"safepix_rounds_ms":[float(x) for x in sys.argv[6].split()],"pytorch_rounds_ms":[float(x) for x in sys.argv[7].split()],"cpu":sys.argv[8],"torch":sys.argv[9],"fraction_of_gemm_peak":None if math.isnan(f) else f,"kernel_path":sys.argv[12]}; d.update({"burn_path_ms":float(sys.argv[10])} if sys.argv[10] else {}); print(json.dumps(d))' \
        "$w" "$a" "$b" "$threads" "$rounds" "${ours[$w]}" "${theirs[$w]}" "$cpu" "$torch_version" "$c" "$p" "$kernel_path" >>"$out"
done
echo "(JSON: $out)"
