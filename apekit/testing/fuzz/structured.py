"""Structure-aware edits: ScenarioNet scenario dicts and index files, AV2 columns and map JSON.

Every edit is a list ``[name, *args]``; indices are taken modulo the number of candidates, so
any drawn value names a real track, feature, row or JSON leaf. Values are named by a *value
kind* (:data:`VALUES`) so a case stays plain JSON.

ScenarioNet dict edits (:func:`edit_scenario`), on a path such as ``["track", 3, "state",
"position"]`` (see :data:`SCENARIO_PATHS`):

- ``["set", path, kind]``: replace the value; ``["del", path]``: delete the key;
- ``["poke", path, i, kind]``: set element ``i`` of an array (keeps its shape);
- ``["shape", path, how]``: ``transpose``, ``flatten``, ``add_axis``, ``drop_last``,
  ``repeat1000`` (1000x longer), ``empty``, ``scalar``;
- ``["dtype", path, dtype]``: ``astype`` (int8, float16, complex128, bool, object, <U4);
- ``["ts", how]``: the timestamps ``reverse``, ``x1000``, ``x0.001``, ``const``, ``nan``,
  ``huge``;
- ``["pickle", protocol]``: the protocol the dict is written with.
"""

from __future__ import annotations

import copy
import json
import pickle
import random
from pathlib import Path
from typing import Any, Dict, List, Mapping, Sequence, Tuple

import numpy as np

#: Value kinds for "set" / "poke" edits.
VALUES: Dict[str, Any] = {
    "none": None,
    "str": "x",
    "empty_str": "",
    "zero": 0,
    "minus_one": -1,
    "int_2_31": 2**31,
    "int_2_63": 2**63,
    "int_1e30": 10**30,
    "int_1e400": 10**400,
    "nan": float("nan"),
    "inf": float("inf"),
    "-inf": float("-inf"),
    "1e39": 1e39,
    "-1e39": -1e39,
    "1e20": 1e20,
    "1e308": 1e308,
    "tiny": 1e-300,
    "true": True,
    "list": [],
    "dict": {},
    "ragged": [[1.0, 2.0], [3.0]],
    "bytes": b"\x00\xff",
    "arr_empty": "ARR_EMPTY",
    "arr_nan": "ARR_NAN",
    "arr_1e39": "ARR_1E39",
    "np_1e39": "NP_1E39",
    "tuple": (1, 2, 3),
    "set": {1, 2},
    "complex": complex(1, 1),
}


def value_of(kind: str, like: Any = None) -> Any:
    """The value of a kind; array kinds take ``like``'s shape when it is an array."""
    v = VALUES[kind]
    if v == "ARR_EMPTY":
        return np.zeros((0,) + (like.shape[1:] if isinstance(like, np.ndarray) else ()), np.float32)
    if v in ("ARR_NAN", "ARR_1E39"):
        shape = like.shape if isinstance(like, np.ndarray) else (3,)
        fill = np.nan if v == "ARR_NAN" else 1e39
        return np.full(shape, fill, np.float64)
    if v == "NP_1E39":
        return np.float64(1e39)
    return copy.deepcopy(v)


#: Path families of a ScenarioNet scenario (``"T"`` = a track index, ``"M"`` a map feature
#: index, ``"D"`` a dynamic map state index, ``"P"`` a tracks_to_predict entry index).
SCENARIO_PATHS: Tuple[Tuple[Any, ...], ...] = (
    ("id",), ("version",), ("length",), ("metadata",), ("tracks",), ("map_features",),
    ("dynamic_map_states",),
    ("metadata", "ts"), ("metadata", "sdc_id"), ("metadata", "current_time_index"),
    ("metadata", "tracks_to_predict"), ("metadata", "map_center"), ("metadata", "dataset"),
    ("metadata", "sample_rate"), ("metadata", "scenario_id"), ("metadata", "id"),
    ("metadata", "track_length"),
    ("T",), ("T", "type"), ("T", "state"), ("T", "metadata"),
    ("T", "state", "position"), ("T", "state", "heading"), ("T", "state", "velocity"),
    ("T", "state", "valid"), ("T", "state", "length"), ("T", "state", "width"),
    ("T", "state", "height"),
    ("M",), ("M", "type"), ("M", "polyline"), ("M", "polygon"), ("M", "position"),
    ("D",), ("D", "lane"), ("D", "stop_point"), ("D", "state"), ("D", "state", "object_state"),
    ("D", "type"),
    ("P",), ("P", "track_index"), ("P", "track_id"), ("P", "object_type"),
)

