"""SUMO interoperability (the optional ``sumo`` extra: ``make setup-sumo``).

- :mod:`.vtypes`: calibrated IDM drivers (per driver, per driving style) as SUMO vType files,
  and the SUMO options under which SUMO's IDM is the package's Eq. 1-3. Needs no SUMO.
- :mod:`.control`: any package policy driving SUMO vehicles through libsumo, batched.
- :mod:`.replay`: the package's replayed-leader set-up in SUMO (what the SUMO tests compare).
- :mod:`.ring`: SUMO's own IDM on a ring road (:func:`sumo_ring_idm`, the traffic benchmark's
  reference).
- :mod:`.next_edge`: why that ring parts from the package's when waves form (SUMO also brakes for
  the next edge's rearmost vehicle), reproduced and measured (:func:`~.next_edge.ring_agreement`).

Everything that runs SUMO imports libsumo only when called, so ``import carfollow.sumo`` works
without the extra. docs/sumo.md describes the mapping and the measured agreement.
"""

from .ring import sumo_ring_idm
from .vtypes import archetype_params, checkpoint_params, idm_vtype, sumo_options, write_vtypes

__all__ = ["archetype_params", "checkpoint_params", "idm_vtype", "sumo_options", "sumo_ring_idm", "write_vtypes"]
