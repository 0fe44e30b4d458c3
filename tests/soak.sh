#!/usr/bin/env bash
# The soak benchmark (BENCHMARKS.md section 7): one long realtime run at 1 kHz with the
# embedded emulated drive, its logs rotated, sampled once a minute for RSS and CPU time.
# Prints one row per minute and a summary; nothing asserts on a figure.
#
#   tests/soak.sh [SECONDS]     default 3600
#
# It runs as on a bench PC (README, "Running on a bench PC"): the cycle thread SCHED_FIFO 80
# with its memory locked, pinned to the last CPU with the embedded drive's thread (SCHED_FIFO
# 79), the tokio side and the MCAP writers kept off that CPU, the CPU wake-up latency held at
# 0 (/dev/cpu_dma_latency). Needs root (or CAP_SYS_NICE);
# without it the daemon warns and runs with normal scheduling.
#
# Environment: HIL_SOAK_CONFIG (default configs/paper-exp2.toml; it must have no
# [logging] or [limits] table and none of the [cycle] keys set here), HIL_SOAK_DIR (default
# runs/soak), HIL_SOAK_PLAN=none (normal scheduling, no pinning).
set -euo pipefail
cd "$(dirname "$0")/.."

seconds="${1:-3600}"
case "$seconds" in
  ''|*[!0-9]*) echo "tests/soak.sh: SECONDS must be a whole number, not '$seconds'" >&2; exit 2 ;;
esac
config="${HIL_SOAK_CONFIG:-configs/paper-exp2.toml}"
dir="${HIL_SOAK_DIR:-runs/soak}"
mkdir -p "$dir"
stamp=$(date -u +%Y%m%dT%H%M%SZ)
cfg="$dir/soak-$stamp.toml"
last_cpu=$(( $(nproc) - 1 ))
plan="priority = 80\nlock_memory = true\ncpu = $last_cpu\ndrive_cpu = $last_cpu\ncpu_dma_latency_us = 0"
[ "${HIL_SOAK_PLAN:-}" = none ] && plan=""
# Segments of 100 MB, all kept: the bytes written per hour are on disk to count. The run
# stops after 50 missed feedbacks in a row, not 5: a shared VM stalls for milliseconds
# (BENCHMARKS.md section 1), and what the soak measures is what an hour does to memory,
# CPU and disk; the misses are counted and reported.
{ sed "/^\[cycle\]/a $plan" "$config"
  printf '\n[logging]\nmax_file_mb = 100\n\n[limits]\nmax_missed_feedback = 50\n'; } > "$cfg"

cargo build --release --bin hil-daemon
echo "== soak: $seconds s realtime at the config's period, $(nproc) cores, kernel $(uname -r), $(date -u +%FT%TZ)"
target/release/hil-daemon run --config "$cfg" --pace realtime --duration "$seconds" \
  --mcap "$dir/soak-$stamp.mcap" --json > "$dir/soak-$stamp.json" 2> "$dir/soak-$stamp.log" &
pid=$!
tick=$(getconf CLK_TCK)
printf '%6s %10s %10s %8s\n' minute rss_kB cpu_s cpu_pct
prev=0
minute=0
samples="$dir/soak-$stamp.csv"
echo "minute,rss_kb,cpu_s,cpu_percent" > "$samples"
while kill -0 "$pid" 2>/dev/null; do
  sleep 60 &
  wait $! || true
  [ -r "/proc/$pid/status" ] || break
  rss=$(awk '/^VmRSS:/ {print $2}' "/proc/$pid/status")
  # utime + stime, fields 14 and 15 of /proc/PID/stat (after the command in parentheses).
  ticks=$(sed 's/^.*) //' "/proc/$pid/stat" | awk '{print $12 + $13}')
  minute=$((minute + 1))
  cpu=$(awk -v t="$ticks" -v hz="$tick" 'BEGIN {printf "%.2f", t / hz}')
  pct=$(awk -v t="$ticks" -v p="$prev" -v hz="$tick" 'BEGIN {printf "%.1f", (t - p) / hz / 60 * 100}')
  prev=$ticks
  printf '%6d %10d %10s %8s\n' "$minute" "$rss" "$cpu" "$pct"
  echo "$minute,$rss,$cpu,$pct" >> "$samples"
done
wait "$pid" || true
report="$dir/soak-$stamp.json"
python3 - "$report" "$samples" <<'EOF'
import csv, json, os, sys
r = json.load(open(sys.argv[1]))
rows = list(csv.DictReader(open(sys.argv[2])))
files = r["mcap_files"] + r.get("emulator_mcap_files", [])
written = sum(os.path.getsize(f) for f in files if os.path.exists(f))
hours = r["loop_wall_s"] / 3600
rss = [int(x["rss_kb"]) for x in rows]
pct = [float(x["cpu_percent"]) for x in rows]
print(f"stop cause {r['stop_cause']}, {r['cycles']} cycles in {r['loop_wall_s']:.0f} s")
print(f"missed feedback {r['missed_feedback']}, overruns {r['overruns']}")
t = r["timing_us"]["wake_latency"]
print(f"wake latency p50 {t['p50']:.0f} us, p99 {t['p99']:.0f} us, max {t['max']:.0f} us")
if rss:
    print(f"RSS {min(rss)}..{max(rss)} kB over {len(rss)} samples (first {rss[0]}, last {rss[-1]})")
    print(f"CPU {min(pct):.1f}..{max(pct):.1f} % of a core per minute")
print(f"heap peak {r['heap_peak_bytes'] / 1e6:.1f} MB")
print(f"logs: {len(files)} files, {written / 1e6:.0f} MB, {written / 1e6 / hours:.0f} MB per hour")
EOF