_TABLE_OF = {"T": ("tracks",), "M": ("map_features",), "D": ("dynamic_map_states",),
             "P": ("metadata", "tracks_to_predict")}


def _resolve(d: dict, family: Sequence[Any], index: int) -> Tuple[Any, Any] | None:
    """``(container, key)`` the path names in ``d``, or None when it cannot be reached."""
    keys: List[Any] = []
    for part in family:
        if part in _TABLE_OF:
            keys.extend(_TABLE_OF[part])
            table = _get(d, keys)
            if not isinstance(table, Mapping) or not table:
                return None
            names = list(table)
            keys.append(names[int(index) % len(names)])
        else:
            keys.append(part)
    parent = _get(d, keys[:-1])
    if not isinstance(parent, (dict, list)):
        return None
    return parent, keys[-1]


def _get(d: Any, keys: Sequence[Any]) -> Any:
    for k in keys:
        if isinstance(d, Mapping) and k in d:
            d = d[k]
        else:
            return None
    return d


def _reshape(value: Any, how: str) -> Any:
    a = np.asarray(value) if not isinstance(value, np.ndarray) else value
    if a.dtype == object:
        return value
    if how == "transpose":
        return a.T.copy()
    if how == "flatten":
        return a.reshape(-1)
    if how == "add_axis":
        return a[..., None]
    if how == "drop_last":
        return a[:-1]
    if how == "repeat1000":
        return np.repeat(a, 1000, axis=0) if a.ndim else np.full(1000, a)
    if how == "empty":
        return a[:0]
    if how == "scalar":
        return a.reshape(-1)[:1].reshape(()) if a.size else a
    raise ValueError(f"unknown reshape {how!r}")


