"""Named synthetic domains (:class:`Preset`) and their registry.

The presets differ the way real datasets differ (road layout, speeds, manoeuvre mix, agent mix,
sensor noise and how velocity is measured), so that a model trained on one is out of
distribution on another; their values describe plausible traffic, not tuned to favour any
predictor. Reported domains: ``urban``, ``highway``, ``urban_lht`` (:mod:`.reported`).
Development domains, each shifting one thing relative to ``urban``: :mod:`.development`.
docs/synthetic.md describes every preset; ``get_preset(name).describe()`` lists its values.
"""

from __future__ import annotations

from typing import Dict, List, Union

from apekit.data.synthetic.presets.development import ARTERIAL, JUNCTION, NOISY, RURAL, STOPGO
from apekit.data.synthetic.presets.model import Preset, RoadParams
from apekit.data.synthetic.presets.reported import HIGHWAY, URBAN, URBAN_LHT

__all__ = ["ARTERIAL", "HIGHWAY", "JUNCTION", "NOISY", "Preset", "RoadParams", "RURAL", "STOPGO", "URBAN",
           "URBAN_LHT", "get_preset", "list_presets"]

_PRESETS: Dict[str, Preset] = {
    p.name: p for p in (URBAN, HIGHWAY, URBAN_LHT, ARTERIAL, STOPGO, JUNCTION, NOISY, RURAL)}


def list_presets() -> List[str]:
    """Names of the built-in presets."""
    return list(_PRESETS)


def get_preset(name: Union[str, Preset]) -> Preset:
    """The preset called ``name`` (a :class:`Preset` is returned as it is).

    Raises:
        ValueError: unknown name; the message lists the known ones.
    """
    if isinstance(name, Preset):
        return name
    try:
        return _PRESETS[str(name)]
    except KeyError:
        raise ValueError(
            f"unknown synthetic preset {name!r}; known presets: {', '.join(_PRESETS)}"
        ) from None
