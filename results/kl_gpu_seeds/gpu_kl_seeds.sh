# PPO's KL target on the GPU recipe over three more seeds: confined_hier task defaults at
# num_envs=4096, desired_kl 0.02 against 0.01, seeds 1-3, IT iterations each (default 640), one
# card. Called repeatedly on a warm machine: each call runs the next runs of the queue that fit
# in BUDGET seconds (default 570), judged from the last run's time, and sends back the progress
# curves of the runs it finished. Runs already done (/tmp/runs/*_<name>/done) are skipped.
set -u
export PYTHONPATH=/tmp/site:$PWD
R=/tmp/runs; start=$(date +%s); IT=${IT:-640}; BUDGET=${BUDGET:-570}
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee -a $OUT/device.txt
est=${EST:-$(cat $R/last_run_s 2>/dev/null || echo 420)}   # a cold Warp cache adds ~190 s to the first
for name in kl0.02_s1 kl0.01_s1 kl0.02_s2 kl0.01_s2 kl0.02_s3 kl0.01_s3; do
  ls $R/confined_hier/*_$name/done >/dev/null 2>&1 && continue
  left=$(( BUDGET - ($(date +%s) - start) ))
  if [ $left -lt $(( est + 15 )) ]; then echo "stop: $name needs ~$est s, $left s left"; break; fi
  kl=${name#kl}; kl=${kl%_s*}; seed=${name##*_s}
  t0=$(date +%s)
  timeout --preserve-status -k 20 -s INT $(( left - 10 )) python train.py task=confined_hier num_envs=4096 \
    device=cuda log_root=$R run_name=$name seed=$seed max_iterations=$IT train.algorithm.desired_kl=$kl \
    > /tmp/train_$name.log 2>&1
  rc=$?; t=$(( $(date +%s) - t0 )); echo $t > $R/last_run_s; est=$t
  d=$(ls -d $R/confined_hier/*_$name | head -1)
  echo "$name rc=$rc in $t s ($(tail -n 1 $d/progress.csv | cut -d, -f1,2,3,4))" | tee -a $OUT/device.txt
  grep -E "Error|Traceback" /tmp/train_$name.log | tail -3
  cp $d/progress.csv $OUT/progress_$name.csv
  if [ $rc -eq 0 ]; then touch $d/done; else mv $d ${d}_cut; fi
done
if [ "${BENCH:-0}" = 1 ]; then
  ck=""; for d in $R/confined_hier/*/done; do ck="$ck checkpoint=$(dirname $d)"; done
  timeout $(( BUDGET - ($(date +%s) - start) )) python benchmark.py $ck device=cuda \
    out=$OUT/bench_kl_seeds.json > $OUT/bench_kl_seeds.log 2>&1
  echo "benchmark rc=$? at $(( $(date +%s) - start )) s"; grep -E "^\|" $OUT/bench_kl_seeds.log | head -12
fi
for f in $OUT/progress_*.csv; do [ -e "$f" ] && echo "$(basename $f): $(tail -n 1 $f | cut -d, -f1,2,6)"; done
echo "call done at $(( $(date +%s) - start )) s"
