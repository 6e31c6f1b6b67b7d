"""Run many fuzz cases, tabulate the outcomes per format, minimise the first bad ones.

:func:`run_campaign` draws ``n`` cases split evenly over the formats (:func:`.strategies.draw_cases`),
writes each into a fresh temporary directory (:func:`.cases.materialize`), runs it in a
limited child (:class:`.runner.Runner`) and collects :class:`Record` s. :func:`outcome_table`
prints one row per format. :func:`minimize` shrinks a case greedily (drop edits, then simplify
each one) while it keeps the same outcome and error type, so the printed reproducer is short.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from collections import Counter
from dataclasses import dataclass
from typing import Callable, Dict, Iterable, List, Optional, Sequence, Tuple

from apekit.testing.fuzz.cases import FORMATS, Case, Corpus, materialize
from apekit.testing.fuzz.runner import BAD_OUTCOMES, OUTCOMES, Result, Runner


@dataclass
class Record:
    case: Case
    result: Result


def run_case(case: Case, corpus: Corpus, runner: Runner, keep: Optional[str] = None) -> Result:
    """Materialise ``case`` in a temporary directory, run it, clean up (``keep``: copy the
    input files there first)."""
    work = tempfile.mkdtemp(prefix="apekit-fuzz-")
    try:
        inputs = tempfile.mkdtemp(dir=work, prefix="in-")
        try:
            path = materialize(case, corpus, inputs)
        except Exception as err:  # noqa: BLE001 - a mutator bug must not stop the campaign
            return Result("ok", error_type="mutator", message=f"{type(err).__name__}: {err}", stage="mutate")
        if keep:
            shutil.copytree(inputs, keep, dirs_exist_ok=True)
        return runner.run(path, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def split_counts(n: int, formats: Sequence[str]) -> Dict[str, int]:
    base, extra = divmod(n, len(formats))
    return {f: base + (1 if i < extra else 0) for i, f in enumerate(formats)}


def run_campaign(
    n: int,
    seed: int,
    *,
    formats: Sequence[str] = FORMATS,
    corpus: Optional[Corpus] = None,
    runner: Optional[Runner] = None,
    progress: Optional[Callable[[int, int, Record], None]] = None,
) -> List[Record]:
    """Draw and run ``n`` cases (split over ``formats``) from ``seed``."""
    from apekit.testing.fuzz.strategies import draw_cases

    corpus = corpus or Corpus()
    own = runner is None
    runner = runner or Runner()
    records: List[Record] = []
    try:
        cases: List[Case] = []
        for i, (fmt, k) in enumerate(split_counts(n, formats).items()):
            cases += draw_cases(fmt, corpus, k, seed * 1000 + i)
        for j, case in enumerate(cases):
            rec = Record(case, run_case(case, corpus, runner))
            records.append(rec)
            if progress is not None:
                progress(j + 1, len(cases), rec)
    finally:
        if own:
            runner.close()
    return records


def outcome_counts(records: Iterable[Record]) -> Dict[str, Counter]:
    table: Dict[str, Counter] = {}
    for r in records:
        table.setdefault(r.case.format, Counter())[r.result.outcome] += 1
    return table


def outcome_table(records: Sequence[Record], formats: Sequence[str] = FORMATS) -> str:
    """Markdown table: cases per format and outcome, plus typed errors naming no file and
    (when checked) CLI verdicts that are not ok."""
    counts = outcome_counts(records)
    unlocated = Counter(r.case.format for r in records if r.result.outcome == "typed" and not r.result.located)
    cli_bad = Counter(r.case.format for r in records if r.result.cli not in ("", "ok"))
    cli_checked = any(r.result.cli for r in records)
    head = ["format", "cases", *OUTCOMES, "typed w/o file"] + (["cli bad"] if cli_checked else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    total: Counter = Counter()
    for fmt in formats:
        c = counts.get(fmt, Counter())
        row = [fmt, str(sum(c.values()))] + [str(c[o]) for o in OUTCOMES] + [str(unlocated[fmt])]
        if cli_checked:
            row.append(str(cli_bad[fmt]))
        total.update(c)
        lines.append("| " + " | ".join(row) + " |")
    row = ["**all**", str(sum(total.values()))] + [str(total[o]) for o in OUTCOMES] + [str(sum(unlocated.values()))]
    if cli_checked:
        row.append(str(sum(cli_bad.values())))
    lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


#: Exceptions that, mapped to a typed error by a reader's or the builder's boundary, point at a
#: root cause still to fix (a corrupt-file exception from the pickle, json or parquet parser does
#: not: mapping those is the boundary's job).
SAFETY_NET_CAUSES = ("MemoryError", "_ArrayMemoryError", "OverflowError", "RecursionError", "SystemError",
                     "IndexError", "KeyError", "TypeError", "AttributeError", "ZeroDivisionError",
                     "FloatingPointError")


def failure_key(rec: Record) -> Tuple[str, str, str, str]:
    """What makes two failures "the same": format, outcome, error type, innermost apekit frame
    (its function, not the line)."""
    r = rec.result
    where = ":".join(r.where.split(":")[:2])
    return rec.case.format, r.outcome, r.error_type, where


def first_failures(records: Sequence[Record], outcomes: Sequence[str] = BAD_OUTCOMES) -> Dict[Tuple, Tuple[Record, int]]:
    """First record of each failure key, with how many records share the key."""
    out: Dict[Tuple, Tuple[Record, int]] = {}
    for rec in records:
        if rec.result.outcome in outcomes or (rec.result.cli not in ("", "ok")):
            key = failure_key(rec) if rec.result.outcome in outcomes else (rec.case.format, "cli", rec.result.cli[:40], "")
            first, n = out.get(key, (rec, 0))
            out[key] = (first, n + 1)
    return out


def _simpler(op) -> List:
    """Simpler variants of one edit (smaller sizes and counts), tried in order."""
    op = list(op)
    out = []
    if op[0] in ("zero", "delete", "dup") and int(op[2]) > 1:
        out.append(op[:2] + [max(1, int(op[2]) // 4)] + op[3:])
    if op[0] == "insert" and len(op[2]) > 2:
        out.append(op[:2] + [op[2][:2]])
    return out


def minimize(case: Case, corpus: Corpus, runner: Runner, budget: int = 24) -> Tuple[Case, Result]:
    """Greedily shrink ``case`` while its outcome and error type stay the same."""
    target = run_case(case, corpus, runner)
    want = (target.outcome, target.error_type)
    best, best_res = case, target
    tries = 0
    changed = True
    while changed and tries < budget:
        changed = False
        ops = list(best.ops)
        candidates = [ops[:i] + ops[i + 1 :] for i in range(len(ops))] if len(ops) > 1 else []
        for i, op in enumerate(ops):
            candidates += [ops[:i] + [s] + ops[i + 1 :] for s in _simpler(op)]
        for cand in candidates:
            if tries >= budget:
                break
            tries += 1
            c = best.with_ops(cand)
            res = run_case(c, corpus, runner)
            if (res.outcome, res.error_type) == want:
                best, best_res, changed = c, res, True
                break
    return best, best_res


def report(records: Sequence[Record], corpus: Corpus, runner: Optional[Runner], *, shrink: bool = True,
           formats: Sequence[str] = FORMATS, out=print) -> None:
    """Print the table and the first reproducer of each failure key (minimised if ``shrink``)."""
    out(outcome_table(records, formats))
    mapped: Dict[Tuple[str, str], Tuple[Record, int]] = {}
    for r in records:
        cause = r.result.cause.rsplit(".", 1)[-1]
        if r.result.outcome == "typed" and cause in SAFETY_NET_CAUSES:
            first, k = mapped.get((r.case.format, cause), (r, 0))
            mapped[(r.case.format, cause)] = (first, k + 1)
    if mapped:
        out("\ntyped only thanks to an error-mapping boundary (a root cause to fix; format / cause: cases):")
        for (f, c), (first, k) in sorted(mapped.items()):
            out(f"  {f} / {c}: {k}  e.g. --replay '{first.case.to_json()}'")
    fails = first_failures(records)
    if not fails:
        out("\nno failures")
        return
    out(f"\n{len(fails)} distinct failure(s) (format, outcome, error type, innermost apekit frame):")
    for (fmt, outcome, etype, where), (rec, count) in sorted(fails.items(), key=lambda kv: kv[0]):
        case, res = rec.case, rec.result
        if shrink and runner is not None and outcome != "cli":
            t = time.perf_counter()
            case, res2 = minimize(case, corpus, runner)
            if res2.outcome == res.outcome:
                res = res2
            shrink_note = f" (minimised in {time.perf_counter() - t:.0f} s)"
        else:
            shrink_note = ""
        out(f"\n### {fmt} / {outcome} / {etype or '-'} at {where or '?'}: {count} case(s){shrink_note}")
        out(f"reproducer: python benchmarks/fuzz.py --replay '{case.to_json()}'")
        out(f"message: {res.message[:300]}")
        if res.cli not in ("", "ok"):
            out(f"cli: {res.cli}")
        if res.traceback:
            tail = res.traceback.strip().splitlines()[-8:]
            out("    " + "\n    ".join(tail))
