"""``octservo demo``: the paper's trials (TABLE II) in simulation, a table per method and
strategy, exit status 1 unless every trial converged within 3x its tolerance of the truth."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from server.devices.sim.realism import REALISMS

if TYPE_CHECKING:
    from server.bench.demo import Trial, TrialResult
    from server.cli.subparsers import Subparsers
    from server.servo.params import Method
    from server.servo.strategy import Strategy

METHODS: tuple[Method, ...] = ("pca", "pca+icp")
STRATEGIES: tuple[Strategy, ...] = ("paper", "fast")


def parse_trials(spec: str) -> list[int] | str:
    """A built-in set's name (``paper``, ``changed``) or test numbers of the trials file."""
    from server.data import TRIAL_SETS

    if spec in TRIAL_SETS:
        return spec
    try:
        return [int(x) for x in spec.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--trials takes {' or '.join(map(repr, TRIAL_SETS))} or test numbers like "
            f"1,2,10, not {spec!r}"
        ) from None


def add_demo(sub: Subparsers, presets: list[str]) -> None:
    d = sub.add_parser("demo", help="run the paper's trials (TABLE II) in simulation")
    _add_trial_sets(d)
    _add_random_runs(d)
    _add_settings(d, presets)
    d.add_argument("--json", default=None, metavar="PATH")
    d.set_defaults(func=run_demo_command)


def _add_trial_sets(d: argparse.ArgumentParser) -> None:
    """``--trials`` and ``--trials-file``: which trials of a file run."""
    d.add_argument(
        "--trials",
        type=parse_trials,
        default="paper",
        help="'paper' (TABLE II, all), 'changed' (samples that changed since their reference,"
        " server/data/changed.json), 'offset' (put back partly outside the field of view,"
        " server/data/offset.json), 'turned' (put back turned 25-35° about z: a person"
        " re-places it as the job's remedy says, server/data/turned.json), 'artefacts' (fixed"
        " lines, covers, the mirror, motion, alone and combined, server/data/artefacts.json),"
        " 'shapes' (tissue slabs and biopsy cores, put back within reach or turned over end to"
        " end, server/data/shapes.json), 'combined' (cut, shrunk, flattened and eroded at once,"
        " server/data/combined.json), 'sites' (deformed, shrunk and cut samples with a marked"
        " site, judged by the TRE there, server/data/sites.json) or test numbers of the trials"
        " file: 1,2,10",
    )
    d.add_argument("--trials-file", default=None, help="a file of table2.json's schema")


def _add_random_runs(d: argparse.ArgumentParser) -> None:
    """The random runs instead of a file's trials, and their draws' seed."""
    d.add_argument(
        "--random-artefacts",
        type=int,
        default=None,
        metavar="N",
        help="instead of --trials: N random put-backs within reach of the paper's samples,"
        " each session with random artefacts (fixed lines, a cover, the mirror, motion;"
        " issue 21's soak), drawn from --seed",
    )
    d.add_argument(
        "--random-putbacks",
        type=int,
        default=None,
        metavar="N",
        help="instead of --trials: N random put-backs within the robot's reach (up to 3 mm,"
        " 10° of tilt, 25° about z; the reference anywhere in the central field) over the"
        " --shapes in turn, drawn from --seed, with the share within 10 µm / 0.1° per shape"
        " and every failure's reason (issue 24's domain run)",
    )
    d.add_argument(
        "--shapes",
        type=lambda v: [s.strip() for s in v.split(",") if s.strip()],
        default=None,
        metavar="NAMES",
        help="with --random-putbacks: the procedural shapes, comma-separated (default: fly,"
        " ant, branch and the slabs and cores: slab, square-slab, round-slab, core,"
        " standing-core)",
    )
    d.add_argument(
        "--turned",
        action="store_true",
        help="with --random-putbacks: put back turned 25-35° about z instead (beyond reach"
        " for most: the simulated operator re-places it as the job's remedy says, twice at"
        " most)",
    )
    d.add_argument("--seed", type=int, default=0, help="the random draws' seed (default 0)")


def _add_settings(d: argparse.ArgumentParser, presets: list[str]) -> None:
    """How each trial runs: the method, the grid, the calibration's error, the tolerances,
    the simulated scanner, the strategy and the site's weighting."""
    d.add_argument("--method", choices=[*METHODS, "both"], default="pca+icp")
    d.add_argument("--preset", choices=presets, default="half")
    d.add_argument("--calib-error-deg", type=float, default=1.0)
    d.add_argument("--calib-error-mm", type=float, default=0.2)
    d.add_argument(
        "--tol-t-mm", type=float, default=None, help="|t| tolerance (default: the method's)"
    )
    d.add_argument(
        "--tol-r-deg", type=float, default=None, help="|θu| tolerance (default: the method's)"
    )
    d.add_argument(
        "--realism",
        choices=list(REALISMS),
        default="rig",
        help="the simulated scanner: rig (the default, the hardest: lateral PSF, speckle,"
        " focus gate, saturation, session levels, vibration and drift) or ideal (the first"
        " model)",
    )
    d.add_argument(
        "--strategy",
        choices=[*STRATEGIES, "both"],
        default="paper",
        help="paper: its law and gains, a full scan every iteration; fast: coarse scans while"
        " far, dead-beat steps, a verdict from full scans (both: one after the other)",
    )
    d.add_argument(
        "--site-weighting",
        choices=["on", "off"],
        default="on",
        help="for trials with a marked site: weight the registration to it (on, the default)"
        " or only report its TRE (off)",
    )


