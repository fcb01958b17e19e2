"""The paper's per-task tables, looked up by the prefix of an OGBench singletask env name.

Table 2 (the chunk length ``h`` and the pessimism ``rho`` every agent shares) is here; each
baseline's column of Table 3 sits beside that baseline (``agents/<name>_config.py``). A dataset
with no simulator (env ``''``) takes cube-single-play's values: a manipulation task at 20 Hz;
``--set`` fits them to another robot. Torch-free, so the settings can import it.
"""

from __future__ import annotations

from typing import TypeVar

T = TypeVar("T")

# A dataset with no simulator (``env`` ''): the task-specific settings take this family's values
NO_SIMULATOR_DEFAULTS = "cube-single-play"

# Table 2: dataset prefix -> (action chunk length h, pessimistic backup weight rho)
TABLE2: dict[str, tuple[int, float]] = {
    "antmaze-large-navigate": (1, 0.5),
    "antmaze-large-explore": (1, 0.5),
    "cube-single-play": (5, 0.5),
    "cube-single-noisy": (1, 0.0),
    "cube-double-play": (5, 0.5),
    "cube-double-noisy": (1, 0.0),
    "scene-play": (5, 0.5),
    "scene-noisy": (5, 0.5),
}


def by_task(table: dict[str, T], env_name: str, what: str, table_name: str = "Table 3") -> T:
    """``table``'s entry for the task family of ``env_name`` (``''``: a dataset with no
    simulator, ``NO_SIMULATOR_DEFAULTS``); ValueError naming ``what`` to set otherwise."""
    if env_name == "":
        return table[NO_SIMULATOR_DEFAULTS]
    for prefix, value in table.items():
        if env_name.startswith(prefix):
            return value
    raise ValueError(f"no {table_name} entry for env {env_name!r}; set {what} explicitly")
