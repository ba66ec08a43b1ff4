"""Summarise a `mocha train` run's metrics.jsonl for docs/TRAINING.md: loss by step window and validations.

Usage: ``python tools/summarise_training.py runs/zoo/mvs_tiny_synth [--window 25]``; prints Markdown.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("run", help="the run's out_dir (holds metrics.jsonl)")
    ap.add_argument("--window", type=int, default=25, help="steps per loss row")
    a = ap.parse_args()
    train, val = [], []
    with open(os.path.join(a.run, "metrics.jsonl")) as f:
        for line in f:
            rec = json.loads(line)
            (val if "val" in rec else train).append(rec)
    print("| steps | mean loss | mean grad norm | lr at end |\n|---|---|---|---|")
    for start in range(0, len(train), a.window):
        chunk = train[start:start + a.window]
        print(f"| {chunk[0]['step']}-{chunk[-1]['step']} | {statistics.mean(r['loss'] for r in chunk):.4g} | "
              f"{statistics.mean(r['grad_norm'] for r in chunk):.3g} | {chunk[-1]['lr']:.2e} |")
    if val:
        keys = [k for k in val[0]["val"] if k != "n_valid"]
        print(f"\n| step | {' | '.join(keys)} | val s |\n|---|{'---|' * (len(keys) + 1)}")
        for r in val:
            cells = " | ".join(f"{r['val'][k]:.4g}" for k in keys)
            print(f"| {r['step']} | {cells} | {r.get('val_s', float('nan')):.1f} |")


if __name__ == "__main__":
    main()
