#!/usr/bin/env bash
# sim's firmware-in-the-loop bench and crazyflow 0.4.0 on the same sizes, one right after the
# other, printed side by side with the machine and its load (docs/BENCHMARKS.md, "sim at swarm
# scale"). crazyflow (JAX on CPU) goes into its own venv, made on first use:
#   scripts/crazyflow-bench.sh                 # 1, 50, 200 and 1000 vehicles
#   SIZES=1,1000 scripts/crazyflow-bench.sh
#   CRAZYFLOW_VENV=/path/to/venv scripts/crazyflow-bench.sh
# Takes a few minutes (crazyflow builds and compiles each size; our 1000-vehicle runs take
# seconds each) and uses every core while it runs.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=${CRAZYFLOW_VENV:-target/crazyflow-venv}
SIZES=${SIZES:-1,50,200,1000}
if ! "$VENV/bin/python" -c 'import crazyflow' >/dev/null 2>&1; then
  echo "crazyflow-bench: installing crazyflow 0.4.0 into $VENV" >&2
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install -q "crazyflow==0.4.0"
fi

machine="$(nproc) CPUs, $(lscpu | sed -n 's/^Model name: *//p'), $(rustc --version)"
echo "machine: $machine"
echo "load average before: $(cut -d' ' -f1-3 /proc/loadavg)"
ours=$(SIM_BENCH_RTF_ONLY=1 SIM_BENCH_SIZES="$SIZES" cargo bench -q -p sim --bench firmware |
  grep -E '^(rtf|load)')
echo "$ours"
# crazyflow's warnings (MuJoCo spec prefixes) go to stderr, which stays visible for its errors.
# Run from the venv's folder: MuJoCo writes MUJOCO_LOG.TXT into the working directory.
bench_py="$PWD/scripts/crazyflow_bench.py"
theirs=$(cd "$VENV" && bin/python "$bench_py" --sizes "$SIZES" | grep '^crazyflow' || true)
echo "$theirs"
echo "load average after: $(cut -d' ' -f1-3 /proc/loadavg)"

python3 - "$ours" "$theirs" <<'PY'
import re, sys
ours, theirs = sys.argv[1], sys.argv[2]
sim = {}  # (n, threads) -> rtf
for m in re.finditer(r"rtf vehicles=(\d+) threads=(\d+) used=(\d+) wall_best=([\d.]+)x", ours):
    sim[(int(m[1]), int(m[2]))] = (float(m[4]), int(m[3]))
cf = {}  # n -> (rtf, mode)
for m in re.finditer(r"crazyflow vehicles=(\d+) mode=(\w+) chunk=(\d+) rtf=([\d.]+)", theirs):
    n, rtf, mode = int(m[1]), float(m[4]), f"{m[2]}, chunk {m[3]}"
    if n not in cf or rtf > cf[n][0]:
        cf[n] = (rtf, mode)
threads = sorted({t for (_, t) in sim})
head = " | ".join(f"sim, {t} thread(s)" for t in threads)
print(f"\n| vehicles | {head} | crazyflow best (mode) | sim best / crazyflow |")
print("|---" * (len(threads) + 3) + "|")
for n in sorted({n for (n, _) in sim}):
    cells = []
    for t in threads:
        r = sim.get((n, t))
        cells.append(f"{r[0]:.2f}x ({r[1]} in use)" if r else "")
    best = max((sim[(n, t)][0] for t in threads if (n, t) in sim), default=0.0)
    c = cf.get(n)
    cft = f"{c[0]:.2f}x ({c[1]})" if c else "not run"
    ratio = f"{best / c[0]:.2f}" if c else ""
    print(f"| {n} | " + " | ".join(cells) + f" | {cft} | {ratio} |")
PY
