"""Fuzz cases: a format, a base file and a list of edits; and writing a case out as files.

A :class:`Case` is plain data (``format``, ``base`` file name, ``ops`` as nested lists), so it
prints as JSON and replays exactly (``benchmarks/fuzz.py --replay '<json>'``). :class:`Corpus`
finds the base files in the shared data directory and caches what the mutators need from them
(bytes, structural byte positions, the unpickled dicts); :func:`materialize` writes a case into
a fresh directory (copies of the originals, edited; the shared data is never written) and
returns the path a user would hand to ``iter_scenarios``.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

#: Every format the campaign mutates, in table order.
FORMATS: Tuple[str, ...] = (
    "scenarionet-pickle",   # byte-level on sd_*.pkl
    "scenarionet-dict",     # structure-aware edits of the scenario dict, re-pickled
    "scenarionet-index",    # dataset_summary.pkl / dataset_mapping.pkl, byte-level and structural
    "womd-tfrecord",        # framing: lengths, CRCs, truncation, extra records (no CRC repair)
    "womd-proto",           # the record's protobuf bytes, CRCs recomputed
    "av2-parquet",          # byte-level on the parquet
    "av2-table",            # structure-aware column edits, parquet rewritten
    "av2-json",             # the map json, byte-level and structural
)

#: ScenarioNet scenario files the index format puts in its dataset directory (small ones).
INDEX_SCENARIOS: Tuple[str, ...] = (
    "nuscenes-boston/sd_nuscenes_v1.0-mini_scene-0757.pkl",
    "waymo/sd_waymo_v1.2_eb4b91b10ca94ff2.pkl",
)


@dataclass(frozen=True)
class Case:
    """One fuzz input: ``format`` (one of :data:`FORMATS`), ``base`` (a base file name of that
    format, see :meth:`Corpus.bases`) and ``ops`` (edits, each a list ``[name, *args]``)."""

    format: str
    base: str
    ops: Tuple[Any, ...] = field(default_factory=tuple)

    def to_json(self) -> str:
        return json.dumps({"format": self.format, "base": self.base, "ops": _plain(self.ops)},
                          separators=(",", ":"))

    @classmethod
    def from_json(cls, text: str) -> "Case":
        d = json.loads(text)
        return cls(d["format"], d["base"], tuple(_freeze(o) for o in d["ops"]))

    def with_ops(self, ops) -> "Case":
        return Case(self.format, self.base, tuple(ops))


def _plain(x):
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def _freeze(x):
    if isinstance(x, list):
        return tuple(_freeze(v) for v in x)
    return x


def default_data_dir() -> Path:
    """``$APEKIT_SHARED_DATA`` or ``../shared/data`` next to the repository."""
    env = os.environ.get("APEKIT_SHARED_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3].parent / "shared" / "data"


class Corpus:
    """The base files of every format and cached views of them (read-only)."""

    def __init__(self, data_dir: Optional[os.PathLike] = None) -> None:
        self.root = Path(data_dir) if data_dir is not None else default_data_dir()
        if not (self.root / "scenarionet").is_dir():
            raise FileNotFoundError(f"shared data not found at {self.root} (set APEKIT_SHARED_DATA)")
        sn = self.root / "scenarionet"
        self.scenarionet = {f"{p.parent.name}/{p.name}": p for p in sorted(sn.glob("*/sd_*.pkl"))}
        self.tfrecord = {p.name: p for p in sorted((self.root / "womd").glob("*.tfrecord*"))}
        self.av2_dirs = {p.name: p for p in sorted((self.root / "av2").iterdir()) if p.is_dir()}
        self._cache: Dict[Tuple[str, str], Any] = {}

    # ------------------------------------------------------------------ base files

    def bases(self, fmt: str) -> List[str]:
        if fmt in ("scenarionet-pickle", "scenarionet-dict"):
            return list(self.scenarionet)
        if fmt == "scenarionet-index":
            return ["dataset_summary.pkl", "dataset_mapping.pkl"]
        if fmt.startswith("womd"):
            return list(self.tfrecord)
        if fmt.startswith("av2"):
            return list(self.av2_dirs)
        raise ValueError(f"unknown fuzz format {fmt!r}")

    def cached(self, kind: str, key: str, make):
        k = (kind, key)
        if k not in self._cache:
            self._cache[k] = make()
        return self._cache[k]

    def pickle_bytes(self, base: str) -> bytes:
        return self.cached("bytes", base, lambda: self.scenarionet[base].read_bytes())

    def scenario_dict(self, base: str) -> dict:
        """The unpickled scenario (the shared files are trusted; plain ``pickle``)."""
        return self.cached("dict", base, lambda: pickle.loads(self.pickle_bytes(base)))

    def index_dicts(self) -> Tuple[dict, dict]:
        """``(summary, mapping)`` in ScenarioNet's layout for :data:`INDEX_SCENARIOS`: the
        summary maps each scenario file name to its ``metadata`` dict, the mapping to the
        sub-directory holding it."""

        def make():
            summary, mapping = {}, {}
            for rel in INDEX_SCENARIOS:
                sub, name = rel.split("/")
                summary[name] = self.scenario_dict(rel)["metadata"]
                mapping[name] = sub
            return summary, mapping

        return self.cached("index", "", make)

    def index_bytes(self, name: str) -> bytes:
        summary, mapping = self.index_dicts()
        obj = summary if name == "dataset_summary.pkl" else mapping
        return self.cached("bytes", name, lambda: pickle.dumps(obj, protocol=4))

    def tfrecord_bytes(self, base: str) -> bytes:
        return self.cached("bytes", base, lambda: self.tfrecord[base].read_bytes())

    def av2_files(self, base: str) -> Tuple[Path, Path]:
        d = self.av2_dirs[base]
        return next(d.glob("scenario_*.parquet")), next(d.glob("log_map_archive_*.json"))


def _copy(src: Path, dst: Path) -> None:
    shutil.copyfile(src, dst)
    os.chmod(dst, 0o644)


def materialize(case: Case, corpus: Corpus, workdir: os.PathLike) -> str:
    """Write ``case`` under ``workdir`` (a fresh, empty directory) and return the input path."""
    from apekit.testing.fuzz import mutate, structured

    work = Path(workdir)
    fmt = case.format
    if fmt in ("scenarionet-pickle", "scenarionet-dict"):
        out = work / Path(case.base).name
        if fmt == "scenarionet-pickle":
            data = mutate.apply_bytes_ops(corpus.pickle_bytes(case.base), case.ops,
                                          hot=lambda: mutate.pickle_hot(corpus, case.base))
        else:
            data = structured.scenario_dict_bytes(corpus.scenario_dict(case.base), case.ops)
        out.write_bytes(data)
        return str(out)
    if fmt == "scenarionet-index":
        ds = work / "dataset"
        ds.mkdir()
        for rel in INDEX_SCENARIOS:
            sub, name = rel.split("/")
            (ds / sub).mkdir(exist_ok=True)
            _copy(corpus.scenarionet[rel], ds / sub / name)
        summary, mapping = corpus.index_dicts()
        files = structured.index_files(summary, mapping, case.base, case.ops, corpus)
        for name, data in files.items():
            (ds / name).write_bytes(data)
        return str(ds)
    if fmt.startswith("womd"):
        out = work / case.base
        base = corpus.tfrecord_bytes(case.base)
        if fmt == "womd-tfrecord":
            data = mutate.tfrecord_frame_ops(base, case.ops)
        else:
            data = mutate.womd_proto_ops(corpus, case.base, case.ops)
        out.write_bytes(data)
        return str(out)
    if fmt.startswith("av2"):
        parquet, map_json = corpus.av2_files(case.base)
        d = work / case.base
        d.mkdir()
        p_out, j_out = d / parquet.name, d / map_json.name
        _copy(parquet, p_out)
        _copy(map_json, j_out)
        if fmt == "av2-parquet":
            p_out.write_bytes(mutate.apply_bytes_ops(
                parquet.read_bytes(), case.ops, hot=lambda: mutate.parquet_hot(corpus, case.base)))
        elif fmt == "av2-table":
            structured.av2_table(parquet, p_out, case.ops)
        else:
            j_out.write_bytes(structured.av2_json(corpus, case.base, map_json, case.ops))
        return str(d)
    raise ValueError(f"unknown fuzz format {fmt!r}")
