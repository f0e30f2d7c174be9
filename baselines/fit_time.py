"""Wall time of one full ``SelfTuningRegulator.fit`` on the cart-pole, at the paper's budget.

Fits the default learner (``SelfTuningRegulator(plant, reference, Hr).fit(rng=seed)``: 30 s of interaction,
8 iterations) for every preview length and seed, one after the other in this process, with JAX's persistent
compilation cache on as in ``gptrack-ctrl compare``. The first fit of each preview length includes whatever
compilation the cache did not hold; the order is Hr-major, so the second seed of a shape reuses its programs.
Per fit it reports the wall time, the CPU time of all the process's threads, the time in GP training and in
the policy search, and the policy's parameters' hash, which must not change with ``--search-workers``.
Writes ``OUT/fit_time.md`` (printed) and ``OUT/fit_time.json``.

    python baselines/fit_time.py                                  # Hr 1 4 7 x seeds 0 1, default learner
    python baselines/fit_time.py --search-workers 1 --out results/fit_time_serial   # searches one after the other
    python baselines/fit_time.py --Hr 4 --seeds 0 --iterations 1 --learner-options '{"opt_maxiter": 5}' \
        --out /tmp/fit_time                                       # smoke test
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np
from arguments import nonnegative_int, positive_int
from figure7 import check_learner, learner_options

from gptrack_ctrl.cli import paper_problem
from gptrack_ctrl.compilation_cache import enable_compilation_cache
from gptrack_ctrl.regulator import POLICIES, SelfTuningRegulator


def fit_once(Hr: int, seed: int, iterations: int, search_workers: int | None, policy: str | None,
             options: dict) -> dict:
    """One fit (``SelfTuningRegulator(..., **options)``): its times (s), its policy's parameter hash and its
    learning history."""
    plant, reference, _ = paper_problem("cartpole")
    stc = SelfTuningRegulator(plant, reference, Hr, policy=policy, search_workers=search_workers, progress=False,
                              **options)
    cpu = time.process_time()
    stc.fit(iterations, rng=seed)
    cpu = time.process_time() - cpu
    params = np.ascontiguousarray(stc.controller.policy.params, dtype=np.float64)
    return {"Hr": Hr, "seed": seed, "policy": stc.policy_kind, "fit_s": stc.fit_seconds, "cpu_s": cpu,
            "gp_s": sum(h.gp_seconds for h in stc.history), "search_s": sum(h.policy_seconds for h in stc.history),
            "params_sha1": hashlib.sha1(params.tobytes()).hexdigest()[:12], "history": stc.history_dicts()}


def table(records: list[dict]) -> str:
    """Markdown: one row per fit, then the median and maximum fit time."""
    rows = ["| Hr | seed | fit s | CPU s | GP s | search s | parameters |", "|---|---|---|---|---|---|---|"]
    rows += [f"| {r['Hr']} | {r['seed']} | {r['fit_s']:.1f} | {r['cpu_s']:.1f} | {r['gp_s']:.1f} | "
             f"{r['search_s']:.1f} | `{r['params_sha1']}` |" for r in records]
    fits = np.array([r["fit_s"] for r in records])
    rows.append(f"\nmedian fit {np.median(fits):.1f} s, max {fits.max():.1f} s over {fits.size} fits")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--Hr", type=positive_int, nargs="+", default=[1, 4, 7], help="preview lengths (1 4 7)")
    ap.add_argument("--seeds", type=nonnegative_int, nargs="+", default=[0, 1], help="fit seeds (0 1)")
    ap.add_argument("--iterations", type=nonnegative_int, default=8, help="learning iterations (8, the paper's)")
    ap.add_argument("--policy", default=None, choices=POLICIES, help="policy kind (the plant's default)")
    ap.add_argument("--search-workers", type=positive_int, default=None,
                    help="threads for the policy searches of an iteration (default: one per search, up to the CPUs)")
    ap.add_argument("--learner-options", default="{}",
                    help="JSON object of further SelfTuningRegulator keywords (none: the default learner)")
    ap.add_argument("--out", type=Path, default=Path("results/fit_time"))
    args = ap.parse_args(argv)
    options = learner_options(ap, args.learner_options, ("policy", "progress", "search_workers"))
    check_learner(ap, "cartpole", [args.policy], options, min(args.Hr))
    enable_compilation_cache()
    args.out.mkdir(parents=True, exist_ok=True)
    command = shlex.join(["python", "baselines/fit_time.py", *(sys.argv[1:] if argv is None else argv)])
    records: list[dict] = []

    def write() -> str:  # after every fit, so that an interrupted run keeps the fits it finished
        text = (f"# Fit time: `{command}`\n\nsearch workers: {args.search_workers or 'default'}; "
                f"learner options: {json.dumps(options)}\n\n" + table(records))
        (args.out / "fit_time.md").write_text(text + "\n")
        (args.out / "fit_time.json").write_text(json.dumps({"args": {**vars(args), "out": str(args.out)},
                                                            "records": records}, indent=1))
        return text

    for Hr in args.Hr:
        for seed in args.seeds:
            records.append(fit_once(Hr, seed, args.iterations, args.search_workers, args.policy, options))
            r = records[-1]
            print(f"Hr={Hr} seed={seed}: fit {r['fit_s']:.1f} s (CPU {r['cpu_s']:.1f} s)", flush=True)
            text = write()
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
