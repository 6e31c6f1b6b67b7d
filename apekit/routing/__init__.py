"""Routing: choose one expert's prediction per sample (the APE paper's contribution)."""

from apekit.routing.base import Candidates, Router, RoutingDecision, stack_candidates
from apekit.routing.buffer import FootprintBuffer
from apekit.routing.ranking import candidate_min_ade, oracle_choice, preference_pairs

__all__ = ["Candidates", "Router", "RoutingDecision", "stack_candidates", "FootprintBuffer",
           "candidate_min_ade", "oracle_choice", "preference_pairs"]
