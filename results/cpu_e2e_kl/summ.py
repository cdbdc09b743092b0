"""The summary table of results/cpu_e2e_kl/ from the four curves and the benchmark JSONs:

    python results/cpu_e2e_kl/summ.py
"""
import csv, json, statistics
from pathlib import Path

D = Path(__file__).parent  # the folder this script and its inputs live in
RUNS = [("0", "0.01", "A", "kl01_s0"), ("0", "0.02", "B", "kl02_s0"), ("1", "0.01", "A1", "kl01_s1"), ("1", "0.02", "B1", "kl02_s1")]
def bench(name, arm):
    try: d = json.load(open(f"{D}/{name}.json"))
    except FileNotFoundError: return "–"
    r = [r for r in d["results"] if r["checkpoint"].split("/")[-2].endswith("cpu_e2e_kl" + arm)]
    if not r: return "–"
    lv = r[0]["levels"]["easy"]
    return f"{100*lv['success_rate']:.1f} ± {100*lv['success_rate_se']:.1f} ({lv['mean_progress_m']:.2f} m)"
print("| seed | KL target | goal distance at iteration 300 / 500 / last (m) | curriculum at 1.5 m after | "
      "learning rate (median, iterations 300-last) | policy std at 0 / 500 / last | training success at 500 / last | "
      "model_500, 300 easy × 1, mean actions (progress) | model_500, 100 × 1, sampled | "
      "model_699, 300 × 1, mean | model_699, 100 × 1, sampled |")
print("| --- " * 11 + "|")
for seed, kl, arm, tag in RUNS:
    try: c = list(csv.DictReader(open(f"{D}/progress_{tag}.csv")))
    except FileNotFoundError: continue
    gd = lambda i: float(c[i]["goal_distance"]); last = len(c) - 1
    first = next((float(r["env_steps"]) / 1e6 for r in c if float(r["goal_distance"]) >= 1.5), None)
    lr = statistics.median(float(r["learning_rate"]) for r in c[300:])
    std = lambda i: float(c[i]["policy_std"]); sr = lambda i: 100 * float(c[i]["success_rate"])
    cells = [seed, kl, f"{gd(300):.2f} / {gd(500):.2f} / {gd(last):.2f} (it {last})",
             f"{first:.1f} M steps" if first else "not reached", f"{lr:.1e}",
             f"{std(0):.2f} / {std(500):.2f} / {std(last):.2f}", f"{sr(500):.0f} / {sr(last):.0f} %",
             bench(f"bench_mean300_model500_s{seed}", arm), bench(f"bench_sample100_model500_s{seed}", arm),
             bench(f"bench_mean300_model699_s{seed}", arm), bench(f"bench_sample100_model699_s{seed}", arm)]
    print("| " + " | ".join(cells) + " |")
