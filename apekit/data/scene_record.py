"""Scenario → :class:`SceneRecord`: the scene's shared arrays plus the index of its samples.

This is the "build" half of the sample builder. The agent-centric tensors of the UniTraj batch
are *not* materialised here: they are gathered and transformed at load time, vectorised over
the batch (:mod:`apekit.data.collate`), so each cached sample costs a few kilobytes of indices
while the tracks and map segments are stored once per scene.

:func:`build_scene` is the builder's one error-mapping boundary: every failure becomes a typed
:class:`~apekit.errors.DataError` naming the scenario's file, its id and the field (the stage's
field, or the track of a refused sample). It refuses a scene whose packed (float32) tracks,
centre-frame windows or difficulty values hold a non-finite number, naming the track, step and
column, and a scene yielding more than :data:`~apekit.data.bounds.MAX_SAMPLES_PER_SCENE`
samples.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import numpy as np

from apekit.data.bounds import MAX_SAMPLES_PER_SCENE, UNTYPED_DATA_ERRORS, untyped_to_data_error
from apekit.data.config import BuilderConfig
from apekit.data.difficulty import kalman_difficulty, kalman_difficulty_unitraj
from apekit.data.preprocess import MapSegments, pack_tracks, split_polylines
from apekit.data.schema import Scenario
from apekit.data.selection import (SampleIndex, candidate_samples, select_agents, select_box_pieces, select_roads,
                                   select_roads_ahead)
from apekit.data.trajectory_type import classify_trajectory, classify_trajectory_unitraj
from apekit.errors import DataError, InvalidValueError, LimitExceededError, NoEligibleAgentError

#: Names of the 10 packed track columns (:data:`apekit.data.layout.WORLD`), for messages.
_COLUMNS = ("position", "position", "position", "size", "size", "size", "heading", "velocity",
            "velocity", "valid")


@dataclass(frozen=True)
class SceneRecord:
    """Everything the loader needs from one scenario.

    Attributes:
        scenario_id, dataset_name, source: identification.
        track_ids: ``A`` track ids.
        object_type: ``[A]`` int8 object type codes.
        sdc_row: the SDC's track row or -1.
        tracks: ``[A, T, 10]`` float32 packed tracks on the builder's grid (world frame).
        segments: the scene's map segments.
        map_center_m: ``[3]`` float32.
        samples: the sample index.
        kalman_difficulty: ``[S, 3]`` float32.
        trajectory_type: ``[S]`` int8.
    """

    scenario_id: str
    dataset_name: str
    source: str
    track_ids: Tuple[str, ...]
    object_type: np.ndarray
    sdc_row: int
    tracks: np.ndarray
    segments: MapSegments
    map_center_m: np.ndarray
    samples: SampleIndex
    kalman_difficulty: np.ndarray
    trajectory_type: np.ndarray

    @property
    def num_samples(self) -> int:
        return self.samples.num_samples


def _center_frame_states(tracks: np.ndarray, rows: np.ndarray, steps: np.ndarray, cfg: BuilderConfig):
    """Centre agents' history and future in their own frame: ``past [S,T,10]``, ``fut [S,F,10]``."""
    t_count = tracks.shape[1]
    rel = np.arange(-cfg.past_len + 1, cfg.future_len + 1)
    t_idx = steps[:, None] + rel[None, :]
    inside = (t_idx >= 0) & (t_idx < t_count)
    win = tracks[rows[:, None], t_idx.clip(0, t_count - 1)]
    win[~inside] = 0.0
    cur = tracks[rows, steps]
    c, s = np.cos(cur[:, 6]), np.sin(cur[:, 6])
    dx = win[..., 0] - cur[:, None, 0]
    dy = win[..., 1] - cur[:, None, 1]
    local = win.copy()
    local[..., 0] = c[:, None] * dx + s[:, None] * dy
    local[..., 1] = -s[:, None] * dx + c[:, None] * dy
    local[..., 6] = win[..., 6] - cur[:, None, 6]
    local[..., 7] = c[:, None] * win[..., 7] + s[:, None] * win[..., 8]
    local[..., 8] = -s[:, None] * win[..., 7] + c[:, None] * win[..., 8]
    local[~(win[..., 9] > 0.5)] = 0.0
    return local[:, : cfg.past_len], local[:, cfg.past_len :]


def _refuse_non_finite(arr: np.ndarray, what: str, track_ids, rows=None, steps=None) -> None:
    """Raise naming the track (and step, column) of the first non-finite entry of ``arr``: the
    packed tracks ``[A, T, 10]`` (``rows`` None) or per-sample ``[S, ..., C]`` arrays."""
    finite = np.isfinite(arr)
    if finite.all():
        return
    first = tuple(int(i) for i in np.argwhere(~finite)[0])
    if rows is None:
        row, step, col = first
        raise InvalidValueError(
            f"{what}: non-finite {_COLUMNS[col]} at step {step} of track {track_ids[row]!r}",
            field=f"tracks.{track_ids[row]}.{_COLUMNS[col]}",
        )
    sample = first[0]
    tid = track_ids[int(rows[sample])]
    raise InvalidValueError(
        f"{what}: sample {sample} (track {tid!r} at step {int(steps[sample])}) has a non-finite value",
        field=f"tracks.{tid}",
    )


