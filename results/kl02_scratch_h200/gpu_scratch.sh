# Minutes to issue 7's target from scratch at today's defaults (confined_hier, 4096 envs,
# desired_kl 0.02) on one card: seeds $SEEDS, IT iterations each (checkpoints every 50), then
# checkpoints CKS of every finished run on the paper's 3000 trials. Called repeatedly on a warm
# machine: each call trains the next runs that fit in BUDGET seconds (judged from the last run's
# time), then benchmarks the finished runs not yet benchmarked if BENCH=1 and time is left.
set -u
export PYTHONPATH=/tmp/site:$PWD
R=/tmp/runs; start=$(date +%s); IT=${IT:-1000}; BUDGET=${BUDGET:-570}; SEEDS=${SEEDS:-"0 1 2"}
CKS=${CKS:-"500 600 700 800 900 999"}
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee -a $OUT/device.txt
est=${EST:-$(cat $R/last_run_s 2>/dev/null || echo 470)}   # a cold Warp cache adds ~190 s to the first
for seed in $SEEDS; do
  name=kl02_s$seed
  ls $R/confined_hier/*_$name/done >/dev/null 2>&1 && continue
  left=$(( BUDGET - ($(date +%s) - start) ))
  if [ $left -lt $(( est + 15 )) ]; then echo "stop: $name needs ~$est s, $left s left"; break; fi
  t0=$(date +%s)
  timeout --preserve-status -k 20 -s INT $(( left - 10 )) python train.py task=confined_hier num_envs=4096 \
    device=cuda log_root=$R run_name=$name seed=$seed max_iterations=$IT > /tmp/train_$name.log 2>&1
  rc=$?; t=$(( $(date +%s) - t0 )); echo $t > $R/last_run_s; est=$t
  d=$(ls -d $R/confined_hier/*_$name | head -1)
  echo "$name rc=$rc in $t s ($(tail -n 1 $d/progress.csv | cut -d, -f1,2,3,4))" | tee -a $OUT/device.txt
  grep -E "^\[train\] (task|done|stop|Ctrl)|Error|Traceback" /tmp/train_$name.log | tail -4
  cp $d/progress.csv $OUT/progress_$name.csv
  if [ $rc -eq 0 ]; then touch $d/done; else mv $d ${d}_cut; fi
done
if [ "${BENCH:-0}" = 1 ]; then
  ck=""; names=""
  for f in $R/confined_hier/*/done; do
    [ -e "$f" ] || continue; d=$(dirname $f); [ -e $d/benched ] && continue
    for i in $CKS; do [ -e $d/model_$i.pt ] && ck="$ck checkpoint=$d/model_$i.pt"; done
    names="$names ${d##*_}"; touch $d/benched
  done
  if [ -n "$ck" ]; then
    tag=$(echo $names | tr ' ' '_')
    timeout $(( BUDGET - ($(date +%s) - start) )) python benchmark.py $ck device=cuda \
      out=$OUT/bench_$tag.json > $OUT/bench_$tag.log 2>&1
    echo "benchmark of $names rc=$? at $(( $(date +%s) - start )) s"
    python - $OUT/bench_$tag.json <<'PY'
import json, sys
for r in json.load(open(sys.argv[1]))["results"]:
    lv = r["levels"]; ok = lv["easy"]["success_rate"] >= .98 and lv["medium"]["success_rate"] >= .70 \
        and lv["hard"]["success_rate"] >= .55
    print("/".join(r["checkpoint"].split("/")[-2:]), " ".join(f"{lv[k]['success_rate']:.3f}" for k in
          ("easy", "medium", "hard")), "TARGET" if ok else "")
PY
  fi
fi
for f in $OUT/progress_*.csv; do [ -e "$f" ] && echo "$(basename $f): $(tail -n 1 $f | cut -d, -f1,2,3,6)"; done
echo "call done at $(( $(date +%s) - start )) s"
