"""Columnar store of built scenes and samples, and its on-disk cache format.

Scenes are concatenated into flat arrays with per-scene offsets; samples index into them. On
disk a store is a directory of ``.npy`` files (one per array, loaded memory-mapped with
``allow_pickle=False``) and ``manifest.json`` (format version, builder config, source
fingerprint, counts and the string tables). Nothing is unpickled when loading.

Format version history:
    1: first version.
    2: map segments as runs of a per-scene table of map points (``map_point_*``,
       ``segment_start`` / ``segment_count`` / ``segment_prev`` / ``segment_center``), so that
       the unitraj map rules (per-sample pieces, per-point directions and types) fit.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from apekit.data.scene_record import SceneRecord
from apekit.errors import CacheError

FORMAT_VERSION = 2

#: Every array of a store: name → (dtype, trailing shape kind). Checked on load.
ARRAY_NAMES = (
    "scene_track_offset", "scene_state_offset", "scene_num_tracks", "scene_num_steps",
    "scene_segment_offset", "scene_point_offset", "scene_sdc_row", "scene_map_center",
    "track_states", "track_object_type",
    "map_point_xyz", "map_point_dir", "map_point_type",
    "segment_start", "segment_count", "segment_prev", "segment_center",
    "sample_scene", "sample_current_step", "sample_center_row", "sample_agent_rows",
    "sample_road_rows", "sample_kalman_difficulty", "sample_trajectory_type",
)


@dataclass
class SampleStore:
    """Flat arrays of scenes (tracks, map segments) and samples.

    Shapes (``Σ`` over scenes): ``track_states [ΣA·T, 10]`` float32 rows of scene ``k`` start
    at ``scene_state_offset[k]``, track ``a`` step ``t`` at ``+ a * scene_num_steps[k] + t``;
    ``track_object_type [ΣA]``; ``map_point_xyz [ΣQ, 3]`` (and ``map_point_dir``,
    ``map_point_type``) of scene ``k`` start at ``scene_point_offset[k]``; segment ``j`` of scene
    ``k`` is row ``scene_segment_offset[k] + j`` of ``segment_start [ΣS]`` (a point of its
    scene), ``segment_count``, ``segment_prev`` and ``segment_center [ΣS, 3]``;
    ``sample_agent_rows [n, N]`` and ``sample_road_rows [n, R]`` index rows *within* the
    sample's scene (-1 pads).
    """

    arrays: Dict[str, np.ndarray]
    scenario_ids: List[str]
    dataset_names: List[str]
    sources: List[str]
    track_ids: List[List[str]]
    config: Dict
    meta: Dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.arrays["sample_scene"].shape[0])

    def __getattr__(self, name: str) -> np.ndarray:
        arrays = self.__dict__.get("arrays")
        if arrays is not None and name in arrays:
            return arrays[name]
        raise AttributeError(name)

    @property
    def num_scenes(self) -> int:
        return len(self.scenario_ids)

    def samples_per_scene(self) -> np.ndarray:
        return np.bincount(self.arrays["sample_scene"], minlength=self.num_scenes)

    def nbytes(self) -> int:
        return int(sum(a.nbytes for a in self.arrays.values()))

    # ------------------------------------------------------------------ building
    @staticmethod
    def from_records(records: Sequence[SceneRecord], config: Dict, *, num_points: int,
                     num_agents: int, num_roads: int, meta: Optional[Dict] = None) -> "SampleStore":
        """Concatenate scene records (records with no sample are kept out)."""
        recs = [r for r in records if r.num_samples > 0]
        n_tracks = np.array([r.tracks.shape[0] for r in recs], np.int64)
        n_steps = np.array([r.tracks.shape[1] for r in recs], np.int64)
        n_segs = np.array([r.segments.num_segments for r in recs], np.int64)
        n_pts = np.array([r.segments.point_xyz.shape[0] for r in recs], np.int64)
        n_samp = np.array([r.num_samples for r in recs], np.int64)

        def cat(parts, shape, dtype):
            return np.concatenate(parts, axis=0).astype(dtype, copy=False) if parts else np.zeros(shape, dtype)

        arrays = {
            "scene_track_offset": np.concatenate([[0], np.cumsum(n_tracks)[:-1]]).astype(np.int64) if recs else np.zeros(0, np.int64),
            "scene_state_offset": np.concatenate([[0], np.cumsum(n_tracks * n_steps)[:-1]]).astype(np.int64) if recs else np.zeros(0, np.int64),
            "scene_num_tracks": n_tracks,
            "scene_num_steps": n_steps,
            "scene_segment_offset": np.concatenate([[0], np.cumsum(n_segs)[:-1]]).astype(np.int64) if recs else np.zeros(0, np.int64),
            "scene_point_offset": np.concatenate([[0], np.cumsum(n_pts)[:-1]]).astype(np.int64) if recs else np.zeros(0, np.int64),
            "scene_sdc_row": np.array([r.sdc_row for r in recs], np.int32),
            "scene_map_center": cat([r.map_center_m[None] for r in recs], (0, 3), np.float32),
            "track_states": cat([r.tracks.reshape(-1, 10) for r in recs], (0, 10), np.float32),
            "track_object_type": cat([r.object_type for r in recs], (0,), np.int8),
            "map_point_xyz": cat([r.segments.point_xyz for r in recs], (0, 3), np.float32),
            "map_point_dir": cat([r.segments.point_dir for r in recs], (0, 3), np.float32),
            "map_point_type": cat([r.segments.point_type for r in recs], (0,), np.int8),
            "segment_start": cat([r.segments.start for r in recs], (0,), np.int32),
            "segment_count": cat([r.segments.count for r in recs], (0,), np.int32),
            "segment_prev": cat([r.segments.prev for r in recs], (0,), np.int32),
            "segment_center": cat([r.segments.center_m for r in recs], (0, 3), np.float32),
            "sample_scene": np.repeat(np.arange(len(recs), dtype=np.int32), n_samp),
            "sample_current_step": cat([r.samples.current_step for r in recs], (0,), np.int32),
            "sample_center_row": cat([r.samples.center_row for r in recs], (0,), np.int32),
            "sample_agent_rows": cat([r.samples.agent_rows for r in recs], (0, num_agents), np.int32),
            "sample_road_rows": cat([r.samples.road_rows for r in recs], (0, num_roads), np.int32),
            "sample_kalman_difficulty": cat([r.kalman_difficulty for r in recs], (0, 3), np.float32),
            "sample_trajectory_type": cat([r.trajectory_type for r in recs], (0,), np.int8),
        }
        return SampleStore(
            arrays=arrays,
            scenario_ids=[r.scenario_id for r in recs],
            dataset_names=[r.dataset_name for r in recs],
            sources=[r.source for r in recs],
            track_ids=[list(r.track_ids) for r in recs],
            config=dict(config),
            meta=dict(meta or {}),
        )

    def subset_scenes(self, scene_mask: np.ndarray) -> np.ndarray:
        """Sample indices whose scene is selected by the boolean ``scene_mask [num_scenes]``."""
        return np.flatnonzero(np.asarray(scene_mask, bool)[self.arrays["sample_scene"]])

    # ------------------------------------------------------------------ disk
    def save(self, directory: Path) -> Path:
        """Write the store atomically: into a temporary sibling, then one rename."""
        directory = Path(directory)
        directory.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=directory.name + ".tmp-", dir=directory.parent))
        try:
            for name in ARRAY_NAMES:
                np.save(tmp / f"{name}.npy", np.ascontiguousarray(self.arrays[name]), allow_pickle=False)
            manifest = {
                "format_version": FORMAT_VERSION,
                "config": self.config,
                "meta": self.meta,
                "num_samples": len(self),
                "num_scenes": self.num_scenes,
                "scenario_ids": self.scenario_ids,
                "dataset_names": self.dataset_names,
                "sources": self.sources,
                "track_ids": self.track_ids,
            }
            (tmp / "manifest.json").write_text(json.dumps(manifest))
            if directory.exists():
                shutil.rmtree(directory)
            os.replace(tmp, directory)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return directory

    @staticmethod
    def load(directory: Path, *, mmap: bool = True) -> "SampleStore":
        """Open a saved store (memory-mapped by default). Never unpickles."""
        directory = Path(directory)
        man_path = directory / "manifest.json"
        if not man_path.is_file():
            raise CacheError(f"no sample cache at {directory} (manifest.json missing)")
        try:
            manifest = json.loads(man_path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise CacheError(f"unreadable cache manifest {man_path}: {err}") from err
        if not isinstance(manifest, dict) or manifest.get("format_version") != FORMAT_VERSION:
            raise CacheError(
                f"cache {directory} has format version "
                f"{manifest.get('format_version') if isinstance(manifest, dict) else None}, "
                f"this apekit reads {FORMAT_VERSION}: rebuild it"
            )
        arrays = {}
        for name in ARRAY_NAMES:
            path = directory / f"{name}.npy"
            try:
                arrays[name] = np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
            except (OSError, ValueError) as err:
                raise CacheError(f"cache array {path} is missing or corrupt: {err}") from err
        try:
            if arrays["sample_scene"].shape[0] != manifest["num_samples"]:
                raise CacheError(f"cache {directory} is inconsistent: sample count differs from manifest")
            return SampleStore(
                arrays=arrays,
                scenario_ids=manifest["scenario_ids"],
                dataset_names=manifest["dataset_names"],
                sources=manifest["sources"],
                track_ids=manifest["track_ids"],
                config=manifest["config"],
                meta=manifest.get("meta", {}),
            )
        except (KeyError, TypeError, AttributeError) as err:
            raise CacheError(f"cache manifest {man_path} lacks {err}: rebuild it") from err
