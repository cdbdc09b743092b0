# A resume with every env in step against one with init_at_random_ep_len (the default since the
# seventy-sixth session), both from the same checkpoint on the same card.
# PHASE=train: a fresh confined_hier draw at desired_kl 0.02 (task defaults otherwise, seed 0),
#   Ctrl-C after T seconds (default 470) or at 700 iterations.
# PHASE=resume: that run's last checkpoint resumed twice for RI iterations (default 300, about
#   seven 20 s episode lengths), init_at_random_ep_len=false then true, then the three checkpoints
#   on the paper's 3000 trials.
set -u
export PYTHONPATH=/tmp/site:$PWD
R=/tmp/runs; start=$(date +%s)
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee -a $OUT/device.txt
if [ "${PHASE}" = train ]; then
  ( while sleep 20; do cp $R/confined_hier/*_base_s0/progress.csv $OUT/progress_base.csv 2>/dev/null; done ) &
  copier=$!
  set -f
  timeout --preserve-status -k 30 -s INT ${T:-470} python train.py task=confined_hier device=cuda log_root=$R \
    run_name=base_s0 seed=0 max_iterations=700 train.algorithm.desired_kl=0.02 > /tmp/train_base.log 2>&1
  echo "train rc=$? at $(( $(date +%s) - start )) s" | tee -a $OUT/device.txt
  set +f
  kill $copier
  cp $R/confined_hier/*_base_s0/progress.csv $OUT/progress_base.csv
  grep -E "^\[train\] (task|done|stop|Ctrl)|Error|Traceback" /tmp/train_base.log | tail -4
  exit 0
fi
base=$(ls -d $R/confined_hier/*_base_s0 | head -1)
for A in false true; do
  N=ages_$A
  set -f
  timeout --preserve-status -k 30 -s INT ${TR:-200} python train.py task=confined_hier device=cuda log_root=$R \
    run_name=$N resume=$base max_iterations=${RI:-300} init_at_random_ep_len=$A > /tmp/train_$N.log 2>&1
  echo "resume $N rc=$? at $(( $(date +%s) - start )) s" | tee -a $OUT/device.txt
  set +f
  cp $R/confined_hier/*_$N/progress.csv $OUT/progress_$N.csv
  grep -E "^\[train\] (resumed|init_at|done|stop|Ctrl)|Error|Traceback" /tmp/train_$N.log | tail -4
done
timeout ${BT:-150} python benchmark.py checkpoint=$base checkpoint=$(ls -d $R/confined_hier/*_ages_false) \
  checkpoint=$(ls -d $R/confined_hier/*_ages_true) device=cuda out=$OUT/bench_resume_ab.json > $OUT/bench_resume_ab.log 2>&1
echo "benchmark rc=$? at $(( $(date +%s) - start )) s"
grep -E "^\|" $OUT/bench_resume_ab.log | head -12
for A in false true; do tail -n +2 $OUT/progress_ages_$A.csv | awk -F, -v a=$A '{print a, $0}' | tail -3; done
