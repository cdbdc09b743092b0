# Continue today's desired_kl 0.01 draw (stopped at iteration 462) to iteration 982, the KL
# 0.02 draw's length, then both final checkpoints on the paper's 3000 trials.
set -u
export PYTHONPATH=/tmp/site:$PWD
R=/tmp/runs; start=$(date +%s)
c01=$(ls -d $R/confined_hier/*_kl0.01_s0 | head -1)
set -f
timeout --preserve-status -k 30 -s INT ${T:-300} python train.py task=confined_hier num_envs=4096 device=cuda log_root=$R \
  run_name=kl0.01r_s0 seed=0 resume=$c01 max_iterations=520 > /tmp/train_r.log 2>&1
echo "resume rc=$? at $(( $(date +%s) - start )) s"
set +f
grep -E "^\[train\] (task|done|stop|Ctrl|resum)|Error|Traceback" /tmp/train_r.log | tail -5
r=$(ls -d $R/confined_hier/*_kl0.01r_s0 | head -1); cp $r/progress.csv $OUT/progress_kl0.01r_s0.csv
c02=$(ls -d $R/confined_hier/*_kl0.02_s0 | head -1)
timeout ${BT:-110} python benchmark.py checkpoint=$c02 checkpoint=$r device=cuda out=$OUT/bench_kl_resumed.json > $OUT/bench_kl_resumed.log 2>&1
echo "benchmark rc=$? at $(( $(date +%s) - start )) s"
grep -E "^\|" $OUT/bench_kl_resumed.log | head -10
python - $OUT/progress_kl0.01r_s0.csv <<'PY'
import csv, sys
import numpy as np
from dexloco.metrics import trailing_mean
rows = list(csv.DictReader(open(sys.argv[1])))
smooth = trailing_mean(np.array([float(r["success_rate"]) for r in rows]), 20)
for th in (0.1, 0.5, 0.9):
    hit = np.flatnonzero(smooth >= th)
    r = rows[hit[0]] if len(hit) else None
    print(f"{th:.0%}:", f"it {r['iteration']} {float(r['env_steps'])/1e6:.1f}M {float(r['wall_s']):.0f}s" if r else "-")
print("rows", len(rows), "last it", rows[-1]["iteration"], "smoothed", round(float(smooth[-1]), 3))
PY
