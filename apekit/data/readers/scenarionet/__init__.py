"""Reader for ScenarioNet scenario pickles (UniTraj's input format).

Steps: :mod:`.reader` (files, index pickles, the ``"scenarionet"`` source), :mod:`.convert`
(scenario dict → :class:`~apekit.data.schema.Scenario`) on top of :mod:`.fields` (checked
field access whose errors name file, scenario and field path). Pickles are read with the
allow-listed unpickler :mod:`apekit.data.safe_pickle`. Which keys are read, required or
defaulted: ``docs/data.md`` (ScenarioNet).
"""

from apekit.data.readers.scenarionet.convert import SIGNAL_STATE_CODES, scenario_from_dict
from apekit.data.readers.scenarionet.reader import (
    MAPPING_FILE,
    SUMMARY_FILE,
    ScenarioNetSource,
    load_scenarionet_scenario,
)

__all__ = [
    "ScenarioNetSource", "load_scenarionet_scenario", "scenario_from_dict", "SIGNAL_STATE_CODES",
    "SUMMARY_FILE", "MAPPING_FILE",
]
