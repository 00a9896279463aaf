#!/usr/bin/env python3
"""Appends the mean balanced accuracy over the later steps (from step FROM on, default: the
last quarter) of every `voxmix series score` JSON in OUT_DIR to OUT_DIR/README.md.
Usage: tools/series-summary.py OUT_DIR [FROM]"""
import glob, json, os, sys

out = sys.argv[1]
rows = []
for p in sorted(glob.glob(os.path.join(out, "*.json"))):
    j = json.load(open(p))
    if j.get("format") != "voxmix-series-score":
        continue
    steps = j["steps"]
    first = int(sys.argv[2]) if len(sys.argv) > 2 else steps[-1]["step"] - (len(steps) // 4) + 1
    late = [s for s in steps if s["step"] >= first]
    means = []
    for q, name in enumerate(j["models"]):
        v = [s["balanced_accuracy"][q] for s in late if s["balanced_accuracy"][q] is not None]
        means.append(f"{name} {sum(v) / len(v):.4f}" if v else f"{name} –")
    rows.append(f"| {os.path.basename(p)[:-5]} | {first}…{steps[-1]['step']} | " + " · ".join(means) + " |")
with open(os.path.join(out, "README.md"), "a") as f:
    f.write("\n## Later steps: mean balanced accuracy\n\n| table | steps | means |\n|---|---|---|\n")
    f.write("\n".join(rows) + "\n")
print("\n".join(rows))
