# Issue 7's GPU recipe (task defaults: 4096 envs, the paper's mix, 512-256-128, 5 epochs), one
# draw at PPO's KL target 0.02 and one at the default 0.01, back to back on the same card, then
# both final checkpoints on the paper's 3000 trials. Env: SEED (default 0), T (train seconds, 200).
set -u
export PYTHONPATH=/tmp/site:$PWD
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee -a $OUT/device.txt
R=/tmp/runs; S=${SEED:-0}; T=${T:-200}
start=$(date +%s)
for K in ${KS:-0.02 0.01}; do
  N=kl${K}_s$S
  ( while sleep 20; do cp $R/confined_hier/*$N/progress.csv $OUT/progress_$N.csv 2>/dev/null; done ) &
  copier=$!
  set -f
  timeout --preserve-status -k 30 -s INT $T python train.py task=confined_hier num_envs=4096 device=cuda log_root=$R \
    run_name=$N seed=$S max_iterations=1500 train.algorithm.desired_kl=$K > /tmp/train_$N.log 2>&1
  echo "train $N rc=$? at $(( $(date +%s) - start )) s" | tee -a $OUT/device.txt
  set +f
  kill $copier
  cp $R/confined_hier/*$N/progress.csv $OUT/progress_$N.csv
  grep -E "^\[train\] (task|done|stop|Ctrl)|Error|Traceback" /tmp/train_$N.log | tail -4 | tee $OUT/train_${N}_lines.log
done
c02=$(ls -d $R/confined_hier/*kl0.02_s$S); c01=$(ls -d $R/confined_hier/*kl0.01_s$S)
timeout ${BT:-120} python benchmark.py checkpoint=$c02 checkpoint=$c01 device=cuda out=$OUT/bench_kl_s$S.json > $OUT/bench_kl_s$S.log 2>&1
echo "benchmark rc=$? at $(( $(date +%s) - start )) s"
tail -22 $OUT/bench_kl_s$S.log | head -16
python - $OUT/progress_kl0.02_s$S.csv $OUT/progress_kl0.01_s$S.csv <<'PY'
import csv, sys
import numpy as np
from dexloco.metrics import trailing_mean
for path in sys.argv[1:]:
    rows = list(csv.DictReader(open(path)))
    smooth = trailing_mean(np.array([float(r["success_rate"]) for r in rows]), 20)
    out = []
    for th in (0.1, 0.5, 0.9):
        hit = np.flatnonzero(smooth >= th)
        r = rows[hit[0]] if len(hit) else None
        out.append(f"{th:.0%}: " + (f"it {r['iteration']} {float(r['env_steps'])/1e6:.1f}M {float(r['wall_s']):.0f}s" if r else "-"))
    print(path.split("/")[-1], " | ".join(out), "| last it", rows[-1]["iteration"], "smoothed", round(float(smooth[-1]), 3))
PY
