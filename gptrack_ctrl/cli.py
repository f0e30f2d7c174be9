"""The ``gptrack-ctrl`` command: learned GP tracker beside the best LQ tracker.

``gptrack-ctrl compare`` (the main job) learns a tracker with the paper's interaction budget, tunes the
best-R LQ tracker, evaluates both (and the zero input) on the same sampled references, prints the Markdown
table, and writes a PNG with one tracking trajectory of each and the learning curve.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__
from .compilation_cache import enable_compilation_cache
from .lq import tune_lq_tracker
from .plants import CartPole, DoubleCartPole, Plant
from .reference import LinearReference, cart_position_map
from .regulator import POLICIES, SelfTuningRegulator
from .simulate import ZeroController, evaluate


def paper_problem(name: str) -> tuple[Plant, LinearReference, int | None]:
    """The paper's plant and reference class by name, and the forced ``Hr`` if any.

    ``"cartpole"``: first-order reference ``a = 0.98`` with stationary std ``l`` moving the cart.
    ``"double"``: sinusoid of 0.8 rad/s with amplitude ``~ N(0, l^2)``; preview ``[position, rate]``
    (``p = 2``), so ``Hr = 1``.
    """
    if name == "cartpole":
        plant = CartPole()
        return plant, LinearReference.first_order(0.98, plant.l, cart_position_map(plant.n)), None
    if name == "double":
        plant = DoubleCartPole()
        return plant, LinearReference.sinusoid(0.8, plant.dt, plant.l1, cart_position_map(plant.n, 2)), 1
    raise ValueError(f"unknown plant {name!r}: choose 'cartpole' or 'double'")


def compare(args: argparse.Namespace) -> int:
    """Run the learned-vs-LQ comparison and write its outputs to ``args.out``."""
    from .plots import _pyplot, plot_learning_curve, plot_tracking, save_figure

    plant, reference, forced_Hr = paper_problem(args.plant)
    Hr = forced_Hr or args.Hr
    if forced_Hr and args.Hr != forced_Hr:
        print(f"note: the {args.plant} sinusoid preview is [position, rate]; using Hr = {forced_Hr}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    say = (lambda *a: None) if args.quiet else print
    t0 = time.perf_counter()

    stc = learner(args, plant, reference, Hr)
    say(f"learning a {stc.policy_kind} tracker on {type(plant).__name__} (Hr = {Hr}, seed {args.seed}) ...")
    stc.fit(iterations=args.iterations, rng=np.random.default_rng(args.seed))
    learned = stc.controller
    t_learn = time.perf_counter() - t0
    say(stc.history_table())

    say("tuning the best-R LQ tracker ...")
    T = round(args.seconds / plant.dt)
    lq, sweep = tune_lq_tracker(plant, reference, Hr, horizon=stc.H, n_trajectories=args.n_eval, T=T,
                                rng=np.random.default_rng(args.seed + 1000))
    say(f"best R = {sweep.best_R:.3g}")

    controllers = {f"learned {stc.policy_kind}": learned, f"LQ (R={sweep.best_R:.2g}, H={stc.H})": lq,
                   "zero input": ZeroController(plant.m, Hr)}
    table = evaluate(controllers, plant, reference, args.n_eval, T, np.random.default_rng(args.seed + 2000),
                     keep_trajectories=True, progress=not args.quiet)
    print(f"\n{type(plant).__name__}, Hr = {Hr}: average stage cost over {args.n_eval} references of "
          f"{args.seconds:g} s (learned after {sum(t.T for t in stc.rollouts) * plant.dt:.0f} s of interaction)\n")
    print(table.to_markdown())

    plt = _pyplot()
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(13, 4.5))
    plot_tracking({name: trajs[0] for name, trajs in table.trajectories.items() if "zero" not in name},
                  plant, ax1, S=reference.S)
    ax1.set_title(f"{type(plant).__name__}: one reference, Hr = {Hr}")
    plot_learning_curve(stc.history, ax2, baseline=float(table.mean[1]))
    ax2.set_title("learning curve")
    png = save_figure(fig, out / f"compare_{args.plant}_Hr{Hr}_seed{args.seed}.png")
    learned.save(out / "learned_tracker.npz")
    lq.save(out / "lq_tracker.npz")
    summary = {"plant": args.plant, "Hr": Hr, "seed": args.seed, "names": table.names,
               "mean": table.mean.tolist(), "stderr": table.stderr.tolist(), "falls": table.falls.tolist(),
               "best_R": sweep.best_R,
               "history": stc.history_dicts(), "fit_seconds": t_learn,
               "total_seconds": time.perf_counter() - t0}
    (out / "compare.json").write_text(json.dumps(strict_json(summary), indent=2, allow_nan=False))
    say(f"\nwrote {png}, {out / 'compare.json'} and the two controllers; "
        f"learning took {t_learn:.0f} s, everything {time.perf_counter() - t0:.0f} s")
    return 0


def learner(args: argparse.Namespace, plant: Plant, reference: LinearReference, Hr: int) -> SelfTuningRegulator:
    """The self-tuning regulator of the comparison: the learner's default policy for the plant unless ``--policy``."""
    return SelfTuningRegulator(plant, reference, Hr, policy=args.policy, progress=not args.quiet)


