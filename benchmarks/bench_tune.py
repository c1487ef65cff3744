"""The default gain design against the targets of issue 14 (printed, never asserted).

    python benchmarks/bench_tune.py [--structures estimate predicted ...] [--warm]

Every controller structure is tuned by `ragnar tune --controller NAME` exactly as the command
runs it, one process each (compile included: a fresh persistent compilation cache per run
unless --warm), with its wall time and peak memory (the child's max RSS; targets 3 min and
4 GiB for the default). Then, from each run's tune.json, the held-out check (>= 96 new poses
x the delays and midpoints x 4 axes, the spec's load, the deployed chain: quantised, with the
file's velocity filter): worst |OS - OS*| (target <= 2 pp), divergences (target 0), and with
the actual delay off by +- delay_mismatch_s (target <= 3 pp); worst and mean per axis,
quantised with ideal sensors beside it; the stiffness (kp) each costs; and the report's gains
under today's controller on the same held-out set.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from design.spec import TuneSpec  # noqa: E402  (runs nothing: the tunes are child processes)
from ragnar_jax.controller import STRUCTURES  # noqa: E402

DEFAULT = TuneSpec().controller


def verdict(value, target) -> str:
    return f"(target {target:g}: {'met' if value <= target else 'MISSED'})"


def run_tune(structure: str, out: Path, cache: str | None) -> tuple:
    """`ragnar tune --controller structure` in a child process: (wall s, max RSS GiB, rc)."""
    env = dict(os.environ)
    if cache is not None:
        env["RAGNAR_CACHE_DIR"] = cache
    cmd = [str(Path(sys.executable).with_name("ragnar")), "tune", "--controller", structure,
           "--out", str(out)]
    t0 = time.perf_counter()
    with open(out.with_suffix(".log"), "w") as log:
        proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    return wall, usage.ru_maxrss / 2**20, os.waitstatus_to_exitcode(status)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="out/bench_tune")
    ap.add_argument("--structures", nargs="*", default=list(STRUCTURES), choices=STRUCTURES)
    ap.add_argument("--warm", action="store_true",
                    help="use the user's compilation cache (default: a fresh one per run)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    order = sorted(args.structures, key=lambda s: (s != DEFAULT, STRUCTURES.index(s)))
    print(f"{os.cpu_count()} CPU core(s); compilation cache: "
          f"{'warm (the user cache)' if args.warm else 'cold (fresh per run)'}", flush=True)
    rows = []
    for s in order:
        with tempfile.TemporaryDirectory() as cache:
            wall, rss, rc = run_tune(s, out / s, None if args.warm else cache)
        if rc != 0:
            print(f"{s}: ragnar tune failed (exit {rc}); see {out / s}.log")
            continue
        summary = json.loads((out / s / "tune.json").read_text())
        rows.append((s, wall, rss, summary))

    print(f"\n== per controller structure (quantised = the deployed chain; mismatch = actual delay "
          f"+- 5 ms, quantised; worst / mean |OS - OS*| over the held-out runs)")
    for s, wall, rss, summ in rows:
        r = {row["gains"]: row for row in summ["rows"]}
        q, i = r["tuned"], r["tuned, ideal"]
        mm = next(v for k, v in r.items() if k.startswith("tuned, +-"))
        tag = " (default)" if s == DEFAULT else (" (today's structure)" if s == "estimate" else "")
        print(f"\n{s}{tag}: kp = {q['kp']}, zeta = {q['zeta']}; {summ['heldout_scenarios']} "
              f"held-out runs, {summ['train_scenarios']} training runs, "
              f"{len(summ['history'])} steps")
        print(f"  tune wall {wall:.0f} s {verdict(wall, 180)}, peak memory {rss:.2f} GiB "
              f"{verdict(rss, 4)}")
        print(f"  quantised worst {q['worst_pp']:6.2f} pp {verdict(q['worst_pp'], 2)}, mean "
              f"{q['mean_pp']:5.2f} pp, divergences {q['divergences']} {verdict(q['divergences'], 0)}")
        print(f"  ideal     worst {i['worst_pp']:6.2f} pp, mean {i['mean_pp']:5.2f} pp, "
              f"divergences {i['divergences']}")
        print(f"  mismatch  worst {mm['worst_pp']:6.2f} pp {verdict(mm['worst_pp'], 3)}, mean "
              f"{mm['mean_pp']:5.2f} pp, divergences {mm['divergences']}")
        pa = summ["per_axis"]
        for ax in pa["tuned"]:
            a, b, c = pa["tuned"][ax], pa["tuned, ideal"][ax], pa["tuned, delay mismatch"][ax]
            print(f"  {ax:>3}: quantised worst {100 * a['p100']:6.2f} / mean {100 * a['mean']:5.2f} "
                  f"pp (div {a['divergences']}), ideal {100 * b['p100']:6.2f} / "
                  f"{100 * b['mean']:5.2f} pp (div {b['divergences']}), mismatch "
                  f"{100 * c['p100']:6.2f} / {100 * c['mean']:5.2f} pp (div {c['divergences']})")
        print(f"  smallest load that holds 2 pp (quantised): {summ['smallest_load']}")
        rep = r["report"]
        print(f"  the report's gains, today's controller, same held-out runs (quantised): worst "
              f"{rep['worst_pp']:.2f} pp, mean {rep['mean_pp']:.2f} pp, divergences "
              f"{rep['divergences']}", flush=True)


if __name__ == "__main__":
    main()
