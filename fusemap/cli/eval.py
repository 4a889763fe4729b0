"""``fusemap eval``: OMQ of a results map against ground truth, from the command line.

    fusemap eval --results R.json --ground-truth G.json [--json]

``--json`` prints one JSON object with exactly the keys ``OMQ``, ``avg_pairwise``,
``avg_label``, ``avg_spatial``, ``avg_fp_quality``, ``TP``, ``FP``, ``FN``; without it a short
table. Several environments: repeat both options in matching order (``--results R1 --results
R2 --ground-truth G1 --ground-truth G2``); the scores are then BenchBot's mean over the
environments and the counts their sums.

Exit codes: 0 scored; 2 bad input (unreadable file, bad JSON, a malformed document), reported
as one line on stderr naming the file, the field and the object index. Never a traceback for
bad input.
"""

from __future__ import annotations

import argparse
import json
import sys

from fusemap.eval.formats import EvalInputError, load_ground_truth, load_results
from fusemap.eval.omq import align, combine, score_map

__all__ = ["register", "run"]

EXIT_OK = 0
EXIT_BAD_INPUT = 2


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``eval`` subcommand to a ``fusemap`` subparsers object."""
    p = subparsers.add_parser(
        "eval", help="score a results object map against ground truth (OMQ)",
        description="Score a BenchBot results object map against ground truth with OMQ "
                    "(Object Map Quality, as the RVSU challenge scores it).",
        epilog="Repeat --results and --ground-truth (in matching order) to score several "
               "environments; exit status 2 means malformed input.")
    p.add_argument("--results", action="append", required=True, metavar="R.json",
                   help="BenchBot object_map results (bare or wrapped)")
    p.add_argument("--ground-truth", action="append", required=True, metavar="G.json",
                   dest="ground_truth", help="BenchBot object_map_ground_truth")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object with the scores instead of a table")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Score the files named in ``args``; returns the exit code."""
    results_paths, gt_paths = list(args.results), list(args.ground_truth)
    if len(results_paths) != len(gt_paths):
        _error(f"{len(results_paths)} --results but {len(gt_paths)} --ground-truth; give one "
               "ground truth per results file, in the same order")
        return EXIT_BAD_INPUT
    per_env = []
    try:
        for r_path, g_path in zip(results_paths, gt_paths):
            gt = load_ground_truth(g_path)
            results = load_results(r_path)
            per_env.append(score_map(gt, align(results, gt)))
    except EvalInputError as e:
        _error(str(e))
        return EXIT_BAD_INPUT
    result = per_env[0] if len(per_env) == 1 else combine(per_env)

    if args.json:
        print(json.dumps(result.scores()))
    else:
        if len(per_env) > 1:
            for path, env in zip(results_paths, per_env):
                print(f"{path}:")
                print(_table(env, indent="  "))
            print("combined (mean over environments):")
        print(_table(result))
    return EXIT_OK


def _table(r, indent: str = "") -> str:
    rows = [("OMQ", f"{r.OMQ:.4f}"), ("avg_pairwise", f"{r.avg_pairwise:.4f}"),
            ("avg_label", f"{r.avg_label:.4f}"), ("avg_spatial", f"{r.avg_spatial:.4f}"),
            ("avg_fp_quality", f"{r.avg_fp_quality:.4f}"), ("TP / FP / FN", f"{r.TP} / {r.FP} / {r.FN}")]
    return "\n".join(f"{indent}{k:<15} {v}" for k, v in rows)


def _error(message: str) -> None:
    print("fusemap eval: error: " + " ".join(message.split()), file=sys.stderr)
