#!/usr/bin/env bash
# The commands behind the measured figures (README, docs/results.md). Run from the repository root after
# `pip install -c constraints/measured-2026-12.txt ".[test]"` (the pinned environment: lock-step metrics
# are deterministic for a seed and a MuJoCo version). Outputs go to runs/final/ (git-ignored). Wall times
# depend on the machine; docs/results.md says which one produced each number. The evals run seeds 0-4
# (summary.json: each metric's mean and 95 % interval); single runs stay on seed 0.
set -euo pipefail
out=runs/final
mkdir -p "$out"
cat /proc/loadavg > "$out/loadavg_before.txt" 2>/dev/null || true

# Core (issue 2): planner overhead, the -y rolling run, six axes at 60 s
dexmpc bench planner --json "$out/bench.json"
dexmpc run rolling --axis -y --duration 120 --seed 0 --json "$out/rolling_-y_120s.json"
dexmpc eval --tasks rolling --duration 60 --seeds 0-4 --workers 2 --out "$out/eval_rolling_60s"

# Lock-step real-time factor (10 s, 2 rollout threads): each task's Table I config, then the
# defaults where they differ in cost (planner iterations per control step; flipping's K, horizon and shared noise)
dexmpc run rolling --duration 10 --seed 0 --nthread 2 --sigma 0.1 --plan-iterations 1 --json "$out/rtf_rolling_table1.json"
dexmpc run flipping --duration 10 --seed 0 --nthread 2 --samples 10 --sigma 0.2 --horizon 25 --plan-iterations 1 --noise-correlation 0 --json "$out/rtf_flipping_table1.json"
dexmpc run flipping_arm --duration 10 --seed 0 --nthread 2 --sigma 0.1 --horizon 25 --plan-iterations 1 --noise-correlation 0 --json "$out/rtf_flipping_arm_table1.json"
dexmpc run catching --duration 10 --seed 0 --nthread 2 --json "$out/rtf_catching.json"
dexmpc run rolling --duration 10 --seed 0 --nthread 2 --json "$out/rtf_rolling_defaults.json"
dexmpc run flipping_arm --duration 10 --seed 0 --nthread 2 --json "$out/rtf_flipping_arm_defaults.json"
dexmpc run flipping --duration 10 --seed 0 --nthread 2 --json "$out/rtf_flipping_defaults.json"

# All tasks, the paper's protocol (issue 3): 600 s each, 100 throws
dexmpc eval --duration 600 --seeds 0-4 --workers 2 --out "$out/eval_600s"

# Weight search (issue 4): the 121-point grid for rolling -y at 60 s per point, then TPE with 30
dexmpc search rolling --axis -y --strategy grid --duration 60 --workers 2 --out "$out/grid_rolling"
dexmpc search rolling --axis -y --strategy tpe --budget 30 --duration 60 --workers 2 --out "$out/tpe_rolling"

# Evolutionary adaptation without a VLM (issue 5)
dexmpc adapt rolling --provider offline --iterations 4 --run-seconds 30 --out "$out/adapt_offline"

cat /proc/loadavg > "$out/loadavg_after.txt" 2>/dev/null || true
