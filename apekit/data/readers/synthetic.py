"""Reader for the embedded synthetic traffic domains (:mod:`apekit.data.synthetic`).

Spec strings (not paths):

- ``synthetic:<preset>`` with an optional query ``?n=200&seed=0&steps=91`` names ``n``
  scenarios (defaults ``n=200``, ``seed=0``, ``steps=91``); :meth:`SyntheticSource.list_items`
  splits it into one item per scenario, ``synthetic:<preset>?seed=0&index=17&steps=91``.
- an item (a spec with ``index``) reads exactly that scenario; a spec without ``index`` read
  directly yields all of its ``n`` scenarios.

Optional ``current`` sets the current index (default 10). Any other key, a non-integer value, a
negative number, too few steps or an unknown preset raises
:class:`~apekit.errors.UnknownSourceError` naming the spec.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, List, Optional
from urllib.parse import parse_qsl

from apekit.data.schema import Scenario
from apekit.data.sources import ScenarioSource, register_source
from apekit.errors import UnknownSourceError

PREFIX = "synthetic:"
DEFAULT_N = 200
_KEYS = ("n", "seed", "steps", "index", "current")


@dataclass(frozen=True)
class SyntheticSpec:
    """A parsed ``synthetic:`` spec."""

    preset: str
    n: int = DEFAULT_N
    seed: int = 0
    steps: int = 91
    current: int = 10
    index: Optional[int] = None

    def item(self, index: int) -> str:
        """The item string of scenario ``index``."""
        from apekit.data.synthetic import spec_string

        return spec_string(self.preset, self.seed, index, self.steps, self.current)


def parse_spec(spec: str) -> SyntheticSpec:
    """Parse ``synthetic:<preset>[?key=value&...]``; raises ``UnknownSourceError`` naming it."""
    from apekit.data.synthetic import list_presets

    text = str(spec)
    if not text.startswith(PREFIX):
        raise UnknownSourceError(f"not a synthetic spec (expected '{PREFIX}<preset>')", file=text)
    body = text[len(PREFIX):]
    name, _, query = body.partition("?")
    name = name.strip()
    if name not in list_presets():
        raise UnknownSourceError(
            f"unknown synthetic preset {name!r}; known presets: {', '.join(list_presets())}",
            file=text,
        )
    values = {}
    try:
        pairs = parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query))
    except ValueError:
        raise UnknownSourceError(f"malformed query {query!r}", file=text) from None
    for key, raw in pairs:
        if key not in _KEYS:
            raise UnknownSourceError(
                f"unknown key {key!r} in synthetic spec; allowed: {', '.join(_KEYS)}", file=text)
        if key in values:
            raise UnknownSourceError(f"key {key!r} given twice", file=text)
        try:
            value = int(raw)
        except ValueError:
            raise UnknownSourceError(f"{key} must be an integer, not {raw!r}", file=text) from None
        if value < 0:
            raise UnknownSourceError(f"{key} must be >= 0, not {value}", file=text)
        values[key] = value
    out = SyntheticSpec(preset=name, **values)
    if out.steps < 2:
        raise UnknownSourceError(f"steps must be >= 2, not {out.steps}", file=text)
    if out.current >= out.steps:
        raise UnknownSourceError(
            f"current index {out.current} must be < steps {out.steps}", file=text)
    return out


@register_source
class SyntheticSource(ScenarioSource):
    """Procedurally generated scenarios: ``synthetic:urban?n=200&seed=0``."""

    name = "synthetic"

    @classmethod
    def can_read(cls, path: str) -> bool:
        return str(path).startswith(PREFIX)

    @classmethod
    def list_items(cls, path: str) -> List[str]:
        spec = parse_spec(path)
        if spec.index is not None:
            return [spec.item(spec.index)]
        return [spec.item(i) for i in range(spec.n)]

    @classmethod
    def read_item(cls, item: str) -> Iterator[Scenario]:
        from apekit.data.synthetic import generate_scenario

        spec = parse_spec(item)
        indices = [spec.index] if spec.index is not None else range(spec.n)
        for i in indices:
            yield generate_scenario(spec.preset, spec.seed, i, num_steps=spec.steps,
                                    current_index=spec.current)
