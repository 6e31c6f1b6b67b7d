"""Table I as text, Markdown, CSV and JSON."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any, Dict, List, Optional

from apekit.bench.runner import BenchResult

COLUMNS = ("method", "test", "train", "mAP", "minADE", "minFDE", "miss_rate", "gap_closed_minADE")
HEADERS = ("Method", "Test", "Train", "mAP", "minADE", "minFDE", "Miss Rate", "Gap closed")


def _fmt(v: Any, key: str, std: Any = None) -> str:
    if v is None:
        return "n/a" if key == "gap_closed_minADE" else "–"
    if key == "gap_closed_minADE":
        return f"{100 * v:.0f}%" + ("" if std is None else f" ± {100 * std:.0f}")
    if isinstance(v, float):
        return f"{v:.3f}" + ("" if std is None else f" ± {std:.3f}")
    return str(v)


def table_lines(rows: List[Dict[str, Any]], markdown: bool = False) -> List[str]:
    cells = [[_fmt(r.get(k), k, r.get(f"{k}_std")) if k in r else "–" for k in COLUMNS] for r in rows]
    if markdown:
        out = ["| " + " | ".join(HEADERS) + " |", "|" + "---|" * len(HEADERS)]
        return out + ["| " + " | ".join(c) + " |" for c in cells]
    widths = [max(len(h), *(len(c[i]) for c in cells)) if cells else len(h) for i, h in enumerate(HEADERS)]
    line = lambda vals: "  ".join(v.ljust(w) for v, w in zip(vals, widths))  # noqa: E731
    return [line(HEADERS), line(["-" * w for w in widths])] + [line(c) for c in cells]


def render(result: BenchResult) -> str:
    conv = {r["convention"] for r in result.rows}
    head = (f"APE cross-domain table (metrics: {', '.join(sorted(conv))} convention, K={result.config['k']}; "
            f"'Gap closed' = share of the gap between the best single expert and the oracle, in mean per-sample minADE_K, that the APE row closes)")
    seeds = result.meta.get("seeds", [result.config.get("seed")])
    if len(seeds) > 1:
        head += f"; mean ± std over seeds {seeds}"
    head += "; a '–' gap closed row is a single expert, 'n/a' a gap within 2 standard errors"
    lines = [head] + table_lines(result.rows)
    lines.append("")
    intervals = result.meta.get("intervals", [])
    if intervals:
        lines.append("paired bootstrap 95% interval of APE − best single expert, per-sample minADE_K (m; < 0: APE better):")
        for iv in intervals:
            lines.append(f"  {iv['router']} ({iv['deep_expert']}, train {iv['train']} → test {iv['test']}): "
                         f"{iv['ape_minus_best_minADE']:+.3f} [{iv['ci95_low']:+.3f}, {iv['ci95_high']:+.3f}]")
        lines.append("")
    for d in result.diagnostics:
        share = ", ".join(f"{k} {100 * v:.0f}%" for k, v in d["share_routed"].items())
        oracle = ", ".join(f"{k} {100 * v:.0f}%" for k, v in d["oracle_share"].items())
        auroc, acc = d.get("auroc"), d.get("accuracy")
        lines.append(f"router {d['router']} ({d['deep_expert']}, train {d['train']} → test {d['test']}): "
                     f"routing accuracy {'–' if acc is None else f'{100 * acc:.1f}%'}, "
                     f"AUROC {'–' if auroc is None else f'{auroc:.3f}'}; "
                     f"routed: {share}; oracle: {oracle}")
    m = result.meta
    lines.append("samples (train/val/test/all): " + "; ".join(
        f"{k} {v['train']}/{v['val']}/{v['test']}/{v.get('all', '?')}" for k, v in m["samples"].items())
        + " (in distribution the test split is scored, zero-shot all samples)")
    lines.append(f"wall time {m['seconds']} s; versions {m['versions']}")
    return "\n".join(lines)


def payload(result: BenchResult) -> Dict[str, Any]:
    """What ``results.json`` holds: rows, per-seed rows, diagnostics, config, meta."""
    return {"rows": result.rows, "per_seed": result.per_seed, "diagnostics": result.diagnostics,
            "config": result.config, "meta": result.meta}


def csv_text(result: BenchResult) -> str:
    """``results.csv``: one line per row, the table's columns first."""
    buf = io.StringIO()
    keys = sorted({k for r in result.rows for k in r}, key=lambda k: (COLUMNS + (k,)).index(k))
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    w.writerows(result.rows)
    return buf.getvalue()


def markdown_text(result: BenchResult, title: str = "apekit bench") -> str:
    """``results.md``: the table as Markdown, then the config and meta as JSON."""
    md = [f"# {title}", "", *table_lines(result.rows, markdown=True), "",
          f"Config: `{json.dumps(result.config)}`", "", f"Meta: `{json.dumps(result.meta)}`"]
    return "\n".join(md) + "\n"


def write_outputs(result: BenchResult, out_dir: Optional[str], title: str = "apekit bench") -> List[Path]:
    """``results.json`` (rows, diagnostics, config, seed, versions), ``results.csv``, ``results.md``."""
    if not out_dir:
        return []
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(payload(result), indent=2))
    (out / "results.csv").write_text(csv_text(result))
    (out / "results.md").write_text(markdown_text(result, title))
    return [out / "results.json", out / "results.csv", out / "results.md"]
