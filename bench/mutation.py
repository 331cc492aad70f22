"""Mutation testing: plant small bugs in the core modules, one at a time, and see whether the tests catch them.

A home-made tool rather than mutmut or cosmic-ray: both need their own
configuration, a runner-specific test command and (cosmic-ray) a session
database, and neither lets a mutant run only the test files that exercise its
module. Here each module maps to a few test files (``TEST_MAP``), a mutant is
written over the module file (always restored from a backup, also on errors
and Ctrl-C) and those files run with ``python -m pytest -x -q -p no:cacheprovider``
under a per-mutant timeout. A failing run (or a timeout) kills the mutant.

Mutant kinds, all found with ``ast`` and applied as source-span replacements:

    compare   swap a comparison (< <=, > >=, == !=, is / is not, in / not in)
    number    an integer constant n -> n + 1, a float constant c -> 0.0 (0.0 -> 1.0)
    boolean   ``not x`` -> ``x``, ``and`` <-> ``or``, an ``if``/``while`` test negated
    arith     swap an arithmetic operator (+ -, * /, // /, % *, ** *)
    slice     drop a slice bound, reverse a slice step, an integer index i -> i + 1
    return    ``return value`` -> ``return None``
    condition an ``if`` test -> ``True`` (the condition dropped)
    keyword   a keyword argument's value -> ``None`` (e.g. ``layers=config.layers``)

Docstrings, annotations and f-string parts are not mutated. Reviewed
equivalent mutants (no behaviour can tell them apart) are listed in
``bench/mutation_equivalent.txt`` by their stable id and do not count.

    python bench/mutation.py [--modules sensor,assembly] [--max-mutants 40] [--seed 0]
                             [--timeout-factor 3] [--list]

Measured on a shared 2-core machine (one mutant at a time): 4-10 s a mutant for the
core modules (their mapped tests take 6-22 s unmutated; -x stops at the first
failure), so 25 mutants of a module take 2-4 minutes.

Run it from a copy of the tree if you keep working in the checkout meanwhile:
it rewrites module files while it runs. Prints per-module kill rates and the
surviving mutants. Not part of CI (it runs the tests once per mutant).
"""
from __future__ import annotations

import argparse
import ast
import copy
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
EQUIVALENT_FILE = Path(__file__).with_name("mutation_equivalent.txt")

