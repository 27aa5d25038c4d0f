"""The paper's experiment matrix against MRPT's rbpf-slam: a thin driver of teamd.eval.harness.

    python benchmarks/paper.py [--quick] [--out DIR] [--docs] [--jobs N]

Prints the targets table (ratio, limit, met) and the wall time; the full tables and figures are
in DIR/RESULTS.md. ``--docs`` also copies RESULTS.md and its figures to docs/.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shlex
import sys
import time
from pathlib import Path

from teamd.eval.harness import EvalSettings, publish, run


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the CI subset (under 3 minutes)")
    ap.add_argument("--out", type=Path, default=None, help="results directory")
    ap.add_argument("--docs", action="store_true", help="copy RESULTS.md to docs/")
    ap.add_argument("--jobs", type=int, default=2, help="missions / rbpf-slam runs at once")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # inherited by the worker processes
    command = "python benchmarks/paper.py " + shlex.join(sys.argv[1:])
    kw = {"command": command, "jobs": args.jobs}
    if args.quick:
        s = EvalSettings.quick_subset(args.out or Path("teamd-eval-quick"), **kw)
    else:
        s = EvalSettings(out_dir=args.out or Path("teamd-eval"), **kw)
    t0 = time.monotonic()
    md = run(s)
    results = json.loads((s.out_dir / "results.json").read_text())
    for t in results["targets"]:
        ratio = "n/a" if t["ratio"] is None else f"{t['ratio']:.3g}"
        print(
            f"{t['target']:45s} {t['world']:9s} {t['mode']:10s} {ratio:>8s} <= {t['limit']:<5g} "
            f"{'-' if t['met'] is None else ('met' if t['met'] else 'NOT met')}"
        )
    print(f"wall {time.monotonic() - t0:.1f} s; results in {md}")
    busy = results.get("cpu_s", {})
    print(f"CPU of the jobs {busy.get('total', 0.0):.0f} s (missions, analysis, rbpf-slam)")
    if args.docs:
        print(f"published {publish(md, Path('docs'))}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
