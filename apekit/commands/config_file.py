"""The YAML run configuration of ``apekit train`` (read back by ``apekit eval`` / ``predict``).

One flat mapping, UniTraj's key names where UniTraj has the setting (``max_epochs``,
``train_batch_size``, ``learning_rate``, ``past_len``, ``train_data_path``, ``devices``, ...),
apekit's own names otherwise. :data:`KEYS` is the one table from a config key to the apekit
field it sets (:class:`~apekit.bench.config.BenchConfig`,
:class:`~apekit.data.config.BuilderConfig`, :class:`~apekit.routing.config.TrainingConfig`, a
:func:`~apekit.training.fit_ape` keyword, or the command itself); ``docs/cli.md`` lists it.

Resolution: the defaults (``apekit bench``'s: :class:`BenchConfig` with one split rule for every
source, the ``small`` builder preset), then the YAML file, then each ``--set key=value`` (the
value read as a YAML scalar or flow collection; ``expert_config.mtr.d_model=32`` sets inside a
mapping). Mappings (``expert_config``, ``router_config``) merge into what is there, key by key;
every other value replaces it. Builder keys left unset take the ``builder_preset``'s values. An unknown key, a value
of the wrong type or a value a dataclass refuses raises :class:`~apekit.errors.ConfigError`
naming where it came from and the key (close matches suggested by :mod:`difflib`).
"""

from __future__ import annotations

import difflib
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

from apekit.errors import ConfigError

#: File name of the resolved configuration written next to the checkpoint.
CONFIG_NAME = "config.yaml"


@dataclass(frozen=True)
class Key:
    """One config key: ``target`` (``bench``, ``builder``, ``training``, ``fit``, ``run``),
    the ``field`` it sets there, its value ``kind``, whether UniTraj has the same key, a doc line."""

    target: str
    field: str
    kind: str
    unitraj: bool
    doc: str


#: Config key → what it sets. Kinds: int, float, str, strs (a list, or one comma-separated
#: string), source (one source string or a list), dict, devices (int, "auto" or a list of GPU
#: ids); a trailing ``?`` allows null.
KEYS: Dict[str, Key] = {
    # data
    "train_data_path": Key("bench", "train", "source?", True, "training source(s): any source `apekit bench` reads"),
    "val_data_path": Key("run", "val_data_path", "source?", True,
                         "validation source(s); unset: a held-out split of train_data_path"),
    "builder_preset": Key("bench", "builder_preset", "str", False, "sample-builder preset the builder keys start from"),
    "past_len": Key("builder", "past_len", "int", True, "history steps T, the current one included"),
    "future_len": Key("builder", "future_len", "int", True, "future steps F"),
    "max_num_agents": Key("builder", "max_num_agents", "int", True, "agents per sample"),
    "max_num_roads": Key("builder", "max_num_roads", "int", True, "map polylines per sample"),
    "num_points_each_polyline": Key("builder", "num_points_per_polyline", "int", True, "points per map polyline"),
    "map_range": Key("builder", "map_range_m", "float", True, "map range around the centre agent (m)"),
    "object_type": Key("builder", "object_types", "strs", True, "centre-agent types where a source designates none"),
    "map_encoding": Key("builder", "map_encoding", "str", True,
                        "map polylines in the batch: onehot (UniTraj's 29 columns), type_index (9 + int8 codes) or "
                        "point_index (a point table gathered on the model's device)"),
    "val_fraction": Key("bench", "val_fraction", "float", False, "validation share of train_data_path's scenarios"),
    "test_fraction": Key("bench", "test_fraction", "float", False, "held-out test share of its scenarios"),
    "build_workers": Key("bench", "workers", "int?", False, "processes building the sample cache (null: all cores)"),
    "load_num_workers": Key("fit", "num_workers", "int", True, "DataLoader workers"),
    # model
    "experts": Key("bench", "experts", "strs", False, "registered expert names (deep and rule)"),
    "router": Key("run", "router", "str", False, "registered router name"),
    "expert_config": Key("bench", "expert_config", "dict", False, "per-expert factory keywords"),
    "router_config": Key("bench", "router_config", "dict", False, "router factory keywords"),
    # training
    "max_epochs": Key("bench", "epochs", "int", True, "total training epochs (resumed ones included)"),
    "train_batch_size": Key("bench", "batch_size", "int", True, "training batch size per process"),
    "eval_batch_size": Key("fit", "val_batch_size", "int?", True,
                           "validation / eval / predict batch size (null: train_batch_size)"),
    "learning_rate": Key("training", "lr", "float", True, "AdamW learning rate of the deep experts"),
    "router_lr": Key("training", "router_lr", "float?", False,
                     "AdamW learning rate of the router (null: learning_rate)"),
    "weight_decay": Key("training", "weight_decay", "float", True, "AdamW weight decay"),
    "lr_step_epochs": Key("training", "lr_step_epochs", "int", False, "StepLR step (epochs)"),
    "lr_decay": Key("training", "lr_gamma", "float", True, "StepLR factor"),
    "grad_clip_norm": Key("training", "grad_clip", "float?", True, "gradient-norm clip per optimiser (null: none)"),
    "router_batch_size": Key("training", "router_batch_size", "int?", False, "replayed samples per router update"),
    "router_updates_per_step": Key("training", "router_updates_per_step", "int", False,
                                   "router updates per deep update"),
    "buffer_capacity": Key("training", "buffer_capacity", "int", False, "footprint buffer size"),
    "buffer_policy": Key("training", "buffer_policy", "str", False, "reservoir or fifo"),
    "router_selection": Key("training", "router_selection", "str", False,
                            "last, or val_regret (router snapshot with the lowest validation regret)"),
    "rank_metric": Key("training", "rank_metric", "str", False,
                       "min_ade, or min_ade+min_fde (the error the router ranks candidates by)"),
    "seed": Key("bench", "seed", "int", True, "seeds the split, the experts' initialisation and training"),
    "max_train_batches": Key("bench", "max_train_batches", "int?", False, "cap on training batches per epoch"),
    # hardware
    "devices": Key("fit", "devices", "devices", True, "Lightning devices (--devices N sets it)"),
    "accelerator": Key("bench", "accelerator", "str", False, "auto (a GPU where CUDA is available), cpu or gpu"),
    "num_nodes": Key("fit", "num_nodes", "int", False, "machines (DDP)"),
    "strategy": Key("fit", "strategy", "str", False, "Lightning strategy (auto, ddp, ddp_spawn)"),
    # evaluation
    "support": Key("bench", "support", "strs", False,
                   "support-aware routers apekit eval reports (learned+NAME; bs needs bootstrap members: skipped)"),
    "convention": Key("bench", "convention", "str", False, "metric convention: waymo or av2"),
    "k": Key("bench", "k", "int", False, "modes scored"),
}

