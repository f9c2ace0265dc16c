"""Which points of the arm carry virtual spring-dampers, and how their authority is shared.

A configuration is a list of nodes (named "4", "6", "E") and a weighting rule. The paper's rule
(Sec. 2.1, "w4 = alpha(1 - beta), w6 = alpha beta, wE = 1 - alpha") is stick-breaking from the
end-effector inward: with nodes n_1 .. n_k and coordination factors c_1 .. c_{k-1} in [0, 1],

    w_k = 1 - c_1,  w_{k-1} = c_1 c_2,  w_{k-2} = c_1 (1 - c_2) c_3,  ...,
    w_1 = c_1 (1 - c_2) ... (1 - c_{k-1})

so 4-6-E gives (alpha(1-beta), alpha beta, 1-alpha), 6-E gives (alpha, 1-alpha) and E gives (1).
The weights are non-negative and sum to one for any factors in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from avmc.errors import InputError

__all__ = ["CONFIGURATIONS", "COORDINATION_NAMES", "DEFAULT_CONFIGURATION", "NODE_SITES",
           "NodeConfiguration", "stick_breaking"]

NODE_SITES: dict[str, str] = {"4": "link4_origin", "6": "link6_origin", "E": "ee"}
CONFIGURATIONS = ("E", "6-E", "4-6-E")
DEFAULT_CONFIGURATION = "4-6-E"  # the paper's: links 4, 6 and the end-effector
COORDINATION_NAMES = ("alpha", "beta", "gamma", "delta")


@njit(cache=True)
def stick_breaking(coordination, weights_out):  # pragma: no cover - numba
    """Write node weights (k,) from k - 1 factors in [0, 1], end-effector last, into weights_out."""
    k = weights_out.shape[0]
    remaining = 1.0
    for i in range(k - 1):
        c = coordination[i]
        if i == 0:
            weights_out[k - 1] = 1.0 - c
            remaining = c
        else:
            weights_out[k - 1 - i] = remaining * c
            remaining = remaining * (1.0 - c)
    weights_out[0] = remaining if k > 1 else 1.0


@dataclass(frozen=True)
class NodeConfiguration:
    """The controlled nodes, proximal first and the end-effector last."""

    nodes: tuple[str, ...]

    def __post_init__(self) -> None:
        unknown = [n for n in self.nodes if n not in NODE_SITES]
        if not self.nodes or unknown:
            raise InputError(
                f"unknown node(s) {unknown or self.nodes}; allowed nodes: {', '.join(NODE_SITES)}"
            )
        if len(set(self.nodes)) != len(self.nodes):
            raise InputError(f"repeated node in {self.nodes}")
        if self.nodes[-1] != "E":
            raise InputError("the end-effector node 'E' must come last")

    @classmethod
    def parse(cls, name: str) -> NodeConfiguration:
        """From a name such as "4-6-E"."""
        if not isinstance(name, str) or not name:
            raise InputError(f"invalid node configuration {name!r}; allowed: "
                             f"{', '.join(CONFIGURATIONS)} (or any '-'-joined subset ending in E)")
        try:
            return cls(tuple(name.split("-")))
        except ValueError as err:
            raise InputError(f"invalid node configuration {name!r}: {err}") from None

    @property
    def name(self) -> str:
        return "-".join(self.nodes)

    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    @property
    def n_coordination(self) -> int:
        return len(self.nodes) - 1

    @property
    def sites(self) -> tuple[str, ...]:
        return tuple(NODE_SITES[n] for n in self.nodes)

    @property
    def coordination_names(self) -> tuple[str, ...]:
        return COORDINATION_NAMES[: self.n_coordination]

    def weights(self, coordination: np.ndarray) -> np.ndarray:
        """Node weights w_i for coordination factors (alpha, beta, ...)."""
        weights = np.empty(self.n_nodes)
        stick_breaking(np.asarray(coordination, dtype=float), weights)
        return weights
