"""Cache-backed parallel building of a :class:`~apekit.data.store.SampleStore` from a source.

- :func:`build_store`: read every item of a source in worker processes (``spawn``; numpy only,
  no torch in the workers), build each scene, concatenate. A progress bar shows items done.
- :func:`cache_key`: a hash of (format version, builder config, the source's items with file
  sizes and modification times).
- :func:`load_or_build`: open the cached store for that key, or build and save it atomically;
  ``rebuild=True`` forces a build.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context
from pathlib import Path
from typing import List, Optional, Sequence, Tuple, Union

from apekit.data.bounds import UNTYPED_DATA_ERRORS, untyped_to_data_error
from apekit.data.scene_record import SceneRecord, build_scene
from apekit.data.config import BuilderConfig, builder_config
from apekit.data.sources import SkipReport, read_item_checked, resolve_source
from apekit.data.store import FORMAT_VERSION, SampleStore
from apekit.errors import DataError

ItemResult = Tuple[str, List[SceneRecord], List[Tuple[str, DataError]]]


def _build_item(source_name: str, item: str, cfg: BuilderConfig, on_error: str) -> ItemResult:
    """Worker: read one item and build its scenes. Data errors come back, never escape: an
    untyped exception a reader lets through becomes a DataError naming the item here
    (:func:`~apekit.data.scene_record.build_scene` maps its own)."""
    from apekit.data.sources import get_source

    source = get_source(source_name)
    records: List[SceneRecord] = []
    errors: List[Tuple[str, DataError]] = []
    try:
        scenarios = read_item_checked(source, item)
    except DataError as err:
        return item, records, [(item, err)]
    except UNTYPED_DATA_ERRORS as err:
        return item, records, [(item, untyped_to_data_error(err, "cannot read", file=item))]
    for sc in scenarios:
        try:
            records.append(build_scene(sc, cfg, require_samples=True))
        except DataError as err:
            errors.append((f"{item}#{sc.scenario_id}", err.located(file=sc.source or item, record=sc.scenario_id)))
            if on_error == "raise":
                break
    return item, records, errors


def _progress(iterable, total: int, desc: str, enabled: bool):
    if not enabled:
        return iterable
    from tqdm.auto import tqdm

    return tqdm(iterable, total=total, desc=desc, unit="item", leave=False)


def default_workers() -> int:
    """Worker processes: every core this process may use, at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


def _jobs(paths: Sequence[str]) -> List[Tuple[str, str]]:
    """``(source name, item)`` of every item of every path, in order."""
    jobs = []
    for p in paths:
        src = resolve_source(str(p))
        jobs += [(src.name, item) for item in src.list_items(str(p))]
    return jobs


def _build_in_process(jobs, cfg: BuilderConfig, on_error: str, progress: bool, results: List[ItemResult]) -> None:
    """Build ``jobs`` here, appending to ``results``; with ``on_error="raise"`` stop at the first error."""
    it = (_build_item(name, item, cfg, on_error) for name, item in jobs)
    for res in _progress(it, len(jobs), "building samples", progress):
        results.append(res)
        if on_error == "raise" and res[2]:
            raise res[2][0][1]