#: Keys that shape the ensemble's weights: a checkpoint is resumed or read only with these equal.
MODEL_KEYS = ("experts", "router", "expert_config", "router_config", "past_len", "future_len", "max_num_agents",
              "max_num_roads", "num_points_each_polyline")

#: :class:`BatchGeometry` field → config key (what an expert's stored geometry is compared with).
GEOMETRY_KEYS = {"past_len": "past_len", "future_len": "future_len", "max_num_agents": "max_num_agents",
                 "max_num_roads": "max_num_roads", "num_points_per_polyline": "num_points_each_polyline"}


def _defaults() -> Dict[str, Any]:
    from apekit.bench.config import BenchConfig

    bench = BenchConfig()
    training = bench.training.to_dict()
    fit = {"num_workers": 0, "val_batch_size": None, "devices": 1, "num_nodes": 1, "strategy": "auto"}
    run = {"val_data_path": None, "router": "learned"}
    out: Dict[str, Any] = {}
    for key, spec in KEYS.items():
        if spec.target == "bench":
            value = getattr(bench, spec.field)
        elif spec.target == "training":
            value = training[spec.field]
        elif spec.target == "fit":
            value = fit[spec.field]
        elif spec.target == "run":
            value = run[spec.field]
        else:
            value = None  # builder keys: the preset's, filled in at the end
        out[key] = _plain(value)
    return out


