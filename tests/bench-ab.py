#!/usr/bin/env python3
"""The threaded asap and realtime figures of an earlier commit against this tree's, on one
host, runs interleaved so both see the same load (BENCHMARKS.md 3f). Each build runs its
own tree's configs. Figures are printed; nothing asserts on a time.

    tests/bench-ab.py COMMIT [--asap-repeats N] [--rt-repeats N] [--rt-seconds S]

asap: 10 s runs of paper-exp1 and paper-exp2, every record logged and none
(`logging.cycle_records`); simulated time over the cycle loop's wall, and the process's
launch-to-exit wall (which includes the MCAPs being finished). realtime: paper-exp2 at
1 kHz with limits that record misses instead of stopping; wake-up p50/p99 and CPU per
second of run. COMMIT is checked out in target/bench-ab/tree and built into
target/bench-ab/target (release)."""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RECORD = "\n[limits]\nmax_missed_feedback = 4000000000\n"


def build(commit):
    """(name, tree, binary) of the two builds: COMMIT's and this tree's."""
    work = os.path.join(ROOT, "target", "bench-ab")
    tree = os.path.join(work, "tree")
    if os.path.exists(tree):
        subprocess.run(["git", "-C", ROOT, "worktree", "remove", "--force", tree], check=True)
    subprocess.run(["git", "-C", ROOT, "worktree", "add", "--detach", "-f", tree, commit], check=True)
    target = os.path.join(work, "target")
    subprocess.run(["cargo", "build", "--release", "-p", "hil-daemon"], cwd=tree, check=True,
                   env={**os.environ, "CARGO_TARGET_DIR": target})
    subprocess.run(["cargo", "build", "--release", "-p", "hil-daemon"], cwd=ROOT, check=True)
    here = os.path.join(ROOT, "target", "release", "hil-daemon")
    return [(commit, tree, os.path.join(target, "release", "hil-daemon")), ("this tree", ROOT, here)]


def run(exe, tree, config, extra_toml, pace, seconds, scratch, n):
    cfg = os.path.join(scratch, f"run{n}.toml")
    with open(os.path.join(tree, "configs", config)) as f:
        text = f.read()
    with open(cfg, "w") as f:
        f.write(f"{text}\n{extra_toml}\n")
    # A new MCAP path each run: no `--overwrite`, which older commits lack.
    mcap = os.path.join(scratch, f"run{n}.mcap")
    t0 = time.monotonic()
    out = subprocess.run([exe, "run", "--json", "--pace", pace, "--duration", str(seconds),
                          "--config", cfg, "--mcap", mcap], capture_output=True, text=True)
    wall = time.monotonic() - t0
    try:
        v = json.loads(out.stdout)
    except json.JSONDecodeError:
        sys.exit(f"bench-ab: no JSON from {exe}: {out.stderr.strip()}")
    for f in os.listdir(scratch):
        if f.startswith(f"run{n}") and f.endswith(".mcap"):
            os.remove(os.path.join(scratch, f))
    if v["stop_cause"] != "duration":
        print(f"note: a run of {exe} ended early: {v['stop_cause']}", file=sys.stderr)
    return v, wall


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("commit", help="the earlier commit (any git revision)")
    p.add_argument("--asap-repeats", type=int, default=7)
    p.add_argument("--rt-repeats", type=int, default=6)
    p.add_argument("--rt-seconds", type=int, default=20)
    a = p.parse_args()
    for name in ("asap_repeats", "rt_repeats", "rt_seconds"):
        if getattr(a, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be at least 1")
    builds = build(a.commit)
    scratch = tempfile.mkdtemp(prefix="hil-bench-ab-")
    n = 0
    asap = {}
    for r in range(a.asap_repeats):
        for name, tree, exe in builds if r % 2 == 0 else reversed(builds):
            for exp in ("paper-exp1", "paper-exp2"):
                for rec in ("true", "false"):
                    n += 1
                    v, wall = run(exe, tree, f"{exp}.toml", f"[logging]\ncycle_records = {rec}",
                                  "asap", 10, scratch, n)
                    asap.setdefault((exp, rec, name), []).append(
                        (v["cycles"] * 1e-3 / v["loop_wall_s"], wall))
    print("| experiment | logging | build | loop: simulated / wall (min-max, median) | launch to exit (min-max) |")
    print("|---|---|---|---|---|")
    for exp in ("paper-exp1", "paper-exp2"):
        for rec in ("true", "false"):
            for name, _, _ in builds:
                xs = asap[(exp, rec, name)]
                sp, w = [x for x, _ in xs], [y for _, y in xs]
                print(f"| {exp} | {'on' if rec == 'true' else 'off'} | {name} | {min(sp):.0f}-{max(sp):.0f}x, "
                      f"{statistics.median(sp):.0f}x | {min(w):.3f}-{max(w):.3f} s |")
    rt = {}
    for r in range(a.rt_repeats):
        for name, tree, exe in builds if r % 2 == 0 else reversed(builds):
            n += 1
            v, _ = run(exe, tree, "paper-exp2.toml", RECORD, "realtime", a.rt_seconds, scratch, n)
            w, wall = v["timing_us"]["wake_latency"], v["loop_wall_s"]
            rt.setdefault(name, []).append((w["p50"], w["p99"], 100 * v["cpu_s"]["cycle_thread"] / wall,
                                            100 * v["cpu_s"]["process"] / wall, v["missed_feedback"]))
    print()
    print("| build | realtime runs | wake-up p50 (median) | p99 (min-max, median) | cycle thread CPU (median) | process CPU (median) | missed feedback (all runs) |")
    print("|---|---|---|---|---|---|---|")
    for name, _, _ in builds:
        xs = rt[name]
        col = lambda i: [x[i] for x in xs]
        print(f"| {name} | {len(xs)} x {a.rt_seconds} s | {statistics.median(col(0)):.0f} us | "
              f"{min(col(1)):.0f}-{max(col(1)):.0f} us, {statistics.median(col(1)):.0f} us | "
              f"{statistics.median(col(2)):.2f} % | {statistics.median(col(3)):.2f} % | {sum(col(4))} |")


if __name__ == "__main__":
    main()
