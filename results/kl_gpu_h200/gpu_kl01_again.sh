# A second, uninterrupted draw at desired_kl 0.01 (seed 0, 983 iterations) on the same card, then
# its last checkpoint on the paper's 3000 trials.
set -u
export PYTHONPATH=/tmp/site:$PWD
R=/tmp/runs; N=kl0.01b_s0; start=$(date +%s)
( while sleep 20; do cp $R/confined_hier/*_$N/progress.csv $OUT/progress_$N.csv 2>/dev/null; done ) &
copier=$!
set -f
timeout --preserve-status -k 30 -s INT ${T:-340} python train.py task=confined_hier num_envs=4096 device=cuda log_root=$R \
  run_name=$N seed=0 max_iterations=983 > /tmp/train_$N.log 2>&1
echo "train rc=$? at $(( $(date +%s) - start )) s"
set +f; kill $copier
grep -E "^\[train\] (task|done|stop|Ctrl)|Error|Traceback" /tmp/train_$N.log | tail -4
r=$(ls -d $R/confined_hier/*_$N | head -1); cp $r/progress.csv $OUT/progress_$N.csv
python - $OUT/progress_$N.csv <<'PY'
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
timeout ${BT:-90} python benchmark.py checkpoint=$r device=cuda out=$OUT/bench_$N.json > $OUT/bench_$N.log 2>&1
echo "benchmark rc=$? at $(( $(date +%s) - start )) s"
grep -E "^\|" $OUT/bench_$N.log | head -9
