"""The priority between the HIC's objective and the internal force's in the load distribution.

Defined here, in the lowest layer that branches on it (solvers/distribution.py); the service imports it.
The members' order is the status message's priority code (docs/protocol.md): keep it.
"""

from __future__ import annotations

from enum import StrEnum


class Priority(StrEnum):
    """hic_first, internal_first: strict (two QPs, the first objective's answer held); weighted: one QP with
    weights; switched: the coordinator picks hic_first or internal_first each cycle from the grasp's state
    (the distribution never solves at it)."""

    HIC_FIRST = "hic_first"
    INTERNAL_FIRST = "internal_first"
    WEIGHTED = "weighted"
    SWITCHED = "switched"
