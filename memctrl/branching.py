"""How a counterfactual branch starts (``collectors.counterfactual``), in a module light enough for config checks.

``snapshot``: from a ``deepcopy`` of the env taken at the branched step; ``replay``: by resetting the env and
replaying the shared prefix with the agent's cached outputs (for a simulator that cannot be copied).
"""

from __future__ import annotations

BRANCHES = ("snapshot", "replay")
