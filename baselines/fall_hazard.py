"""How likely each Figure 7 tracker is to drop the pole: every evaluation reference run under repeated noise.

A Figure 7 fall count runs each of the 20 references once, with one draw of the process and measurement noise,
so a reference on which a tracker falls one time in three shows up as 0 or 1 fall by the luck of that draw. This
script takes the trackers of a ``baselines/figure7.py`` run (the best-R LQ trackers, designed again from the
records' weights, and the learned ones, rebuilt from the policies in the records) and runs every one of them
``--repeats`` times on each reference, from the same start, the first time with the Figure 7 noise (so it
reproduces the record, which the script checks) and then with independent noise
(:func:`gptrack_ctrl.simulate.evaluate` with ``repeats``). Both kinds of Figure 7 reference are run: from rest
and with large initial steps. A fall is ``|theta| > pi/2``. The records of a ``baselines/other_plants.py`` run
(cart-poles one setting away from the paper's) are read the same way, each tracker on its own plant.

Outputs in ``--out`` (default ``FIGURE7/hazard``): ``hazard.jsonl`` (one record per tracker: every rollout's
cost and fall), ``hazard.md`` (per plant and Hr: the LQ tracker and each learned policy over its seeds, with the falls,
the references on which any run fell and the worst reference's fall rate) and ``hazard.png`` (the fall rate
of each reference).

    python baselines/fall_hazard.py --figure7 results/figure7_policies --repeats 10 --jobs 2
    python baselines/fall_hazard.py --figure7 results/figure7_policies --Hr 3 6 --repeats 50
    python baselines/fall_hazard.py --figure7 results/other_plants --jobs 2          # an other_plants.py run
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from arguments import positive_int
from figure7 import HORIZON_SECONDS, LQ_NAMES, learned_controller, load_records
from matplotlib.ticker import MaxNLocator
from other_plants import PLANTS, problem
from threadpoolctl import threadpool_limits

from gptrack_ctrl.lq import design_lq_tracker
from gptrack_ctrl.plots import _pyplot, save_figure
from gptrack_ctrl.simulate import evaluate
from gptrack_ctrl.sweep import make_executor, run_tasks

#: the Figure 7 references and their seeds relative to the run's ``eval_seed`` (as ``figure7._evaluate_both``)
KINDS = {"rest": 1, "steps": 2}


def tracker_record(record: dict) -> dict:
    """A ``figure7.py`` record as it is; an ``other_plants.py`` one with the tracker's name (``controller``),
    as a Figure 7 record has it."""
    if "plant" not in record:
        return record
    return {"controller": LQ_NAMES[0] if record["kind"] == "lq" else record["policy_kind"], **record}


def hazard_task(record: dict, repeats: int) -> dict:
    """Run one Figure 7 tracker (or an other-plants one, its record through :func:`tracker_record`) ``repeats``
    times on every evaluation reference of both kinds."""
    with threadpool_limits(1):
        t0 = time.perf_counter()
        plant, reference = problem(PLANTS[record.get("plant", "paper")])  # a Figure 7 record: the paper's
        kw = record["task"]["kwargs"]
        T = round(kw["seconds"] / plant.dt)
        if record["kind"] == "lq":
            c = plant.tracking_output
            horizon = record.get("horizon", round(HORIZON_SECONDS / plant.dt))  # other_plants.py: not recorded
            ctrl = design_lq_tracker(plant.linearize(), record["Hr"], Q=np.outer(c, c), R=record["R"],
                                     reference=reference, horizon=horizon, u_max=plant.u_max)
        else:
            ctrl = learned_controller(record)
        out = {"plant": record.get("plant"), "Hr": record["Hr"], "controller": record["controller"],
               "seed": record.get("seed"), "repeats": repeats}
        for kind, offset in KINDS.items():
            ref = reference if kind == "rest" else reference.stationary()
            table = evaluate({"c": ctrl}, plant, ref, kw["n_eval"], T, np.random.default_rng(kw["eval_seed"] + offset),
                             repeats=repeats)
            first = table.costs[0].reshape(-1, repeats)[:, 0]
            recorded = np.asarray(record["costs" if kind == "rest" else "stationary_costs"])
            out[kind] = {"costs": table.costs[0].tolist(), "fell": table.fell[0].tolist(),
                         "fall_rates": table.fall_rates[0].tolist(),
                         "reproduces_record": bool(np.allclose(first, recorded, rtol=0, atol=1e-12))}
        out["seconds"] = time.perf_counter() - t0
    return out


def _rates(group: list[dict], kind: str) -> np.ndarray:
    """Fall rate per reference [n_eval], pooled over the given trackers' runs (each has the same repeats)."""
    return np.mean([r[kind]["fall_rates"] for r in group], axis=0)


def _controllers(results: list[dict]) -> list[str]:
    """The trackers' names in table order: the LQ laws first, then the learned policies alphabetically."""
    found = {r["controller"] for r in results}
    return [n for n in LQ_NAMES if n in found] + sorted(found - set(LQ_NAMES))


def _cases(results: list[dict]) -> list[tuple[str | None, int]]:
    """The (plant, Hr) pairs in table order: plants as they first appear (``None``: Figure 7's), Hr ascending."""
    plants = list(dict.fromkeys(r.get("plant") for r in results))
    return sorted({(r.get("plant"), r["Hr"]) for r in results}, key=lambda c: (plants.index(c[0]), c[1]))


def _in_case(r: dict, case: tuple[str | None, int]) -> bool:
    return (r.get("plant"), r["Hr"]) == case