def _timestamps(d: dict, how: str) -> None:
    meta = d.get("metadata")
    if not isinstance(meta, dict):
        return
    ts = np.asarray(meta.get("ts", np.arange(int(d.get("length", 91) or 91)) * 0.1), np.float64)
    if how == "reverse":
        ts = ts[::-1].copy()
    elif how == "x1000":
        ts = ts * 1000.0
    elif how == "x0.001":
        ts = ts * 1e-3
    elif how == "const":
        ts = np.zeros_like(ts)
    elif how == "nan":
        ts = ts.copy()
        ts[len(ts) // 2] = np.nan
    elif how == "huge":
        ts = ts * 1e12
    meta["ts"] = ts


def edit_scenario(d: dict, ops: Sequence[Sequence]) -> Tuple[dict, int]:
    """Apply dict edits (see the module docstring) to a deep copy; returns ``(dict, protocol)``."""
    d = copy.deepcopy(d)
    protocol = 4
    for op in ops:
        name = op[0]
        if name == "pickle":
            protocol = int(op[1])
            continue
        if name == "ts":
            _timestamps(d, op[1])
            continue
        family, index = SCENARIO_PATHS[int(op[1][0]) % len(SCENARIO_PATHS)], op[1][1]
        where = _resolve(d, family, index)
        if where is None:
            continue
        parent, key = where
        if isinstance(parent, list):
            continue
        current = parent.get(key)
        if name == "set":
            parent[key] = value_of(op[2], current)
        elif name == "del":
            parent.pop(key, None)
        elif name == "poke":
            if isinstance(current, np.ndarray) and current.size and current.dtype.kind in "fiub":
                arr = current.astype(np.float64) if current.dtype.kind != "f" else current.copy()
                v = value_of(op[3])
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    try:
                        arr.reshape(-1)[int(op[2]) % arr.size] = float(v)
                    except OverflowError:
                        continue
                parent[key] = arr
        elif name == "shape":
            if current is not None and not isinstance(current, (dict, str)):
                parent[key] = _reshape(current, op[2])
        elif name == "dtype":
            if isinstance(current, np.ndarray):
                with np.errstate(all="ignore"):
                    try:
                        parent[key] = current.astype(op[2])
                    except (TypeError, ValueError):
                        pass
    return d, protocol


def scenario_dict_bytes(d: dict, ops: Sequence[Sequence]) -> bytes:
    edited, protocol = edit_scenario(d, ops)
    return pickle.dumps(edited, protocol=protocol)


# ------------------------------------------------------------------ ScenarioNet index files

#: Index edits: ``["ix_key", i, kind]`` replaces entry ``i``'s name (``int``, ``none``,
#: ``tuple``, ``traversal``, ``absolute``, ``nul``, ``long``, ``missing``),
#: ``["ix_value", i, kind]`` its value (a value kind), ``["ix_whole", kind]`` the whole index
#: (a value kind), ``["ix_bytes", *byte op]`` a byte op on the pickled index.
INDEX_KEY_KINDS = ("int", "none", "tuple", "traversal", "absolute", "nul", "long", "missing",
                   "dir", "dup_other")


def _index_key(kind: str, name: str, other: str):
    return {
        "int": 7, "none": None, "tuple": (name,), "traversal": "../../" + name, "absolute": "/" + name,
        "nul": name + "\x00", "long": "a" * 5000, "missing": "sd_missing.pkl", "dir": ".",
        "dup_other": other,
    }[kind]


def index_files(summary: dict, mapping: dict, target: str, ops: Sequence[Sequence], corpus) -> Dict[str, bytes]:
    """The two index files of the dataset directory, ``target`` edited by ``ops``."""
    from apekit.testing.fuzz import mutate

    objs = {"dataset_summary.pkl": dict(summary), "dataset_mapping.pkl": dict(mapping)}
    obj: Any = objs[target]
    byte_ops = []
    for op in ops:
        name = op[0]
        if name == "ix_bytes":
            byte_ops.append(list(op[1:]))
            continue
        if not isinstance(obj, dict) or not obj:
            continue
        keys = list(obj)
        k = keys[int(op[1]) % len(keys)] if name != "ix_whole" else None
        if name == "ix_key":
            other = keys[(int(op[1]) + 1) % len(keys)]
            new = _index_key(op[2], str(k), str(other))
            obj = {(new if kk == k else kk): v for kk, v in obj.items()}
        elif name == "ix_value":
            obj[k] = value_of(op[2], obj[k])
        elif name == "ix_whole":
            obj = value_of(op[1])
    out = {n: pickle.dumps(o, protocol=4) for n, o in objs.items()}
    data = pickle.dumps(obj, protocol=4)
    if byte_ops:
        data = mutate.apply_bytes_ops(data, byte_ops, hot=lambda: mutate.pickle_positions(data))
    out[target] = data
    return out


# ------------------------------------------------------------------ AV2 parquet columns

AV2_COLUMNS = ("observed", "track_id", "object_type", "object_category", "timestep", "position_x",
               "position_y", "heading", "velocity_x", "velocity_y", "scenario_id",
               "start_timestamp", "end_timestamp", "num_timestamps", "focal_track_id", "city")

#: Column values by kind: floats, ints and strings a hostile file could hold.
AV2_VALUES: Dict[str, Any] = {
    "nan": float("nan"), "inf": float("inf"), "-inf": float("-inf"), "1e39": 1e39, "-1e39": -1e39,
    "1e20": 1e20, "1e308": 1e308, "zero": 0, "minus_one": -1, "int_2_62": 2**62, "int_1e12": 10**12,
    "int_1e9": 10**9, "int_max": 2**63 - 1, "int_min": -(2**63), "str_empty": "", "str_long": "x" * 1000,
    "str_av": "AV", "str_nul": "a\x00b", "str_unknown": "hovercraft", "null": None, "true": True,
}


def av2_table(src: Path, dst: Path, ops: Sequence[Sequence]) -> None:
    """Edit the parquet table and write it to ``dst``:

    - ``["col", column, rows, kind]``: set rows (``["one", i]``, ``["all"]``, ``["track", i]``)
      of a column to a value of :data:`AV2_VALUES` (the column's type follows the value);
    - ``["drop", column]``, ``["cast", column, "string" | "float" | "int" | "bool"]``;
    - ``["rows", how, i]``: ``empty``, ``dup`` (row ``i`` twice), ``shuffle``, ``reverse``,
      ``head`` (the first ``i`` rows);
    - ``["times", how]``: ``swap`` start / end, ``x1000`` the span, ``equal``.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pq.read_table(str(src))
    cols: Dict[str, List[Any]] = {n: table.column(n).to_pylist() for n in table.column_names}
    for op in ops:
        name = op[0]
        if name == "col":
            col = AV2_COLUMNS[int(op[1]) % len(AV2_COLUMNS)]
            if col not in cols or not cols[col]:
                continue
            rows = _rows(cols, op[2], len(cols[col]))
            value = AV2_VALUES[op[3]]
            for r in rows:
                cols[col][r] = value
        elif name == "drop":
            cols.pop(AV2_COLUMNS[int(op[1]) % len(AV2_COLUMNS)], None)
        elif name == "cast":
            col = AV2_COLUMNS[int(op[1]) % len(AV2_COLUMNS)]
            if col in cols:
                cols[col] = [_cast(v, op[2]) for v in cols[col]]
        elif name == "rows":
            how, i = op[1], int(op[2])
            n = len(next(iter(cols.values()), []))
            if how == "empty":
                order: List[int] = []
            elif how == "dup":
                order = list(range(n)) + ([i % n] if n else [])
            elif how == "shuffle":
                order = list(range(n))
                random.Random(i).shuffle(order)
            elif how == "reverse":
                order = list(range(n))[::-1]
            else:
                order = list(range(min(n, i % (n + 1))))
            cols = {k: [v[j] for j in order] for k, v in cols.items()}
        elif name == "times":
            s, e = cols.get("start_timestamp"), cols.get("end_timestamp")
            if not s or not e:
                continue
            if op[1] == "swap":
                cols["start_timestamp"], cols["end_timestamp"] = e, s
            elif op[1] == "x1000":
                cols["end_timestamp"] = [a + (b - a) * 1000 if isinstance(a, int) and isinstance(b, int) else b
                                         for a, b in zip(s, e)]
            elif op[1] == "equal":
                cols["end_timestamp"] = list(s)
    arrays = {}
    for k, v in cols.items():
        try:
            arrays[k] = pa.array(v)
        except (pa.ArrowException, OverflowError, TypeError, ValueError):
            arrays[k] = pa.array([None if x is None else str(x) for x in v], pa.string())
    pq.write_table(pa.table(arrays), str(dst))


def _rows(cols: Dict[str, List[Any]], sel: Sequence[Any], n: int) -> List[int]:
    if sel[0] == "all":
        return list(range(n))
    if sel[0] == "track" and "track_id" in cols:
        ids = cols["track_id"]
        uniq = list(dict.fromkeys(ids))
        tid = uniq[int(sel[1]) % len(uniq)] if uniq else None
        return [r for r, t in enumerate(ids) if t == tid and r < n]
    return [int(sel[1]) % n]


def _cast(v: Any, to: str) -> Any:
    if v is None:
        return None
    try:
        return {"string": str, "float": float, "int": lambda x: int(float(x)), "bool": bool}[to](v)
    except (TypeError, ValueError, OverflowError):
        return None


# ------------------------------------------------------------------ AV2 map JSON

#: JSON leaf values: raw JSON tokens (``RAW:``) or Python values json writes.
JSON_VALUES: Dict[str, str] = {
    "1e39": "1e39", "1e999": "1e999", "-1e999": "-1e999", "int_1e400": "1" + "0" * 400,
    "int_2_64": str(2**64), "Infinity": "Infinity", "NaN": "NaN", "null": "null", "true": "true",
    "str": '"x"', "num_str": '"12.5"', "list": "[]", "dict": "{}", "zero": "0", "neg": "-5",
    "deep": "[" * 100_000 + "]" * 100_000, "big_list": "[" + ",".join(['{"x":1,"y":2,"z":3}'] * 100_000) + "]",
}


def _leaves(obj: Any, prefix: Tuple[Any, ...] = ()) -> List[Tuple[Any, ...]]:
    out = [prefix]
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _leaves(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _leaves(v, prefix + (i,))
    return out


def _json_paths(corpus, base: str, map_json: Path):
    def make():
        obj = json.loads(map_json.read_text())
        paths = _leaves(obj)[1:]
        groups: Dict[str, List[Tuple[Any, ...]]] = {}
        for p in paths:
            key = "/".join("#" if isinstance(k, int) else ("*" if i == 1 else str(k)) for i, k in enumerate(p))
            groups.setdefault(key, []).append(p)
        return obj, groups, tuple(sorted(groups))

    return corpus.cached("json", base, make)


def av2_json(corpus, base: str, map_json: Path, ops: Sequence[Sequence]) -> bytes:
    """The map json with ``ops`` applied:

    - ``["js_set", group, i, kind]``: replace a value (a JSON token of :data:`JSON_VALUES`);
    - ``["js_del", group, i]``: delete a key or list element;
    - ``["js_top", key, kind]``: replace or (kind ``"missing"``) delete a top-level key;
    - byte ops on the written text (aimed at brackets, quotes and numbers by ``["h", i]``).
    """
    from apekit.testing.fuzz import mutate

    obj, groups, keys = _json_paths(corpus, base, map_json)
    obj = copy.deepcopy(obj)
    raws: Dict[str, str] = {}
    byte_ops = []
    for op in ops:
        name = op[0]
        if name in ("js_set", "js_del"):
            members = groups[keys[int(op[1]) % len(keys)]]
            path = members[int(op[2]) % len(members)]
            parent = _get_json(obj, path[:-1])
            if parent is None:
                continue
            k = path[-1]
            if isinstance(parent, list) and not (isinstance(k, int) and k < len(parent)):
                continue
            if isinstance(parent, dict) and k not in parent:
                continue
            if name == "js_del":
                del parent[k]
            else:
                token = f"__RAW{len(raws)}__"
                raws[token] = JSON_VALUES[op[3]]
                parent[k] = token
        elif name == "js_top":
            key = ("lane_segments", "pedestrian_crossings", "drivable_areas")[int(op[1]) % 3]
            if op[2] == "missing":
                obj.pop(key, None)
            else:
                token = f"__RAW{len(raws)}__"
                raws[token] = JSON_VALUES[op[2]]
                obj[key] = token
        else:
            byte_ops.append(op)
    if len(byte_ops) == len(ops):
        data = map_json.read_bytes()
    else:
        text = json.dumps(obj)
        for token, raw in raws.items():
            text = text.replace(f'"{token}"', raw)
        data = text.encode()
    if byte_ops:
        data = mutate.apply_bytes_ops(data, byte_ops, hot=lambda: mutate.json_positions(data))
    return data


def _get_json(obj: Any, path: Sequence[Any]) -> Any:
    for k in path:
        if isinstance(obj, dict) and k in obj:
            obj = obj[k]
        elif isinstance(obj, list) and isinstance(k, int) and k < len(obj):
            obj = obj[k]
        else:
            return None
    return obj