TEST_MAP: dict[str, tuple[str, list[str]]] = {
    "sensor": ("rangekit/sensor.py", ["tests/test_sensor.py", "tests/test_assembly.py", "tests/test_behaviour_checks.py"]),
    "assembly": ("rangekit/assembly.py", ["tests/test_assembly.py", "tests/test_behaviour_checks.py"]),
    "targets": ("rangekit/targets.py", ["tests/test_targets.py", "tests/test_behaviour_checks.py"]),
    "box_search": ("rangekit/box_search.py", ["tests/test_targets.py", "tests/test_behaviour_checks.py"]),
    "augment": ("rangekit/augment.py", ["tests/test_augment.py", "tests/test_behaviour_checks.py"]),
    "writer": ("rangekit/shards/writer.py", ["tests/test_shards.py", "tests/test_behaviour_checks.py"]),
    "codec": ("rangekit/shards/codec.py", ["tests/test_shards.py", "tests/test_shard_hardening.py"]),
    "dataset": ("rangekit/shards/dataset.py", ["tests/test_shards.py", "tests/test_shard_hardening.py",
                                               "tests/test_behaviour_checks.py"]),
    "kitti": ("rangekit/io/kitti.py", ["tests/test_kitti.py", "tests/test_kitti_hardening.py",
                                       "tests/test_behaviour_checks.py"]),
    "kitti_adapter": ("rangekit/datasets/kitti.py", ["tests/test_convert.py", "tests/test_adapters.py",
                                                     "tests/test_quality.py", "tests/test_convert_trust.py",
                                                     "tests/test_viz.py", "tests/test_behaviour_checks.py"]),
    "convert": ("rangekit/convert/pipeline.py", ["tests/test_convert.py", "tests/test_convert_trust.py",
                                                 "tests/test_quality.py", "tests/test_behaviour_checks.py"]),
    "quality": ("rangekit/quality.py", ["tests/test_quality.py", "tests/test_convert_trust.py"]),
    "fingerprints": ("rangekit/fingerprints.py", ["tests/test_convert_trust.py"]),
    "waymo_frame": ("rangekit/io/waymo/frame.py", ["tests/test_waymo_records.py", "tests/test_waymo_handbuilt.py",
                                                   "tests/test_waymo_hardening.py"]),
    "waymo_images": ("rangekit/io/waymo/images.py", ["tests/test_waymo_records.py", "tests/test_waymo_handbuilt.py",
                                                     "tests/test_waymo_hardening.py"]),
    "decode": ("rangekit/decode.py", ["tests/test_decode.py", "tests/test_review_decode.py"]),
    "box_iou": ("rangekit/box_iou.py", ["tests/test_box_iou.py", "tests/test_metrics_kitti.py",
                                        "tests/test_metrics_waymo.py", "tests/test_mut_box_iou.py"]),
    "metrics_kitti": ("rangekit/metrics/kitti.py", ["tests/test_metrics_kitti.py", "tests/test_review_metrics.py",
                                                    "tests/test_metrics_predictions.py",
                                                    "tests/test_mut_metrics.py"]),
    "kitti_greedy": ("rangekit/metrics/kitti_greedy.py", ["tests/test_metrics_kitti.py",
                                                          "tests/test_review_metrics.py",
                                                          "tests/test_mut_metrics.py"]),
    "kitti_labels": ("rangekit/metrics/kitti_labels.py", ["tests/test_metrics_predictions.py",
                                                          "tests/test_mut_metrics.py"]),
    "metrics_arrays": ("rangekit/metrics/arrays.py", ["tests/test_metrics_waymo.py", "tests/test_metrics_kitti.py",
                                                     "tests/test_mut_metrics.py"]),
    "matching": ("rangekit/metrics/matching.py", ["tests/test_metrics_waymo.py", "tests/test_review_metrics.py",
                                                  "tests/test_mut_metrics.py"]),
    "pairs": ("rangekit/metrics/pairs.py", ["tests/test_metrics_kitti.py", "tests/test_metrics_waymo.py",
                                            "tests/test_review_metrics.py", "tests/test_mut_metrics.py"]),
    "predictions": ("rangekit/metrics/predictions.py", ["tests/test_metrics_predictions.py",
                                                        "tests/test_mut_metrics.py"]),
    "metrics_waymo": ("rangekit/metrics/waymo.py", ["tests/test_metrics_waymo.py", "tests/test_review_metrics.py",
                                                    "tests/test_metrics_predictions.py",
                                                    "tests/test_mut_metrics.py"]),
    "waymo_ap": ("rangekit/metrics/waymo_ap.py", ["tests/test_metrics_waymo.py", "tests/test_review_metrics.py",
                                                  "tests/test_mut_metrics.py"]),
    "waymo_config": ("rangekit/metrics/waymo_config.py", ["tests/test_metrics_waymo.py",
                                                          "tests/test_review_metrics.py",
                                                          "tests/test_mut_metrics.py"]),
    "waymo_match": ("rangekit/metrics/waymo_match.py", ["tests/test_metrics_waymo.py", "tests/test_review_metrics.py",
                                                        "tests/test_mut_metrics.py"]),
    "points": ("rangekit/io/points.py", ["tests/test_points_inputs.py", "tests/test_ring_columns.py",
                                         "tests/test_mut_points.py"]),
    "pointcloud2": ("rangekit/io/pointcloud2.py", ["tests/test_rosbag.py", "tests/test_rosbag_hardening.py",
                                                   "tests/test_mut_rosbag.py"]),
    "rosbag": ("rangekit/io/rosbag.py", ["tests/test_rosbag.py", "tests/test_rosbag_hardening.py",
                                         "tests/test_mut_rosbag.py"]),
    "ring_fit": ("rangekit/calibration/ring_fit.py", ["tests/test_ring_columns.py", "tests/test_mut_ring_fit.py"]),
    "point_source": ("rangekit/datasets/point_source.py", ["tests/test_ring_columns.py",
                                                           "tests/test_points_inputs.py", "tests/test_rosbag.py",
                                                           "tests/test_mut_points.py"]),
    "multi_image": ("rangekit/multi_image.py", ["tests/test_waymo_lidars.py", "tests/test_augment.py",
                                                "tests/test_mut_waymo.py"]),
    "waymo_width": ("rangekit/datasets/waymo_width.py", ["tests/test_waymo_width.py", "tests/test_mut_waymo.py"]),
    "waymo_v2_layout": ("rangekit/io/waymo_v2/layout.py", ["tests/test_waymo_v2.py",
                                                           "tests/test_waymo_v2_hardening.py"]),
    "waymo_v2_components": ("rangekit/io/waymo_v2/components.py", ["tests/test_waymo_v2.py",
                                                                   "tests/test_waymo_v2_hardening.py"]),
    "waymo_v2_segment": ("rangekit/io/waymo_v2/segment.py", ["tests/test_waymo_v2.py",
                                                             "tests/test_waymo_v2_hardening.py"]),
    "waymo_v2_split": ("rangekit/io/waymo_v2/split.py", ["tests/test_waymo_v2.py",
                                                         "tests/test_waymo_v2_hardening.py"]),
}