def strict_json(value: Any) -> Any:
    """``value`` with every non-finite float replaced by ``None`` (strict JSON has no NaN or Infinity)."""
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _bounded(kind: type, minimum: float, strict: bool = False) -> Any:
    """An argparse ``type`` that parses ``kind`` and requires ``>= minimum`` (``> minimum`` when strict)."""
    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a{'n int' if kind is int else ' number'}") from None
        if not math.isfinite(value) or value < minimum or (strict and value == minimum):
            raise argparse.ArgumentTypeError(f"must be {'>' if strict else '>='} {minimum:g}, got {text}")
        return value

    parse.__name__ = kind.__name__
    return parse


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Help with the defaults shown (a ``None`` default is described by the help text) and the description kept
    as written."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        return action.help if action.default is None else super()._get_help_string(action)


DESCRIPTION = """Reference tracking with preview: a learned GP tracker beside the best LQ tracker.

gptrack-ctrl compare (the main job) learns a tracker with the paper's interaction budget, tunes the
best-R LQ tracker on the true plant, evaluates both (and the zero input) on the same sampled references,
prints the Markdown table, and writes a PNG, the two controllers and compare.json."""


def build_parser() -> argparse.ArgumentParser:
    """Argument parser of the ``gptrack-ctrl`` command; every value is checked here, before any work."""
    parser = argparse.ArgumentParser(prog="gptrack-ctrl", description=DESCRIPTION, formatter_class=_HelpFormatter)
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command")
    cmp_ = sub.add_parser("compare", help="learned GP tracker vs the best LQ tracker (the main job)",
                          description=DESCRIPTION, formatter_class=_HelpFormatter)
    cmp_.add_argument("--plant", choices=("cartpole", "double"), default="cartpole",
                      help="the paper's single or double cart-pole and its reference")
    cmp_.add_argument("--Hr", type=_bounded(int, 1), default=3, help="preview samples (the double cart-pole uses 1)")
    cmp_.add_argument("--policy", choices=POLICIES, default=None,
                      help="learned policy (default: nested-saturated on the cartpole; on the double "
                           "saturated-quadratic, the LQ law designed on the GP model; saturated*: clipped at u_max "
                           "like the LQ tracker, nested-*: with an inner bound on the cart's part of the law, "
                           "linear/quadratic: the paper's sine)")
    cmp_.add_argument("--seed", type=_bounded(int, 0), default=0, help="seed of the learner and the evaluation")
    cmp_.add_argument("--iterations", type=_bounded(int, 0), default=None,
                      help="learning iterations after the random inputs (default: the learner's, 8 on the "
                           "cartpole, 18 on the double)")
    cmp_.add_argument("--n-eval", type=_bounded(int, 1), default=20, help="evaluation references")
    cmp_.add_argument("--seconds", type=_bounded(float, 0.0, strict=True), default=30.0,
                      help="length of each evaluation reference in s")
    cmp_.add_argument("--out", default="gptrack_out", help="output folder")
    cmp_.add_argument("--quiet", action="store_true", help="no progress output, only the table")
    cmp_.add_argument("--no-compile-cache", action="store_true",
                      help="do not use JAX's persistent compilation cache (default: on, in "
                           "$GPTRACK_CTRL_CACHE, else $XDG_CACHE_HOME/gptrack_ctrl/jax, else "
                           "~/.cache/gptrack_ctrl/jax)")
    cmp_.set_defaults(func=compare)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``gptrack-ctrl`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        parser.error(f"--out {args.out} exists and is not a folder")
    if round(args.seconds / paper_problem(args.plant)[0].dt) < 1:
        parser.error(f"--seconds {args.seconds:g} is shorter than one sample period")
    if not args.no_compile_cache:
        enable_compilation_cache()
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