def build_scene(scenario: Scenario, cfg: BuilderConfig, *, require_samples: bool = False) -> SceneRecord:
    """Build one scene's record.

    Args:
        scenario: a validated scenario.
        cfg: builder configuration.
        require_samples: raise :class:`~apekit.errors.NoEligibleAgentError` when the scenario
            yields no sample (otherwise it yields an empty record, reported by the caller).

    Raises:
        DataError: typed, naming the scenario's file, its id and the field; nothing else.
    """
    stage = ["tracks"]
    try:
        return _build_scene(scenario, cfg, require_samples, stage)
    except DataError as err:
        if err.file is None or err.record is None or err.field is None:
            raise err.located(file=scenario.source, record=scenario.scenario_id, field=stage[0]) from err
        raise
    except UNTYPED_DATA_ERRORS as err:
        raise untyped_to_data_error(
            err, "cannot build samples", file=scenario.source, record=scenario.scenario_id, field=stage[0]
        ) from err


def _build_scene(scenario: Scenario, cfg: BuilderConfig, require_samples: bool, stage: list) -> SceneRecord:
    ids = scenario.tracks.track_id
    tracks, current = pack_tracks(scenario, cfg.dt_s)
    _refuse_non_finite(tracks, "packed tracks", ids)
    obj_type = scenario.tracks.object_type.astype(np.int8)
    steps, rows = candidate_samples(tracks, obj_type, scenario.tracks_to_predict, current, cfg)
    if require_samples and steps.size == 0:
        raise NoEligibleAgentError(
            "no eligible centre agent (tracks_to_predict empty or invalid, and no track of types "
            f"{list(cfg.object_types)} with enough valid history and future)",
            file=scenario.source, record=scenario.scenario_id, field="tracks",
        )
    if steps.size > MAX_SAMPLES_PER_SCENE:
        raise LimitExceededError(
            f"the scene yields {steps.size} samples, more than the bound of {MAX_SAMPLES_PER_SCENE}",
            field="tracks",
        )
    stage[0] = "map_features"
    segments = split_polylines(scenario.map_features, cfg.num_points_per_polyline, cfg.point_spacing_m,
                               mode=cfg.map_selection, break_distance_m=cfg.map_break_distance_m)
    if cfg.map_selection == "unitraj_box":  # the pieces themselves depend on the sample
        segments, road_rows = select_box_pieces(segments, tracks, steps, rows, cfg)
    stage[0] = "tracks"
    if cfg.map_selection == "unitraj_split":
        road_rows = select_roads_ahead(segments, tracks, steps, rows, cfg)
    elif cfg.map_selection == "pieces":
        road_rows = select_roads(segments, tracks, steps, rows, cfg)
    agent_rows = select_agents(tracks, steps, rows, cfg)
    past, fut = _center_frame_states(tracks, rows, steps, cfg)
    _refuse_non_finite(past, "centre-frame history", ids, rows, steps)
    _refuse_non_finite(fut, "centre-frame future", ids, rows, steps)
    kalman = kalman_difficulty_unitraj if cfg.kalman_difficulty == "unitraj" else kalman_difficulty
    kd = kalman(past[..., :2], past[..., 9] > 0.5, fut[..., :2], fut[..., 9] > 0.5, cfg.dt_s)
    _refuse_non_finite(kd, "kalman difficulty", ids, rows, steps)
    if cfg.trajectory_type_rules == "unitraj":
        traj_type = classify_trajectory_unitraj(fut[..., :2], fut[..., 9] > 0.5, fut[..., 7:9], past[:, -1, 7:9])
    else:
        traj_type = classify_trajectory(
            fut[..., :2], fut[..., 9] > 0.5, fut[..., 6], past[:, -1, 7:9],
            current_valid=past[:, -1, 9] > 0.5, gt_velocity=fut[..., 7:9], dt_s=cfg.dt_s,
            rules=cfg.trajectory_type_rules,
        )
    traj_type = traj_type.astype(np.int8)
    return SceneRecord(
        scenario_id=scenario.scenario_id,
        dataset_name=scenario.dataset_name,
        source=scenario.source,
        track_ids=tuple(scenario.tracks.track_id),
        object_type=obj_type,
        sdc_row=int(scenario.sdc_index),
        tracks=tracks,
        segments=segments,
        map_center_m=np.asarray(scenario.map_center_m, np.float32).reshape(3),
        samples=SampleIndex(steps.astype(np.int32), rows.astype(np.int32), agent_rows, road_rows),
        kalman_difficulty=kd,
        trajectory_type=traj_type,
    )