_COMPARE_SWAP = {ast.Lt: ast.LtE, ast.LtE: ast.Lt, ast.Gt: ast.GtE, ast.GtE: ast.Gt, ast.Eq: ast.NotEq,
                 ast.NotEq: ast.Eq, ast.Is: ast.IsNot, ast.IsNot: ast.Is, ast.In: ast.NotIn, ast.NotIn: ast.In}
_ARITH_SWAP = {ast.Add: ast.Sub, ast.Sub: ast.Add, ast.Mult: ast.Div, ast.Div: ast.Mult, ast.FloorDiv: ast.Div,
               ast.Mod: ast.Mult, ast.Pow: ast.Mult}


@dataclass(frozen=True)
class Mutant:
    """One planted change: replace source characters [start, end) of the module with ``replacement``."""

    module: str
    line: int
    kind: str
    start: int
    end: int
    original: str
    replacement: str

    @property
    def ident(self) -> str:
        """Stable id: module, line, kind and the text change (one line)."""
        before = " ".join(self.original.split())
        after = " ".join(self.replacement.split())
        return f"{self.module}:{self.line}:{self.kind}:{before} -> {after}"


def _skipped_ids(tree: ast.Module) -> set[int]:
    """ids of nodes not to mutate: docstrings, annotations, f-strings and everything under them."""
    skip: set[int] = set()

    def mark(node: ast.AST | None) -> None:
        if node is not None:
            skip.update(id(n) for n in ast.walk(node))

    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                mark(body[0])
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            mark(node.returns)
            for arg in node.args.args + node.args.kwonlyargs + node.args.posonlyargs:
                mark(arg.annotation)
        if isinstance(node, ast.AnnAssign):
            mark(node.annotation)
        if isinstance(node, ast.JoinedStr):
            mark(node)
    return skip


def _variants(node: ast.AST) -> list[tuple[str, ast.AST]]:
    """(kind, mutated copy of ``node``) for every mutation of this expression node itself."""
    out: list[tuple[str, ast.AST]] = []
    if isinstance(node, ast.Compare):
        for k, op in enumerate(node.ops):
            if type(op) in _COMPARE_SWAP:
                new = copy.deepcopy(node)
                new.ops[k] = _COMPARE_SWAP[type(op)]()
                out.append(("compare", new))
    elif isinstance(node, ast.BinOp) and type(node.op) in _ARITH_SWAP:
        new = copy.deepcopy(node)
        new.op = _ARITH_SWAP[type(node.op)]()
        out.append(("arith", new))
    elif isinstance(node, ast.Constant) and type(node.value) is int:
        out.append(("number", ast.Constant(node.value + 1)))
    elif isinstance(node, ast.Constant) and type(node.value) is float:
        out.append(("number", ast.Constant(0.0 if node.value != 0.0 else 1.0)))
    elif isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.Not):
        out.append(("boolean", copy.deepcopy(node.operand)))
    elif isinstance(node, ast.BoolOp):
        new = copy.deepcopy(node)
        new.op = ast.Or() if isinstance(node.op, ast.And) else ast.And()
        out.append(("boolean", new))
    elif isinstance(node, ast.Slice):
        for bound in ("lower", "upper"):
            if getattr(node, bound) is not None:
                new = copy.deepcopy(node)
                setattr(new, bound, None)
                out.append(("slice", new))
        if node.step is not None:
            new = copy.deepcopy(node)
            new.step = ast.UnaryOp(ast.USub(), copy.deepcopy(node.step))
            out.append(("slice", new))
    return out