def _plain(v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    return v


# --------------------------------------------------------------------------- value checks
def _check(key: str, value: Any, where: str) -> Any:
    kind = KEYS[key].kind
    optional = kind.endswith("?")
    kind = kind.rstrip("?")
    if value is None:
        if optional:
            return None
        raise ConfigError(f"{where}: config key {key!r} must not be null")

    def bad(expected: str) -> ConfigError:
        return ConfigError(f"{where}: config key {key!r} must be {expected}, got {value!r}")

    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, (int, float)) or int(value) != value:
            raise bad("an integer")
        return int(value)
    if kind == "float":
        if isinstance(value, str):  # YAML 1.1 reads 1e-3 (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                raise bad("a number") from None
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise bad("a finite number")
        return float(value)
    if kind == "str":
        if not isinstance(value, str):
            raise bad("a string")
        return value
    if kind == "strs":
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise bad("a list of strings")
        return list(value)
    if kind == "source":
        if isinstance(value, list) and value and all(isinstance(v, str) for v in value):
            return value[0] if len(value) == 1 else list(value)
        if not isinstance(value, str) or not value:
            raise bad("a source (a path or synthetic:<preset>) or a list of them")
        return value
    if kind == "dict":
        if not isinstance(value, dict):
            raise bad("a mapping")
        return _plain(value)
    if kind == "devices":
        if value == "auto" or (isinstance(value, int) and not isinstance(value, bool) and (value >= 1 or value == -1)):
            return value
        if isinstance(value, list) and value and all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            return list(value)
        raise bad("a number of devices, 'auto' or a list of GPU ids")
    raise AssertionError(kind)


def _unknown(key: str, where: str) -> ConfigError:
    close = difflib.get_close_matches(key, list(KEYS), n=3, cutoff=0.6)
    hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
    return ConfigError(f"{where}: unknown config key {key!r}{hint} (docs/cli.md lists the keys; "
                       f"apekit train --print-config shows the resolved config)")


