#!/usr/bin/env bash
# A `tp run --scans` frame as the runtime runs it against one earlier setting (BASELINE, a bench_run_frame.py
# flag: --spinning by default, or --no-read-ahead) or against an earlier checkout of the code (BASELINE_TREE, a
# `git worktree` folder whose tp_plugin is imported through PYTHONPATH, no flag), one process per (model,
# setting), the two alternating, two rounds (docs/benchmarks.md, "A `tp run --scans` frame after issue 24").
#   [BASELINE=--no-read-ahead | BASELINE_TREE=DIR] bash benchmarks/bench_run_frame_rounds.sh EXPORTS_DIR PRESET
#   DRIVE [extra args, e.g. --frames 8]
# EXPORTS_DIR holds MODEL-PRESET export folders (as bench_onnx_frames.py --exports); DRIVE a `tp data
# synthetic-drive` folder. One detector per process, as `tp run` runs: threads still spinning after one
# detector's frame would slow the next detector's in an interleaved run.
set -euo pipefail
if [ $# -lt 3 ]; then
  echo "usage: bash benchmarks/bench_run_frame_rounds.sh EXPORTS_DIR PRESET DRIVE [bench_run_frame.py args]" >&2
  exit 2
fi
exports=$1 preset=$2 drive=$3
shift 3
root=$(cd "$(dirname "$0")/.." && pwd)
python=${PYTHON:-$root/.venv/bin/python}
tree=${BASELINE_TREE:-}
if [ -n "$tree" ] && [ ! -d "$tree/tp_plugin" ]; then
  echo "BASELINE_TREE=$tree has no tp_plugin folder" >&2
  exit 2
fi
for round in 1 2; do
  for model in pointpillars mf_pointpillars timepillars; do
    for setting in "" "${BASELINE:---spinning}"; do
      if [ -n "$tree" ] && [ -n "$setting" ]; then
        echo "## round $round $model (the code of $tree)"
        PYTHONPATH=$tree "$python" "$root/benchmarks/bench_run_frame.py" "$exports/$model-$preset" --scans "$drive" \
          --score-thresholds 0.3 "$@" | grep "^| $model"
        continue
      fi
      echo "## round $round $model ${setting:-(the runtime as it is)}"
      "$python" "$root/benchmarks/bench_run_frame.py" "$exports/$model-$preset" --scans "$drive" \
        --score-thresholds 0.3 $setting "$@" | grep "^| $model"
    done
  done
done
