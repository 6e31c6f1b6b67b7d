"""A fuzz campaign for the data layer: hostile files in, a typed error or a finite batch out.

Each *case* is a format, a base file from the shared real data and a short list of edits
(JSON-serialisable, so a case can be printed, stored and replayed):

- byte-level mutators for every format (:mod:`.mutate`): bit flips, byte sets, truncations,
  insertions, deletions, zeroed ranges, duplicated ranges and huge length fields, aimed half of
  the time at the format's structural bytes (pickle opcodes and their length arguments, TFRecord
  headers, protobuf tags / lengths / values, the parquet footer, JSON digits and brackets);
  WOMD records get their CRCs recomputed so the mutation reaches the protobuf decoder;
- structure-aware edits (:mod:`.structured`): ScenarioNet scenario dicts (wrong types, NaN /
  inf / 1e39 / huge ints, missing keys, wrong shapes, empty tracks, reversed or x1000
  timestamps, huge lengths), ScenarioNet index files, protobuf fields with the enclosing
  lengths fixed, AV2 parquet columns and AV2 map JSON values.

:mod:`.strategies` draws cases with ``hypothesis``; :mod:`.runner` runs each in a forked child
with a wall-clock and an address-space limit doing what a user's pipeline does
(``iter_scenarios``, ``load_or_build`` with the ``unitraj-mtr`` preset in a temporary cache,
every sample assembled into batches, every float checked finite) and classifies the outcome
(:data:`OUTCOMES`); :mod:`.campaign` runs many cases, prints the table per format and minimises
the first reproducer of each bad outcome. ``benchmarks/fuzz.py`` is the command line.
"""

from apekit.testing.fuzz.cases import FORMATS, Case
from apekit.testing.fuzz.runner import BAD_OUTCOMES, OUTCOMES, Result, Runner

__all__ = ["Case", "FORMATS", "OUTCOMES", "BAD_OUTCOMES", "Result", "Runner"]