def read_yaml(path: Any) -> Dict[str, Any]:
    """The mapping in a YAML file (empty file: ``{}``); a missing or malformed file raises
    :class:`ConfigError` naming it."""
    import yaml

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file {p} does not exist")
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        raise ConfigError(f"config file {p} is not valid YAML{where}: {getattr(err, 'problem', None) or err}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"cannot read config file {p}: {err}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file {p} must hold a mapping of config keys, got {type(data).__name__}")
    return data


def parse_set(item: str) -> Tuple[List[str], Any]:
    """``"key=value"`` → (key path split at dots, value read as YAML)."""
    import yaml

    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected key=value")
    key, text = item.split("=", 1)
    key = key.strip()
    if not key:
        raise ConfigError(f"--set {item!r}: empty key")
    try:
        value = yaml.safe_load(text) if text.strip() else None
    except yaml.YAMLError as err:
        problem = getattr(err, "problem", None) or err
        raise ConfigError(f"--set {item!r}: the value is not valid YAML ({problem})") from None
    return key.split("."), value


# --------------------------------------------------------------------------- the resolved config
class RunConfig:
    """A resolved run configuration: every key of :data:`KEYS` with its value.

    Build it with :meth:`load`; :meth:`bench`, :meth:`builder`, :meth:`training` and
    :meth:`fit_options` give what the apekit functions take; :meth:`to_yaml` writes it.
    """

    def __init__(self, values: Dict[str, Any], where: str = "<config>") -> None:
        self.values = values
        self.where = where

    def __getitem__(self, key: str) -> Any:
        return self.values[key]

    @classmethod
    def load(cls, path: Optional[Any] = None, sets: Sequence[str] = (), *,
             overrides: Optional[Mapping[str, Any]] = None) -> "RunConfig":
        """The defaults, then the YAML file ``path``, then ``overrides`` (command-line
        flags such as ``--devices``), then each ``--set`` item. Checked: every key known, every
        value of its kind and accepted by the dataclass it lands in."""
        values = _defaults()
        where = str(path) if path is not None else "<defaults>"
        if sets:
            where += " with --set " + " ".join(sets)
        if path is not None:
            for key, value in read_yaml(path).items():
                if key not in KEYS:
                    raise _unknown(str(key), f"config file {path}")
                values[key] = _assign(values, key, _check(key, value, f"config file {path}"))
        for key, value in (overrides or {}).items():
            values[key] = _assign(values, key, _check(key, value, "command line"))
        for item in sets:
            parts, value = parse_set(item)
            key = parts[0]
            if key not in KEYS:
                raise _unknown(key, f"--set {item}")
            if len(parts) > 1:
                if KEYS[key].kind != "dict":
                    raise ConfigError(f"--set {item}: config key {key!r} is not a mapping (no dotted keys inside it)")
                value = _set_in(values.get(key) or {}, parts[1:], value)
            values[key] = _check(key, value, f"--set {item}")
        run = cls(values, where)
        run._fill_builder()
        run.bench()  # every dataclass accepts its values (raises ConfigError naming the key)
        run.builder()
        return run

    def _fill_builder(self) -> None:
        from apekit.data.config import builder_config

        try:
            preset = builder_config(self.values["builder_preset"]).to_dict()
        except ValueError as err:
            raise ConfigError(f"{self.where}: config key 'builder_preset': {err}") from None
        for key, spec in KEYS.items():
            if spec.target == "builder" and self.values.get(key) is None:
                self.values[key] = _plain(preset[spec.field])

    def _section(self, target: str) -> Dict[str, Any]:
        return {spec.field: self.values[key] for key, spec in KEYS.items() if spec.target == target}

    def _refused(self, err: Exception, target: str) -> ConfigError:
        text = str(err)
        keys = [k for k, s in KEYS.items() if s.target == target and re.search(rf"\b{re.escape(s.field)}\b", text)]
        named = f" (config key {', '.join(repr(k) for k in keys)})" if keys else ""
        return ConfigError(f"{self.where}: {text}{named}")

    def builder(self):
        """The sample builder's :class:`~apekit.data.config.BuilderConfig`."""
        from apekit.data.config import builder_config

        try:
            return builder_config(self.values["builder_preset"], **self._section("builder"))
        except (TypeError, ValueError) as err:
            raise self._refused(err, "builder") from None

    def training(self):
        """Algorithm 1's :class:`~apekit.routing.config.TrainingConfig`."""
        from apekit.routing.config import TrainingConfig

        try:
            return TrainingConfig.from_dict({**self._section("training"), "seed": self.values["seed"]})
        except (TypeError, ValueError) as err:
            raise self._refused(err, "training") from None

    def bench(self):
        """The :class:`~apekit.bench.config.BenchConfig` the bench's data and training code
        takes (one split rule for every source: ``synthetic_fractions`` off)."""
        from apekit.bench.config import BenchConfig

        fields = self._section("bench")
        fields["routers"] = ("learned",)
        fields["synthetic_fractions"] = None
        training = self.training()
        try:
            return BenchConfig().replace(training=training, **fields)
        except (TypeError, ValueError) as err:
            raise self._refused(err, "bench") from None

    def fit_options(self) -> Dict[str, Any]:
        """:func:`~apekit.training.fit_ape` keywords (devices, num_nodes, strategy, num_workers,
        val_batch_size)."""
        return self._section("fit")

    @property
    def eval_batch_size(self) -> int:
        return int(self.values["eval_batch_size"] or self.values["train_batch_size"])

    def model_differences(self, other: "RunConfig") -> List[str]:
        """``"key: a → b"`` for every :data:`MODEL_KEYS` entry that differs."""
        return [f"{k}: {other.values.get(k)!r} → {self.values.get(k)!r}" for k in MODEL_KEYS
                if _plain(self.values.get(k)) != _plain(other.values.get(k))]

    def to_yaml(self, header: Iterable[str] = ()) -> str:
        """The resolved config as YAML (keys in :data:`KEYS` order), ``header`` lines as comments."""
        import yaml

        body = yaml.safe_dump({k: _plain(self.values[k]) for k in KEYS}, sort_keys=False, default_flow_style=None)
        return "".join(f"# {line}\n" for line in header) + body


def _assign(values: Mapping[str, Any], key: str, value: Any) -> Any:
    """The new value of ``key``: a mapping merges into the current one, anything else replaces it."""
    current = values.get(key)
    if isinstance(value, dict) and isinstance(current, dict):
        return _merge(current, value)
    return value


def _merge(base: Mapping[str, Any], extra: Mapping[str, Any]) -> Dict[str, Any]:
    out = dict(base)
    for k, v in extra.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _set_in(mapping: Dict[str, Any], path: List[str], value: Any) -> Dict[str, Any]:
    out = dict(mapping)
    if len(path) == 1:
        out[path[0]] = value
        return out
    inner = out.get(path[0])
    out[path[0]] = _set_in(inner if isinstance(inner, dict) else {}, path[1:], value)
    return out


def key_table_markdown() -> str:
    """:data:`KEYS` as a Markdown table (``docs/cli.md`` holds it; a test keeps the two equal)."""
    targets = {"bench": "BenchConfig", "builder": "BuilderConfig", "training": "TrainingConfig",
               "fit": "fit_ape", "run": "command"}
    lines = ["| key | UniTraj | sets | meaning |", "|---|---|---|---|"]
    for key, s in KEYS.items():
        lines.append(f"| `{key}` | {'yes' if s.unitraj else '–'} | `{targets[s.target]}.{s.field}` | {s.doc} |")
    return "\n".join(lines)


__all__ = ["CONFIG_NAME", "GEOMETRY_KEYS", "KEYS", "MODEL_KEYS", "Key", "RunConfig", "key_table_markdown",
           "parse_set", "read_yaml"]
