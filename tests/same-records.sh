#!/usr/bin/env bash
# A restructuring changes no record: the runs of experiments 1 and 2 and of the robust
# gains, asap and lockstep, and the design reports of every config, from BASE_REV's build
# and from the working tree's, compared message by message (tests/same-records.py).
#
#   tests/same-records.sh BASE_REV [SECONDS]     (default: 10 s runs)
#
# Builds BASE_REV in a throwaway git worktree (sharing this tree's target/ cache), so
# it takes a few minutes the first time. Exits 1 if anything differs.
set -euo pipefail
cd "$(dirname "$0")/.."
base=${1:?usage: tests/same-records.sh BASE_REV [SECONDS]}
seconds=${2:-10}
python3 -c "import mcap" 2>/dev/null || { echo "same-records: python mcap is missing: pip install mcap" >&2; exit 2; }
work=$(mktemp -d)
trap 'git worktree remove --force "$work/base" >/dev/null 2>&1 || true; rm -rf "$work"' EXIT
git worktree add --detach "$work/base" "$base" >/dev/null
target=$PWD/target
( cd "$work/base" && CARGO_TARGET_DIR="$target/same-records-base" cargo build -q --bin hil-daemon )
cargo build -q --bin hil-daemon
runs() { # BIN OUT
  mkdir -p "$2"
  for c in paper-exp1 paper-exp2 robust-1khz; do
    for p in asap lockstep; do
      "$1" run --config configs/$c.toml --pace $p --duration "$seconds" --mcap "$2/$c-$p.mcap" >"$2/$c-$p.txt" 2>&1
    done
  done
  for c in configs/*.toml; do
    "$1" design --config "$c" --json >"$2/design-$(basename "$c" .toml).json" 2>&1 || true
  done
}
runs "$target/same-records-base/debug/hil-daemon" "$work/before"
runs "$target/debug/hil-daemon" "$work/after"
status=0
for d in "$work"/before/design-*.json; do
  if cmp -s "$d" "$work/after/$(basename "$d")"; then echo "$(basename "$d"): identical"
  else echo "$(basename "$d"): DIFFER"; status=1; fi
done
python3 tests/same-records.py "$work/before" "$work/after" | grep -v ': [0-9]* identical$' || true
python3 tests/same-records.py "$work/before" "$work/after" >/dev/null || status=1
exit $status