def _build_in_workers(jobs, cfg: BuilderConfig, on_error: str, workers: int, progress: bool) -> List[ItemResult]:
    """Build ``jobs`` in ``spawn`` worker processes; if a worker dies, the rest are built here."""
    results: List[ItemResult] = []
    try:
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=get_context("spawn")) as pool:
            futs = pool.map(_build_item, [j[0] for j in jobs], [j[1] for j in jobs], [cfg] * len(jobs),
                            [on_error] * len(jobs), chunksize=max(1, len(jobs) // (8 * workers)))
            for res in _progress(futs, len(jobs), "building samples", progress):
                results.append(res)
                if on_error == "raise" and res[2]:
                    pool.shutdown(cancel_futures=True)
                    raise res[2][0][1]
    except BrokenProcessPool as err:
        # A worker died (killed for memory, a signal): nothing is lost, build the rest here.
        warnings.warn(f"a sample-building worker died ({err}); building the remaining items in-process",
                      RuntimeWarning, stacklevel=3)
        done = {r[0] for r in results}
        _build_in_process([j for j in jobs if j[1] not in done], cfg, on_error, False, results)
        order = {item: i for i, (_, item) in enumerate(jobs)}
        results.sort(key=lambda r: order[r[0]])
    return results


def build_store(
    path: Union[str, Sequence[str]],
    cfg: BuilderConfig,
    *,
    workers: Optional[int] = None,
    on_error: str = "raise",
    report: Optional[SkipReport] = None,
    progress: bool = True,
) -> SampleStore:
    """Build the samples of one or several sources (every item, every scenario).

    Args:
        path: a source path or spec (see :func:`apekit.data.sources.iter_scenarios`), or several.
        cfg: the builder configuration.
        workers: worker processes (default: the usable cores; ``0`` or ``1`` builds in-process).
        on_error: ``"raise"`` (the first bad item or scenario raises its DataError) or ``"skip"``
            (bad items go into ``report`` and building goes on).
        report: collects what was skipped.
        progress: show a progress bar.
    """
    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error must be 'raise' or 'skip', not {on_error!r}")
    paths = [path] if isinstance(path, (str, os.PathLike)) else list(path)
    jobs = _jobs(paths)
    workers = default_workers() if workers is None else int(workers)
    results: List[ItemResult] = []
    if workers <= 1 or len(jobs) <= 1:
        _build_in_process(jobs, cfg, on_error, progress, results)
    else:
        results = _build_in_workers(jobs, cfg, on_error, workers, progress)
    records = [r for _, recs, _ in results for r in recs]
    if report is not None:
        for _, _, errs in results:
            for where, err in errs:
                report.add(where, err)
    return SampleStore.from_records(
        records, cfg.to_dict(), num_points=cfg.num_points_per_polyline,
        num_agents=cfg.max_num_agents, num_roads=cfg.max_num_roads,
        meta={"sources": [str(p) for p in paths], "skipped": len(report) if report is not None else 0},
    )


def _item_fingerprint(item: str) -> list:
    p = Path(item.split("#", 1)[0])
    if p.is_file():
        st = p.stat()
        return [str(p.resolve()), st.st_size, st.st_mtime_ns]
    if p.is_dir():
        return [str(p.resolve())] + sorted(
            [f.name, f.stat().st_size, f.stat().st_mtime_ns] for f in p.iterdir() if f.is_file()
        )
    return [item]


#: :class:`BuilderConfig` fields that change only how batches are assembled, not the cached
#: samples: configs differing only in them share one cache.
BATCH_TIME_FIELDS = ("map_encoding",)


def cache_key(path: Union[str, Sequence[str]], cfg: BuilderConfig, on_error: str = "raise") -> str:
    """Hash of (format version, builder config without :data:`BATCH_TIME_FIELDS`, source items
    with sizes and mtimes)."""
    paths = [path] if isinstance(path, (str, os.PathLike)) else list(path)
    items = []
    for p in paths:
        src = resolve_source(str(p))
        items.append([src.name, [_item_fingerprint(i) for i in src.list_items(str(p))]])
    built = {k: v for k, v in cfg.to_dict().items() if k not in BATCH_TIME_FIELDS}
    blob = json.dumps([FORMAT_VERSION, built, items, on_error], sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def default_cache_dir() -> Path:
    """``$APEKIT_CACHE`` or ``~/.cache/apekit``."""
    return Path(os.environ.get("APEKIT_CACHE", Path.home() / ".cache" / "apekit"))


def cache_location(path: Union[str, Sequence[str]], cfg: Union[BuilderConfig, str] = "unitraj-mtr", *,
                   cache_dir: Optional[Union[str, Path]] = None, on_error: str = "raise") -> Path:
    """The directory :func:`load_or_build` reads and writes for (source, config): ``<cache
    root>/samples/<key>`` (root: ``cache_dir`` or :func:`default_cache_dir`)."""
    cfg = builder_config(cfg) if isinstance(cfg, str) else cfg
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    return root / "samples" / cache_key(path, cfg, on_error)


def load_or_build(
    path: Union[str, Sequence[str]],
    cfg: Union[BuilderConfig, str] = "unitraj-mtr",
    *,
    cache_dir: Optional[Union[str, Path]] = None,
    rebuild: bool = False,
    workers: Optional[int] = None,
    on_error: str = "raise",
    report: Optional[SkipReport] = None,
    progress: bool = True,
) -> SampleStore:
    """The cached store for (source, config), built first if absent or when ``rebuild``."""
    cfg = builder_config(cfg) if isinstance(cfg, str) else cfg
    target = cache_location(path, cfg, cache_dir=cache_dir, on_error=on_error)
    if not rebuild and (target / "manifest.json").is_file():
        return SampleStore.load(target)
    store = build_store(path, cfg, workers=workers, on_error=on_error, report=report, progress=progress)
    store.save(target)
    return SampleStore.load(target)