def _chosen_trials(args: argparse.Namespace) -> list[Trial] | str:
    """The trials ``--trials`` and ``--trials-file`` name; or why not, in one sentence."""
    from server.bench.demo import load_trials

    if args.random_putbacks is not None:
        return _random_putbacks(args)
    if (args.shapes or args.turned) and args.random_putbacks is None:
        return "--shapes and --turned go with --random-putbacks N"
    if args.random_artefacts is not None:
        from server.bench.artefact_soak import random_artefact_trials

        if args.random_artefacts < 1 or args.trials_file:
            return "--random-artefacts takes a count of 1 or more, and no --trials-file"
        return random_artefact_trials(args.random_artefacts, seed=args.seed)
    builtin = args.trials if isinstance(args.trials, str) else "paper"
    if args.trials_file and builtin != "paper":
        return (
            f"--trials {builtin} is a built-in set; with --trials-file give "
            "test numbers (or leave --trials out)"
        )
    try:
        trials = load_trials(args.trials_file, builtin=builtin)
    except ValueError as exc:
        return str(exc)
    wanted = None if isinstance(args.trials, str) else args.trials
    if wanted is None:
        return trials
    known = {t.test for t in trials}
    missing = sorted(set(wanted) - known)
    if missing:
        return f"no trial {missing} in the file (it has {sorted(known)})"
    return [t for t in trials if t.test in wanted]


def _random_putbacks(args: argparse.Namespace) -> list[Trial] | str:
    from server.bench.putbacks import DOMAIN_SHAPES, TURNED, Reach, random_putback_trials

    if args.random_putbacks < 1 or args.trials_file or args.random_artefacts is not None:
        return (
            "--random-putbacks takes a count of 1 or more, and no --trials-file or"
            " --random-artefacts"
        )
    try:
        return random_putback_trials(
            args.random_putbacks,
            seed=args.seed,
            shapes=args.shapes or DOMAIN_SHAPES,
            reach=TURNED if args.turned else Reach(),
        )
    except ValueError as exc:
        return str(exc)


def _progress(r: TrialResult) -> None:
    print(
        f"  test {r.test:2d} {r.method:8s} {r.state:9s} {r.iterations:3d} it"
        f" {r.wall_s:6.1f} s compute {r.rig_time_s:6.1f} s rig"
        f" ({r.strategy})",
        file=sys.stderr,
        flush=True,
    )


def run_demo_command(args: argparse.Namespace) -> int:
    from server.bench.demo import run_demo, write_json
    from server.devices.sim.rig import CalibrationError

    trials = _chosen_trials(args)
    if isinstance(trials, str):
        print(f"octservo demo: {trials}", file=sys.stderr)
        return 2
    # "both" is each of them, in their order; else the one argparse's choices let through.
    methods = [m for m in METHODS if args.method in (m, "both")]
    strategies = [s for s in STRATEGIES if args.strategy in (s, "both")]
    docs = {
        strategy: run_demo(
            trials=trials,
            methods=methods,
            preset=args.preset,
            calibration_error=CalibrationError(args.calib_error_deg, args.calib_error_mm, seed=7),
            base_dir=Path(args.trials_file).parent if args.trials_file else None,
            progress=_progress,
            tol_t_mm=args.tol_t_mm,
            tol_r_deg=args.tol_r_deg,
            realism=args.realism,
            strategy=strategy,
            site_weighting=args.site_weighting == "on",
        )
        for strategy in strategies
    }
    _print_tables(docs, methods=methods, preset=args.preset, realism=args.realism)
    if args.random_putbacks is not None:
        _add_domain_summaries(docs)
    doc = (
        docs[strategies[0]]
        if len(strategies) == 1
        else {"preset": args.preset, "realism": args.realism, "strategies": docs}
    )
    if args.json:
        write_json(args.json, doc)
    all_converged = all(  # a converged beyond 3x its tolerance of the truth is a failure
        m["summary"]["converged_within_3x_tolerance"] == m["summary"]["trials"]
        for one in docs.values()
        for m in one["methods"].values()
    )
    return 0 if all_converged else 1


def _add_domain_summaries(docs: dict[Strategy, dict[str, Any]]) -> None:
    """Each method's domain summary, printed and kept in its JSON (``domain``)."""
    from server.bench.domain import domain_summary, format_domain

    for strategy, one in docs.items():
        for method, m in one["methods"].items():
            m["domain"] = domain_summary(m["trials"])
            print(f"\n== domain run: method {method}, strategy {strategy} ==")
            print(format_domain(m["domain"]))
        if "summary" in one:  # the flat form of a single method
            one["domain"] = next(iter(one["methods"].values()))["domain"]


def _print_tables(
    docs: dict[Strategy, dict[str, Any]], *, methods: list[Method], preset: str, realism: str
) -> None:
    for strategy, one in docs.items():
        for method in methods:
            print(
                f"\n== method {method}, strategy {strategy}, preset {preset}, realism {realism} =="
            )
            print(one["methods"][method]["table"])