def find_mutants(module: str, source: str) -> list[Mutant]:
    """Every mutant of ``source`` (the text of module ``module``), in source order."""
    tree = ast.parse(source)
    skip = _skipped_ids(tree)
    lines = source.splitlines(keepends=True)
    # ast columns count UTF-8 bytes; map them to character positions line by line
    offsets, total = [], 0
    for line in lines:
        offsets.append(total)
        total += len(line)
    encoded_lines = [line.encode() for line in lines]

    def char_span(node: ast.AST) -> tuple[int, int]:
        start = offsets[node.lineno - 1] + len(encoded_lines[node.lineno - 1][:node.col_offset].decode())
        end = offsets[node.end_lineno - 1] + len(encoded_lines[node.end_lineno - 1][:node.end_col_offset].decode())
        return start, end

    found: list[Mutant] = []

    def add(node: ast.AST, kind: str, text: str) -> None:
        start, end = char_span(node)
        found.append(Mutant(module, node.lineno, kind, start, end, source[start:end], text))

    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Slice):
            for kind, new in _variants(node):
                add(node, kind, ast.unparse(new))
            continue
        if isinstance(node, ast.Subscript) and isinstance(node.slice, ast.Constant) and type(node.slice.value) is int:
            add(node.slice, "slice", repr(node.slice.value + 1))
        if isinstance(node, ast.expr) and not isinstance(node, ast.Slice):
            for kind, new in _variants(node):
                add(node, kind, "(" + ast.unparse(new) + ")")
        if isinstance(node, (ast.If, ast.While)):
            add(node.test, "boolean", "(not (" + ast.get_source_segment(source, node.test) + "))")
            if isinstance(node, ast.If):
                add(node.test, "condition", "True")
        if isinstance(node, ast.Return) and node.value is not None and not (
                isinstance(node.value, ast.Constant) and node.value.value is None):
            add(node.value, "return", "None")
        if isinstance(node, ast.Call):
            for keyword in node.keywords:
                if keyword.arg is not None and not (isinstance(keyword.value, ast.Constant) and keyword.value.value is None):
                    add(keyword.value, "keyword", "None")
    # an integer index is mutated as "slice" above; drop its duplicate "number" mutant
    index_spans = {(m.start, m.end) for m in found if m.kind == "slice"}
    found = [m for m in found if not (m.kind == "number" and (m.start, m.end) in index_spans)]
    unique = {(m.start, m.end, m.replacement): m for m in found}
    ordered = sorted(unique.values(), key=lambda m: (m.start, m.end, m.kind, m.replacement))
    # the same change twice on one line (e.g. two ``dtype=str``): the later ones get "#2", "#3" in their kind
    seen: dict[str, int] = {}
    out = []
    for m in ordered:
        seen[m.ident] = seen.get(m.ident, 0) + 1
        out.append(m if seen[m.ident] == 1 else replace(m, kind=f"{m.kind}#{seen[m.ident]}"))
    return out


def apply(source: str, mutant: Mutant) -> str:
    return source[:mutant.start] + mutant.replacement + source[mutant.end:]


