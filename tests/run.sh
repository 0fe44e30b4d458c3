#!/usr/bin/env bash
# The project's test command: every test, the vcan0 suite included.
#
#   tests/run.sh            unit, property, doc and in-process tests, then the vcan0 suite
#   tests/run.sh --vcan     only the vcan0 suite
#   tests/run.sh --install  only install what the tests need (CI runs it before clippy,
#                           which builds every feature too)
#
# Everything is built and tested with every cargo feature (`lmi`, the SDP solver of
# `design --certify/--synthesize`, links the system's OpenBLAS).
#
# The vcan0 suite runs natively where a vcan interface exists or can be created, and
# otherwise inside a throwaway QEMU VM (tests/vm/vcan-suite.sh). If it cannot run at all,
# this command fails and says what to install: it never skips it.
set -euo pipefail
cd "$(dirname "$0")/.."

# A step's header, with the time since the command began (where CI's minutes go).
step() { echo "== [+${SECONDS}s] $*"; }

only_vcan=false
only_install=false
case "${1:-}" in
  "") ;;
  --vcan) only_vcan=true ;;
  --install) only_install=true ;;
  *) echo "tests/run.sh: unknown argument '$1' (use --vcan or --install)" >&2; exit 2 ;;
esac

# The system packages the suite needs (the VM path's, or can-utils natively; the plot's
# font), installed when missing and this is root with apt-get; otherwise named.
missing="$(tests/vm/vcan-suite.sh --missing)"
[ -f /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf ] || [ -n "${HIL_PLOT_FONT:-}" ] \
  || missing="$missing fonts-dejavu-core"
# The systemd unit is checked with systemd-analyze verify.
command -v systemd-analyze >/dev/null || missing="$missing systemd"
# The cycle thread's system calls are counted with strace (tests/tests/daemon_cli.rs).
command -v strace >/dev/null || missing="$missing strace"
# Foxglove's MCAP reader runs on Node (tests/tests/mcap_interop.rs).
command -v npm >/dev/null || missing="$missing nodejs npm"
# The `lmi` feature's SDP solver links the system's OpenBLAS (control-design/build.rs).
# (grep reads it all: with pipefail, `grep -q` quitting early fails the pipeline by SIGPIPE.)
ldconfig -p 2>/dev/null | grep 'libopenblas\.so ' >/dev/null || missing="$missing libopenblas-dev"
missing=$(echo $missing)
if [ -n "$missing" ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "== installing what the tests need: $missing"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    # shellcheck disable=SC2086
    apt-get install -y -qq --no-install-recommends $missing >/dev/null
  else
    echo "tests/run.sh: missing system packages: $missing" >&2
    echo "install them (Debian): apt-get install -y --no-install-recommends $missing" >&2
    exit 1
  fi
fi

# The EDS interop test reads our exported EDS with python canopen, the reader people use;
# the vcan0 suite runs a drive on its stack (tests/interop/canopen_drive.py).
if ! python3 -c "import canopen" 2>/dev/null; then
  echo "== installing python canopen (for the EDS interop test and the foreign-stack drive)"
  python3 -m pip install --quiet canopen \
    || { echo "tests/run.sh: python canopen is missing and pip could not install it: pip install canopen" >&2; exit 1; }
fi

# The MCAP interop test reads every file with the readers people use: Python's `mcap`
# (and `jsonschema` for every message), and Foxglove's @mcap/core (pinned in
# tests/interop/package-lock.json).
if ! python3 -c "import mcap, jsonschema" 2>/dev/null; then
  echo "== installing python mcap and jsonschema (for the MCAP interop test)"
  python3 -m pip install --quiet mcap jsonschema \
    || { echo "tests/run.sh: python mcap/jsonschema are missing and pip could not install them: pip install mcap jsonschema" >&2; exit 1; }
fi
if [ ! -d tests/interop/node_modules/@mcap/core ] || [ ! -d tests/interop/node_modules/@mcap/support ]; then
  echo "== installing @mcap/core and @mcap/support (for the MCAP interop test)"
  npm ci --prefix tests/interop --no-audit --no-fund --loglevel=error \
    || { echo "tests/run.sh: could not install Foxglove's MCAP reader: npm ci --prefix tests/interop" >&2; exit 1; }
fi

$only_install && exit 0

step "building the binaries the cross-crate tests start"
cargo build --workspace --bins --all-features

# Every test binary runs, whatever an earlier one did (--no-fail-fast), and so does the
# vcan0 suite; their `test result:` lines are kept and summed at the end.
results=target/tmp/test-results.txt
mkdir -p target/tmp
: >"$results"
failed=false
tests() {
  local out=target/tmp/test-output.txt
  if ! "$@" 2>&1 | tee "$out"; then
    failed=true
  fi
  grep -a '^test result:' "$out" >>"$results" || failed=true
}
# The totals of the `test result:` lines so far.
totals() {
  awk '{p += $4; f += $6; i += $8} END {printf "%d passed, %d failed, %d ignored in %d test binaries", p, f, i, NR}' "$results"
}

if ! $only_vcan; then
  step "cargo test --workspace --all-features"
  tests cargo test --workspace --all-features --no-fail-fast
  # The one path a plain build has and the full one has not: design --certify naming the
  # feature it lacks.
  step "hil-daemon's design tests without the lmi feature"
  tests cargo test -p hil-cli --test design_cli
  # A figure, not a pass mark: the cycle thread's system calls per cycle.
  cat target/tmp/cycle-syscalls.txt 2>/dev/null || true
  step "default suite: $(totals)"
fi

# The vcan0 suite runs optimised: in the VM (software emulation) a debug build is several
# times slower and starves the 1 kHz loops. Its profile (`vcan`, in Cargo.toml) is release
# without debug info, into target/vcan/.
step "building the vcan0 suite and its binaries (profile vcan: release, no debug info)"
cargo build --profile vcan --workspace --bins --all-features
suite=$(cargo test --profile vcan -p hil-tests --features hil-daemon/lmi --test vcan --no-run --message-format=json \
  | grep -o '"executable":"[^"]*/vcan-[0-9a-f]*"' | sed 's/^"executable":"//; s/"$//' | tail -n 1)
[ -n "$suite" ] || { echo "tests/run.sh: could not find the vcan suite binary" >&2; exit 1; }

step "vcan0 suite"
# The python that has canopen (and python-can), by its real path: the VM runs the suite
# with another HOME, where a version manager's shim (pyenv) finds no interpreter.
HIL_PYTHON=$(python3 -c 'import sys; print(sys.executable)')
export HIL_PYTHON
tests tests/vm/vcan-suite.sh -- "$suite" --ignored --test-threads=1 --color never
if $failed; then
  step "FAILED: $(totals)"
  exit 1
fi
step "done: $(totals), every test passed"
