#!/usr/bin/env python3
"""Time against quality: satd trained under several time budgets and seeds, each model scored by
scikit-image on held-out frames against their clean twins, and every place where a larger budget
gave a worse model listed.

For each pass (validation layout, see scripts/score_validation.py), seed and budget this runs
    satd --set train.time_budget_s=B --set train.seed=S train drop/*.fits --out OUT/PASS/sS_bB/PASS/model
and scores it exactly as score_validation.py does (held-out PSNR, SSIM, in-mask PSNR, rotation
error against the truth). A pair of budgets B1 < B2 of one seed is a violation when the larger
budget's PSNR is lower by more than `--tolerance` dB or its rotation error is larger by more than
`--rotation-tolerance` degrees. Writes OUT/budget_curve.csv (one row per run) and prints a table
per pass and the violations.

Usage (from the repository root, with a venv holding numpy, scikit-image, astropy):
    cargo build --release
    python3 scripts/budget_curve.py --out /tmp/budgets PASS_DIR... [--budgets 6,12,24,60] [--seeds 1,2,3]
"""
import argparse
import csv
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from score_validation import ROOT, fmt, score_pass  # noqa: E402


def violations(rows, tolerance, rotation_tolerance):
    """(seed, smaller budget, larger budget, what got worse) for every pair of one seed's runs."""
    out = []
    for seed in sorted({r["seed"] for r in rows}):
        runs = sorted((r for r in rows if r["seed"] == seed), key=lambda r: r["budget_s"])
        for i, a in enumerate(runs):
            for b in runs[i + 1:]:
                worse = []
                if b["psnr"] < a["psnr"] - tolerance:
                    worse.append(f"PSNR {a['psnr']:.2f} -> {b['psnr']:.2f} dB")
                ra, rb = a["rotation_deg"], b["rotation_deg"]
                if ra is not None and rb is not None and rb > ra + rotation_tolerance:
                    worse.append(f"rotation {ra:.2f} -> {rb:.2f} deg")
                if worse:
                    out.append((seed, a["budget_s"], b["budget_s"], "; ".join(worse)))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("passes", nargs="+", help="pass folders in the validation layout")
    ap.add_argument("--out", required=True)
    ap.add_argument("--satd", default=os.path.join(ROOT, "target", "release", "satd"))
    ap.add_argument("--budgets", default="6,12,24,60", help="train.time_budget_s values, comma-separated")
    ap.add_argument("--seeds", default="1,2,3", help="train.seed values, comma-separated")
    ap.add_argument("--set", action="append", default=[], help="further satd --set override, repeatable")
    ap.add_argument("--tolerance", type=float, default=0.1, help="PSNR drop (dB) that counts as worse")
    ap.add_argument("--rotation-tolerance", type=float, default=0.1,
                    help="rotation error rise (degrees) that counts as worse")
    ap.add_argument("--reuse", action="store_true", help="rescore models already trained under OUT")
    args = ap.parse_args()
    budgets = [float(b) for b in args.budgets.split(",")]
    seeds = [int(s) for s in args.seeds.split(",")]
    os.makedirs(args.out, exist_ok=True)
    rows = []
    for p in args.passes:
        name = os.path.basename(os.path.normpath(p))
        for seed in seeds:
            for budget in budgets:
                work = os.path.join(args.out, name, f"s{seed}_b{budget:g}")
                sets = [*args.set, f"train.time_budget_s={budget:g}", f"train.seed={seed}"]
                r = score_pass(args.satd, p, work, sets, reuse=args.reuse)
                if r is None:
                    sys.exit(f"{name}: seed {seed}, budget {budget:g} s failed; see {work}")
                r.update(seed=seed, budget_s=budget)
                rows.append(r)
                print(f"{name} seed {seed} budget {budget:g} s: PSNR {r['psnr']:.2f} dB, SSIM {r['ssim']:.4f}, "
                      f"in mask {fmt(r['psnr_mask'], '%.2f')}, rotation {fmt(r['rotation_deg'], '%.2f')}°, "
                      f"satd train {r['train_s']:.1f} s", flush=True)
    keys = ["pass_name", "seed", "budget_s", "psnr", "ssim", "psnr_mask", "rotation_deg", "sweep_deg",
            "true_sweep_deg", "train_s", "train_wall_s", "steps", "stop"]
    with open(os.path.join(args.out, "budget_curve.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(keys)
        for r in rows:
            w.writerow([r[k] for k in keys])
    total = 0
    for name in dict.fromkeys(r["pass_name"] for r in rows):
        mine = [r for r in rows if r["pass_name"] == name]
        print(f"\n{name}: PSNR / SSIM / rotation by budget")
        print("| seed | " + " | ".join(f"{b:g} s" for b in budgets) + " |")
        print("|---|" + "---|" * len(budgets))
        for seed in seeds:
            cells = []
            for b in budgets:
                r = next(x for x in mine if x["seed"] == seed and x["budget_s"] == b)
                cells.append(f"{r['psnr']:.2f} / {r['ssim']:.3f} / {fmt(r['rotation_deg'], '%.2f')}°")
            print(f"| {seed} | " + " | ".join(cells) + " |")
        bad = violations(mine, args.tolerance, args.rotation_tolerance)
        total += len(bad)
        for seed, a, b, what in bad:
            print(f"  not monotonic: seed {seed}, {a:g} s -> {b:g} s: {what}")
    print(f"\n{total} pairs where a larger budget gave a worse model "
          f"(PSNR tolerance {args.tolerance} dB, rotation {args.rotation_tolerance}°)")


if __name__ == "__main__":
    main()
