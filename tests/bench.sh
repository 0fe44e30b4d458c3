#!/usr/bin/env bash
# The benchmark set (BENCHMARKS.md): criterion micro-benchmarks, the system benchmarks
# (one table), and the vcan0 turnaround. Figures are printed; nothing asserts on a time.
#
#   tests/bench.sh            everything (about 15 minutes with the default 60 s runs)
#   tests/bench.sh --vcan     only the vcan0 turnaround (natively, or in the VM)
#
# Environment: HIL_BENCH_SECONDS (each realtime run, default 60), HIL_BENCH_REPEATS
# (latency repeats, default 2), HIL_BENCH_ONLY (latency,fifo,traces,profile,rate,sweep,
# speed,cost; fifo, traces and profile need root, rt-tests and, for profile, linux-perf).
set -euo pipefail
cd "$(dirname "$0")/.."

only_vcan=false
case "${1:-}" in
  "") ;;
  --vcan) only_vcan=true ;;
  *) echo "tests/bench.sh: unknown argument '$1' (only --vcan is accepted)" >&2; exit 2 ;;
esac

echo "== machine: $(nproc) cores, kernel $(uname -r), $(date -u +%F)"
cargo build --release --workspace --bins
if ! $only_vcan; then
  cargo bench -p hil-daemon --bench micro
  cargo bench -p hil-cli --bench system
fi
exe=$(cargo bench -p hil-cli --bench vcan_turnaround --no-run --message-format=json \
  | grep -o '"executable":"[^"]*/vcan_turnaround-[0-9a-f]*"' | sed 's/^"executable":"//; s/"$//' | tail -n 1)
[ -n "$exe" ] || { echo "tests/bench.sh: could not find the vcan bench binary" >&2; exit 1; }
tests/vm/vcan-suite.sh -- "$exe"
