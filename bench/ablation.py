"""The paper's ablation at a scale this machine affords: full method vs PPG only vs PPG + PMR
vs PPG + aux, the same env-step budget, >= 2 seeds each, on the hard gaps of 3 and 5 blocks.

    .venv/bin/python bench/ablation.py --steps 300000 --seeds 0,1      # runs, then plots
    .venv/bin/python bench/ablation.py --plot-only                     # re-plot existing runs

Each run is a `cell train` in runs/ablation-<variant>-s<seed> (resumable: an interrupted
sweep continues where it stopped); the curves go to docs/ablation.png, the table to
docs/ablation.md (final evaluation success on the hard gaps, per N).
"""
import argparse
import csv
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
VARIANTS = {"full": [], "ppg": ["--pmr", "none", "--no-aux"], "ppg+pmr": ["--no-aux"], "ppg+aux": ["--pmr", "none"]}


def run(variant, seed, steps, envs):
    name = f"ablation-{variant}-s{seed}"
    ck = ROOT / "runs" / name / "checkpoint" / "trainer.pt"
    base = [sys.executable, "-m", "cell.cli", "train", "--quiet"]
    args = (["--resume", name, "--steps", str(steps)] if ck.exists() else
            ["--run", name, "--steps", str(steps), "--blocks-choices", "3,5", "--gap-hard", "--seed", str(seed),
             "--envs", str(envs), "--eval-every", "5", "--eval-episodes", "32", *VARIANTS[variant]])
    subprocess.run(base + args, check=True, cwd=ROOT)


def rows(name):
    path = ROOT / "runs" / name / "scalars.csv"
    if not path.exists():
        return []
    with open(path) as f:
        return list(csv.DictReader(f))


def plot(seeds):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5), sharey=True)
    table = ["| variant | seeds | env steps | eval N=3 (hard) | eval N=5 (hard) | training episodes N=3 | N=5 |",
             "|---|---|---|---|---|---|---|"]
    for v in VARIANTS:
        finals, train = {3: [], 5: []}, {3: [], 5: []}
        steps = 0
        for s in seeds:
            every = rows(f"ablation-{v}-s{s}")
            r = [x for x in every if x.get("eval_hard_3")]
            if not r:
                continue
            for n in (3, 5):      # success of the training episodes (hard gaps, restarts included), last 10 it.
                last = [float(x[f"success_{n}"]) for x in every[-10:] if x.get(f"success_{n}")]
                train[n].append(sum(last) / max(len(last), 1))
            steps = max(steps, int(float(r[-1]["env_steps"])))
            for ax, n in zip(axes, (3, 5)):
                ax.plot([float(x["env_steps"]) / 1e6 for x in r], [float(x[f"eval_hard_{n}"]) for x in r],
                        label=f"{v} s{s}", color=f"C{list(VARIANTS).index(v)}", alpha=0.5 + 0.5 * (s == seeds[0]))
                finals[n].append(sum(float(x[f"eval_hard_{n}"]) for x in r[-3:]) / len(r[-3:]))
        if finals[3]:
            table.append(f"| {v} | {len(finals[3])} | {steps} | "
                         + " | ".join(f"{sum(finals[n]) / len(finals[n]):.3f} ({', '.join(f'{x:.2f}' for x in finals[n])})"
                                      for n in (3, 5)) + " | "
                         + " | ".join(f"{sum(train[n]) / len(train[n]):.3f}" for n in (3, 5)) + " |")
    for ax, n in zip(axes, (3, 5)):
        ax.set_title(f"N = {n}, hard gaps: evaluation success")
        ax.set_xlabel("env steps (millions)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(ROOT / "docs" / "ablation.png", dpi=90)
    (ROOT / "docs" / "ablation.md").write_text(
        "# Ablation (bench/ablation.py)\n\nEvaluation success at the end of the budget (argmax, no restarts, "
        "hard gap range; 32 episodes per N every 5 iterations, the mean of the last 3 evaluations), "
        "mean over seeds.\n\n" + "\n".join(table) + "\n\n![curves](ablation.png)\n")
    print("\n".join(table))


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=300_000)
    p.add_argument("--seeds", default="0,1")
    p.add_argument("--envs", type=int, default=32)
    p.add_argument("--plot-only", action="store_true")
    a = p.parse_args()
    seeds = [int(s) for s in a.seeds.split(",")]
    if not a.plot_only:
        for s in seeds:
            for v in VARIANTS:
                run(v, s, a.steps, a.envs)
    plot(seeds)


if __name__ == "__main__":
    main()
