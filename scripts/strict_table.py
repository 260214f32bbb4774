#!/usr/bin/env python
"""Issue 10's comparison table from one or more results folders (or results.json files).

Per task, severity and stage: success, decisive (env-rate) force-violation failures, episodes that
trip the 1 kHz verdict, timeouts, median env steps to success; then the adaptor/baseline ratio of
median steps over the seeds where both stages succeed, and the sums the issue's criteria use.

    .venv/bin/python scripts/strict_table.py runs/a [runs/b ...] [--seeds 100-109] [--tasks T4,T6]

Episodes of the same (task, severity, stage, seed) in a later folder replace earlier ones, so an
adaptor-only rerun can be laid over a run that holds both stages.
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path


def _load(paths: list[str]) -> dict[tuple, dict]:
    episodes: dict[tuple, dict] = {}
    for p in paths:
        base = Path(p)
        files = [base] if base.is_file() else sorted(base.glob("**/results.json"))
        if not files:
            sys.exit(f"strict_table: no results.json under {p}")
        for f in files:
            doc = json.loads(f.read_text())
            for r in doc["episodes"]:
                sev = r.get("severity", doc["meta"].get("severity"))  # eval writes it per episode
                if not isinstance(sev, (int, float)):
                    sys.exit(f"strict_table: {f}: an episode without a severity")
                episodes[(r["task"], float(sev), r["stage"], r["seed"])] = r
    return episodes


def main(argv: list[str]) -> int:
    seeds = tasks = None
    if "--seeds" in argv:
        i = argv.index("--seeds")
        lo, hi = (int(x) for x in argv[i + 1].split("-"))
        seeds, argv = range(lo, hi + 1), argv[:i] + argv[i + 2 :]
    if "--tasks" in argv:
        i = argv.index("--tasks")
        tasks, argv = set(argv[i + 1].split(",")), argv[:i] + argv[i + 2 :]
    if not argv:
        print(__doc__)
        return 2
    eps = {
        k: r
        for k, r in _load(argv).items()
        if (seeds is None or k[3] in seeds) and (tasks is None or k[0] in tasks)
    }
    keys = sorted({(t, s) for t, s, _, _ in eps})
    cols = ["task", "sev", "stage", "n", "success", "env-rate FV", "1 kHz trips", "timeouts"]
    print("| " + " | ".join([*cols, "median steps", "steps ratio"]) + " |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    tot: dict[tuple, int] = {}
    for task, sev in keys:
        both = {}
        for stage in ("baseline", "adaptor"):
            rs = [r for (t, s, st, _), r in eps.items() if t == task and s == sev and st == stage]
            if not rs:
                continue
            both[stage] = {r["seed"]: r for r in rs}
            succ = [r["steps"] for r in rs if r["outcome"] == "success"]
            n_fv = sum(r["outcome"] == "force_violation" for r in rs)
            n_1k = sum(bool(r["force_violation_physics"]) for r in rs)
            n_to = sum(r["outcome"] == "timeout" for r in rs)
            for k, v in (("succ", len(succ)), ("fv", n_fv), ("1k", n_1k), ("n", len(rs))):
                tot[(sev, stage, k)] = tot.get((sev, stage, k), 0) + v
            ratio = ""
            if stage == "adaptor" and "baseline" in both:
                common = [
                    s
                    for s, r in both["adaptor"].items()
                    if r["outcome"] == "success" and both["baseline"].get(s, {}).get("outcome") == "success"
                ]
                if common:
                    a = statistics.median(both["adaptor"][s]["steps"] for s in common)
                    b = statistics.median(both["baseline"][s]["steps"] for s in common)
                    ratio = f"{a / b:.2f} ({len(common)} seeds)"
            med = f"{statistics.median(succ):.0f}" if succ else "-"
            cells = [task, f"{sev:g}", stage, len(rs), len(succ), n_fv, n_1k, n_to, med, ratio]
            print("| " + " | ".join(str(c) for c in cells) + " |")
    print()
    for sev in sorted({s for s, _, _ in tot}):
        b = {k: tot.get((sev, "baseline", k), 0) for k in ("succ", "fv", "1k", "n")}
        a = {k: tot.get((sev, "adaptor", k), 0) for k in ("succ", "fv", "1k", "n")}
        print(
            f"severity {sev:g}: success baseline {b['succ']}/{b['n']}, adaptor {a['succ']}/{a['n']}; "
            f"env-rate FV {b['fv']} -> {a['fv']}; 1 kHz trips {b['1k']} -> {a['1k']}"
            + (f" ({100 * a['1k'] / b['1k']:.0f} % of the baseline's)" if b["1k"] else "")
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
