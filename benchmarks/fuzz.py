"""Fuzz campaign over the data layer: hostile files in, a typed error or a finite batch out.

    python benchmarks/fuzz.py --cases 2000 --seed 0        # outcome table + first reproducers
    python benchmarks/fuzz.py --cases 200 --formats womd-proto,av2-json --cli
    python benchmarks/fuzz.py --replay '<case json>'       # rerun one case, show the traceback

Each case is a mutated copy of a shared real file (``../shared/data``; copies in a temporary
directory, the originals are never written), read with ``iter_scenarios``, built with the
``unitraj-mtr`` preset into a temporary cache, assembled into batches and checked finite, in a
forked child with a wall-clock limit (``--timeout``, 10 s) and an address-space limit
(``--memory-mb``, 2048 MiB on top of what the child was forked with). Outcomes per format: ok / typed (a ``DataError``) / untyped / memory /
timeout / signal / nan (a batch holds NaN or inf). ``--cli`` also checks that
``apekit data inspect --deep`` exits 0 on ok inputs and 2 with one line naming the file on
refused ones. Exit status 1 when any case is untyped, memory, timeout, signal or nan.

Needs the ``dev`` extra (``hypothesis``). How it works: ``apekit/testing/fuzz``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from apekit.testing.fuzz.campaign import Record, report, run_campaign, run_case  # noqa: E402
from apekit.testing.fuzz.cases import FORMATS, Case, Corpus  # noqa: E402
from apekit.testing.fuzz.runner import BAD_OUTCOMES, Runner  # noqa: E402


def _replay(args, corpus: Corpus) -> int:
    case = Case.from_json(args.replay)
    with Runner(timeout_s=args.timeout, memory_bytes=args.memory_mb << 20, cli=args.cli) as runner:
        res = run_case(case, corpus, runner, keep=args.keep)
    print(f"format {case.format}  base {case.base}")
    print(f"outcome {res.outcome}  {res.error_type}  stage {res.stage}  {res.seconds:.2f} s")
    print(f"where   {res.where or '-'}")
    print(f"message {res.message}")
    if res.cli:
        print(f"cli     {res.cli}")
    if res.traceback:
        print(res.traceback)
    if args.keep:
        print(f"input files kept in {args.keep}")
    return 1 if res.outcome in BAD_OUTCOMES else 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cases", type=int, default=2000, help="cases in all, split evenly over the formats")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--formats", default=",".join(FORMATS), help="comma-separated subset of: " + ", ".join(FORMATS))
    p.add_argument("--timeout", type=float, default=10.0, help="wall-clock seconds per case")
    p.add_argument("--memory-mb", type=int, default=2048, help="address space each case's process may add to the zygote's (its RLIMIT_AS)")
    p.add_argument("--cli", action="store_true", help="also check `apekit data inspect --deep` on every case")
    p.add_argument("--no-shrink", action="store_true", help="print first reproducers without minimising them")
    p.add_argument("--replay", metavar="JSON", help="run one case (as printed in a reproducer line)")
    p.add_argument("--keep", metavar="DIR", help="with --replay: copy the mutated input files into DIR")
    p.add_argument("--records", metavar="FILE", help="write every case and outcome as JSON lines")
    p.add_argument("--data", help="shared data directory (default ../shared/data or $APEKIT_SHARED_DATA)")
    args = p.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    corpus = Corpus(args.data)
    if args.replay:
        return _replay(args, corpus)
    formats = [f.strip() for f in args.formats.split(",") if f.strip()]
    unknown = sorted(set(formats) - set(FORMATS))
    if unknown:
        p.error(f"unknown format(s) {unknown}")
    t0 = time.perf_counter()

    def progress(i: int, n: int, rec: Record) -> None:
        if i % 100 == 0 or i == n:
            print(f"  {i}/{n} cases, {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)

    with Runner(timeout_s=args.timeout, memory_bytes=args.memory_mb << 20, cli=args.cli) as runner:
        records = run_campaign(args.cases, args.seed, formats=formats, corpus=corpus, runner=runner,
                               progress=progress)
        print(f"# fuzz: {len(records)} cases, seed {args.seed}, timeout {args.timeout:g} s, "
              f"memory {args.memory_mb} MiB, {time.perf_counter() - t0:.0f} s\n")
        if args.records:
            with open(args.records, "w") as fh:
                for r in records:
                    fh.write(json.dumps({"case": json.loads(r.case.to_json()), "result": r.result.__dict__}) + "\n")
        report(records, corpus, runner, shrink=not args.no_shrink, formats=formats)
    bad = sum(r.result.outcome in BAD_OUTCOMES for r in records)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
