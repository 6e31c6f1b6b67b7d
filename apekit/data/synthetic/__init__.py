"""Synthetic traffic domains: procedural road networks (:mod:`.roads`), lane-following traffic
and a noisy sensor (:mod:`.traffic`), written as :class:`~apekit.data.schema.Scenario` objects
(pure numpy).

:func:`generate_scenario` builds scenario ``index`` of a preset (:func:`list_presets`) under a
seed; its random stream depends only on ``(preset name, seed, index)``. :func:`generate` also
returns the road network and the true vehicle states. Scenarios are 91 steps at 10 Hz by
default (11 past including the current one, 80 future), ``current_index`` 10; scenario ids are
``<preset>-<index:06d>`` for seed 0 and ``<preset>-s<seed>-<index:06d>`` otherwise.
docs/synthetic.md describes the generation steps and every preset.
"""

from __future__ import annotations

from apekit.data.synthetic.generator import GeneratedScenario, generate, generate_scenario
from apekit.data.synthetic.ids import scenario_id, scenario_rng, spec_string
from apekit.data.synthetic.presets import Preset, get_preset, list_presets

__all__ = [
    "GeneratedScenario",
    "Preset",
    "generate",
    "generate_scenario",
    "get_preset",
    "list_presets",
    "scenario_rng",
    "scenario_id",
    "spec_string",
]
