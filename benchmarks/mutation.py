"""Mutation testing of apekit's core with cosmic-ray (issue "Tests that catch what users would hit").

For each listed module, cosmic-ray enumerates its mutants (operators replaced, numbers
changed, conditions negated, ...); each mutant is applied to a *separate git worktree of HEAD*
(never to this checkout), the module's tests run against it (``pytest -x``), and the mutant is
killed when they fail. On 2 CPU cores every mutant costs a pytest start (torch import), so
``--sample N`` tests a seeded uniform sample of N mutants per module; the score is then an
estimate, printed with its 95% Wilson interval. Survivors are written with their diffs for
triage (``benchmarks/mutation.md``).

    pip install cosmic-ray==8.7.0          # the `mutation` extra: pip install -e ".[mutation]"
    python benchmarks/mutation.py --sample 40 --seed 0 --out mutation-out
    python benchmarks/mutation.py --modules apekit/routing/buffer.py --sample 0   # all mutants
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, List, Sequence, Tuple

REPO = Path(__file__).resolve().parents[1]

#: Module → the tests that exercise it (run with ``-x``: the first failure kills the mutant).
MODULES: Dict[str, Tuple[str, ...]] = {
    "apekit/routing/ranking.py": ("tests/routing/test_ranking.py", "tests/routing/test_learned_router.py"),
    "apekit/routing/buffer.py": ("tests/routing/test_learned_router.py",),
    "apekit/routing/concurrent.py": ("tests/routing/test_concurrent_trainer.py", "tests/routing/test_learned_router.py",
                                     "tests/routing/test_one_algorithm.py"),
    "apekit/routing/ensemble.py": ("tests/routing/test_ensemble.py", "tests/routing/test_learned_router.py",
                                   "tests/routing/test_router_conformance.py"),
    "apekit/routing/novelty.py": ("tests/routing/test_support_and_mix.py",),
    "apekit/routing/mixing.py": ("tests/routing/test_support_and_mix.py",),
    "apekit/metrics/ties.py": ("tests/routing/test_ranking.py", "tests/metrics"),
    "apekit/metrics/displacement.py": ("tests/metrics",),
    "apekit/metrics/torch_displacement.py": ("tests/metrics", "tests/routing/test_ranking.py"),
    "apekit/metrics/miss_rate.py": ("tests/metrics",),
    "apekit/data/safe_pickle.py": ("tests/data/test_hostile_pickle.py", "tests/data/test_scenarionet.py"),
    "apekit/data/readers/womd/tfrecord.py": ("tests/data/test_womd.py", "tests/data/test_hostile_womd_av2.py"),
    "plugins/constvel.py": ("tests/experts/test_constvel.py",),
    "plugins/learned_router.py": ("tests/routing/test_learned_router.py", "tests/routing/test_router_conformance.py"),
    "plugins/bootstrap_router.py": ("tests/routing/test_bootstrap_oracle.py",),
}


def wilson(k: int, n: int, z: float = 1.96) -> Tuple[float, float]:
    """95% Wilson score interval of a proportion k/n."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (centre - half, centre + half)


def make_worktree(path: Path) -> None:
    """A git worktree of HEAD at ``path`` plus a directory that maps ``apekit_plugins`` to its
    ``plugins/`` (the editable install maps it to this checkout's)."""
    subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", "-q", str(path), "HEAD"], check=True)
    (path / ".mutation-plugins").mkdir()
    (path / ".mutation-plugins" / "apekit_plugins").symlink_to(path / "plugins")


def remove_worktree(path: Path) -> None:
    subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(path)], check=False)


def _config(module: str, tests: Sequence[str], timeout_s: float) -> str:
    command = " ".join([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests])
    return (f'[cosmic-ray]\nmodule-path = "{module}"\ntimeout = {timeout_s}\nexcluded-modules = []\n'
            f'test-command = "{command}"\n\n[cosmic-ray.distributor]\nname = "local"\n')


def _sample(session: Path, n: int, seed: int) -> int:
    """Mark all but a seeded sample of ``n`` work items as skipped; returns the total count."""
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import WorkerOutcome, WorkResult

    with use_db(str(session), WorkDB.Mode.open) as db:
        # ordered by what each mutant is (job ids are random UUIDs): the same code, seed and n
        # give the same sample in every run
        items = sorted(db.work_items, key=lambda item: [(str(m.module_path), m.operator_name, m.occurrence,
                                                          tuple(m.start_pos)) for m in item.mutations])
        ids = [item.job_id for item in items]
        if 0 < n < len(ids):
            keep = set(random.Random(seed).sample(ids, n))
            db.set_multiple_results([i for i in ids if i not in keep], WorkResult(worker_outcome=WorkerOutcome.SKIPPED))
        return len(ids)


