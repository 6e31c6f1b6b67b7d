"""Procedural road networks for the synthetic traffic domains.

A network is a lane graph (lane centre lines with successors and same-direction neighbours)
plus map furniture (road lines, edges, crosswalks, bike lanes) and, in the city, a signal plan;
metres, world frame, headings counter-clockwise from +x, traffic on the right (left-hand
traffic is the :meth:`RoadNetwork.mirrored` image). Generators: :func:`build_urban_grid`
(:mod:`.urban`) and :func:`build_highway` (:mod:`.highway`); docs/synthetic.md describes both.
"""

from __future__ import annotations

import numpy as np

from apekit.data.synthetic.roads.curves import offset_polylines, sample_beziers, tangent_bezier
from apekit.data.synthetic.roads.highway import HighwayParams, build_highway
from apekit.data.synthetic.roads.network import RoadNetwork, SignalPlan, SignalState, TurnKind
from apekit.data.synthetic.roads.polylines import PolylineSet, decimate
from apekit.data.synthetic.roads.urban import UrbanGridParams, build_urban_grid

__all__ = [
    "HighwayParams",
    "PolylineSet",
    "RoadNetwork",
    "SignalPlan",
    "SignalState",
    "TurnKind",
    "UrbanGridParams",
    "build_highway",
    "build_network",
    "build_urban_grid",
    "decimate",
    "offset_polylines",
    "sample_beziers",
    "tangent_bezier",
]


def build_network(params, rng: np.random.Generator) -> RoadNetwork:
    """Dispatch on the parameter class: :class:`UrbanGridParams` or :class:`HighwayParams`."""
    if isinstance(params, UrbanGridParams):
        return build_urban_grid(params, rng)
    if isinstance(params, HighwayParams):
        return build_highway(params, rng)
    raise TypeError(f"no road network generator for {type(params).__name__}")