def run_tests(tests: list[str], timeout: float) -> tuple[str, float]:
    """Run the test files; ('pass' | 'fail' | 'timeout', seconds)."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONDONTWRITEBYTECODE": "1"}
    command = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests]
    began = time.perf_counter()
    process = subprocess.Popen(command, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               start_new_session=True)
    try:
        code = process.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
        return "timeout", time.perf_counter() - began
    return ("pass" if code == 0 else "fail"), time.perf_counter() - began


def load_equivalent() -> set[str]:
    if not EQUIVALENT_FILE.exists():
        return set()
    return {line.strip() for line in EQUIVALENT_FILE.read_text().splitlines()
            if line.strip() and not line.lstrip().startswith("#")}


def mutate_module(name: str, max_mutants: int | None, rng: random.Random, factor: float,
                  equivalent: set[str]) -> dict:
    """Run every sampled mutant of module ``name``; a summary dict."""
    relative, tests = TEST_MAP[name]
    tests = [t for t in tests if (REPO / t).exists()]
    path = REPO / relative
    source = path.read_text()
    mutants = find_mutants(name, source)
    candidates = len(mutants)
    if max_mutants is not None and len(mutants) > max_mutants:
        mutants = sorted(rng.sample(mutants, max_mutants), key=lambda m: m.start)
    verdict, baseline = run_tests(tests, timeout=1800)
    if verdict != "pass":
        raise SystemExit(f"{name}: the unmutated tests do not pass ({verdict}); fix them first")
    timeout = factor * baseline + 10
    print(f"\n== {name} ({relative}): {candidates} mutants, running {len(mutants)}; "
          f"tests {' '.join(tests)} take {baseline:.0f} s", flush=True)
    backup = Path(tempfile.mkdtemp(prefix="mutation-")) / path.name
    shutil.copy2(path, backup)
    survivors, equivalents, killed, timeouts, seconds = [], [], 0, 0, 0.0
    try:
        for mutant in mutants:
            path.write_text(apply(source, mutant))
            try:
                verdict, took = run_tests(tests, timeout)
            finally:
                shutil.copy2(backup, path)
            seconds += took
            if mutant.ident in equivalent:
                equivalents.append(mutant)
                print(f"  equivalent ({verdict}) {mutant.ident}", flush=True)
            elif verdict == "pass":
                survivors.append(mutant)
                print(f"  SURVIVED  {mutant.ident}", flush=True)
            else:
                killed += 1
                timeouts += verdict == "timeout"
    finally:
        shutil.copy2(backup, path)
        shutil.rmtree(backup.parent, ignore_errors=True)
    return {"module": name, "candidates": candidates, "run": len(mutants), "killed": killed, "timeouts": timeouts,
            "equivalent": equivalents, "survivors": survivors, "seconds": seconds}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--modules", default=",".join(TEST_MAP), help="comma-separated names from TEST_MAP")
    parser.add_argument("--max-mutants", type=int, default=None, help="sample at most N mutants per module")
    parser.add_argument("--seed", type=int, default=0, help="seed of the mutant sample")
    parser.add_argument("--timeout-factor", type=float, default=3.0, help="per-mutant timeout: factor x baseline + 10 s")
    parser.add_argument("--list", action="store_true", help="list the mutants and exit")
    args = parser.parse_args()
    names = [n.strip() for n in args.modules.split(",") if n.strip()]
    unknown = [n for n in names if n not in TEST_MAP]
    if unknown:
        parser.error(f"unknown modules {unknown}; known: {', '.join(TEST_MAP)}")
    if args.list:
        for name in names:
            for mutant in find_mutants(name, (REPO / TEST_MAP[name][0]).read_text()):
                print(mutant.ident)
        return
    equivalent = load_equivalent()
    rng = random.Random(args.seed)
    results = [mutate_module(n, args.max_mutants, rng, args.timeout_factor, equivalent) for n in names]
    print("\nmodule          mutants  run  killed  equivalent  survived  kill rate  seconds")
    for r in results:
        counted = r["run"] - len(r["equivalent"])
        rate = 100.0 * r["killed"] / counted if counted else 100.0
        print(f"{r['module']:<15} {r['candidates']:>7} {r['run']:>4} {r['killed']:>7} {len(r['equivalent']):>11} "
              f"{len(r['survivors']):>9} {rate:>9.1f}% {r['seconds']:>8.0f}")
    for r in results:
        for mutant in r["survivors"]:
            print(f"survivor {mutant.ident}")


if __name__ == "__main__":
    main()