def run_module(module: str, tests: Sequence[str], tree: Path, out: Path, *, sample: int, seed: int,
               timeout_s: float) -> Dict:
    """cosmic-ray init + exec on one module in ``tree``; counts and the survivors' diffs."""
    stem = module.replace("/", "_").removesuffix(".py")
    cfg, session = out / f"{stem}.toml", out / f"{stem}.sqlite"
    cfg.write_text(_config(module, tests, timeout_s))
    session.unlink(missing_ok=True)
    env = {**os.environ, "PYTHONPATH": f"{tree}:{tree / '.mutation-plugins'}", "OMP_NUM_THREADS": "1"}
    env.setdefault("APEKIT_SHARED_DATA", str(REPO.parent / "shared" / "data"))
    cr = [sys.executable, "-m", "cosmic_ray.cli"]
    subprocess.run([*cr, "init", str(cfg), str(session)], cwd=tree, env=env, check=True)
    total = _sample(session, sample, seed)
    t0 = time.perf_counter()
    subprocess.run([*cr, "exec", str(cfg), str(session)], cwd=tree, env=env, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    seconds = time.perf_counter() - t0
    dump = subprocess.run([*cr, "dump", str(session)], cwd=tree, env=env, check=True, capture_output=True, text=True)
    counts = {"killed": 0, "survived": 0, "incompetent": 0, "timeout_or_error": 0}
    survivors: List[Dict] = []
    for line in dump.stdout.splitlines():
        item, result = json.loads(line)
        if result is None or result["worker_outcome"] == "skipped":
            continue
        outcome = result.get("test_outcome")
        if result["worker_outcome"] != "normal":
            counts["timeout_or_error"] += 1  # cosmic-ray counts these as killed; listed apart here
        elif outcome == "killed":
            counts["killed"] += 1
        elif outcome == "incompetent":
            counts["incompetent"] += 1
        else:
            counts["survived"] += 1
            m = item["mutations"][0]
            survivors.append({"line": m["start_pos"][0], "operator": m["operator_name"],
                              "function": m.get("definition_name"), "diff": result.get("diff")})
    tested = counts["killed"] + counts["survived"] + counts["timeout_or_error"]
    killed = counts["killed"] + counts["timeout_or_error"]
    lo, hi = wilson(killed, tested)
    return {"module": module, "tests": list(tests), "mutants": total, "tested": tested, **counts,
            "score": killed / tested if tested else float("nan"), "ci95": [lo, hi], "seconds": round(seconds, 1),
            "survivors": survivors}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--modules", nargs="*", default=list(MODULES), help="module paths (default: every listed one)")
    ap.add_argument("--sample", type=int, default=40, help="mutants per module, seeded (0: all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds per mutant's test run")
    ap.add_argument("--out", default="mutation-out")
    args = ap.parse_args()
    unknown = [m for m in args.modules if m not in MODULES]
    if unknown:
        ap.error(f"unknown module(s) {unknown}; listed: {list(MODULES)}")
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    tree = Path(tempfile.mkdtemp(prefix="apekit-mutation-")) / "tree"
    make_worktree(tree)
    rows = []
    try:
        for module in args.modules:
            row = run_module(module, MODULES[module], tree, out, sample=args.sample, seed=args.seed,
                             timeout_s=args.timeout)
            rows.append(row)
            lo, hi = row["ci95"]
            print(f"{module}: {row['killed'] + row['timeout_or_error']}/{row['tested']} killed "
                  f"({100 * row['score']:.0f}%, 95% CI {100 * lo:.0f}-{100 * hi:.0f}%) of {row['mutants']} mutants; "
                  f"{row['survived']} survived, {row['incompetent']} incompetent, "
                  f"{row['timeout_or_error']} timeout/error; {row['seconds']} s", flush=True)
            (out / "mutation.json").write_text(json.dumps(rows, indent=2))
    finally:
        remove_worktree(tree)
        shutil.rmtree(tree.parent, ignore_errors=True)
    (out / "scores.md").write_text(score_table(rows, sample=args.sample, seed=args.seed))
    print(f"wrote {out / 'mutation.json'} (survivors with their diffs) and {out / 'scores.md'}")


def score_table(rows: Sequence[Dict], *, sample: int, seed: int) -> str:
    """The per-module scores as a markdown table."""
    head = (f"| module | mutants | tested (sample {sample or 'all'}, seed {seed}) | killed | survived | "
            "score | 95% CI |\n|---|---|---|---|---|---|---|\n")
    body = "".join(
        f"| `{r['module']}` | {r['mutants']} | {r['tested']} | {r['killed'] + r['timeout_or_error']} | "
        f"{r['survived']} | {100 * r['score']:.0f}% | {100 * r['ci95'][0]:.0f}–{100 * r['ci95'][1]:.0f}% |\n"
        for r in rows)
    return head + body


if __name__ == "__main__":
    main()