def summary(results: list[dict]) -> str:
    """Markdown: per (plant and) Hr, the LQ tracker and each learned policy (pooled over its seeds), both kinds
    of reference."""
    repeats = results[0]["repeats"]
    plants = any(r.get("plant") is not None for r in results)
    head = ["plant"] * plants + ["Hr", "controller", "seeds", "from rest: falls", "references with a fall",
                                 "worst reference", "mean cost", "large steps: falls", "references with a fall",
                                 "worst reference", "mean cost"]
    lines = [f"Each reference run {repeats} times (the Figure 7 noise first, then independent noise); falls are out "
             "of all runs, pooled over the seeds for a learned policy; the worst reference is its fall rate "
             "(no., counted from 0).", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for case in _cases(results):
        for name in _controllers([r for r in results if _in_case(r, case)]):
            group = sorted((r for r in results if _in_case(r, case) and r["controller"] == name),
                           key=lambda r: -1 if r["seed"] is None else r["seed"])
            seeds = ", ".join(str(r["seed"]) for r in group) if group[0]["seed"] is not None else "-"
            row = [str(case[0])] * plants + [str(case[1]), name, seeds]
            for kind in KINDS:
                fell = [r[kind]["fell"] for r in group]
                rates = _rates(group, kind)
                per_seed = " + ".join(str(int(np.sum(f))) for f in fell) if len(fell) > 1 else ""
                worst = int(np.argmax(rates))
                row += [f"{int(np.sum(fell))}/{int(np.size(fell))}" + (f" ({per_seed})" if per_seed else ""),
                        str(int(np.sum(rates > 0))), f"{rates[worst]:.2f} (no. {worst})" if rates[worst] else "-",
                        f"{np.mean([r[kind]['costs'] for r in group]):.4f}"]
            lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def plot(results: list[dict], path: Path) -> Path:
    """Fall rate per reference, one panel per (plant and) Hr and kind of reference: LQ beside each learned
    policy (seeds pooled)."""
    plt = _pyplot()
    repeats, cases = results[0]["repeats"], _cases(results)
    names = _controllers(results)
    fig, axes = plt.subplots(len(KINDS), len(cases), figsize=(2.6 * len(cases) + 1, 5.5), sharey=True,
                             squeeze=False)
    width = 0.8 / len(names)
    for col, case in enumerate(cases):
        for row, kind in enumerate(KINDS):
            ax = axes[row, col]
            for j, name in enumerate(names):
                group = [r for r in results if _in_case(r, case) and r["controller"] == name]
                if group:
                    rates = _rates(group, kind)
                    ax.bar(np.arange(rates.size) + (j - (len(names) - 1) / 2) * width, rates, width, label=name)
            where = f"{case[0]}, " if case[0] is not None else ""
            ax.set_title(f"{where}Hr = {case[1]}, {'from rest' if kind == 'rest' else 'large steps'}",
                         fontsize="small")
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.grid(alpha=0.3, axis="y")
        axes[-1, col].set_xlabel("reference no.", fontsize="small")
    for row in axes:
        row[0].set_ylabel("fall rate")
    axes[0, 0].legend(fontsize="x-small", loc="upper left")
    fig.suptitle(f"fall rate per reference over {repeats} noise draws", fontsize="medium")
    fig.tight_layout()
    return save_figure(fig, path)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--figure7", required=True,
                    help="output folder of a baselines/figure7.py or other_plants.py run (its records.jsonl)")
    ap.add_argument("--repeats", type=positive_int, default=10, help="runs per reference (10)")
    ap.add_argument("--Hr", type=positive_int, nargs="+", default=None, help="preview horizons (all in the records)")
    ap.add_argument("--policies", nargs="*", default=None, help="learned policies (all in the records)")
    ap.add_argument("--jobs", type=positive_int, default=2, help="local worker processes (2; 1 = in this process)")
    ap.add_argument("--out", default=None, help="output folder (FIGURE7/hazard)")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    records = [tracker_record(r) for r in load_records(Path(args.figure7) / "records.jsonl")
               if r["kind"] in ("lq", "learned")]
    records = [r for r in records if (args.Hr is None or r["Hr"] in args.Hr)
               and (r["kind"] == "lq" and r["controller"] == LQ_NAMES[0]
                    or r["kind"] == "learned" and (args.policies is None or r["controller"] in args.policies))]
    if without := [f"Hr {r['Hr']} seed {r['seed']}" for r in records if r["kind"] == "learned" and "policy" not in r]:
        ap.error(f"these learned records hold no policy (made before figure7.py kept it): {', '.join(without)}")
    if not records:
        ap.error(f"no LQ H=20 or learned records to run in {args.figure7}")
    out = Path(args.out or Path(args.figure7) / "hazard")
    out.mkdir(parents=True, exist_ok=True)
    print(f"{len(records)} trackers x {args.repeats} runs per reference", flush=True)
    tasks = [{"record": r, "repeats": args.repeats} for r in records]
    t0 = time.perf_counter()
    with make_executor(args.jobs) as ex:
        results = run_tasks(hazard_task, tasks, ex, desc="fall hazard")
    if stale := [f"{r['plant'] + ' ' if r['plant'] else ''}Hr {r['Hr']} {r['controller']} seed {r['seed']}"
                 for r in results
                 if not all(r[kind]["reproduces_record"] for kind in KINDS)]:
        print(f"warning: the first runs do not reproduce the records for {', '.join(stale)}", flush=True)
    (out / "hazard.jsonl").write_text("".join(json.dumps(r) + "\n" for r in results))
    text = summary(results)
    (out / "hazard.md").write_text(text + "\n")
    plot(results, out / "hazard.png")
    print(text)
    print(f"took {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
